"""muscle_sim_node.goal_env.MuscleGoalEnv: the goal-conditioned view of the reaching envs for
hindsight experience replay (SB3's HerReplayBuffer). Its compute_reward is the env's own reward
(task.reward through MuscleEnv.relabel) on real and relabelled transitions; gymnasium's and
SB3's env checkers pass; SAC+HER and TD3+HER train on every env id with logging on; and the
bench's sac_her row runs end to end. No ROS."""
import importlib.util
import json
import pathlib
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import muscle_sim_node.envs  # noqa: F401  (registers the ids)
from muscle_sim_node.envs import MuscleGoalEnv
from muscle_sim_node.goal_env import PREVIOUS_POINT_MASS
from muscle_sim_node.layout import PAPER_ENVS
from muscle_sim_node.static_opt import StaticOptimizationController

torch.set_num_threads(1)
REPO = pathlib.Path(__file__).resolve().parent.parent
RESERVED = {'episode', 'final_info', 'final_obs', '_final_observation', 'final_observation',
            'terminal_observation', 'TimeLimit.truncated'}


def _static_action(env):
    ctl = StaticOptimizationController(env.unwrapped.layout)
    return np.asarray(ctl.excitation(env.unwrapped.task.target), dtype=np.float32)


def _rollout(env, episodes=6):
    """(obs, reward, terminated, info, target) of real steps: odd episodes random excitations, even
    ones the static-optimisation excitation of the target (it reaches it: success steps)."""
    out = []
    for ep in range(episodes):
        obs, info = env.reset(seed=ep)
        assert np.array_equal(info[PREVIOUS_POINT_MASS], info['point_mass'])
        a_static = _static_action(env)
        while True:
            a = env.action_space.sample() if ep % 2 else a_static
            obs, r, term, trunc, info = env.step(a)
            out.append((obs, r, term, info, env.unwrapped.task.target))
            if term or trunc:
                break
    return out


@pytest.mark.parametrize('normalize', [False, True])
@pytest.mark.parametrize('env_id', PAPER_ENVS)
def test_compute_reward_is_the_envs_reward(env_id, normalize):
    env = MuscleGoalEnv(gym.make(env_id), normalize=normalize)
    env.action_space.seed(0)
    base = env.unwrapped
    lay = base.layout
    steps = _rollout(env)
    rewards = np.array([s[1] for s in steps])
    assert (rewards == lay.success_reward).any(), 'no success step in the rollout'
    assert ((rewards > 0) & (rewards < 1)).any() and (rewards == -1).any()
    rng = np.random.default_rng(0)
    prev_obs = None
    for obs, r, term, info, target in steps:
        assert not RESERVED & set(info)
        assert set(obs) == {'observation', 'achieved_goal', 'desired_goal'}
        assert env.observation_space.contains(obs)
        ag, dg = obs['achieved_goal'], obs['desired_goal']
        assert np.allclose(env.to_env(ag), info['point_mass'], atol=1e-12)
        assert np.allclose(env.to_env(dg), target, atol=1e-12)
        # the real transition: the env's own reward and termination
        assert env.compute_reward(ag, dg, info) == r
        assert env.compute_terminated(ag, dg, info) == term
        assert term == (r == lay.success_reward)
        # 'final' relabelling: the step's own end position is a success
        assert env.compute_reward(ag, ag, info) == lay.success_reward
        assert base.relabel(info)[1] == lay.success_reward
        # any other goal: what the env's relabel hook says (NAF's hindsight)
        for goal in (env.to_env(dg) + rng.normal(0, 0.004, 3),
                     None if prev_obs is None else env.to_env(prev_obs['achieved_goal'])):
            if goal is None:
                continue
            if lay.dimension == 2:
                goal[1] = 0.0
            want = base.relabel(info, goal=goal,
                                previous_point_mass=info[PREVIOUS_POINT_MASS])[1]
            assert env.compute_reward(ag, env.from_env(goal), info) == want
        prev_obs = None if term or info['step'] >= lay.max_episode_steps else obs
    env.close()


def test_compute_reward_vectorised_shapes():
    env = MuscleGoalEnv(gym.make('point3d_8'), normalize=True)
    env.action_space.seed(1)
    steps = _rollout(env, episodes=2)
    ag = np.stack([s[0]['achieved_goal'] for s in steps])
    dg = np.stack([s[0]['desired_goal'] for s in steps])
    infos = [s[3] for s in steps]
    real = np.array([s[1] for s in steps])
    n = len(steps)
    assert n > 10
    r_list = env.compute_reward(ag, dg, infos)
    r_obj = env.compute_reward(ag, dg, np.array(infos, dtype=object))   # SB3's infos array
    assert r_list.shape == (n,) and r_list.dtype == np.float64
    assert np.array_equal(r_list, real) and np.array_equal(r_obj, real)
    assert isinstance(env.compute_reward(ag[0], dg[0], infos[0]), float)
    # one info for many goals (broadcast): the goal-independent part is the same
    one = env.compute_reward(np.repeat(ag[:1], 5, 0), dg[:5], infos[0])
    assert one.shape == (5,)
    assert one[0] == real[0]
    term = env.compute_terminated(ag, dg, infos)
    assert term.shape == (n,) and term.dtype == bool and term.sum() == (real == 5.0).sum()
    with pytest.raises(ValueError, match='info dicts'):
        env.compute_reward(ag, dg, infos[:-1])
    with pytest.raises(KeyError):            # HerReplayBuffer without copy_info_dict
        env.compute_reward(ag[:2], dg[:2], [{}, {}])
    env.close()


@pytest.mark.parametrize('env_id', PAPER_ENVS)
def test_env_checkers_pass(env_id):
    from stable_baselines3.common.env_checker import check_env as sb3_check_env
    for normalize in (False, True):
        env = MuscleGoalEnv(gym.make(env_id), normalize=normalize)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter('always')
            check_env(env)                 # gymnasium's (it rebuilds the env from its spec)
            sb3_check_env(env)             # SB3's: tests compute_reward on a batch of goals
        msgs = [str(w.message) for w in caught]
        # allowed: check_env on a wrapper (by design), SB3's advice on the [0, 1] action box
        other = [m for m in msgs if 'different from the unwrapped' not in m
                 and 'symmetric and normalized Box action space' not in m]
        assert not other, other
        env.close()


def test_tracking_envs_are_refused():
    env = gym.make('point2d_6_track')
    with pytest.raises(TypeError, match='reaching muscle env'):
        MuscleGoalEnv(env)
    env.close()


def test_success_terminates_through_the_wrapper():
    env = MuscleGoalEnv(gym.make('point2d_6'))
    env.reset(seed=3)
    obs, r, term, trunc, info = env.step(_static_action(env))
    assert term and not trunc and info['is_success'] and r == env.unwrapped.layout.success_reward
    assert np.linalg.norm(obs['achieved_goal'] - obs['desired_goal']) <= \
        env.unwrapped.layout.success_threshold
    env.close()


@pytest.mark.parametrize('env_id, algo', [('point2d_6', 'SAC'), ('point2d_6', 'TD3'),
                                           ('point3d_8', 'SAC')])   # both algorithms; 2D, 3D
def test_sb3_her_trains_with_logging(env_id, algo, tmp_path, monkeypatch):
    sb3 = pytest.importorskip('stable_baselines3')
    from stable_baselines3 import HerReplayBuffer
    monkeypatch.setenv('SB3_LOGDIR', str(tmp_path))   # SB3's logger makes a folder per run
    env = MuscleGoalEnv(gym.make(env_id, max_episode_steps=25), normalize=True)
    model = getattr(sb3, algo)(
        'MultiInputPolicy', env, learning_starts=50, batch_size=32, seed=0, device='cpu',
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs={'n_sampled_goal': 5, 'goal_selection_strategy': 'future',
                              'copy_info_dict': True},
        policy_kwargs={'net_arch': [16, 16]}, verbose=0)
    model.learn(250, log_interval=1)
    assert model.num_timesteps == 250
    assert len(model.ep_info_buffer) >= 5 and {'r', 'l', 't'} <= set(model.ep_info_buffer[0])
    assert len(model.ep_success_buffer) == len(model.ep_info_buffer)
    # a relabelled batch: rewards are the paper's values, computed from the stored infos
    batch = model.replay_buffer.sample(64)
    r = batch.rewards.numpy().ravel()
    lay = env.unwrapped.layout
    ok = (r == -1) | (r == lay.success_reward) | ((r > 0) & (r <= 1))
    assert ok.all(), r[~ok]
    assert (r == lay.success_reward).any()     # 'future' includes the step's own end position
    env.close()


def _load_bench():
    spec = importlib.util.spec_from_file_location('bench_naf_paper',
                                                  REPO / 'bench' / 'bench_naf_paper.py')
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_bench_her_policy_sees_the_target_only():
    """--her-input goal: actions depend on desired_goal alone (NAF's input); closed_loop:
    on the point-mass position too."""
    pytest.importorskip('stable_baselines3')
    import stable_baselines3 as sb3
    bench = _load_bench()
    env = MuscleGoalEnv(gym.make('point2d_6'), normalize=True)
    obs, _ = env.reset(seed=0)
    moved = dict(obs, observation=obs['observation'] + 0.5,
                 achieved_goal=obs['achieved_goal'] + 0.5)
    for name, keys in bench.HER_INPUTS.items():
        model = sb3.TD3('MultiInputPolicy', env, seed=0, device='cpu', learning_starts=10,
                        policy_kwargs={'features_extractor_class': bench._goal_extractor(keys),
                                       'net_arch': [16, 16]})
        a0 = model.predict(obs, deterministic=True)[0]
        a1 = model.predict(moved, deterministic=True)[0]
        assert np.array_equal(a0, a1) == (name == 'goal'), name
    env.close()


def test_bench_sac_her_row(tmp_path):
    pytest.importorskip('stable_baselines3')
    bench = _load_bench()
    out = tmp_path / 'res.json'
    argv = sys.argv
    sys.argv = ['bench_naf_paper.py', '--algo', 'sac_her', '--env', 'point2d_6', '--steps',
                '400', '--eval-every', '300', '--quick-episodes', '2', '--eval-episodes', '3',
                '--out', str(out)]
    try:
        bench.main()
    finally:
        sys.argv = argv
    res = json.loads(out.read_text())
    assert res['algo'] == 'sac_her' and res['steps'] == 400
    assert res['her'] == {'n_sampled_goal': 5, 'goal_selection_strategy': 'future',
                          'policy_input': ['desired_goal']}
    assert res['final']['n'] == 3 and res['final']['metric'] == 'distance'
    assert [c['steps'] for c in res['curve']] == [300, 400]
    assert res['train_steps_per_s'] > 0
