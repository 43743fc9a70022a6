# NAF agent hyper-parameters, shipped: ONE set for every environment (the paper did the same).
# The paper's agent is config/agent_paper.yaml; docs/RESULTS.md has a table of what differs
# and what each difference buys: observations scaled to [-1, 1], hindsight relabelling
# ('final' + 4 'future' copies per step), a linear lr decay, a regression of mu onto
# (achieved position, excitation) pairs (hindsight_bc), a 128-wide mu, a quieter late OU
# noise, and mu trained through a forward model learned from the same pairs (hindsight_model),
# also on the targets the model predicts at the domain's edge (hindsight_model_edge).
# The update runs in C++ (backward: cpp) and, in the in-process trainer, on its own thread
# while the env steps (pipeline: true); backward: autograd is the same maths through autograd.
# Read by `python -m naf_agent_node.train` and by the ROS agent node (naf_agent_node).
# Sections are for reading only: they are flattened, so every key is unique across them.
# Override from the command line: --set key=value (e.g. --set lr=0.001 --set hidden_mu=[64,64]).
# Unknown keys, wrong types or out-of-range values are refused with a one-line message.
network:
  hidden_mu: [128, 128]     # mu(s): 2 hidden ReLU layers (paper: 32 wide; >2 layers did not
                            # converge). 128 wide: measured to help once hindsight_bc is on
                            # (docs/RESULTS.md); costs speed (--set 'hidden_mu=[32,32]')
  hidden_v: [32, 32]        # V(s)
  hidden_l: [32, 32]        # L(s); V and L need the same number of layers (fused)
  mu_slope: 0.1             # m of the reduced-slope logistic 1/(1+exp(-m x)) on mu's output
  l_diag: softplus          # softplus | exp : strictly positive diagonal of L (+ l_diag_eps)
  l_diag_eps: 1.0e-4
  obs_normalize: true       # map the observation box to [-1, 1] before the networks (targets
                            # are in m, |s| <= 0.05: unscaled, the nets barely see them)
learning:
  lr: 0.01                  # Adam (paper)
  lr_end: 0.0005            # > 0: linear decay lr -> lr_end over lr_decay_steps updates (0 = off;
                            # the paper's constant 0.01: --set lr_end=0)
  lr_decay_steps: 100000
  adam_eps: 1.0e-8
  gamma: 0.99               # (paper)
  batch_size: 32
  warmup_steps: 200
  backward: cpp             # cpp: objective.py's gradients by hand + Adam in C++ (ATen), GIL
                            # released; built on first use (tools/setup.sh does it), falls back
                            # to autograd with a warning where it cannot be built | autograd:
                            # the specification differentiated by autograd (slower)
replay:                     # dual buffer: episode buffer -> back buffer at episode end
  hindsight: true           # store each step twice: as played, and relabelled with the point
                            # mass's end position as the target (a success: reward omega,
                            # terminal). Training only; the policy still sees just the target.
  hindsight_future: 4       # + 4 copies per step relabelled with positions reached later in the
                            # episode (HER 'future', k = 4), scored by the paper's reward
  hindsight_bc: 1.0         # > 0: also regress mu onto (achieved position, action) pairs with
                            # this weight (behaviour cloning of hindsight 'final' labels, one
                            # pair per env step, a ring of buffer_capacity pairs). 0 = off
  hindsight_model: 1000.0   # > 0: a forward model f(a) -> achieved observation is fitted to
                            # the same pairs, and mu is also trained to minimise
                            # ||f(mu(s)) - s||^2 with this weight (a 'distal teacher', Jordan &
                            # Rumelhart 1992): a landing error, blind to the redundant
                            # directions in which the pair labels disagree; on the pairs' and
                            # the replay batch's observations. 0 = off. At 1000
                            # this term dominates mu's gradient (docs/RESULTS.md); the
                            # NAF-only figures are one --set away (hindsight_model=0)
  hidden_model: [128, 128]  # f's hidden ReLU layers
  hindsight_model_edge: 32  # + the distal teacher on 32 targets per update that f predicts for
                            # excitations mostly at 0 or 1: the domain's edge, where targets
                            # beyond it land (observe_reachable) and which targets drawn inside
                            # it never show mu. 0 or hindsight_model 0 = off (docs/RESULTS.md
                            # sections 2.8 and 5)
  hindsight_model_edge_bound: 0.9   # each such excitation at 0 or 1 with this probability
  buffer_capacity: 50000
  episode_buffer_capacity: 5000
exploration:                # Ornstein-Uhlenbeck noise on mu's output, reset every episode
  ou_theta: 0.35
  ou_mu: 0.0
  ou_sigma_start: 0.35
  ou_sigma_end: 0.02        # paper 0.05; 0.02 over 50k steps measured better on all four envs
  ou_anneal_steps: 50000    # (docs/RESULTS.md): quieter late data = more consistent
                            # hindsight_bc pairs. Linear annealing over this many env steps
  ou_dt: 0.1
targets:
  observe_reachable: true   # a target beyond the motion domain is shown to the agent as the
                            # domain's closest point (where P can at best come to rest; the
                            # target itself inside the domain, so training on the paper's
                            # targets is unchanged). Reward and success stay the target's.
                            # docs/RESULTS.md section 5 (the paper's unseen scenario)
  out_of_domain_share: 0.0  # share of training targets beyond the domain (section 5)
curriculum:                 # d_thres curriculum (paper's discussion): the env applies it
  curriculum: false         # on: shrink d_thres x0.8 when 90 % of 100 episodes succeed
  curriculum_initial_threshold: 0.0   # 0 = start from the env's own threshold
  curriculum_window: 100
  curriculum_success_rate: 0.9
  curriculum_factor: 0.8
  curriculum_min_threshold: 0.0005   # m (0.5 mm)
run:
  checkpoint_interval: 10000
  checkpoint_buffer: true   # store the back buffer in checkpoints (exact resume)
  pipeline: true            # in-process trainer: start each update before the env step; with
                            # backward cpp it runs on the other core meanwhile. Same results
                            # (test_naf_kernel.py); the ROS node updates in its own callbacks
  num_threads: 1
  flush_denormal: true      # updates compute with denormal floats (|x| < 1.2e-38) flushed
                            # to zero (torch.set_flush_denormal), the calling thread's mode
                            # restored after. Why: Adam's second moments of near-dead weights
                            # decay into denormals, which x86 computes ~100x slower (the fused
                            # Adam step: ~170 instead of ~20 us, docs/RESULTS.md)
  log_interval: 250
