# NAF agent hyper-parameters for trajectory tracking (<layout>_track envs): what
# `python -m naf_agent_node.train --env point2d_6_track` uses when no --config is given.
# Same keys as config/agent.yaml (every key not set here takes the built-in default of
# naf_agent_node/config.py, not agent.yaml's). docs/TRACKING.md has what each choice measured.
network:
  hidden_mu: [128, 128]
  hidden_v: [32, 32]
  hidden_l: [32, 32]
  mu_slope: 0.1
  l_diag: softplus
  obs_normalize: true
observation:
  observation: [errors, point_mass, velocity, activations]   # muscle_sim_node/tracking_obs.py
  lookahead: 5
learning:
  lr: 0.003                 # the reaching agent's 0.01 is too coarse for tracking: 3-6x the
  lr_end: 0.00003           # error at 200k steps (docs/TRACKING.md); linear decay over the budget
  lr_decay_steps: 200000
  gamma: 0.9                # a step's consequences last a few control periods, not an episode
  batch_size: 32
  warmup_steps: 200
  backward: cpp
replay:
  hindsight: false          # true: each tracking episode is also relabelled with the path P took
                            # as the reference (TrackingEnv.relabel_path), one (observation,
                            # excitation) pair per step for hindsight_bc; measured worse on
                            # both seeds (docs/TRACKING.md): off
  hindsight_bc: 0.0         # with hindsight: the weight of the regression onto those pairs (1.0)
  hindsight_future: 0       # (reaching only: 'future' target points)
  hindsight_model: 0.0      # (reaching only: f(a) -> a target point)
  buffer_capacity: 100000
  episode_buffer_capacity: 5000
exploration:
  ou_theta: 0.7             # noise correlated over ~14 control periods (0.35: ~29): a lower
                            # error on each of four seeds (docs/TRACKING.md)
  ou_sigma_start: 0.35
  ou_sigma_end: 0.02
  ou_anneal_steps: 100000
  ou_dt: 0.1
run:
  checkpoint_interval: 50000
  checkpoint_buffer: false
  pipeline: true
  num_threads: 1
  log_interval: 1000
