# ROS 2 params file of muscle_sim_node for the point2d_24 environment.
#   ros2 run muscle_naf muscle_sim_node --ros-args --params-file config/point2d_24.yaml
# The layout itself (anchors, muscles, mass, threshold, ...) is config/layouts/point2d_24.yaml;
# a value of 0 here keeps the layout's own value. '/**' applies to the node in any namespace.
/**:
  ros__parameters:
    env: point2d_24
    mode: lockstep            # lockstep (training) | realtime (timer at the control rate)
    seed: 0                   # -1 draws a random seed
    control_period: 0.0       # s of simulated time per control step (0: layout's, 0.1 s)
    max_episode_steps: 0      # (0: layout's, 200)
    success_threshold: 0.0    # m (0: layout's, 0.005)
    reset_point_mass: layout  # layout | true | false
    feedback_timeout: 1.0     # s without a valid excitation before feedback is republished
    visualization_period: 0.1 # s between marker / pose messages (0: every step)
