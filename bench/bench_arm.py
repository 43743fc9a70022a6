#!/usr/bin/env python3
"""Benchmark: in-process control steps per second of the skeleton env arm2d_6, with the
point-mass env point2d_6 beside it in the same run, random excitations.

    .venv/bin/python bench/bench_arm.py [--steps 3000] [--repeats 3] [--envs arm2d_6 point2d_6]
                                        [--profile 15]

Each env (gymnasium.make, unwrapped: no wrapper overhead) runs --steps control steps with
pre-drawn uniform random excitations in [0, 1], resetting at episode ends; the best of --repeats
timed runs is reported (wall clock and per CPU second of this process), with the physics
substeps per control step. Target for arm2d_6: >= 2000 control steps/s. No ROS is imported.
The figures scale with the CPU share: run it on an otherwise idle machine.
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

import gymnasium as gym  # noqa: E402

import muscle_sim_node.envs  # noqa: E402,F401  (registers point2d_6 and arm2d_6)

TARGETS = {'arm2d_6': 2000, 'point2d_6': 2000}


def run(env, actions):
    episodes = 0
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset()
            episodes += 1
    return episodes


def substeps_of(env):
    world = env.task.world
    return world.substeps_per_control, world.substep


def main():
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--steps', type=int, default=3000)
    ap.add_argument('--repeats', type=int, default=3)
    ap.add_argument('--envs', nargs='+', default=['arm2d_6', 'point2d_6'])
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--profile', type=int, default=0, help='cProfile top-N per env (0: off)')
    args = ap.parse_args()
    print(f'{"env":<10} {"steps/s":>9} {"per CPU s":>9} {"substeps":>8} {"substep ms":>10} '
          f'{"substeps/s":>10} {"target":>7}')
    for name in args.envs:
        env = gym.make(name).unwrapped
        rng = np.random.default_rng(args.seed)
        actions = rng.uniform(0.0, 1.0, size=(args.steps, env.action_space.shape[0])
                              ).astype(np.float32)
        env.reset(seed=args.seed)
        run(env, actions[:200])                                  # warm-up
        best, best_cpu = 0.0, 0.0
        for _ in range(args.repeats):
            env.reset(seed=args.seed)
            t0, c0 = time.perf_counter(), time.process_time()
            run(env, actions)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            best = max(best, args.steps / wall)
            best_cpu = max(best_cpu, args.steps / max(cpu, 1e-9))
        n_sub, h = substeps_of(env)
        target = TARGETS.get(name)
        verdict = '' if target is None else (f'>= {target}' if best >= target else f'< {target}!')
        print(f'{name:<10} {best:>9.0f} {best_cpu:>9.0f} {n_sub:>8d} {h * 1e3:>10.3f} '
              f'{best * n_sub:>10.0f} {verdict:>7}')
        if args.profile:
            prof = cProfile.Profile()
            env.reset(seed=args.seed)
            prof.runcall(run, env, actions)
            out = io.StringIO()
            pstats.Stats(prof, stream=out).sort_stats('tottime').print_stats(args.profile)
            print(out.getvalue())
        env.close()


if __name__ == '__main__':
    main()
