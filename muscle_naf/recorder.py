"""episode_recorder: records the stack's topics into rosbag2 bags, one bag per episode.

Subscriptions are raw (serialized CDR, no deserialization on the hot path) and the bytes go
unchanged into the bag: MCAP written with the mcap library (bag_storage.McapBagWriter) by
default, sqlite3 (rosbags' Writer) optional. Custom types are registered from muscle_naf_msgs'
.msg files, so each bag embeds its message definitions. Crash safety: an open bag is flushed
to the OS when an episode in it is complete and at least every flush_period s, and synced to
disk every fsync_period s, so a SIGKILL leaves every finished episode in the file;
`python -m muscle_naf.bag_recover` indexes such a file and writes its metadata.yaml.
See docs/RECORDING.md for the episode attribution rules, late-join and loss figures.
"""
from __future__ import annotations

import datetime
import pathlib
import signal
import sys
import time
from collections import OrderedDict, deque

import rclpy
from rclpy.callback_groups import CallbackGroup
from rclpy.exceptions import InvalidHandle, ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rclpy.signals import SignalHandlerOptions
from rcl_interfaces.msg import ParameterDescriptor

from muscle_naf.bag_common import (EPISODE_TAGGED, LATCHED_TOPICS, SKELETON_TOPICS,
                                   STACK_TOPICS, STEP_TAGGED, episode_step,
                                   build_typestore, header_stamp,
                                   import_type as _import_type, rclpy_qos_to_rosbags)
from muscle_naf.bag_storage import BagSink, FileSyncer
from muscle_naf.episode_ledger import EpisodeLedger

SPLIT_MODES = ('episode', 'episodes', 'run')
PENDING_LIMIT = 10000  # untagged messages kept while no episode has been seen yet
HOLD_S = 0.05  # untagged messages wait this long for the step_feedback they go with
HOUSEKEEPING_PERIOD = 0.05  # s: take what the readers hold, attribute, flush, close
# Reader history per recorded stream topic. DDS acknowledges a sample once it is in this
# history, so the writer's depth does not protect a recorder that stalls (a bag closing, a
# descheduled process): its own history must hold the backlog. 1000 lost 0.3 % of the
# step_feedback in the main job (docs/NODES.md); 20000 is ~20 s of the stack's traffic per
# topic at training speed, a few MB.
STREAM_DEPTH = 20000


class TakenByTheRecorder(CallbackGroup):
    """The group of the recorded topics' subscriptions: no executor runs them. The
    recorder takes whatever their readers hold at each housekeeping tick instead, which costs a
    fraction of the classic executor's wait-set rebuild per message (Jazzy's EventsExecutor
    fails on callbacks that take the MessageInfo, which the receive stamps come from)."""

    def can_execute(self, entity) -> bool:
        return False

    def beginning_execution(self, entity) -> bool:
        return False

    def ending_execution(self, entity) -> None:
        pass


class EpisodeRecorder(Node):

    def __init__(self):
        super().__init__('episode_recorder')
        stamp = datetime.datetime.now().strftime('%Y%m%d_%H%M%S')

        def declare(name, default, description):
            if isinstance(default, float):  # accept 1 as well as 1.0 on the command line
                value = self.declare_parameter(name, default, ParameterDescriptor(
                    description=description, dynamic_typing=True)).value
                try:
                    return float(value)
                except (TypeError, ValueError):
                    raise ValueError(f'{name} must be a number, not {value!r}') from None
            return self.declare_parameter(
                name, default, ParameterDescriptor(description=description)).value

        self.run_name = declare('run_name', f'run_{stamp}',
                                'Run name: prefix of every bag name')
        out = declare('output_dir', '',
                      'Run folder receiving the bags (default: ./bags/<run_name>)')
        known = {**STACK_TOPICS, **SKELETON_TOPICS}   # the stack's topics and their types
        topics = declare('topics', list(known),
                         'Topics to record, relative to the node namespace or absolute')
        self.storage = declare('storage', 'mcap', 'Bag storage: mcap or sqlite3')
        self.split = declare('split', 'episode',
                             'episode: one bag per episode; episodes: one bag per '
                             'episodes_per_bag episodes; run: one bag for the run')
        self.per_bag = declare('episodes_per_bag', 10, 'Episodes per bag when split=episodes')
        self.close_delay = declare(
            'close_delay', 2.0,
            'Seconds a superseded bag (a later episode has started) stays open for late '
            'messages when its EpisodeSummary has not arrived')
        self.summary_close_delay = declare(
            'summary_close_delay', 0.2,
            'Seconds a superseded bag stays open once its EpisodeSummary has arrived')
        self.writer = declare(
            'writer', 'mcap', "MCAP writer: mcap (the mcap library) or rosbags (rosbags' "
            'Writer, chunks cut at each flush); sqlite3 always uses rosbags')
        self.flush_period = declare(
            'flush_period', 1.0,
            'Longest time (s) recorded data waits in memory; an open bag is also flushed as '
            'soon as an episode in it is complete. 0: flush only when a chunk is full and on '
            'close (a SIGKILL then loses the open bags)')
        self.fsync_period = declare(
            'fsync_period', 1.0, 'Seconds between fdatasync of the flushed bag files (a '
            'crash of the machine keeps what was synced); 0: never')
        if self.writer not in ('mcap', 'rosbags'):
            raise ValueError(f"writer must be 'mcap' or 'rosbags', not {self.writer!r}")
        if self.flush_period < 0 or self.fsync_period < 0:
            raise ValueError('flush_period and fsync_period must be >= 0')
        if self.storage not in ('mcap', 'sqlite3'):
            raise ValueError(f"storage must be 'mcap' or 'sqlite3', not {self.storage!r}")
        if self.split not in SPLIT_MODES:
            raise ValueError(f'split must be one of {SPLIT_MODES}, not {self.split!r}')
        if self.per_bag < 1:
            raise ValueError('episodes_per_bag must be >= 1')
        self.out_dir = pathlib.Path(out) if out else pathlib.Path('bags') / self.run_name
        self.out_dir.mkdir(parents=True, exist_ok=True)

        self.typestore = build_typestore()
        self.syncer = FileSyncer(self.fsync_period,
                                 on_error=lambda text: self.get_logger().warning(text))
        self.syncer.add(self.out_dir, self.out_dir.parent)
        self.taken_here = TakenByTheRecorder()
        self.header_first = set()  # recorded types starting with a std_msgs/Header
        self.subs = {}          # resolved topic -> Subscription
        self.types = {}         # resolved topic -> type name
        self.offered = {}       # resolved topic -> [rosbags Qos] last seen
        self.latched = {}       # resolved topic -> [stamp, data, written]
        self.received = {}      # resolved topic -> messages received
        self.wanted = []        # resolved topics whose type is not known yet
        self.bags: OrderedDict = OrderedDict()  # key -> BagSink (open)
        self.closed = []        # (path, count) of closed bags
        self.pending = []       # untagged messages before the first episode
        self.ledger = EpisodeLedger()  # attribution, completion, loss (a bag closes soon
        #                                after its last episode is complete)
        self.held = deque()          # untagged messages waiting for attribution
        self.callbacks = 0
        self.last_callback = {}  # resolved topic -> monotonic time of its last callback
        self.stop_stamp = None  # set by the signal handler (time.time_ns())
        self.after_stop = set()

        # The stack's own topics (their types are known) are subscribed now, step_feedback
        # last: a participant announces its readers in order, so a simulator that sees this
        # reader (its start gate, feedback_subscribers) already sees the others, and its first
        # step reaches every one. Other topics are subscribed once they appear in the graph.
        for topic in sorted(topics, key=lambda t: t.rsplit('/', 1)[-1] == 'step_feedback'):
            resolved = self.resolve_topic_name(topic)
            rel = topic.rsplit('/', 1)[-1]
            if rel in known:
                self._subscribe(resolved, known[rel])
            else:
                self.wanted.append(resolved)
        self.create_timer(HOUSEKEEPING_PERIOD, self._housekeeping)
        self._last_graph = 0.0
        self.get_logger().info(
            f'recording {sorted(self.subs) + self.wanted} to {self.out_dir} '
            f'({self.storage}, split={self.split})')

    # ------------------------------------------------------------------ subscriptions
    def _sub_qos(self, topic, reliable=True):
        rel = topic.rsplit('/', 1)[-1]
        if rel in LATCHED_TOPICS:
            return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                              reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.TRANSIENT_LOCAL)
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=STREAM_DEPTH,
                          reliability=(ReliabilityPolicy.RELIABLE if reliable
                                       else ReliabilityPolicy.BEST_EFFORT),
                          durability=DurabilityPolicy.VOLATILE)

    def _subscribe(self, topic, type_name, reliable=True):
        try:
            self.typestore.generate_msgdef(type_name, ros_version=2)
            msg_class = _import_type(type_name)
        except Exception as exc:  # noqa: BLE001
            self.get_logger().error(f'cannot record {topic} ({type_name}): {exc}')
            return
        self.types[topic] = type_name
        fields = self.typestore.fielddefs[type_name][1]
        if fields and fields[0][1][1] == 'std_msgs/msg/Header':
            self.header_first.add(type_name)
        self.received.setdefault(topic, 0)
        self.subs[topic] = self.create_subscription(
            msg_class, topic, lambda data, info, t=topic: self._on_message(t, data, info),
            self._sub_qos(topic, reliable), raw=True, callback_group=self.taken_here)

    def _take_all(self):
        """Every message the readers hold: the latched topics first (every bag starts with
        them), then step_feedback (it opens the episodes), then the rest."""
        for topic, sub in sorted(self.subs.items(), key=lambda item: self._take_rank(item[0])):
            self._take(topic, sub)

    @staticmethod
    def _take_rank(topic):
        name = topic.rsplit('/', 1)[-1]
        return 0 if name in LATCHED_TOPICS else 1 if name == 'step_feedback' else 2

    def _take(self, topic, sub):
        try:
            with sub.handle:
                while (taken := sub.handle.take_message(sub.msg_type, True)) is not None:
                    self._on_message(topic, *taken)
        except InvalidHandle:   # destroyed meanwhile
            pass

    def _refresh_offered(self, topic):
        infos = self.get_publishers_info_by_topic(topic)
        if infos:
            self.offered[topic] = [rclpy_qos_to_rosbags(i.qos_profile) for i in infos]
        return infos

    def _housekeeping(self):
        self._take_all()
        now = time.monotonic()
        if now - self._last_graph > 1.0:
            self._last_graph = now
            names = dict(self.get_topic_names_and_types()) if self.wanted else {}
            for topic in list(self.wanted):
                if topic in names and names[topic]:
                    self.wanted.remove(topic)
                    self._subscribe(topic, names[topic][0])
            for topic, sub in list(self.subs.items()):
                infos = self._refresh_offered(topic)
                best_effort = any(i.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
                                  for i in infos)
                if best_effort and sub.qos_profile.reliability == ReliabilityPolicy.RELIABLE \
                        and topic.rsplit('/', 1)[-1] not in LATCHED_TOPICS:
                    # A reliable reader cannot match a best-effort writer (ros2 bag adapts too).
                    self.get_logger().warn(f'{topic}: best-effort publisher, resubscribing')
                    self._take(topic, sub)
                    self.destroy_subscription(sub)
                    self._subscribe(topic, self.types[topic], reliable=False)
        self._flush_held()
        for bag in self.bags.values():
            if bag.maybe_flush(now, self.flush_period):
                self.syncer.add(*bag.files())
        self._close_finished(now)

    # ------------------------------------------------------------------ routing
    def _key(self, episode):
        if self.split == 'episode':
            return episode
        if self.split == 'episodes':
            return episode // self.per_bag
        return 0

    def _bag_name(self, key):
        if key < 0:
            name = f'{self.run_name}_noepisode'
        elif self.split == 'episode':
            name = f'{self.run_name}_ep{key:06d}'
        elif self.split == 'episodes':
            first = key * self.per_bag
            name = f'{self.run_name}_ep{first:06d}-{first + self.per_bag - 1:06d}'
        else:
            name = self.run_name
        path, n = self.out_dir / name, 0
        while path.exists():  # e.g. the simulator restarted its episode count
            n += 1
            path = self.out_dir / f'{name}_{n}'
        return path

    def _open_bag(self, key, stamp):
        custom = {'run': self.run_name, 'namespace': self.get_namespace(),
                  'split': self.split, 'recorder': self.get_fully_qualified_name()}
        copies = [t for t, v in self.latched.items() if v[2]]
        if copies:
            custom['latched_copies'] = ','.join(sorted(copies))
        bag = BagSink(self._bag_name(key), self.storage, self.typestore, custom, self.writer)
        self.syncer.add(bag.path, self.out_dir)  # the new folder's entries, at the next sync
        now = time.monotonic()
        for other in self.bags.values():
            if other.superseded_at is None:
                other.superseded_at = now
        self.bags[key] = bag
        self.get_logger().info(f'opened bag {bag.path}')
        # Self-contained bags: the latched layout again, stamped at the bag's start.
        for topic in copies:
            bag.write(topic, self.types[topic], self.offered.get(topic, []), stamp,
                      self.latched[topic][1])
        for item in self.pending:
            self._write(bag, *item)
        self.pending.clear()
        return bag

    def _write(self, bag, topic, stamp, data):
        if topic not in self.offered and not self._refresh_offered(topic):
            self.offered[topic] = []  # publisher already gone; housekeeping retries
        bag.write(topic, self.types[topic], self.offered.get(topic, []), stamp, data)
        if topic in self.latched:
            self.latched[topic][2] = True

    def _on_message(self, topic, data, info):
        stamp = info.get('received_timestamp') or time.time_ns()
        now = time.monotonic()
        self.callbacks += 1
        self.last_callback[topic] = now
        self.received[topic] += 1
        if self.stop_stamp is not None and stamp > self.stop_stamp:
            self.after_stop.add(topic)
        type_name = self.types[topic]
        if topic.rsplit('/', 1)[-1] in LATCHED_TOPICS or \
                self.subs[topic].qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL:
            # Latched (the layout): written at once, so that every bag opened from now on
            # starts with a copy of it.
            self.latched[topic] = [stamp, data, False]
            self._route(topic, stamp, data, self._episode_of_untagged(topic, stamp, data))
            return
        if type_name not in EPISODE_TAGGED:
            # Attributed later (_flush_held): the executor may run this callback before the
            # one of a step_feedback that arrived earlier.
            self.held.append((now, stamp, topic, data))
            return
        if type_name in STEP_TAGGED:    # at every step: read from the bytes
            tags = episode_step(data)
            if tags is None:    # too short for its type: filed by its arrival, like untagged
                self.get_logger().warning(f'{topic}: a message too short for its type',
                                          throttle_duration_sec=5.0)
                self.held.append((now, stamp, topic, data))
                return
            episode, step = tags
        else:                           # EpisodeSummary: once an episode
            msg = deserialize_message(data, _import_type(type_name))
            episode = int(msg.episode)
        ledger, kind = self.ledger, type_name.rsplit('/', 1)[-1]
        if kind == 'StepFeedback':
            warning = ledger.feedback(episode, step, stamp, header_stamp(type_name, data))
            if warning:
                self.get_logger().warning(warning, throttle_duration_sec=5.0)
        elif kind == 'EpisodeSummary':
            ledger.summary(episode, int(msg.steps))
        else:
            ledger.tagged(episode)
        self._route(topic, stamp, data, episode)
        if kind in ('StepFeedback', 'EpisodeSummary') and ledger.complete(episode):
            bag = self.bags.get(self._key(episode))
            if bag is None:
                return
            # Complete: flush once the untagged messages held with it are written.
            bag.flush_at = min(bag.flush_at or float('inf'), time.monotonic() + HOLD_S)
            if self.split == 'episode' or (
                    self.split == 'episodes' and episode % self.per_bag == self.per_bag - 1):
                bag.summarized = True

    def _flush_held(self, force=False):
        """Attribute and write the untagged messages held for at least HOLD_S."""
        limit = time.monotonic() - HOLD_S
        while self.held and (force or self.held[0][0] <= limit):
            _, stamp, topic, data = self.held.popleft()
            self._route(topic, stamp, data, self._episode_of_untagged(topic, stamp, data))

    def _episode_of_untagged(self, topic, stamp, data):
        return self.ledger.episode_of(
            stamp, header_stamp(self.types[topic], data, self.header_first))

    def _route(self, topic, stamp, data, episode):
        if episode is None and self.split != 'run':
            # Nothing says which episode yet: keep for the first episode's bag; past
            # PENDING_LIMIT (no episode stream at all) write a '<run>_noepisode' bag.
            if -1 not in self.bags and len(self.pending) < PENDING_LIMIT:
                self.pending.append((topic, stamp, data))
                return
            key = -1
        else:
            key = self._key(episode or 0)
        bag = self.bags.get(key)
        if bag is None:
            bag = self._open_bag(key, stamp)
        self._write(bag, topic, stamp, data)
        if episode is not None:
            bag.episodes.add(episode)

    def _close_finished(self, now):
        for key, bag in list(self.bags.items()):
            if bag.superseded_at is None:
                continue
            delay = self.summary_close_delay if bag.summarized else self.close_delay
            if now - bag.superseded_at >= delay:
                self._close(key)

    def _close(self, key):
        bag = self.bags.pop(key)
        try:
            bag.close()
        except Exception as exc:  # noqa: BLE001 - keep closing the other bags
            self.get_logger().error(f'closing bag {bag.path} failed: {exc}')
            return
        self.closed.append((bag.path, bag.count))
        self.syncer.add(*bag.files(), bag.path / 'metadata.yaml', bag.path)
        self.get_logger().info(f'closed bag {bag.path} ({bag.count} messages, '
                               f'{bag.flushes} flushes)')

    def close_all(self):
        self._flush_held(force=True)
        if self.pending:  # messages but never an episode number
            bag = self.bags.get(-1) or self._open_bag(-1, self.pending[0][1])
            for item in self.pending:
                self._write(bag, *item)
            self.pending.clear()
        for key in list(self.bags):
            self._close(key)
        self.syncer.stop()
        total = sum(self.received.values())
        self.get_logger().info(
            f'recorder stopped: {total} messages received, {len(self.closed)} bags closed; '
            f'received per topic: {dict(sorted(self.received.items()))}; step_feedback lost: '
            f'{self.ledger.missed_steps} steps, {self.ledger.missed_episodes} whole episodes')

    def drain(self, executor, max_seconds=2.0, idle_seconds=0.5):
        """After a stop signal: take what the middleware already holds, then return.

        A topic is done when it delivered a message received after the signal (its reader
        queue is ordered, so everything received before was taken) or has been quiet for
        idle_seconds; returns when every topic is done, or after max_seconds. A publisher
        descheduled on a loaded 2-core machine can pause for a few tenths of a second right
        at the signal, hence the default of 0.5 s.
        """
        start = time.monotonic()
        deadline = start + max_seconds
        while time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.01)
            now = time.monotonic()
            if all(t in self.after_stop or
                   now - max(self.last_callback.get(t, 0.0), start) >= idle_seconds
                   for t in self.subs):
                return


def main(args=None):
    # rclpy's own SIGINT/SIGTERM handlers shut the context down at once, before the
    # messages the middleware already holds can be taken; ours only ask the loop to stop.
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    stop = {'signal': None}

    def on_signal(signum, _frame):
        if stop['signal'] is None:
            stop['signal'] = signum
            if node is not None:
                node.stop_stamp = time.time_ns()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    code = 0
    try:
        node = EpisodeRecorder()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        print('episode_recorder: ready', flush=True)
        while stop['signal'] is None:
            executor.spin_once(timeout_sec=0.1)
        node.drain(executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ValueError, ParameterException) as exc:  # bad parameter value
        print(f'episode_recorder: error: {exc}', file=sys.stderr)
        code = 2
    finally:
        if node is not None:
            node.close_all()
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == '__main__':
    sys.exit(main())
