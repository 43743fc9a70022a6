"""episode_recorder against the real muscle_sim_node (lock-step), driven by a plain client in
this process that plays the agent's part (excitations, one EpisodeSummary per episode).

What the client receives after the start-up phase must be in the bags, message for
message, each in the bag of its episode; the sim starts the next episode right after the
last step, so this also checks the attribution of poses/markers at episode boundaries.
"""
import collections
import subprocess
import sys
import time

import numpy as np
import pytest

from ros_helpers import (ROOT, executable, ros_context, ros_env, start_python,  # noqa: F401
                         stop)
from test_recorder_common import bag_dirs, read_anyreader, read_mcap, recorder_args

EPISODES, STEPS = 3, 5



def stamp_key(header):
    return (header.stamp.sec, header.stamp.nanosec)


def test_recording_the_real_simulator(tmp_path):
    from sim_client import SimClient
    from muscle_naf.ros_common import STREAM_QOS, VIEW_QOS
    from geometry_msgs.msg import PoseStamped
    from visualization_msgs.msg import MarkerArray
    from muscle_naf_msgs.msg import EpisodeSummary, StepFeedback

    out = tmp_path / 'bags'
    rec = start_python(recorder_args(out, 'sim'))
    client = SimClient('', name='recorder_test_client')
    got = collections.defaultdict(list)  # topic -> [(receive ns, key)]

    def keep(topic, keyf):
        return lambda m: got[topic].append((time.time_ns(), keyf(m)))
    node = client.node
    node.create_subscription(PoseStamped, 'target_pose',
                             keep('target_pose', lambda m: stamp_key(m.header)), VIEW_QOS)
    node.create_subscription(PoseStamped, 'point_mass_pose',
                             keep('point_mass_pose', lambda m: stamp_key(m.header)), VIEW_QOS)
    node.create_subscription(MarkerArray, 'muscle_markers',
                             keep('muscle_markers',
                                  lambda m: stamp_key(m.markers[0].header)), VIEW_QOS)
    fb_times = []
    node.create_subscription(StepFeedback, 'step_feedback',
                             lambda m: fb_times.append(
                                 (time.time_ns(), (m.episode, m.step, *stamp_key(m.header)))),
                             STREAM_QOS)
    pub_summary = node.create_publisher(EpisodeSummary, 'episode_summary', STREAM_QOS)
    sim = None
    try:
        client.spin_until(lambda: 'episode_recorder' in node.get_node_names(), 30,
                          'the recorder node')
        sim = subprocess.Popen(
            [executable('muscle_sim_node'), '--ros-args', '--params-file',
             str(ROOT / 'config' / 'point2d_6.yaml'), '-p', f'max_episode_steps:={STEPS}',
             '-p', 'visualization_period:=0.0', '-p', 'seed:=3', '-p', 'feedback_timeout:=1.0'],
            env=ros_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        layout = client.wait_ready(timeout=60)
        m = len(layout.muscle_names)
        client.spin_until(lambda: client.pub.get_subscription_count() >= 2, 30,
                          'sim and recorder subscribed to excitation')
        # start-up: wait until the recorder got a step_feedback from the sim (it opens its
        # first bag then: its readers are matched; the sim republishes its current feedback
        # to a controller that matches, or after feedback_timeout), then a quiet moment;
        # from t_b on, every message is caused by our excitations.
        client.spin_until(lambda: client.feedback and (out / 'sim_ep000000').exists(), 30,
                          'step 0 at the client and the recorder')
        client.spin_for(0.5)
        t_b = time.time_ns()
        sent = []
        for _ in range(EPISODES):
            episode = client.feedback[-1].episode
            assert client.feedback[-1].step == 0
            rewards = []
            for step in range(STEPS):
                n = len(client.feedback)
                excitation = np.full(m, 0.05 * (step + 1))
                client.send(episode, step, excitation)
                sent.append((episode, step))
                fb = client.next_feedback(n)
                if fb.episode != episode:  # the terminal feedback came with the next step 0
                    fb = [f for f in client.feedback[n:] if f.episode == episode][-1]
                rewards.append(fb.reward)
                if fb.terminal or fb.truncated:
                    break
            summary = EpisodeSummary(episode=episode, mode='train', steps=fb.step,
                                     total_reward=float(sum(rewards)),
                                     final_distance=fb.distance, success=fb.terminal)
            pub_summary.publish(summary)
            client.spin_until(lambda: client.feedback[-1].episode == episode + 1, 10,
                              'next episode')
        client.spin_for(0.5)
        # compared up to the stop signal: while it drains, the recorder may also take a
        # message the client no longer counts (the sim republishes its last feedback after
        # feedback_timeout without an excitation)
        t_s = time.time_ns()
        rec_out = stop(rec)
        assert rec.returncode == 0, rec_out
    except AssertionError as exc:
        sim_out = stop(sim) if sim is not None else ''
        raise AssertionError(f'{exc}\n--- muscle_sim_node output:\n{sim_out[-3000:]}') from None
    finally:
        if rec.poll() is None:
            stop(rec)
        if sim is not None and sim.poll() is None:
            stop(sim)
        client.destroy()

    bags = bag_dirs(out)
    assert [b.name for b in bags] == [f'sim_ep{e:06d}' for e in range(EPISODES + 1)]
    recorded = collections.defaultdict(list)
    for e, bag in enumerate(bags):
        messages = read_anyreader(bag)
        assert len(messages) == len(read_mcap(bag))
        fb_stamps = set()
        view_stamps = []
        for topic, _type, t, msg in messages:
            rel = topic.rsplit('/', 1)[-1]
            if rel == 'step_feedback':
                assert msg.episode == e
                fb_stamps.add(stamp_key(msg.header))
                key = (msg.episode, msg.step, *stamp_key(msg.header))
            elif rel in ('target_pose', 'point_mass_pose'):
                key = stamp_key(msg.header)
                view_stamps.append(key)
            elif rel == 'muscle_markers':
                key = stamp_key(msg.markers[0].header)
                view_stamps.append(key)
            elif rel in ('excitation', 'episode_summary'):
                assert msg.episode == e
                key = (msg.episode, msg.step) if rel == 'excitation' else msg.episode
            else:
                assert rel == 'muscle_layout'
                continue
            recorded[rel].append((t, key))
        # poses and markers are in the bag of the feedback they go with
        assert set(view_stamps) <= fb_stamps, bag.name
    after = {rel: collections.Counter(k for t, k in items if t_b < t < t_s)
             for rel, items in recorded.items()}
    want = {rel: collections.Counter(k for t, k in items if t_b < t < t_s)
            for rel, items in got.items()}
    want['step_feedback'] = collections.Counter(k for t, k in fb_times if t_b < t < t_s)
    print('\nreceived by the client after start-up / recorded:',
          {rel: (sum(want[rel].values()), sum(after[rel].values())) for rel in want})
    for rel in ('step_feedback', 'target_pose', 'point_mass_pose', 'muscle_markers'):
        assert after[rel] == want[rel], rel
        assert sum(want[rel].values()) >= EPISODES * STEPS
    assert [k for _, k in sorted(recorded['excitation'])] == sent
    assert sorted(after['episode_summary']) == list(range(EPISODES))

    res = subprocess.run([sys.executable, '-m', 'muscle_naf.bag_report', str(out),
                          '--out', str(tmp_path / 'report')], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    rows = [r.split() for r in res.stdout.splitlines()]
    rows = [r for r in rows if len(r) in (5, 6) and r[0].isdigit() and r[1].isdigit()]
    assert [int(r[0]) for r in rows] == list(range(EPISODES + 1))
    assert rows[-1][-1] == '*'  # episode 3 had only its step 0 when the recorder stopped
