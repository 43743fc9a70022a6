"""arm2d_6_track: the hand follows a trajectory (muscle_sim_node/skeleton/tracking.py), on real
PyBullet; its workspace, start at rest, reward, the train and track CLIs on it."""
import json
import math
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import muscle_sim_node.envs  # noqa: F401  (registers arm2d_6_track too)
from muscle_sim_node.layout import observation_box
from muscle_sim_node.skeleton.static_opt import IKError, inverse_kinematics
from muscle_sim_node.skeleton.tracking import (ARM_ERROR_BOX, ARM_REWARD_SCALE,
                                             ArmTrackingEnv, tracking_model)
from muscle_sim_node.tracking import tracking_reward
from muscle_sim_node.trajectories import TrajectoryError, circle
from naf_agent_node.config import TRACK_CONFIG_PATH, load_agent_config
from naf_agent_node.envutil import default_config_for, make_agent_env


@pytest.fixture(scope='module')
def env():
    e = gym.make('arm2d_6_track')
    yield e
    e.close()


def test_env_id_registered_checked_and_given_the_tracking_config(env):
    check_env(gym.make('arm2d_6_track').unwrapped, skip_render_check=True)
    assert gym.spec('arm2d_6_track').entry_point == \
        'muscle_sim_node.skeleton.tracking:ArmTrackingEnv'
    assert default_config_for('arm2d_6_track') == TRACK_CONFIG_PATH
    assert default_config_for('arm2d_6') is None
    cfg = load_agent_config(TRACK_CONFIG_PATH)
    agent_env = make_agent_env('arm2d_6_track', cfg)
    u = agent_env.unwrapped
    assert u.components == tuple(cfg.observation) and u.lookahead == cfg.lookahead
    # errors (6 x 3), the hand, its velocity, 6 activations
    assert agent_env.observation_space.shape == (3 * (cfg.lookahead + 1) + 3 + 3 + 6,)
    assert cfg.observation[0] == 'errors'       # an arm's errors are seen to +-10 cm
    np.testing.assert_allclose(agent_env.observation_space.high[:3], ARM_ERROR_BOX)
    agent_env.close()


def test_tracking_model_period_substep_and_activation_dynamics():
    m = tracking_model('arm2d_6')
    assert m.control_period == pytest.approx(0.01) and m.substep == pytest.approx(0.005)
    assert m.activation_dynamics == pytest.approx((0.01, 0.04))
    assert tracking_model('arm2d_6', 0.0125).substep == pytest.approx(0.0125)
    assert tracking_model('arm2d_6', activation_dynamics=False).activation_dynamics is None


def test_workspace_matches_inverse_kinematics(env):
    task = env.unwrapped.task
    ws, model = task.domain, task.model
    rng = np.random.default_rng(0)
    lo, hi = observation_box(task.hands, 2)
    pts = rng.uniform(lo, hi, (300, 3))
    pts[:, 1] = 0.0
    q, ok = ws.angles(pts)
    assert 30 < ok.sum() < 290                      # the sample straddles the edge
    for p, qi, inside in zip(pts, q, ok):
        try:
            qk = inverse_kinematics(model, p, task.world.paths)
            expect = bool(np.all(qk >= model.workspace[:, 0] - 1e-9) and
                          np.all(qk <= model.workspace[:, 1] + 1e-9))
        except IKError:
            expect = False
        if inside:
            np.testing.assert_allclose(task.world.kin.hand(qi), p, atol=1e-9)
        # a point may be inside through the other IK branch than inverse_kinematics chose
        assert inside or not expect
    assert ws.contains(ws.rest) and not ws.contains(ws.rest + [0.0, 0.01, 0.0])
    np.testing.assert_allclose(ws.contains(ws.sample(rng, 50)), True)


def test_reset_starts_at_rest_on_the_first_point_and_holds_there(env):
    u = env.unwrapped
    obs, info = env.reset(options={'trajectory': 'circle:radius=0.05,lap=2'})
    assert obs.shape == env.observation_space.shape
    assert info['distance'] < 1e-9 and np.linalg.norm(info['velocity']) < 1e-12
    start = info['point_mass'].copy()
    a = info['excitation'].astype(np.float32)          # the static-optimisation hold
    for _ in range(50):                                 # 0.5 s: the hand stays put
        obs, r, term, trunc, info = env.step(a)
        assert not term and not trunc
        assert r == pytest.approx(tracking_reward(info['distance'], ARM_REWARD_SCALE))
    assert np.linalg.norm(info['point_mass'] - start) < 1e-4
    k = 0
    while not trunc:
        obs, r, term, trunc, info = env.step(env.action_space.sample())
        k += 1
    assert 50 + k == u.task.num_steps == round(u.task.reference.duration / 0.01)


def test_random_curves_stay_in_the_workspace(env):
    for seed in range(5):
        env.reset(seed=seed)
        t = env.unwrapped.task
        assert np.all(t.domain.contains(t.targets))
        assert np.ptp(t.targets, axis=0).max() > 0.005


def test_trajectories_outside_the_workspace_are_refused(env):
    u = env.unwrapped
    far = circle(radius=0.05, lap=1.0, centre=u.task.domain.rest + [0.5, 0.0, 0.0])
    with pytest.raises(TrajectoryError, match='outside the motion domain'):
        env.reset(options={'trajectory': far})
    behind = circle(radius=0.02, lap=1.0, centre=[0.0, 0.0, 0.0])   # at the shoulder
    with pytest.raises(TrajectoryError):
        env.reset(options={'trajectory': behind})


def test_track_cli_on_the_arm(tmp_path):
    out = tmp_path / 'so'
    cmd = [sys.executable, '-m', 'naf_agent_node.track', '--env', 'arm2d_6_track',
           '--baseline', 'static_opt', '--trajectory', 'circle:radius=0.03,lap=1', '--out', str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    s = json.loads((out / 'summary.json').read_text())
    assert s['method'] == 'static_opt' and s['steps'] == 110 and math.isfinite(s['rmse'])
    assert s['muscles'][0] == 'shoulder_flexor'
    assert (out / 'track.csv').read_text().splitlines()[0].startswith('t,target_x')
    bad = subprocess.run(cmd[:5] + ['--baseline', 'cmc'] + cmd[7:], capture_output=True,
                         text=True, timeout=300)
    assert bad.returncode == 2
    assert bad.stderr.strip() == "track: error: --baseline cmc: env 'arm2d_6_track' has only " \
        'static_opt'


def test_trains_and_evaluates_from_the_cli(tmp_path):
    run = tmp_path / 'run'
    r = subprocess.run([sys.executable, '-m', 'naf_agent_node.train', '--env', 'arm2d_6_track',
                        '--steps', '600', '--eval-episodes', '1', '--run-dir', str(run), '--quiet',
                        '--no-plots'], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    out = json.loads((run / 'eval.json').read_text())
    assert out['eval']['metric'] == 'tracking' and out['eval']['steps'] == 400
    cfg = json.loads((run / 'config.json').read_text())
    assert cfg['config']['observation'] == list(load_agent_config(TRACK_CONFIG_PATH).observation)


def test_arm_tracking_env_rejects_unknown_components():
    with pytest.raises(ValueError, match='unknown component'):
        ArmTrackingEnv(observation=['hand_only'])


def test_the_ros_stack_refuses_a_skeleton_tracking_id_in_one_line(tmp_path):
    from ros_helpers import executable, ros_env
    r = subprocess.run([executable('muscle_naf_bringup'), 'train', '--env', 'arm2d_6_track',
                        '--steps', '10', '--run-dir', str(tmp_path / 'run')], env=ros_env(),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.count('\n') == 1
    assert 'runs in-process only' in r.stderr
