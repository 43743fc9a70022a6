"""muscle_sim_node's standard simulation interfaces (muscle_naf/sim_standard.py) over real
DDS: the node in its own process, real service and action clients here; the `ros2` CLI too
where it is on PATH. Skipped where simulation_interfaces is not importable."""
import os
import re
import shutil
import subprocess

import numpy as np
import pytest
from action_msgs.msg import GoalStatus

from ros_helpers import ROOT, executable, ros_context, ros_env, stop  # noqa: F401 (fixture)
from sim_client import SimClient

si_msg = pytest.importorskip('simulation_interfaces.msg')
from simulation_interfaces.action import SimulateSteps  # noqa: E402
from simulation_interfaces.srv import (GetSimulationState, GetSimulatorFeatures,  # noqa: E402
                                       ResetSimulation, SetSimulationState, StepSimulation)

R, S, F = si_msg.Result, si_msg.SimulationState, si_msg.SimulatorFeatures
SET = SetSimulationState.Response
PARAMS = str(ROOT / 'config' / 'point2d_6.yaml')


def start_sim(*params, env=None, namespace=''):
    argv = [executable('muscle_sim_node'), '--ros-args', '--params-file', PARAMS]
    if namespace:
        argv += ['-r', f'__ns:=/{namespace}']
    for p in params:
        argv += ['-p', p]
    return subprocess.Popen(argv, env=env or ros_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


class Standard(SimClient):
    """SimClient plus clients of the standard services and the action."""

    def __init__(self):
        super().__init__(name='test_standard_client')
        from rclpy.action import ActionClient
        self.clients = {name: self.node.create_client(kind, name) for name, kind in (
            ('get_simulator_features', GetSimulatorFeatures),
            ('get_simulation_state', GetSimulationState),
            ('set_simulation_state', SetSimulationState), ('step_simulation', StepSimulation),
            ('reset_simulation', ResetSimulation))}
        self.action = ActionClient(self.node, SimulateSteps, 'simulate_steps')
        self.action_feedback = []

    def call(self, name, timeout=20.0, **fields):
        client = self.clients[name]
        self.spin_until(client.service_is_ready, timeout, name)
        future = client.call_async(client.srv_type.Request(**fields))
        self.spin_until(future.done, timeout, f'{name} response')
        return future.result()

    def set_state(self, state):
        return self.call('set_simulation_state', state=S(state=state)).result.result

    def state(self):
        return self.call('get_simulation_state').state.state

    def step(self, steps):
        return self.call('step_simulation', steps=steps).result

    def send_goal(self, steps, timeout=20.0):
        self.spin_until(lambda: self.action.server_is_ready(), timeout, 'simulate_steps')
        future = self.action.send_goal_async(
            SimulateSteps.Goal(steps=steps),
            feedback_callback=lambda m: self.action_feedback.append(m.feedback))
        self.spin_until(future.done, timeout, 'goal response')
        assert future.result().accepted
        return future.result()

    def goal_result(self, handle, timeout=30.0):
        """(the goal's final status, its Result message)"""
        future = handle.get_result_async()
        self.spin_until(future.done, timeout, 'goal result')
        return future.result().status, future.result().result.result

    def steps_after(self, n):
        """Feedback of steps (step > 0) among self.feedback[n:], duplicates dropped."""
        seen, out = set(), []
        for f in self.feedback[n:]:
            if f.step > 0 and (f.episode, f.step) not in seen:
                seen.add((f.episode, f.step))
                out.append(f)
        return out

    def destroy(self):
        self.action.destroy()
        super().destroy()


@pytest.fixture
def sim():
    procs = []

    def start(*params, env=None):
        procs.append(start_sim(*params, env=env))
        return procs[-1]
    yield start
    for proc in procs:
        out = stop(proc)
        assert proc.returncode == 0, f'sim node exited with {proc.returncode}:\n{out}'


@pytest.fixture
def client():
    c = Standard()
    yield c
    c.destroy()


def first_step(c):
    c.wait_ready()
    c.spin_until(lambda: c.feedback, 10, 'step 0')
    return c.feedback[-1]


def test_features_pause_and_single_steps_with_the_held_excitation(sim, client):
    sim('seed:=1', 'feedback_timeout:=30.0')
    c = client
    e = first_step(c).episode
    features = c.call('get_simulator_features').features
    assert sorted(features.features) == sorted([
        F.SIMULATION_RESET, F.SIMULATION_RESET_STATE, F.SIMULATION_STATE_GETTING,
        F.SIMULATION_STATE_SETTING, F.SIMULATION_STATE_PAUSE, F.STEP_SIMULATION_SINGLE,
        F.STEP_SIMULATION_MULTIPLE, F.STEP_SIMULATION_ACTION])
    assert list(features.spawn_formats) == []
    assert c.state() == S.STATE_PLAYING
    c.send(e, 0, [0.1] * 6)
    c.wait_step(e, 1)                                              # playing: lock-step as ever
    assert c.step(1).result == R.RESULT_INCORRECT_STATE           # stepping needs paused
    assert c.set_state(S.STATE_PAUSED) == R.RESULT_OK
    assert c.set_state(S.STATE_PAUSED) == SET.ALREADY_IN_TARGET_STATE
    assert c.state() == S.STATE_PAUSED
    held = [0.2, 0.4, 0.0, 0.6, 0.0, 1.0]
    n = len(c.feedback)
    c.send(e, 1, held)                                             # held, not applied
    c.send(e, 5, [0.9] * 6)                                        # stale: not held either
    c.spin_for(0.7)
    assert c.steps_after(n) == []
    assert c.step(1).result == R.RESULT_OK
    assert [f.step for f in c.steps_after(n)] == [2]
    assert c.step(5).result == R.RESULT_OK
    c.spin_for(0.3)
    steps = c.steps_after(n)
    assert [(f.episode, f.step) for f in steps] == [(e, k) for k in range(2, 8)]
    assert all(np.allclose(f.excitation, held) for f in steps)
    c.spin_until(lambda: c.diagnostics.get('simulation_state') == 'paused', 5, 'diagnostics')
    # the command for the current step, sent while paused, takes it as soon as we play
    c.send(e, 7, [0.3] * 6)
    c.spin_for(0.3)
    assert c.set_state(S.STATE_PLAYING) == R.RESULT_OK
    fb = c.wait_step(e, 8)
    assert np.allclose(fb.excitation, [0.3] * 6)
    c.send(e, 8, [0.0] * 6)                                        # and the protocol goes on
    c.wait_step(e, 9)


def test_simulate_steps_gives_feedback_per_step_and_can_be_canceled(sim, client):
    sim('seed:=2', 'feedback_timeout:=30.0', 'max_episode_steps:=100000')
    c = client
    e = first_step(c).episode
    status, result = c.goal_result(c.send_goal(3))                 # playing: refused
    assert status == GoalStatus.STATUS_ABORTED and result.result == R.RESULT_INCORRECT_STATE
    assert c.set_state(S.STATE_PAUSED) == R.RESULT_OK
    c.send(e, 0, [0.5] * 6)
    c.spin_for(0.3)
    n = len(c.feedback)
    status, result = c.goal_result(c.send_goal(3))
    assert status == GoalStatus.STATUS_SUCCEEDED and result.result == R.RESULT_OK
    c.spin_until(lambda: len(c.action_feedback) >= 3, 5, 'action feedback')
    assert [(f.completed_steps, f.remaining_steps) for f in c.action_feedback] == \
        [(1, 2), (2, 1), (3, 0)]
    c.spin_for(0.3)
    steps = c.steps_after(n)
    assert [f.step for f in steps] == [1, 2, 3]
    assert all(np.allclose(f.excitation, [0.5] * 6) for f in steps)
    # a long goal, canceled once it runs: it stops, paused, after exactly the steps it reports
    c.action_feedback.clear()
    n = len(c.feedback)
    handle = c.send_goal(10**7)
    c.spin_until(lambda: len(c.action_feedback) >= 5, 10, 'the long goal running')
    assert c.step(1).result == R.RESULT_INCORRECT_STATE            # one stepper at a time
    cancel = handle.cancel_goal_async()
    c.spin_until(cancel.done, 10, 'cancel response')
    status, result = c.goal_result(handle)
    assert status == GoalStatus.STATUS_CANCELED and result.result == R.RESULT_OK
    done = int(re.search(r'canceled after (\d+) of', result.error_message).group(1))
    assert 5 <= done < 10**7
    c.spin_for(0.5)
    assert len(c.steps_after(n)) == done
    assert c.state() == S.STATE_PAUSED


def test_reset_stop_and_republishing_while_paused(sim, client):
    sim('seed:=3', 'feedback_timeout:=0.3')
    c = client
    start = first_step(c)
    rest = [start.point_mass.x, start.point_mass.y, start.point_mass.z]
    e = start.episode
    for k in range(3):                                             # move the point mass
        c.send(e, k, [1.0, 0, 0, 0, 0, 0])
        c.wait_step(e, k + 1)
    assert c.set_state(S.STATE_PAUSED) == R.RESULT_OK
    # paused: the feedback keeps coming (the controller sees a live simulator), counted apart
    n = len(c.feedback)
    c.spin_for(1.2)
    assert len(c.feedback) > n and all((f.episode, f.step) == (e, 3) for f in c.feedback[n:])
    c.spin_until(lambda: int(c.diagnostics.get('republished_paused', 0)) >= 2, 5, 'diagnostics')
    before = int(c.diagnostics['republished'])
    for scope in (ResetSimulation.Request.SCOPE_DEFAULT, ResetSimulation.Request.SCOPE_TIME,
                  ResetSimulation.Request.SCOPE_SPAWNED, ResetSimulation.Request.SCOPE_ALL, 3):
        assert c.call('reset_simulation', scope=scope).result.result == R.RESULT_FEATURE_UNSUPPORTED
    assert c.call('reset_simulation', scope=ResetSimulation.Request.SCOPE_STATE).result.result \
        == R.RESULT_OK
    new = c.spin_until(lambda: next((f for f in c.feedback if f.episode > e), None), 5, 'reset')
    assert (new.episode, new.step) == (e + 1, 0)                   # only the supported scope
    assert np.allclose([new.point_mass.x, new.point_mass.y, new.point_mass.z], rest)
    assert c.state() == S.STATE_PAUSED
    assert int(c.diagnostics['republished']) == before
    # stopped: paused after a reset; it can be played, not paused
    assert c.set_state(S.STATE_STOPPED) == R.RESULT_OK
    stopped = c.spin_until(lambda: next((f for f in c.feedback if f.episode == e + 2), None), 5,
                           'the stop reset')
    assert stopped.step == 0
    assert c.state() == S.STATE_STOPPED
    assert c.set_state(S.STATE_STOPPED) == SET.ALREADY_IN_TARGET_STATE
    assert c.set_state(S.STATE_PAUSED) == SET.INCORRECT_TRANSITION
    assert c.step(1).result == R.RESULT_INCORRECT_STATE
    for state in (S.STATE_QUITTING, S.STATE_NO_WORLD, S.STATE_LOADING_WORLD, 9):
        assert c.set_state(state) == R.RESULT_FEATURE_UNSUPPORTED
    c.send(e + 2, 0, [0.0, 1.0, 0, 0, 0, 0])                       # held while stopped
    c.spin_for(0.5)
    assert not [f for f in c.feedback if f.episode == e + 2 and f.step > 0]
    assert c.set_state(S.STATE_PLAYING) == R.RESULT_OK
    fb = c.wait_step(e + 2, 1)
    assert np.allclose(fb.excitation, [0.0, 1.0, 0, 0, 0, 0])
    c.spin_until(lambda: c.diagnostics.get('simulation_state') == 'playing', 5, 'diagnostics')


def test_realtime_pause_stops_the_timer_and_play_resumes_it(sim, client):
    sim('mode:=realtime', 'control_period:=0.05', 'seed:=4', 'accept_untagged:=true')
    c = client
    c.wait_ready()
    c.spin_until(lambda: len(c.steps_after(0)) > 3, 10, 'timer-driven steps')
    assert c.set_state(S.STATE_PAUSED) == R.RESULT_OK
    c.spin_for(0.3)                                                # in flight before the pause
    n = len(c.feedback)
    c.send(0, 0, [0.7] * 6)                                        # realtime: held
    c.spin_for(1.0)
    assert c.steps_after(n) == [], 'the timer stepped while paused'
    assert c.step(2).result == R.RESULT_OK
    c.spin_for(0.3)
    steps = c.steps_after(n)
    assert len(steps) == 2 and all(np.allclose(f.excitation, [0.7] * 6) for f in steps)
    assert c.set_state(S.STATE_PLAYING) == R.RESULT_OK
    n = len(c.feedback)
    c.spin_until(lambda: len(c.steps_after(n)) >= 5, 10, 'the timer stepping again')


def test_without_the_package_the_node_runs_as_today():
    env = ros_env()
    for var in ('PYTHONPATH', 'AMENT_PREFIX_PATH'):   # build/ros2tools holds the package
        env[var] = os.pathsep.join(p for p in env.get(var, '').split(os.pathsep)
                                   if p and 'ros2tools' not in p)
    proc = start_sim('seed:=5', 'feedback_timeout:=30.0', env=env, namespace='bare')
    c = SimClient('bare')
    try:
        e = first_step(c).episode
        c.send(e, 0, [0.1] * 6)
        c.wait_step(e, 1)
        names = c.spin_until(lambda: '/bare/reset_episode' in service_names(c) and
                             service_names(c), 10, 'the services')
        assert not [n for n in names if n.startswith('/bare/') and 'simulat' in n], names
    finally:
        c.destroy()
        out = stop(proc)
    assert proc.returncode == 0 and out.count('simulation_interfaces not found') == 1, out


def service_names(c):
    return [n for n, _ in c.node.get_service_names_and_types()]


@pytest.mark.skipif(shutil.which('ros2') is None, reason='no ros2 command on PATH')
def test_ros2_cli_service_call_and_action_send_goal(sim, client, tmp_path):
    sim('seed:=6', 'feedback_timeout:=30.0')
    c = client
    first_step(c)
    env = ros_env(ROS_LOG_DIR=tmp_path)

    def ros2(*args):
        res = subprocess.run(['ros2', *args], env=env, capture_output=True, text=True, timeout=60)
        assert res.returncode == 0, f'{args}: {res.stdout}\n{res.stderr}'
        return res.stdout
    out = ros2('service', 'call', '/get_simulator_features',
               'simulation_interfaces/srv/GetSimulatorFeatures')
    assert re.search(r'features=\[20, 22, 24, 25, 26, 31, 32, 33\]', out), out
    out = ros2('service', 'call', '/set_simulation_state',
               'simulation_interfaces/srv/SetSimulationState', '{state: {state: 2}}')
    assert 'result=1,' in out, out
    out = ros2('service', 'call', '/step_simulation', 'simulation_interfaces/srv/StepSimulation',
               '{steps: 2}')
    assert 'result=1,' in out, out
    out = ros2('action', 'send_goal', '--feedback', '/simulate_steps',
               'simulation_interfaces/action/SimulateSteps', '{steps: 3}')
    # The feedback is a topic and the result a service reply: the CLI, which exits on the
    # result, may not print the last feedback. The steps are counted below.
    assert 'SUCCEEDED' in out and 'completed_steps: 1' in out, out
    out = ros2('service', 'call', '/reset_simulation',
               'simulation_interfaces/srv/ResetSimulation', '{}')
    assert 'result=0,' in out, out                                  # SCOPE_DEFAULT: unsupported
    c.spin_for(0.3)
    assert [f.step for f in c.steps_after(0)] == [1, 2, 3, 4, 5]
