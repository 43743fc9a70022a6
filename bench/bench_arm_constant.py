#!/usr/bin/env python3
"""Does a skeleton model settle under a held excitation? (What a reaching policy that sees
only the target relies on: its excitation is constant within an episode.)

    .venv/bin/python bench/bench_arm_constant.py [--model arm2d_6] [--trials 200] [--seed 0]

Each trial draws excitations uniform in [0, 1]^N, holds them from the start posture for one
episode (max_episode_steps control steps), and measures how far the hand moves in the last
second: 'settled' below 0.1 mm. Also reports how many ended on a joint limit (within 1 mrad).
No ROS.
"""
import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..'))


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--model', default='arm2d_6')
    ap.add_argument('--trials', type=int, default=200)
    ap.add_argument('--seed', type=int, default=0)
    args = ap.parse_args()
    from muscle_sim_node.skeleton.env import ArmEnv
    env = ArmEnv(args.model)
    m = env.task.model
    lo = np.array([j.lower for j in m.joints])
    hi = np.array([j.upper for j in m.joints])
    last = max(1, int(round(1.0 / m.control_period)))
    rng = np.random.default_rng(args.seed)
    moved, at_limit = [], 0
    for trial in range(args.trials):
        u = rng.uniform(0.0, 1.0, m.num_muscles)
        env.reset(seed=trial)
        path = []
        for _ in range(m.max_episode_steps):
            _, _, term, trunc, info = env.step(u)
            path.append(info['point_mass'])
            if term or trunc:
                break
        path = np.asarray(path[-last:])
        moved.append(float(np.max(np.linalg.norm(path - path[-1], axis=1))))
        q = info['joint_angles']
        at_limit += bool(np.any(np.minimum(q - lo, hi - q) < 1e-3))
    moved = np.asarray(moved) * 1e3
    print(f'{args.model}: {args.trials} held random excitations, {m.max_episode_steps} steps of '
          f'{m.control_period * 1e3:g} ms each: settled (hand moved < 0.1 mm in the last 1 s) '
          f'{np.mean(moved < 0.1):.1%}; moved > 10 mm in the last 1 s {np.mean(moved > 10):.1%} '
          f'(median {np.median(moved):.3g} mm, max {moved.max():.3g} mm); ended on a joint '
          f'limit {at_limit / args.trials:.1%}')
    env.close()


if __name__ == '__main__':
    main()
