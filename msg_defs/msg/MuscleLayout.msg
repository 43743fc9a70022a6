# Description of a simulated muscle layout; published once with transient-local QoS.
# header.frame_id: "world".
std_msgs/Header header
# Environment / layout name (lowercase), e.g. "point2d_6".
string env_name
# Spatial dimension of the task: 2 (point moves in the x-z plane, y = 0) or 3.
uint8 dimension
# Lowercase muscle names, in the order used by every excitation / force array.
string[] muscle_names
# Fixed anchor of each muscle in frame world (m), same order as muscle_names.
geometry_msgs/Point[] anchors
# Muscle model of each muscle: "linear_axial" or "thelen2003".
string[] muscle_models
# Maximum isometric force of each muscle (N).
float32[] max_force
# Success threshold on |point_mass - target| (m).
float32 success_threshold
# Reward omega of a successful (terminal) step (paper eq. 6).
float32 success_reward
# Point-mass mass (kg).
float32 mass
# Control period: simulated time advanced per control step (s).
float32 control_period
# Maximum control steps per episode (reaching; a tracking episode lasts its trajectory).
uint32 max_episode_steps
# Axis-aligned bounds of the reachable motion domain in frame world (m).
geometry_msgs/Point domain_min
geometry_msgs/Point domain_max
# The box the simulator's own task observes targets in (frame world, m; low < high on every
# axis): a controller scales target observations by it, as the in-process trainer scales by
# the Gymnasium env's observation space. Point-mass reaching: layout.observation_box (the
# anchors' box widened to hold the out-of-domain targets); tracking: the anchors' box; a
# skeleton: the hand's workspace box.
geometry_msgs/Point observation_min
geometry_msgs/Point observation_max
# True: the simulator runs tracking episodes (the target moves along a trajectory, given at
# step 0 in StepFeedback.reference; reward -distance / 1 mm, never terminal); false: reaching.
bool tracking
