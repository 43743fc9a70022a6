"""The reward rule and MuscleTask's episode logic (shared by the Gymnasium env and the ROS node)."""
import numpy as np
import pytest

from muscle_sim_node.muscles import ExcitationError
from muscle_sim_node.static_opt import StaticOptimizationController
from muscle_sim_node.task import EpisodeDoneError, MuscleTask, StepResult, reward


@pytest.mark.parametrize('prev, new, t, expected', [
    (0.02, 0.019, 1, (1.0, False)),        # decreased: 1/t
    (0.02, 0.019, 4, (0.25, False)),
    (0.02, 0.02, 3, (-1.0, False)),        # equal counts as not decreased
    (0.02, 0.03, 3, (-1.0, False)),        # increased
    (0.02, 0.005, 7, (5.0, True)),         # on the threshold: success (<=)
    (0.02, 0.001, 7, (5.0, True)),
    (0.004, 0.0045, 2, (5.0, True)),       # inside the threshold even though it grew
    (0.0051, 0.00501, 200, (1 / 200, False)),
])
def test_reward_rule(prev, new, t, expected):
    r, terminal = reward(prev, new, t, 0.005, 5.0)
    assert (r, terminal) == pytest.approx(expected)
    assert isinstance(terminal, bool)


def test_reward_ignores_rounding_drift_when_asked():
    assert reward(0.02, 0.02 - 1e-12, 2, 0.005, 5.0) == (0.5, False)            # paper: strict
    assert reward(0.02, 0.02 - 1e-12, 2, 0.005, 5.0, min_decrease=1e-9) == (-1.0, False)
    assert reward(0.02, 0.02 - 1e-8, 2, 0.005, 5.0, min_decrease=1e-9) == (0.5, False)


def test_reward_uses_given_threshold_and_omega():
    assert reward(0.1, 0.009, 1, 0.01, 2.5) == (2.5, True)
    with pytest.raises(ValueError):
        reward(0.1, 0.05, 0, 0.01, 5.0)


@pytest.fixture(scope='module')
def task():
    t = MuscleTask('point2d_6', seed=11)
    yield t
    t.close()


def test_episode_flow(task):
    n = task.num_muscles
    r0 = task.reset()
    assert isinstance(r0, StepResult)
    first = r0.episode
    assert r0.step == 0 and r0.reward == 0.0 and not r0.terminal and not r0.truncated
    assert r0.excitation.shape == (0,) and r0.muscle_force.shape == (n,)
    assert r0.target.shape == (3,) and r0.target[1] == 0.0 and task.domain.contains(r0.target)
    assert r0.distance == pytest.approx(np.linalg.norm(r0.point_mass - r0.target))
    assert task.step_index == 0 and not task.done
    t0 = r0.sim_time
    r1 = task.step(np.full(n, 0.2))
    assert r1.step == 1 and task.step_index == 1 and r1.episode == first
    assert r1.excitation.tolist() == [0.2] * n
    assert r1.sim_time == pytest.approx(t0 + task.layout.control_period)
    assert r1.reward in (-1.0, 1.0, 5.0)
    r2 = task.reset()
    assert r2.episode == first + 1


def test_episode_counter_starts_at_zero():
    t = MuscleTask('point2d_6', seed=0)
    try:
        assert t.episode == -1 and t.done
        with pytest.raises(EpisodeDoneError, match='reset'):
            t.step(np.zeros(6))
        assert t.reset().episode == 0 and t.episode == 0
        assert t.reset().episode == 1
    finally:
        t.close()


def test_truncation_is_not_terminal():
    from muscle_sim_node.layout import load_layout
    t = MuscleTask(load_layout('point2d_6', max_episode_steps=3), seed=1)
    try:
        t.reset(target=[0.03, 0.0, 0.0])
        results = [t.step(np.zeros(6)) for _ in range(3)]   # zero excitation: stays at rest
        assert [r.truncated for r in results] == [False, False, True]
        assert not any(r.terminal for r in results)
        assert [r.reward for r in results] == [-1.0, -1.0, -1.0]
        assert t.done
        with pytest.raises(EpisodeDoneError, match='finished'):
            t.step(np.zeros(6))
    finally:
        t.close()


def test_success_is_terminal_with_static_optimisation(task):
    ctl = StaticOptimizationController(task.layout, task.domain)
    r = task.reset()
    a = ctl.excitation(r.target)
    rewards = []
    while not task.done:
        r = task.step(a)
        rewards.append(r.reward)
    assert r.terminal and not r.truncated and r.distance <= task.layout.success_threshold
    assert rewards[-1] == 5.0
    with pytest.raises(EpisodeDoneError):
        task.step(a)


def test_step_validates_excitation(task):
    task.reset()
    with pytest.raises(ExcitationError, match='length'):
        task.step(np.zeros(5))
    with pytest.raises(ExcitationError):
        task.step([0.1, np.nan, 0, 0, 0, 0])
    assert task.step_index == 0          # rejected input does not advance
    r = task.step([2.0, -1.0, 0.5, 0.5, 0.5, 0.5])
    assert r.excitation.tolist() == [1.0, 0.0, 0.5, 0.5, 0.5, 0.5]


def test_given_targets_including_out_of_domain(task):
    r = task.reset(target=[0.01, 0.3, -0.02])            # 2D: y projected onto the plane
    assert r.target.tolist() == [0.01, 0.0, -0.02]
    far = task.reset(target=[0.09, 0.0, 0.0])             # unreachable: allowed
    assert not task.domain.contains(far.target)
    ctl = StaticOptimizationController(task.layout, task.domain)
    a = ctl.excitation(far.target)
    for _ in range(5):
        res = task.step(a)
    closest = task.domain.closest_reachable(far.target)
    assert np.linalg.norm(res.point_mass - closest) < 1e-4
    for bad in ([0.0, 0.0], [np.inf, 0, 0], [np.nan, 0, 0]):
        with pytest.raises(ValueError):
            task.reset(target=bad)


def test_point_mass_reset_modes():
    from muscle_sim_node.layout import load_layout
    for keep in (False, True):
        t = MuscleTask(load_layout('point2d_6', reset_point_mass=not keep), seed=2)
        try:
            first = t.reset()
            assert first.point_mass == pytest.approx(t.world.rest)
            for _ in range(3):
                moved = t.step(np.array([1.0, 1.0, 0, 0, 0, 0]))
            again = t.reset()
            if keep:   # the original code: P stays where the last episode left it
                assert again.point_mass == pytest.approx(moved.point_mass)
                assert np.linalg.norm(again.point_mass - t.world.rest) > 0.01
            else:
                assert again.point_mass == pytest.approx(t.world.rest)
            forced = t.reset(reset_point_mass=True)
            assert forced.point_mass == pytest.approx(t.world.rest)
        finally:
            t.close()


def test_seeded_tasks_are_reproducible():
    a, b = MuscleTask('point2d_14', seed=7), MuscleTask('point2d_14', seed=7)
    c = MuscleTask('point2d_14', seed=8)
    try:
        ta = [a.reset().target for _ in range(3)]
        tb = [b.reset().target for _ in range(3)]
        tc = [c.reset().target for _ in range(3)]
        assert np.array_equal(ta, tb) and not np.array_equal(ta, tc)
        rng = np.random.default_rng(0)
        for _ in range(5):
            x = rng.uniform(0, 1, 14)
            ra, rb = a.step(x), b.step(x)
            assert np.array_equal(ra.point_mass, rb.point_mass) and ra.reward == rb.reward
    finally:
        for t in (a, b, c):
            t.close()


def test_hindsight_transition_is_a_success_at_the_achieved_position():
    from muscle_sim_node.task import hindsight_transition
    target, r, terminal = hindsight_transition([0.01, 0.002, -0.03], 7, threshold=0.0005,
                                               success_reward=5.0, dimension=2)
    assert np.allclose(target, [0.01, 0.0, -0.03]) and r == 5.0 and terminal
    target, r, terminal = hindsight_transition([0.01, 0.002, -0.03], 1, 0.005, 3.0, dimension=3)
    assert np.allclose(target, [0.01, 0.002, -0.03]) and r == 3.0 and terminal


def test_env_relabel_uses_the_point_mass_and_the_task_reward():
    import gymnasium as gym
    import muscle_sim_node.envs  # noqa: F401
    env = gym.make('point2d_6').unwrapped
    env.reset(seed=3)
    _, _, _, _, info = env.step(np.full(6, 0.3, dtype=np.float32))
    obs, r, terminal = env.relabel(info)
    assert np.allclose(obs, info['point_mass'], atol=1e-7) and obs.dtype == np.float32
    assert r == env.layout.success_reward and terminal
    # the relabelled observation is a real one: a reset at that target observes the same
    o2, _ = env.reset(options={'target': info['point_mass']})
    assert np.allclose(o2, obs)
    env.close()


def test_hindsight_future_goal_is_scored_by_the_reward_rule():
    from muscle_sim_node.task import hindsight_transition
    prev, p = [0.0, 0.0, 0.0], [0.01, 0.0, 0.0]
    # goal ahead of the move: distance fell from 20 to 10 mm -> 1/t
    _, r, term = hindsight_transition(p, 4, 0.005, 5.0, 2, goal=[0.02, 0, 0], previous_point_mass=prev)
    assert (r, term) == (0.25, False)
    # goal behind: distance grew -> -1
    _, r, term = hindsight_transition(p, 4, 0.005, 5.0, 2, goal=[-0.01, 0, 0], previous_point_mass=prev)
    assert (r, term) == (-1.0, False)
    # goal within d_thres of P -> omega, terminal
    _, r, term = hindsight_transition(p, 4, 0.005, 5.0, 2, goal=[0.013, 0, 0], previous_point_mass=prev)
    assert (r, term) == (5.0, True)
    with pytest.raises(ValueError):
        hindsight_transition(p, 4, 0.005, 5.0, 2, goal=[0.02, 0, 0])


def test_out_of_domain_share_of_sampled_targets():
    """share 0 draws exactly the paper's stream (domain.sample); share s draws about s of the
    targets beyond the domain, each inside the observation box (seen unclipped) and flagged;
    such an episode is truncated after BEYOND_EPISODE_STEPS, a given target's is not."""
    from muscle_sim_node.task import BEYOND_EPISODE_STEPS
    from muscle_sim_node.domain import domain_for
    from muscle_sim_node.layout import load_layout
    lay = load_layout('point2d_6')
    dom = domain_for(lay)
    plain = MuscleTask(lay)
    a, b = np.random.default_rng(7), np.random.default_rng(7)
    for _ in range(20):
        t, beyond = plain.sample_target(a)
        assert np.array_equal(t, dom.sample(b)) and not beyond
    mixed = MuscleTask(lay, out_of_domain_share=0.3)
    rng = np.random.default_rng(1)
    drawn = [mixed.sample_target(rng) for _ in range(300)]
    targets = np.array([t for t, _ in drawn])
    outside = ~dom.contains(targets)
    assert np.array_equal(outside, [b for _, b in drawn])
    assert 0.2 < outside.mean() < 0.4
    lo, hi = mixed.box
    assert np.all(targets >= lo) and np.all(targets <= hi)
    for bad in (-0.1, 1.0, float('nan')):
        with pytest.raises(ValueError, match='out_of_domain_share'):
            MuscleTask(lay, out_of_domain_share=bad)

    beyond = targets[outside][0]
    for flag, steps in ((True, BEYOND_EPISODE_STEPS), (False, lay.max_episode_steps)):
        mixed.reset(beyond, beyond=flag)
        n, r = 0, None
        while r is None or not r.done:
            r = mixed.step(np.zeros(lay.num_muscles))
            n += 1
        assert r.truncated and not r.terminal and n == steps


def test_reachable_target_is_the_target_inside_and_the_closest_edge_point_beyond(task):
    """reachable_target: the target itself inside the domain; for a target beyond it, a
    point on the domain's edge no farther from the target than any of the edge's sampled
    points; one per episode."""
    inside = task.reset(target=[0.01, 0.0, -0.01]).target
    assert task.domain.contains(inside)
    assert np.array_equal(task.reachable_target, inside)
    far = task.reset(target=[0.09, 0.0, 0.0]).target
    c = task.reachable_target
    assert not np.allclose(c, far) and c[1] == 0.0
    assert abs(float(task.domain.margin(c[None])[0])) < 1e-6      # on the edge
    edge = task.domain.boundary_points()
    assert np.linalg.norm(c - far) <= np.min(np.linalg.norm(edge - far, axis=1)) + 1e-9
    assert np.array_equal(task.reachable_target, c)
    task.reset(target=inside)
    assert np.array_equal(task.reachable_target, inside)        # the next episode's own


def test_env_observing_the_reachable_point_scores_the_target():
    """MuscleEnv(observe_reachable=True) observes the reachable point; reward, distance and
    success stay the target's. Inside the domain both observations are the target's."""
    from muscle_sim_node.envs import MuscleEnv
    seen, plain = MuscleEnv('point2d_6', observe_reachable=True), MuscleEnv('point2d_6')
    far = seen.domain.sample_beyond(np.random.default_rng(5), seen.task.box)[0].tolist()
    o1, i1 = seen.reset(seed=3, options={'target': far})
    o2, i2 = plain.reset(seed=3, options={'target': far})
    c = seen.task.reachable_target
    assert np.allclose(o1, c, atol=1e-7) and np.allclose(o2, far, atol=1e-7)
    a = np.full(6, 0.3, dtype=np.float32)
    s1, s2 = seen.step(a), plain.step(a)
    assert s1[1:3] == s2[1:3] and s1[4]['distance'] == s2[4]['distance']
    assert np.allclose(s1[0], c, atol=1e-7)
    o1, _ = seen.reset(seed=4)
    o2, _ = plain.reset(seed=4)
    assert np.array_equal(o1, o2)                                 # a sampled target: inside
    seen.close()
    plain.close()
