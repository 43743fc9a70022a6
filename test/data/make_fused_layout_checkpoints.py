"""Writes fused_layout_*.pt + fused_layout_expected.json: checkpoints in the one-matrix-per-
layer ("fused", block-diagonal) network layout that checkpoints had up to commit 9911a5c.

Run with that commit's code (git worktree add /tmp/old 9911a5c; PYTHONPATH=/tmp/old python
this_file.py); test_naf_agent.py loads them with the current code and compares mu before
and after one more update."""
import json
import pathlib
import sys

import numpy as np

from naf_agent_node.agent import NAFAgent
from naf_agent_node.config import AgentConfig

out = pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else pathlib.Path(__file__).parent)
cases = {
    'fused_layout_s': dict(hidden_mu=[8, 8], hidden_v=[4, 4], hidden_l=[4, 4], warmup_steps=10,
                           batch_size=8, buffer_capacity=300, episode_buffer_capacity=50,
                           hindsight=True, hindsight_bc=1.0, checkpoint_buffer=True),
    'fused_layout_as_avg': dict(hidden_mu=[6, 6], hidden_v=[3, 3], hidden_l=[5, 5],
                                l_input='as', policy_average=0.9, warmup_steps=10, batch_size=8,
                                buffer_capacity=300, episode_buffer_capacity=50,
                                hindsight_bc=0.0, checkpoint_buffer=True),
}
probe = np.array([[0.01, -0.02], [-0.03, 0.04], [0.0, 0.0]], np.float32)
expected = {}
for name, kw in cases.items():
    ag = NAFAgent(2, 3, AgentConfig(**kw), seed=3, action_low=0.0, action_high=1.0,
                  obs_low=[-0.05, -0.05], obs_high=[0.05, 0.05])
    rng = np.random.default_rng(0)
    for i in range(120):
        o = rng.uniform(-0.05, 0.05, 2)
        a = ag.act(o, True)
        ag.observe(o, a, float(rng.choice([-1.0, 5.0])), o, False)
        ag.observe_relabelled(o, a, 5.0, o, True)
        if kw['hindsight_bc'] > 0:
            ag.observe_achieved(o, a)
        ag.update()
        if i % 20 == 19:
            ag.end_episode()
    ag.save(out / f'{name}.pt')
    mu0 = [ag.mu(p).tolist() for p in probe]
    ag.update()
    expected[name] = {'config': kw, 'probe': probe.tolist(), 'mu': mu0,
                      'mu_after_update': [ag.mu(p).tolist() for p in probe],
                      'greedy_after_update': [ag.mu(p, averaged=True).tolist() for p in probe],
                      'target_v_after_update': ag.target_v(ag.normalize_obs(probe)).tolist()}
(out / 'fused_layout_expected.json').write_text(json.dumps(expected, indent=1))
