"""naf_agent_node package: the NAF learner (ROS-free core) and its ROS node (node.py).

Core, no ROS imports:
  - config.py     AgentConfig, load_agent_config(path=None, overrides=()), ConfigError
                  (config/agent.yaml: all hyper-parameters, sections flattened)
  - agent.py      NAFAgent(obs_dim, act_dim, config, seed, action_low, action_high,
                  obs_low, obs_high) or NAFAgent.for_env(env, config, seed):
                  act / observe / observe_relabelled / end_episode / discard_episode /
                  update / update_begin + update_end / save / load / load_state;
                  NonFiniteError, CheckpointError
  - kernel.py     the C++ update kernel of backward: cpp (csrc/naf_update.cpp): build, bind
  - hindsight.py  FutureRelabeller: hindsight 'future' copies at an episode's end
  - evaluation.py summarize_final_distances, run_episodes, evaluate_agent, out_of_domain_test
  - envutil.py    gym env creation, the d_thres curriculum hook (get/set_success_threshold)
  - train.py      python -m naf_agent_node.train --env point2d_6 --steps 100000 --seed 0
  - evaluate.py   python -m naf_agent_node.evaluate --checkpoint CKPT --env point2d_6
  - plots.py      learning curve, error histogram, trajectories (PNG)
"""
