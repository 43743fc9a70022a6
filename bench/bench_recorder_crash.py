"""Recorder crash safety: writer designs side by side (CPU per message, throughput, data at risk).

    cd /work/main && source env.sh
    python bench/bench_recorder_crash.py [--steps 20] [--messages 60000] [--rate 1500]
                                         [--seconds 8] [--no-e2e]

Part 1, in one process, the recorder's own BagSink (the same flush policy as episode_recorder:
a flush 50 ms after an episode completed, checked every 50 ms, and at least every 1 s) fed a
stream shaped like the stack's (bag_fake_stack's topic mix: per step a StepFeedback, two
PoseStamped, a MarkerArray, a MuscleExcitation and a Float64MultiArray; an EpisodeSummary per
episode; real CDR bytes), one bag of 200 episodes per candidate:

  rosbags 1MiB (before)   rosbags' Writer as the recorder used it: chunks of 1 MiB, no flush
  rosbags + flush         rosbags' Writer, its pending chunk closed and flushed at each flush
  mcap + flush            the mcap library's Writer (McapBagWriter, the recorder's default)
  mcap + flush + fsync    the same, plus fdatasync every 1 s in a thread (FileSyncer)
  segments + merge        each flush writes a complete small MCAP file; merged into one at close

- fast: `--messages` messages back to back, the flush policy run on a virtual clock of
  `--rate` messages/s (so as many flushes per message as when recording at that rate): CPU
  us/message (process time, flushes and close included), messages/s, bytes/message, flushes.
- paced: `--rate` messages/s for `--seconds` s; every 50 ms the size of each file is noted
  (what a SIGKILL at that instant leaves: the kernel has it, the process's buffers are lost;
  the writers only append, so the file then was a prefix of the final one). Afterwards each
  prefix is read with bag_scan.scan_mcap (what bag_recover reads): messages written but
  not readable (mean, max), the age of the oldest such message (max), and episodes that had
  ended more than 1 s before the instant but are not whole in what is readable (total).

Part 2 (unless --no-e2e), real processes: bag_fake_stack streaming (no pause between episodes;
`--steps` steps at 2 ms/step, then 3 steps at 20 ms/step, ~ the traffic of a trained agent)
and episode_recorder with writer:=mcap (now) and writer:=rosbags flush_period:=0 (before),
SIGKILLed after ~8 s, bags repaired with bag_recover, read with the mcap library's reader:
recorder CPU per message published (/proc, after start-up), messages published more than 1 s
before the kill and missing, and episodes so lost.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from muscle_naf.bag_common import build_typestore  # noqa: E402
from muscle_naf.bag_scan import scan_mcap  # noqa: E402
from muscle_naf.bag_storage import BagSink, FileSyncer, McapBagWriter  # noqa: E402

HOLD_S = 0.05
TICK_S = 0.05
FLUSH_PERIOD = 1.0
TYPES = {
    'step_feedback': 'muscle_naf_msgs/msg/StepFeedback',
    'target_pose': 'geometry_msgs/msg/PoseStamped',
    'point_mass_pose': 'geometry_msgs/msg/PoseStamped',
    'muscle_markers': 'visualization_msgs/msg/MarkerArray',
    'excitation': 'muscle_naf_msgs/msg/MuscleExcitation',
    'excitation_array': 'std_msgs/msg/Float64MultiArray',
    'episode_summary': 'muscle_naf_msgs/msg/EpisodeSummary',
}


def templates(muscles=6):
    """CDR bytes per topic (real messages of the stack's types)."""
    from geometry_msgs.msg import PoseStamped
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension
    from visualization_msgs.msg import Marker, MarkerArray
    from muscle_naf_msgs.msg import EpisodeSummary, MuscleExcitation, StepFeedback
    fb = StepFeedback(episode=1, step=1, excitation=[0.5] * muscles,
                      muscle_force=[1.0] * muscles)
    fb.header.frame_id = 'world'
    pose = PoseStamped()
    pose.header.frame_id = 'world'
    markers = MarkerArray(markers=[Marker(id=i, ns='muscles', type=Marker.LINE_STRIP)
                                   for i in range(muscles)])
    for mk in markers.markers:
        mk.header.frame_id = 'world'
    arr = Float64MultiArray(data=[0.5] * muscles)
    arr.layout.dim = [MultiArrayDimension(label='1:1', size=muscles, stride=muscles)]
    msgs = {'step_feedback': fb, 'target_pose': pose, 'point_mass_pose': pose,
            'muscle_markers': markers,
            'excitation': MuscleExcitation(episode=1, step=1, excitation=[0.5] * muscles),
            'excitation_array': arr,
            'episode_summary': EpisodeSummary(episode=1, mode='train', steps=20)}
    return {k: bytes(serialize_message(v)) for k, v in msgs.items()}


def stream(steps):
    """(topic, episode, last message of its episode?) forever, in the stack's order."""
    e = 0
    while True:
        for k in range(steps + 1):
            yield 'step_feedback', e, False
            yield 'target_pose', e, False
            yield 'point_mass_pose', e, False
            yield 'muscle_markers', e, False
            if k < steps:
                yield 'excitation', e, False
                yield 'excitation_array', e, False
        yield 'episode_summary', e, True
        e += 1


class SegmentWriter:
    """Candidate 'per-episode files merged at the end': each flush writes the pending messages
    as a complete MCAP file <bag>/segments/NNNNNN.mcap; close() merges them into the bag."""

    storage_id = 'mcap'

    def __init__(self, bag_dir, custom):
        self.inner = McapBagWriter(bag_dir, custom)   # the final file (header now)
        self.seg_dir = pathlib.Path(bag_dir) / 'segments'
        self.seg_dir.mkdir()
        self.conns = []          # (topic, type, msgdef, hash, qos)
        self.pending = []
        self.n = 0

    def add_connection(self, topic, msgtype, msgdef, rihs01, qos_list):
        self.conns.append((topic, msgtype, msgdef, rihs01, qos_list))
        return len(self.conns) - 1

    def write(self, conn, stamp, data):
        self.pending.append((conn, stamp, data))

    def flush(self):
        from mcap.writer import CompressionType, Writer
        if not self.pending:
            return
        path = self.seg_dir / f'{self.n:06d}.mcap'
        self.n += 1
        with open(path, 'xb') as f:
            w = Writer(f, compression=CompressionType.NONE)
            w.start(profile='ros2', library='segment')
            ids, schemas = {}, {}
            for cid in sorted({c for c, _, _ in self.pending}):
                topic, msgtype, msgdef, rihs01, _qos = self.conns[cid]
                if msgtype not in schemas:
                    schemas[msgtype] = w.register_schema(msgtype, 'ros2msg', msgdef.encode())
                ids[cid] = w.register_channel(topic, 'cdr', schemas[msgtype],
                                              {'topic_type_hash': rihs01})
            for cid, stamp, data in self.pending:
                w.add_message(ids[cid], stamp, data, stamp)
            w.finish()
        self.pending = []

    def close(self, custom):
        from mcap.reader import make_reader
        self.flush()
        conns = {}
        for seg in sorted(self.seg_dir.glob('*.mcap')):
            with open(seg, 'rb') as f:
                for _schema, channel, message in make_reader(f).iter_messages(
                        log_time_order=False):
                    key = channel.topic
                    if key not in conns:
                        topic, msgtype, msgdef, rihs01, qos = next(
                            c for c in self.conns if c[0] == key)
                        conns[key] = self.inner.add_connection(topic, msgtype, msgdef, rihs01,
                                                               qos)
                    self.inner.write(conns[key], message.log_time, message.data)
        self.inner.close(custom)
        shutil.rmtree(self.seg_dir)

    def files(self):
        return sorted(self.seg_dir.glob('*.mcap')) if self.seg_dir.exists() else []


def rosbags_writer(path, custom):
    from muscle_naf.bag_storage import RosbagsBagWriter
    return RosbagsBagWriter(path, custom, 'mcap')


CANDIDATES = [  # name, writer, flush?, fsync?
    ('rosbags 1MiB (before)', rosbags_writer, False, False),
    ('rosbags + flush', rosbags_writer, True, False),
    ('mcap + flush', McapBagWriter, True, False),
    ('mcap + flush + fsync', McapBagWriter, True, True),
    ('segments + merge', SegmentWriter, True, False),
]


def run_candidate(folder, writer, flush, fsync, steps, data, rate, n_messages=None,
                  seconds=None):
    """Feed one bag at `rate` messages/s: for `seconds` s in real time (paced, with snapshots),
    or `n_messages` back to back on a virtual clock advancing 1/rate per message (fast: the
    same flush cadence per message as paced, so CPU/message includes the flushes)."""
    store = build_typestore()
    sink = BagSink(folder / 'bag', 'mcap', store, {'run': 'bench'}, writer)
    syncer = FileSyncer(1.0 if fsync else 0)
    period = FLUSH_PERIOD if flush else 0
    gen = stream(steps)
    paced = seconds is not None
    log = []            # (stamp, topic, episode, write time)
    ended = {}          # episode -> write time of its summary
    snaps = []          # (time, messages written, {file: size})
    t0 = time.monotonic()
    next_tick = t0 + TICK_S
    cpu0 = time.process_time()
    i = 0
    base = time.time_ns()
    while True:
        if paced:
            now = time.monotonic()
            if now - t0 >= seconds:
                break
        else:
            if i >= n_messages:
                break
            now = t0 + i / rate
        if now >= next_tick:
            next_tick += TICK_S
            if sink.maybe_flush(now, period):
                syncer.add(*sink.files())
            if paced:
                snaps.append((now, i, {str(p): p.stat().st_size for p in sink.files()}))
            continue
        if paced and t0 + i / rate > now:
            time.sleep(max(0.0, min(t0 + i / rate, next_tick) - now))
            continue
        topic, episode, last = next(gen)
        stamp = base + i
        sink.write('/' + topic, TYPES[topic], [], stamp, data[topic], now)
        sink.episodes.add(episode)
        if paced:
            log.append((stamp, topic, episode, now))
        if last:
            ended[episode] = now
            sink.flush_at = min(sink.flush_at or float('inf'), now + HOLD_S)
        i += 1
    final_files = {str(p): p.read_bytes() for p in sink.files()} if paced else {}
    sink.close()
    syncer.stop()
    cpu = time.process_time() - cpu0
    wall = time.monotonic() - t0
    total = sum(p.stat().st_size for p in (folder / 'bag').rglob('*') if p.is_file())
    return {'messages': i, 'cpu': cpu, 'wall': wall, 'bytes': total, 'flushes': sink.flushes,
            'syncs': syncer.syncs}, snaps, log, ended, final_files


def at_risk(snaps, log, ended, final_files, steps):
    """Per snapshot: messages written but unreadable, oldest such, finished episodes lost."""
    per_episode = {}
    for stamp, _topic, episode, _t in log:
        per_episode.setdefault(episode, set()).add(stamp)
    cache = {}
    lost_counts, ages, lost_eps = [], [], 0
    for t, written, sizes in snaps:
        readable = set()
        for name, size in sizes.items():
            data = final_files.get(name)
            if data is None:        # a segment file merged away later: complete when listed
                continue
            key = (name, size)
            if key not in cache:
                cache[key] = {s for _, s, _ in scan_mcap(name, data[:size]).messages}
            readable |= cache[key]
        missing = [entry for entry in log[:written] if entry[0] not in readable]
        lost_counts.append(len(missing))
        ages.append(max((t - m[3] for m in missing), default=0.0))
        lost_eps += sum(1 for e, te in ended.items() if te <= t - 1.0 and
                        not per_episode[e] <= readable)
    return lost_counts, ages, lost_eps


def part1(args, data):
    print(f'\nPart 1: one bag per candidate, {args.steps} steps/episode '
          f'({6 * args.steps + 4 + 1} messages/episode), flush policy of episode_recorder')
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        warm = pathlib.Path(tmp) / 'warm-up'   # imports, typestore, first-call costs
        warm.mkdir()
        run_candidate(warm, McapBagWriter, True, False, args.steps, data, args.rate,
                      n_messages=2000)
        run_candidate(warm / 'r', rosbags_writer, True, False, args.steps, data, args.rate,
                      n_messages=2000) if warm.joinpath('r').mkdir() is None else None
        for name, writer, flush, fsync in CANDIDATES:
            folder = pathlib.Path(tmp) / f'fast_{len(rows)}'
            folder.mkdir()
            runs = []
            for rep in range(args.repeats):  # the least disturbed of a few runs
                sub = folder / str(rep)
                sub.mkdir()
                runs.append(run_candidate(sub, writer, flush, fsync, args.steps, data,
                                          args.rate, n_messages=args.messages)[0])
            fast = min(runs, key=lambda r: r['cpu'])
            folder = pathlib.Path(tmp) / f'paced_{len(rows)}'
            folder.mkdir()
            paced, snaps, log, ended, finals = run_candidate(
                folder, writer, flush, fsync, args.steps, data, args.rate, seconds=args.seconds)
            if writer is SegmentWriter:
                lost, ages, lost_eps = segments_risk(snaps, log, ended)
            else:
                lost, ages, lost_eps = at_risk(snaps, log, ended, finals, args.steps)
            rows.append((name, fast, paced, lost, ages, lost_eps, len(snaps)))
            print(f'  {name}: done', flush=True)
    print(f'\n{"candidate":<24} {"CPU us/msg":>10} {"msg/s":>8} {"B/msg":>6} {"flushes":>8} | '
          f'{"at risk: mean":>13} {"max msgs":>8} {"oldest s":>8} {"ended>1s lost":>13}')
    for name, fast, paced, lost, ages, lost_eps, n in rows:
        print(f'{name:<24} {fast["cpu"] / fast["messages"] * 1e6:>10.2f} '
              f'{fast["messages"] / fast["wall"]:>8.0f} {fast["bytes"] / fast["messages"]:>6.0f} '
              f'{fast["flushes"]:>8} | {sum(lost) / len(lost):>13.0f} {max(lost):>8} '
              f'{max(ages):>8.2f} {lost_eps:>13}')
    print(f'(fast: {args.messages} messages, flushes timed as at {args.rate} msg/s; paced: '
          f'{args.rate} msg/s for {args.seconds} s, '
          f'{rows[0][6]} kill instants each; "ended>1s lost": episodes ended more than 1 s '
          'before an instant and not whole in what a kill then leaves, summed over instants)')


def segments_risk(snaps, log, ended):
    """Segments: a segment file appears complete (written and closed in one flush), but the
    listing is taken after the flush; what a kill leaves = the segments listed."""
    per_episode = {}
    for stamp, _topic, episode, _t in log:
        per_episode.setdefault(episode, set()).add(stamp)
    # rebuild: messages in segment n = those flushed at the n-th flush; flush boundaries are
    # where the listing grew: messages written before the snapshot that listed segment n
    lost_counts, ages, lost_eps = [], [], 0
    prev_files, covered = 0, 0
    for t, written, sizes in snaps:
        if len(sizes) > prev_files:
            covered = written   # the flush just before this snapshot took everything written
            prev_files = len(sizes)
        readable = {entry[0] for entry in log[:covered]}
        missing = [entry for entry in log[:written] if entry[0] not in readable]
        lost_counts.append(len(missing))
        ages.append(max((t - m[3] for m in missing), default=0.0))
        lost_eps += sum(1 for e, te in ended.items() if te <= t - 1.0 and
                        not per_episode[e] <= readable)
    return lost_counts, ages, lost_eps


# ---------------------------------------------------------------------------- part 2
def proc_cpu(pid):
    fields = pathlib.Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def part2(args):
    sys.path.insert(0, str(ROOT / 'test'))
    from ros_helpers import claim_domain_id, start_python, stop
    from test_recorder_common import fake_args, recorder_args
    claim_domain_id()
    print('\nPart 2: real recorder + bag_fake_stack (6 muscles, no pause between episodes, '
          '200 episodes per bag), SIGKILL after ~8 s, then bag_recover')
    print(f'{"stack":<22} {"recorder":<32} {"in bags":>8} {"CPU us/msg":>10} | '
          f'{"published":>9} {">1s before kill lost":>20} {"episodes lost (ended >1s)":>26}')
    recorders = (('writer:=mcap (now)', {}),
                 ('writer:=rosbags flush_period:=0', {'writer': 'rosbags', 'flush_period': 0.0}))
    stacks = ((f'{args.steps} steps, 2 ms/step', args.steps, 0.002),
              ('3 steps, 20 ms/step', 3, 0.02))
    for (stack_label, steps, period), (label, params) in (
            (s, r) for s in stacks for r in recorders):
        with tempfile.TemporaryDirectory() as tmp:
            tmp = pathlib.Path(tmp)
            out, log = tmp / 'bags', tmp / 'pub.jsonl'
            rec = start_python(recorder_args(out, 'e2e', split='episodes', episodes_per_bag=200,
                                             **params))
            stack = start_python(fake_args('', 100000, steps, period=period, gap=0.0,
                                           log=log, wait_subscribers=30, muscles=6))
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and not (log.exists() and log.stat().st_size):
                time.sleep(0.05)
            time.sleep(1.0)
            cpu1, t1 = proc_cpu(rec.pid), time.time_ns()
            time.sleep(7.0)
            cpu2, t_kill = proc_cpu(rec.pid), time.time_ns()
            rec.send_signal(signal.SIGKILL)
            stop(rec)
            stop(stack, timeout=30)  # unacked topics: 2 s each; its log must be whole
            subprocess.run([sys.executable, '-m', 'muscle_naf.bag_recover', str(out)],
                           capture_output=True, text=True, check=True)
            published = [json.loads(x) for x in log.read_text().splitlines() if x]
            published = [p for p in published if p['topic'] != 'muscle_layout']
            window = [p for p in published if t1 <= p['stamp'] < t_kill]
            recorded = recorded_ids(out)
            old = [p for p in published if p['stamp'] < t_kill - 10**9]
            lost = [p for p in old if published_id(p) not in recorded]
            ended = {p['episode'] for p in old if p['topic'] == 'episode_summary'}
            lost_eps = sorted({p['episode'] for p in lost} & ended)
            print(f'{stack_label:<22} {label:<32} {len(recorded):>8} '
                  f'{(cpu2 - cpu1) / len(window) * 1e6:>10.0f} | '
                  f'{len(published):>9} {len(lost):>20} '
                  f'{len(lost_eps):>26}', flush=True)


def published_id(entry):
    """A published message as bag_fake_stack logs it: (topic, header stamp) or (topic, e, k)."""
    if entry['topic'] == 'excitation_array':
        return (entry['topic'], entry['episode'], entry['step'])
    return (entry['topic'], entry['stamp'])


def recorded_ids(out):
    """published_id() of every message in the bags, read with the mcap library's indexed
    reader and mcap_ros2's decoder (not the recorder's code)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    ids = set()
    for f in sorted(out.rglob('*.mcap')):
        with open(f, 'rb') as fh:
            reader = make_reader(fh, decoder_factories=[DecoderFactory()])
            for _s, ch, _m, msg in reader.iter_decoded_messages(log_time_order=False):
                rel = ch.topic.rsplit('/', 1)[-1]
                if rel == 'muscle_layout':
                    continue
                if rel == 'excitation_array':
                    e, k = map(int, msg.layout.dim[0].label.split(':'))
                    ids.add((rel, e, k))
                    continue
                header = msg.markers[0].header if rel == 'muscle_markers' else msg.header
                ids.add((rel, header.stamp.sec * 10**9 + header.stamp.nanosec))
    return ids


def main():
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--steps', type=int, default=20)
    ap.add_argument('--messages', type=int, default=60000)
    ap.add_argument('--rate', type=float, default=1500.0)
    ap.add_argument('--seconds', type=float, default=8.0)
    ap.add_argument('--repeats', type=int, default=3, help='fast runs per candidate')
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--no-e2e', action='store_true')
    args = ap.parse_args()
    random.seed(args.seed)
    load = open('/proc/loadavg').read().split()[:3]
    print(f'{os.cpu_count()} cores, load average {" ".join(load)} at start')
    data = templates()
    part1(args, data)
    if not args.no_e2e:
        part2(args)


if __name__ == '__main__':
    main()
