"""PNG plots: learning curve, final-error histogram, example trajectories with anchors."""
from __future__ import annotations

import csv
import pathlib

import numpy as np


def _plt():
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def ema(x, alpha: float = 0.02):
    """Bias-corrected exponential moving average (the paper's 'weighted exponential smoothing')."""
    out, m, w = [], 0.0, 0.0
    for v in x:
        m = (1 - alpha) * m + alpha * v
        w = (1 - alpha) * w + alpha
        out.append(m / w)
    return np.asarray(out)


def read_episode_csv(path):
    with open(path, newline='') as f:
        rows = list(csv.DictReader(f))
    return rows


def learning_curve(csv_path, out_png, unit=('mm', 1000.0), title=''):
    plt = _plt()
    rows = read_episode_csv(csv_path)
    if rows and 'mode' in rows[0]:      # the agent node's log: its training episodes
        rows = [r for r in rows if r['mode'] == 'train']
    if not rows:
        return None
    steps = np.array([float(r['total_steps']) for r in rows])
    ret = np.array([float(r['return']) for r in rows])
    dist = np.array([float(r['final_distance']) for r in rows]) * unit[1]
    fig, ax = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    ax[0].plot(steps, ret, '.', ms=1, alpha=0.3, color='gray')
    ax[0].plot(steps, ema(ret), color='C0')
    ax[0].set_ylabel('episode reward')
    ax[1].plot(steps, dist, '.', ms=1, alpha=0.3, color='gray')
    ax[1].plot(steps, ema(dist), color='C1')
    if 'threshold' in rows[0] and rows[0]['threshold'] not in ('', 'None'):
        thr = np.array([float(r['threshold']) if r['threshold'] not in ('', 'None') else np.nan
                        for r in rows]) * unit[1]
        ax[1].plot(steps, thr, '--', color='C2', label='success threshold')
        ax[1].legend()
    ax[1].set_yscale('log')
    ax[1].set_ylabel(f'final distance ({unit[0]})')
    ax[1].set_xlabel('env steps')
    if title:
        ax[0].set_title(title)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png


def error_histogram(distances, out_png, unit=('mm', 1000.0), threshold=None, title='',
                    what=('final distance', 'episodes')):
    plt = _plt()
    d = np.asarray(distances) * unit[1]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.hist(d, bins=50, color='C0')
    if threshold is not None:
        ax.axvline(threshold * unit[1], color='C3', ls='--', label='success threshold')
        ax.legend()
    rmse = float(np.sqrt(np.mean(d ** 2))) if d.size else float('nan')
    ax.set_xlabel(f'{what[0]} ({unit[0]})')
    ax.set_ylabel(what[1])
    ax.set_title(f'{title} RMSE {rmse:.3g} {unit[0]}, n={d.size}'.strip())
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png


def trajectories(trajs, targets, out_png, anchors=None, unit=('mm', 1000.0), title=''):
    """Point-mass paths in the x-z plane (3D layouts: projected) with anchors and targets."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 6))
    k = unit[1]
    if anchors is not None and len(anchors):
        a = np.asarray(anchors) * k
        ax.plot(a[:, 0], a[:, 2], 's', color='k', label='anchors')
    for i, tr in enumerate(trajs):
        tr = np.asarray(tr) * k
        c = f'C{i % 10}'
        ax.plot(tr[:, 0], tr[:, 2], '-', color=c, lw=1)
        ax.plot(tr[-1, 0], tr[-1, 2], 'o', color=c, ms=4)
        t = np.asarray(targets[i]) * k
        ax.plot(t[0], t[2], 'x', color=c, ms=8)
    ax.set_aspect('equal')
    ax.set_xlabel(f'x ({unit[0]})')
    ax.set_ylabel(f'z ({unit[0]})')
    ax.set_title(title or 'example trajectories (x: target, o: final)')
    if anchors is not None and len(anchors):
        ax.legend(loc='upper right')
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png


def write_all(run_dir, eval_result, env, threshold=None, title=''):
    from .envutil import anchors_of, distance_unit
    run_dir = pathlib.Path(run_dir)
    unit = distance_unit(env)
    out = []
    csv_path = run_dir / 'episodes.csv'
    if csv_path.exists():
        out.append(learning_curve(csv_path, run_dir / 'learning_curve.png', unit, title))
    if eval_result is not None and eval_result.path_errors:      # tracking: every step's error
        out.append(error_histogram(np.concatenate(eval_result.path_errors),
                                   run_dir / 'error_histogram.png', unit, None, title,
                                   what=('tracking error', 'steps')))
    elif eval_result is not None and eval_result.final_distances:
        out.append(error_histogram(eval_result.final_distances, run_dir / 'error_histogram.png',
                                   unit, threshold, title))
    if eval_result is not None and eval_result.final_distances:
        if eval_result.trajectories:
            out.append(trajectories(eval_result.trajectories,
                                    eval_result.targets[:len(eval_result.trajectories)],
                                    run_dir / 'trajectories.png', anchors_of(env), unit, title))
    return [p for p in out if p is not None]


def write_run_plots(run_dir, title, anchors, threshold, final_distances, paths,
                    path_errors=None, learning_csv=None, warn=print):
    """The ROS agent node's run folder: learning_curve.png (learning_csv given),
    error_histogram.png (of the final distances, or with path_errors of every tracking step)
    and trajectories.png (paths: (target, positions) pairs; not for tracking). A plot that
    fails goes to warn(text), the others are still written."""
    run_dir = pathlib.Path(run_dir)
    if path_errors is not None:
        jobs = [('error_histogram', lambda path: error_histogram(
            np.concatenate(list(path_errors) or [np.zeros(0)]), path, title=title,
            what=('tracking error', 'steps')))]
    else:
        jobs = [('error_histogram', lambda path: error_histogram(
                    final_distances, path, threshold=threshold, title=title)),
                ('trajectories', lambda path: trajectories(
                    [p for _, p in paths], [t for t, _ in paths], path, anchors, title=title))]
    if learning_csv is not None:
        jobs.insert(0, ('learning_curve', lambda path: learning_curve(learning_csv, path,
                                                                      title=title)))
    for name, plot in jobs:
        try:
            plot(run_dir / f'{name}.png')
        except Exception as err:  # noqa: BLE001 - matplotlib missing, a font, a full disk
            warn(f'{name}.png not written: {type(err).__name__}: {err}')


# --- trajectory tracking (naf_agent_node.track) ---------------------------------------------
def tracking_path(runs, out_png, anchors=None, unit=('mm', 1000.0), title=''):
    """Achieved paths of each run (dict name -> cmc.TrackingRun) over the target, x-z plane
    (3D layouts: projected)."""
    plt = _plt()
    k = unit[1]
    fig, ax = plt.subplots(figsize=(6, 6))
    runs = dict(runs)
    first = next(iter(runs.values()))
    tg = np.asarray(first.target) * k
    ax.plot(tg[:, 0], tg[:, 2], '--', color='k', lw=1.5, label='target')
    for i, (name, run) in enumerate(runs.items()):
        p = np.asarray(run.achieved) * k
        ax.plot(p[:, 0], p[:, 2], '-', color=f'C{i % 10}', lw=1,
                label=f'{name} (RMSE {run.rmse * k:.3g} {unit[0]})')
    ax.plot(tg[0, 0], tg[0, 2], 'o', color='k', ms=5)
    lim_x, lim_z = ax.get_xlim(), ax.get_ylim()
    if anchors is not None and len(anchors):       # anchors only as far as they fit the view
        a = np.asarray(anchors) * k
        ax.plot(a[:, 0], a[:, 2], 's', color='gray', label='anchors')
        ax.set_xlim(lim_x)
        ax.set_ylim(lim_z)
    ax.set_aspect('equal', adjustable='box')
    ax.set_xlabel(f'x ({unit[0]})')
    ax.set_ylabel(f'z ({unit[0]})')
    ax.set_title(title or 'path over target (x-z plane)', fontsize=9)
    ax.legend(loc='best', fontsize=8)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png


def tracking_error(runs, out_png, unit=('mm', 1000.0), title=''):
    """|P - target| over time for each run (dict name -> cmc.TrackingRun), log scale."""
    plt = _plt()
    k = unit[1]
    fig, ax = plt.subplots(figsize=(7, 4))
    for i, (name, run) in enumerate(dict(runs).items()):
        e = np.linalg.norm(np.asarray(run.achieved) - np.asarray(run.target), axis=1) * k
        ax.plot(run.t[1:], np.maximum(e[1:], 1e-9), '-', color=f'C{i % 10}', lw=1, label=name)
    ax.set_yscale('log')
    ax.set_xlabel('time (s)')
    ax.set_ylabel(f'tracking error ({unit[0]})')
    ax.set_title(title or 'tracking error', fontsize=9)
    ax.legend(loc='best', fontsize=8)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png


def excitation_heatmap(t, excitation, muscle_names, out_png, title=''):
    """Excitations (steps x muscles) as a heat-map: muscles x time, colour 0 .. 1."""
    plt = _plt()
    t, u = np.asarray(t, dtype=np.float64), np.asarray(excitation, dtype=np.float64)
    names = list(muscle_names)
    fig, ax = plt.subplots(figsize=(8, 1.5 + 0.3 * len(names)))
    dt = t[1] - t[0] if len(t) > 1 else 1.0
    im = ax.imshow(u.T, aspect='auto', origin='lower', vmin=0.0, vmax=1.0, cmap='viridis',
                   interpolation='nearest', extent=(t[0] - dt / 2, t[-1] + dt / 2,
                                                    -0.5, len(names) - 0.5))
    ax.set_yticks(range(len(names)))
    ax.set_yticklabels(names)
    ax.set_xlabel('time (s)')
    ax.set_ylabel('muscle')
    ax.set_title(title or 'excitation', fontsize=9)
    fig.colorbar(im, ax=ax, label='excitation')
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png
