"""naf_agent_node package."""
