# The paper's 24-muscle planar environment (Abdi et al., Fig. 2): 24 linear axial muscles from
# anchors on a circle of radius 10 cm in the x-z plane (angles 2*pi*i/24) to a 1 g point mass
# that moves in the plane y = 0. Units: m, kg, N, s.
name: point2d_24
description: 24 muscles on a 10 cm circle in the x-z plane (paper, 2D)
dimension: 2
anchors:
  ring: {count: 24, radius: 0.10}
muscle:
  model: linear          # ArtiSynth LinearAxialMuscle
  max_force: 1.0         # F_max (N)
  passive_fraction: 0.1  # p_f: max passive force 0.1 N
  rest_length: 0.05      # l_0: zero-force length (m)
  max_length: 0.20       # l_max (m)
  damping: 0.0           # d_m (N s/m)
mass: 0.001              # kg
point_damping: 0.1       # N s/m
initial_position: rest   # the zero-excitation equilibrium (the centre)
reset_point_mass: true   # P returns to rest at each new episode (see docs/SIMULATION.md)
control_period: 0.1      # s of simulated time per control step
substep: auto            # from the layout's stiffness bound (docs/SIMULATION.md)
max_episode_steps: 200
success_threshold: 0.005 # d_thres (m), the original code's 0.5 cm
success_reward: 5.0      # omega
