"""Track a trajectory with a NAF checkpoint or a baseline controller, and compare them.

    python -m naf_agent_node.track --env point2d_6_track --trajectory FILE.csv|SPEC
        [--checkpoint CKPT [--lead N]] [--baseline static_opt|cmc] [--out DIR]
        [--control-period S]

--env: a tracking env id (``<layout>_track``, muscle_sim_node.envs, or a skeleton model's,
``arm2d_6_track``: the hand is the tracked point, and only static_opt is its baseline: CMC is
written for the point mass). --trajectory: a 't,x,y,z'
CSV file (trajectories.load_csv, resampled to the control period), a rosbag2 bag (folder or
.mcap/.db3 file) with a PoseStamped or PointStamped stream in frame world, ``BAG[:TOPIC]``
(trajectory_bag.load_bag: header stamps give the times), or a spec string
(trajectories.parse_spec, e.g. 'circle:radius=0.02,lap=0.5', 'figure8:size=0.02,lap=0.5');
either way checked against the layout's motion domain (points more than 2 mm outside it are
refused). --control-period: s (default: the env's, 10 ms).

--checkpoint: the agent (noise off) is the tracker. A checkpoint whose config observes the
target only (observation [target]: every reaching agent) runs feed-forward: at step k it
observes only the target r_{k+lead} (default lead 0: r_k, the current target; lead 1:
r_{k+1}, the target the step is scored against, as the static-optimisation baseline uses),
clipped to its own observation box; P is never reset along the way. Any other checkpoint
observes the tracking env made with its config's observation components and lookahead
(muscle_sim_node.tracking_obs). Both baselines (static_opt, cmc) run on the
same trajectory for comparison. --baseline X (no checkpoint): that baseline alone.

Outputs in --out (default runs/track/<env>-<time>):
  summary.json    rmse, max_error (m), mean_lag (s) of the main method; the same per baseline
                  under 'baselines'; env, trajectory, control_period, steps, method, ...
  track.csv       the main method, one row per step (row 0: the reset): t, target_x/y/z,
                  achieved_x/y/z, e_<muscle>..., a_<muscle>..., f_<muscle>... (excitations,
                  activations, forces in N); with a checkpoint also track_static_opt.csv and
                  track_cmc.csv
  path.png, error.png, excitation.png   path over target (x-z plane; 3D projected), error over
                  time, excitation heat-map (muscles x time) of the main method
stdout: one summary line (RMSE in mm per method). Bad input (arguments, env, trajectory,
checkpoint): one line 'track: error: ...' on stderr, exit code 2.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import pathlib
import sys
import time

import numpy as np

PROG = 'track'
BASELINES = ('static_opt', 'cmc')


class CliError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise CliError(message)


def _one_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


def _quiet_import_pybullet():
    """Import pybullet with fds 1 and 2 pointed at /dev/null: its C code prints a build-time
    banner on import, which would break the one-line error contract."""
    if 'pybullet' in sys.modules:
        return
    sys.stdout.flush()
    sys.stderr.flush()
    saved = []
    try:
        null = os.open(os.devnull, os.O_WRONLY)
        for fd in (1, 2):
            saved.append((fd, os.dup(fd)))
            os.dup2(null, fd)
        os.close(null)
    except OSError:
        pass
    try:
        import pybullet  # noqa: F401
    except ImportError:
        pass
    finally:
        for fd, old in saved:
            os.dup2(old, fd)
            os.close(old)


def _parse(argv):
    p = _Parser(prog='python -m naf_agent_node.track',
                description='Track a trajectory with a NAF checkpoint or a baseline.')
    p.add_argument('--env', required=True, help='tracking env id, e.g. point2d_6_track')
    p.add_argument('--trajectory', required=True,
                   help="a 't,x,y,z' CSV file, a bag BAG[:TOPIC] or a spec string")
    p.add_argument('--checkpoint', default=None, help='NAF checkpoint to run as the tracker')
    p.add_argument('--baseline', default=None, choices=BASELINES,
                   help='run this baseline alone (no checkpoint)')
    p.add_argument('--out', default=None, help='output directory')
    p.add_argument('--control-period', type=float, default=None, help='s (default: the env\'s)')
    p.add_argument('--lead', type=int, default=0,
                   help='reaching checkpoints: observe r_{k+lead} at step k (default 0)')
    args = p.parse_args(argv)
    if (args.checkpoint is None) == (args.baseline is None):
        raise CliError('give either --checkpoint (agent plus both baselines) or --baseline X')
    if args.control_period is not None and not (math.isfinite(args.control_period)
                                                and args.control_period > 0):
        raise CliError(f'--control-period must be a finite number > 0, got {args.control_period}')
    if args.lead < 0:
        raise CliError(f'--lead must be >= 0, got {args.lead}')
    return args


def _make_env(name: str, control_period, agent=None):
    """The tracking env; for an agent that observes more than the target, made with its config's
    observation components and lookahead (stored in the checkpoint)."""
    from .envutil import EnvError, is_tracking_env, make_env
    kw = {} if control_period is None else {'control_period': control_period}
    if agent is not None and list(agent.config.observation) != ['target']:
        kw.update(observation=list(agent.config.observation), lookahead=agent.config.lookahead)
    try:
        env = make_env(name, **kw)
    except EnvError as e:
        raise CliError(_one_line(e)) from None
    except Exception as e:  # noqa: BLE001 - the env's own validation (layout, period)
        raise CliError(f'cannot make env {name!r}: {_one_line(e)}') from None
    if not is_tracking_env(env):
        env.close()
        raise CliError(f'env {name!r} is not a tracking env (use <layout>_track, e.g. '
                       f'point2d_6_track, or arm2d_6_track)')
    return env


def baselines_for(task) -> tuple:
    """The baselines a tracking task has: both for a point mass, static_opt for a skeleton."""
    return BASELINES if hasattr(task, 'layout') else ('static_opt',)


def _trajectory_kind(text: str) -> str:
    from muscle_sim_node.trajectory_bag import is_bag
    if is_bag(text) or is_bag(text.rpartition(':')[0]):
        return 'bag'
    return 'file' if os.path.isfile(text) else 'spec'


def _load_trajectory(text: str, task):
    from muscle_sim_node.trajectories import load_csv, parse_spec
    from muscle_sim_node.trajectory_bag import is_bag, load_bag
    try:
        bag, _, topic = text.rpartition(':') if not is_bag(text) else (text, '', '')
        if is_bag(bag):
            return load_bag(bag, topic or None, period=task.period, domain=task.domain)
        if os.path.isfile(text) or text.lower().endswith('.csv'):
            return load_csv(text, period=task.period, domain=task.domain)
        return parse_spec(text, domain=task.domain, period=task.period)
    except (ValueError, TypeError) as e:      # TrajectoryError is a ValueError
        raise CliError(_one_line(e)) from None


class AgentTracker:
    """A NAF agent as a tracking controller (task -> excitation), noise off."""

    def __init__(self, agent, env, lead: int = 0):
        self.agent, self.env, self.lead = agent, env.unwrapped, int(lead)
        self.feed_forward = list(agent.config.observation) == ['target']
        self.name = 'agent (feed-forward)' if self.feed_forward else 'agent'
        if self.feed_forward and agent.obs_low is not None:
            self._box = (np.asarray(agent.obs_low, np.float64),
                         np.asarray(agent.obs_high, np.float64))
        else:
            self._box = None

    def observation(self, task) -> np.ndarray:
        if not self.feed_forward:
            return self.env.observation()
        r = task.targets[min(task.step_index + self.lead, task.num_steps)]
        if self._box is not None:
            r = np.clip(r, *self._box)
        return np.asarray(r, np.float32)

    def __call__(self, task) -> np.ndarray:
        return np.asarray(self.agent.act(self.observation(task), explore=False), np.float64)


def _load_agent(path: str):
    from .agent import NAFAgent
    if not os.path.isfile(path):
        raise CliError(f'{path}: no such checkpoint file')
    try:
        agent = NAFAgent.load(path)
    except Exception as e:  # noqa: BLE001 - CheckpointError, or anything torch.load raises
        raise CliError(f'checkpoint does not load: {_one_line(e)}') from None
    try:
        import torch
        torch.set_num_threads(agent.config.num_threads)
    except Exception:  # noqa: BLE001 - thread count already fixed in this process
        pass
    return agent


def _tracker(agent, env, path: str, lead: int) -> AgentTracker:
    n_obs = int(env.observation_space.shape[0])
    n_act = int(env.action_space.shape[0])
    if agent.act_dim != n_act:
        raise CliError(f'{path}: agent has act_dim={agent.act_dim}; env has {n_act} muscles')
    observation = list(agent.config.observation)
    expected = 3 if observation == ['target'] else n_obs
    if agent.obs_dim != expected:
        raise CliError(f'{path}: agent has obs_dim={agent.obs_dim}; its observation '
                       f'{observation} has {expected} values in this env')
    return AgentTracker(agent, env, lead)


def _baseline(name: str):
    from muscle_sim_node.cmc import ComputedMuscleControl, StaticTracker
    return StaticTracker() if name == 'static_opt' else ComputedMuscleControl()


def _metrics(run) -> dict:
    return {'rmse': float(run.rmse), 'max_error': float(run.max_error),
            'mean_lag': float(run.mean_lag)}


def write_track_csv(run, muscle_names, path):
    """The run's per-step arrays as CSV (module doc's columns)."""
    head = ['t', 'target_x', 'target_y', 'target_z', 'achieved_x', 'achieved_y', 'achieved_z']
    head += [f'{p}_{m}' for p in ('e', 'a', 'f') for m in muscle_names]
    with open(path, 'w', newline='', encoding='utf-8') as fh:
        w = csv.writer(fh)
        w.writerow(head)
        for k in range(len(run.t)):
            row = [run.t[k], *run.target[k], *run.achieved[k], *run.excitation[k],
                   *run.activation[k], *run.force[k]]
            w.writerow([repr(float(v)) for v in row])
    return path


def main(argv=None) -> int:
    try:
        args = _parse(argv)
        _quiet_import_pybullet()
        agent = _load_agent(args.checkpoint) if args.checkpoint else None
        env = _make_env(args.env, args.control_period, agent)
        task = env.unwrapped.task
        baselines = baselines_for(task)
        if args.baseline is not None and args.baseline not in baselines:
            env.close()
            raise CliError(f'--baseline {args.baseline}: env {args.env!r} has only '
                           f'{", ".join(baselines)}')
        traj = _load_trajectory(args.trajectory, task)
        if len(traj.resample(task.period)) < 2:
            raise CliError(f'trajectory {args.trajectory!r} is shorter than one control period '
                           f'({task.period:g} s)')
        tracker = _tracker(agent, env, args.checkpoint, args.lead) if agent else None
        out = pathlib.Path(args.out) if args.out else \
            pathlib.Path('runs', 'track', f'{args.env}-{time.strftime("%Y%m%d-%H%M%S")}')
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise CliError(f'cannot create output directory {out}: {e.strerror or e}') from None
    except CliError as e:
        print(f'{PROG}: error: {e}', file=sys.stderr)
        return 2

    from muscle_sim_node.cmc import run_tracking
    from .agent import NonFiniteError
    skeleton = not hasattr(task, 'layout')
    names = list(task.model.muscle_names if skeleton else task.layout.muscle_names)
    runs = {}
    try:
        if tracker is not None:
            main_name = tracker.name
            runs[main_name] = run_tracking(task, tracker, traj, name=main_name)
            for b in baselines:
                runs[b] = run_tracking(task, _baseline(b), traj, name=b)
        else:
            main_name = args.baseline
            runs[main_name] = run_tracking(task, _baseline(main_name), traj, name=main_name)
    except (NonFiniteError, ValueError) as e:
        print(f'{PROG}: error: tracking failed: {_one_line(e)}', file=sys.stderr)
        return 2
    finally:
        env.close()

    run = runs[main_name]
    summary = {
        'env': args.env, 'trajectory': args.trajectory,
        'trajectory_kind': _trajectory_kind(args.trajectory),
        'method': main_name, 'checkpoint': args.checkpoint,
        'feed_forward': bool(tracker.feed_forward) if tracker else None,
        'lead': args.lead if tracker is not None and tracker.feed_forward else None,
        'control_period': float(task.period), 'steps': len(run.t) - 1,
        'duration': float(run.t[-1]), 'muscles': names,
        **_metrics(run),
        'baselines': {b: _metrics(runs[b]) for b in baselines if b in runs},
    }
    try:
        (out / 'summary.json').write_text(json.dumps(summary, indent=1))
        write_track_csv(run, names, out / 'track.csv')
        if tracker is not None:
            for b in baselines:
                write_track_csv(runs[b], names, out / f'track_{b}.csv')
        from .plots import excitation_heatmap, tracking_error, tracking_path
        title = f'{args.env}: {args.trajectory}'
        tracking_path(runs, out / 'path.png', None if skeleton else task.layout.anchors,
                      title=title)
        tracking_error(runs, out / 'error.png', title=title)
        excitation_heatmap(run.t, run.excitation, names, out / 'excitation.png',
                           title=f'{main_name}: {args.trajectory}')
    except OSError as e:
        print(f'{PROG}: error: cannot write to {out}: {e.strerror or e}', file=sys.stderr)
        return 2
    parts = [f'{k} {r.rmse * 1e3:.4g} mm' for k, r in runs.items()]
    print(f'{PROG}: {args.env} {args.trajectory}, {len(run.t) - 1} steps of '
          f'{task.period * 1e3:g} ms, RMSE: {", ".join(parts)} -> {out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
