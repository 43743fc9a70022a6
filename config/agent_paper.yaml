# The paper's agent (Abdi et al.), as the paper and its authors' code define it: the values of
# ../shared/reference/paper.tex, and of the original code (original_implementation.md) where
# the paper does not give them. config/agent.yaml is the shipped agent; docs/RESULTS.md has
# a table of what differs and why.
#   python -m naf_agent_node.train --env point2d_6 --config config/agent_paper.yaml
# Where the two sources disagree, the paper's text is followed: L(s) from the state (the code
# fed [a, s]) and a linear V (the code's ReLU on V cannot represent the reward's -1).
# L's diagonal is the code's exp(x) + eps (the paper: "diagonal terms squared").
network:
  hidden_mu: [32, 32]       # Dense 32 ReLU x2, then n outputs through the logistic
  hidden_v: [32, 32]
  hidden_l: [32, 32]        # (the code: 3 layers; V and L are fused, so they share a depth)
  mu_slope: 0.1             # reduced-slope logistic, m = 0.1
  l_diag: exp
  l_diag_eps: 1.0e-4
  obs_normalize: false      # the target in metres, as observed
learning:
  lr: 0.01                  # Adam, constant
  lr_end: 0.0
  lr_decay_steps: 100000
  adam_eps: 1.0e-8
  gamma: 0.99
  batch_size: 32
  warmup_steps: 200
  backward: cpp             # the update's implementation only: the same maths as autograd
replay:                     # dual buffer: 5,000-row episode buffer -> 50,000-row back buffer
  hindsight: false
  hindsight_future: 0
  hindsight_bc: 0.0
  hindsight_model: 0.0
  hidden_model: [128, 128]  # (unused without hindsight_model)
  buffer_capacity: 50000
  episode_buffer_capacity: 5000
exploration:                # Ornstein-Uhlenbeck, re-initialised each episode
  ou_theta: 0.35
  ou_mu: 0.0
  ou_sigma_start: 0.35
  ou_sigma_end: 0.05
  ou_anneal_steps: 100000
  ou_dt: 0.1
curriculum:
  curriculum: false
  curriculum_initial_threshold: 0.0
  curriculum_window: 100
  curriculum_success_rate: 0.9
  curriculum_factor: 0.8
  curriculum_min_threshold: 0.0005
run:
  checkpoint_interval: 10000
  checkpoint_buffer: true
  pipeline: true
  num_threads: 1
  flush_denormal: true
  log_interval: 250
