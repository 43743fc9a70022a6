"""The simulation node and the agent node over real DDS, as separate processes."""
import json
import math
import signal
import subprocess
import time

import numpy as np
import pytest

from ros_helpers import ROOT, executable, ros_context, ros_env, stop  # noqa: F401 (fixture)
from sim_client import SimClient

CONFIG = ROOT / 'config'


def start_node(name, *ros_args, namespace=''):
    argv = [executable(name), '--ros-args', *ros_args]
    if namespace:
        argv += ['-r', f'__ns:=/{namespace}']
    return subprocess.Popen(argv, env=ros_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)



@pytest.fixture
def sim_factory():
    procs = []

    def start(env='point2d_6', *extra, namespace=''):
        proc = start_node('muscle_sim_node', '--params-file', str(CONFIG / f'{env}.yaml'),
                          *extra, namespace=namespace)
        procs.append(proc)
        return proc
    yield start
    for proc in procs:
        out = stop(proc)
        assert proc.returncode == 0, f'sim node exited with {proc.returncode}:\n{out}'


@pytest.fixture
def client():
    clients = []

    def make(namespace=''):
        c = SimClient(namespace, name=f'test_client_{len(clients)}')
        clients.append(c)
        return c
    yield make
    for c in clients:
        c.destroy()


def expected_reward(prev_d, new_d, step, threshold, omega=5.0):
    """The paper's rule, written independently of the core's reward function."""
    if new_d <= threshold:
        return omega, True
    if new_d < prev_d:
        return 1.0 / step, False
    return -1.0, False


def test_plain_client_reaches_target_with_static_optimisation(sim_factory, client):
    from muscle_sim_node.layout import load_layout
    from muscle_sim_node.static_opt import StaticOptimizationController
    sim_factory('point2d_6', '-p', 'seed:=3', '-p', 'feedback_timeout:=5.0')
    c = client()
    layout_msg = c.wait_ready()
    assert layout_msg.env_name == 'point2d_6' and len(layout_msg.muscle_names) == 6
    assert layout_msg.header.frame_id == 'world'
    controller = StaticOptimizationController(load_layout('point2d_6'))
    # Start from a known state: a reset to a target inside the domain.
    target = np.array([0.015, 0.0, -0.01])
    response = c.reset(target)
    assert response.success, response.message
    episode = response.feedback.episode
    c.spin_until(lambda: any(f.episode == episode and f.step == 0 for f in c.feedback), 10, 'step 0')
    first = [f for f in c.feedback if f.episode == episode and f.step == 0][-1]
    assert np.allclose([first.target.x, first.target.y, first.target.z], target, atol=1e-9)
    r = first.reachable_target                      # inside the domain: the target itself
    assert [r.x, r.y, r.z] == [first.target.x, first.target.y, first.target.z]
    excitation = controller.excitation(target)
    prev = first
    for step in range(0, 20):
        c.send(episode, step, excitation)
        fb = c.wait_step(episode, step + 1)
        reward, terminal = expected_reward(prev.distance, fb.distance, fb.step, 0.005)
        assert fb.reward == pytest.approx(reward, rel=1e-5), (prev.distance, fb.distance)
        assert fb.terminal == terminal and not fb.truncated
        assert len(fb.excitation) == 6 and len(fb.muscle_force) == 6
        prev = fb
        if fb.terminal:
            break
    assert prev.terminal, f'static optimisation did not reach the target: {prev.distance} m'
    assert prev.distance <= 0.005
    # After the terminal step the next episode starts by itself.
    c.spin_until(lambda: any(f.episode == episode + 1 and f.step == 0 for f in c.feedback), 10,
                 'the next episode')
    # A target beyond the domain: the feedback says where P can at best come to rest.
    from muscle_sim_node.domain import domain_for
    far = [0.09, 0.0, 0.0]
    response = c.reset(far)
    assert response.success, response.message
    r = response.feedback.reachable_target
    closest = domain_for(load_layout('point2d_6')).closest_reachable(far)
    assert np.allclose([r.x, r.y, r.z], closest, atol=1e-6) and np.linalg.norm(closest - far) > 0.01


def test_agent_node_acts_on_the_reachable_point_of_a_target_beyond_the_domain(
        sim_factory, client, tmp_path):
    """With observe_reachable (the shipped config) the agent node answers a target beyond the
    domain as it would the domain's closest point (StepFeedback.reachable_target), the
    observation the in-process env gives."""
    from muscle_naf.ros_common import STREAM_QOS
    from muscle_naf_msgs.msg import MuscleExcitation
    from naf_agent_node.agent import NAFAgent
    from naf_agent_node.config import load_agent_config
    from naf_agent_node.envutil import default_config_for, make_agent_env
    cfg = load_agent_config(default_config_for('point2d_6'))
    assert cfg.observe_reachable
    env = make_agent_env('point2d_6', cfg)
    agent = NAFAgent.for_env(env, cfg, seed=5)
    ckpt = tmp_path / 'agent.pt'
    agent.save(ckpt)
    sim_factory('point2d_6', '-p', 'seed:=3')
    proc = start_node('naf_agent_node', '-p', 'mode:=act', '-p', f'checkpoint:={ckpt}',
                      '-p', f'run_dir:={tmp_path / "run"}')
    try:
        c = client()
        sent = []
        c.node.create_subscription(MuscleExcitation, 'excitation', sent.append, STREAM_QOS)
        c.wait_ready()
        c.spin_until(lambda: sent, 60, 'the agent driving the simulator')
        far = env.unwrapped.domain.sample_beyond(np.random.default_rng(2), env.unwrapped.task.box)[0]
        response = c.reset(far)
        assert response.success, response.message
        e = response.feedback.episode
        msg = c.spin_until(lambda: next((m for m in sent if (m.episode, m.step) == (e, 0)), None),
                           10, 'the answer to the new episode')
        r = response.feedback.reachable_target
        reachable = np.array([r.x, r.y, r.z])
        assert np.linalg.norm(reachable - far) > 1e-3
        obs, _ = env.reset(seed=0, options={'target': far.tolist()})
        assert np.allclose(obs, reachable, atol=1e-7)                # what the env shows
        expect = agent.act(reachable.astype(np.float32), explore=False)
        assert np.allclose(msg.excitation, expect, atol=1e-6)
        assert not np.allclose(expect, agent.act(far.astype(np.float32), explore=False), atol=1e-6)
    finally:
        env.close()
        out = stop(proc)
        assert proc.returncode == 0, out[-3000:]


def test_truncation_at_step_limit_and_params_file_honoured(sim_factory, client):
    sim_factory('point2d_14', '-p', 'max_episode_steps:=5', '-p', 'seed:=1')
    c = client()
    layout = c.wait_ready()
    assert layout.env_name == 'point2d_14'
    assert len(layout.muscle_names) == 14 and len(layout.anchors) == 14
    assert layout.max_episode_steps == 5
    c.spin_until(lambda: c.feedback, 10, 'step 0')
    episode = c.feedback[-1].episode
    zero = np.zeros(14)
    for step in range(5):
        c.send(episode, step, zero)
        fb = c.wait_step(episode, step + 1)
        assert len(fb.muscle_force) == 14
    assert fb.step == 5 and fb.truncated and not fb.terminal


def test_bad_inputs_are_survived_counted_and_do_not_advance(sim_factory, client):
    sim = sim_factory('point2d_6', '-p', 'seed:=2', '-p', 'feedback_timeout:=30.0',
                      '-p', 'accept_untagged:=true')
    c = client()
    c.wait_ready()
    c.spin_until(lambda: c.feedback, 10, 'step 0')
    episode = c.feedback[-1].episode
    from std_msgs.msg import Float64MultiArray
    c.send(episode, 0, [0.5] * 5)                       # wrong length
    c.send(episode, 0, [math.nan] + [0.5] * 5)          # NaN
    c.send(episode, 0, [math.inf] * 6)                  # Inf
    c.pub_array.publish(Float64MultiArray(data=[0.1] * 7))  # wrong length, other input
    c.send(episode, 4, [0.5] * 6)                       # stale / future step
    c.send(episode + 7, 0, [0.5] * 6)                   # wrong episode
    c.spin_for(1.5)
    assert sim.poll() is None, 'sim node died on bad input'
    assert len([f for f in c.feedback if f.step > 0]) == 0, 'a bad excitation advanced the episode'
    c.spin_until(lambda: int(c.diagnostics.get('rejected_wrong_length', 0)) >= 2, 5, 'diagnostics')
    assert int(c.diagnostics['rejected_non_finite']) == 2
    assert int(c.diagnostics['stale_or_duplicate']) == 2
    # Out-of-range values are clipped (documented clamp), counted, and do advance.
    c.send(episode, 0, [2.0, -1.0, 0.5, 0.5, 0.5, 0.5])
    fb = c.wait_step(episode, 1)
    assert list(fb.excitation[:2]) == [1.0, 0.0]
    c.spin_until(lambda: int(c.diagnostics.get('clipped_out_of_range', 0)) == 1, 5, 'clip count')
    # A duplicate of the step just answered does not advance a second time.
    c.send(episode, 0, [0.5] * 6)
    c.spin_for(0.5)
    assert max(f.step for f in c.feedback if f.episode == episode) == 1
    # A non-finite reset target is refused, the node lives on.
    response = c.reset([math.nan, 0.0, 0.0])
    assert not response.success and 'non-finite' in response.message
    assert sim.poll() is None


def test_lost_excitation_does_not_deadlock(sim_factory, client):
    sim_factory('point2d_6', '-p', 'seed:=4', '-p', 'feedback_timeout:=0.3')
    c = client()
    c.wait_ready()
    c.spin_until(lambda: c.feedback, 10, 'step 0')
    # We "lose" our answer: the node republishes the same feedback until one arrives.
    n = len(c.feedback)
    c.spin_until(lambda: len(c.feedback) >= n + 2, 5, 'republished feedback')
    repeats = c.feedback[n:]
    assert all((f.episode, f.step) == (c.feedback[n - 1].episode, 0) for f in repeats)
    n = len(c.feedback)
    c.send(repeats[-1].episode, 0, [0.3] * 6)
    fb = c.spin_until(lambda: next((f for f in c.feedback[n:] if f.step == 1), None), 5, 'step 1')
    assert fb.episode == repeats[-1].episode


def test_realtime_mode_steps_with_held_untagged_excitation(sim_factory, client):
    sim_factory('point2d_6', '-p', 'mode:=realtime', '-p', 'control_period:=0.05',
                '-p', 'seed:=5', '-p', 'accept_untagged:=true')
    c = client()
    c.wait_ready()
    from std_msgs.msg import Float64MultiArray
    c.spin_until(lambda: len(c.feedback) > 3, 5, 'timer-driven steps')
    c.pub_array.publish(Float64MultiArray(data=[1.0, 0, 0, 0, 0, 0]))
    c.spin_until(lambda: any(list(f.excitation) == [1.0, 0, 0, 0, 0, 0] for f in c.feedback), 5,
                 'held excitation applied')
    n = len(c.feedback)
    c.spin_for(0.5)
    later = c.feedback[n:]
    assert len(later) >= 4, 'the timer stopped stepping'
    assert all(list(f.excitation) == [1.0, 0, 0, 0, 0, 0] for f in later if f.step > 0)


def test_bad_configuration_exits_2_with_a_clear_message():
    proc = start_node('muscle_sim_node', '-p', 'env:=no_such_env')
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 2, out
    assert 'no_such_env' in out and 'Traceback' not in out


def test_success_threshold_request_applies_from_the_next_episode(sim_factory, client):
    """The agent's d_thres curriculum travels in its excitations; the simulator applies a
    change from the next episode on, and refuses values outside (0, 1] m."""
    sim_factory('point2d_6', '-p', 'seed:=6', '-p', 'feedback_timeout:=30.0')
    c = client()
    c.wait_ready()
    c.spin_until(lambda: c.feedback, 10, 'step 0')
    episode = c.feedback[-1].episode
    c.send(episode, 0, [0.0] * 6, success_threshold=float('nan'))    # refused and counted
    c.wait_step(episode, 1)                                          # the excitation applies
    c.spin_until(lambda: int(c.diagnostics.get('rejected_threshold', 0)) == 1, 5, 'diagnostics')
    c.send(episode, 1, [0.0] * 6, success_threshold=0.2)  # 20 cm: every in-domain target "reached"
    fb = c.wait_step(episode, 2)  # the running episode keeps its rule (5 mm)
    assert fb.terminal == (fb.distance <= 0.005)
    start = c.reset()  # next episode: 0.2 m applies
    assert start.success
    c.send(start.feedback.episode, 0, [0.0] * 6)
    fb = c.wait_step(start.feedback.episode, 1)
    assert fb.terminal and fb.reward == 5.0


def test_one_command_source_at_a_time(sim_factory, client):
    """Lock-step: untagged commands are refused by default; the first controller claims the
    simulator, another is refused until the first has been silent for claim_timeout."""
    from std_msgs.msg import Float64MultiArray
    sim_factory('point2d_6', '-p', 'seed:=7', '-p', 'feedback_timeout:=30.0',
                '-p', 'claim_timeout:=1.0')
    c = client()
    c.wait_ready()
    c.spin_until(lambda: c.feedback, 10, 'step 0')
    episode = c.feedback[-1].episode
    c.pub_array.publish(Float64MultiArray(data=[0.5] * 6))              # untagged
    c.send(episode, 0, [0.5] * 6, controller='')                        # untagged too
    c.spin_until(lambda: int(c.diagnostics.get('refused_untagged', 0)) == 2, 5, 'refusals')
    assert not [f for f in c.feedback if f.step > 0]
    c.send(episode, 0, [0.5] * 6, controller='agent_a')                 # claims it
    c.wait_step(episode, 1)
    c.send(episode, 1, [0.5] * 6, controller='agent_b')                 # refused
    c.spin_until(lambda: int(c.diagnostics.get('refused_not_claimant', 0)) == 1, 5, 'refusal')
    assert not [f for f in c.feedback if f.episode == episode and f.step > 1]
    c.spin_for(1.2)                                                     # a silent for > 1 s
    c.send(episode, 1, [0.5] * 6, controller='agent_b')                 # b takes over
    c.wait_step(episode, 2)
    c.spin_until(lambda: int(c.diagnostics.get('claim_handovers', 0)) == 2, 5, 'handover')


def test_first_step_waits_for_feedback_subscribers(sim_factory, client):
    """feedback_subscribers:=2: the controller's excitations for step 0 are dropped until a
    second reader (a recorder) listens, which then gets step 0 and the whole episode."""
    sim_factory('point2d_6', '-p', 'seed:=4', '-p', 'feedback_subscribers:=2')
    c = client()
    c.wait_ready()
    first = c.spin_until(lambda: c.feedback and c.feedback[0], 10, 'step 0')
    for _ in range(5):                 # answered, but nobody else listens: no step
        c.send(first.episode, 0, [0.3] * 6)
        c.spin_for(0.3)
    assert all(f.step == 0 for f in c.feedback), [f.step for f in c.feedback]
    recorder = client()
    recorder.spin_until(lambda: recorder.feedback, 10, 'step 0 republished to the new reader')
    assert (recorder.feedback[0].episode, recorder.feedback[0].step) == (first.episode, 0)
    c.send(first.episode, 0, [0.3] * 6)
    c.wait_step(first.episode, 1)
    recorder.wait_step(first.episode, 1)


@pytest.mark.parametrize('signals', [(signal.SIGINT, signal.SIGINT), (signal.SIGTERM,
                                                                     signal.SIGINT)],
                         ids=['SIGINT twice', 'SIGTERM then SIGINT'])
def test_a_second_signal_during_shutdown_still_exits_0(sim_factory, client, signals):
    """Impatient Ctrl-Cs (after a Ctrl-C or a supervisor's SIGTERM) all through the
    simulator's shutdown: exit code 0, no traceback."""
    proc = start_node('muscle_sim_node', '--params-file', str(CONFIG / 'point2d_6.yaml'))
    c = client()
    c.wait_ready()
    proc.send_signal(signals[0])
    deadline = time.monotonic() + 20
    while proc.poll() is None and time.monotonic() < deadline:   # every moment of the shutdown
        proc.send_signal(signals[1])
        time.sleep(0.01)
    out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 0, out
    assert 'Traceback' not in out
