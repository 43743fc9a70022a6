#!/usr/bin/env python3
"""Benchmark of the in-process simulator: control steps per second of each environment.

    .venv/bin/python bench/bench_sim.py [--steps 3000] [--envs point2d_6 ...] [--profile 15]

For each environment: a MuscleEnv (gymnasium API) runs `--steps` control steps with random
excitations (pre-drawn, so the RNG is not timed), resetting at episode ends; the best of
`--repeats` timed runs is reported (wall clock, and per CPU second of this process) with the
physics substeps per control step and the implied substeps/s. `--profile N` adds a cProfile top-N (by own time) for each environment.
No ROS is imported. Run it on an otherwise idle machine: the figures scale with the CPU share.
"""
import argparse
import cProfile
import io
import os
import pstats
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..'))

from muscle_sim_node.envs import make_env  # noqa: E402
from muscle_sim_node.layout import PAPER_ENVS  # noqa: E402

TARGETS = {'point2d_6': 2000, 'point2d_24': 1000}


def run(env, actions):
    episodes = 0
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset()
            episodes += 1
    return episodes


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--envs', nargs='+', default=list(PAPER_ENVS))
    ap.add_argument('--steps', type=int, default=3000)
    ap.add_argument('--repeats', type=int, default=3)
    ap.add_argument('--profile', type=int, default=0, metavar='N')
    ap.add_argument('--seed', type=int, default=0)
    args = ap.parse_args()

    rows = []
    profiles = {}
    for name in args.envs:
        t0 = time.perf_counter()
        env = make_env(name)
        startup = time.perf_counter() - t0
        rng = np.random.default_rng(args.seed)
        actions = rng.uniform(0, 1, (args.steps, env.action_space.shape[0])).astype(np.float32)
        env.reset(seed=args.seed)
        run(env, actions[:200])                       # warm-up
        best = best_cpu = float('inf')
        for _ in range(args.repeats):
            t, c = time.perf_counter(), time.process_time()
            run(env, actions)
            best = min(best, time.perf_counter() - t)
            best_cpu = min(best_cpu, time.process_time() - c)
        world = env.task.world
        rate = args.steps / best
        rows.append((name, env.action_space.shape[0], world.substep * 1e3,
                     world.substeps_per_control, rate, args.steps / best_cpu,
                     rate * world.substeps_per_control, startup, TARGETS.get(name)))
        if args.profile:
            prof = cProfile.Profile()
            prof.runcall(run, env, actions)
            out = io.StringIO()
            pstats.Stats(prof, stream=out).sort_stats('tottime').print_stats(args.profile)
            profiles[name] = out.getvalue()
        env.close()

    print(f'steps per run {args.steps}, best of {args.repeats}, random excitations, '
          f'cpu count {os.cpu_count()}, load {os.getloadavg()[0]:.2f}')
    print(f'{"env":<12} {"N":>3} {"substep ms":>10} {"substeps":>8} {"steps/s":>9} '
          f'{"steps/cpu-s":>11} {"substeps/s":>10} {"startup s":>9} {"target":>7}  verdict')
    for name, n, h, k, rate, cpu_rate, sub, startup, target in rows:
        verdict = '' if target is None else ('ok' if rate >= target else 'MISS (wall)')
        print(f'{name:<12} {n:>3} {h:>10.3f} {k:>8d} {rate:>9.0f} {cpu_rate:>11.0f} {sub:>10.0f} '
              f'{startup:>9.2f} {target or "-":>7}  {verdict}')
    print('steps/s: wall clock; steps/cpu-s: per CPU second of this process (what an idle core '
          'would give, roughly, when the machine is shared)')
    for name, text in profiles.items():
        print(f'\n--- cProfile {name} (top {args.profile} by own time) ---')
        print(text.split('\n', 4)[-1] if 'Ordered by' in text else text)


if __name__ == '__main__':
    main()
