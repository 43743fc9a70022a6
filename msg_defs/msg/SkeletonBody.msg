# One rigid body of a SkeletonModel.
# Lowercase name; the URDF link of the same name (robot_description).
string name
# Mass (kg, > 0).
float64 mass
# Centre of mass in the body frame (m).
geometry_msgs/Point center_of_mass
# Principal moments of inertia about the centre of mass, body axes (kg m^2).
geometry_msgs/Vector3 inertia
# The shape drawn (the URDF visual): "" (none), "capsule", "cylinder", "box" or "sphere".
string shape
# Its dimensions (m): capsule, cylinder [length, radius]; box [sx, sy, sz]; sphere [radius].
float64[] shape_dimensions
# capsule, cylinder: the body axis the shape lies along, "x", "y" or "z"; else "".
string shape_axis
