"""Per-episode report of recorded bags: a table on stdout and PNG plots.

    python -m muscle_naf.bag_report BAG_OR_DIR... [--out DIR] [--max-plots 20]

A directory that is not itself a bag is searched recursively for bags (a run folder).
Table: episode, steps, success, final distance, total reward (from EpisodeSummary; from the
StepFeedback stream when the summary is missing, marked '*' when the episode never ended).
Plots in DIR (default ./bag_report): distance.png (distance vs simulated time),
excitation_epNNNNNN.png (muscles x time heat map, one per episode, the last --max-plots),
trajectory.png (P in the x-z plane with the muscle anchors and the targets), and
episodes.csv. Exit codes: 0 ok, 2 unusable input (one-line error on stderr).
"""
from __future__ import annotations

import argparse
import csv
import pathlib
import sys

from muscle_naf.bag_common import CD_PREFIX, BagError, fail, find_bags, one_line, read_bag

PROG = 'bag_report'
REPORT_TYPES = {f'muscle_naf_msgs/msg/{n}' for n in
                ('StepFeedback', 'MuscleExcitation', 'EpisodeSummary', 'MuscleLayout')}


class Episode:
    def __init__(self, src, episode):
        self.src, self.episode = src, episode  # src: (run name, namespace)
        self.label = src[1]
        self.feedback = {}      # step -> StepFeedback
        self.excitation = {}    # step -> list[float] (MuscleExcitation)
        self.summary = None
        self.bags = set()

    def row(self):
        steps_fb = sorted(self.feedback)
        last = self.feedback[steps_fb[-1]] if steps_fb else None
        if self.summary is not None:
            s = self.summary
            return dict(steps=int(s.steps), success=bool(s.success),
                        final_distance=float(s.final_distance),
                        total_reward=float(s.total_reward), source='summary', ended=True)
        ended = bool(last is not None and (last.terminal or last.truncated))
        return dict(steps=steps_fb[-1] if steps_fb else 0,
                    success=bool(last is not None and last.terminal),
                    final_distance=float(last.distance) if last is not None else float('nan'),
                    total_reward=float(sum(self.feedback[k].reward for k in steps_fb)),
                    source='feedback', ended=ended)


def collect(bags):
    episodes, layouts = {}, {}
    for bag in bags:
        messages, _conns, custom = read_bag(bag, msgtypes=REPORT_TYPES)
        run = custom.get(CD_PREFIX + 'run') or bag.parent.name
        for topic, msgtype, _stamp, _raw, msg in messages:
            src = (run, topic.rsplit('/', 1)[0] or '/')
            name = msgtype.rsplit('/', 1)[-1]
            if name == 'MuscleLayout':
                layouts[src] = msg
                continue
            if name not in ('StepFeedback', 'MuscleExcitation', 'EpisodeSummary'):
                continue
            ep = episodes.setdefault((src, int(msg.episode)), Episode(src, int(msg.episode)))
            ep.bags.add(bag.name)
            if name == 'StepFeedback':
                ep.feedback[int(msg.step)] = msg
            elif name == 'MuscleExcitation':
                ep.excitation[int(msg.step)] = [float(x) for x in msg.excitation]
            else:
                ep.summary = msg
    result = [episodes[k] for k in sorted(episodes)]
    runs = {ep.src[0] for ep in result}
    nss = {ep.src[1] for ep in result}
    for ep in result:  # what tells episodes apart: run and/or namespace
        parts = ([ep.src[0]] if len(runs) > 1 else []) + ([ep.src[1]] if len(nss) > 1 else [])
        ep.label = ':'.join(parts)
    return result, layouts


def print_table(episodes, out=sys.stdout):
    multi_ns = any(e.label for e in episodes)
    width = max([len(e.label) for e in episodes] + [12])
    head = (f'{"source":<{width}} ' if multi_ns else '') + \
        f'{"episode":>7} {"steps":>6} {"success":>7} {"final_dist":>10} {"total_reward":>12}'
    print(head, file=out)
    print('-' * len(head), file=out)
    rows = []
    for ep in episodes:
        r = ep.row()
        rows.append((ep, r))
        mark = '' if r['ended'] else ' *'
        print((f'{ep.label:<{width}} ' if multi_ns else '') +
              f'{ep.episode:>7} {r["steps"]:>6} {("yes" if r["success"] else "no"):>7} '
              f'{r["final_distance"]:>10.4f} {r["total_reward"]:>12.4f}{mark}', file=out)
    n_ok = sum(1 for _, r in rows if r['success'])
    print(f'{len(rows)} episodes, {n_ok} successful' +
          ('; * = episode not finished in the bag' if any(not r['ended'] for _, r in rows)
           else ''), file=out)
    return rows


def _stamp(msg):
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def write_plots(episodes, layouts, out_dir: pathlib.Path, max_plots: int):
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    import numpy as np
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    shown = episodes[-max_plots:] if max_plots > 0 else []
    multi_ns = any(ep.label for ep in episodes)

    fig, ax = plt.subplots(figsize=(7, 4))
    simulated = all(ep.src in layouts and layouts[ep.src].control_period > 0 for ep in shown)
    for ep in shown:
        steps = sorted(ep.feedback)
        if not steps:
            continue
        if simulated:  # simulated time: step x control period
            times = [k * layouts[ep.src].control_period for k in steps]
        else:  # no layout: the feedback header stamps
            t0 = _stamp(ep.feedback[steps[0]])
            times = [_stamp(ep.feedback[k]) - t0 for k in steps]
        ax.plot(times, [ep.feedback[k].distance for k in steps],
                label=(f'{ep.label} ' if multi_ns else '') + f'ep {ep.episode}')
    ax.set_xlabel('simulated time in episode (s)' if simulated else
                  'time in episode (s, header stamps)')
    ax.set_ylabel('distance |P - target| (m)')
    ax.set_title('Distance to target')
    if len(shown) <= 12 and shown:
        ax.legend(fontsize='small')
    fig.tight_layout()
    fig.savefig(out_dir / 'distance.png', dpi=100)
    plt.close(fig)
    written.append(out_dir / 'distance.png')

    for ep in shown:
        ex = ep.excitation or {k - 1: list(fb.excitation) for k, fb in ep.feedback.items()
                               if k > 0 and len(fb.excitation)}
        if not ex:
            continue
        steps = sorted(ex)
        width = max(len(ex[k]) for k in steps)
        grid = np.full((width, len(steps)), np.nan)
        for j, k in enumerate(steps):
            grid[:len(ex[k]), j] = ex[k]
        layout = layouts.get(ep.src)
        fig, ax = plt.subplots(figsize=(7, 1.5 + 0.3 * width))
        im = ax.imshow(grid, aspect='auto', origin='lower', vmin=0.0, vmax=1.0,
                       cmap='viridis', interpolation='nearest',
                       extent=(steps[0] - 0.5, steps[-1] + 0.5, -0.5, width - 0.5))
        ax.set_yticks(range(width))
        if layout is not None and len(layout.muscle_names) == width:
            ax.set_yticklabels(list(layout.muscle_names))
        ax.set_xlabel('control step')
        ax.set_ylabel('muscle')
        ax.set_title(f'Excitations, episode {ep.episode}' + (f' ({ep.label})' if multi_ns else ''))
        fig.colorbar(im, ax=ax, label='excitation')
        fig.tight_layout()
        tag = '' if not multi_ns else \
            ep.label.strip('/').replace('/', '_').replace(':', '_') + '_'
        path = out_dir / f'excitation_{tag}ep{ep.episode:06d}.png'
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)

    fig, ax = plt.subplots(figsize=(6, 6))
    for layout in layouts.values():
        xs = [a.x for a in layout.anchors]
        zs = [a.z for a in layout.anchors]
        ax.scatter(xs, zs, marker='s', color='k', label='anchors')
        for name, x, z in zip(layout.muscle_names, xs, zs):
            ax.annotate(name, (x, z), textcoords='offset points', xytext=(4, 4),
                        fontsize='small')
    for ep in shown:
        steps = sorted(ep.feedback)
        if not steps:
            continue
        pts = [ep.feedback[k].point_mass for k in steps]
        line, = ax.plot([p.x for p in pts], [p.z for p in pts], '-', lw=1)
        tgt = ep.feedback[steps[0]].target
        ax.plot([tgt.x], [tgt.z], '*', ms=12, color=line.get_color())
    ax.set_xlabel('x (m)')
    ax.set_ylabel('z (m)')
    ax.set_aspect('equal', adjustable='datalim')
    ax.set_title('Trajectory of P (lines), targets (stars), anchors (squares)')
    fig.tight_layout()
    fig.savefig(out_dir / 'trajectory.png', dpi=100)
    plt.close(fig)
    written.append(out_dir / 'trajectory.png')
    return written


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split('\n')[0])
    parser.add_argument('paths', nargs='+', metavar='BAG_OR_DIR')
    parser.add_argument('--out', default='bag_report', help='folder for plots and CSV')
    parser.add_argument('--max-plots', type=int, default=20,
                        help='plot the last N episodes (heat maps: one file each)')
    args = parser.parse_args(argv)
    try:
        bags, warnings = find_bags(args.paths)
        for warning in warnings:
            print(f'{PROG}: warning: {warning}', file=sys.stderr)
        episodes, layouts = collect(bags)
    except BagError as exc:
        return fail(PROG, str(exc))
    if not episodes:
        return fail(PROG, f'no episode data (StepFeedback / EpisodeSummary) in {len(bags)} '
                          'bag(s)')
    print(f'{len(bags)} bag(s)')
    rows = print_table(episodes)
    out_dir = pathlib.Path(args.out)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        with open(out_dir / 'episodes.csv', 'w', newline='', encoding='utf-8') as f:
            writer = csv.writer(f)
            writer.writerow(['run', 'namespace', 'episode', 'steps', 'success', 'final_distance',
                             'total_reward', 'source', 'ended', 'bags'])
            for ep, r in rows:
                writer.writerow([ep.src[0], ep.src[1], ep.episode, r['steps'], int(r['success']),
                                 f'{r["final_distance"]:.6g}', f'{r["total_reward"]:.6g}',
                                 r['source'], int(r['ended']), ' '.join(sorted(ep.bags))])
        written = write_plots(episodes, layouts, out_dir, args.max_plots)
    except OSError as exc:
        return fail(PROG, f'{out_dir}: cannot write: {one_line(exc)}')
    print(f'wrote {len(written)} plot(s) and episodes.csv to {out_dir}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
