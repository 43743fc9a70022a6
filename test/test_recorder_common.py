"""Shared helpers of the recorder tests (no tests here): commands, bag readers, checks."""
import json
import pathlib
import time

import pytest

from ros_helpers import stop, wait_for

from muscle_naf import bag_fake_stack as fake

PKG = 'muscle_naf_msgs/msg/'


def recorder_args(out_dir, run_name, namespace='', **params):
    args = ['-m', 'muscle_naf.recorder', '--ros-args']
    if namespace:
        args += ['-r', f'__ns:=/{namespace}']
    params = {'output_dir': str(out_dir), 'run_name': run_name, **params}
    for key, value in params.items():
        args += ['-p', f'{key}:={value}']
    return args


def fake_args(namespace='', episodes=3, steps=5, **opts):
    args = ['-m', 'muscle_naf.bag_fake_stack', '--episodes', str(episodes),
            '--steps', str(steps)]
    if namespace:
        args += ['--namespace', namespace]
    for key, value in opts.items():
        args += [f'--{key.replace("_", "-")}', str(value)]
    return args


def finish(proc, timeout=30.0):
    """Wait for a process that ends by itself; return its output."""
    try:
        proc.wait(timeout=timeout)
    except Exception:  # noqa: BLE001
        pass
    return stop(proc)


def counts_line(output, word='PUBLISHED'):
    for line in output.splitlines():
        if line.startswith(word + ' '):
            return json.loads(line[len(word) + 1:])
    raise AssertionError(f'no {word} line in output:\n{output}')


def wait_status(path, word, timeout=30.0):
    path = pathlib.Path(path)

    def found():
        if path.exists():
            for line in path.read_text().splitlines():
                if line.startswith(word + ' '):
                    return json.loads(line[len(word) + 1:])
        return None
    return wait_for(found, timeout, what=f'{word} in {path}')


def bag_dirs(run_dir):
    return sorted(p for p in pathlib.Path(run_dir).iterdir() if p.is_dir())


def read_anyreader(bag):
    """[(topic, msgtype, timestamp, decoded)] of one bag, with rosbags' AnyReader."""
    from rosbags.highlevel import AnyReader
    with AnyReader([pathlib.Path(bag)]) as reader:  # definitions from the bag only
        return [(c.topic, c.msgtype, t, reader.deserialize(raw, c.msgtype))
                for c, t, raw in reader.messages()]


def read_mcap(bag):
    """[(topic, schema name, log_time, decoded)] of one MCAP bag, with mcap + mcap-ros2."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    files = list(pathlib.Path(bag).glob('*.mcap'))
    assert len(files) == 1, files
    out = []
    with open(files[0], 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            assert schema.encoding == 'ros2msg'
            assert channel.message_encoding == 'cdr'
            out.append((channel.topic, schema.name, message.log_time, decoded))
    return out


def short_type(msgtype):
    return msgtype.replace('/msg/', '/').rsplit('/', 1)[-1]


def check_fields(topic, msgtype, msg, steps, muscles=fake.MUSCLES):
    """Decoded fields equal what the fake stack sent (works for rosbags and mcap objects)."""
    name = short_type(msgtype)
    rel = topic.rsplit('/', 1)[-1]
    if name == 'StepFeedback':
        e, k = msg.episode, msg.step
        assert (msg.target.x, msg.target.y, msg.target.z) == pytest.approx(fake.target_of(e))
        assert (msg.point_mass.x, msg.point_mass.z) == pytest.approx(
            (fake.point_of(e, k, steps)[0], fake.point_of(e, k, steps)[2]))
        assert msg.distance == pytest.approx(fake.distance_of(e, k, steps), rel=1e-6)
        assert msg.reward == pytest.approx(fake.reward_of(e, k, steps), rel=1e-6)
        assert bool(msg.terminal) == (k == steps and fake.success_of(e))
        assert bool(msg.truncated) == (k == steps and not fake.success_of(e))
        assert list(msg.excitation) == (fake.excitation_values(e, k - 1, muscles) if k else [])
        assert list(msg.muscle_force) == [float(i + k) for i in range(muscles)]
        assert msg.header.frame_id == 'world'
    elif name == 'MuscleExcitation':
        assert list(msg.excitation) == fake.excitation_values(msg.episode, msg.step, muscles)
    elif name == 'EpisodeSummary':
        assert msg.steps == steps
        assert bool(msg.success) == fake.success_of(msg.episode)
        assert msg.final_distance == pytest.approx(fake.distance_of(msg.episode, steps, steps),
                                                   rel=1e-6)
        assert msg.mode == 'train'
    elif name == 'Float64MultiArray':
        e, k = map(int, msg.layout.dim[0].label.split(':'))
        assert list(msg.data) == fake.excitation_values(e, k, muscles)
    elif name == 'PoseStamped':
        assert msg.header.frame_id == 'world'
    elif name == 'MuscleLayout':
        assert list(msg.muscle_names) == [f'm{i}' for i in range(muscles)]
        assert [c for a in msg.anchors for c in (a.x, a.y, a.z)] == pytest.approx(
            [c for a in fake.anchors(muscles) for c in a])
        assert msg.max_episode_steps == steps
    elif name == 'MarkerArray':
        assert len(msg.markers) == muscles
    else:
        raise AssertionError(f'unexpected type {msgtype} on {topic}')
    return rel


def episode_of(topic, msgtype, msg, feedback_stamps):
    """Episode a decoded message belongs to (tagged field, or the stamp of its step)."""
    if hasattr(msg, 'episode'):
        return int(msg.episode)
    if short_type(msgtype) == 'Float64MultiArray':
        return int(msg.layout.dim[0].label.split(':')[0])
    header = msg.markers[0].header if short_type(msgtype) == 'MarkerArray' else msg.header
    return feedback_stamps[(header.stamp.sec, header.stamp.nanosec)]


def load_log(path):
    return [json.loads(line) for line in pathlib.Path(path).read_text().splitlines() if line]


def now_ns():
    return time.time_ns()
