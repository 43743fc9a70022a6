"""Evaluate a NAF checkpoint on a Gymnasium env, noise off.

    python -m naf_agent_node.evaluate --checkpoint CKPT --env point2d_6 [--episodes 500]
        [--seed 10000] [--ood-episodes 50] [--out-dir DIR] [--threshold D]
        [--success-key KEY] [--distance-key KEY]

--env: a Gymnasium env id, a layout YAML path or a layout name (envutil.make_env); a tracking
env is made with the checkpoint's observation (envutil.make_agent_env). Prints a JSON summary
on stdout: its ``metric`` is 'tracking' (the error at every step) for a tracking env,
'distance' (final-distance RMSE, mean, median, p95, success rate) for an env that reports
info[--distance-key], else 'return'; the env's own
success rate (info[--success-key]) and the mean return either way; the out-of-domain gap. One
line on stderr says the same for people. Bad arguments, env or checkpoint: one line on stderr,
exit code 2.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

from .evaluation import add_metric_options, metric_kwargs


class CliError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise CliError(message)


def main(argv=None) -> int:
    p = _Parser(prog='python -m naf_agent_node.evaluate')
    p.add_argument('--checkpoint', required=True)
    p.add_argument('--env', required=True,
                   help='gymnasium env id, layout YAML path or layout name')
    p.add_argument('--episodes', type=int, default=500)
    p.add_argument('--seed', type=int, default=10_000)
    p.add_argument('--ood-episodes', type=int, default=0)
    p.add_argument('--threshold', type=float, default=None,
                   help='success threshold for the summary (default: the env\'s own)')
    p.add_argument('--out-dir', default=None, help='write eval.json and PNG plots here')
    add_metric_options(p)
    try:
        args = p.parse_args(argv)
        if args.episodes < 1:
            raise CliError('--episodes must be >= 1')
        import torch
        from .agent import CheckpointError, NAFAgent
        from .envutil import (EnvError, distance_unit, env_dims, get_success_threshold,
                              is_tracking_env, make_agent_env)
        from .evaluation import agent_policy, evaluate_agent, out_of_domain_test, summary_line
        try:
            agent = NAFAgent.load(args.checkpoint)
        except CheckpointError as e:
            raise CliError(str(e)) from None
        torch.set_num_threads(agent.config.num_threads)
        try:
            env = make_agent_env(args.env, agent.config)   # the checkpoint's observation
        except EnvError as e:
            raise CliError(str(e)) from None
        obs_dim, act_dim, _, _ = env_dims(env)
        if (obs_dim, act_dim) != (agent.obs_dim, agent.act_dim):
            raise CliError(f'{args.checkpoint}: agent has obs_dim={agent.obs_dim}, '
                           f'act_dim={agent.act_dim}; env {args.env} has {obs_dim}, {act_dim}')
    except CliError as e:
        print(f'naf_agent_node.evaluate: error: {e}', file=sys.stderr)
        return 2
    thr = args.threshold if args.threshold is not None else get_success_threshold(env)
    ev = evaluate_agent(agent, env, episodes=args.episodes, seed=args.seed,
                        **metric_kwargs(args))
    summary = ev.summary(thr)
    if summary['metric'] == 'distance':
        summary['threshold'] = thr
    out = {'checkpoint': args.checkpoint, 'env': args.env, 'total_steps': agent.total_steps,
           'eval': summary}
    unit = distance_unit(env)
    if args.ood_episodes and is_tracking_env(env):
        out['out_of_domain'] = {'skipped': 'a tracking env (the test sets reaching targets)'}
    elif args.ood_episodes:
        out['out_of_domain'] = out_of_domain_test(env, agent_policy(agent), args.ood_episodes)
    if args.out_dir:
        d = pathlib.Path(args.out_dir)
        d.mkdir(parents=True, exist_ok=True)
        (d / 'eval.json').write_text(json.dumps(out, indent=1))
        from .plots import error_histogram, trajectories
        from .envutil import anchors_of
        if ev.path_errors:
            error_histogram(np.concatenate(ev.path_errors), d / 'error_histogram.png', unit,
                            None, args.env, what=('tracking error', 'steps'))
        elif ev.final_distances:
            np.save(d / 'eval_distances.npy', np.asarray(ev.final_distances))
            error_histogram(ev.final_distances, d / 'error_histogram.png', unit, thr, args.env)
        if ev.trajectories:
            trajectories(ev.trajectories, ev.targets, d / 'trajectories.png', anchors_of(env),
                         unit, args.env)
    print(json.dumps(out, indent=1))
    print(summary_line(summary, unit), file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
