# One joint of a SkeletonModel; the URDF joint of the same name (robot_description).
string name
# "revolute" (the only type).
string type
# Parent body ("world" for the ground) and child body.
string parent
string child
# The joint (= the child frame's origin) in the parent's frame (m); at angle 0 the child
# frame is parallel to the parent's.
geometry_msgs/Point origin
# Rotation axis (unit) in the joint (child) frame; a positive angle turns right-handed about it.
geometry_msgs/Vector3 axis
# Joint limits (rad), lower < upper.
float64 lower
float64 upper
# Viscous joint damping (N m s/rad).
float64 damping
