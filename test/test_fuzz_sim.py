"""Issue 7: the running simulator node fuzzed with hypothesis over real DDS.

Excitations of random lengths with NaN, +-Inf, huge and negative values (on `excitation`
and `excitation_array`), and ResetEpisode requests with NaN, huge and out-of-domain
targets. The node must keep running, and every rejection must be counted in its
`diagnostics` exactly as the documented rules say (computed here independently).
"""
import collections
import math

import numpy as np
import pytest
import rclpy
from hypothesis import HealthCheck, given, settings, strategies as st

from ros_helpers import ROOT, stop
from sim_client import SimClient
from test_faults import executable

N = 6  # point2d_6
FUZZ = settings(max_examples=50, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])

specials = st.sampled_from([math.nan, math.inf, -math.inf, 0.0, 1.0, -0.0])
f32 = st.floats(width=32, allow_nan=True, allow_infinity=True)
f64 = st.floats(allow_nan=True, allow_infinity=True)
f32_values = st.one_of(st.floats(0.0, 1.0, width=32), f32, specials)
f64_values = st.one_of(st.floats(0.0, 1.0), f64, specials, st.sampled_from([1e300, -1e300]))


def vectors(values):
    """Mostly the right length (with mostly in-range, sometimes bad values), sometimes not."""
    in_range = st.floats(0.0, 1.0)
    mostly_good = st.one_of(in_range, in_range, in_range, values)
    return st.one_of(st.lists(mostly_good, min_size=N, max_size=N),
                     st.lists(values, min_size=N, max_size=N),
                     st.lists(values, max_size=14))


def expected_kinds(values, tagged: bool):
    """The counters one message must raise (muscles.validate_excitation + node rules)."""
    a = np.asarray(values, dtype=np.float64)
    if a.shape != (N,):
        return ['rejected_wrong_length']
    if not np.all(np.isfinite(a)):
        return ['rejected_non_finite']
    kinds = ['clipped_out_of_range'] if (a.min() < 0.0 or a.max() > 1.0) else []
    return kinds + (['stale_or_duplicate'] if tagged else ['steps'])


@pytest.fixture(scope='module', autouse=True)
def ros_context():
    from ros_helpers import ros_env
    ros_env()
    rclpy.init()
    yield
    rclpy.try_shutdown()


@pytest.fixture
def sim():
    import subprocess
    from ros_helpers import ros_env
    proc = subprocess.Popen([executable('muscle_sim_node'), '--ros-args', '--params-file',
                             str(ROOT / 'config' / 'point2d_6.yaml'), '-p', 'seed:=7',
                             '-p', 'feedback_timeout:=60.0', '-p', 'accept_untagged:=true'],
                            env=ros_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    client = SimClient(name='fuzz_client')
    client.wait_ready()
    client.spin_until(lambda: client.feedback and client.diagnostics, 10, 'feedback, diagnostics')
    yield proc, client
    client.destroy()
    out = stop(proc)
    assert proc.returncode == 0, out
    assert 'Traceback' not in out, out


def counters(client):
    return {k: int(v) for k, v in client.diagnostics.items() if v.lstrip('-').isdigit()}


def wait_for_counts(client, base, expected, timeout=10.0):
    """Diagnostics (1 Hz) reach base + expected for each key in expected."""
    def done():
        now = counters(client)
        return all(now.get(k, 0) - base.get(k, 0) == n for k, n in expected.items())
    try:
        client.spin_until(done, timeout, 'diagnostics counts')
    except AssertionError:
        now = counters(client)
        diff = {k: now.get(k, 0) - base.get(k, 0) for k in expected}
        raise AssertionError(f'expected {dict(expected)}, counted {diff}') from None


def test_fuzzed_excitations_are_rejected_counted_and_survived(sim):
    from muscle_naf_msgs.msg import MuscleExcitation
    from std_msgs.msg import Float64MultiArray
    proc, client = sim
    base = counters(client)
    expected = collections.Counter()
    stale_episode = client.feedback[-1].episode + 10**6  # tagged ones never advance

    @FUZZ
    @given(values=vectors(f32_values), tagged=st.booleans(), values64=vectors(f64_values))
    def one(values, tagged, values64):
        if tagged:   # MuscleExcitation: float32 values
            client.pub.publish(MuscleExcitation(episode=stale_episode, step=0,
                                                excitation=[float(v) for v in values]))
            expected.update(expected_kinds(np.float32(values) if values else [], True))
        else:        # Float64MultiArray (ros2_control convention): float64, untagged
            client.pub_array.publish(Float64MultiArray(data=[float(v) for v in values64]))
            expected.update(expected_kinds(values64, False))
        client.spin_for(0.005)
    one()
    assert sum(expected.values()) > 0
    wait_for_counts(client, base, expected)
    print(f'\nfuzzed excitations, counted as expected: {dict(expected)}')
    assert proc.poll() is None, 'the simulator died'
    # Still serving the protocol: a valid excitation for the current step advances it.
    last = client.feedback[-1]
    n = len(client.feedback)
    client.send(last.episode, last.step, [0.5] * N, controller='')  # the fuzz's source
    fb = client.spin_until(lambda: next((f for f in client.feedback[n:]
                                         if (f.episode, f.step) != (last.episode, last.step)),
                                        None), 10, 'the next step')
    assert all(math.isfinite(v) for v in (fb.distance, fb.point_mass.x, fb.point_mass.z))


def test_fuzzed_reset_targets_are_refused_or_used_and_counted(sim):
    from muscle_sim_node.layout import load_layout
    proc, client = sim
    layout = load_layout('point2d_6')
    limit = 10.0 * float(np.max(np.linalg.norm(layout.anchors, axis=1)))
    base = counters(client)
    refused = 0
    coordinate = st.one_of(st.floats(-0.15, 0.15), f64, specials,
                           st.sampled_from([1e308, -1e308, 5.0, -2.0]))

    @FUZZ
    @given(target=st.tuples(coordinate, coordinate, coordinate), use=st.booleans())
    def one(target, use):
        nonlocal refused
        response = client.reset(target if use else None)
        a = np.asarray(target)
        with np.errstate(over='ignore'):
            ok = (not use) or (bool(np.all(np.isfinite(a))) and np.linalg.norm(a) <= limit)
        assert response.success == ok, (target, use, response.message)
        if ok:
            fb = response.feedback
            assert fb.step == 0
            if use:
                expect = a.copy()
                expect[1] = 0.0  # 2D layout: the plane y = 0
                assert np.allclose([fb.target.x, fb.target.y, fb.target.z], expect)
            assert math.isfinite(fb.distance)
        else:
            refused += 1
            assert response.message and '\n' not in response.message
    one()
    wait_for_counts(client, base, {'rejected_reset_target': refused})
    print(f'\nfuzzed reset targets: {refused} refused and counted')
    assert proc.poll() is None, 'the simulator died'
