"""In-process NAF training on a Gymnasium env (no ROS).

    python -m naf_agent_node.train --env point2d_6 --steps 100000 --seed 0 \
        [--config config/agent.yaml] [--set key=value ...] [--run-dir DIR] [--resume CKPT] \
        [--eval-episodes 500] [--success-key KEY] [--distance-key KEY] [--no-plots] [--quiet]

``--env``: a Gymnasium env id, a layout YAML path or a layout name on $MUSCLE_NAF_LAYOUT_PATH
or in config/layouts (envutil.make_env). Without ``--config`` a tracking env (<layout>_track)
trains with config/agent_track.yaml, any other with config/agent.yaml; the config's
observation decides what a tracking env shows the agent (envutil.make_agent_env) and is stored
in the checkpoint. ``--steps`` is the TOTAL env-step budget (a resumed
run continues up to it). Writes to the run dir (default runs/<env>_s<seed>_<time>):
episodes.csv (one row per episode), checkpoints/ (periodic, every ``checkpoint_interval``
steps, at the next episode end), checkpoint_final.pt, eval.json (+ eval_distances.npy) and PNG
plots. The evaluation's ``metric`` (in eval.json and the JSON printed on stdout; one line on
stderr says it too) is 'tracking' for a tracking env (the error at every step), 'distance' for an env that reports
info[--distance-key] (the final one), else 'return' (with the env's own success rate either
way). A non-finite loss/action stops training with a
message and checkpoint_nonfinite.pt (weights from before the bad step); exit code 3.
Bad arguments or config: one line on stderr, exit code 2.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import pathlib
import sys
import time
from collections import deque

import numpy as np

from .config import ConfigError, load_agent_config, parse_overrides
from .evaluation import add_metric_options, metric_kwargs


class CliError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2
        raise CliError(message)


EPISODE_FIELDS = ['episode', 'total_steps', 'length', 'return', 'final_distance', 'success',
                  'threshold', 'sigma', 'loss', 'q', 'updates', 'wall_s']


class Trainer:
    """Runs agent + env through an EpisodeDriver, one update per env step; logs episodes."""

    def __init__(self, agent, env, run_dir=None, seed: int = 0, progress: bool = True,
                 checkpoint_interval: int | None = None, env_label: str = ''):
        from .envutil import get_success_threshold
        self.agent, self.env = agent, env
        self.run_dir = pathlib.Path(run_dir) if run_dir else None
        self.seed = seed
        self.progress = progress
        self.env_label = env_label
        self.ckpt_interval = agent.config.checkpoint_interval if checkpoint_interval is None \
            else checkpoint_interval
        self.recent_success = deque(maxlen=100)
        self.recent_dist = deque(maxlen=100)
        self.history: list[dict] = []
        self.env_threshold = get_success_threshold(env)
        agent.set_success_threshold(self.env_threshold)
        self._apply_threshold()

    def _apply_threshold(self):
        from .envutil import set_success_threshold
        thr = self.agent.success_threshold
        if thr is not None:
            set_success_threshold(self.env, thr)

    def _csv(self):
        if self.run_dir is None:
            return None, None
        path = self.run_dir / 'episodes.csv'
        new = not path.exists()
        f = open(path, 'a', newline='')
        w = csv.DictWriter(f, fieldnames=EPISODE_FIELDS)
        if new:
            w.writeheader()
        return f, w

    def checkpoint(self, name: str):
        if self.run_dir is None:
            return None
        return self.agent.save(self.run_dir / name)

    def run(self, total_steps: int) -> dict:
        from .agent import NonFiniteError
        from .episode import END, EpisodeDriver, StepReport
        agent, env = self.agent, self.env
        cfg = agent.config
        f, writer = self._csv()
        bar = None
        if self.progress:
            from tqdm import tqdm
            bar = tqdm(total=total_steps, initial=agent.total_steps, unit='step', smoothing=0.05,
                       dynamic_ncols=True, mininterval=1.0, desc=self.env_label or 'train')
        first_seed = self.seed + 1_000_003 * agent.episodes   # resumed runs: new targets
        obs, info = env.reset(seed=first_seed)
        env.action_space.seed(first_seed)
        losses, qs, n_upd_ep = 0.0, 0.0, 0
        next_ckpt = (agent.total_steps // self.ckpt_interval + 1) * self.ckpt_interval \
            if self.ckpt_interval else None
        t0 = time.perf_counter()
        last_bar = agent.total_steps
        # pipeline: the step's update starts before the env step and runs on the C++ kernel's
        # thread meanwhile; same results as act, step, observe, update (see
        # NAFAgent.update_begin)
        pipeline = cfg.pipeline
        begin, end, update, step = agent.update_begin, agent.update_end, agent.update, env.step
        hook = getattr(env.unwrapped, 'relabel', None) if cfg.hindsight else None
        path_hook = getattr(env.unwrapped, 'relabel_path', None) if cfg.hindsight else None
        if cfg.hindsight and not (callable(hook) or callable(path_hook)):
            raise ConfigError('hindsight=true needs an env with a relabel(info) or '
                              'relabel_path(infos) method (muscle_sim_node envs have one)')
        self.driver = driver = EpisodeDriver(agent, mode='train', seed=self.seed)
        if callable(path_hook):
            driver.configure(0, relabel_path=path_hook)
        elif hook is not None:
            def relabel(point_mass, step_index, goal=None, previous_point_mass=None):
                return hook({'point_mass': point_mass, 'step': step_index}, goal,
                            previous_point_mass)
            driver.configure(0, relabel)
        episode, k = 0, 0     # the driver's episode and step numbers
        driver.record(0, StepReport(episode, 0, obs, info.get('point_mass'), state=info))
        status = 'done'
        try:
            while agent.total_steps < total_steps:
                a = driver.act(0)
                started = pipeline and begin(steps_ahead=1)
                obs2, r, term, trunc, info = step(a)
                k += 1
                success = info.get('success')
                report = StepReport(episode, k, obs2, info.get('point_mass'), r, term, trunc,
                                    float(info['distance']) if 'distance' in info else math.nan,
                                    None if success is None else bool(success), info)
                # the step, its hindsight copies and, at the episode's end, its 'future'
                # copies (the episode buffer) and the next reset (the env) touch nothing the
                # update reads: with the pipeline they run while it runs; end_episode (the
                # back buffer, the target) waits for it
                done = driver.record(0, report) == END
                if done:
                    next_obs, next_info = env.reset()
                st = end() if started else update()
                if st is not None:
                    losses += st['loss']
                    qs += st['q']
                    n_upd_ep += 1
                if done:
                    ep = driver.end_episode(0)
                    self.recent_dist.append(ep.final_distance)
                    if ep.success is not None:
                        self.recent_success.append(ep.success)
                    row = {'episode': agent.episodes, 'total_steps': agent.total_steps,
                           'length': ep.steps, 'return': round(ep.total_reward, 6),
                           'final_distance': ep.final_distance,
                           'success': '' if ep.success is None else int(ep.success),
                           'threshold': agent.success_threshold if agent.success_threshold
                           is not None else self.env_threshold,
                           'sigma': round(agent.sigma(), 5),
                           'loss': losses / n_upd_ep if n_upd_ep else '',
                           'q': qs / n_upd_ep if n_upd_ep else '',
                           'updates': agent.updates,
                           'wall_s': round(time.perf_counter() - t0, 3)}
                    self.history.append(row)
                    if writer is not None:
                        writer.writerow(row)
                    self._apply_threshold()   # applies from the next step on
                    losses, qs, n_upd_ep = 0.0, 0.0, 0
                    episode, k = episode + 1, 0
                    driver.record(0, StepReport(episode, 0, next_obs, next_info.get('point_mass'),
                                                state=next_info))
                    if next_ckpt is not None and agent.total_steps >= next_ckpt:
                        self.checkpoint(f'checkpoints/step_{agent.total_steps:08d}.pt')
                        next_ckpt = (agent.total_steps // self.ckpt_interval + 1) * self.ckpt_interval
                        if f is not None:
                            f.flush()
                if bar is not None and agent.total_steps - last_bar >= cfg.log_interval:
                    bar.update(agent.total_steps - last_bar)
                    last_bar = agent.total_steps
                    bar.set_postfix(self.postfix(), refresh=False)
        except NonFiniteError as e:
            status = f'non-finite: {e}'
            self.checkpoint('checkpoint_nonfinite.pt')
            raise
        except KeyboardInterrupt:
            status = 'interrupted'
            self.checkpoint('checkpoint_interrupted.pt')
            raise
        finally:
            self._settle_update()
            driver.stop(0)
            if bar is not None:
                bar.update(agent.total_steps - last_bar)
                bar.set_postfix(self.postfix(), refresh=True)
                bar.close()
            if f is not None:
                f.close()
            self.wall = time.perf_counter() - t0
            self.status = status
        self.checkpoint('checkpoint_final.pt')
        return {'status': status, 'total_steps': agent.total_steps, 'episodes': agent.episodes,
                'updates': agent.updates, 'wall_s': self.wall}

    def _settle_update(self):
        """An update still in flight when the loop is left (an env error, Ctrl-C): collect
        it, so the agent takes updates again (a checkpoint taken before this waits for it by
        itself). A non-finite one left the weights unchanged; its error was already raised or
        is not the one to report."""
        from .agent import NonFiniteError
        try:
            self.agent.update_end()
        except NonFiniteError:
            pass

    def postfix(self) -> dict:
        from .envutil import distance_unit
        label, k = distance_unit(self.env)
        out = {}
        if self.recent_success:
            out['succ'] = f'{np.mean(self.recent_success):.2f}'
        if self.recent_dist:
            out['dist'] = f'{np.nanmean(self.recent_dist) * k:.3g}{"mm" if label == "mm" else ""}'
        if self.agent.success_threshold is not None:
            out['thr'] = f'{self.agent.success_threshold * k:.3g}'
        return out


def build_parser():
    p = _Parser(prog='python -m naf_agent_node.train', description=__doc__.split('\n\n')[0])
    p.add_argument('--env', required=True,
                   help='gymnasium env id (point2d_6, ..., or any Box env), layout YAML path or '
                        'layout name')
    p.add_argument('--steps', type=int, default=100_000, help='total env steps')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--config', default=None,
                   help='YAML config (default: config/agent.yaml; tracking envs '
                        'config/agent_track.yaml)')
    p.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                   help='override one config key (repeatable)')
    p.add_argument('--run-dir', default=None)
    p.add_argument('--resume', default=None, metavar='CKPT')
    p.add_argument('--eval-episodes', type=int, default=500)
    p.add_argument('--ood-episodes', type=int, default=50,
                   help='out-of-domain test episodes (0 = skip)')
    add_metric_options(p)
    p.add_argument('--no-plots', action='store_true')
    p.add_argument('--quiet', action='store_true', help='no progress bar')
    return p


def main(argv=None) -> int:
    try:
        args = build_parser().parse_args(argv)
        if args.steps < 1:
            raise CliError('--steps must be >= 1')
        if args.eval_episodes < 0:
            raise CliError('--eval-episodes must be >= 0')
        return _run(args)
    except (CliError, ConfigError) as e:
        print(f'naf_agent_node.train: error: {e}', file=sys.stderr)
        return 2


def _run(args) -> int:
    import torch
    from .agent import NAFAgent, NonFiniteError
    from .checkpoints import CheckpointError, read_checkpoint
    from .envutil import (EnvError, default_config_for, distance_unit, env_dims, env_label,
                          get_success_threshold, is_tracking_env, make_agent_env,
                          make_curriculum_env)
    from .evaluation import agent_policy, evaluate_agent, out_of_domain_test, summary_line

    try:
        if args.resume:
            try:
                st = read_checkpoint(args.resume)
                from .config import AgentConfig
                cfg = AgentConfig.from_json(st['config_json'])
                if args.config:
                    cfg = load_agent_config(args.config)
                cfg = parse_overrides(args.set, cfg)
            except CheckpointError as e:
                raise CliError(str(e)) from None
        else:
            cfg = load_agent_config(args.config or default_config_for(args.env), args.set)
        eval_env = make_agent_env(args.env, cfg)
        obs_dim, act_dim, _, _ = env_dims(eval_env)
        if args.resume:
            try:
                agent = NAFAgent.load(args.resume, config=cfg)
            except CheckpointError as e:
                raise CliError(str(e)) from None
            if (agent.obs_dim, agent.act_dim) != (obs_dim, act_dim):
                raise CliError(f'{args.resume}: checkpoint is for obs_dim={agent.obs_dim}, '
                               f'act_dim={agent.act_dim}; env {args.env} has {obs_dim}, '
                               f'{act_dim}')
        else:
            agent = NAFAgent.for_env(eval_env, cfg, seed=args.seed)
        torch.set_num_threads(cfg.num_threads)
        env = make_curriculum_env(args.env, cfg) if cfg.curriculum else \
            make_agent_env(args.env, cfg, training=True)
    except EnvError as e:
        raise CliError(str(e)) from None
    label = env_label(eval_env, args.env)
    run_dir = pathlib.Path(args.run_dir or
                           f'runs/{label}_s{args.seed}_{time.strftime("%Y%m%d-%H%M%S")}')
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / 'config.json').write_text(json.dumps(
        {'argv': sys.argv, 'env': args.env, 'seed': args.seed, 'steps': args.steps,
         'resume': args.resume, 'config': json.loads(cfg.to_json())}, indent=1))
    paper_threshold = get_success_threshold(eval_env)   # evaluation: the env's own d_thres
    trainer = Trainer(agent, env, run_dir, seed=args.seed, progress=not args.quiet,
                      env_label=label)
    try:
        info = trainer.run(args.steps)
    except NonFiniteError as e:
        print(f'naf_agent_node.train: stopped: {e}; checkpoint with the last good weights: '
              f'{run_dir / "checkpoint_nonfinite.pt"}', file=sys.stderr)
        return 3
    sps = (info['total_steps'] - (0 if not args.resume else 0)) / max(info['wall_s'], 1e-9)
    result = {'env': args.env, 'seed': args.seed, **info, 'run_dir': str(run_dir),
              'train_steps_per_s_this_process': sps,
              'final_success_threshold': agent.success_threshold}
    ev = None
    if args.eval_episodes:
        t = time.perf_counter()
        ev = evaluate_agent(agent, eval_env, episodes=args.eval_episodes, **metric_kwargs(args))
        result['eval'] = ev.summary(paper_threshold)
        if result['eval']['metric'] == 'distance':
            result['eval']['threshold'] = paper_threshold
            np.save(run_dir / 'eval_distances.npy', np.asarray(ev.final_distances))
        result['eval']['wall_s'] = time.perf_counter() - t
    if args.ood_episodes and is_tracking_env(eval_env):
        result['out_of_domain'] = {'skipped': 'a tracking env (the test sets reaching targets)'}
    elif args.ood_episodes:
        result['out_of_domain'] = out_of_domain_test(eval_env, agent_policy(agent),
                                                     episodes=args.ood_episodes)
    (run_dir / 'eval.json').write_text(json.dumps(result, indent=1))
    if not args.no_plots:
        from .plots import write_all
        write_all(run_dir, ev, eval_env, paper_threshold, title=label)
    print(json.dumps(result, indent=1))
    if ev is not None:
        print(summary_line(result['eval'], distance_unit(eval_env)), file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
