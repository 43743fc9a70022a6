"""The real ROS 2 command line against the stack: ros2 pkg / interface / run / node / param /
topic / service, and `ros2 launch muscle_naf train.launch.py` end to end (it exits by itself
after the evaluation, Ctrl-C saves a checkpoint, an agent failure makes it exit 1). That the
launch file and muscle_naf_bringup start the same nodes: test_launch_equivalence.py.

Skipped when `ros2` is not on PATH (tools/test.sh puts it there when it can). With the ros2
tools on the path, pytest needs `-p no:launch_testing -p no:launch_ros` (as tools/test.sh
passes): those plugins of launch_testing do not load under the pinned pytest. Every process
runs in a session of its own on this test process's ROS_DOMAIN_ID (loopback only) and is
killed as a group at the end; the verbs run with --no-daemon where they offer it, and the
daemon of this domain is stopped at the end in case one was started anyway.
"""
import json
import os
import pathlib
import re
import shutil
import signal
import subprocess
import threading
import time

import pytest
import yaml

from ros_helpers import ROOT, ros_env, wait_for

pytestmark = pytest.mark.skipif(
    shutil.which('ros2') is None,
    reason='no ros2 command on PATH (a ROS 2 install, or source build/ros2tools/activate.sh '
           'made by ../shared/tools/ros2-cli-setup.sh; tools/test.sh does that when it can)')

EXECUTABLES = {'muscle_sim_node', 'naf_agent_node', 'episode_recorder', 'muscle_naf_bringup',
               'bag_replay', 'bag_report', 'bag_recover', 'muscle_naf_stack'}
SIM_PARAMS = ROOT / 'config' / 'point2d_6.yaml'


@pytest.fixture(scope='module')
def env(tmp_path_factory):
    log_dir = tmp_path_factory.mktemp('ros_logs')
    environ = ros_env(ROS_LOG_DIR=log_dir)
    yield environ
    subprocess.run(['ros2', 'daemon', 'stop'], env=environ, capture_output=True, timeout=30)


def ros2(env, *args, timeout=60, check=True):
    res = subprocess.run(['ros2', *args], env=env, capture_output=True, text=True,
                         timeout=timeout)
    if check:
        assert res.returncode == 0, f'ros2 {" ".join(args)}: {res.returncode}\n' \
                                    f'{res.stdout}\n{res.stderr}'
    return res


class Group:
    """A command in a session of its own, output read line by line (with the time seen)."""

    def __init__(self, argv, env, log: pathlib.Path | None = None):
        self.lines: list[tuple[float, str]] = []
        out = open(log, 'w') if log else subprocess.PIPE
        # SIGINT at its default, as a terminal's foreground program has it: a shell's background
        # job (a CI runner's, say) starts programs with SIGINT ignored, and Python, hence ros2
        # launch, then keeps ignoring it
        self.proc = subprocess.Popen(argv, env=env, stdout=out, stderr=subprocess.STDOUT,
                                     text=True, start_new_session=True,
                                     preexec_fn=lambda: signal.signal(signal.SIGINT,
                                                                      signal.SIG_DFL))
        if log:
            out.close()
        else:
            threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append((time.monotonic(), line))

    def output(self) -> str:
        return ''.join(line for _, line in self.lines)

    def wait_line(self, pattern, timeout) -> tuple[float, re.Match]:
        def found():
            for t, line in list(self.lines):
                m = re.search(pattern, line)
                if m:
                    return t, m
            if self.proc.poll() is not None:
                raise AssertionError(f'exited ({self.proc.returncode}) before {pattern!r}:\n'
                                     f'{self.output()[-3000:]}')
        return wait_for(found, timeout, interval=0.1, what=pattern)

    def alive(self) -> bool:
        """Any process left in the session (the command's children too)?"""
        try:
            os.killpg(self.proc.pid, 0)
            return True
        except ProcessLookupError:
            return False

    def signal(self, sig):
        try:
            os.killpg(self.proc.pid, sig)
        except ProcessLookupError:
            pass

    def wait_exit(self, timeout: float):
        """Wait for the command to exit; on a timeout an AssertionError with what is still
        running in its session and the end of its output (what a hang needs to be told apart)."""
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            ps = subprocess.run(['ps', '-o', 'pid,ppid,stat,etime,wchan:20,args', '-s',
                                 str(self.proc.pid)], capture_output=True, text=True).stdout
            raise AssertionError(f'{self.proc.args[:3]} still running {timeout:g} s after the '
                                 f'signal; its session:\n{ps}\noutput:\n{self.output()[-4000:]}'
                                 ) from None

    def stop(self, timeout=30.0):
        """SIGINT to the whole session (what Ctrl-C in a terminal does), SIGKILL if it hangs."""
        self.signal(signal.SIGINT)
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            pass
        self.signal(signal.SIGKILL)
        self.proc.wait(timeout=10)


def test_pkg_executables_lists_every_executable(env):
    out = ros2(env, 'pkg', 'executables', 'muscle_naf').stdout
    assert {line.split()[1] for line in out.splitlines()} == EXECUTABLES, out


def test_interface_show_works_for_every_interface_of_muscle_naf_msgs(env):
    from ament_index_python.packages import get_package_share_directory
    share = pathlib.Path(get_package_share_directory('muscle_naf_msgs'))
    on_disk = {f'muscle_naf_msgs/{p.parent.name}/{p.stem}'
               for kind in ('msg', 'srv', 'action') for p in (share / kind).glob(f'*.{kind}')}
    listed = set(ros2(env, 'interface', 'package', 'muscle_naf_msgs').stdout.split())
    assert listed == on_disk and any('/srv/' in n for n in listed), (listed, on_disk)
    for name in sorted(listed):
        out = ros2(env, 'interface', 'show', name).stdout
        assert out.strip(), name
        if '/srv/' in name:
            assert '\n---\n' in out, out
        if '/action/' in name:    # goal --- result --- feedback
            assert out.count('\n---\n') == 2, out


# --- ros2 run, node, param, topic, service against running nodes -----------------------------

@pytest.fixture(scope='class')
def nodes(env, tmp_path_factory):
    """The simulator (params file, realtime mode), an agent waiting for a simulator that does
    not exist (namespace 'absent') and a recorder, each started by `ros2 run`."""
    tmp = tmp_path_factory.mktemp('nodes')
    run = ['ros2', 'run', 'muscle_naf']
    argvs = {
        '/muscle_sim_node': [*run, 'muscle_sim_node', '--ros-args', '--params-file',
                             str(SIM_PARAMS), '-p', 'mode:=realtime'],
        '/naf_agent_node': [*run, 'naf_agent_node', '--ros-args', '-p', 'mode:=train',
                            '-p', 'env_namespaces:=["absent"]', '-p', f'run_dir:={tmp / "run"}',
                            '-p', 'progress_period:=2.0'],
        '/episode_recorder': [*run, 'episode_recorder', '--ros-args',
                              '-p', f'output_dir:={tmp / "bags"}'],
    }
    groups = {name: Group(argv, env, tmp / f'{name[1:]}.log') for name, argv in argvs.items()}
    try:
        def all_listed():
            for name, g in groups.items():
                assert g.proc.poll() is None, \
                    f'{name} exited: {(tmp / f"{name[1:]}.log").read_text()[-2000:]}'
            return set(groups) <= set(node_list(env))
        wait_for(all_listed, 90, interval=1.0, what='the three nodes in `ros2 node list`')
        yield groups
    finally:
        for g in groups.values():
            g.signal(signal.SIGINT)
        for g in groups.values():
            g.stop()


def node_list(env) -> list:
    # without the daemon, discovery happens within the verb's spin time
    return ros2(env, 'node', 'list', '--no-daemon', '--spin-time', '3').stdout.split()


def param(env, verb, node, *args, timeout=60):
    return ros2(env, 'param', verb, node, *args, '--no-daemon', '--timeout', '20',
                timeout=timeout)


def feedback_once(env):
    return ros2(env, 'topic', 'echo', '--once', '--no-daemon', '--timeout', '30',
                '/step_feedback', 'muscle_naf_msgs/msg/StepFeedback', timeout=60).stdout


@pytest.mark.usefixtures('nodes')
class TestRunningNodes:

    def test_ros2_run_starts_each_node_and_node_list_sees_it(self, env, nodes):
        assert all(g.proc.poll() is None for g in nodes.values())
        wanted = {'/muscle_sim_node', '/naf_agent_node', '/episode_recorder'}
        wait_for(lambda: wanted <= set(node_list(env)), 30, interval=1.0, what=str(wanted))

    def test_param_describe_and_get_show_declared_descriptions_and_values(self, env):
        out = param(env, 'describe', '/muscle_sim_node', 'control_period').stdout
        assert 'Type: double' in out and 'Simulated time per control step' in out, out
        assert 'Read only: true' in out and 'Max value: 10.0' in out, out
        out = param(env, 'describe', '/naf_agent_node', 'train_steps').stdout
        assert 'Type: integer' in out and 'environment steps after which training' in out, out
        assert 'Max value: 10000000000' in out, out
        assert param(env, 'get', '/muscle_sim_node', 'mode').stdout.strip() == \
            'String value is: realtime'
        assert param(env, 'get', '/muscle_sim_node', 'env').stdout.strip() == \
            'String value is: point2d_6'
        assert param(env, 'get', '/naf_agent_node', 'env_namespaces').stdout.strip() == \
            "String values are: ['absent']"
        assert param(env, 'get', '/naf_agent_node', 'progress_period').stdout.strip() == \
            'Double value is: 2.0'

    def test_param_set_refuses_read_only_parameters_and_applies_the_writable_ones(self, env):
        res = param(env, 'set', '/muscle_sim_node', 'seed', '5')
        assert 'Setting parameter failed' in res.stderr and 'read-only' in res.stderr, res
        assert param(env, 'get', '/muscle_sim_node', 'seed').stdout.strip() == \
            'Integer value is: 0'
        res = param(env, 'set', '/naf_agent_node', 'eval_episodes', '7')
        assert 'Setting parameter failed' in res.stderr, res
        for node, name, value, shown in (
                ('/muscle_sim_node', 'visualization_period', '0.5', 'Double value is: 0.5'),
                ('/naf_agent_node', 'progress_period', '1.5', 'Double value is: 1.5')):
            res = param(env, 'set', node, name, value)
            assert 'Set parameter successful' in res.stdout, (node, name, res)
            assert param(env, 'get', node, name).stdout.strip() == shown
        res = param(env, 'set', '/naf_agent_node', 'progress_period', '-1.0')  # out of range
        assert 'Setting parameter failed' in res.stderr, res

    def test_topic_echo_once_prints_a_step_feedback(self, env):
        out = feedback_once(env)
        for field in ('episode:', 'step:', 'target:', 'point_mass:', 'reward:', 'terminal:',
                      'truncated:', 'distance:', 'frame_id: world'):
            assert field in out, (field, out)

    def test_topic_hz_reports_the_control_rate(self, env):
        hz = Group(['ros2', 'topic', 'hz', '--window', '30', '/step_feedback'], env)
        try:
            time.sleep(10)
        finally:
            hz.stop(timeout=10)
        rates = [float(r) for r in re.findall(r'average rate: ([0-9.]+)', hz.output())]
        assert rates, hz.output()
        # control_period 0.1 s, realtime_factor 1: 10 Hz (a loaded machine runs late)
        assert 6.0 <= rates[-1] <= 12.0, hz.output()

    def test_service_call_reset_episode_sets_the_target(self, env):
        res = ros2(env, 'service', 'call', '/reset_episode', 'muscle_naf_msgs/srv/ResetEpisode',
                   '{use_target: true, target: {x: 0.01, y: 0.0, z: 0.0}}', timeout=60)
        assert 'success=True' in res.stdout, res.stdout
        assert 'target=geometry_msgs.msg.Point(x=0.01, y=0.0, z=0.0)' in res.stdout, res.stdout
        episode = int(re.search(r'episode=(\d+)', res.stdout).group(1))
        out = feedback_once(env)
        target = yaml.safe_load(out.split('---')[0])['target']
        assert yaml.safe_load(out.split('---')[0])['episode'] == episode, (res.stdout, out)
        assert target == {'x': 0.01, 'y': 0.0, 'z': 0.0}, out


# --- ros2 launch -----------------------------------------------------------------------------

def launch(env, *args):
    return Group(['ros2', 'launch', 'muscle_naf', 'train.launch.py', *args], env)


@pytest.mark.parametrize('compose', ['false', 'true'])
def test_launch_exits_by_itself_after_the_evaluation_and_groups_bags_like_the_bringup(
        env, tmp_path, compose):
    run = tmp_path / 'run'
    g = launch(env, 'env:=point2d_6', 'train_steps:=2000', 'eval_episodes:=30', f'run_dir:={run}',
               f'compose:={compose}')
    try:
        evaluated, _ = g.wait_line(r'EVALUATION n=30 ', 300)
        g.proc.wait(timeout=60)
        exited = time.monotonic()
    finally:
        g.stop()
    out = g.output()
    print(f'\nros2 launch exited {exited - evaluated:.1f} s after the EVALUATION line')
    assert g.proc.returncode == 0, out[-3000:]
    assert exited - evaluated <= 10.0, out[-3000:]
    assert not g.alive(), 'a node outlived ros2 launch'
    assert json.loads((run / 'evaluation.json').read_text())['n'] == 30
    assert 'step_feedback lost: 0 steps, 0 whole episodes' in out, out[-3000:]
    # ~130 episodes: one bag of 200 (the bringup's split), not one per episode
    bags = sorted(p.parent.name for p in (run / 'bags' / 'env').glob('*/metadata.yaml'))
    assert bags and len(bags) <= 5, bags
    assert bags[0].endswith('_ep000000-000199'), bags
    assert list((run / 'logs' / 'ros').glob('*.log')), 'no node log in <run>/logs/ros'


@pytest.mark.parametrize('to', ['launch', 'session'])
def test_launch_sigint_mid_training_stops_every_node_and_saves_the_checkpoint(env, tmp_path, to):
    """SIGINT to ros2 launch alone (it signals the nodes), or to the whole session (Ctrl-C in
    a terminal: every node gets it twice). The simulator sometimes dies of the second one
    (rclpy's take_message RuntimeError while its context shuts down): not asserted there."""
    from naf_agent_node.agent import NAFAgent
    run = tmp_path / 'run'
    g = launch(env, 'steps:=1000000', f'run_dir:={run}')
    csv = run / 'episodes_train.csv'
    try:
        g.wait_line(r'naf_agent_node.*train mode', 120)
        try:
            wait_for(lambda: csv.is_file() and csv.stat().st_size > 200, 180, interval=0.5,
                     what='training episodes')
        except AssertionError as err:
            raise AssertionError(f'{err}; launch output:\n{g.output()[-4000:]}') from None
        if to == 'launch':
            g.proc.send_signal(signal.SIGINT)
        else:
            g.signal(signal.SIGINT)
        g.wait_exit(40)
        wait_for(lambda: not g.alive(), 20, what='every node to stop')
    finally:
        g.stop()
    out = g.output()
    assert g.proc.returncode == 0, out[-3000:]   # ros2 launch: 0 after Ctrl-C
    clean = ['naf_agent_node', 'episode_recorder'] + ['muscle_sim_node'] * (to == 'launch')
    for node in clean:
        assert re.search(rf'\[{node}-\d+\]: process has finished cleanly', out), \
            (node, out[-3000:])
    agent = NAFAgent.load(run / 'checkpoint_latest.pt')
    assert agent.total_steps > 0 and agent.episodes >= 1


def test_launch_exits_1_when_the_agent_fails(env, tmp_path):
    g = launch(env, 'steps:=1000000', 'record:=false', f'run_dir:={tmp_path / "run"}')
    try:
        _, m = g.wait_line(r'\[naf_agent_node-\d+\]: process started with pid \[(\d+)\]', 60)
        g.wait_line(r'naf_agent_node.*train mode', 120)
        os.kill(int(m.group(1)), signal.SIGKILL)
        g.wait_exit(40)
        wait_for(lambda: not g.alive(), 20, what='the simulator to stop')
    finally:
        g.stop()
    out = g.output()
    assert g.proc.returncode == 1, out[-3000:]
    assert 'naf_agent_node exited with code -9' in out, out[-3000:]


def test_launch_restarts_a_simulator_that_dies(env, tmp_path):
    """The launch's part: the simulator comes back (whether the agent resumes with it is the
    agent's, test_faults.py)."""
    run = tmp_path / 'run'
    g = launch(env, 'steps:=1000000', 'record:=false', f'run_dir:={run}')
    csv = run / 'episodes_train.csv'
    started = r'\[muscle_sim_node-\d+\]: process started with pid \[(\d+)\]'
    try:
        _, m = g.wait_line(started, 60)
        wait_for(lambda: csv.is_file() and csv.stat().st_size > 100, 180, interval=0.5,
                 what='training episodes')
        os.kill(int(m.group(1)), signal.SIGKILL)
        wait_for(lambda: len(re.findall("muscle_sim_node]: env 'point2d_6'", g.output())) == 2,
                 60, interval=0.2, what='the restarted simulator')
        g.proc.send_signal(signal.SIGINT)
        g.wait_exit(40)
        wait_for(lambda: not g.alive(), 20, what='every node to stop')
    finally:
        g.stop()
    out = g.output()
    assert g.proc.returncode == 0, out[-3000:]
    assert len(re.findall(started, out)) == 2, out[-3000:]


def test_launch_refuses_a_bad_configuration_before_starting_any_node(env, tmp_path):
    g = launch(env, 'env:=no_such_env', f'run_dir:={tmp_path / "run"}')
    try:
        g.proc.wait(timeout=60)
    finally:
        g.stop()
    out = g.output()
    assert g.proc.returncode == 1, out
    assert "no_such_env: field '<name>': unknown layout" in out and 'process started' not in out, out
    assert not (tmp_path / 'run').exists()
