"""A trajectory from a rosbag2 bag's PoseStamped / PointStamped stream (rosbags, no ROS)."""
import numpy as np
import pytest

from muscle_sim_node.tracking import TrackingTask
from muscle_sim_node.trajectories import TrajectoryError, circle
from muscle_sim_node.trajectory_bag import is_bag, load_bag


def write_bag(folder, streams, storage='mcap'):
    """streams: {topic: (msgtype, [(t s, (x, y, z), frame), ...])}."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_JAZZY)
    Pose, Point, PointStamped, PoseStamped, Header, Time, Quat = (
        ts.types[n] for n in ('geometry_msgs/msg/Pose', 'geometry_msgs/msg/Point',
                              'geometry_msgs/msg/PointStamped', 'geometry_msgs/msg/PoseStamped',
                              'std_msgs/msg/Header', 'builtin_interfaces/msg/Time',
                              'geometry_msgs/msg/Quaternion'))
    plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
    with Writer(folder, version=8, storage_plugin=plugin) as w:
        for topic, (msgtype, samples) in streams.items():
            conn = w.add_connection(topic, msgtype, typestore=ts)
            for i, (t, (x, y, z), frame) in enumerate(samples):
                sec = int(t)
                head = Header(stamp=Time(sec=sec, nanosec=int(round((t - sec) * 1e9))),
                              frame_id=frame)
                p = Point(x=float(x), y=float(y), z=float(z))
                msg = PoseStamped(header=head, pose=Pose(position=p, orientation=Quat(
                    x=0.0, y=0.0, z=0.0, w=1.0))) if msgtype.endswith('PoseStamped') \
                    else PointStamped(header=head, point=p)
                w.write(conn, 1000 + i, ts.serialize_cdr(msg, msgtype))
    return folder


@pytest.fixture(scope='module')
def task():
    t = TrackingTask('point2d_6', seed=0)
    yield t
    t.close()


def samples(traj, t0=100.0, frame='world'):
    return [(t0 + t, x, frame) for t, x in zip(traj.t, traj.positions)]


def test_a_pose_stream_becomes_the_trajectory_it_was(tmp_path, task):
    ref = circle(0.01, 0.5, centre=task.domain.rest, dt=0.005)
    bag = write_bag(tmp_path / 'poses', {'/plan': ('geometry_msgs/msg/PoseStamped', samples(ref))})
    assert is_bag(bag) and is_bag(next(bag.glob('*.mcap')))
    got = load_bag(bag, domain=task.domain)
    np.testing.assert_allclose(got.t, ref.t, atol=1e-9)
    np.testing.assert_allclose(got.positions, ref.positions, atol=1e-12)
    on_grid = load_bag(bag, period=task.period, domain=task.domain)
    np.testing.assert_allclose(np.diff(on_grid.t), task.period, atol=1e-12)
    task.reset(on_grid)                         # the task follows it
    assert task.num_steps == len(on_grid) - 1


def test_point_streams_topics_and_bad_bags(tmp_path, task):
    ref = circle(0.01, 0.5, centre=task.domain.rest, dt=0.01)
    two = write_bag(tmp_path / 'two', {
        '/a': ('geometry_msgs/msg/PointStamped', samples(ref)),
        '/b': ('geometry_msgs/msg/PointStamped', samples(ref, frame='map'))})
    with pytest.raises(TrajectoryError, match='give the topic'):
        load_bag(two)
    assert len(load_bag(two, '/a')) == len(ref)
    with pytest.raises(TrajectoryError, match="frame 'map'"):
        load_bag(two, '/b')
    with pytest.raises(TrajectoryError, match="no PoseStamped/PointStamped topic '/c'"):
        load_bag(two, '/c')
    back = samples(ref)
    back[3] = (back[1][0], back[3][1], 'world')
    with pytest.raises(TrajectoryError, match='times must increase'):
        load_bag(write_bag(tmp_path / 'back', {'/a': ('geometry_msgs/msg/PointStamped', back)}))
    far = [(t, (0.5, 0.0, 0.0), f) for t, _, f in samples(ref)]
    with pytest.raises(TrajectoryError, match='outside the motion domain'):
        load_bag(write_bag(tmp_path / 'far', {'/a': ('geometry_msgs/msg/PointStamped', far)}),
                 domain=task.domain)
    broken = tmp_path / 'broken'
    broken.mkdir()
    (broken / 'metadata.yaml').write_text('not: [a bag')
    with pytest.raises(TrajectoryError, match='cannot read the bag'):
        load_bag(broken)


def test_the_track_cli_follows_a_bag(tmp_path, task, capfd):
    import json
    from naf_agent_node.track import main
    ref = circle(0.01, 0.5, centre=task.domain.rest, dt=0.01)
    bag = write_bag(tmp_path / 'plan', {'/plan': ('geometry_msgs/msg/PoseStamped', samples(ref))})
    out = tmp_path / 'out'
    assert main(['--env', 'point2d_6_track', '--trajectory', f'{bag}:/plan', '--baseline', 'cmc',
                 '--out', str(out)]) == 0
    s = json.loads((out / 'summary.json').read_text())
    assert s['trajectory_kind'] == 'bag' and s['steps'] == len(ref) - 1 and s['rmse'] < 1e-3
    assert main(['--env', 'point2d_6_track', '--trajectory', f'{bag}:/nothing', '--baseline',
                 'cmc', '--out', str(out)]) == 2
    assert "no PoseStamped/PointStamped topic '/nothing'" in capfd.readouterr().err
