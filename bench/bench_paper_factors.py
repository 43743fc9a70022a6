"""The paper's agent against the paper's figure: one factor of the setup changed at a time.

    .venv/bin/python bench/bench_paper_factors.py [--env point2d_6] [--seed 0] [--steps 100000]
        [--factors baseline obs_scaled ...] [--out runs/bench_results/paper_factors.json]

Each run trains config/agent_paper.yaml in-process (naf_agent_node.train.Trainer) with one
change, then evaluates 500 episodes with noise off; all runs of one call use the same
evaluation targets (one seeded stream). The factors are what differs, or may differ, between
this project's task and the authors' (../shared/reference/original_implementation.md):

  baseline       the paper's agent on the project's task
  obs_scaled     targets scaled to [-1, 1] (the authors observed cm-like units, up to ~4)
  no_reset       the point mass stays where it is between episodes (the authors' model)
  period_0.2     0.2 s of simulated time per step (the authors slept 0.1-0.3 s of wall time)
  targets_orig   the authors' target sampler: radius uniform in [0, 41.1 mm), angle in
                 [0, pi) (more targets near the centre; a half disc), for training and test
  reward_no_1/t  +1 instead of +1/t for a step that reduces the distance
  d_thres_10mm   success within 10 mm instead of 5 mm (reward, termination and evaluation)
  l_softplus     L's diagonal softplus(x) + eps instead of the authors' exp(x) + eps
  l_softplus+obs_scaled   both

Reported per run: RMSE of the final distances (this project's figure), their mean and
median, the success rate, and the RMSE over the successful episodes only.
"""
from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

EVAL_SEED = 10_000


def original_targets(rng, dimension: int):
    """The authors' sampler (2D: the x-z plane): r ~ U[0, 4.11 units), angles ~ U[0, pi)."""
    r = rng.uniform(0.0, 0.0411)
    if dimension == 2:
        a = rng.uniform(0.0, math.pi)
        return np.array([r * math.cos(a), 0.0, r * math.sin(a)])
    theta, phi = rng.uniform(0.0, math.pi, size=2)
    return r * np.array([math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi),
                         math.cos(theta)])


def make(env_id: str, factor: str):
    import gymnasium as gym
    from naf_agent_node.envutil import make_env
    overrides = {'no_reset': {'reset_point_mass': False},
                 'period_0.2': {'control_period': 0.2},
                 'd_thres_10mm': {'success_threshold': 0.01}}.get(factor, {})
    env = make_env(env_id, **overrides)
    if factor == 'targets_orig':
        class OriginalTargets(gym.Wrapper):
            def reset(self, *, seed=None, options=None):
                if seed is not None:
                    self.sampler = np.random.default_rng(seed)
                target = original_targets(self.sampler, self.env.unwrapped.layout.dimension)
                return self.env.reset(seed=seed, options={**(options or {}), 'target': target})
        env = OriginalTargets(env)
        env.sampler = np.random.default_rng(0)
    if factor == 'reward_no_1/t':
        class NoOneOverT(gym.Wrapper):
            def step(self, action):
                obs, r, term, trunc, info = self.env.step(action)
                return obs, (1.0 if 0.0 < r < 1.0 else r), term, trunc, info
        env = NoOneOverT(env)
    return env


def evaluate(agent, env, episodes: int):
    """Final distances and successes over `episodes` episodes (one seeded stream)."""
    distances, successes = [], []
    obs, info = env.reset(seed=EVAL_SEED)
    for ep in range(episodes):
        if ep:
            obs, info = env.reset()
        while True:
            obs, _, term, trunc, info = env.step(agent.act(obs, explore=False))
            if term or trunc:
                break
        distances.append(float(info['distance']))
        successes.append(bool(term))
    d = np.asarray(distances) * 1000
    ok = np.asarray(successes)
    return {'rmse_mm': float(np.sqrt(np.mean(d ** 2))), 'mean_mm': float(d.mean()),
            'median_mm': float(np.median(d)), 'success_rate': float(ok.mean()),
            'rmse_successes_mm': float(np.sqrt(np.mean(d[ok] ** 2))) if ok.any() else None}


def run(env_id: str, factor: str, seed: int, steps: int, episodes: int) -> dict:
    import torch
    from naf_agent_node.agent import NAFAgent
    from naf_agent_node.config import load_agent_config
    from naf_agent_node.train import Trainer
    sets = {'obs_scaled': ['obs_normalize=true'], 'l_softplus': ['l_diag=softplus'],
            'l_softplus+obs_scaled': ['l_diag=softplus', 'obs_normalize=true']}.get(factor, [])
    cfg = load_agent_config(str(ROOT / 'config' / 'agent_paper.yaml'), sets)
    torch.set_num_threads(cfg.num_threads)
    env, eval_env = make(env_id, factor), make(env_id, factor)
    agent = NAFAgent.for_env(eval_env, cfg, seed=seed)
    t = time.perf_counter()
    Trainer(agent, env, None, seed=seed, progress=False, checkpoint_interval=0).run(steps)
    out = {'factor': factor, 'env': env_id, 'seed': seed, 'steps': steps,
           'train_wall_s': time.perf_counter() - t, **evaluate(agent, eval_env, episodes)}
    print(json.dumps(out), flush=True)
    return out


FACTORS = ['baseline', 'obs_scaled', 'no_reset', 'period_0.2', 'targets_orig', 'reward_no_1/t',
           'd_thres_10mm', 'l_softplus', 'l_softplus+obs_scaled']


def main():
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--env', default='point2d_6')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--steps', type=int, default=100_000)
    p.add_argument('--episodes', type=int, default=500)
    p.add_argument('--factors', nargs='+', default=FACTORS, choices=FACTORS)
    p.add_argument('--out', default=None)
    args = p.parse_args()
    rows = [run(args.env, f, args.seed, args.steps, args.episodes) for f in args.factors]
    print(f'{"factor":16s} {"RMSE mm":>8s} {"mean":>6s} {"median":>6s} {"success":>8s} '
          f'{"RMSE ok":>8s}')
    for r in rows:
        ok = r['rmse_successes_mm']
        print(f'{r["factor"]:16s} {r["rmse_mm"]:8.2f} {r["mean_mm"]:6.2f} {r["median_mm"]:6.2f} '
              f'{r["success_rate"]:8.3f} {"-" if ok is None else f"{ok:8.2f}":>8s}')
    if args.out:
        pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        pathlib.Path(args.out).write_text(json.dumps(rows, indent=1))


if __name__ == '__main__':
    main()
