"""Issue 2: the installed tree is what `ros2 run` resolves, and the interfaces work over DDS."""
import os
import pathlib
import signal
import subprocess
import time

import pytest

from ros_helpers import ROOT, executable, ros_env, start_python, stop, wait_for

EXECUTABLES = ['muscle_sim_node', 'naf_agent_node', 'episode_recorder', 'muscle_naf_bringup']


def _ament_prefixes():
    return [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]


@pytest.mark.parametrize('package', ['muscle_naf', 'muscle_naf_msgs'])
def test_ament_index_marker(package):
    markers = [pathlib.Path(p, 'share/ament_index/resource_index/packages', package)
               for p in _ament_prefixes()]
    assert any(m.is_file() for m in markers), f'no ament index marker for {package} in {markers}'


def resolve_like_ros2run(name: str) -> pathlib.Path:
    """What `ros2 run muscle_naf <name>` executes (ros2run.api.get_executable_path)."""
    return pathlib.Path(executable(name))


@pytest.mark.parametrize('executable', EXECUTABLES)
def test_executable_installed_where_ros2_run_looks(executable):
    path = resolve_like_ros2run(executable)
    assert path.is_file(), path
    assert os.access(path, os.X_OK), f'{path} is not executable'


def test_package_share_has_config_and_manifest():
    from ament_index_python.packages import get_package_share_directory
    share = pathlib.Path(get_package_share_directory('muscle_naf'))
    assert (share / 'package.xml').is_file()
    assert sorted(p.name for p in (share / 'config').glob('*.yaml')), 'no config installed'


ALL_INTERFACES = {
    'muscle_naf_msgs.msg': ['MuscleExcitation', 'StepFeedback', 'EpisodeSummary', 'MuscleLayout'],
    'muscle_naf_msgs.srv': ['ResetEpisode'],
}


def test_every_interface_imports():
    import importlib
    for module, names in ALL_INTERFACES.items():
        mod = importlib.import_module(module)
        for name in names:
            assert hasattr(mod, name), f'{module}.{name} missing'


# A sample of every message type with every field set to a non-default value; the
# subscriber process prints repr() of what it received and the test compares it.
SAMPLES = r'''
from geometry_msgs.msg import Point
from muscle_naf_msgs.msg import MuscleExcitation, StepFeedback, EpisodeSummary, MuscleLayout
def samples():
    ex = MuscleExcitation(episode=3, step=7, excitation=[0.0, 0.25, 1.0])
    ex.header.frame_id = 'world'; ex.header.stamp.sec = 12
    fb = StepFeedback(episode=3, step=8, target=Point(x=0.01, y=0.0, z=-0.02),
                      point_mass=Point(x=0.011, y=0.0, z=-0.019), distance=0.0014,
                      reward=0.125, terminal=True, truncated=False,
                      excitation=[0.5, 0.5], muscle_force=[0.2, 0.3])
    fb.header.frame_id = 'world'
    es = EpisodeSummary(episode=4, mode='evaluate', env_namespace='env_1', steps=17,
                        total_reward=6.5, final_distance=0.003, success=True, total_steps=99)
    ml = MuscleLayout(env_name='point2d_6', dimension=2, muscle_names=['m0', 'm1'],
                      anchors=[Point(x=0.1), Point(z=0.1)], muscle_models=['linear_axial'] * 2,
                      max_force=[1.0, 1.0], success_threshold=0.005, mass=0.001,
                      control_period=0.1, max_episode_steps=200,
                      domain_min=Point(x=-0.04, z=-0.04), domain_max=Point(x=0.04, z=0.04))
    return {'step_feedback': fb, 'excitation': ex, 'episode_summary': es, 'muscle_layout': ml}
'''

SUBSCRIBER = SAMPLES + r'''
import sys, rclpy
from rclpy.node import Node
rclpy.init()
node = Node('interface_echo')
from rclpy.serialization import deserialize_message, serialize_message
got = {}
# float32 fields round on the wire: compare with the same message after a local round trip.
expected = {t: deserialize_message(serialize_message(m), type(m)) for t, m in samples().items()}
for topic, msg in expected.items():
    node.create_subscription(type(msg), topic, lambda m, t=topic: got.setdefault(t, m), 10)
print('READY', flush=True)
import time
deadline = time.monotonic() + 20
while len(got) < len(expected) and time.monotonic() < deadline:
    rclpy.spin_once(node, timeout_sec=0.1)
for topic in sorted(expected):
    print('RESULT', topic, got.get(topic) == expected[topic], flush=True)
rclpy.try_shutdown()
'''

PUBLISHER = SAMPLES + r'''
import rclpy, time
from rclpy.node import Node
rclpy.init()
node = Node('interface_source')
pubs = {t: node.create_publisher(type(m), t, 10) for t, m in samples().items()}
deadline = time.monotonic() + 20
while time.monotonic() < deadline:
    if all(p.get_subscription_count() > 0 for p in pubs.values()):
        break
    time.sleep(0.05)
time.sleep(0.2)
for topic, msg in samples().items():
    pubs[topic].publish(msg)
time.sleep(1.0)
rclpy.try_shutdown()
'''


def test_every_message_type_crosses_processes_intact():
    env = ros_env()
    sub = start_python(SUBSCRIBER, env=env)
    # Fast DDS may log a shared-memory port warning first (stale /dev/shm locks of killed
    # processes; it falls back to UDP): skip lines until READY.
    for line in sub.stdout:
        if line.strip() == 'READY':
            break
    pub = start_python(PUBLISHER, env=env)
    try:
        out, _ = sub.communicate(timeout=40)
    finally:
        stop(pub)
    results = [line.split() for line in out.splitlines() if line.startswith('RESULT')]
    assert len(results) == 4, out
    for _, topic, ok in results:
        assert ok == 'True', f'{topic} arrived altered or not at all:\n{out}'


def test_reset_episode_service_types_roundtrip_serialization():
    from rclpy.serialization import deserialize_message, serialize_message
    from muscle_naf_msgs.srv import ResetEpisode
    req = ResetEpisode.Request(use_target=True)
    req.target.x = 0.02
    assert deserialize_message(serialize_message(req), ResetEpisode.Request) == req
    resp = ResetEpisode.Response(success=False, message='non-finite target')
    resp.feedback.episode = 5
    assert deserialize_message(serialize_message(resp), ResetEpisode.Response) == resp


@pytest.mark.parametrize('executable,args', [
    ('muscle_sim_node', ['--ros-args', '-p', 'env:=point2d_6']),
    ('naf_agent_node', ['--ros-args', '-p', 'mode:=train', '-p', 'run_dir:={tmp}']),
    ('episode_recorder', ['--ros-args', '-p', 'output_dir:={tmp}']),
])
def test_executable_starts_runs_and_stops_cleanly(executable, args, tmp_path):
    """Start each node the way `ros2 run` does, check it stays up, stop it with Ctrl-C. It is
    up once it has logged as its node (imports take seconds on a loaded machine)."""
    argv = [str(resolve_like_ros2run(executable))] + [a.format(tmp=tmp_path) for a in args]
    log = tmp_path / 'output.log'
    with open(log, 'w') as f:
        proc = subprocess.Popen(argv, env=ros_env(), stdout=f, stderr=subprocess.STDOUT,
                                text=True, cwd=tmp_path)
    try:
        wait_for(lambda: proc.poll() is not None or f'[{executable}]' in log.read_text(), 60,
                 what=f'{executable} to log as its node')
        time.sleep(1.0)
        assert proc.poll() is None, f'{executable} exited early:\n{log.read_text()}'
    finally:
        stop(proc, signal.SIGINT)
    out = log.read_text()
    assert proc.returncode == 0, f'{executable} exited with {proc.returncode}:\n{out}'
    assert 'Traceback' not in out, out


def test_bringup_help_and_bad_arguments():
    exe = str(resolve_like_ros2run('muscle_naf_bringup'))
    ok = subprocess.run([exe, '--help'], capture_output=True, text=True, timeout=30)
    assert ok.returncode == 0 and 'train' in ok.stdout
    bad = subprocess.run([exe, 'evaluate', '--env', 'point2d_6'], capture_output=True,
                         text=True, timeout=30, env=ros_env())
    assert bad.returncode == 2 and 'checkpoint' in bad.stderr
