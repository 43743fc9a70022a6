"""The arm2d_6 Gymnasium env and the static-optimisation baseline, on real PyBullet."""
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import muscle_sim_node.envs  # noqa: F401  (registers arm2d_6 too)
from muscle_sim_node.skeleton.env import ArmEnv
from muscle_sim_node.skeleton.model import load_model
from muscle_sim_node.skeleton.static_opt import (ArmStaticOptimization, IKError, hold_error,
                                                 inverse_kinematics)
from muscle_sim_node.skeleton.world import SkeletonWorld
from muscle_sim_node.task import MIN_DECREASE, EpisodeDoneError, reward

INFO_KEYS = {'point_mass', 'hand', 'distance', 'success', 'is_success', 'episode_index', 'step',
             'muscle_force', 'joint_angles', 'episode_time'}


@pytest.fixture
def env():
    e = gym.make('arm2d_6')
    yield e
    e.close()


def test_registered_by_importing_envs():
    code = ('import gymnasium as gym, muscle_sim_node.envs; '
            'print(gym.spec("arm2d_6").entry_point)')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == 'muscle_sim_node.skeleton.env:ArmEnv'


def test_passes_gymnasium_env_checker(env):
    check_env(env.unwrapped, skip_render_check=True)


def test_spaces_reset_and_step(env):
    assert env.action_space.shape == (6,) and env.action_space.dtype == np.float32
    assert env.observation_space.shape == (3,)
    assert np.all(env.action_space.low == 0) and np.all(env.action_space.high == 1)
    obs, info = env.reset(seed=1)
    assert set(info) == INFO_KEYS and info['step'] == 0 and info['episode_index'] == 0
    assert obs[1] == 0.0 and env.observation_space.contains(obs)
    assert np.allclose(obs, env.unwrapped.task.target, atol=1e-6)
    assert info['joint_angles'] == pytest.approx([0.7136, 1.6967], abs=1e-4)    # rest
    obs2, r, term, trunc, info = env.step(env.action_space.sample())
    assert np.array_equal(obs, obs2) and r in (-1.0, 1.0) and not trunc
    assert info['step'] == 1 and info['episode_time'] == pytest.approx(0.02)
    assert info['muscle_force'].shape == (6,) and info['joint_angles'].shape == (2,)
    assert info['hand'][1] == 0.0 and np.array_equal(info['hand'], info['point_mass'])
    assert info['distance'] == pytest.approx(np.linalg.norm(info['hand'] - obs), abs=1e-6)
    assert env.unwrapped.success_threshold == 0.005


def test_truncation_and_done_episode():
    env = ArmEnv('arm2d_6', max_episode_steps=3)     # the model's own limit, not a TimeLimit
    env.reset(seed=0)
    for k in range(3):
        _, _, term, trunc, info = env.step(np.zeros(6, np.float32))
    assert trunc and not term and info['step'] == 3
    with pytest.raises(EpisodeDoneError):
        env.step(np.zeros(6, np.float32))
    env.close()


def test_reproducible_with_seed():
    runs = []
    for _ in range(2):
        env = gym.make('arm2d_6')
        obs, _ = env.reset(seed=42)
        env.action_space.seed(7)
        trace = [obs]
        for k in range(30):
            obs, r, term, trunc, info = env.step(env.action_space.sample())
            trace += [obs, r, info['hand'], info['muscle_force']]
            if term or trunc:
                obs, _ = env.reset()
                trace.append(obs)
        runs.append(trace)
        env.close()
    for a, b in zip(*runs):
        assert np.array_equal(np.asarray(a), np.asarray(b))


def test_relabel_is_the_point_mass_envs_rule(env):
    obs, info = env.reset(seed=3)
    before = info['point_mass']
    _, _, _, _, info = env.step(np.full(6, 0.3, np.float32))
    obs_h, r, term = env.unwrapped.relabel(info)
    assert np.allclose(obs_h, info['hand']) and r == 5.0 and term
    goal = before + np.array([0.1, 0.0, 0.0])
    _, r2, term2 = env.unwrapped.relabel(info, goal=goal, previous_point_mass=before)
    expected = reward(np.linalg.norm(before - goal), np.linalg.norm(info['hand'] - goal), 1,
                      0.005, 5.0, MIN_DECREASE)
    assert (r2, term2) == expected


def test_static_optimisation_reaches_and_succeeds():
    env = ArmEnv('arm2d_6', max_episode_steps=400)
    ctl = ArmStaticOptimization(env.model)
    obs, _ = env.reset(seed=11)
    action = ctl(obs)
    assert env.action_space.contains(action)
    for _ in range(400):
        obs, r, term, trunc, info = env.step(action)
        if term or trunc:
            break
    assert term and info['success'] and info['is_success'] and r == 5.0
    assert info['distance'] <= 0.005
    env.close()


def test_static_optimisation_holds_the_hand_within_a_millimetre():
    model = load_model('arm2d_6')
    world = SkeletonWorld(model)
    ctl = ArmStaticOptimization(model)
    try:
        ws = model.workspace
        corners = [[ws[0, 0], ws[1, 0]], [ws[0, 1], ws[1, 1]], [ws[0, 0], ws[1, 1]],
                   [ws[0, 1], ws[1, 0]], ws.mean(axis=1)]
        for q in corners:
            target = world.kin.hand(q)
            sol = ctl.solve(target)
            assert sol.method == 'slsqp' and sol.residual < 1e-9
            assert np.allclose(sol.posture, q, atol=1e-9)            # IK
            assert np.all(sol.excitation < 0.75)                      # below 1
            err = hold_error(world, ctl, target, seconds=12.0)
            assert err < 1e-3, (q, err)
    finally:
        world.close()


def test_stability_margin_of_the_static_solution():
    """Plain minimum effort (margin 0) is stable on its own (constant moment arms: the
    stiffness is the muscles' springs' only, positive) but soft (the arm creeps to the target
    for over 10 s); the default margin asks for stiffness >= 2 N m/rad."""
    model = load_model('arm2d_6')
    plain = ArmStaticOptimization(model, stability_margin=0.0)
    stable = ArmStaticOptimization(model)
    ws = model.workspace
    worst_plain = np.inf
    for q in (np.array([a, b]) for a in np.linspace(*ws[0], 4) for b in np.linspace(*ws[1], 4)):
        a0 = plain.solve_posture(q).excitation
        worst_plain = min(worst_plain, np.linalg.eigvalsh(plain.stiffness(q, a0))[0])
        a1 = stable.solve_posture(q).excitation
        assert np.linalg.eigvalsh(stable.stiffness(q, a1))[0] >= 2.0 - 1e-6
        g, b = stable.constraint(q)
        assert np.allclose(g @ a1, b, atol=1e-9) and np.allclose(g @ a0, b, atol=1e-9)
        assert a1 @ a1 >= a0 @ a0 - 1e-12          # stability costs effort
    assert 0.0 < worst_plain < 0.5


def test_inverse_kinematics_and_its_errors():
    model = load_model('arm2d_6')
    world = SkeletonWorld(model)
    try:
        rng = np.random.default_rng(0)
        for _ in range(10):
            q = rng.uniform(model.limits[:, 0] + 0.01, model.limits[:, 1] - 0.01)
            assert inverse_kinematics(model, world.kin.hand(q)) == pytest.approx(q, abs=1e-9)
        with pytest.raises(IKError, match='out of reach'):
            inverse_kinematics(model, [1.0, 0.0, 0.0])
        with pytest.raises(IKError, match='limits'):
            inverse_kinematics(model, world.kin.hand([-1.2, 1.0]))    # shoulder < -0.5
    finally:
        world.close()


def test_zero_excitation_leaves_the_arm_at_rest(env):
    env.reset(seed=0)
    for _ in range(50):
        _, r, _, _, info = env.step(np.zeros(6, np.float32))
    assert info['joint_angles'] == pytest.approx([0.7136, 1.6967], abs=1e-4)
    assert r == -1.0                   # no progress: the paper's rule (with MIN_DECREASE)


def test_activation_dynamics_option():
    env = ArmEnv('arm2d_6', activation_dynamics=True)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.ones(6, np.float32))
    act = env.task.world.activation
    assert np.all((act > 0.5) & (act < 1.0))                      # 20 ms of a 5-20 ms rise
    env.close()


# --- muscle damping: the activation-dependent term (muscles.py activation_damping) ------------
def _with_law(**law):
    """arm2d_6 with its muscle_defaults changed (the rest of the file as shipped)."""
    from muscle_sim_node.skeleton.model import model_from_dict
    raw = load_model('arm2d_6').raw
    return model_from_dict({**raw, 'muscle_defaults': {**raw['muscle_defaults'], **law}})


def test_arm2d_6_uses_the_activation_damping():
    m = load_model('arm2d_6')
    assert m.muscles.activation_damping == pytest.approx([3.0] * 6)
    assert m.muscles.damping == pytest.approx([100.0] * 6)
    with pytest.raises(ValueError, match='activation_damping'):
        _with_law(activation_damping=-1.0)


def test_joint_torques_use_the_activation_damping():
    """The substep's joint torques are r^T T with T = elastic + (d_m + d_a F_max (a + p_f))
    dL/dt: against the muscle law evaluated by hand, and different from d_m alone."""
    world = SkeletonWorld(load_model('arm2d_6'))
    try:
        from muscle_sim_node.muscles import ConstantExcitationKernel
        ms = world.muscles
        q, qd = np.array([0.6, 1.2]), np.array([0.8, -1.1])
        a = np.array([0.9, 0.1, 0.5, 0.0, 0.3, 0.7])
        length, _, r, _, _ = world.paths.evaluate(q)
        rate = -(r @ qd)                                       # dL/dt = -r qd
        f = ms.params.max_force
        c = 100.0 + 3.0 * f * (a + 0.05)
        alpha, beta = ms.static_coefficients(length)
        expected = r.T @ (alpha * a + beta + c * rate)
        tau = world._torques(q, qd, ConstantExcitationKernel(ms, a))
        assert tau == pytest.approx(expected, rel=1e-9, abs=1e-9)
        plain = r.T @ (alpha * a + beta + 100.0 * rate)
        assert np.max(np.abs(tau - plain)) > 0.5                # N m: the term matters
        world.reset_state(q, qd)
        world.set_excitation(a)
        assert world.muscle_forces() == pytest.approx(alpha * a + beta + c * rate, rel=1e-9)
    finally:
        world.close()


def _motion_in_the_last_second(model, excitations):
    """mm the hand moves in the last 1 s of an episode's held excitation, per excitation."""
    env = ArmEnv(model)
    out = []
    try:
        last = int(round(1.0 / model.control_period))
        for u in excitations:
            env.reset(seed=0)
            path = [env.step(u)[4]['hand'] for _ in range(model.max_episode_steps)]
            path = np.asarray(path[-last:])
            out.append(np.max(np.linalg.norm(path - path[-1], axis=1)) * 1e3)
    finally:
        env.close()
    return np.asarray(out)


def test_activation_damping_settles_held_excitations():
    """The reason for the term: the constant damping this model had (600 N s/m, no
    activation term) leaves some held random excitations creeping after 4 s; the shipped
    law settles more of them, and moves less in the last second at the median."""
    excitations = np.random.default_rng(0).uniform(0, 1, (12, 6)).astype(np.float32)
    shipped = _motion_in_the_last_second(load_model('arm2d_6'), excitations)
    constant = _motion_in_the_last_second(_with_law(damping=600.0, activation_damping=0.0),
                                          excitations)
    assert np.sum(shipped < 0.1) > np.sum(constant < 0.1)
    assert np.median(shipped) < np.median(constant)
