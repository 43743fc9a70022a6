#!/usr/bin/env python3
"""Tracking agents against the tracking baselines, side by side in one run.

    .venv/bin/python bench/bench_tracking.py [--envs point2d_6 point3d_8 ...] [--seeds 0 1]
        [--steps 200000] [--config FILE] [--set key=value ...] [--json out.json]

For every env and seed: trains a NAF tracker in-process on `<env>_track` (random smooth curves,
the config the env id selects, config/agent_track.yaml, unless --config) and reports its
training speed (env steps/s of the whole run, updates included). Then, on the same trajectories
(10 ms control, activation dynamics on, every curve from rest with a 0.2 s ramp): the agent
(noise off), static optimisation per waypoint, computed muscle control with the textbook
(central-difference) reference, and CMC with the simulator's own differences (the 'plant'
upper bound, muscle_sim_node.cmc). Curves: the ones in bench_tracking_baselines.py at 0.5 s
laps, and shapes the training generator never makes (a square with corners, a 3-petal rose).
arm2d_6 (arm2d_6_track, the hand): 5 cm curves at 2-4 s laps, static optimisation the only
baseline.
Prints RMSE / max error (mm) / lag (ms) per method; --json writes every row. No ROS.
"""
import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..'))

CASES = {
    'point2d_6': ['circle:radius=0.02,lap=0.5,laps=4', 'figure8:size=0.02,lap=0.5,laps=4',
                  'square:size=0.02,lap=1,laps=2', 'rose:size=0.02,lap=2,k=3'],
    'point3d_8': ['circle:radius=0.03,lap=0.5,laps=4,tilt=30', 'trefoil:size=0.03,lap=2,laps=2',
                  'square:size=0.02,lap=1,laps=2,tilt=30'],
    'point2d_14': ['circle:radius=0.02,lap=0.5,laps=4', 'figure8:size=0.02,lap=0.5,laps=4'],
    'point2d_24': ['circle:radius=0.02,lap=0.5,laps=4', 'figure8:size=0.02,lap=0.5,laps=4'],
    # the arm's hand: curves of an arm's scale (its workspace is ~50 cm wide), around the hand
    # at the start posture; static optimisation is its only baseline (CMC is the point mass's)
    'arm2d_6': ['circle:radius=0.05,lap=2,laps=2', 'figure8:size=0.05,lap=2,laps=2',
                'square:size=0.05,lap=4', 'rose:size=0.05,lap=4,k=3'],
}
UNSEEN = ('square', 'rose')


def make_trainer(env_name, seed, config=None, overrides=()):
    """(agent, env, trainer): a fresh agent on `env_name` with the config the env id selects
    (or `config`) and the overrides, and the in-process trainer that runs them."""
    import torch
    from naf_agent_node.agent import NAFAgent
    from naf_agent_node.config import load_agent_config
    from naf_agent_node.envutil import default_config_for, make_agent_env
    from naf_agent_node.train import Trainer
    cfg = load_agent_config(config or default_config_for(env_name), overrides)
    torch.set_num_threads(cfg.num_threads)
    env = make_agent_env(env_name, cfg)
    agent = NAFAgent.for_env(env, cfg, seed=seed)
    return agent, env, Trainer(agent, env, None, seed=seed, progress=False)


def train(env_name, seed, steps, config, overrides):
    agent, env, trainer = make_trainer(env_name, seed, config, overrides)
    t = time.perf_counter()
    trainer.run(steps)
    wall = time.perf_counter() - t
    return agent, env, steps / wall


class Policy:
    """The agent as a run_tracking controller on its own env's observation."""

    def __init__(self, agent, env):
        self.agent, self.env = agent, env.unwrapped

    def __call__(self, task):
        return self.agent.act(self.env.observation(), explore=False)


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--envs', nargs='+', default=['point2d_6'], choices=list(CASES))
    ap.add_argument('--seeds', nargs='+', type=int, default=[0, 1])
    ap.add_argument('--steps', type=int, default=200_000)
    ap.add_argument('--config', default=None)
    ap.add_argument('--set', action='append', default=[], metavar='KEY=VALUE')
    ap.add_argument('--json', default=None)
    args = ap.parse_args()
    from muscle_sim_node.cmc import ComputedMuscleControl, StaticTracker, run_tracking
    from muscle_sim_node.trajectories import parse_spec
    rows = []
    print(f"{'env':<11} {'seed':>4} {'trajectory':<44} {'method':<22} {'rmse mm':>8} "
          f"{'max mm':>8} {'lag ms':>7}", flush=True)
    for name in args.envs:
        for seed in args.seeds:
            agent, env, sps = train(f'{name}_track', seed, args.steps, args.config, args.set)
            print(f'{name:<11} {seed:>4} trained {args.steps} steps at {sps:.0f} steps/s',
                  flush=True)
            rows.append({'env': name, 'seed': seed, 'steps': args.steps,
                         'train_steps_per_s': sps})
            task = env.unwrapped.task
            for spec in CASES[name]:
                traj = parse_spec(spec, domain=task.domain, period=task.period)
                methods = {'agent': Policy(agent, env), 'static_opt': StaticTracker()}
                if hasattr(task, 'layout'):           # a point mass (not a skeleton)
                    methods.update(cmc_textbook=ComputedMuscleControl(reference='central'),
                                   cmc_plant=ComputedMuscleControl())
                for method, ctrl in methods.items():
                    if method != 'agent' and seed != args.seeds[0]:
                        continue          # the baselines are deterministic: once per env
                    run = run_tracking(task, ctrl, traj, name=method)
                    r = {'env': name, 'seed': seed, 'trajectory': spec, 'method': method,
                         'unseen': spec.split(':')[0] in UNSEEN,
                         'rmse_mm': run.rmse * 1e3, 'max_error_mm': run.max_error * 1e3,
                         'lag_ms': run.mean_lag * 1e3}
                    rows.append(r)
                    print(f"{name:<11} {seed:>4} {spec:<44} {method:<22} {r['rmse_mm']:>8.4f} "
                          f"{r['max_error_mm']:>8.4f} {r['lag_ms']:>7.1f}", flush=True)
            env.close()
    if args.json:
        with open(args.json, 'w') as f:
            json.dump({'argv': sys.argv, 'rows': rows}, f, indent=1)


if __name__ == '__main__':
    main()
