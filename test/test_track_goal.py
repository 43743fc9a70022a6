"""naf_agent_node.track_goal: TrackTrajectory goals checked and results assembled, without ROS."""
import math

import numpy as np
import pytest

from naf_agent_node.track_goal import (GoalError, GoalRun, exact_period, goal_trajectory,
                                       tracking_errors)

T = 0.01


def circle(n=50, r=0.01, dt=T):
    phi = np.linspace(0, 2 * np.pi, n)
    x = np.stack([r * np.cos(phi), np.zeros(n), r * np.sin(phi)], 1)
    return x, dt * np.arange(n)


def goal(x, stamps=None, frames=None, path_frame='world', period=0.0, sim=T, dim=2, lo=None,
         hi=None):
    stamps = np.zeros(len(x)) if stamps is None else stamps
    frames = ['world'] * len(x) if frames is None else frames
    return goal_trajectory(x, stamps, frames, path_frame, period, sim, dim, lo, hi)


def test_zero_stamps_mean_uniform_spacing_at_the_control_period():
    x, _ = circle()
    traj = goal(x)
    assert np.array_equal(traj.positions, x)             # already on the grid: not resampled
    assert np.allclose(traj.t, T * np.arange(len(x)))


def test_stamps_relative_to_the_first_pose_and_resampled():
    x, t = circle(n=201, dt=0.001)                       # 1 ms samples over 0.2 s
    traj = goal(x, stamps=t + 1234.5)                    # absolute stamps: only differences count
    assert len(traj) == 21 and np.allclose(np.diff(traj.t), T)
    assert np.allclose(traj.positions[0], x[0]) and np.allclose(traj.positions[-1], x[-1], atol=1e-12)


@pytest.mark.parametrize('case, match', [
    (dict(x=np.zeros((0, 3))), 'empty'),
    (dict(x=np.zeros((1, 3))), 'at least 2'),
    (dict(x=np.array([[0, 0, 0], [math.nan, 0, 0.0]])), 'non-finite'),
    (dict(path_frame='map'), "frame is 'map'"),
    (dict(frames=['world', 'base_link'] + ['world'] * 48), "pose 1 is in frame 'base_link'"),
    (dict(period=0.02), 'differs'),
    (dict(period=-1.0), 'control_period'),
    (dict(stamps=np.r_[0.0, 0.0, 0.1, np.arange(47) + 1.0]), 'increase strictly'),
    (dict(x=circle()[0] + [0, 0.001, 0]), 'plane y = 0'),
    (dict(lo=[-0.005, -1, -0.005], hi=[0.005, 1, 0.005]), 'outside the motion domain'),
])
def test_bad_goals_are_refused_with_a_reason(case, match):
    kw = dict(case)
    x = kw.pop('x', circle()[0])
    with pytest.raises(GoalError, match=match):
        goal(x, **kw)


def test_a_path_shorter_than_one_period_is_refused():
    x = np.zeros((2, 3))
    with pytest.raises(GoalError, match='shorter than one period'):
        goal(x, stamps=[0.0, 0.004])


def test_matching_control_period_and_empty_pose_frames_are_accepted():
    x, _ = circle()
    goal(x, period=0.01, frames=[''] * len(x))
    assert exact_period(np.float32(0.01)) == 0.01 and exact_period(np.float32(0.1)) == 0.1


def test_goal_run_result_matches_the_tracking_metrics():
    from muscle_sim_node.cmc import tracking_metrics
    rng = np.random.default_rng(0)
    k = 30
    targets = rng.normal(size=(k + 1, 3)) * 0.01
    achieved = targets + rng.normal(size=(k + 1, 3)) * 1e-4
    run = GoalRun(k)
    for step in range(k + 1):
        d = run.add(step, targets[step], achieved[step])
        assert d == pytest.approx(np.linalg.norm(achieved[step] - targets[step]))
        if step < k:
            run.sent(np.full(4, step / k))
    assert run.done and run.taken == k
    out = run.result(True, 'done', ['a', 'b', 'c', 'd'])
    rmse, worst, _ = tracking_metrics(np.arange(k + 1) * T, targets, achieved)
    assert out['rmse'] == rmse and out['max_error'] == worst    # the same formula, to the bit
    assert out['steps'] == k and len(out['excitations']) == 4 * k
    assert out['excitations'][4 * 3] == pytest.approx(3 / k)      # row-major: row 3 first value
    assert np.array_equal(tracking_errors(targets, achieved),
                          np.linalg.norm(achieved[1:] - targets[1:], axis=1))


def test_goal_run_partial_and_out_of_order():
    run = GoalRun(10)
    run.add(0, np.zeros(3), np.zeros(3))
    out = run.result(False, 'canceled', ['a'])
    assert out['steps'] == 0 and math.isnan(out['rmse']) and out['excitations'] == []
    with pytest.raises(ValueError, match='out of order'):
        run.add(2, np.zeros(3), np.zeros(3))
    run.sent([0.5])
    run.add(1, np.zeros(3), [0.001, 0, 0])
    run.sent([0.25])                                   # sent for step 1, not yet taken
    out = run.result(False, 'canceled', ['a'])
    assert out['steps'] == 1 and out['excitations'] == [0.5]
    assert out['rmse'] == pytest.approx(0.001) and not run.done


def test_the_stack_gives_an_env_the_config_the_in_process_trainer_gives_it():
    """muscle_naf.stack's rule (no PyBullet) agrees with naf_agent_node.envutil.default_config_for."""
    import pathlib
    from muscle_naf import stack
    from muscle_sim_node.layout import PAPER_ENVS
    from naf_agent_node.envutil import default_config_for
    for env in [*PAPER_ENVS, *(e + '_track' for e in PAPER_ENVS)]:
        expected = default_config_for(env)
        got = pathlib.Path(stack.agent_config_path(stack.StackOptions(env=env))).name
        assert got == (pathlib.Path(expected).name if expected else 'agent.yaml'), env
        assert stack.tracking_source(env)[0] == (expected is not None), env
