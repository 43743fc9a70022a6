"""naf_agent_node: the NAF learner, ROS-free (its ROS node is muscle_naf/agent_node.py).

  - agent.py       NAFAgent, the façade: act / observe / observe_relabelled / observe_achieved /
                   end_episode / discard_episode / update / update_begin + update_end /
                   save / load; the parts it is made of:
  - networks.py    mu, V|L, the forward model
  - objective.py   the loss, one readable autograd specification
  - replay.py      the dual buffer, episode buffers per stream
  - exploration.py OU noise, sigma and lr schedules
  - optimiser.py   masked fused Adam, the non-finite guard (NonFiniteError)
  - curriculum.py  the d_thres curriculum
  - checkpoints.py atomic save, validated load, rotation, fallback (CheckpointError)
  - agent_state.py what a checkpoint holds, and its restore into an agent
  - kernel.py      the C++ update of backward: cpp (csrc/naf_update.cpp): build, bind
  - config.py      AgentConfig, load_agent_config (config/agent.yaml, config/agent_paper.yaml)
  - episode.py     the episode driver shared by the trainer and the agent node
  - hindsight.py   hindsight 'future' copies at an episode's end
  - train.py       python -m naf_agent_node.train --env point2d_6 --steps 100000 --seed 0
  - evaluate.py    python -m naf_agent_node.evaluate --checkpoint CKPT --env point2d_6
  - evaluation.py, envutil.py, plots.py: evaluation statistics, env helpers, plots
"""
