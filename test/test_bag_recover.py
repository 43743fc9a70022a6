"""bag_recover and the recorder's MCAP writer on cut files (no ROS graph: bags are written in
process with the recorder's BagSink, then cut at many offsets as a SIGKILL would leave them).

What a kill leaves of a bag is a prefix of the file (the writer only appends; the kernel has
every byte the process handed it). For each cut: the mcap library reads it as far as it is
whole, bag_recover turns it into a bag that rosbags' AnyReader and the mcap library's indexed
reader both read, holding exactly the messages flushed before the cut, byte for byte.
"""
import hashlib
import pathlib
import random
import shutil
import struct
import subprocess
import sys

import pytest

from muscle_naf import bag_fake_stack as fake
from muscle_naf import bag_recover
from muscle_naf.bag_common import CD_PREFIX, build_typestore, read_bag, read_custom_data
from muscle_naf.bag_scan import scan_mcap
from muscle_naf.bag_storage import BagSink

EPISODES, STEPS = 6, 4


def stack_messages(episodes=EPISODES, steps=STEPS, muscles=fake.MUSCLES):
    """[(topic, type, stamp, cdr, episode, last of its episode)] like the fake stack's."""
    from geometry_msgs.msg import PoseStamped
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension
    from muscle_naf_msgs.msg import EpisodeSummary, MuscleExcitation, MuscleLayout, StepFeedback
    out, t = [], 1_700_000_000 * 10**9

    def add(topic, msg, e, last=False):
        nonlocal t
        t += 1_000_000
        out.append((topic, type(msg).__module__.split('.')[0] + '/msg/' + type(msg).__name__,
                    t, bytes(serialize_message(msg)), e, last))
    layout = MuscleLayout(env_name='fake', muscle_names=[f'm{i}' for i in range(muscles)])
    add('/muscle_layout', layout, None)
    for e in range(episodes):
        for k in range(steps + 1):
            fb = StepFeedback(episode=e, step=k, excitation=fake.excitation_values(e, k, muscles))
            fb.header.stamp.sec, fb.header.stamp.nanosec = divmod(t, 10**9)
            add('/step_feedback', fb, e)
            add('/point_mass_pose', PoseStamped(header=fb.header), e)
            if k < steps:
                add('/excitation', MuscleExcitation(
                    episode=e, step=k, excitation=fake.excitation_values(e, k, muscles)), e)
                arr = Float64MultiArray(data=fake.excitation_values(e, k, muscles))
                arr.layout.dim = [MultiArrayDimension(label=f'{e}:{k}', size=muscles)]
                add('/excitation_array', arr, e)
        add('/episode_summary', EpisodeSummary(episode=e, mode='train', steps=steps), e, True)
    return out


def record(folder, name='cut', storage='mcap', writer='mcap', close=True):
    """A bag written like the recorder writes it: flushed at each episode end. Returns
    (bag folder, sink, messages, [(file size after flush n, messages written by then)])."""
    messages = stack_messages()
    sink = BagSink(pathlib.Path(folder) / name, storage, build_typestore(),
                   {'run': 'unit', 'namespace': '/', 'split': 'episodes'}, writer)
    flushes = []
    for i, (topic, msgtype, stamp, data, episode, last) in enumerate(messages):
        sink.write(topic, msgtype, [], stamp, data)
        if episode is not None:
            sink.episodes.add(episode)
        if last:
            sink.flush()
            flushes.append((sum(p.stat().st_size for p in sink.files()), i + 1))
    if close:
        sink.close()
    return sink.path, sink, messages, flushes


@pytest.fixture(scope='module')
def written(tmp_path_factory):
    """One bag recorded with flushes, and its file as it was when the recorder was 'killed'
    (just before close: no summary, no footer, no metadata.yaml)."""
    folder = tmp_path_factory.mktemp('written')
    bag, sink, messages, flushes = record(folder, close=False)
    open_bytes = next(bag.glob('*.mcap')).read_bytes()
    sink.close()
    final = next(bag.glob('*.mcap')).read_bytes()
    assert final.startswith(open_bytes)  # append only: a kill leaves a prefix of the file
    # where each flush's chunk record ends (its message index records follow it)
    chunk_ends = [end for op, end in record_ends(final) if op == 0x06]
    assert len(chunk_ends) == len(flushes)  # one chunk per flush
    cuts = [(end, n) for end, (_, n) in zip(chunk_ends, flushes)]
    return {'open': open_bytes, 'final': final, 'messages': messages, 'flushes': flushes,
            'chunks': cuts}


def record_ends(data):
    """(opcode, end offset) of each top-level record of a finished MCAP file."""
    pos, out = 8, []
    while pos < len(data) - 8:
        op, length = struct.unpack_from('<BQ', data, pos)
        pos += 9 + length
        out.append((op, pos))
    return out


def cut_offsets(size, boundaries, n_random=120, seed=1):
    """Around every flush and chunk end, the first bytes, random offsets."""
    rng = random.Random(seed)
    offsets = set(range(0, 80)) | {size}
    for end, _ in boundaries:
        offsets |= {end - 9, end - 1, end, end + 1, end + 9}
    offsets |= {rng.randrange(size) for _ in range(n_random)}
    return sorted(o for o in offsets if 0 <= o <= size)


def expected_at(cut, chunks):
    """Messages a cut at `cut` bytes keeps: those of every chunk record whole before it."""
    return max([n for end, n in chunks if end <= cut] + [0])


def make_cut(tmp, data, cut, name='cut'):
    bag = pathlib.Path(tmp) / f'{name}_{cut}'
    bag.mkdir()
    (bag / f'{bag.name}.mcap').write_bytes(data[:cut])
    return bag


def test_cut_at_many_offsets_recovers_every_flushed_message(written, tmp_path):
    data, messages, flushes = written['open'], written['messages'], written['flushes']
    args = bag_recover.build_parser().parse_args(['x'])
    checked = 0
    for cut in cut_offsets(len(data), flushes + written['chunks']):
        bag = make_cut(tmp_path, data, cut)
        result = bag_recover.recover(bag, args)
        assert result.state == 'recovered', cut
        want = expected_at(cut, written['chunks'])
        # the rewritten file: rosbags' AnyReader through metadata.yaml ...
        got, _conns, custom = read_bag(bag, decode=False)
        assert len(got) == want, (cut, len(got), want)
        assert sorted((t, s, raw) for t, _ty, s, raw, _ in got) == \
            sorted((m[0], m[2], m[3]) for m in messages[:want]), cut  # byte for byte
        # ... and the mcap library's indexed reader (CRCs checked)
        assert bag_recover.count_mcap(next(bag.glob('*.mcap'))) == want
        episodes = sorted({m[4] for m in messages[:want] if m[4] is not None})
        assert result.episodes == episodes
        assert custom[CD_PREFIX + 'episodes'] == ','.join(map(str, episodes))
        if want:  # the recorder's copy of custom_data at bag start came through
            assert custom[CD_PREFIX + 'run'] == 'unit'
            assert custom[CD_PREFIX + 'split'] == 'episodes'
        assert 'by bag_recover' in custom[CD_PREFIX + 'recovered']
        shutil.rmtree(bag)
        checked += 1
    assert checked > 150


def test_mcap_library_reads_a_cut_file_up_to_the_cut(written):
    """No recovery: the mcap library's stream reader yields every message of the whole chunks
    of a cut file, then stops with an error at the cut (it cannot know the end is missing)."""
    import io
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader
    data, flushes = written['open'], written['flushes']
    for end, n in flushes[1::2]:
        cut = end + 20  # inside the next chunk's record
        got = []
        with pytest.raises((McapError, struct.error)):  # EndOfFile, or a short field
            for _schema, channel, message in NonSeekingReader(io.BytesIO(data[:cut])) \
                    .iter_messages(log_time_order=False):
                got.append((channel.topic, message.log_time))
        assert len(got) == n


def test_scan_skips_a_damaged_chunk(written, tmp_path):
    data, messages, flushes = bytearray(written['final']), written['messages'], \
        written['flushes']
    # a byte in the middle of the third chunk's payload: its CRC no longer matches
    (start, n0), (end, n1) = flushes[1], flushes[2]
    data[(start + end) // 2] ^= 0xFF
    bag = make_cut(tmp_path, bytes(data), len(data), 'damaged')
    (bag / 'metadata.yaml').write_text('stale: true\n')  # a stale/broken metadata.yaml too
    scan = scan_mcap(next(bag.glob('*.mcap')))
    assert scan.bad_chunks == 1 and scan.complete
    args = bag_recover.build_parser().parse_args(['x', '--force'])
    result = bag_recover.recover(bag, args)
    assert any('damaged chunks skipped' in n for n in result.notes)
    got, _, _ = read_bag(bag, decode=False)
    assert len(got) == len(messages) - (n1 - n0)


def test_recover_cli_on_a_run_folder(written, tmp_path):
    """A run's bags folder: an intact bag is left alone (byte for byte), cut ones recovered;
    --keep-original keeps the cut file; a second run finds everything intact."""
    run = tmp_path / 'bags'
    run.mkdir()
    intact, *_ = record(run, 'closed')
    digest = hashlib.sha256(next(intact.glob('*.mcap')).read_bytes()).hexdigest()
    flushes = written['flushes']
    make_cut(run, written['open'], flushes[2][0] + 100, 'killed')
    make_cut(run, written['open'], 0, 'empty')   # killed before its first flush
    res = subprocess.run([sys.executable, '-m', 'muscle_naf.bag_recover', str(run),
                          '--keep-original'], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert any(line.startswith(f'intact {intact}') for line in lines), lines
    killed = [line for line in lines if '/killed_' in line]
    assert killed and killed[0].startswith('recovered') and \
        f'{flushes[2][1]} messages, 3 episodes (0-2)' in killed[0], lines
    assert any('/empty_0: 0 messages, no episodes' in line for line in lines), lines
    assert lines[-1].startswith('bag_recover: 2 bag(s) recovered'), lines
    assert hashlib.sha256(next(intact.glob('*.mcap')).read_bytes()).hexdigest() == digest
    killed_bag = run / f'killed_{flushes[2][0] + 100}'
    assert (killed_bag / f'{killed_bag.name}.mcap.interrupted').stat().st_size == \
        flushes[2][0] + 100
    assert read_custom_data(killed_bag)[CD_PREFIX + 'episodes'] == '0,1,2'
    res = subprocess.run([sys.executable, '-m', 'muscle_naf.bag_recover', str(run)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and 'bag_recover: 0 bag(s) recovered' in res.stdout, res.stdout
    # bag_report takes the recovered bags (the report's own test covers the rest)
    res = subprocess.run([sys.executable, '-m', 'muscle_naf.bag_report', str(run), '--out',
                          str(tmp_path / 'rep'), '--max-plots', '0'], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert 'skipped' not in res.stderr
    assert f'{EPISODES} episodes' in res.stdout
    # ... and so does bag_replay (publishes the recovered bag's messages)
    from ros_helpers import ros_env
    res = subprocess.run([sys.executable, '-m', 'muscle_naf.bag_replay', str(killed_bag),
                          '--fast', '--delay', '0', '--namespace', 'replayed'],
                         capture_output=True, text=True, timeout=120, env=ros_env())
    assert res.returncode == 0, res.stdout + res.stderr
    assert f'published {flushes[2][1]} of {flushes[2][1]} messages' in res.stdout, res.stdout


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_a_bag_being_recorded_is_left_alone(tmp_path, storage):
    """The recorder holds a lock on its open bag's file: bag_recover does not rewrite it under
    a running recorder (its later writes would go to a deleted file), the report says why it
    skips it."""
    bag, sink, _messages, _flushes = record(tmp_path, 'live', storage=storage, close=False)
    data = next(p for p in bag.iterdir() if p.suffix in ('.mcap', '.db3'))
    before = data.read_bytes()
    res = subprocess.run([sys.executable, '-m', 'muscle_naf.bag_recover', str(tmp_path)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith(f'busy {bag}'), res.stdout
    assert '1 being written' in res.stdout
    assert data.read_bytes() == before and not (bag / 'metadata.yaml').exists()
    from muscle_naf.bag_common import BagError, find_bags
    with pytest.raises(BagError):   # nothing else in the folder: no bag at all
        find_bags([tmp_path])
    _, closed, _, _ = record(tmp_path, 'closed', storage=storage)
    bags, warnings = find_bags([tmp_path])
    assert bags == [closed.path] and warnings == [f'{bag}: skipped, being recorded (open in '
                                                  'a running recorder)']
    sink.close()   # the recorder closes it normally later: a whole bag
    assert read_bag(bag, decode=False)[0]


@pytest.mark.parametrize('case', ['missing', 'text file', 'no bags', 'not mcap'])
def test_recover_cli_bad_input_one_line(tmp_path, case):
    if case == 'missing':
        arg = tmp_path / 'nope'
    elif case == 'text file':
        arg = tmp_path / 'notes.txt'
        arg.write_text('hello')
    elif case == 'no bags':
        arg = tmp_path / 'empty_dir'
        arg.mkdir()
    else:
        arg = tmp_path / 'junk'
        arg.mkdir()
        (arg / 'junk.mcap').write_bytes(b'this is not an mcap file at all' * 10)
    res = subprocess.run([sys.executable, '-m', 'muscle_naf.bag_recover', str(arg)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    err = res.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith('bag_recover: error: '), res.stderr
    assert 'Traceback' not in res.stderr
    if case == 'not mcap':
        assert (arg / 'junk.mcap').read_bytes().startswith(b'this is not')  # untouched


def test_recover_sqlite3_committed_rows(tmp_path):
    """sqlite3 (rosbags' Writer, WAL): a flush is a commit; a bag 'killed' after its last
    flush (the database and its WAL copied while it is open) recovers every row."""
    bag, sink, messages, flushes = record(tmp_path, 'sq', storage='sqlite3', close=False)
    killed = tmp_path / 'killed'
    killed.mkdir()
    for f in bag.iterdir():
        shutil.copy(f, killed / f.name.replace('sq', 'killed'))
    sink.close()
    assert not (killed / 'metadata.yaml').exists()
    result = bag_recover.recover(killed, bag_recover.build_parser().parse_args(['x']))
    assert result.state == 'recovered'
    got, _, custom = read_bag(killed, decode=False)
    assert len(got) == len(messages) == result.messages
    assert custom[CD_PREFIX + 'episodes'] == ','.join(map(str, range(EPISODES)))
