"""A recorder SIGKILLed in the middle of a real training run loses no finished episode.

The main job's settings: `muscle_naf_bringup train --env point2d_6` with recording (one
recorder, 200 episodes per bag, MCAP), 8 s into training the recorder process gets kill -9,
the bringup restarts it (same parameters: the new recorder writes <bag>_1 for the episode
group whose folder the killed one left), the run is stopped with Ctrl-C once the new
recorder's bag holds a whole episode (read while it is being written: the recorder flushes
per episode) or after 60 s, bag_recover repairs the killed bag. Ground truth is the
agent's episodes_train.csv (flushed once per episode, right after it published the
EpisodeSummary): the file is polled every 10 ms, so the time a row was written is known to
lie between two polls; an episode counts as ended when the poll that saw its row was. Every episode whose row was there more than
1 s before the kill must be whole in the bags (its EpisodeSummary, the StepFeedback of steps
0..length, the MuscleExcitation of steps 0..length-1), read back with the mcap library's
indexed reader and mcap_ros2's decoder (not the recorder's writer), and also by rosbags'
AnyReader. Run with -s for the figures.
"""
import collections
import csv
import io
import os
import pathlib
import signal
import subprocess
import sys
import time

from ros_helpers import executable

KILL_AFTER_S = 8.0      # of training (from the first episode row)
RESTART_WAIT_S = 60.0   # at most this long for the restarted recorder to record an episode
POLL_S = 0.01


def children(pid, word):
    """Pids of the child processes of pid whose command line contains word."""
    out = []
    for entry in pathlib.Path('/proc').iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / 'stat').read_text().rsplit(')', 1)[1].split()[1])
            cmd = (entry / 'cmdline').read_bytes().replace(b'\0', b' ').decode()
        except (OSError, ValueError, IndexError):
            continue
        if ppid == pid and word in cmd:
            out.append(int(entry.name))
    return out


def restarted_recording(log):
    """The bringup restarted the recorder (its log, appended to, says ready twice) and the new
    one opened a bag."""
    parts = log.read_text().split('episode_recorder: ready') if log.exists() else []
    return len(parts) >= 3 and 'opened bag' in parts[2]


class CsvWatch:
    """Rows of a growing CSV and, for each, the polls between which it appeared."""

    def __init__(self, path):
        self.path, self.offset, self.buf = pathlib.Path(path), 0, b''
        self.rows = []            # (row dict, t of the poll before, t of the poll that saw it)
        self.header = None
        self.last_poll = time.time()

    def poll(self):
        now = time.time()
        if self.path.exists():
            with open(self.path, 'rb') as f:
                f.seek(self.offset)
                data = f.read()
            self.offset += len(data)
            self.buf += data
            *lines, self.buf = self.buf.split(b'\n')
            for line in lines:
                values = next(csv.reader(io.StringIO(line.decode())))
                if self.header is None:
                    self.header = values
                else:
                    self.rows.append((dict(zip(self.header, values)), self.last_poll, now))
        self.last_poll = now


def bag_episodes(bags_dir):
    """Per episode: summary steps, StepFeedback steps, MuscleExcitation steps, read with the
    mcap library's indexed reader (CRCs checked) and mcap_ros2's decoder."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    summary, feedback, excitation = {}, collections.defaultdict(set), collections.defaultdict(set)
    total = 0
    for path in sorted(pathlib.Path(bags_dir).rglob('*.mcap')):
        with open(path, 'rb') as f:
            reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
            for _s, channel, _m, msg in reader.iter_decoded_messages():
                total += 1
                rel = channel.topic.rsplit('/', 1)[-1]
                if rel == 'episode_summary':
                    summary[int(msg.episode)] = int(msg.steps)
                elif rel == 'step_feedback':
                    feedback[int(msg.episode)].add(int(msg.step))
                elif rel == 'excitation':
                    excitation[int(msg.episode)].add(int(msg.step))
    return summary, feedback, excitation, total


def episodes_written(paths):
    """Per episode of the MCAP files at paths, read as far as they are written (scan_mcap):
    summary steps, StepFeedback steps, MuscleExcitation steps. A message that does not decode
    (the end of a file being written) is skipped."""
    from mcap_ros2.decoder import DecoderFactory
    from muscle_naf.bag_scan import scan_mcap
    summary, feedback, excitation = {}, collections.defaultdict(set), collections.defaultdict(set)
    for path in paths:
        factory = DecoderFactory()   # per file: it caches decoders by schema id, a file's own
        scan = scan_mcap(path)
        for channel_id, _t, data in scan.messages:
            channel = scan.channels[channel_id]
            rel = channel.topic.rsplit('/', 1)[-1]
            if rel not in ('episode_summary', 'step_feedback', 'excitation'):
                continue
            try:
                msg = factory.decoder_for(channel.message_encoding,
                                          scan.schemas[channel.schema_id])(data)
            except Exception:  # noqa: BLE001 - bytes still being written: not yet (a wait
                continue       # condition only; the whole bags are checked after the run)
            if rel == 'episode_summary':
                summary[int(msg.episode)] = int(msg.steps)
            elif rel == 'step_feedback':
                feedback[int(msg.episode)].add(int(msg.step))
            else:
                excitation[int(msg.episode)].add(int(msg.step))
    return summary, feedback, excitation


def holds_whole_episode(paths):
    summary, feedback, excitation = episodes_written(paths)
    return any(whole(e, n, summary, feedback, excitation) for e, n in summary.items())


def whole(episode, length, summary, feedback, excitation):
    return summary.get(episode) == length and feedback[episode] >= set(range(length + 1)) \
        and excitation[episode] >= set(range(length))


def test_sigkill_of_the_recorder_in_a_training_run(tmp_path):
    run = tmp_path / 'run'
    log = open(tmp_path / 'bringup.log', 'w')
    bringup = subprocess.Popen(
        [executable('muscle_naf_bringup'), 'train', '--env', 'point2d_6', '--steps', '200000',
         '--eval-episodes', '0', '--run-dir', str(run), '--quiet'],
        stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONUNBUFFERED='1'))
    watch = CsvWatch(run / 'episodes_train.csv')
    t_kill = killed = None
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and bringup.poll() is None:
            watch.poll()
            now = time.time()
            settled = sum(r['mode'] == 'train' and seen <= now - 1.5 for r, _, seen in watch.rows)
            # the kill: KILL_AFTER_S into training, once over 25 episodes ended > 1.5 s before
            if killed is None and watch.rows and now - watch.rows[0][2] >= KILL_AFTER_S and \
                    settled > 25:
                recorders = children(bringup.pid, 'episode_recorder')
                assert len(recorders) == 1, recorders
                t_kill = time.time()
                os.kill(recorders[0], signal.SIGKILL)
                killed = recorders[0]
                before_kill = set((run / 'bags').rglob('*.mcap'))
            if killed is not None and restarted_recording(run / 'logs' / 'recorder0.log'):
                t_restart = time.monotonic()
                while time.monotonic() - t_restart < RESTART_WAIT_S and bringup.poll() is None:
                    watch.poll()
                    new = sorted(set((run / 'bags').rglob('*.mcap')) - before_kill)
                    if new and holds_whole_episode(new):
                        break
                    time.sleep(0.2)
                break
            time.sleep(POLL_S)
        assert killed is not None, 'training did not start'
    finally:
        if bringup.poll() is None:
            bringup.send_signal(signal.SIGINT)
        try:
            bringup.wait(timeout=60)
        except subprocess.TimeoutExpired:
            bringup.kill()
            bringup.wait()
        log.close()
    watch.poll()
    text = (tmp_path / 'bringup.log').read_text()
    assert 'recorder0 exited with code -9; restarting it' in text, text[-3000:]

    bags = run / 'bags'
    res = subprocess.run([sys.executable, '-m', 'muscle_naf.bag_recover', str(bags)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    recovered = [line for line in res.stdout.splitlines() if line.startswith('recovered')]
    assert len(recovered) == 1, res.stdout   # the killed recorder's open bag; the rest closed
    summary, feedback, excitation, total = bag_episodes(bags)

    # the same bags through rosbags' AnyReader (metadata.yaml + the rewritten file)
    from test_recorder_common import bag_dirs, read_anyreader
    assert sum(len(read_anyreader(b)) for b in bag_dirs(bags / 'env')) == total

    rows = [(int(r['episode']), int(r['length']), before, seen)
            for r, before, seen in watch.rows if r['mode'] == 'train']
    required = [r for r in rows if r[3] <= t_kill - 1.0]
    missing = [r[:2] for r in required if not whole(r[0], r[1], summary, feedback, excitation)]
    recent = [r for r in rows if t_kill - 1.0 < r[3] and r[2] < t_kill]
    recent_ok = sum(whole(r[0], r[1], summary, feedback, excitation) for r in recent)
    after = [r for r in rows if r[2] >= t_kill]
    print(f'\nkilled the recorder {t_kill - watch.rows[0][2]:.1f} s into training; '
          f'{len(required)} episodes ended > 1 s before the kill: {len(missing)} not whole in '
          f'the bags; {len(recent)} ended in the last second, {recent_ok} of them whole; '
          f'{len(after)} ended after the kill, '
          f'{sum(whole(r[0], r[1], summary, feedback, excitation) for r in after)} whole '
          f'(the gap is the restart); {total} messages in the bags\n{res.stdout.strip()}')
    assert len(required) > 20
    assert not missing, missing[:20]
    # the restarted recorder records again, into bags of its own (<bag>_1 if its episode
    # group is the killed one's), closed normally on Ctrl-C
    assert any(whole(r[0], r[1], summary, feedback, excitation) for r in after)
    assert any(line.startswith('intact') for line in res.stdout.splitlines()), res.stdout
