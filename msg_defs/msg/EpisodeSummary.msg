# One finished episode, published by the agent.
# header.stamp: time the episode ended; header.frame_id: "world".
std_msgs/Header header
# Episode index as numbered by the simulator that ran it.
uint32 episode
# "train" or "evaluate" (or "act").
string mode
# Namespace of the simulator that ran the episode ("" for the root namespace).
string env_namespace
# Control steps taken in the episode.
uint32 steps
# Sum of the step rewards (dimensionless).
float32 total_reward
# Distance between point mass and target at the last step (m).
float32 final_distance
# True when the episode ended in the terminal (target reached) state.
bool success
# Agent's total environment steps so far (all simulators).
uint64 total_steps
