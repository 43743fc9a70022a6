"""episode_recorder: bags written while a (fake) stack publishes, read back two ways; replay;
report. Real rclpy over real DDS, real bags.

One recording run (module fixture) feeds most tests: the fake stack (3 episodes of 5 steps in
namespace env_0) and three recorders at once: per-episode MCAP (default), sqlite3 with two
episodes per bag, and one MCAP bag for the whole run.
"""
import collections
import json
import pathlib
import subprocess
import sys

import pytest
from ruamel.yaml import YAML

from ros_helpers import claim_domain_id, ros_env, start_python, stop
from test_recorder_common import (PKG, bag_dirs, check_fields, counts_line, episode_of,
                                  fake_args, finish, read_anyreader, read_mcap,
                                  recorder_args)

NS = 'env_0'
EPISODES, STEPS = 3, 5
PY = sys.executable


@pytest.fixture(scope='module')
def run(tmp_path_factory):
    claim_domain_id()
    root = tmp_path_factory.mktemp('rec')
    dirs = {'episode': root / 'per_episode', 'sqlite': root / 'sqlite_pairs',
            'run': root / 'whole_run'}
    recorders = {
        'episode': start_python(recorder_args(dirs['episode'], 'r1', NS)),
        'sqlite': start_python(recorder_args(dirs['sqlite'], 'r2', NS, storage='sqlite3',
                                             split='episodes', episodes_per_bag=2)),
        'run': start_python(recorder_args(dirs['run'], 'r3', NS, split='run')),
    }
    stack = start_python(fake_args(NS, EPISODES, STEPS, subscribers=3, wait_subscribers=30))
    stack_out = finish(stack, timeout=60)
    published = counts_line(stack_out)
    outputs = {k: stop(p) for k, p in recorders.items()}  # SIGINT
    for key, proc in recorders.items():
        assert proc.returncode == 0, outputs[key]
    return {'dirs': dirs, 'published': published, 'outputs': outputs, 'root': root}


def feedback_stamps(messages):
    return {(m.header.stamp.sec, m.header.stamp.nanosec): m.episode
            for _, t, _, m in messages if t.endswith('StepFeedback')}


def test_publisher_saw_all_recorders(run):
    assert run['published']['step_feedback'] == EPISODES * (STEPS + 1)
    assert run['published']['excitation'] == EPISODES * STEPS


@pytest.mark.parametrize('reader', ['anyreader', 'mcap'])
def test_per_episode_bags_counts_and_fields(run, reader):
    bags = bag_dirs(run['dirs']['episode'])
    assert [b.name for b in bags] == [f'r1_ep{e:06d}' for e in range(EPISODES)]
    read = read_anyreader if reader == 'anyreader' else read_mcap
    totals = collections.Counter()
    for e, bag in enumerate(bags):
        messages = read(bag)
        stamps = feedback_stamps(messages)
        per_topic = collections.Counter()
        for topic, msgtype, _t, msg in messages:
            assert topic.startswith(f'/{NS}/')
            rel = check_fields(topic, msgtype, msg, STEPS)
            per_topic[rel] += 1
            if rel != 'muscle_layout':
                # each message is in the bag of its own episode
                assert episode_of(topic, msgtype, msg, stamps) == e, (rel, msg)
        # self-contained: the latched layout is in every bag
        assert per_topic['muscle_layout'] == 1
        assert per_topic['step_feedback'] == STEPS + 1
        assert per_topic['excitation'] == STEPS
        assert per_topic['episode_summary'] == 1
        totals.update(per_topic)
    expected = dict(run['published'])
    expected['muscle_layout'] += EPISODES - 1  # copies in the later bags
    assert dict(totals) == expected


def test_per_episode_bag_metadata(run):
    yaml = YAML(typ='safe')
    bags = bag_dirs(run['dirs']['episode'])
    for e, bag in enumerate(bags):
        info = yaml.load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
        assert info['version'] == 8 and info['storage_identifier'] == 'mcap'
        assert info['custom_data']['muscle_naf.episodes'] == str(e)
        assert info['custom_data']['muscle_naf.namespace'] == f'/{NS}'
        topics = {t['topic_metadata']['name']: t for t in info['topics_with_message_count']}
        assert sum(t['message_count'] for t in topics.values()) == info['message_count']
        layout = topics[f'/{NS}/muscle_layout']['topic_metadata']
        assert layout['type'] == PKG + 'MuscleLayout'
        qos = yaml.load(layout['offered_qos_profiles'])
        assert qos[0]['durability'] == 1 and qos[0]['reliability'] == 1  # transient, reliable
        fb = yaml.load(topics[f'/{NS}/step_feedback']['topic_metadata']['offered_qos_profiles'])
        assert fb[0]['durability'] == 2 and fb[0]['reliability'] == 1  # volatile, reliable
        # the hash recorded is the one rosidl generated for our .msg
        share = pathlib.Path(__file__).resolve().parents[1] / 'install' / 'muscle_naf_msgs' / \
            'share' / 'muscle_naf_msgs' / 'msg' / 'StepFeedback.json'
        if share.exists():
            want = json.loads(share.read_text())['type_hashes'][0]['hash_string']
            assert topics[f'/{NS}/step_feedback']['topic_metadata'][
                'type_description_hash'] == want


def test_sqlite3_two_episodes_per_bag(run):
    bags = bag_dirs(run['dirs']['sqlite'])
    assert [b.name for b in bags] == ['r2_ep000000-000001', 'r2_ep000002-000003']
    assert all(list(b.glob('*.db3')) for b in bags)
    totals = collections.Counter()
    for bag in bags:
        for topic, msgtype, _t, msg in read_anyreader(bag):
            totals[check_fields(topic, msgtype, msg, STEPS)] += 1
    expected = dict(run['published'])
    expected['muscle_layout'] += 1
    assert dict(totals) == expected


def test_one_bag_per_run_in_both_readers(run):
    bags = bag_dirs(run['dirs']['run'])
    assert [b.name for b in bags] == ['r3']
    a = read_anyreader(bags[0])
    m = read_mcap(bags[0])
    assert collections.Counter(t for t, *_ in a) == collections.Counter(t for t, *_ in m)
    assert dict(collections.Counter(t.rsplit('/', 1)[-1] for t, *_ in a)) == run['published']
    ex_a = [(x.episode, x.step, list(x.excitation)) for t, _, _, x in a
            if t.endswith('/excitation')]
    ex_m = [(x.episode, x.step, list(x.excitation)) for t, _, _, x in m
            if t.endswith('/excitation')]
    assert ex_a == ex_m and len(ex_a) == EPISODES * STEPS


LISTENER = r'''
import json, sys, time, rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from muscle_naf_msgs.msg import MuscleExcitation
rclpy.init()
node = rclpy.create_node('excitation_listener', namespace=sys.argv[1])
got = []
node.create_subscription(MuscleExcitation, 'excitation',
    lambda m: got.append([m.episode, m.step, list(m.excitation), time.monotonic()]),
    QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
n = int(sys.argv[2])
end = time.monotonic() + 60
print('LISTENING', flush=True)
while len(got) < n and time.monotonic() < end:
    rclpy.spin_once(node, timeout_sec=0.1)
print('GOT ' + json.dumps(got), flush=True)
'''


def replay_to_listener(bag, namespace, extra):
    claim_domain_id()
    listener = start_python([ '-c', LISTENER, namespace, str(STEPS)])
    replay = subprocess.run(
        [PY, '-m', 'muscle_naf.bag_replay', str(bag), '--namespace', namespace,
         '--topics', 'excitation', '--wait-for-subscribers', '20', '--delay', '0.3', *extra],
        env=ros_env(), capture_output=True, text=True, timeout=90)
    assert replay.returncode == 0, replay.stdout + replay.stderr
    out = finish(listener, timeout=30)
    got = counts_line(out, 'GOT')
    return got, replay.stdout


@pytest.mark.parametrize('mode', [['--fast'], ['--rate', '2.0']])
def test_replay_reproduces_excitations_in_order(run, mode):
    bag = bag_dirs(run['dirs']['episode'])[1]
    recorded = [(m.episode, m.step, list(m.excitation)) for t, _, stamp, m in
                read_anyreader(bag) if t.endswith('/excitation')]
    stamps = [stamp for t, _, stamp, m in read_anyreader(bag) if t.endswith('/excitation')]
    got, out = replay_to_listener(bag, 'replay_ns', mode)
    assert [(e, k, x) for e, k, x, _ in got] == recorded
    assert 'published 5 of 5 messages' in out
    if mode[0] == '--rate':  # original spacing / 2, within scheduling noise
        want = (stamps[-1] - stamps[0]) / 1e9 / 2.0
        have = got[-1][3] - got[0][3]
        assert have == pytest.approx(want, abs=0.05 + 0.5 * want)


def test_report_on_recorded_bags(run, tmp_path):
    out_dir = tmp_path / 'report'
    res = subprocess.run([PY, '-m', 'muscle_naf.bag_report', str(run['dirs']['episode']),
                          '--out', str(out_dir)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    lines = [line.split() for line in res.stdout.splitlines()]
    rows = [r for r in lines if len(r) == 5 and r[0].isdigit()]
    assert [int(r[0]) for r in rows] == list(range(EPISODES))
    for r in rows:
        e = int(r[0])
        assert int(r[1]) == STEPS
        assert r[2] == ('yes' if e % 2 == 0 else 'no')
    pngs = sorted(p.name for p in out_dir.glob('*.png'))
    assert pngs == ['distance.png'] + [f'excitation_ep{e:06d}.png' for e in range(EPISODES)] \
        + ['trajectory.png']
    assert all((out_dir / p).stat().st_size > 5000 for p in pngs)
    # the sqlite3 bags give the same table
    res2 = subprocess.run([PY, '-m', 'muscle_naf.bag_report', str(run['dirs']['sqlite']),
                           '--out', str(tmp_path / 'r2')], capture_output=True, text=True,
                          timeout=120)
    assert res2.returncode == 0, res2.stderr
    assert [r for r in (line.split() for line in res2.stdout.splitlines())
            if len(r) == 5 and r[0].isdigit()] == rows


def _garbage_inputs(run, tmp_path):
    text = tmp_path / 'notes.txt'
    text.write_text('not a bag\n')
    fake_dir = tmp_path / 'fake_bag'
    fake_dir.mkdir()
    (fake_dir / 'metadata.yaml').write_text(': this is : not [ yaml\n')
    truncated = tmp_path / 'truncated'
    src = bag_dirs(run['dirs']['episode'])[0]
    subprocess.run(['cp', '-r', str(src), str(truncated)], check=True)
    mcap = next(truncated.glob('*.mcap'))
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    trunc_db = tmp_path / 'truncated_db'
    subprocess.run(['cp', '-r', str(bag_dirs(run['dirs']['sqlite'])[0]), str(trunc_db)],
                   check=True)
    db = next(trunc_db.glob('*.db3'))
    db.write_bytes(db.read_bytes()[:1000])
    return {'text file': text, 'missing': tmp_path / 'nope', 'bad metadata': fake_dir,
            'truncated mcap': truncated, 'truncated sqlite': trunc_db,
            'empty dir': tmp_path / 'empty'}


@pytest.mark.parametrize('tool', ['bag_report', 'bag_replay'])
def test_garbage_input_one_line_error(run, tmp_path, tool):
    inputs = _garbage_inputs(run, tmp_path)
    inputs['empty dir'].mkdir()
    for what, path in inputs.items():
        res = subprocess.run([PY, '-m', f'muscle_naf.{tool}', str(path)], env=ros_env(),
                             capture_output=True, text=True, timeout=60)
        assert res.returncode == 2, (what, res.stdout, res.stderr)
        err = res.stderr.strip().splitlines()
        assert len(err) == 1 and 'Traceback' not in res.stderr, (what, res.stderr)
        assert err[0].startswith(f'{tool}: error: {path}'), (what, err)


TALKER = r'''
import sys, time, rclpy
from std_msgs.msg import String
rclpy.init()
node = rclpy.create_node('talker')
pub = node.create_publisher(String, 'chatter', 10)
end = time.monotonic() + 30
while pub.get_subscription_count() < 1 and time.monotonic() < end:
    time.sleep(0.05)
for i in range(int(sys.argv[1])):
    pub.publish(String(data=f'hello {i}'))
    time.sleep(0.01)
pub.wait_for_all_acked()
print('SENT', flush=True)
'''


def test_configured_topic_of_any_type_without_episodes(tmp_path):
    """A topic outside the stack's list: subscribed once its type shows up in the graph;
    with no episode numbers at all the messages land in '<run>_noepisode'."""
    claim_domain_id()
    rec = start_python(recorder_args(tmp_path, 'misc', topics='[chatter]'))
    talker = start_python(['-c', TALKER, '20'])
    out = finish(talker, timeout=60)
    assert 'SENT' in out, out
    rec_out = stop(rec)
    assert rec.returncode == 0, rec_out
    bags = bag_dirs(tmp_path)
    assert [b.name for b in bags] == ['misc_noepisode']
    messages = read_anyreader(bags[0])
    assert [m.data for _, _, _, m in messages] == [f'hello {i}' for i in range(20)]
    assert {t for t, *_ in messages} == {'/chatter'}


def test_replay_all_topics_rerecorded_equal(run, tmp_path):
    """Record -> replay every topic into namespace 'again' -> record again: same messages."""
    claim_domain_id()
    bag = bag_dirs(run['dirs']['episode'])[2]
    rec = start_python(recorder_args(tmp_path, 'again', 'again', split='run'))
    replay = subprocess.run(
        [PY, '-m', 'muscle_naf.bag_replay', str(bag), '--namespace', 'again', '--rate', '4',
         '--wait-for-subscribers', '30', '--delay', '0.2'],
        env=ros_env(), capture_output=True, text=True, timeout=90)
    assert replay.returncode == 0, replay.stdout + replay.stderr
    rec_out = stop(rec)
    assert rec.returncode == 0, rec_out

    def content(messages):
        out = []
        for topic, msgtype, _t, msg in messages:
            rel = topic.rsplit('/', 1)[-1]
            check_fields(topic, msgtype, msg, STEPS)
            if rel == 'step_feedback':
                out.append((rel, msg.episode, msg.step, msg.distance, list(msg.excitation)))
            elif rel == 'excitation':
                out.append((rel, msg.episode, msg.step, list(msg.excitation)))
            elif rel == 'excitation_array':
                out.append((rel, list(msg.data)))
            else:
                header = msg.markers[0].header if rel == 'muscle_markers' else msg.header
                out.append((rel, header.stamp.sec, header.stamp.nanosec))
        return sorted(out, key=repr)
    again = bag_dirs(tmp_path)
    assert [b.name for b in again] == ['again']
    messages = read_anyreader(again[0])
    assert {t.rsplit('/', 1)[0] for t, *_ in messages} == {'/again'}
    assert content(messages) == content(read_anyreader(bag))


def test_report_tells_runs_apart(run, tmp_path):
    res = subprocess.run([PY, '-m', 'muscle_naf.bag_report', str(run['root']),
                          '--out', str(tmp_path / 'rep')], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    rows = [r.split() for r in res.stdout.splitlines()]
    rows = [r for r in rows if len(r) == 6 and r[1].isdigit()]
    assert sorted((r[0], int(r[1])) for r in rows) == \
        [(name, e) for name in ('r1', 'r2', 'r3') for e in range(EPISODES)]
    assert len(list((tmp_path / 'rep').glob('excitation_r?_ep*.png'))) == 3 * EPISODES


BEST_EFFORT_POSES = r'''
import sys, time, rclpy
from geometry_msgs.msg import PoseStamped
from rclpy.qos import QoSProfile, ReliabilityPolicy
rclpy.init()
node = rclpy.create_node('viewer_pub')
pub = node.create_publisher(PoseStamped, 'point_mass_pose',
                            QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
end = time.monotonic() + 30
while pub.get_subscription_count() < 1 and time.monotonic() < end:
    time.sleep(0.05)  # a reliable reader does not match: wait for the re-subscription
time.sleep(0.2)
for i in range(int(sys.argv[1])):
    msg = PoseStamped()
    msg.header.frame_id = 'world'
    msg.pose.position.x = float(i)
    pub.publish(msg)
    time.sleep(0.01)
print('SENT', flush=True)
time.sleep(0.3)
'''


def test_best_effort_publisher_is_recorded(tmp_path):
    """A best-effort publisher on a stack topic: the recorder re-subscribes best-effort and
    records its messages with the offered (best-effort) QoS in the metadata."""
    claim_domain_id()
    rec = start_python(recorder_args(tmp_path, 'be', split='run'))
    pub = start_python(['-c', BEST_EFFORT_POSES, '20'])
    out = finish(pub, timeout=60)
    assert 'SENT' in out, out
    rec_out = stop(rec)
    assert rec.returncode == 0, rec_out
    assert 'best-effort publisher, resubscribing' in rec_out
    bags = bag_dirs(tmp_path)
    xs = [m.pose.position.x for t, _, _, m in read_anyreader(bags[0])]
    # in order, no duplicates; best effort may drop a sample in principle (not seen here)
    assert xs == sorted(set(xs)) and set(xs) <= {float(i) for i in range(20)}
    assert len(xs) >= 18, xs
    info = YAML(typ='safe').load((bags[0] / 'metadata.yaml').read_text())
    topic = info['rosbag2_bagfile_information']['topics_with_message_count'][0]
    qos = YAML(typ='safe').load(topic['topic_metadata']['offered_qos_profiles'])
    assert qos[0]['reliability'] == 2  # best effort


def test_loss_counter_finds_holes_in_the_feedback_sequence():
    """EpisodeLedger (no ROS): holes in the step or episode sequence count as lost, and so do
    the steps of the first episode seen before its first feedback (its bag lacks them);
    repeats and simulator restarts do not."""
    from muscle_naf.episode_ledger import EpisodeLedger
    led = EpisodeLedger()
    warnings = []

    def feed(episode, step):
        warnings.append(led.feedback(episode, step, stamp=len(warnings), header=(0, len(warnings))))
    for episode, step in [(0, 0), (0, 1), (0, 1), (0, 2), (1, 0), (1, 1)]:  # a repeat: fine
        feed(episode, step)
    assert (led.missed_steps, led.missed_episodes) == (0, 0) and not any(warnings)
    feed(1, 4)          # steps 2 and 3 lost
    feed(4, 1)          # episodes 2 and 3 lost, and step 0 of episode 4
    assert (led.missed_steps, led.missed_episodes) == (3, 2)
    assert 'falls behind' in warnings[-1] and warnings[-2]
    feed(0, 0)          # the simulator restarted: counting starts again
    feed(0, 1)
    assert (led.missed_steps, led.missed_episodes) == (3, 2) and not any(warnings[-2:])
    late = EpisodeLedger()   # a recorder that first hears episode 7 at step 54
    assert 'joined after' in late.feedback(7, 54, stamp=0, header=(0, 0))
    assert (late.missed_steps, late.missed_episodes) == (54, 0)


def test_ledger_attributes_untagged_messages_and_sees_episodes_complete():
    """EpisodeLedger.episode_of: a header stamp equal to a feedback's gives that feedback's
    episode, else the receive stamp files it under the episode that started last before it;
    complete() needs both the summary and the feedback of the last step, in either order."""
    from muscle_naf.episode_ledger import EpisodeLedger
    led = EpisodeLedger()
    assert led.episode_of(5, None) is None
    for step, t in enumerate((10, 20, 30)):
        led.feedback(0, step, stamp=t, header=(1, t))
    led.feedback(1, 0, stamp=40, header=(1, 40))
    assert led.episode_of(45, (1, 20)) == 0      # a pose of episode 0's step 1, late
    assert led.episode_of(45, (9, 9)) == 1       # unknown header: by arrival
    assert led.episode_of(35, None) == 0
    assert led.episode_of(5, None) == 0          # before the first start seen
    assert not led.complete(0)
    led.summary(0, 2)
    assert led.complete(0) and not led.complete(1)
    led.summary(1, 1)                            # the summary first, then the last feedback
    assert not led.complete(1)
    led.feedback(1, 1, stamp=50, header=(1, 50))
    assert led.complete(1)


def test_episode_step_and_stamp_are_read_from_the_bytes_as_deserialising_would():
    """bag_common.episode_step / header_stamp (the recorder's per-step path) against rclpy's
    own serialisation, for frame ids of every length modulo 4, and truncated bytes."""
    from rclpy.serialization import serialize_message
    from muscle_naf.bag_common import STEP_TAGGED, episode_step, header_stamp
    from muscle_naf_msgs.msg import MuscleExcitation, StepFeedback
    assert STEP_TAGGED == {'muscle_naf_msgs/msg/StepFeedback',
                           'muscle_naf_msgs/msg/MuscleExcitation'}
    for cls in (StepFeedback, MuscleExcitation):
        type_name = f'muscle_naf_msgs/msg/{cls.__name__}'
        for frame in ('', 'w', 'wo', 'wor', 'world', 'world_frame_13'):
            msg = cls(episode=4_000_000_123, step=70_001, excitation=[0.5] * 6)
            msg.header.frame_id = frame
            msg.header.stamp.sec, msg.header.stamp.nanosec = -3, 999_999_999
            data = serialize_message(msg)
            assert episode_step(data) == (4_000_000_123, 70_001), (cls, frame)
            assert header_stamp(type_name, data) == (-3, 999_999_999)
            end = 4 + ((12 + len(frame) + 1 + 3) // 4) * 4 + 8   # where the two uint32s end
            assert episode_step(data[:end]) == (4_000_000_123, 70_001)
            assert episode_step(data[:end - 1]) is None and episode_step(data[:12]) is None
