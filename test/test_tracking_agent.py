"""Tracking agents: the observation components, the config that chooses them, the env and the
config an env id selects, the tracking metric of the evaluation, and training that learns.

Real PyBullet and torch, no ROS."""
import json

import numpy as np
import pytest

import muscle_sim_node.envs  # noqa: F401  (registers the env ids)
from muscle_sim_node.tracking import TrackingEnv
from muscle_sim_node.tracking_obs import COMPONENTS, ERROR_BOX, TrackingObservation, \
    check_components
from naf_agent_node.config import TRACK_CONFIG_PATH, AgentConfig, ConfigError, \
    load_agent_config
from naf_agent_node.envutil import EnvError, default_config_for, make_agent_env
from naf_agent_node.evaluation import run_episodes, summarize_path_errors, summary_line


@pytest.fixture(scope='module')
def env():
    e = TrackingEnv('point2d_6', observation=list(COMPONENTS), lookahead=2)
    yield e
    e.close()


def test_every_component_in_order(env):
    obs, info = env.reset(seed=3)
    for _ in range(7):                              # P moving, activations changing
        obs, *_, info = env.step(np.full(6, 0.3) + 0.1 * np.arange(6) / 6)
    t = env.task
    ahead = t.upcoming(3)
    p, n = info['point_mass'], 6
    want = np.concatenate([
        t.targets[t.step_index], ahead.ravel(), (ahead - p).ravel(),
        (t.targets[t.step_index + 1] - t.targets[t.step_index]) / t.period, p,
        info['velocity'], info['activations']])
    assert obs.shape == (3 + 9 + 9 + 3 + 3 + 3 + n,) == env.observation_space.shape
    np.testing.assert_allclose(obs, np.clip(want, env.observation_space.low,
                                            env.observation_space.high), atol=1e-6)
    assert env.observation_space.contains(obs)


def test_errors_are_clipped_to_their_box():
    e = TrackingEnv('point2d_6', observation=['errors'], lookahead=0)
    far = 'circle:radius=0.03,lap=0.5'           # P starts at rest on its first point...
    obs, _ = e.reset(options={'trajectory': far})
    assert np.allclose(obs, 0.0, atol=1e-7)
    for _ in range(20):                          # ...and is left behind with no excitation
        obs, *_ = e.step(np.zeros(6))
    assert np.max(np.abs(obs)) == pytest.approx(ERROR_BOX) and e.observation_space.contains(obs)
    e.close()


@pytest.mark.parametrize('components, lookahead, match', [
    ([], 5, 'at least one'), (['targets', 'speed'], 5, "unknown component 'speed'"),
    (['velocity', 'velocity'], 5, 'twice'), (['targets'], -1, 'lookahead'),
    (['targets'], 1.5, 'lookahead'), (42, 5, 'list')])
def test_bad_components_are_refused_before_pybullet(components, lookahead, match):
    with pytest.raises(ValueError, match=match):
        check_components(components, lookahead)
    with pytest.raises(ValueError, match=match):
        TrackingEnv('point2d_6', observation=components, lookahead=lookahead)


def test_config_keys_validated_and_stored(tmp_path):
    cfg = load_agent_config(None, ['observation=[errors, velocity]', 'lookahead=3'])
    assert cfg.observation == ['errors', 'velocity'] and cfg.lookahead == 3
    assert AgentConfig.from_json(cfg.to_json()).observation == ['errors', 'velocity']
    for bad in ('observation=[errors, wind]', 'observation=[1, 2]', 'lookahead=-2',
                'observation=[]'):
        with pytest.raises(ConfigError):
            load_agent_config(None, [bad])
    assert load_agent_config().observation == ['target']          # reaching: the target only


def test_the_env_id_selects_the_config_and_the_config_the_observation():
    assert default_config_for('point2d_6_track') == TRACK_CONFIG_PATH
    assert default_config_for('point2d_6') is None
    cfg = load_agent_config(TRACK_CONFIG_PATH)
    env = make_agent_env('point2d_6_track', cfg)
    assert env.unwrapped.components == tuple(cfg.observation)
    assert env.observation_space.shape == (TrackingObservation(
        env.unwrapped.layout, cfg.observation, cfg.lookahead).size,)
    env.close()
    reach = make_agent_env('point2d_6', load_agent_config())
    assert reach.observation_space.shape == (3,)
    reach.close()
    with pytest.raises(EnvError, match='reaching env'):
        make_agent_env('point2d_6', cfg)


def test_tracking_metric_scores_every_step():
    e = make_agent_env('point2d_6_track', load_agent_config(TRACK_CONFIG_PATH))
    held = []

    def policy(obs):          # holds the first static excitation: P stays, the target moves
        if not held:
            held.append(e.unwrapped.task.static.solve(e.unwrapped.task.targets[0]).excitation)
        return held[0]
    res = run_episodes(e, policy, episodes=2, seed=5)
    s = res.summary()
    assert s['metric'] == 'tracking' and s['n'] == 2
    assert len(res.path_errors) == 2 and all(len(p) == n for p, n in zip(res.path_errors,
                                                                          res.lengths))
    all_d = np.concatenate(res.path_errors)
    assert s['rmse'] == pytest.approx(np.sqrt(np.mean(all_d ** 2)))
    assert s['max'] == pytest.approx(all_d.max()) and s['max'] > res.path_errors[0][0]
    assert 'success_rate' not in s and 'tracking error' in summary_line(s, ('mm', 1e3))
    e.close()
    assert np.isnan(summarize_path_errors([])['rmse'])


def test_train_cli_picks_the_tracking_config_and_learns(tmp_path, capsys):
    """`train --env point2d_6_track` with nothing else: the tracking config, its observation in
    the checkpoint, and after a small budget a tracking error well below an untrained agent's
    (the same evaluation episodes)."""
    from naf_agent_node.agent import NAFAgent
    from naf_agent_node.evaluation import evaluate_agent
    from naf_agent_node.train import main
    run = tmp_path / 'run'
    rc = main(['--env', 'point2d_6_track', '--steps', '12000', '--eval-episodes', '6',
               '--run-dir', str(run), '--quiet', '--no-plots', '--set', 'warmup_steps=100'])
    assert rc == 0
    result = json.loads((run / 'eval.json').read_text())
    cfg = load_agent_config(TRACK_CONFIG_PATH)
    stored = json.loads((run / 'config.json').read_text())['config']
    assert stored['observation'] == cfg.observation and stored['gamma'] == cfg.gamma
    agent = NAFAgent.load(run / 'checkpoint_final.pt')
    assert agent.config.observation == cfg.observation
    assert result['eval']['metric'] == 'tracking'
    env = make_agent_env('point2d_6_track', agent.config)
    untrained = NAFAgent.for_env(env, agent.config, seed=0)
    before = evaluate_agent(untrained, env, episodes=6).summary()['rmse']
    assert result['eval']['rmse'] < 0.5 * before, (result['eval']['rmse'], before)
    env.close()


def test_evaluate_cli_uses_the_checkpoints_observation(tmp_path, capsys):
    from naf_agent_node.agent import NAFAgent
    from naf_agent_node.evaluate import main
    cfg = load_agent_config(TRACK_CONFIG_PATH, ['observation=[errors, velocity]',
                                                'lookahead=1'])
    env = make_agent_env('point2d_6_track', cfg)
    assert env.observation_space.shape == (9,)
    path = tmp_path / 'trk.pt'
    NAFAgent.for_env(env, cfg, seed=2).save(path)
    env.close()
    rc = main(['--checkpoint', str(path), '--env', 'point2d_6_track', '--episodes', '2',
               '--ood-episodes', '5', '--out-dir', str(tmp_path / 'ev')])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out['eval']['metric'] == 'tracking' and out['eval']['n'] == 2
    assert 'skipped' in out['out_of_domain']
    assert (tmp_path / 'ev' / 'error_histogram.png').exists()


def test_hindsight_along_the_path_the_point_mass_took():
    """relabel_path: at step k, P's own later positions are the targets: the 'errors' of
    step k are P_{k+j} - P_k, the state is step k's."""
    e = TrackingEnv('point2d_6', observation=['errors', 'velocity', 'activations'], lookahead=2)
    obs, info = e.reset(seed=4)
    infos = [info]
    rng = np.random.default_rng(0)
    for _ in range(12):
        *_, info = e.step(rng.uniform(0, 0.6, 6))
        infos.append(info)
    out = e.relabel_path(infos)
    assert len(out) == 12
    P = np.array([i['point_mass'] for i in infos])
    for k in (0, 5, 11):
        ahead = P[np.minimum(k + np.arange(3), 12)] - P[k]
        np.testing.assert_allclose(out[k][:9], np.clip(ahead.ravel(), -ERROR_BOX, ERROR_BOX),
                                   atol=1e-6)
        np.testing.assert_allclose(out[k][9:12], infos[k]['velocity'], atol=1e-6)
        np.testing.assert_allclose(out[k][12:], infos[k]['activations'], atol=1e-6)
    e.close()


def test_the_driver_makes_one_pair_per_step_of_a_tracking_episode():
    from naf_agent_node.agent import NAFAgent
    from naf_agent_node.episode import END, EpisodeDriver, StepReport
    cfg = load_agent_config(TRACK_CONFIG_PATH, ['warmup_steps=100000', 'hindsight=true',
                                                'hindsight_bc=1.0'])
    e = make_agent_env('point2d_6_track', cfg)
    agent = NAFAgent.for_env(e, cfg, seed=0)
    seen = []
    driver = EpisodeDriver(agent, mode='train')
    driver.configure(0, relabel_path=lambda infos: seen.append(len(infos)) or
                     e.unwrapped.relabel_path(infos))
    obs, info = e.reset(seed=1, options={'trajectory': 'circle:radius=0.01,lap=0.3,ramp=0'})
    k = 0
    driver.record(0, StepReport(0, 0, obs, info['point_mass'], state=info))
    while True:
        obs, r, term, trunc, info = e.step(driver.act(0))
        k += 1
        if driver.record(0, StepReport(0, k, obs, info['point_mass'], r, term, trunc,
                                       info['distance'], None, info)) == END:
            break
    assert agent.replay.back_pairs.size == 0 and agent.replay.stream(0).pairs.length == k
    driver.end_episode(0)
    assert seen == [k + 1] and agent.replay.back_pairs.size == k
    e.close()


def test_the_trainer_hooks_path_hindsight_when_the_config_asks():
    from naf_agent_node.agent import NAFAgent
    from naf_agent_node.train import Trainer
    cfg = load_agent_config(TRACK_CONFIG_PATH, ['hindsight=true', 'hindsight_bc=1.0',
                                                'warmup_steps=100'])
    env = make_agent_env('point2d_6_track', cfg)
    agent = NAFAgent.for_env(env, cfg, seed=0)
    Trainer(agent, env, None, seed=0, progress=False).run(900)     # two 400-step episodes
    assert agent.replay.back_pairs.size == 800
    env.close()
