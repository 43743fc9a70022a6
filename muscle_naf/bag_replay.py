"""Replay a rosbag2 bag on its topics, like `ros2 bag play`.

    python -m muscle_naf.bag_replay BAG [--rate 1.0 | --fast] [--topics T ...]
                                        [--namespace NS] [--delay 1.0]

Messages are published as the bag's serialized bytes (no re-serialization) by rclpy
publishers of the recorded type, with the recorded QoS (reliability, durability), in bag
order, spaced by the recorded receive times divided by --rate, or back to back with --fast.
--namespace NS moves the topics from the recorder's namespace (stored in the bag) to NS, e.g.
to drive a simulator in another namespace from recorded excitations.
Exit codes: 0 done, 2 unusable input (one-line error), 130 interrupted.
"""
from __future__ import annotations

import argparse
import importlib
import signal
import sys
import time

from muscle_naf.bag_common import (CD_PREFIX, BagError, fail, find_bags, read_bag,
                                   rosbags_qos_to_rclpy)

PROG = 'bag_replay'


def remap(topic: str, recorded_ns: str | None, namespace: str | None) -> str:
    """Topic of the bag moved from the recorder's namespace to `namespace`."""
    if namespace is None:
        return topic
    ns_prefix = (recorded_ns or '/').rstrip('/')
    rel = topic[len(ns_prefix):] if ns_prefix and topic.startswith(ns_prefix + '/') else topic
    target = '/' + namespace.strip('/') if namespace.strip('/') else ''
    return f'{target}/{rel.lstrip("/")}'


def topic_selected(topic: str, wanted) -> bool:
    if not wanted:
        return True
    return any(topic == w or topic.rsplit('/', 1)[-1] == w.strip('/') or
               topic.endswith('/' + w.strip('/')) for w in wanted)


def resolve_type(type_name: str):
    """'pkg/msg/Name' -> rclpy message class, or BagError."""
    try:
        pkg, kind, name = type_name.split('/')
        return getattr(importlib.import_module(f'{pkg}.{kind}'), name)
    except (ValueError, ImportError, AttributeError):
        raise BagError(f'message type {type_name!r} is not available in this environment '
                       '(is its interface package built and sourced?)') from None


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split('\n')[0])
    parser.add_argument('bag', help='bag directory (with metadata.yaml)')
    timing = parser.add_mutually_exclusive_group()
    timing.add_argument('--rate', type=float, default=1.0, help='speed factor (default 1.0)')
    timing.add_argument('--fast', action='store_true', help='publish as fast as possible')
    parser.add_argument('--topics', nargs='+', default=None,
                        help='replay only these topics (full or relative names)')
    parser.add_argument('--namespace', default=None,
                        help="publish in this namespace instead of the recorded one ('' = root)")
    parser.add_argument('--delay', type=float, default=1.0,
                        help='s to wait after creating the publishers (discovery)')
    parser.add_argument('--wait-for-subscribers', type=float, default=0.0,
                        help='wait up to this many s until every publisher has a subscriber')
    args = parser.parse_args(argv)
    if args.rate <= 0:
        return fail(PROG, f'--rate must be > 0, not {args.rate}')

    try:
        bags, _ = find_bags([args.bag])
        if len(bags) != 1:
            raise BagError(f'{args.bag}: holds {len(bags)} bags; give one bag directory')
        _, conns, custom = read_bag(bags[0], topics=(), decode=False)  # connections only
        selected = [t for t in conns if topic_selected(t, args.topics)]
        messages, conns, custom = read_bag(bags[0], topics=selected, decode=False)
        if not messages:
            raise BagError(f'{args.bag}: no messages on the selected topics '
                           f'(bag topics: {", ".join(sorted(conns)) or "none"})')
        classes = {m[1]: resolve_type(m[1]) for m in messages}
    except BagError as exc:
        return fail(PROG, str(exc))

    import rclpy
    from rclpy.duration import Duration
    from rclpy.signals import SignalHandlerOptions

    stop = {'flag': False}

    def on_signal(*_):
        stop['flag'] = True
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    node = rclpy.create_node('bag_replay')
    recorded_ns = custom.get(CD_PREFIX + 'namespace')
    publishers = {}
    try:
        for topic in dict.fromkeys(m[0] for m in messages):
            conn = conns[topic]
            qos = rosbags_qos_to_rclpy(conn.ext.offered_qos_profiles,
                                       min_depth=1000 if args.fast else 100)
            publishers[topic] = node.create_publisher(
                classes[conn.msgtype], remap(topic, recorded_ns, args.namespace), qos)
        deadline = time.monotonic() + args.wait_for_subscribers
        while time.monotonic() < deadline and not stop['flag'] and not all(
                p.get_subscription_count() > 0 for p in publishers.values()):
            time.sleep(0.02)
        end = time.monotonic() + args.delay
        while time.monotonic() < end and not stop['flag']:
            time.sleep(0.02)

        t0 = messages[0][2]
        wall0 = time.monotonic()
        sent = 0
        for topic, _type, stamp, raw, _msg in messages:
            if stop['flag']:
                break
            if not args.fast:
                wait = wall0 + (stamp - t0) / 1e9 / args.rate - time.monotonic()
                while wait > 0 and not stop['flag']:
                    time.sleep(min(wait, 0.05))
                    wait = wall0 + (stamp - t0) / 1e9 / args.rate - time.monotonic()
                if stop['flag']:
                    break
            publishers[topic].publish(raw)
            sent += 1
        for pub in publishers.values():
            pub.wait_for_all_acked(Duration(seconds=5.0))
        print(f'{PROG}: published {sent} of {len(messages)} messages on '
              f'{len(publishers)} topics in {time.monotonic() - wall0:.2f} s', flush=True)
        return 130 if stop['flag'] else 0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    sys.exit(main())
