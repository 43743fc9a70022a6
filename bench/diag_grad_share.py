"""How much of mu's gradient comes from each term, after some training (docs/RESULTS.md 2d).

    .venv/bin/python bench/diag_grad_share.py point2d_6 30000 [key=value ...]

Trains the shipped config (plus key=value overrides) in-process for the given env steps, then
prints the norm of the gradient on mu's parameters of the TD loss, of hindsight_bc times its
regression and of hindsight_model times the distal-teacher term, each averaged over 50 fresh
batches (autograd on the terms of naf_agent_node/objective.py; the pair terms only when the
pair ring holds a batch).
"""
from __future__ import annotations

import argparse
import pathlib
import sys

import numpy as np
import torch

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))
torch.set_num_threads(1)

from bench_naf_speed import train_loop  # noqa: E402
from naf_agent_node import objective  # noqa: E402
from naf_agent_node.agent import NAFAgent  # noqa: E402
from naf_agent_node.config import load_agent_config  # noqa: E402
from naf_agent_node.envutil import make_env  # noqa: E402
from naf_agent_node.networks import mlp  # noqa: E402


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('env', help='env id, e.g. point2d_6')
    p.add_argument('steps', type=int, help='env steps to train first')
    p.add_argument('overrides', nargs='*', metavar='KEY=VALUE',
                   help='overrides of the shipped config/agent.yaml')
    args = p.parse_args(argv)
    env_id, steps = args.env, args.steps
    env = make_env(env_id)
    ag = NAFAgent.for_env(env, load_agent_config(None, args.overrides), seed=0)
    train_loop(env, ag, steps)
    c, d = ag.config, ag.obs_dim
    net, back, pairs = ag.net, ag.replay.back, ag.replay.back_pairs
    mu_params = list(net.mu_weights) + list(net.mu_biases)
    low = torch.from_numpy(ag.action_low)
    scale = torch.from_numpy(ag.action_high - ag.action_low)
    frozen = ([w.detach() for w in net.model_weights], [b.detach() for b in net.model_biases])
    rng = np.random.default_rng(0)

    def norm(loss):
        g = torch.autograd.grad(loss, mu_params, allow_unused=True, retain_graph=True)
        return float(torch.sqrt(sum((x ** 2).sum() for x in g if x is not None)))

    rows = {'td': [], 'bc': [], 'distal': []}
    for _ in range(50):
        batch = back.data[torch.from_numpy(rng.integers(0, back.size, c.batch_size))]
        terms = objective.losses(net, ag.target, batch, None, c, low, scale)
        rows['td'].append(norm(terms.td))
        if pairs.size < c.batch_size:
            continue
        pb = pairs.data[torch.from_numpy(rng.integers(0, pairs.size, c.batch_size))]
        s_p, a_p = pb[:, :d], pb[:, d:]
        mu_p = objective.logistic(net.mu_forward(s_p), c)
        rows['bc'].append(c.hindsight_bc * norm((mu_p - a_p).square().sum(1).mean()))
        if c.hindsight_model > 0:   # on the pairs' and the replay batch's observations
            s = batch[:, :d]
            mu = objective.logistic(net.mu_forward(s), c)
            teacher = sum((mlp(m, *frozen) - obs).square().sum(1).mean()
                          for m, obs in ((mu_p, s_p), (mu, s)))
            rows['distal'].append(c.hindsight_model * norm(teacher))
    print(env_id, steps, ' '.join(f'{k} {np.mean(v):.4g}' for k, v in rows.items() if v))


if __name__ == '__main__':
    main()
