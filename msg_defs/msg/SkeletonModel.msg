# A skeleton model (config/models/<name>.yaml, docs/SKELETON.md): rigid bodies on revolute joints,
# muscles as paths over the bones. Published once with transient-local QoS on skeleton_model
# by a simulator that runs a skeleton. header.frame_id: "world". SI units (m, kg, rad, N).
std_msgs/Header header
# Model name (lowercase), e.g. "arm2d_6"; the same as MuscleLayout.env_name.
string name
# 2: a planar model (everything moves in the plane y = 0; joints about +-y), 3: spatial.
uint8 dimension
# Gravity in frame world (m/s^2).
geometry_msgs/Vector3 gravity
# Rigid bodies in tree order (every parent before its children). The fixed ground, "world",
# is not listed.
SkeletonBody[] bodies
# Joints in the order of q: the order of sensor_msgs/JointState on joint_states.
SkeletonJoint[] joints
# Muscles in the order of MuscleLayout.muscle_names and of every excitation array.
SkeletonMuscle[] muscles
# The end effector: the point that reaches (StepFeedback.point_mass is its world position).
string end_effector_name
# Its body and its position in that body's frame (m).
string end_effector_body
geometry_msgs/Point end_effector_position
# Joint angles (rad, joint order) every episode starts from, at rest with zero excitation.
float64[] start_posture
# Joint-angle ranges (rad, joint order) the targets are drawn from: a target is the hand at
# joint angles uniform in [workspace_lower, workspace_upper].
float64[] workspace_lower
float64[] workspace_upper
