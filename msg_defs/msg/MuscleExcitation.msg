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
# Who sends it: a controller id (naf_agent_node: its node name and a token drawn at start-up).
# A simulator obeys one controller at a time: the first that sends, until it has been silent
# for the simulator's claim_timeout. Empty: untagged, obeyed only by a simulator started with
# accept_untagged:=true (like excitation_array).
string controller
# d_thres (m) the controller asks for from the next episode on (its curriculum); 0 keeps the
# current one. Values outside (0, 1] are refused (the excitation still applies).
float64 success_threshold
# Share of the next episodes' sampled targets the controller asks to lie beyond the motion
# domain (its training distribution; muscle_sim_node.task.MuscleTask.sample_target), in [0, 1);
# 0: the paper's targets, all inside (what an evaluating controller asks for). Other values are
# refused (the excitation still applies); a tracking or skeleton simulator refuses any > 0.
float64 out_of_domain_share
