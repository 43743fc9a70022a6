#!/usr/bin/env python3
"""A tracking agent's learning curve: its error on fixed curves every `--chunk` steps.

    .venv/bin/python bench/bench_tracking_curve.py [--env point2d_6] [--seed 0] [--steps 200000]
        [--chunk 40000] [--set key=value ...]

Trains a NAF tracker in-process on `<env>_track` (the config the env id selects,
config/agent_track.yaml, plus --set) and, after every chunk, prints one JSON line: the RMSE (mm)
on bench_tracking.py's first two curves of the env (point2d_6: the 0.5 s circle and
figure-8), and the root mean square and the worst of the RMSEs on 8 random curves of the
training distribution drawn with seeds 50000..50007 (a validation set training never sees).
Each chunk is one `Trainer.run`, so a run's episodes differ from one uninterrupted run of the
same seed (bench_tracking.py's). For comparing configs at equal steps. No ROS.
"""
import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..'))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--env', default='point2d_6')
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--steps', type=int, default=200_000)
    ap.add_argument('--chunk', type=int, default=40_000)
    ap.add_argument('--set', action='append', default=[], metavar='KEY=VALUE')
    args = ap.parse_args()
    import numpy as np
    from bench_tracking import CASES, Policy, make_trainer
    from muscle_sim_node.cmc import run_tracking
    from muscle_sim_node.trajectories import parse_spec
    agent, env, trainer = make_trainer(args.env + '_track', args.seed, overrides=args.set)
    task = env.unwrapped.task
    tests = [parse_spec(s, domain=task.domain, period=task.period) for s in CASES[args.env][:2]]
    vals = [task.random_trajectory(np.random.default_rng(50000 + i)) for i in range(8)]
    policy = Policy(agent, env)
    t0 = time.time()
    while agent.total_steps < args.steps:
        trainer.run(min(args.steps, agent.total_steps + args.chunk))
        test = [run_tracking(task, policy, t).rmse * 1e3 for t in tests]
        val = [run_tracking(task, policy, t).rmse * 1e3 for t in vals]
        print(json.dumps({'seed': args.seed, 'step': agent.total_steps,
                          'test': [round(x, 3) for x in test],
                          'val_rms': round(float(np.sqrt(np.mean(np.square(val)))), 3),
                          'val_max': round(max(val), 3), 'wall': round(time.time() - t0)}),
              flush=True)
    env.close()


if __name__ == '__main__':
    main()
