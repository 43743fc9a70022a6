"""Our envs under the Gymnasium / Stable-Baselines3 tooling: check_env, vector envs with
autoreset, SB3 SAC learning with logging on; no reserved info key misused."""
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import muscle_sim_node.envs  # noqa: F401  (registers the ids)
from muscle_sim_node.layout import PAPER_ENVS

sb3 = pytest.importorskip('stable_baselines3')

torch.set_num_threads(1)
RESERVED = {'episode', 'final_info', 'final_obs', '_final_observation', 'final_observation',
            'terminal_observation', 'TimeLimit.truncated'}


def _info_keys_ok(info):
    assert not RESERVED & set(info), sorted(RESERVED & set(info))
    assert isinstance(info['is_success'], bool)


@pytest.mark.parametrize('env_id', PAPER_ENVS)
def test_check_env_and_info_keys(env_id):
    env = gym.make(env_id)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter('error')
            check_env(env.unwrapped)
        _, info = env.reset(seed=0)
        _info_keys_ok(info)
        _, _, _, _, info = env.step(env.action_space.sample())
        _info_keys_ok(info)
    finally:
        env.close()


@pytest.mark.parametrize('mode', ['sync', 'async'])
@pytest.mark.parametrize('env_id', PAPER_ENVS)
def test_make_vec_steps_through_autoreset(env_id, mode):
    """Two copies, 3-step episodes: every copy ends an episode and is reset by the vector env
    (next-step autoreset: the step after the end returns the new episode's first obs)."""
    venv = gym.make_vec(env_id, num_envs=2, vectorization_mode=mode, max_episode_steps=3)
    try:
        obs, info = venv.reset(seed=[1, 2])
        assert obs.shape == (2, 3) and venv.action_space.shape[0] == 2
        ended, done = np.zeros(2, bool), np.zeros(2, bool)
        for _ in range(5):
            last = obs
            obs, r, term, trunc, info = venv.step(venv.action_space.sample())
            assert obs.shape == (2, 3) and r.shape == (2,) and np.isfinite(r).all()
            assert not RESERVED & set(info)
            # the step after an end is the reset: reward 0, a new target
            assert (r[done] == 0).all() and (obs[done] != last[done]).any(axis=1).all()
            done = term | trunc
            ended |= done
        assert ended.all()
        assert set(info) >= {'distance', 'is_success', 'episode_index'}
    finally:
        venv.close()


@pytest.mark.parametrize('env_id', PAPER_ENVS)
def test_sb3_sac_learns_with_logging(env_id, tmp_path, monkeypatch):
    """SB3's dump_logs reads info['episode'] as Monitor's dict: ours must not use that key."""
    monkeypatch.setenv('SB3_LOGDIR', str(tmp_path))   # SB3's logger makes a folder per run
    env = gym.make(env_id, max_episode_steps=25)
    model = sb3.SAC('MlpPolicy', env, learning_starts=50, batch_size=32, seed=0, device='cpu',
                    policy_kwargs={'net_arch': [16, 16]}, verbose=0)
    model.learn(200, log_interval=1)
    assert model.num_timesteps == 200
    assert len(model.ep_info_buffer) >= 4 and {'r', 'l', 't'} <= set(model.ep_info_buffer[0])
    assert len(model.ep_success_buffer) == len(model.ep_info_buffer)   # from info['is_success']
    env.close()


class _ForeignBoxEnv(gym.Env):
    """Not ours: move x toward a goal; no 'distance' in info ('gap' is its own name for it),
    the success flag under SB3's 'is_success' and under its own 'solved'."""

    def __init__(self):
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def _info(self):
        gap = abs(self.x - self.goal)
        return {'gap': gap, 'is_success': gap < 0.05, 'solved': gap < 0.05}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.goal, self.t = 0.0, float(self.np_random.uniform(-0.8, 0.8)), 0
        return np.array([self.x, self.goal], np.float32), self._info()

    def step(self, action):
        self.x = float(np.clip(self.x + 0.2 * float(action[0]), -1, 1))
        self.t += 1
        info = self._info()
        return (np.array([self.x, self.goal], np.float32), -info['gap'], info['is_success'],
                self.t >= 10, info)


FOREIGN = 'EcoForeignBox-v0'
if FOREIGN not in gym.registry:
    gym.register(FOREIGN, entry_point=_ForeignBoxEnv)


def test_foreign_env_through_train_and_evaluate_clis(tmp_path, capsys):
    """No distance: return and the env's own success are reported, no rmse / mean."""
    import json
    from naf_agent_node import evaluate as evaluate_cli
    from naf_agent_node import train as train_cli
    rd = tmp_path / 'run'
    code = train_cli.main(['--env', FOREIGN, '--steps', '300', '--eval-episodes', '4',
                           '--ood-episodes', '2', '--run-dir', str(rd), '--quiet',
                           '--set', 'warmup_steps=100', '--set', 'hindsight=false',
                           '--set', 'hindsight_model=0', '--set', 'hindsight_bc=0'])
    out = capsys.readouterr()
    assert code == 0, out.err
    ev = json.loads(out.out)['eval']
    assert ev['metric'] == 'return' and ev['n'] == 4 and ev['success_key'] == 'is_success'
    assert not {'rmse', 'mean', 'median', 'p95', 'max', 'threshold'} & set(ev), ev
    assert np.isfinite(ev['mean_return']) and 0 <= ev['env_success_rate'] <= 1
    assert 'metric: return' in out.err and 'rmse' not in out.err.lower()
    assert json.loads((rd / 'eval.json').read_text())['eval']['metric'] == 'return'
    assert not (rd / 'eval_distances.npy').exists()
    ckpt = str(rd / 'checkpoint_final.pt')
    code = evaluate_cli.main(['--checkpoint', ckpt, '--env', FOREIGN, '--episodes', '3',
                              '--out-dir', str(tmp_path / 'ev')])
    out = capsys.readouterr()
    assert code == 0, out.err
    ev = json.loads(out.out)['eval']
    assert ev['metric'] == 'return' and 'rmse' not in ev and 'metric: return' in out.err
    # the env's own names for the distance and the success flag
    code = evaluate_cli.main(['--checkpoint', ckpt, '--env', FOREIGN, '--episodes', '3',
                              '--distance-key', 'gap', '--success-key', 'solved'])
    out = capsys.readouterr()
    assert code == 0, out.err
    ev = json.loads(out.out)['eval']
    assert ev['metric'] == 'distance' and ev['distance_key'] == 'gap' and ev['rmse'] >= 0
    assert ev['success_key'] == 'solved' and "info['gap']" in out.err
