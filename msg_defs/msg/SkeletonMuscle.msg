# One muscle of a SkeletonModel: its law and its path over the bones.
string name
# Muscle law: "linear" or "thelen2003" (muscle_sim_node/muscles.py).
string model
# Maximum isometric force (N).
float64 max_force
# The path: origin, via points and wrapping cylinders, insertion, in order.
SkeletonPathPoint[] path
