"""Evaluation of a policy on a Gymnasium env: final-distance statistics, out-of-domain test.

No ROS, no torch required here: a policy is any ``obs -> action`` callable (``NAFAgent`` is
wrapped with noise off). Per episode: the return, the length, the env's own success flag at the
end (the first of ``success_keys`` in the last info: by default ``is_success``, the key
Stable-Baselines3 reads, then ``success``, our envs' own) and the final distance from
``info[distance_key]`` (default ``distance``; the env's unit, ours: m) where the env reports
one. The summary's ``metric`` says which it is: 'distance' (rmse, mean, ... of the final
distances), 'tracking' (an env whose ``evaluation_metric`` is 'tracking', e.g. TrackingEnv: the
distance at every step after the reset, i.e. the error along the whole path: rmse, mean, p95,
max over all steps, and the mean and worst of the episodes' own RMSEs; no success rate) or, for
an env without a distance, 'return' (no distance statistics at all).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

SUCCESS_KEYS = ('is_success', 'success')
DISTANCE_KEY = 'distance'


def summarize_final_distances(distances, threshold: float | None = None) -> dict:
    """rmse, mean, median, p95, max, success_rate (distance <= threshold) and n."""
    d = np.asarray(list(distances), dtype=np.float64).reshape(-1)
    n = int(d.size)
    if n == 0:
        nan = float('nan')
        return {'n': 0, 'rmse': nan, 'mean': nan, 'median': nan, 'p95': nan, 'max': nan,
                'success_rate': nan}
    out = {
        'n': n,
        'rmse': float(math.sqrt(np.mean(d ** 2))),
        'mean': float(np.mean(d)),
        'median': float(np.median(d)),
        'p95': float(np.percentile(d, 95)),
        'max': float(np.max(d)),
    }
    out['success_rate'] = float(np.mean(d <= threshold)) if threshold is not None else float('nan')
    return out


@dataclass
class EvalResult:
    final_distances: list = field(default_factory=list)  # only episodes whose env reported one
    successes: list = field(default_factory=list)     # the env's own success flag at the end
    returns: list = field(default_factory=list)
    lengths: list = field(default_factory=list)
    targets: list = field(default_factory=list)
    trajectories: list = field(default_factory=list)  # list of (T, 3) point-mass paths
    extra: dict = field(default_factory=dict)
    distance_key: str = DISTANCE_KEY
    success_key: str | None = None                    # the key the flags were read from
    path_errors: list = field(default_factory=list)   # tracking: per episode, (steps,) distances

    def summary(self, threshold: float | None = None) -> dict:
        """metric 'distance': n, rmse, mean, median, p95, max, success_rate (final distance
        <= threshold); metric 'return' (the env reported no distance): n only. Both:
        distance_key (looked for), env_success_rate and success_key (when the env reports a
        flag), mean_return, mean_length."""
        n = len(self.returns)
        if self.path_errors:
            s = {'metric': 'tracking', 'n': n, **summarize_path_errors(self.path_errors)}
        elif self.final_distances:
            s = {'metric': 'distance', **summarize_final_distances(self.final_distances,
                                                                    threshold)}
            if len(self.final_distances) != n:
                s['n_distance'], s['n'] = s['n'], n
        else:
            s = {'metric': 'return', 'n': n}
        s['distance_key'] = self.distance_key
        if self.successes:
            s['env_success_rate'] = float(np.mean(self.successes))
            s['success_key'] = self.success_key
        if self.returns:
            s['mean_return'] = float(np.mean(self.returns))
            s['mean_length'] = float(np.mean(self.lengths))
        return s


def summarize_path_errors(errors) -> dict:
    """Tracking statistics of per-episode arrays of per-step distances: rmse, mean, p95, max over
    all steps, episode_rmse_mean and episode_rmse_max (of the episodes' own RMSEs), steps."""
    per = [np.asarray(e, dtype=np.float64).reshape(-1) for e in errors]
    d = np.concatenate(per) if per else np.zeros(0)
    if d.size == 0:
        nan = float('nan')
        return {'steps': 0, 'rmse': nan, 'mean': nan, 'p95': nan, 'max': nan,
                'episode_rmse_mean': nan, 'episode_rmse_max': nan}
    ep = np.array([math.sqrt(np.mean(e ** 2)) for e in per if e.size])
    return {'steps': int(d.size), 'rmse': float(math.sqrt(np.mean(d ** 2))),
            'mean': float(np.mean(d)), 'p95': float(np.percentile(d, 95)),
            'max': float(np.max(d)), 'episode_rmse_mean': float(ep.mean()),
            'episode_rmse_max': float(ep.max())}


def summary_line(summary: dict, unit=('m', 1.0)) -> str:
    """One line for people: the metric reported and its numbers (distances in ``unit``)."""
    key, label, k = summary.get('distance_key'), unit[0], unit[1]
    if summary.get('metric') == 'tracking':
        parts = [f"metric: tracking error at every step (info['{key}'])",
                 f"{summary['n']} episodes", f"RMSE {summary['rmse'] * k:.3g} {label}",
                 f"p95 {summary['p95'] * k:.3g} {label}", f"max {summary['max'] * k:.3g} {label}"]
    elif summary.get('metric') == 'distance':
        parts = [f"metric: final distance (info['{key}'])", f"{summary['n']} episodes",
                 f"RMSE {summary['rmse'] * k:.3g} {label}",
                 f"mean {summary['mean'] * k:.3g} {label}"]
        thr = summary.get('threshold')
        if thr is not None and not math.isnan(summary['success_rate']):
            parts.append(f"success (distance <= {thr * k:.3g} {label}) "
                         f"{summary['success_rate']:.3f}")
    else:
        parts = [f"metric: return (no info['{key}'] from the env)", f"{summary['n']} episodes"]
    if 'env_success_rate' in summary:
        parts.append(f"env success (info['{summary['success_key']}']) "
                     f"{summary['env_success_rate']:.3f}")
    if 'mean_return' in summary:
        parts.append(f"mean return {summary['mean_return']:.4g}")
    return 'eval: ' + ', '.join(parts)


def add_metric_options(p):
    """argparse options --success-key / --distance-key (the train and evaluate CLIs)."""
    p.add_argument('--success-key', default=None, metavar='KEY',
                   help=f"info key of the env's success flag at an episode's end "
                        f"(default: the first of {', '.join(SUCCESS_KEYS)} present)")
    p.add_argument('--distance-key', default=DISTANCE_KEY, metavar='KEY',
                   help='info key of the final distance to the goal; an env without it is '
                        f'reported by return and success only (default: {DISTANCE_KEY})')


def metric_kwargs(args) -> dict:
    keys = SUCCESS_KEYS if args.success_key is None else (args.success_key,)
    return {'success_keys': keys, 'distance_key': args.distance_key}


def agent_policy(agent) -> Callable:
    """Greedy (noise-off) policy of a NAFAgent."""
    return lambda obs: agent.act(obs, explore=False)


def random_policy(action_space, seed: int = 0) -> Callable:
    rng = np.random.default_rng(seed)
    lo, hi = action_space.low, action_space.high
    return lambda obs: rng.uniform(lo, hi).astype(action_space.dtype)


def _success_flag(info, keys):
    for key in keys:
        if key in info and info[key] is not None:
            return key, bool(info[key])
    return None, None


def run_episodes(env, policy: Callable, episodes: int, seed: int | None = 0,
                 keep_trajectories: int = 0, reset_options: Callable[[int], dict] | None = None,
                 success_keys=SUCCESS_KEYS, distance_key: str = DISTANCE_KEY) -> EvalResult:
    """Run ``episodes`` full episodes with ``policy``; keep the first few trajectories.
    ``success_keys``: info keys of the env's success flag, the first present is used."""
    res = EvalResult(distance_key=distance_key)
    tracking = getattr(env.unwrapped, 'evaluation_metric', None) == 'tracking'
    for ep in range(episodes):
        opts = reset_options(ep) if reset_options is not None else None
        obs, info = env.reset(seed=(None if seed is None else seed + ep), options=opts)
        res.targets.append(np.asarray(obs, dtype=np.float64)[:3].tolist())
        traj = [list(info['point_mass'])] if (ep < keep_trajectories and 'point_mass' in info) else None
        ret, steps, last = 0.0, 0, info
        path = [] if tracking else None
        while True:
            obs, r, term, trunc, last = env.step(policy(obs))
            ret += float(r)
            steps += 1
            if path is not None and distance_key in last:
                path.append(float(last[distance_key]))
            if traj is not None and 'point_mass' in last:
                traj.append(list(last['point_mass']))
            if term or trunc:
                break
        if distance_key in last:
            res.final_distances.append(float(last[distance_key]))
        if path:
            res.path_errors.append(np.asarray(path))
        key, flag = _success_flag(last, success_keys)
        if key is not None:
            res.success_key = res.success_key or key
            res.successes.append(flag)
        res.returns.append(ret)
        res.lengths.append(steps)
        if traj is not None:
            res.trajectories.append(np.asarray(traj))
    return res


def evaluate_agent(agent, env, episodes: int = 500, seed: int = 10_000, keep_trajectories: int = 5,
                   success_keys=SUCCESS_KEYS, distance_key: str = DISTANCE_KEY) -> EvalResult:
    """N test episodes with noise off (seeds seed, seed+1, ...: disjoint from training's)."""
    return run_episodes(env, agent_policy(agent), episodes, seed=seed,
                        keep_trajectories=keep_trajectories, success_keys=success_keys,
                        distance_key=distance_key)


def beyond_targets(env, domain, episodes: int, seed: int = 20_000, scale: tuple | None = None):
    """The out-of-domain test's targets for `env` (see out_of_domain_test): per episode its
    reset seed, the target, and whether the observation box capped it or its direction was
    redrawn. Raises ValueError (from MotionDomain.sample_beyond) when no target fits."""
    from muscle_sim_node.layout import BEYOND_SCALE
    rng = np.random.default_rng(seed)
    space = getattr(env, 'observation_space', None)
    box = None if space is None or not hasattr(space, 'low') or space.shape[0] < 3 else \
        (np.asarray(space.low[:3], np.float64), np.asarray(space.high[:3], np.float64))
    for ep in range(episodes):
        target, cap, again = domain.sample_beyond(rng, box, scale or BEYOND_SCALE)
        yield seed + ep, target, cap, again


def out_of_domain_test(env, policy: Callable, episodes: int = 50, scale: tuple | None = None,
                       seed: int = 20_000) -> dict:
    """The paper's unseen-scenario test: targets outside the reachable domain.

    Targets from MotionDomain.sample_beyond (scale, by default layout.BEYOND_SCALE, x the
    edge's reach, no farther than the env's observation box, beyond which the env would clip
    the observation): ``box_capped`` counts the targets the box brought nearer than scale[1], ``directions_redrawn`` the
    directions with no room). The point mass should end where the domain is closest to the
    target: we report the gap |P_final - closest_reachable(T)| (and, for reference,
    |P_final - T| and |closest_reachable(T) - T|). A muscle_sim_node reaching env only (it
    has a layout, hence a motion domain); one made with observe_reachable shows the policy
    closest_reachable(T) instead of T."""
    layout = getattr(env.unwrapped, 'layout', None)
    if layout is None:
        return {'skipped': 'the env has no layout, hence no motion domain (muscle_sim_node.domain)'}
    from muscle_sim_node.domain import domain_for
    dom = domain_for(layout)
    targets = beyond_targets(env, dom, episodes, seed, scale)
    gaps, dists, floor = [], [], []
    capped = redrawn = 0
    for _ in range(episodes):
        try:
            reset_seed, target, cap, again = next(targets)
        except ValueError as e:
            return {'skipped': str(e)}
        capped, redrawn = capped + cap, redrawn + again
        try:
            obs, info = env.reset(seed=reset_seed, options={'target': target.tolist()})
        except TypeError:
            return {'skipped': 'env.reset does not accept options={"target": ...}'}
        # an env that observes the reachable point (observe_reachable) shows it, not the target
        observes_c = getattr(env.unwrapped, 'observe_reachable', False)
        c = env.unwrapped.task.reachable_target if observes_c else dom.closest_reachable(target)
        seen = c if observes_c else target
        if not np.allclose(np.asarray(obs)[:3], seen, atol=1e-6):
            return {'skipped': 'env.reset ignored options["target"]'}
        last = info
        while True:
            obs, r, term, trunc, last = env.step(policy(obs))
            if term or trunc:
                break
        p = np.asarray(last['point_mass'], dtype=np.float64)
        gaps.append(float(np.linalg.norm(p - c)))
        dists.append(float(np.linalg.norm(p - target)))
        floor.append(float(np.linalg.norm(c - target)))
    g = np.asarray(gaps)
    return {'n': episodes, 'gap_rmse': float(np.sqrt(np.mean(g ** 2))),
            'gap_mean': float(g.mean()), 'gap_median': float(np.median(g)),
            'gap_p95': float(np.percentile(g, 95)),
            'distance_to_target_mean': float(np.mean(dists)),
            'closest_reachable_to_target_mean': float(np.mean(floor)),
            'box_capped': int(capped), 'directions_redrawn': int(redrawn)}
