"""How much of mu's gradient comes from each term, after some training (docs/RESULTS.md 2d).

    .venv/bin/python bench/diag_grad_share.py point2d_6 30000 [key=value ...]

Trains the shipped config (plus key=value overrides) in-process for the given env steps, then
prints the norm of the gradient on mu's parameters of the TD loss, of hindsight_bc times its
regression and of hindsight_model times the distal-teacher term, each averaged over 50 fresh
batches (autograd, the same terms as NAFAgent._pair_loss).
"""
from __future__ import annotations

import pathlib
import sys

import numpy as np
import torch

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))
torch.set_num_threads(1)

from bench_naf_speed import train_loop  # noqa: E402
from naf_agent_node.agent import NAFAgent, _mlp  # noqa: E402
from naf_agent_node.config import load_agent_config  # noqa: E402
from naf_agent_node.envutil import make_env  # noqa: E402


def main():
    env_id, steps = sys.argv[1], int(sys.argv[2])
    env = make_env(env_id)
    ag = NAFAgent.for_env(env, load_agent_config(None, sys.argv[3:]), seed=0)
    train_loop(env, ag, steps)
    c, d, n = ag.config, ag.obs_dim, ag.act_dim
    mu_params = list(ag.net.mu_weights) + list(ag.net.mu_biases)

    def norm(loss):
        g = torch.autograd.grad(loss, mu_params, allow_unused=True, retain_graph=True)
        return float(torch.sqrt(sum((x ** 2).sum() for x in g if x is not None)))

    rows = {'td': [], 'bc': [], 'distal': []}
    for _ in range(50):
        b = ag._buf_np[ag._srng.integers(0, ag.buffer_size, c.batch_size)]
        y = b[:, d + n] + np.float32(c.gamma) * b[:, d + n + 1] * ag.target_v(b[:, d + n + 2:])
        bt = torch.from_numpy(b)
        q = ag.q_terms(bt[:, :d], bt[:, d:d + n])[0]
        rows['td'].append(norm(torch.nn.functional.mse_loss(q, torch.from_numpy(y))))
        bc = torch.from_numpy(ag._bc_np[ag._srng.integers(0, ag.bc_size, c.batch_size)])
        s, a = bc[:, :d], bc[:, d:]
        mu = torch.sigmoid(ag.net.mu_forward(s) * c.mu_slope)
        rows['bc'].append(c.hindsight_bc * norm((mu - a).square().sum(1).mean()))
        if c.hindsight_model > 0:
            f = _mlp(mu, [w.detach() for w in ag.net.model_weights],
                     [w.detach() for w in ag.net.model_biases])
            rows['distal'].append(c.hindsight_model * norm((f - s).square().sum(1).mean()))
    print(env_id, steps, ' '.join(f'{k} {np.mean(v):.4g}' for k, v in rows.items() if v))


if __name__ == '__main__':
    main()
