"""Training speed of this tree against another checkout, side by side in one run.

    git worktree add /tmp/base <commit>
    .venv/bin/python bench/bench_speed_compare.py --base /tmp/base [--rounds 2] \
        [--steps 3000] [--envs point2d_6 point2d_24] [--out runs/bench_results/compare.json]

Runs each tree's own bench/bench_naf_speed.py, alternating (base, this, base, this, ...) so
that both see the same machine load, and prints the median and the best of each figure per
tree (best: the highest rate, the lowest time; other load only ever slows a run down). Both
trees run on this tree's Python environment, each with its own code first on PYTHONPATH (and
its own C++ kernel build, which is built first if needed).
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile

HERE = pathlib.Path(__file__).resolve().parent.parent
FIGURES = ['train_steps_per_s', 'train_steps_per_s_sequential', 'update_us_cpp',
           'update_us_autograd', 'update_us_shipped', 'env_only_steps_per_s']


def run(tree: pathlib.Path, steps: int, envs: list) -> dict:
    env = dict(os.environ, PYTHONPATH=f'{tree}{os.pathsep}{os.environ.get("PYTHONPATH", "")}')
    subprocess.run([sys.executable, '-m', 'naf_agent_node.kernel'], cwd=tree, env=env,
                   check=True, stdout=subprocess.DEVNULL)
    with tempfile.TemporaryDirectory() as tmp:
        out = pathlib.Path(tmp) / 'speed.json'
        subprocess.run([sys.executable, str(tree / 'bench' / 'bench_naf_speed.py'),
                        '--steps', str(steps), '--envs', *envs, '--out', str(out)],
                       cwd=tree, env=env, check=True, stdout=subprocess.DEVNULL)
        return json.loads(out.read_text())['envs']


def main():
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--base', required=True, help='the other checkout (a git worktree)')
    p.add_argument('--rounds', type=int, default=2)
    p.add_argument('--steps', type=int, default=3000)
    p.add_argument('--envs', nargs='+', default=['point2d_6', 'point2d_24'])
    p.add_argument('--out', default=None)
    args = p.parse_args()
    trees = {'base': pathlib.Path(args.base).resolve(), 'this': HERE}
    runs = {name: [] for name in trees}
    for k in range(args.rounds):
        for name, tree in trees.items():
            runs[name].append(run(tree, args.steps, args.envs))
            print(f'round {k + 1}/{args.rounds}: {name} done', flush=True)
    table = {}
    for eid in args.envs:
        for fig in FIGURES:
            vals = {name: [r[eid][fig] for r in runs[name] if fig in r[eid]] for name in trees}
            if all(vals.values()):
                best = min if fig.startswith('update_us') else max
                table[f'{eid} {fig}'] = {
                    **{name: statistics.median(v) for name, v in vals.items()},
                    **{f'{name}_best': best(v) for name, v in vals.items()}}
    print(f'{"figure (" + str(args.rounds) + " runs each)":44s} {"base":>8s} {"this":>8s} '
          f'{"this/base":>9s} {"best base":>9s} {"best this":>9s} {"this/base":>9s}')
    for key, v in table.items():
        print(f'{key:44s} {v["base"]:8.1f} {v["this"]:8.1f} {v["this"] / v["base"]:9.3f} '
              f'{v["base_best"]:9.1f} {v["this_best"]:9.1f} {v["this_best"] / v["base_best"]:9.3f}')
    if args.out:
        out = pathlib.Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({'base': str(trees['base']), 'runs': runs, 'median': table},
                                  indent=1))


if __name__ == '__main__':
    main()
