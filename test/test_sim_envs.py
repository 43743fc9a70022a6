"""Gymnasium environments: registration, check_env, spaces, reproducibility, the static-
optimisation controller reaching targets in all four environments, a user layout without code."""
import shutil
import warnings
import pathlib

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import muscle_sim_node.envs  # noqa: F401  (registers the ids)
from muscle_sim_node.envs import MuscleEnv, make_env
from muscle_sim_node.layout import PAPER_ENVS
from muscle_sim_node.static_opt import StaticOptimizationController

REPO = pathlib.Path(__file__).resolve().parent.parent


@pytest.fixture(scope='module')
def envs():
    made = {}

    def get(name):
        if name not in made:
            made[name] = make_env(name)
        return made[name]
    yield get
    for e in made.values():
        e.close()


@pytest.mark.parametrize('name', PAPER_ENVS)
def test_check_env(name):
    env = gym.make(name)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter('error')          # no checker warnings either
            check_env(env.unwrapped)
    finally:
        env.close()


@pytest.mark.parametrize('name, n, dim', [('point2d_6', 6, 2), ('point2d_14', 14, 2),
                                          ('point2d_24', 24, 2), ('point3d_8', 8, 3)])
def test_spaces_and_info(envs, name, n, dim):
    env = envs(name)
    assert env.action_space.shape == (n,) and env.action_space.dtype == np.float32
    assert (env.action_space.low == 0).all() and (env.action_space.high == 1).all()
    assert env.observation_space.shape == (3,)
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and env.observation_space.contains(obs)
    if dim == 2:
        assert obs[1] == 0.0
    assert set(info) >= {'point_mass', 'distance', 'success', 'is_success', 'episode_index'}
    assert info['episode_index'] == 0 and info['success'] is False and info['is_success'] is False
    obs2, r, term, trunc, info = env.step(env.action_space.sample())
    assert np.array_equal(obs, obs2)                 # the observation is the target
    assert isinstance(r, float) and isinstance(term, bool) and isinstance(trunc, bool)
    assert info['distance'] == pytest.approx(np.linalg.norm(info['point_mass'] - obs), abs=1e-6)


def test_seeded_reset_is_reproducible(envs):
    env = envs('point2d_6')
    rng = np.random.default_rng(0)
    actions = rng.uniform(0, 1, (8, 6)).astype(np.float32)

    def run(seed):
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for a in actions:
            obs, r, term, trunc, info = env.step(a)
            out.append(np.concatenate([info['point_mass'], [r]]))
            if term or trunc:
                break
        return np.concatenate(out)

    first = run(42)
    run(7)
    env.reset()                                      # unseeded episodes in between
    assert np.array_equal(run(42), first)
    assert not np.array_equal(run(43)[:3], first[:3])


def test_seeded_reset_reproducible_even_when_point_mass_is_kept():
    env = make_env('point2d_6', reset_point_mass=False)
    try:
        obs, info = env.reset(seed=3)
        p0 = info['point_mass']
        env.step(np.array([1, 1, 0, 0, 0, 0], dtype=np.float32))
        _, info = env.reset()                        # unseeded: P stays
        assert not np.allclose(info['point_mass'], p0)
        _, info = env.reset(seed=3)                  # seeded: a fresh start
        assert np.allclose(info['point_mass'], p0)
    finally:
        env.close()


def test_reset_with_given_target(envs):
    env = envs('point3d_8')
    obs, _ = env.reset(options={'target': [0.01, -0.02, 0.03]})
    assert obs == pytest.approx([0.01, -0.02, 0.03])


def test_truncation_at_max_episode_steps():
    env = make_env('point2d_6', max_episode_steps=4)
    try:
        env.reset(seed=0, options={'target': [0.03, 0.0, 0.0]})
        flags = [env.step(np.zeros(6, dtype=np.float32))[2:4] for _ in range(4)]
        assert flags == [(False, False)] * 3 + [(False, True)]
    finally:
        env.close()


@pytest.mark.parametrize('name', PAPER_ENVS)
def test_static_optimisation_reaches_random_targets(envs, name):
    env = envs(name)
    ctl = StaticOptimizationController(env.layout, env.domain)
    for seed in range(4):
        obs, _ = env.reset(seed=100 + seed)
        action = ctl(obs)
        assert action.shape == env.action_space.shape and env.action_space.contains(action)
        for _ in range(env.layout.max_episode_steps):
            obs, r, term, trunc, info = env.step(action)
            if term or trunc:
                break
        assert term and info['success'] and r == 5.0
        assert info['distance'] <= env.layout.success_threshold
        # and the equilibrium itself is on the target, far inside d_thres
        for _ in range(5):
            env.task.world.advance()
        assert np.linalg.norm(env.task.world.position - env.task.target) < 1e-5


def test_user_layout_without_code(tmp_path):
    """A 10-muscle ellipse defined in YAML alone, loaded from a path: env, check_env, control."""
    path = tmp_path / 'my_ellipse.yaml'
    shutil.copy(REPO / 'config' / 'layouts' / 'example_ellipse_10.yaml', path)
    env = make_env(str(path))
    try:
        assert env.action_space.shape == (10,)
        assert env.layout.source == str(path)
        with warnings.catch_warnings():
            warnings.simplefilter('ignore')   # 'no spec' (not made by gym.make)
            check_env(env)
        ctl = StaticOptimizationController(env.layout, env.domain)
        for seed in range(3):
            obs, _ = env.reset(seed=seed)
            for _ in range(10):
                obs, r, term, trunc, info = env.step(ctl(obs))
                if term:
                    break
            assert term and info['distance'] <= 0.005
    finally:
        env.close()


def test_make_env_equals_registered(envs):
    env = gym.make('point2d_14')
    try:
        assert isinstance(env.unwrapped, MuscleEnv)
        a, _ = env.reset(seed=9)
        b, _ = envs('point2d_14').reset(seed=9)
        assert np.array_equal(a, b)
    finally:
        env.close()


def test_success_threshold_can_change_between_steps():
    env = make_env('point2d_6')
    try:
        ctl = StaticOptimizationController(env.layout, env.domain)
        obs, _ = env.reset(seed=1)
        env.set_success_threshold(1e-9)            # unreachable in one step
        assert env.success_threshold == 1e-9 and env.layout.success_threshold == 1e-9
        _, r, term, _, info = env.step(ctl(obs))
        assert not term and info['distance'] > 1e-9
        env.set_success_threshold(0.005)
        _, r, term, _, _ = env.step(ctl(obs))
        assert term and r == 5.0
        with pytest.raises(ValueError, match='success_threshold'):
            env.set_success_threshold(-1.0)
    finally:
        env.close()
