# The paper's 3D environment: 8 linear axial muscles from the corners of a cube of side 20 cm
# centred on the origin to a 1 g point mass that moves freely in space. Units: m, kg, N, s.
name: point3d_8
description: 8 muscles at the corners of a 20 cm cube (paper, 3D)
dimension: 3
anchors:
  cube: {side: 0.20}
muscle:
  model: linear
  max_force: 1.0
  passive_fraction: 0.1
  rest_length: 0.05
  max_length: 0.20
  damping: 0.0
mass: 0.001
point_damping: 0.1
initial_position: rest
reset_point_mass: true
control_period: 0.1
substep: auto
max_episode_steps: 200
success_threshold: 0.005
success_reward: 5.0
