# One point of a SkeletonMuscle's path.
# The body it is fixed to ("world": the ground).
string body
# A fixed point: its position in that body's frame (m). A wrap: the cylinder's centre there.
geometry_msgs/Point position
# 0: a fixed point (origin, via point, insertion). > 0: a wrapping cylinder of this radius (m)
# between the neighbouring points, its axis the plane's normal (y).
float64 wrap_radius
# A wrap: +1, going from the previous point to the next the path turns round the cylinder in
# the right-hand sense about +y; -1 the other way. 0 for a fixed point.
int8 wrap_side
