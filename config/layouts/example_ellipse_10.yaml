# A user-defined layout, no code needed: 10 muscles on an ellipse (semi-axes 12 cm along x and
# 8 cm along z) in the x-z plane, with stronger muscles on the long axis. Load it with
# muscle_sim_node.envs.make_env('example_ellipse_10') or make_env('/path/to/this.yaml'), or
# run the ROS node with env:=example_ellipse_10.
name: example_ellipse_10
description: 10 muscles on a 12 cm x 8 cm ellipse (user example)
dimension: 2
anchors:
  ellipse: {count: 10, radius_x: 0.12, radius_z: 0.08}
muscle_names: [top, top_right, right_upper, right_lower, bottom_right,
               bottom, bottom_left, left_lower, left_upper, top_left]
muscle:
  model: linear
  max_force: 1.0
  passive_fraction: 0.1
  rest_length: 0.04
  max_length: 0.20
muscles:                 # per-muscle overrides (one mapping per anchor, {} keeps the defaults)
  - {}
  - {}
  - {max_force: 1.5}
  - {max_force: 1.5}
  - {}
  - {}
  - {}
  - {max_force: 1.5}
  - {max_force: 1.5}
  - {}
mass: 0.001
point_damping: 0.1
control_period: 0.1
max_episode_steps: 200
success_threshold: 0.005
success_reward: 5.0
