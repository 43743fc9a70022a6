#!/usr/bin/env python3
"""Tracking baselines side by side: static optimisation per waypoint and computed muscle control.

    .venv/bin/python bench/bench_tracking_baselines.py [--json out.json] [--substep S]
        [--cases point2d_6 point3d_8 ...] [--no-reference]

Cases (10 ms control, activation dynamics on, the tracking envs' physics unless --substep):
point2d_6_track: 2 cm circle and 2 cm figure-eight (Gerono) at 1 s laps (3 laps) and 0.5 s
laps (4 laps); point3d_8_track: a 3 cm circle tilted 30 degrees at 1 s and 0.5 s laps and a
3 cm trefoil at 2 s laps (2 laps); point2d_14_track and point2d_24_track: the 2 cm circle at 1 s
and 0.5 s laps. Every curve starts at rest (0.2 s speed ramp). Controllers: static_opt (the
min sum a^2 equilibrium of the next waypoint), cmc (muscle_sim_node.cmc defaults), cmc with
central differences of the reference (the textbook derivatives), cmc with the muscle geometry of
the current state. The reference block reruns static optimisation without activation dynamics
at the settings measured before they existed (2 cm circle on point2d_6, no ramp, 3 laps).
Prints RMSE (mm), maximum error (mm), lag (ms: the target shift minimising the RMSE) and wall
time per run; --json writes every row. No ROS is imported.
"""
import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..'))

from muscle_sim_node.cmc import ComputedMuscleControl, StaticTracker, run_tracking  # noqa: E402
from muscle_sim_node.tracking import TrackingTask  # noqa: E402

CASES = {
    'point2d_6': ['circle:radius=0.02,lap=1,laps=3', 'circle:radius=0.02,lap=0.5,laps=4',
                  'figure8:size=0.02,lap=1,laps=3', 'figure8:size=0.02,lap=0.5,laps=4'],
    'point3d_8': ['circle:radius=0.03,lap=1,laps=3,tilt=30',
                  'circle:radius=0.03,lap=0.5,laps=4,tilt=30', 'trefoil:size=0.03,lap=2,laps=2'],
    'point2d_14': ['circle:radius=0.02,lap=1,laps=3', 'circle:radius=0.02,lap=0.5,laps=4'],
    'point2d_24': ['circle:radius=0.02,lap=1,laps=3', 'circle:radius=0.02,lap=0.5,laps=4'],
}
#: (lap s, control period s, RMSE mm measured before activation dynamics existed)
REFERENCE = [(4.0, 0.1, 0.03), (1.0, 0.02, 2.16), (1.0, 0.01, 2.74), (0.5, 0.01, 5.46)]


def controllers():
    return [StaticTracker(), ComputedMuscleControl(),
            ComputedMuscleControl(reference='central'),
            ComputedMuscleControl(geometry='current')]


def row(env, run, seconds, **extra):
    return {'env': env, **run.summary(), 'wall_s': seconds, **extra}


def show(r):
    print(f"{r['env']:<17} {r['trajectory']:<44} {r['controller']:<32} {r['rmse_mm']:>8.4f} "
          f"{r['max_error_mm']:>8.4f} {r['mean_lag_ms']:>7.1f} {r['wall_s']:>6.2f}", flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--cases', nargs='+', default=list(CASES), choices=list(CASES))
    ap.add_argument('--substep', type=float, default=None, help='physics substep (s)')
    ap.add_argument('--no-reference', action='store_true')
    ap.add_argument('--json', default=None, help='write the rows to this file')
    args = ap.parse_args()
    print(f"{'env':<17} {'trajectory':<44} {'controller':<32} {'RMSE mm':>8} {'max mm':>8} "
          f"{'lag ms':>7} {'wall s':>6}")
    rows = []
    for name in args.cases:
        task = TrackingTask(name, substep=args.substep)
        setup = dict(substeps=task.world.substeps_per_control, substep_s=task.world.substep,
                     control_period_s=task.period, activation=True)
        for spec in CASES[name]:
            for ctl in controllers():
                t0 = time.perf_counter()
                run = run_tracking(task, ctl, spec)
                rows.append(row(f'{name}_track', run, time.perf_counter() - t0, **setup))
                show(rows[-1])
        task.close()
    if not args.no_reference:
        print('-- static optimisation without activation dynamics (point2d_6, 2 cm circle) --')
        for lap, period, before in REFERENCE:
            task = TrackingTask('point2d_6', control_period=period, activation_dynamics=False,
                                substep=args.substep)
            spec = f'circle:radius=0.02,lap={lap:g},laps=3,ramp=0'
            t0 = time.perf_counter()
            run = run_tracking(task, StaticTracker(), spec)
            rows.append(row(f'point2d_6 T={period * 1e3:g}ms', run, time.perf_counter() - t0,
                            substeps=task.world.substeps_per_control, substep_s=task.world.substep,
                            control_period_s=period, activation=False, before_mm=before))
            show(rows[-1])
            print(f"{'':<17} (measured before: {before} mm)")
            task.close()
    if args.json:
        with open(args.json, 'w', encoding='utf-8') as fh:
            json.dump({'substep': args.substep, 'rows': rows}, fh, indent=1)
        print(f'wrote {args.json}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
