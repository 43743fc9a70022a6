# The 6-muscle planar layout with Hill-type muscles (Thelen 2003, rigid tendon, force-length
# only) instead of the linear axial ones: T = F_max (a f_L(l/l_opt) + f_PE(l/l_opt)).
# With l_opt = 8 cm the passive muscles (l = 10 cm at the centre) are slightly stretched.
name: example_thelen_6
description: 6 Thelen-2003 muscles on a 10 cm circle (model example)
dimension: 2
anchors:
  ring: {count: 6, radius: 0.10}
muscle:
  model: thelen2003
  max_force: 1.0
  optimal_length: 0.08
  damping: 0.0
mass: 0.001
point_damping: 0.1
control_period: 0.1
max_episode_steps: 200
success_threshold: 0.005
success_reward: 5.0
