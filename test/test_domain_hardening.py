"""A shared ROS domain cannot hijack a training run: an outside node that publishes a
well-formed foreign muscle_layout, untagged excitation_array commands, tagged excitations under
another controller id and an old-style success_threshold changes nothing the run learns or
reports (the lock-step run is deterministic, so the evaluation is the same to the last digit),
and every refused message is counted in `diagnostics`. A simulator restarted with another
layout is not driven until the pinned layout is back."""
import json
import math
import signal
import subprocess
import time

import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray

from muscle_naf.ros_common import STREAM_QOS, VIEW_QOS
from muscle_naf_msgs.msg import StepFeedback
from ros_helpers import (ROOT, executable, ros_context, ros_env, start_python, stop,  # noqa: F401
                         wait_for)

ROGUE = r'''
import json, math, signal, sys
import rclpy
from rclpy.node import Node
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Point
from std_msgs.msg import Float64, Float64MultiArray
from muscle_naf.ros_common import LATCHED_QOS, STREAM_QOS, VIEW_QOS
from muscle_naf_msgs.msg import MuscleExcitation, MuscleLayout, StepFeedback

rclpy.init()
node = Node('rogue')
sent = {'layout': 0, 'excitation_array': 0, 'untagged': 0, 'forged': 0}
diagnostics = {}
layout = MuscleLayout(env_name='rogue', dimension=2, muscle_names=[f'm{i}' for i in range(6)],
                      anchors=[Point(x=9.0 * math.cos(k), y=0.0, z=9.0 * math.sin(k))
                               for k in range(6)],
                      muscle_models=['linear'] * 6, max_force=[1.0] * 6, success_threshold=10.0,
                      success_reward=5.0, mass=1.0, control_period=0.1, max_episode_steps=100)
pubs = {name: node.create_publisher(t, name, qos) for name, t, qos in (
    ('muscle_layout', MuscleLayout, LATCHED_QOS), ('excitation_array', Float64MultiArray, STREAM_QOS),
    ('excitation', MuscleExcitation, STREAM_QOS), ('success_threshold', Float64, LATCHED_QOS))}
pubs['success_threshold'].publish(Float64(data=10.0))

def publish_layout():
    pubs['muscle_layout'].publish(layout); sent['layout'] += 1

def publish_array():
    pubs['excitation_array'].publish(Float64MultiArray(data=[0.9] * 6)); sent['excitation_array'] += 1

def answer(fb):   # the step being asked for, answered before or after the agent
    for controller, key in (('', 'untagged'), ('/naf_agent_node#00000000', 'forged')):
        pubs['excitation'].publish(MuscleExcitation(episode=fb.episode, step=fb.step,
                                                    excitation=[1.0] * 6, controller=controller,
                                                    success_threshold=0.5))
        sent[key] += 1

def on_diag(msg):
    for status in msg.status:
        diagnostics[status.name] = {kv.key: kv.value for kv in status.values}

node.create_subscription(StepFeedback, 'step_feedback', answer, STREAM_QOS)
node.create_subscription(DiagnosticArray, 'diagnostics', on_diag, VIEW_QOS)
node.create_timer(0.2, publish_layout)
node.create_timer(0.005, publish_array)
print('ROGUE up', flush=True)
try:
    rclpy.spin(node)
except KeyboardInterrupt:
    pass
print('ROGUE ' + json.dumps({'sent': sent, 'diagnostics': diagnostics}), flush=True)
'''

BUDGET = ['--steps', '4000', '--eval-episodes', '40']


def bringup(run_dir):
    return subprocess.Popen([executable('muscle_naf_bringup'), 'train', '--env', 'point2d_6',
                             *BUDGET, '--no-record', '--network', '--quiet',
                             '--run-dir', str(run_dir)],
                            env=ros_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)


def train_rows(run_dir):
    path = run_dir / 'episodes_train.csv'
    return path.read_text().count('\n') - 1 if path.is_file() else 0


@pytest.fixture(scope='module')
def clean_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp('clean')
    proc = bringup(run_dir)
    out = proc.communicate(timeout=300)[0]
    assert proc.returncode == 0, out
    return run_dir


def test_run_folder_has_plots_and_csv_headers(clean_run):
    for name in ('learning_curve', 'error_histogram', 'trajectories'):
        png = clean_run / f'{name}.png'
        assert png.is_file() and png.stat().st_size > 5000, png
    header = (clean_run / 'episodes_train.csv').read_text().splitlines()[0]
    assert header == 'mode,namespace,episode,length,return,final_distance,success,total_steps'


def test_rogue_publishers_change_nothing_learned_or_reported(clean_run, tmp_path):
    expected = json.loads((clean_run / 'evaluation.json').read_text())

    run = bringup(tmp_path / 'rogue')
    rogue = None
    try:
        wait_for(lambda: train_rows(tmp_path / 'rogue') > 0, 120, what='training to start')
        rogue = start_python(ROGUE, env=ros_env())
        out = run.communicate(timeout=300)[0]
    finally:
        if run.poll() is None:
            stop(run, signal.SIGINT, timeout=30)
        rogue_out = stop(rogue, signal.SIGINT, timeout=20) if rogue else ''
    assert run.returncode == 0, out
    got = json.loads((tmp_path / 'rogue' / 'evaluation.json').read_text())
    report = json.loads(next(line[6:] for line in rogue_out.splitlines()
                             if line.startswith('ROGUE {')))
    sent, diag = report['sent'], report['diagnostics']
    print(f'\nrogue sent {sent}; clean RMSE {expected["rmse"] * 1000:.4f} mm, with the rogue '
          f'{got["rmse"] * 1000:.4f} mm')
    assert min(sent.values()) > 0, sent
    # nothing learned or reported changes: the same evaluation, episode by episode
    assert got['n'] == expected['n'] and got['success_rate'] == expected['success_rate']
    assert math.isclose(got['rmse'], expected['rmse'], rel_tol=1e-9, abs_tol=1e-12)
    # and the refusals are counted, by the simulator and by the agent
    sim = next(v for k, v in diag.items() if k.endswith('muscle_sim_node'))
    agent = next(v for k, v in diag.items() if k.endswith('naf_agent_node'))
    assert int(sim.get('refused_untagged', 0)) > 0, sim
    assert int(sim.get('refused_not_claimant', 0)) > 0, sim
    # (claim_handovers may be 2: once the agent has exited, the simulator's republished
    # feedback is answered by the rogue alone, which claims it after claim_timeout)
    assert int(agent.get('refused_layout_changed', 0)) > 0, agent


class Watch:
    """The test's own view of the domain: each simulator's step feedback, the diagnostics."""

    def __init__(self):
        self.node = rclpy.create_node('hardening_watch')
        self.steps, self.diagnostics = [], {}
        # (publication time by the simulator's clock, step): messages still queued from a
        # simulator that has stopped arrive late, but carry their own time
        self.node.create_subscription(
            StepFeedback, 'step_feedback', lambda m: self.steps.append(
                (m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec, m.step)), STREAM_QOS)
        self.node.create_subscription(DiagnosticArray, 'diagnostics', self.on_diag, VIEW_QOS)

    def on_diag(self, msg):
        for status in msg.status:
            self.diagnostics[status.name] = {kv.key: kv.value for kv in status.values}

    def spin(self, seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            rclpy.spin_once(self.node, timeout_sec=0.02)

    def spin_until(self, predicate, timeout, what):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            rclpy.spin_once(self.node, timeout_sec=0.02)
            if predicate():
                return
        raise AssertionError(f'timed out after {timeout} s waiting for {what}')

    def advanced_since(self, t0):
        return any(t > t0 and step > 0 for t, step in self.steps)


def sim(*extra):
    return subprocess.Popen([executable('muscle_sim_node'), '--ros-args', '--params-file',
                             str(ROOT / 'config' / 'point2d_6.yaml'), '-p', 'seed:=1', *extra],
                            env=ros_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def test_a_simulator_restarted_with_another_layout_is_not_driven(tmp_path):
    watch = Watch()
    agent = subprocess.Popen([executable('naf_agent_node'), '--ros-args', '-p', 'mode:=train',
                              '-p', f'run_dir:={tmp_path}', '-p', 'simulator_timeout:=1.0'],
                             env=ros_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             text=True)
    procs = [agent, sim()]
    try:
        watch.spin_until(lambda: watch.advanced_since(0.0), 60, 'training on the first simulator')
        stop(procs.pop(), signal.SIGINT)
        procs.append(sim('-p', 'success_threshold:=0.02'))     # another layout, same muscles
        t0 = time.time()
        watch.spin_until(lambda: any(t > t0 for t, _ in watch.steps), 30,
                         'the second simulator up')
        watch.spin_until(lambda: int(next((v for k, v in watch.diagnostics.items()
                                           if k.endswith('naf_agent_node')), {})
                                     .get('refused_layout_changed', 0)) >= 1, 10,
                         'the agent to refuse the new layout')
        watch.spin(3.0)
        assert not watch.advanced_since(t0), 'the agent drove a simulator with another layout'
        stop(procs.pop(), signal.SIGINT)
        procs.append(sim())                                      # the pinned layout again
        t1 = time.time()
        watch.spin_until(lambda: watch.advanced_since(t1), 30, 'training to resume')
    finally:
        outs = [stop(p, signal.SIGINT, timeout=20) for p in reversed(procs)]
        watch.node.destroy_node()
    assert 'not driving this simulator' in outs[-1] and 'the pinned layout is back' in outs[-1], \
        outs[-1][-3000:]


def test_feedback_held_back_at_start_up_is_not_taken_for_a_restart(tmp_path):
    """The agent holds back the first feedback while not everyone listens (here it waits for
    a second excitation subscriber that never comes, so for its 10 s); the simulator's
    republished step 0 must then be taken, not mistaken for a restarted simulator's."""
    watch = Watch()
    agent = subprocess.Popen([executable('naf_agent_node'), '--ros-args', '-p', 'mode:=train',
                              '-p', f'run_dir:={tmp_path}', '-p', 'excitation_subscribers:=2'],
                             env=ros_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             text=True)
    procs = [agent, sim('-p', 'feedback_timeout:=0.3')]
    try:
        watch.spin_until(lambda: watch.advanced_since(0.0), 40, 'training after the 10 s wait')
    finally:
        for p in reversed(procs):
            stop(p, signal.SIGINT, timeout=20)
        watch.node.destroy_node()
