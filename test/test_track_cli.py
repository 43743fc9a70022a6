"""python -m naf_agent_node.track: outputs, baselines, a reaching checkpoint run feed-forward,
and one-line exit-2 errors for bad input (no ROS; small budgets)."""
from __future__ import annotations

import csv
import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
CIRCLE = 'circle:radius=0.02,lap=0.5'
ENV = 'point2d_6_track'
MUSCLES = [f'm{i}' for i in range(6)]
METRICS = ('rmse', 'max_error', 'mean_lag')
PNGS = ('path.png', 'error.png', 'excitation.png')


def _cli(*args, cwd=None):
    env = dict(os.environ, MPLBACKEND='Agg')
    return subprocess.run([sys.executable, '-m', 'naf_agent_node.track', *args],
                          capture_output=True, text=True, timeout=300, cwd=cwd or ROOT, env=env)


def _main(capfd, *args):
    from naf_agent_node.track import main
    rc = main(list(args))
    out, err = capfd.readouterr()
    return rc, out, err


def _header(path):
    with open(path, newline='') as fh:
        return next(csv.reader(fh))


def _check_outputs(d: pathlib.Path, method: str, baselines):
    s = json.loads((d / 'summary.json').read_text())
    for k in METRICS:
        assert np.isfinite(s[k]) and s[k] >= (0 if k != 'mean_lag' else -1)
    assert s['env'] == ENV and s['method'] == method
    assert s['control_period'] == pytest.approx(0.01)
    assert set(s['baselines']) == set(baselines)
    for b in baselines:
        assert set(METRICS) <= set(s['baselines'][b])
    head = _header(d / 'track.csv')
    assert head == (['t', 'target_x', 'target_y', 'target_z', 'achieved_x', 'achieved_y',
                     'achieved_z'] + [f'{p}_{m}' for p in 'eaf' for m in MUSCLES])
    rows = np.loadtxt(d / 'track.csv', delimiter=',', skiprows=1)
    assert rows.shape == (s['steps'] + 1, len(head))
    np.testing.assert_allclose(np.diff(rows[:, 0]), 0.01, atol=1e-12)
    err = np.linalg.norm(rows[1:, 4:7] - rows[1:, 1:4], axis=1)
    assert np.sqrt(np.mean(err ** 2)) == pytest.approx(s['rmse'], rel=1e-9)
    for png in PNGS:
        assert (d / png).read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    return s


@pytest.fixture(scope='module')
def reaching_ckpt(tmp_path_factory):
    """An untrained reaching agent for point2d_6 (obs_dim 3), config/agent.yaml."""
    import gymnasium as gym
    import muscle_sim_node.envs  # noqa: F401
    from naf_agent_node.agent import NAFAgent
    from naf_agent_node.config import load_agent_config
    env = gym.make('point2d_6')
    agent = NAFAgent.for_env(env, load_agent_config(ROOT / 'config' / 'agent.yaml'), seed=0)
    env.close()
    path = tmp_path_factory.mktemp('ckpt') / 'reach.pt'
    agent.save(path)
    assert agent.obs_dim == 3
    return path


def test_baselines_write_outputs_and_cmc_beats_static_opt(tmp_path):
    res = {}
    for b in ('static_opt', 'cmc'):
        d = tmp_path / b
        r = _cli('--env', ENV, '--trajectory', CIRCLE, '--baseline', b, '--out', str(d))
        assert r.returncode == 0, r.stderr
        lines = r.stdout.strip().splitlines()
        assert len(lines) == 1 and f'{b} ' in lines[0] and 'mm' in lines[0]
        res[b] = _check_outputs(d, b, [b])
        assert res[b]['trajectory'] == CIRCLE
    assert res['cmc']['steps'] == res['static_opt']['steps'] > 50
    assert res['cmc']['rmse'] < 0.1 * res['static_opt']['rmse']
    assert res['cmc']['rmse'] < 1e-4          # 0.1 mm
    assert res['static_opt']['mean_lag'] > 0.02 > abs(res['cmc']['mean_lag'])


def test_reaching_checkpoint_runs_feed_forward(tmp_path, reaching_ckpt):
    d = tmp_path / 'agent'
    r = _cli('--env', ENV, '--trajectory', CIRCLE, '--checkpoint', str(reaching_ckpt),
             '--out', str(d))
    assert r.returncode == 0, r.stderr
    line, = r.stdout.strip().splitlines()
    assert 'agent' in line and 'static_opt' in line and 'cmc' in line
    s = _check_outputs(d, 'agent (feed-forward)', ['static_opt', 'cmc'])
    assert s['feed_forward'] is True and s['checkpoint'] == str(reaching_ckpt)
    assert s['baselines']['cmc']['rmse'] < s['baselines']['static_opt']['rmse']
    for b in ('static_opt', 'cmc'):
        assert _header(d / f'track_{b}.csv') == _header(d / 'track.csv')
    # P never reset along the way: the achieved path is continuous (no jump back to a rest point)
    rows = np.loadtxt(d / 'track.csv', delimiter=',', skiprows=1)
    assert np.max(np.linalg.norm(np.diff(rows[:, 4:7], axis=0), axis=1)) < 0.01


def test_feed_forward_observes_the_target_only(reaching_ckpt):
    """In-process: the reaching agent's observation at step k is r_{k+lead}, nothing else."""
    import gymnasium as gym
    import muscle_sim_node.envs  # noqa: F401
    from muscle_sim_node.cmc import run_tracking
    from naf_agent_node.agent import NAFAgent
    from naf_agent_node.track import AgentTracker
    env = gym.make(ENV)
    task = env.unwrapped.task
    agent = NAFAgent.load(reaching_ckpt)
    seen = []
    for lead in (0, 1):
        tr = AgentTracker(agent, env, lead)
        obs_of = tr.observation

        def spy(t, obs_of=obs_of):
            o = obs_of(t)
            seen.append((lead, t.step_index, o))
            return o
        tr.observation = spy
        run = run_tracking(task, tr, CIRCLE)
        assert len(run.t) == task.num_steps + 1
    env.close()
    for lead, k, o in seen:
        assert o.shape == (3,)
        np.testing.assert_allclose(o, task.targets[min(k + lead, task.num_steps)], atol=1e-7)


def test_tracking_observation_checkpoint(tmp_path, capfd):
    """A checkpoint sized for the tracking observation runs on it (in-process, untrained)."""
    import gymnasium as gym
    import muscle_sim_node.envs  # noqa: F401
    from naf_agent_node.agent import NAFAgent
    from naf_agent_node.config import AgentConfig
    env = gym.make(ENV)
    n_obs = env.observation_space.shape[0]
    path = tmp_path / 'trk.pt'
    cfg = AgentConfig(observation=list(env.unwrapped.components)).validate()
    NAFAgent.for_env(env, cfg, seed=1).save(path)
    env.close()
    d = tmp_path / 'out'
    rc, out, err = _main(capfd, '--env', ENV, '--trajectory', CIRCLE, '--checkpoint', str(path),
                         '--out', str(d))
    assert rc == 0, err
    s = _check_outputs(d, 'agent', ['static_opt', 'cmc'])
    assert s['feed_forward'] is False and n_obs == 3 * 6 + 6 + 6


def test_csv_trajectory_and_control_period(tmp_path, capfd):
    from muscle_sim_node.trajectories import circle, save_csv
    f = tmp_path / 'circle.csv'
    save_csv(circle(radius=0.015, lap=1.0, centre=(0.0, 0.0, 0.0), dt=0.004), f)
    d = tmp_path / 'out'
    rc, out, err = _main(capfd, '--env', ENV, '--trajectory', str(f), '--baseline', 'static_opt',
                         '--control-period', '0.02', '--out', str(d))
    assert rc == 0, err
    s = json.loads((d / 'summary.json').read_text())
    assert s['trajectory'] == str(f) and s['trajectory_kind'] == 'file'
    assert s['control_period'] == pytest.approx(0.02)
    assert s['steps'] == int(np.floor(1.1 / 0.02 + 1e-9))
    rows = np.loadtxt(d / 'track.csv', delimiter=',', skiprows=1)
    np.testing.assert_allclose(np.diff(rows[:, 0]), 0.02, atol=1e-12)


def _write(path, text):
    path.write_text(text)
    return str(path)


@pytest.fixture(scope='module')
def bad_files(tmp_path_factory, reaching_ckpt):
    from naf_agent_node.agent import NAFAgent
    d = tmp_path_factory.mktemp('bad')
    good = 't,x,y,z\n' + ''.join(f'{0.1 * i},{0.001 * i},0,0\n' for i in range(10))
    NAFAgent(5, 6, seed=0).save(d / 'obs5.pt')
    NAFAgent(3, 14, seed=0).save(d / 'act14.pt')
    return {
        'noheader': _write(d / 'noheader.csv', good.split('\n', 1)[1]),
        'nan': _write(d / 'nan.csv', good.replace('0.30000000000000004,', 'nan,')),
        'inf': _write(d / 'inf.csv', good.replace('0.2,', 'inf,')),
        'backwards': _write(d / 'back.csv', good.replace('0.5,', '0.05,')),
        'far': _write(d / 'far.csv', good + '1.0,0.5,0,0\n'),
        'garbage_ckpt': _write(d / 'garbage.pt', 'not a checkpoint\n'),
        'obs5': str(d / 'obs5.pt'), 'act14': str(d / 'act14.pt'),
        'reach': str(reaching_ckpt), 'missing': str(d / 'missing.pt'),
    }


BAD = {
    'csv without header': ['--trajectory', '{noheader}', '--baseline', 'cmc'],
    'csv nan t': ['--trajectory', '{nan}', '--baseline', 'cmc'],
    'csv inf t': ['--trajectory', '{inf}', '--baseline', 'cmc'],
    'csv t not increasing': ['--trajectory', '{backwards}', '--baseline', 'cmc'],
    'csv point far outside': ['--trajectory', '{far}', '--baseline', 'cmc'],
    'csv missing file': ['--trajectory', '/nonexistent/x.csv', '--baseline', 'cmc'],
    'spec far outside': ['--trajectory', 'circle:radius=0.5,lap=0.5', '--baseline', 'cmc'],
    'spec unknown kind': ['--trajectory', 'spiral:radius=0.02', '--baseline', 'cmc'],
    'spec unknown key': ['--trajectory', 'circle:radius=0.02,speed=3', '--baseline', 'cmc'],
    'spec not a number': ['--trajectory', 'circle:radius=abc', '--baseline', 'cmc'],
    'spec negative lap': ['--trajectory', 'circle:radius=0.02,lap=-1', '--baseline', 'cmc'],
    'unknown env': ['--env', 'nosuch_track', '--trajectory', CIRCLE, '--baseline', 'cmc'],
    'not a tracking env': ['--env', 'point2d_6', '--trajectory', CIRCLE, '--baseline', 'cmc'],
    'unknown baseline': ['--trajectory', CIRCLE, '--baseline', 'pid'],
    'neither': ['--trajectory', CIRCLE],
    'both': ['--trajectory', CIRCLE, '--baseline', 'cmc', '--checkpoint', '{reach}'],
    'bad control period': ['--trajectory', CIRCLE, '--baseline', 'cmc',
                           '--control-period', '-0.01'],
    'nan control period': ['--trajectory', CIRCLE, '--baseline', 'cmc',
                           '--control-period', 'nan'],
    'missing checkpoint': ['--trajectory', CIRCLE, '--checkpoint', '{missing}'],
    'garbage checkpoint': ['--trajectory', CIRCLE, '--checkpoint', '{garbage_ckpt}'],
    'checkpoint obs_dim 5': ['--trajectory', CIRCLE, '--checkpoint', '{obs5}'],
    'checkpoint act_dim 14': ['--trajectory', CIRCLE, '--checkpoint', '{act14}'],
}


@pytest.mark.parametrize('case', list(BAD))
def test_bad_input_one_line_exit_2(case, bad_files, tmp_path, capfd):
    args = [a.format(**bad_files) for a in BAD[case]]
    if '--env' not in args:
        args = ['--env', ENV] + args
    rc, out, err = _main(capfd, *args, '--out', str(tmp_path / 'out'))
    assert rc == 2, (out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith('track: error: '), err
    assert 'Traceback' not in err and out == ''
    assert not (tmp_path / 'out' / 'summary.json').exists()


def test_bad_input_subprocess_prints_exactly_one_line(bad_files):
    """As a command (fresh process: pybullet's import banner must not leak either)."""
    for args in (['--trajectory', bad_files['noheader'], '--baseline', 'cmc'],
                 ['--trajectory', CIRCLE, '--checkpoint', bad_files['obs5']]):
        r = _cli('--env', ENV, *args, '--out', '/nonexistent-dir-never-made')
        assert r.returncode == 2
        assert r.stdout == ''
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith('track: error: '), r.stderr
