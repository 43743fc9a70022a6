"""muscle_sim_node: the simulation core, ROS-free (its ROS node is muscle_naf/sim_node.py)."""
