# Outcome of one control step (step 0: the state at the start of an episode).
# header.frame_id: "world"; header.stamp: simulation time of the state described.
std_msgs/Header header
# Episode index, counted from 0 by the simulator.
uint32 episode
# Step index within the episode: 0 at the start, then 1, 2, ... after each control step.
uint32 step
# Target position in frame world (m); in a tracking episode r_k, the trajectory's point at
# this step.
geometry_msgs/Point target
# The point of the motion domain (where P can come to rest) closest to target, frame world
# (m): target itself when it lies inside; where a target beyond the domain can at best be
# reached. Equal to target in tracking episodes and on skeleton models.
geometry_msgs/Point reachable_target
# Point-mass position in frame world (m), after this step.
geometry_msgs/Point point_mass
# Euclidean distance |point_mass - target| (m).
float32 distance
# Reward of this step (dimensionless); 0 at step 0.
float32 reward
# True when the target was reached (distance <= success_threshold): the episode ended.
bool terminal
# True when the episode hit its step limit without success (not a terminal state).
bool truncated
# Muscle excitations (dimensionless, [0, 1]) that produced this step, in layout order;
# empty at step 0 of a reaching episode; at step 0 of a tracking episode the static
# excitation that holds the point mass at rest at r_0.
float32[] excitation
# Muscle tensions (N, >= 0 pulls P towards the anchor) after this step, in layout order.
float32[] muscle_force
# Muscle activations (dimensionless, [0, 1]) after this step, in layout order; equal to the
# excitation when the layout has no activation dynamics.
float32[] activation
# Point-mass velocity in frame world (m/s), after this step.
geometry_msgs/Vector3 velocity
# Step 0 of a tracking episode: the whole trajectory resampled to the control period,
# r_0 .. r_K (frame world, m; the episode ends after step K). Empty at any other step and in
# reaching episodes.
geometry_msgs/Point[] reference
# At step 0 of an episode that follows one which ended (terminal or truncated): that episode's
# last step, so a controller that lost its feedback can still close it (ended_step > 0).
# ended_step 0: no episode ended just before this one (the first, or after a reset).
uint32 ended_episode
uint32 ended_step
geometry_msgs/Point ended_point_mass
float32 ended_distance
float32 ended_reward
bool ended_terminal
bool ended_truncated
