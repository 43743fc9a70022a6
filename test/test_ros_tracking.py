"""Trajectory tracking over real DDS: the tracking simulator node, training a tracker through the
nodes, and the agent node's TrackTrajectory action (separate processes, this test process's
own ROS_DOMAIN_ID)."""
import csv
import json
import math
import subprocess
import time

import numpy as np
import pytest
import rclpy
from action_msgs.msg import GoalStatus
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Point, PointStamped, PoseStamped
from nav_msgs.msg import Path
from rclpy.action import ActionClient

from muscle_naf import stack
from muscle_naf.ros_common import VIEW_QOS
from muscle_naf_msgs.action import TrackTrajectory
from muscle_naf_msgs.srv import ResetEpisode
from ros_helpers import executable, ros_context, ros_env, stop  # noqa: F401 (fixture)
from sim_client import SimClient

ENV = 'point2d_6_track'
PERIOD = 0.01


def start(name, *ros_args, namespace=''):
    argv = [executable(name), '--ros-args', *ros_args]
    if namespace:
        argv += ['-r', f'__ns:=/{namespace}']
    return subprocess.Popen(argv, env=ros_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


@pytest.fixture
def procs():
    started = []
    yield lambda p: started.append(p) or p
    for p in reversed(started):
        out = stop(p)
        assert p.returncode == 0, f'{p.args[0]} exited with {p.returncode}:\n{out[-3000:]}'


def xyz(p):
    return np.array([p.x, p.y, p.z])


def call_reset(c: SimClient, **fields):
    req = ResetEpisode.Request(**fields)
    c.spin_until(c.reset_client.service_is_ready, 10, 'reset_episode')
    future = c.reset_client.call_async(req)
    c.spin_until(future.done, 10, 'reset_episode response')
    return future.result()


def in_process_task():
    from muscle_sim_node.layout import load_layout
    from muscle_sim_node.tracking import TrackingTask
    return TrackingTask(load_layout('point2d_6'))


def circle(task, spec='circle:radius=0.01,lap=0.5'):
    from muscle_sim_node.trajectories import parse_spec
    return parse_spec(spec, domain=task.domain).resample(task.period)


def test_tracking_sim_feedback_and_given_trajectories(procs):
    procs(start('muscle_sim_node', '-p', f'env:={ENV}', '-p', 'seed:=4',
                '-p', 'feedback_timeout:=30.0'))
    procs(start('muscle_sim_node', '-p', 'env:=point2d_6', namespace='reach'))
    c, reach = SimClient(name='track_client'), SimClient('reach', name='reach_client')
    try:
        lay = c.wait_ready()
        assert lay.tracking and lay.env_name == 'point2d_6'
        assert lay.control_period == pytest.approx(PERIOD)
        # a random trajectory from the node's rng: the reference at step 0, empty afterwards
        first = c.spin_until(lambda: next((f for f in c.feedback if f.step == 0), None), 10, 'step 0')
        assert len(first.reference) > 100 and np.array_equal(xyz(first.reference[0]), xyz(first.target))
        assert len(first.activation) == 6 and len(first.excitation) == 6
        # a given trajectory is followed, as the in-process TrackingTask follows it, to the bit
        task = in_process_task()
        traj = circle(task)
        response = call_reset(c, trajectory=[Point(x=p[0], y=p[1], z=p[2]) for p in traj.positions])
        assert response.success, response.message
        e = response.feedback.episode
        ref = np.array([xyz(p) for p in response.feedback.reference])
        local = task.reset(traj)
        assert np.array_equal(ref, task.targets) and len(ref) == len(traj)
        assert np.allclose(response.feedback.activation, local.activation, atol=1e-7)
        u = np.array([0.2, 0.1, 0.3, 0.05, 0.4, 0.25], np.float32).astype(np.float64)
        for k in range(task.num_steps):
            c.send(e, k, u)
            fb = c.wait_step(e, k + 1)
            local = task.step(u)
            assert np.array_equal(xyz(fb.point_mass), local.point_mass)
            assert np.array_equal(xyz(fb.velocity), local.velocity)
            assert np.array_equal(xyz(fb.target), ref[k + 1])
            assert np.allclose(fb.activation, local.activation, atol=1e-7)
            assert fb.reward == pytest.approx(-fb.distance / 1e-3, rel=1e-5)
            assert not fb.reference and not fb.terminal and fb.truncated == (k + 1 == task.num_steps)
        assert np.allclose(fb.activation, fb.excitation, atol=0.2)   # activation lags behind
        # the next episode starts by itself, on a random trajectory
        nxt = c.wait_step(e + 1, 0)
        assert len(nxt.reference) > 100
        # bad trajectories are refused, with a reason; nothing starts
        for points, reason in (
                ([[0, 0, 0], [math.nan, 0, 0]], 'non-finite'),
                ([[0, 0, 0]], 'at least 2'),
                ([[0, 0, 0], [0.5, 0, 0]], 'outside the motion domain'),
                ([[0, 0, 0], [0, 0.01, 0]], 'plane y = 0')):
            bad = call_reset(c, trajectory=[Point(x=float(p[0]), y=float(p[1]), z=float(p[2]))
                                            for p in points])
            assert not bad.success and reason in bad.message, bad.message
        assert not call_reset(c, use_target=True).success
        reach.wait_ready()
        bad = call_reset(reach, trajectory=[Point(), Point(x=0.001)])
        assert not bad.success and 'reaching' in bad.message
        c.spin_until(lambda: c.diagnostics.get('rejected_reset_trajectory') == '4', 5, 'diagnostics')
        assert c.feedback[-1].episode == e + 1
    finally:
        c.destroy()
        reach.destroy()


def test_node_observation_and_hindsight_equal_the_envs():
    """What the agent node observes from StepFeedback messages (as the simulator node fills
    them: float32 activations) and its hindsight relabelling are the env's, to the bit."""
    from muscle_naf.tracking_server import TrackingStream
    from muscle_naf_msgs.msg import MuscleLayout, StepFeedback
    from naf_agent_node.config import TRACK_CONFIG_PATH, load_agent_config
    from naf_agent_node.envutil import make_agent_env
    from geometry_msgs.msg import Vector3
    cfg = load_agent_config(str(TRACK_CONFIG_PATH))
    env = make_agent_env(ENV, cfg)
    u = env.unwrapped
    lay = u.layout
    stream = TrackingStream(MuscleLayout(dimension=lay.dimension, muscle_names=list(lay.muscle_names),
                                         anchors=[Point(x=a[0], y=a[1], z=a[2]) for a in lay.anchors],
                                         control_period=lay.control_period, tracking=True), cfg)

    def feedback(step, info, reference=()):
        v = info['velocity']
        return StepFeedback(episode=0, step=step, target=Point(**dict(zip('xyz', info['target']))),
                            point_mass=Point(**dict(zip('xyz', info['point_mass']))),
                            velocity=Vector3(x=v[0], y=v[1], z=v[2]),
                            activation=np.asarray(info['activations'], np.float32).tolist(),
                            reference=[Point(x=r[0], y=r[1], z=r[2]) for r in reference])
    obs, info = env.reset(seed=3)
    rng = np.random.default_rng(0)
    states, infos = [], [info]
    got = stream.observe(feedback(0, info, u.task.targets))
    assert np.array_equal(got, obs)
    states.append(stream.state)
    for k in range(1, 60):
        obs, _, _, _, info = env.step(rng.uniform(0, 1, 6))
        infos.append(info)
        assert np.array_equal(stream.observe(feedback(k, info)), obs), k
        states.append(stream.state)
    ours, theirs = stream.relabel_path(states), u.relabel_path(infos)
    assert len(ours) == 59 and all(np.array_equal(a, b) for a, b in zip(ours, theirs))
    assert stream.errors == pytest.approx([i['distance'] for i in infos[1:]], rel=1e-12)
    env.close()


def test_realtime_target_command_steers_the_target(procs):
    procs(start('muscle_sim_node', '-p', f'env:={ENV}', '-p', 'mode:=realtime', '-p', 'seed:=1'))
    c = SimClient(name='rt_client')
    pub = c.node.create_publisher(PointStamped, 'target_command', VIEW_QOS)
    try:
        c.wait_ready()
        c.spin_until(lambda: pub.get_subscription_count() > 0 and len(c.feedback) > 3, 10, 'ticks')

        def command(x, z, frame='world'):
            msg = PointStamped()
            msg.header.frame_id = frame
            msg.point = Point(x=x, y=0.0, z=z)
            pub.publish(msg)
        command(0.004, -0.003)
        c.spin_until(lambda: np.allclose(xyz(c.feedback[-1].target), [0.004, 0, -0.003]), 5,
                     'the commanded target')
        command(-0.002, 0.005)
        c.spin_until(lambda: np.allclose(xyz(c.feedback[-1].target), [-0.002, 0, 0.005]), 5,
                     'the next commanded target')
        command(0.01, 0.0, frame='map')
        command(math.nan, 0.0)
        c.spin_until(lambda: c.diagnostics.get('rejected_target_command_frame') == '1' and
                     c.diagnostics.get('rejected_target_command_non_finite') == '1', 5, 'diagnostics')
        assert np.allclose(xyz(c.feedback[-1].target), [-0.002, 0, 0.005])
        assert not c.feedback[-1].truncated     # the episode lasts while commands come
    finally:
        c.destroy()


@pytest.fixture(scope='module')
def trained(tmp_path_factory):
    """A tracker trained through the nodes, started as the bringup starts them
    (stack.node_specs with nothing but the env): the agent gets config/agent_track.yaml."""
    run = tmp_path_factory.mktemp('track_train')
    opts = stack.StackOptions(env=ENV, steps=600, eval_episodes=1, record=False, run_dir=str(run))
    specs = stack.node_specs(opts, run)
    agent_spec = specs[-1]
    assert agent_spec.parameters['config'].endswith('agent_track.yaml')
    c = SimClient(name='train_watch')
    ps = [subprocess.Popen([executable(s.executable), *s.ros_args()], env=ros_env(),
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
          for s in specs]
    try:
        deadline = time.monotonic() + 90
        while ps[-1].poll() is None and time.monotonic() < deadline:
            c.spin_for(0.2)
        out = stop(ps[-1])
        c.spin_for(0.5)
        summaries = list(c.summaries)
    finally:
        for p in ps[:-1]:
            stop(p)
        c.destroy()
    assert ps[-1].returncode == 0, out[-4000:]
    return run, out, summaries


def test_training_a_tracker_through_the_nodes(trained):
    run, out, summaries = trained
    # the node's own episode log (the topic's first summaries may go out before this
    # watcher's subscription is matched); every summary the watcher got is one of its rows
    with open(run / 'episodes_train.csv') as f:
        rows = list(csv.DictReader(f))
    train = [r for r in rows if r['mode'] == 'train']
    evaluated = [r for r in rows if r['mode'] == 'evaluate']
    assert len(train) >= 2 and len(evaluated) == 1, rows
    assert all(int(r['length']) > 100 and r['success'] == '0' for r in rows), rows
    assert int(train[-1]['total_steps']) >= 600
    assert all(float(r['return']) < 0 for r in rows)
    logged = {(r['mode'], int(r['episode']), int(r['length'])) for r in rows}
    assert summaries and all((s.mode, s.episode, s.steps) in logged for s in summaries)
    stats = json.loads((run / 'evaluation.json').read_text())
    assert stats['metric'] == 'tracking' and stats['n'] == 1
    assert stats['steps'] == int(evaluated[0]['length']) and stats['rmse'] > 0
    assert 'metric=tracking' in out and (run / 'checkpoint_final.pt').is_file()
    assert (run / 'learning_curve.png').is_file() and (run / 'error_histogram.png').is_file()
    assert not (run / 'trajectories.png').exists()       # no point targets to draw
    training = json.loads((run / 'training.json').read_text())
    assert training['faults']['episodes_discarded'] == 0


def test_bringup_trains_a_tracker_with_nothing_but_the_env(tmp_path):
    """`muscle_naf_bringup train --env point2d_6_track` takes config/agent_track.yaml and
    reports the tracking evaluation (its own ROS_DOMAIN_ID)."""
    res = subprocess.run([executable('muscle_naf_bringup'), 'train', '--env', ENV, '--steps', '400',
                          '--eval-episodes', '1', '--no-record', '--run-dir', str(tmp_path),
                          '--quiet'], env=ros_env(), capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert 'evaluation over 1 tracking episodes' in res.stdout, res.stdout[-2000:]
    log = (tmp_path / 'logs' / 'agent.log').read_text()
    assert "pinned 'point2d_6'" in log and 'tracking)' in log
    assert json.loads((tmp_path / 'evaluation.json').read_text())['metric'] == 'tracking'


class ActionUser:
    def __init__(self):
        self.node = rclpy.create_node('track_goal_client')
        self.client = ActionClient(self.node, TrackTrajectory, 'track_trajectory')
        self.feedback = []

    def spin_until(self, predicate, timeout, what):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            rclpy.spin_once(self.node, timeout_sec=0.02)
            if predicate():
                return
        raise AssertionError(f'timed out after {timeout} s waiting for {what}')

    def wait_ready(self, timeout=60):
        """Until the agent node's diagnostics say a goal would be taken now."""
        seen = {}

        def on_diag(msg):
            for st in msg.status:
                if st.hardware_id == 'naf_agent_node':
                    seen.update({kv.key: kv.value for kv in st.values})
        sub = self.node.create_subscription(DiagnosticArray, 'diagnostics', on_diag, 10)
        try:
            self.spin_until(lambda: seen.get('track_trajectory_ready') == 'True', timeout,
                            'the agent node ready to serve')
        finally:
            self.node.destroy_subscription(sub)

    def send(self, positions, control_period=0.0, frame='world', stamps=None):
        path = Path()
        path.header.frame_id = frame
        for i, p in enumerate(positions):
            pose = PoseStamped()
            pose.header.frame_id = frame
            if stamps is not None:
                ns = int(round(stamps[i] * 1e9))
                pose.header.stamp.sec, pose.header.stamp.nanosec = ns // 10**9, ns % 10**9
            pose.pose.position = Point(x=float(p[0]), y=float(p[1]), z=float(p[2]))
            pose.pose.orientation.w = 1.0
            path.poses.append(pose)
        self.spin_until(lambda: self.client.server_is_ready(), 30, 'the action server')
        future = self.client.send_goal_async(
            TrackTrajectory.Goal(path=path, control_period=control_period),
            feedback_callback=lambda m: self.feedback.append(m.feedback))
        self.spin_until(future.done, 10, 'goal response')
        return future.result()

    def result(self, handle, timeout=60):
        future = handle.get_result_async()
        self.spin_until(future.done, timeout, 'goal result')
        return future.result()


@pytest.fixture(scope='module')
def server(trained):
    run = trained[0]
    sim = start('muscle_sim_node', '-p', f'env:={ENV}', '-p', 'seed:=7')
    agent = start('naf_agent_node', '-p', 'mode:=evaluate', '-p', f'checkpoint:={run}/checkpoint_final.pt',
                  '-p', 'eval_episodes:=0', '-p', 'serve:=true', '-p', f'run_dir:={run}/serve')
    user = ActionUser()
    user.wait_ready()
    yield run, user
    user.node.destroy_node()
    outs = [stop(agent), stop(sim)]
    assert agent.returncode == 0 and sim.returncode == 0, '\n'.join(o[-3000:] for o in outs)


def test_goal_rmse_equals_the_in_process_run_of_the_same_checkpoint(server):
    from muscle_sim_node.cmc import run_tracking
    from naf_agent_node.agent import NAFAgent
    from naf_agent_node.envutil import make_agent_env
    from naf_agent_node.track import AgentTracker
    run, user = server
    agent = NAFAgent.load(str(run / 'checkpoint_final.pt'))
    env = make_agent_env(ENV, agent.config)
    task = env.unwrapped.task
    traj = circle(task)
    local = run_tracking(task, AgentTracker(agent, env), traj)
    env.close()
    handle = user.send(traj.positions)
    assert handle.accepted
    res = user.result(handle)
    assert res.status == GoalStatus.STATUS_SUCCEEDED, res.result.message
    r = res.result
    k = len(traj) - 1
    assert r.success and r.steps == k and list(r.muscle_names) == list(task.layout.muscle_names)
    # the same observation, policy and physics: the same numbers, to the bit
    assert r.rmse == local.rmse and r.max_error == local.max_error
    ex = np.array(r.excitations).reshape(k, 6)
    assert np.allclose(ex, local.excitation[1:], atol=1e-7)
    # feedback and result travel apart: the last feedback may be taken after the result
    user.spin_until(lambda: len(user.feedback) >= k, 5, 'the last feedback')
    assert [f.index for f in user.feedback] == list(range(1, k + 1))
    assert all(f.steps == k for f in user.feedback)
    err = np.linalg.norm(local.achieved[1:] - local.target[1:], axis=1)
    assert np.allclose([f.error for f in user.feedback], err, rtol=1e-9, atol=1e-15)
    # stamped 1 ms samples of the same curve: resampled to the same 10 ms grid
    from muscle_sim_node.trajectories import parse_spec
    fine = parse_spec('circle:radius=0.01,lap=0.5', domain=task.domain)     # 1 ms samples
    res2 = user.result(user.send(fine.positions, control_period=PERIOD, stamps=fine.t + 3.0))
    assert res2.status == GoalStatus.STATUS_SUCCEEDED
    assert res2.result.rmse == pytest.approx(local.rmse, rel=1e-6)


def test_bad_goals_are_rejected(server):
    run, user = server
    good = circle(in_process_task()).positions
    nan = good.copy()
    nan[3, 0] = math.nan
    assert not user.send([]).accepted
    assert not user.send(nan).accepted
    assert not user.send(good, frame='map').accepted
    assert not user.send(good, control_period=0.02).accepted
    assert not user.send(good + [0.5, 0, 0]).accepted            # outside the domain
    # inside the domain's bounding box, outside the motion domain: the simulator refuses it
    task = in_process_task()
    lo, hi = (np.array(b, dtype=float) for b in task.domain.bounds)
    corner = np.array([hi[0], 0.0, hi[2]])
    assert not task.domain.contains(corner[None])[0]
    handle = user.send([task.domain.rest, corner])
    assert handle.accepted
    res = user.result(handle)
    assert res.status == GoalStatus.STATUS_ABORTED and not res.result.success
    assert 'the simulator refused the trajectory' in res.result.message, res.result.message
    assert 'outside the motion domain' in res.result.message
    handle = user.send(good, control_period=PERIOD)             # the simulator's own: fine
    assert handle.accepted
    assert user.result(handle).status == GoalStatus.STATUS_SUCCEEDED


def test_cancel_stops_the_goal_and_a_goal_is_refused_while_one_runs(server):
    run, user = server
    watch = SimClient(name='cancel_watch')
    try:
        task = in_process_task()
        long = circle(task, 'circle:radius=0.01,lap=1.0,laps=20')   # 20 s: 2000 steps
        user.feedback.clear()
        handle = user.send(long.positions)
        assert handle.accepted
        user.spin_until(lambda: len(user.feedback) >= 5, 20, 'feedback')
        assert not user.send(circle(task).positions).accepted   # one goal at a time
        cancel = handle.cancel_goal_async()
        user.spin_until(cancel.done, 10, 'cancel response')
        res = user.result(handle)
        assert res.status == GoalStatus.STATUS_CANCELED
        assert not res.result.success and res.result.message == 'canceled'
        assert 5 <= res.result.steps < len(long) - 1
        assert len(res.result.excitations) == 6 * res.result.steps
        # the simulator started a fresh (random) episode
        watch.spin_until(lambda: any(f.step == 0 and len(f.reference) and
                                     len(f.reference) != len(long) for f in watch.feedback),
                         10, 'a fresh episode')
        # and the server takes the next goal
        res = user.result(user.send(circle(task).positions))
        assert res.status == GoalStatus.STATUS_SUCCEEDED
    finally:
        watch.destroy()
