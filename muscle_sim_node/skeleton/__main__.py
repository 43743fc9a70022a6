"""python -m muscle_sim_node.skeleton [MODEL ...]: a summary of each model (bodies, joints,
the rest posture, the hand's workspace box, the moment arms in the workspace and over the
joint limits). No ROS."""
import argparse

import numpy as np

from .model import load_model
from .paths import PathSet
from .static_opt import rest_posture


def describe(name: str):
    m = load_model(name)
    paths = PathSet(m)
    kin = paths.kin
    print(f'{m.name}: {m.description}  [{m.source}]')
    for b in m.bodies:
        print(f'  body {b.name:<12} mass {b.mass:g} kg, com {b.com.tolist()}, '
              f'inertia@com {b.inertia.tolist()} kg m^2')
    for j in m.joints:
        print(f'  joint {j.name:<10} {j.parent} -> {j.child}, axis {j.axis.tolist()}, limits '
              f'[{j.lower:g}, {j.upper:g}] rad, damping {j.damping:g} N m s/rad')
    print(f'  gravity {m.gravity.tolist()} m/s^2, control period {m.control_period:g} s, '
          f'substep {m.substep:g} s, success threshold {m.success_threshold * 1e3:g} mm')
    rest = rest_posture(m, paths)
    print(f'  zero-excitation rest posture {np.round(rest, 4).tolist()} rad, hand '
          f'{np.round(kin.hand(rest), 4).tolist()} m')
    ws, lim = m.workspace, m.limits

    def grid(box, k):
        axes = [np.linspace(lo, hi, k) for lo, hi in box]
        return np.stack(np.meshgrid(*axes, indexing='ij'), -1).reshape(-1, m.num_joints)

    hands = np.array([kin.hand(q) for q in grid(ws, 25)])
    print(f'  workspace {ws.tolist()} rad: hand box {np.round(hands.min(0), 3).tolist()} .. '
          f'{np.round(hands.max(0), 3).tolist()} m')
    r_ws = np.array([paths.moment_arms(q) for q in grid(ws, 15)]) * 100
    r_lim = np.array([paths.moment_arms(q) for q in grid(lim, 15)]) * 100
    r_c = paths.moment_arms(ws.mean(axis=1)) * 100
    print(f'  moment arms (cm) per joint {list(m.joint_names)}: at the workspace centre | '
          f'range over the workspace | range over the joint limits')
    for i, name in enumerate(m.muscle_names):
        cells = []
        for k in range(m.num_joints):
            w, li = r_ws[:, i, k], r_lim[:, i, k]
            cells.append(f'{r_c[i, k]:5.2f} | {w.min():5.2f}..{w.max():5.2f} | '
                         f'{li.min():5.2f}..{li.max():5.2f}')
        print(f'    {name:<22} ' + '    '.join(cells))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('models', nargs='*', default=['arm2d_6'])
    for name in ap.parse_args(argv).models:
        describe(name)


if __name__ == '__main__':
    main()
