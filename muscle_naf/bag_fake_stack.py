"""A stand-in for the simulator + agent pair, for recorder tests and demos.

`python -m muscle_naf.bag_fake_stack [--episodes 3 --steps 5 ...]` publishes the stack's
topics with the stack's protocol and QoS: muscle_layout once (transient-local); per
episode step_feedback for steps 0..S (the last one terminal or truncated), with the
matching target_pose, point_mass_pose and muscle_markers; an excitation and an
excitation_array answering each non-final step; an episode_summary at the end.
Every value is a deterministic function of (episode, step) (see expected_*), so a test can
check decoded fields without a log. --log FILE writes one JSON line per published message.
"""
from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time

MUSCLES = 4


def excitation_values(e: int, k: int, m: int = MUSCLES) -> list[float]:
    """Excitation sent for step k of episode e (exact in float32: multiples of 1/64)."""
    return [((e * 7 + k * 3 + i * 5) % 64) / 64.0 for i in range(m)]


def target_of(e: int) -> tuple[float, float, float]:
    return (0.25 * math.cos(e), 0.0, 0.25 * math.sin(e))


def point_of(e: int, k: int, steps: int) -> tuple[float, float, float]:
    tx, ty, tz = target_of(e)
    f = 1.0 - k / max(steps, 1) * 0.9  # moves 90 % of the way towards the target
    return (tx * (1 - f), ty, tz * (1 - f))


def distance_of(e: int, k: int, steps: int) -> float:
    p, t = point_of(e, k, steps), target_of(e)
    return math.dist(p, t)


def reward_of(e: int, k: int, steps: int) -> float:
    return 0.0 if k == 0 else -distance_of(e, k, steps)


def success_of(e: int) -> bool:
    return e % 2 == 0  # even episodes end terminal, odd ones truncated


def anchors(m: int = MUSCLES):
    return [(0.5 * math.cos(2 * math.pi * i / m), 0.0, 0.5 * math.sin(2 * math.pi * i / m))
            for i in range(m)]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog='bag_fake_stack', description=__doc__.split('\n')[0])
    parser.add_argument('--namespace', default='')
    parser.add_argument('--episodes', type=int, default=3)
    parser.add_argument('--steps', type=int, default=5, help='control steps per episode')
    parser.add_argument('--period', type=float, default=0.005, help='s between steps')
    parser.add_argument('--muscles', type=int, default=MUSCLES)
    parser.add_argument('--first-episode', type=int, default=0)
    parser.add_argument('--wait-subscribers', type=float, default=10.0,
                        help='wait up to this many s for a subscriber on every topic')
    parser.add_argument('--subscribers', type=int, default=1,
                        help='number of subscribers per topic to wait for')
    parser.add_argument('--status-file', default='',
                        help='write PAUSED / PUBLISHED lines (JSON counts) to this file too')
    parser.add_argument('--pause-at', default='',
                        help='E:K - after step K of episode E print PAUSED and wait '
                             'for a signal')
    parser.add_argument('--gap', type=float, default=0.3,
                        help='s between episodes (lets the recorder close finished bags)')
    parser.add_argument('--linger', type=float, default=0.5,
                        help='s to stay up after the last message (reliable delivery)')
    parser.add_argument('--log', default='', help='write a JSON line per published message')
    args = parser.parse_args(argv)

    import rclpy
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import Point, PoseStamped
    from rclpy.duration import Duration
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension
    from visualization_msgs.msg import Marker, MarkerArray

    from muscle_naf_msgs.msg import EpisodeSummary, MuscleExcitation, MuscleLayout, StepFeedback

    stop = {'flag': False}

    def on_signal(*_):
        stop['flag'] = True
    rclpy.init(signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    node = rclpy.create_node('fake_stack', namespace=args.namespace or None)
    stream = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    pubs = {
        'step_feedback': node.create_publisher(StepFeedback, 'step_feedback', stream),
        'excitation': node.create_publisher(MuscleExcitation, 'excitation', stream),
        'excitation_array': node.create_publisher(Float64MultiArray, 'excitation_array', stream),
        'episode_summary': node.create_publisher(EpisodeSummary, 'episode_summary', stream),
        'target_pose': node.create_publisher(PoseStamped, 'target_pose', stream),
        'point_mass_pose': node.create_publisher(PoseStamped, 'point_mass_pose', stream),
        'muscle_layout': node.create_publisher(MuscleLayout, 'muscle_layout', latched),
        'muscle_markers': node.create_publisher(MarkerArray, 'muscle_markers', stream),
    }
    counts = {name: 0 for name in pubs}
    log = open(args.log, 'w', encoding='utf-8') if args.log else None
    m, steps = args.muscles, args.steps

    def now_stamp():
        ns = time.time_ns()
        return Time(sec=ns // 10**9, nanosec=ns % 10**9), ns

    def publish(name, msg, ns, e=-1, k=-1):
        pubs[name].publish(msg)
        counts[name] += 1
        if log:
            log.write(json.dumps({'topic': name, 'episode': e, 'step': k, 'stamp': ns}) + '\n')

    def status(word):
        line = f'{word} {json.dumps(counts)}'
        print(line, flush=True)
        if log:
            log.flush()
        if args.status_file:
            with open(args.status_file, 'a', encoding='utf-8') as f:
                f.write(line + '\n')

    def pt(xyz):
        return Point(x=xyz[0], y=xyz[1], z=xyz[2])

    deadline = time.monotonic() + args.wait_subscribers
    while time.monotonic() < deadline and not stop['flag']:
        if all(p.get_subscription_count() >= args.subscribers for p in pubs.values()):
            break
        time.sleep(0.02)

    stamp, ns = now_stamp()
    layout = MuscleLayout(env_name=f'fake_{m}', dimension=2,
                          muscle_names=[f'm{i}' for i in range(m)],
                          anchors=[pt(a) for a in anchors(m)],
                          muscle_models=['linear_axial'] * m, max_force=[10.0] * m,
                          success_threshold=0.01, mass=1.0, control_period=0.1,
                          max_episode_steps=steps, domain_min=pt((-0.5, 0.0, -0.5)),
                          domain_max=pt((0.5, 0.0, 0.5)), observation_min=pt((-1.0, -1.0, -1.0)),
                          observation_max=pt((1.0, 1.0, 1.0)))
    layout.header.stamp, layout.header.frame_id = stamp, 'world'
    publish('muscle_layout', layout, ns)

    pause = tuple(int(x) for x in args.pause_at.split(':')) if args.pause_at else None
    total_steps = 0
    for e in range(args.first_episode, args.first_episode + args.episodes):
        total_reward = 0.0
        for k in range(steps + 1):
            if stop['flag']:
                break
            stamp, ns = now_stamp()
            fb = StepFeedback(episode=e, step=k, target=pt(target_of(e)),
                              point_mass=pt(point_of(e, k, steps)),
                              distance=distance_of(e, k, steps), reward=reward_of(e, k, steps),
                              terminal=(k == steps and success_of(e)),
                              truncated=(k == steps and not success_of(e)),
                              excitation=excitation_values(e, k - 1, m) if k else [],
                              muscle_force=[float(i + k) for i in range(m)])
            fb.header.stamp, fb.header.frame_id = stamp, 'world'
            total_reward += fb.reward
            publish('step_feedback', fb, ns, e, k)
            for name, xyz in (('target_pose', target_of(e)),
                              ('point_mass_pose', point_of(e, k, steps))):
                pose = PoseStamped()
                pose.header.stamp, pose.header.frame_id = stamp, 'world'
                pose.pose.position = pt(xyz)
                publish(name, pose, ns, e, k)
            markers = MarkerArray(markers=[Marker(id=i, ns='muscles', type=Marker.LINE_STRIP,
                                                  lifetime=Duration(seconds=0).to_msg())
                                           for i in range(m)])
            for mk in markers.markers:
                mk.header.stamp, mk.header.frame_id = stamp, 'world'
            publish('muscle_markers', markers, ns, e, k)
            if k < steps:
                ex = MuscleExcitation(episode=e, step=k, excitation=excitation_values(e, k, m))
                ex.header.stamp = stamp
                publish('excitation', ex, ns, e, k)
                arr = Float64MultiArray(data=excitation_values(e, k, m))
                arr.layout.dim = [MultiArrayDimension(label=f'{e}:{k}', size=m, stride=m)]
                publish('excitation_array', arr, ns, e, k)
                total_steps += 1
            if pause == (e, k):
                status('PAUSED')
                while not stop['flag']:
                    time.sleep(0.05)
            time.sleep(args.period)
        if stop['flag']:
            break
        stamp, ns = now_stamp()
        summary = EpisodeSummary(episode=e, mode='train', env_namespace=args.namespace,
                                 steps=steps, total_reward=total_reward,
                                 final_distance=distance_of(e, steps, steps),
                                 success=success_of(e), total_steps=total_steps)
        summary.header.stamp, summary.header.frame_id = stamp, 'world'
        publish('episode_summary', summary, ns, e, steps)
        print(f'EPISODE {e} done', flush=True)
        time.sleep(args.gap)
    for p in pubs.values():
        p.wait_for_all_acked(Duration(seconds=2.0))
    end = time.monotonic() + args.linger
    while time.monotonic() < end and not stop['flag']:
        time.sleep(0.05)
    status('PUBLISHED')
    if log:
        log.close()
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
