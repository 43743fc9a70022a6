"""A layout YAML path or a layout name on $MUSCLE_NAF_LAYOUT_PATH works wherever an env id does
(envutil.make_env: train and evaluate CLIs, bench/bench_naf_paper.py); bad ones: one line,
exit code 2."""
import json
import os
import pathlib
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
import yaml

from muscle_sim_node.layout import LAYOUT_DIR_ENV
from naf_agent_node import evaluate as evaluate_cli
from naf_agent_node import train as train_cli
from naf_agent_node.envutil import EnvError, env_spec, make_env

torch.set_num_threads(1)
REPO = pathlib.Path(__file__).resolve().parent.parent
QUICK = ['--steps', '200', '--eval-episodes', '2', '--ood-episodes', '0', '--quiet',
         '--no-plots']


@pytest.fixture
def layout_dir(tmp_path):
    """A user layout outside the repo: point2d_6 renamed, muscle 0 twice as strong."""
    data = yaml.safe_load((REPO / 'config/layouts/point2d_6.yaml').read_text())
    data.update(name='my_arm', max_episode_steps=25,
                muscles=[{'max_force': 2.0}] + [{}] * 5)
    d = tmp_path / 'layouts'
    d.mkdir()
    (d / 'my_arm.yaml').write_text(yaml.safe_dump(data))
    return d


def _run(cli, argv, capsys):
    code = cli.main(argv)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_make_env_by_path_and_by_name(layout_dir, monkeypatch):
    path = str(layout_dir / 'my_arm.yaml')
    env = make_env(path)
    assert env.unwrapped.layout.name == 'my_arm' and env.spec.id == 'my_arm'
    assert np.allclose(env.unwrapped.layout.max_forces, [2.0, 1, 1, 1, 1, 1])
    env.close()
    with pytest.raises(EnvError, match='nor a layout'):
        make_env('my_arm')
    monkeypatch.setenv(LAYOUT_DIR_ENV, str(layout_dir))
    env = make_env('my_arm')
    assert env.unwrapped.layout.max_forces[0] == 2.0
    env.close()
    # the spec goes to gym.make_vec too (async: pickled into the workers)
    venv = gym.make_vec(env_spec('my_arm'), num_envs=2, vectorization_mode='async')
    obs, _ = venv.reset(seed=0)
    venv.step(venv.action_space.sample())
    assert obs.shape == (2, 3)
    venv.close()


def test_train_and_evaluate_cli_by_path_and_by_name(layout_dir, tmp_path, monkeypatch, capsys):
    path = str(layout_dir / 'my_arm.yaml')
    code, out, err = _run(train_cli, ['--env', path, '--run-dir', str(tmp_path / 'by_path'),
                                      *QUICK], capsys)
    assert code == 0, err
    res = json.loads(out)
    assert res['total_steps'] == 200 and res['eval']['metric'] == 'distance'
    assert 'metric: final distance' in err
    ckpt = tmp_path / 'by_path' / 'checkpoint_final.pt'
    code, out, err = _run(evaluate_cli, ['--checkpoint', str(ckpt), '--env', path,
                                         '--episodes', '2'], capsys)
    assert code == 0, err
    ev = json.loads(out)['eval']
    assert ev['n'] == 2 and ev['metric'] == 'distance' and np.isfinite(ev['rmse'])
    monkeypatch.setenv(LAYOUT_DIR_ENV, str(layout_dir))
    monkeypatch.chdir(tmp_path)        # the default run dir: runs/my_arm_s0_<time>
    code, out, err = _run(train_cli, ['--env', 'my_arm', *QUICK], capsys)
    assert code == 0, err
    run_dir = pathlib.Path(json.loads(out)['run_dir'])
    assert run_dir.parent == pathlib.Path('runs') and run_dir.name.startswith('my_arm_s0_')


def test_bad_layouts_one_line_exit_2(layout_dir, tmp_path, capsys):
    broken = tmp_path / 'broken.yaml'
    broken.write_text('name: [unclosed\n')
    invalid = tmp_path / 'invalid.yaml'
    invalid.write_text((layout_dir / 'my_arm.yaml').read_text().replace('mass: 0.001',
                                                                       'mass: -1'))
    ckpt = tmp_path / 'run' / 'checkpoint_final.pt'
    assert train_cli.main(['--env', str(layout_dir / 'my_arm.yaml'), '--run-dir',
                           str(ckpt.parent), *QUICK]) == 0
    capsys.readouterr()
    for bad, why in [(tmp_path / 'missing.yaml', 'no such layout file'),
                     (tmp_path / 'nodir' / 'x.yaml', 'no such layout file'),
                     (broken, 'not valid YAML'), (invalid, "'mass'")]:
        for cli, argv in [(train_cli, ['--env', str(bad), '--steps', '10']),
                          (evaluate_cli, ['--checkpoint', str(ckpt), '--env', str(bad)])]:
            code, out, err = _run(cli, argv, capsys)
            assert code == 2 and err.count('\n') == 1 and why in err, (argv, err)


def _bench(args, **env):
    res = subprocess.run([sys.executable, str(REPO / 'bench/bench_naf_paper.py'), *args],
                         capture_output=True, text=True, timeout=300, env={**os.environ, **env})
    # pybullet prints its build time on import (C code, not ours)
    res.stderr = ''.join(line for line in res.stderr.splitlines(keepends=True)
                         if not line.startswith('pybullet build time'))
    return res


def test_bench_naf_paper_takes_a_layout_path_and_fails_in_one_line(layout_dir, tmp_path):
    out = tmp_path / 'res.json'
    res = _bench(['--algo', 'random', '--env', str(layout_dir / 'my_arm.yaml'),
                  '--eval-episodes', '3', '--out', str(out)])
    assert res.returncode == 0, res.stderr
    assert json.loads(out.read_text())['final']['n'] == 3
    res = _bench(['--algo', 'random', '--env', str(tmp_path / 'missing.yaml')])
    assert res.returncode == 2 and res.stderr.count('\n') == 1, res.stderr
    # SAC without Stable-Baselines3 installed (an import that fails): the command to install it
    hide = tmp_path / 'hide' / 'stable_baselines3'
    hide.mkdir(parents=True)
    (hide / '__init__.py').write_text('raise ImportError("hidden by the test")\n')
    res = _bench(['--algo', 'sac', '--env', 'point2d_6'],
                 PYTHONPATH=os.pathsep.join([str(hide.parent), os.environ.get('PYTHONPATH', '')]))
    assert res.returncode == 2 and res.stderr.count('\n') == 1, res.stderr
    assert 'tools/setup.sh --bench' in res.stderr


def test_bringup_and_launch_take_a_layout_path_or_name(layout_dir, tmp_path, monkeypatch):
    """The stack's simulators run a layout given by path (made absolute) or by name (resolved
    by the node, $MUSCLE_NAF_LAYOUT_PATH included); a shipped id keeps its params file."""
    from muscle_naf import stack
    monkeypatch.chdir(layout_dir)
    assert stack.sim_source('my_arm.yaml') == ('', {'env': str(layout_dir / 'my_arm.yaml')})
    assert stack.sim_source('my_arm') == ('', {'env': 'my_arm'})
    params, extra = stack.sim_source('point2d_6')
    assert params.endswith('config/point2d_6.yaml') and extra == {}
    sim = next(s for s in stack.node_specs(stack.StackOptions(env='my_arm.yaml'), tmp_path)
               if s.executable == 'muscle_sim_node')
    assert sim.parameters['env'] == str(layout_dir / 'my_arm.yaml') and not sim.params_file
    # a real run of the stack by name
    from ros_helpers import executable, ros_env
    run = tmp_path / 'run'
    res = subprocess.run([executable('muscle_naf_bringup'), 'train', '--env', 'my_arm',
                          '--steps', '200', '--eval-episodes', '3', '--no-record', '--quiet',
                          '--run-dir', str(run)], env=ros_env(**{LAYOUT_DIR_ENV: str(layout_dir)}),
                         capture_output=True, text=True, timeout=180)
    assert res.returncode == 0, res.stdout + res.stderr
    assert json.loads((run / 'evaluation.json').read_text())['n'] == 3
    bad = subprocess.run([executable('muscle_naf_bringup'), 'train', '--env', 'not_there'],
                         env=ros_env(), capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and bad.stderr.count('\n') == 1 and 'unknown layout' in bad.stderr
