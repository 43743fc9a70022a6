# Muscle excitations for one control step, from a controller to the simulator.
# header.stamp: time the excitation was computed; header.frame_id: unused (may be empty).
std_msgs/Header header
# Episode this excitation answers (lock-step mode; ignored in realtime mode).
uint32 episode
# Step index of the StepFeedback this excitation answers (lock-step mode).
uint32 step
# One excitation per muscle, dimensionless in [0, 1], in MuscleLayout.muscle_names order.
# Values outside [0, 1] are clipped; NaN/Inf or a wrong length rejects the whole message.
float32[] excitation
