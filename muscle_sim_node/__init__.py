"""muscle_sim_node package."""
