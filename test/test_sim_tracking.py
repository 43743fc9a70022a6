"""Activation dynamics (exact integration, time constants, inverse, the layout key, paper layouts
unchanged) and the tracking task / Gymnasium envs (check_env, start at rest on the
first point, P never reset along the way, episode length, observation layout, reward)."""
import json
import pathlib
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from scipy.integrate import solve_ivp

import muscle_sim_node.envs  # noqa: F401  (registers the ids)
from muscle_sim_node.activation import ActivationDynamics
from muscle_sim_node.layout import PAPER_ENVS, LayoutError, layout_from_dict, load_layout
from muscle_sim_node.physics import MuscleWorld
from muscle_sim_node.task import EpisodeDoneError, MuscleTask
from muscle_sim_node.tracking import (REWARD_SCALE, TrackingEnv, TrackingTask, tracking_layout,
                                      tracking_reward)
from muscle_sim_node.trajectories import Trajectory, TrajectoryError, circle

DYN = ActivationDynamics(0.01, 0.04)


# --- activation dynamics ------------------------------------------------------------------
def test_exact_integration_against_the_ode():
    rng = np.random.default_rng(0)
    a0, u = rng.uniform(0, 1, 30), rng.uniform(0, 1, 30)
    a0[:3], u[:3] = (0.0, 1.0, 0.4), (1.0, 0.0, 0.4)
    for dt in (1e-4, 0.005, 0.01, 0.1, 1.0):
        ref = [solve_ivp(lambda t, y, ui=ui: DYN.derivative(ui, y), (0, dt), [ai], method='DOP853',
                         rtol=1e-12, atol=1e-14).y[0, -1] for ai, ui in zip(a0, u)]
        assert np.abs(DYN.step(a0, u, dt) - ref).max() < 1e-11, dt
    two = DYN.step(DYN.step(a0, u, 0.003), u, 0.007)            # exact: steps compose
    assert np.allclose(two, DYN.step(a0, u, 0.01), atol=1e-14)
    out = DYN.step(a0, u, 0.01)
    assert np.all((out >= np.minimum(a0, u) - 1e-15) & (out <= np.maximum(a0, u) + 1e-15))


def test_step_response_time_constants():
    """Small steps from a: 63.2 % of the way after tau_act (0.5 + 1.5 a) rising and after
    tau_deact / (0.5 + 1.5 a) falling: 5 / 20 ms rising, 80 / 20 ms falling at a = 0 / 1."""
    for a, up, tau in ((0.0, True, 0.005), (1.0, False, 0.02), (0.0, False, 0.08),
                       (1.0, True, 0.02), (0.5, True, 0.0125), (0.5, False, 0.032)):
        eps = 1e-6
        a0, u = (a, a + eps) if up else (a, a - eps)
        if a0 == 0.0 and not up:
            a0, u = eps, 0.0
        if a0 == 1.0 and up:
            a0, u = 1.0 - eps, 1.0
        frac = (DYN.step(a0, u, tau) - a0) / (u - a0)
        assert frac == pytest.approx(1 - np.exp(-1), abs=2e-4), (a, up)
    full = DYN.step(0.0, 1.0, np.array([0.005, 0.01, 0.03]))      # full step: slower than 5 ms
    assert 0.3 < full[0] < 0.632 and full[2] > 0.8
    assert DYN.time_constant(1.0, 0.0) == pytest.approx(0.005)
    assert DYN.time_constant(0.0, 1.0) == pytest.approx(0.02)


def test_excitation_for_inverts_one_step_and_clamps():
    rng = np.random.default_rng(1)
    a0, u = rng.uniform(0, 1, 50), rng.uniform(0, 1, 50)
    a1 = DYN.step(a0, u, 0.01)
    assert np.abs(DYN.excitation_for(a0, a1, 0.01) - u).max() < 1e-12
    lo, hi = DYN.reachable(a0, 0.01)
    assert np.array_equal(DYN.excitation_for(a0, hi + 0.1, 0.01) > 1 - 1e-12, np.ones(50, bool))
    assert np.all(DYN.excitation_for(a0, lo - 0.1, 0.01) < 1e-12)
    with pytest.raises(ValueError):
        ActivationDynamics(0.0, 0.04)


def test_layout_key():
    base = {'dimension': 2, 'anchors': {'ring': {'count': 6, 'radius': 0.1}}}
    assert layout_from_dict(base).activation_dynamics is None
    assert layout_from_dict({**base, 'activation_dynamics': False}).activation_dynamics is None
    on = layout_from_dict({**base, 'activation_dynamics': True})
    assert on.activation_dynamics == (0.01, 0.04)
    lay = layout_from_dict({**base, 'activation_dynamics': {'tau_act': 0.015}})
    assert lay.activation_dynamics == (0.015, 0.04)
    assert lay.digest == layout_from_dict(base).digest             # same statics, same domain
    for bad, field in (({'tau_act': -1}, 'activation_dynamics.tau_act'),
                       ({'tau_deact': 'x'}, 'activation_dynamics.tau_deact'),
                       ({'tau': 0.01}, 'activation_dynamics.tau'), (3, 'activation_dynamics')):
        with pytest.raises(LayoutError) as info:
            layout_from_dict({**base, 'activation_dynamics': bad}, source='f.yaml')
        assert info.value.field == field and str(info.value).startswith('f.yaml')
    lay = load_layout('point2d_6', activation_dynamics={'tau_act': 0.02, 'tau_deact': 0.05})
    assert lay.activation_dynamics == (0.02, 0.05)
    assert load_layout('point2d_6').activation_dynamics is None


#: Moments (sums, sums of squares, step-weighted sums) of two 25-step random-excitation
#: episodes per paper layout (positions, forces, rewards, distances), then the final velocity
#: and energy: the paper layouts' physics as it was before activation dynamics existed.
#: Compared to 1e-9, not bit for bit: numpy's BLAS picks its kernels by CPU, and they differ
#: in the last bits.
REFERENCE = pathlib.Path(__file__).with_name('data') / 'paper_layout_episodes.json'


def _moments(name, **overrides):
    task = MuscleTask(load_layout(name, **overrides), seed=0)
    rng, rows = np.random.default_rng(1), []
    for _ in range(2):
        r = task.reset()
        for _ in range(25):
            if r.done:
                r = task.reset()
            r = task.step(rng.uniform(0, 1, task.num_muscles))
            rows.append(np.concatenate([r.point_mass, r.muscle_force, [r.reward, r.distance]]))
    if not task.layout.activation_dynamics:
        assert np.array_equal(r.activation, r.excitation)    # off: activation = excitation
    x = np.array(rows)
    out = np.concatenate([x.sum(0), (x ** 2).sum(0), np.arange(len(x)) @ x,
                          task.world.velocity, [task.world.energy()]])
    task.close()
    return out


@pytest.mark.parametrize('name', PAPER_ENVS)
def test_paper_layouts_unchanged_with_activation_off(name):
    got = _moments(name)
    assert np.array_equal(got, _moments(name, activation_dynamics=False))
    reference = np.array(json.loads(REFERENCE.read_text())[name])
    assert np.allclose(got, reference, rtol=1e-9, atol=1e-9)
    # the comparison sees a change of the physics: activation dynamics on
    assert not np.allclose(_moments(name, activation_dynamics=True), reference,
                           rtol=1e-3, atol=1e-3)


def test_activation_on_forces_from_activations():
    lay = load_layout('point2d_6', activation_dynamics=True, control_period=0.01)
    w = MuscleWorld(lay)
    u = np.full(6, 0.8)
    w.set_excitation(u)
    assert np.array_equal(w.activation, np.zeros(6))            # nothing yet
    f0 = w.muscle_forces()
    w.advance()
    a1 = DYN.step(np.zeros(6), u, w.substep)
    assert np.allclose(w.activation, a1, atol=1e-15)
    lengths = w.muscle_lengths()
    assert np.allclose(w.muscle_forces(), w.muscles.tension(lengths, a1), atol=1e-12)
    assert np.all(w.muscle_forces() > f0)
    w.set_activation(np.full(6, 0.3))
    assert np.allclose(w.muscle_forces(), w.muscles.tension(lengths, np.full(6, 0.3)))
    w.close()
    task = MuscleTask(lay, seed=0)
    r0 = task.reset()
    assert np.array_equal(r0.activation, np.zeros(6))
    r1 = task.step(np.ones(6))
    assert np.all((r1.activation > 0) & (r1.activation < 1))
    assert np.array_equal(r1.excitation, np.ones(6))
    task.close()


# --- tracking --------------------------------------------------------------------------------
@pytest.fixture(scope='module')
def task():
    t = TrackingTask('point2d_6', seed=0)
    yield t
    t.close()


@pytest.mark.parametrize('name', PAPER_ENVS)
def test_tracking_envs_pass_check_env(name):
    env = gym.make(f'{name}_track')
    try:
        with warnings.catch_warnings():
            warnings.simplefilter('error')
            check_env(env.unwrapped)
        u = env.unwrapped
        n = u.layout.num_muscles
        assert u.layout.control_period == 0.01 and u.layout.activation_dynamics == (0.01, 0.04)
        assert env.observation_space.shape == (3 * (5 + 2) + 3 + n,)
        assert env.action_space.shape == (n,)
    finally:
        env.close()
    assert load_layout(name).activation_dynamics is None          # the paper ids stay off


def test_starts_at_rest_on_the_first_point_and_holds(task):
    traj = circle(0.02, 1.0, laps=1, centre=task.domain.rest)
    r = task.reset(traj)
    assert r.distance == 0.0 and np.array_equal(r.point_mass, traj.positions[0])
    assert np.array_equal(r.velocity, np.zeros(3)) and np.array_equal(r.activation, r.excitation)
    held = r.excitation
    drift = max(np.linalg.norm(task.step(held).point_mass - traj.positions[0]) for _ in range(50))
    assert drift < 1e-7                                           # no start-up jump


def test_episode_length_truncation_and_no_reset_along_the_way(task, monkeypatch):
    traj = circle(0.02, 0.5, laps=2, centre=task.domain.rest)    # 1.1 s: 110 steps
    calls = []
    real = task.world.reset_state
    monkeypatch.setattr(task.world, 'reset_state', lambda *a, **k: (calls.append(1), real(*a, **k)))
    r = task.reset(traj)
    steps, path = 0, [r.point_mass]
    rng = np.random.default_rng(0)
    while not r.truncated:
        r = task.step(rng.uniform(0.0, 0.3, 6))
        steps += 1
        assert not r.terminal and r.truncated == (steps == 110)
        assert r.time == pytest.approx(steps * 0.01)
        assert np.array_equal(r.target, task.targets[steps])
        assert r.reward == tracking_reward(r.distance) == -r.distance / REWARD_SCALE
        path.append(r.point_mass)
    assert steps == task.num_steps == 110 and calls == [1]
    assert np.linalg.norm(np.diff(path, axis=0), axis=1).max() < 0.01   # continuous: no jumps
    with pytest.raises(EpisodeDoneError):
        task.step(np.zeros(6))


def test_trajectory_inputs(task):
    r = task.reset('figure8:size=0.015,lap=1')
    assert task.num_steps == 110 and r.distance == 0.0
    t = np.linspace(0, 0.5, 11)
    off = Trajectory(t, np.stack([t * 0, t * 0 + 0.01, t * 0], 1))
    with pytest.raises(TrajectoryError, match='2D'):
        task.reset(off)
    far = Trajectory(t, np.stack([t * 0 + 0.09, t * 0, t * 0], 1))  # outside: start projected
    r = task.reset(far)
    assert task.domain.contains(r.point_mass) and r.distance > 0.04
    with pytest.raises(TypeError):
        task.reset(42)


def test_env_observation_layout_info_and_seeding():
    env = TrackingEnv('point2d_6', lookahead=3)
    obs, info = env.reset(seed=7)
    n = 6
    assert obs.shape == (3 * 5 + 3 + n,) and env.observation_space.contains(obs)
    targets = env.task.upcoming(4)
    assert np.allclose(obs[:12], targets.ravel(), atol=1e-7)
    assert np.allclose(obs[:3], info['target'])
    assert np.allclose(obs[12:15], info['point_mass']) and np.allclose(obs[15:18], 0.0)
    assert np.allclose(obs[18:], info['activations'], atol=1e-7)
    assert set(info) == {'target', 'point_mass', 'velocity', 'distance', 'activations',
                         'excitation', 'muscle_force', 'step', 'time'}
    obs1, rew, term, trunc, info1 = env.step(info['activations'])
    assert np.allclose(obs1[:3], env.task.targets[1]) and info1['step'] == 1 and not term
    assert rew == pytest.approx(-info1['distance'] / REWARD_SCALE)
    again, _ = env.reset(seed=7)
    assert np.array_equal(obs, again)
    other, _ = env.reset(seed=8)
    assert not np.array_equal(obs, other)
    c = circle(0.01, 1.0, centre=env.domain.rest)
    obs, info = env.reset(options={'trajectory': c})
    assert np.array_equal(info['target'], c.positions[0]) and env.task.num_steps == 110
    env.close()
    with pytest.raises(ValueError):
        TrackingEnv('point2d_6', lookahead=-1)


def test_tracking_layout_options():
    assert tracking_layout('point2d_6', activation_dynamics=False).activation_dynamics is None
    lay = tracking_layout('point2d_6', 0.02, (0.015, 0.05), substep=0.005)
    assert lay.control_period == 0.02 and lay.substep == 0.005
    assert lay.activation_dynamics == (0.015, 0.05)


def test_trajectory_from_points_and_steering(task):
    rest = task.domain.rest
    pts = [rest, rest + [0.001, 0, 0], rest + [0.002, 0, 0]]
    traj = task.trajectory_from_points(pts)
    np.testing.assert_allclose(traj.t, [0.0, task.period, 2 * task.period])
    for bad, match in (([rest], 'at least 2'), ([rest, [np.nan, 0, 0]], 'non-finite'),
                       ([rest, rest + [0.2, 0, 0]], 'outside')):
        with pytest.raises(TrajectoryError, match=match):
            task.trajectory_from_points(bad)
    task.reset(traj)
    goal = rest + np.array([0.003, 0.0, 0.001])
    for _ in range(40):                  # a live target stream outlasts the given trajectory
        task.steer(goal)
        r = task.step(np.full(task.num_muscles, 0.2))
        assert not r.truncated and np.array_equal(task.targets[task.step_index], goal)
