#!/usr/bin/env python3
"""Learning on the skeleton arm: NAF (the shipped config/agent.yaml), the static-optimisation
floor and SAC side by side, on the same evaluation targets; one table.

    .venv/bin/python bench/bench_arm_learning.py [--env arm2d_6] [--steps 100000] [--seed 0]
        [--eval-episodes 200] [--algos naf,static,sac] [--naf-run-dir DIR] [--out FILE.json]

- naf: `python -m naf_agent_node.train --env ENV --steps N --seed S --eval-episodes E
  --run-dir DIR --quiet` (the shipped config, no --set), its eval.json read back. With
  --naf-run-dir pointing at a finished run of that command, the run is read, not repeated.
- static: the static-optimisation baseline (muscle_sim_node/skeleton/static_opt.py, default
  stability margin) as the policy, its excitation held the whole episode: no learning, the
  floor a target-only policy that holds one excitation per episode can reach.
- sac: Stable-Baselines3 SAC with its defaults (MlpPolicy, one gradient step per env step), the
  observation box mapped to [-1, 1] as NAF does inside (as bench/bench_naf_paper.py --algo
  sac), N env steps; then evaluated noise off.

Every evaluation: E episodes, reset(seed=10000 + i), as the trainer's own evaluation
(naf_agent_node.evaluation.evaluate_agent), so the three see the same targets; the metric is
the final distance (info['distance']) and success within the model's d_thres. A model file
other than the shipped one: put it as <env>.yaml in a directory and set MUSCLE_NAF_MODEL_PATH
(inherited by the trainer). Results as JSON in --out (default runs/bench_results/
arm_learning_<env>_s<seed>.json). Wall times depend on the machine's load. No ROS.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

EVAL_SEED = 10_000


def _evaluate(env, policy, episodes):
    from naf_agent_node.evaluation import run_episodes
    ev = run_episodes(env, policy, episodes, seed=EVAL_SEED)
    return ev.summary(env.unwrapped.success_threshold)


def run_naf(args):
    run_dir = pathlib.Path(args.naf_run_dir or f'/tmp/bench_arm_learning_{args.env}_s{args.seed}')
    cmd = [sys.executable, '-m', 'naf_agent_node.train', '--env', args.env, '--steps',
           str(args.steps), '--seed', str(args.seed), '--eval-episodes', str(args.eval_episodes),
           '--run-dir', str(run_dir), '--quiet']
    t = time.perf_counter()
    if not (args.naf_run_dir and (run_dir / 'eval.json').exists()):
        subprocess.run(cmd, cwd=ROOT, check=True)
    wall = time.perf_counter() - t
    res = json.loads((run_dir / 'eval.json').read_text())
    ev = res['eval']
    return {'command': ' '.join(cmd[1:]), 'run_dir': str(run_dir), 'eval': ev,
            'train_steps_per_s': res.get('train_steps_per_s_this_process'),
            'wall_s': res.get('wall_s', wall)}     # the run's training wall (eval.json)


def run_static(args, env):
    from muscle_sim_node.skeleton.static_opt import ArmStaticOptimization
    t = time.perf_counter()
    so = ArmStaticOptimization(env.unwrapped.model)
    held = {}

    def policy(obs):       # one solve per episode: the observation (the target) is constant
        key = np.asarray(obs, dtype=np.float32).tobytes()
        if key not in held:
            held.clear()
            held[key] = so(obs)
        return held[key]
    ev = _evaluate(env, policy, args.eval_episodes)
    return {'eval': ev, 'wall_s': time.perf_counter() - t,
            'policy': f'static optimisation, stability margin {so.stability_margin} N m/rad'}


def run_sac(args, env, eval_env):
    import gymnasium as gym
    import stable_baselines3 as sb3
    import torch
    torch.set_num_threads(1)
    lo, hi = env.observation_space.low, env.observation_space.high
    centre, half = 0.5 * (hi + lo), 0.5 * (hi - lo)
    model = sb3.SAC('MlpPolicy', gym.wrappers.RescaleObservation(env, -1.0, 1.0),
                    seed=args.seed, verbose=0, device='cpu')
    t = time.perf_counter()
    model.learn(total_timesteps=args.steps)
    wall = time.perf_counter() - t

    def policy(obs):
        return model.predict((np.asarray(obs) - centre) / half, deterministic=True)[0]
    return {'eval': _evaluate(eval_env, policy, args.eval_episodes), 'wall_s': wall,
            'train_steps_per_s': args.steps / max(wall, 1e-9), 'sb3_version': sb3.__version__,
            'hyper_parameters': 'SB3 defaults, observations rescaled to [-1, 1]'}


def table(results: dict, steps: int) -> str:
    rows = [f"{'algo':<8} {'steps':>7} {'RMSE mm':>8} {'mean mm':>8} {'max mm':>8} "
            f"{'success':>8} {'mean len':>8} {'wall s':>7}"]
    for algo, r in results.items():
        ev = r['eval']
        wall = r.get('wall_s')
        rows.append(f"{algo:<8} {0 if algo == 'static' else steps:>7} {ev['rmse'] * 1e3:>8.2f} "
                    f"{ev['mean'] * 1e3:>8.2f} {ev['max'] * 1e3:>8.2f} "
                    f"{ev['success_rate']:>8.3f} {ev.get('mean_length', float('nan')):>8.1f} "
                    f"{'-' if wall is None else f'{wall:.0f}':>7}")
    return '\n'.join(rows)


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--env', default='arm2d_6')
    ap.add_argument('--steps', type=int, default=100_000)
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--eval-episodes', type=int, default=200)
    ap.add_argument('--algos', default='naf,static,sac')
    ap.add_argument('--naf-run-dir', default=None)
    ap.add_argument('--out', default=None)
    args = ap.parse_args()
    algos = [a for a in args.algos.split(',') if a]
    bad = set(algos) - {'naf', 'static', 'sac'}
    if bad:
        ap.error(f'unknown --algos {sorted(bad)} (naf, static, sac)')
    import gymnasium as gym
    import muscle_sim_node.envs  # noqa: F401  (registers arm2d_6)
    results = {}
    for algo in algos:
        if algo == 'naf':
            results[algo] = run_naf(args)
        elif algo == 'static':
            results[algo] = run_static(args, gym.make(args.env))
        else:
            results[algo] = run_sac(args, gym.make(args.env), gym.make(args.env))
        print(f'{algo}: ' + json.dumps({k: v for k, v in results[algo]['eval'].items()
                                        if k in ('rmse', 'mean', 'success_rate')}), flush=True)
    env = gym.make(args.env).unwrapped
    m = env.model
    head = (f'{args.env}: control period {m.control_period * 1e3:g} ms, max {m.max_episode_steps}'
            f' steps, d_thres {m.success_threshold * 1e3:g} mm, seed {args.seed}, '
            f'{args.eval_episodes} evaluation episodes (reset seeds {EVAL_SEED}..)')
    if os.environ.get('MUSCLE_NAF_MODEL_PATH'):
        head += f", MUSCLE_NAF_MODEL_PATH={os.environ['MUSCLE_NAF_MODEL_PATH']}"
    text = head + '\n' + table(results, args.steps)
    print(text)
    out = pathlib.Path(args.out or ROOT / 'runs' / 'bench_results' /
                       f'arm_learning_{args.env}_s{args.seed}.json')
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({'header': head, 'table': text, 'results': results,
                               'command': ' '.join(sys.argv)}, indent=1))


if __name__ == '__main__':
    main()
