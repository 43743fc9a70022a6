"""Issue 7: untrusted checkpoints, configuration validated before any node starts, traffic
isolation by default, and no file written outside the run folder (real processes)."""
import os
import pathlib
import pickle
import subprocess
import time

import pytest
import torch

from ros_helpers import ros_env, stop, wait_for

from test_faults import child_pids, executable


class _Evil:
    """Unpickling this creates a file (a stand-in for any code a pickle can run)."""
    flag = None

    def __reduce__(self):
        return (open, (str(_Evil.flag), 'w'))


def make_evil(tmp_path, kind):
    _Evil.flag = tmp_path / f'pwned_{kind}'
    path = tmp_path / f'evil_{kind}.pt'
    obj = {'format': 'muscle_naf/naf_agent', 'version': 1, 'x': _Evil()}
    if kind == 'torch':
        torch.save(obj, path)          # the zip format torch.save writes
    else:
        with open(path, 'wb') as f:    # a plain pickle (the legacy format)
            pickle.dump(obj, f)
    return path, _Evil.flag


def bringup(*args, cwd=None, env=None, timeout=120):
    return subprocess.run([executable('muscle_naf_bringup'), *args], env=env or ros_env(),
                          cwd=cwd, capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize('kind', ['torch', 'pickle'])
def test_malicious_checkpoint_runs_nothing_in_the_agent_node_or_the_bringup(tmp_path, kind):
    path, flag = make_evil(tmp_path, kind)
    agent = subprocess.run([executable('naf_agent_node'), '--ros-args', '-p', 'mode:=train',
                            '-p', f'run_dir:={tmp_path / "run"}', '-p', f'checkpoint:={path}'],
                           env=ros_env(), capture_output=True, text=True, timeout=60)
    out = agent.stdout + agent.stderr
    assert agent.returncode == 2 and 'Traceback' not in out, out
    lines = [ln for ln in out.splitlines() if ln.startswith('naf_agent_node: ')]
    assert len(lines) == 1 and 'refused by the safe loader' in lines[0], out
    assert 'nothing in it was run' in lines[0] and 'weights_only` set to `False' not in out
    res = bringup('evaluate', '--checkpoint', str(path), '--run-dir', str(tmp_path / 'run2'))
    assert res.returncode == 2 and res.stdout == '', res.stdout + res.stderr
    assert res.stderr.count('\n') == 1 and 'refused by the safe loader' in res.stderr
    assert not flag.exists(), 'the pickle ran code'
    assert not (tmp_path / 'run2').exists(), 'the bringup started before validating'


BAD_ARGS = [
    (['train', '--env', 'no_such_env'], "no_such_env: field '<name>': unknown layout"),
    (['train', '--env', '{tmp}/missing.yaml'], 'missing.yaml: no such file'),
    (['train', '--env', '{tmp}/bad_layout.yaml'], "unknown layout"),
    (['train', '--env', '{tmp}/not_yaml.yaml'], 'not a readable params file'),
    (['train', '--env', '{tmp}/bad_numbers.yaml'], 'max_episode_steps must be a number >= 0'),
    (['train', '--agent-config', '{tmp}/missing_agent.yaml'], 'agent config not found'),
    (['train', '--agent-config', '{tmp}/bad_agent.yaml'], "unknown key 'lr_typo'"),
    (['train', '--set', 'lr=-1'], 'lr=-1.0: must be > 0'),
    (['train', '--set', 'batch_size=many'], 'batch_size'),
    (['train', '--set', 'nonsense'], "expected key=value"),
    (['train', '--steps', '-1'], '--steps -1: must be >= 0'),
    (['train', '--num-sims', '0'], '--num-sims 0'),
    (['train', '--domain-id', '500'], '--domain-id 500'),
    (['evaluate'], 'evaluate needs --checkpoint'),
    (['evaluate', '--checkpoint', '{tmp}/missing.pt'], 'no such checkpoint file'),
    (['evaluate', '--checkpoint', '{tmp}/garbage.pt'], 'not a loadable NAF checkpoint'),
    (['evaluate', '--env', 'point2d_14', '--checkpoint', '{tmp}/good.pt'],
     'checkpoint is for 6 muscles'),
]


def test_bad_configuration_exits_2_before_any_node_starts(tmp_path, capsys):
    from naf_agent_node.agent import NAFAgent
    (tmp_path / 'bad_layout.yaml').write_text('/**:\n  ros__parameters:\n    env: no_layout_x\n')
    (tmp_path / 'not_yaml.yaml').write_text('/**: [unclosed\n')
    (tmp_path / 'bad_numbers.yaml').write_text(
        '/**:\n  ros__parameters:\n    env: point2d_6\n    max_episode_steps: -3\n')
    (tmp_path / 'bad_agent.yaml').write_text('lr_typo: 0.1\n')
    (tmp_path / 'garbage.pt').write_bytes(os.urandom(300))
    NAFAgent(3, 6).save(tmp_path / 'good.pt')
    from muscle_naf import bringup as bringup_module
    run = tmp_path / 'run'
    for k, (args, expected) in enumerate(BAD_ARGS):
        args = [a.replace('{tmp}', str(tmp_path)) for a in args] + ['--run-dir', str(run)]
        if k < 2:  # the real command (exit code of the process)
            res = bringup(*args)
            code, stdout, stderr = res.returncode, res.stdout, res.stderr
        else:      # the same main(), in this process (fast)
            capsys.readouterr()
            code = bringup_module.main(args)
            stdout, stderr = capsys.readouterr()
        assert code == 2, (args, stdout, stderr)
        assert stdout == '' and 'Traceback' not in stderr, (args, stderr)
        assert stderr.startswith('muscle_naf_bringup: error: ') and \
            stderr.count('\n') == 1, (args, stderr)
        assert expected in stderr, (args, stderr)
        assert not run.exists(), f'{args}: the run folder was created'


def snapshot(folder: pathlib.Path) -> set:
    return {str(p.relative_to(folder)) for p in folder.rglob('*')}


def test_bringup_isolates_by_default_and_writes_only_under_its_run_folder(tmp_path):
    home, cwd = tmp_path / 'home', tmp_path / 'cwd'
    home.mkdir()
    cwd.mkdir()
    env = ros_env(HOME=str(home))
    for key in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_LOG_DIR', 'ROS_HOME',
                'XDG_CACHE_HOME', 'XDG_CONFIG_HOME', 'MPLCONFIGDIR'):
        env.pop(key, None)
    before_home, before_cwd = snapshot(home), snapshot(cwd)
    proc = subprocess.Popen([executable('muscle_naf_bringup'), 'train', '--steps', '300',
                             '--eval-episodes', '2', '--quiet', '--set', 'warmup_steps=50'],
                            env=env, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    try:
        children = wait_for(lambda: len(child_pids(proc.pid)) >= 3 and child_pids(proc.pid),
                            60, what='the nodes')
        time.sleep(0.5)
        seen = {}
        for pid in children:
            try:
                raw = pathlib.Path(f'/proc/{pid}/environ').read_bytes()
            except OSError:
                continue
            child_env = dict(kv.split('=', 1) for kv in raw.decode().split('\0') if '=' in kv)
            seen[pid] = (child_env.get('ROS_DOMAIN_ID'),
                         child_env.get('ROS_AUTOMATIC_DISCOVERY_RANGE'))
        out, _ = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            out = stop(proc)
    assert proc.returncode == 0, out
    assert len(seen) >= 3, seen  # recorder, simulator, agent
    domains = {d for d, _ in seen.values()}
    assert len(domains) == 1 and None not in domains and domains != {'0'}, seen
    assert {r for _, r in seen.values()} == {'LOCALHOST'}, seen
    assert f'ROS_DOMAIN_ID={domains.pop()} (loopback only)' in out
    # Nothing in HOME (no ~/.ros/log, caches, configs); in cwd only the run folder.
    assert snapshot(home) == before_home, sorted(snapshot(home) - before_home)
    new = snapshot(cwd) - before_cwd
    runs = sorted((cwd / 'runs').iterdir())
    assert len(runs) == 1, runs
    run = runs[0].relative_to(cwd)
    assert all(p == 'runs' or p == str(run) or p.startswith(f'{run}/') for p in new), new
    files = {p for p in new if (cwd / p).is_file()}
    assert any(p.endswith('checkpoint_final.pt') for p in files)
    assert any('/logs/ros/' in p for p in files), 'rcl file logs not in the run folder'
    assert any(p.endswith('.mcap') for p in files)
