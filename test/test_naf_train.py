"""Trainer / evaluator on the real env (point2d_6): learning beats random; CLIs; resume."""
import json

import numpy as np
import pytest
import torch

envs = pytest.importorskip('muscle_sim_node.envs')

from naf_agent_node import evaluate as evaluate_cli  # noqa: E402
from naf_agent_node import train as train_cli  # noqa: E402
from naf_agent_node.agent import NAFAgent  # noqa: E402
from naf_agent_node.config import load_agent_config  # noqa: E402
from naf_agent_node.envutil import (env_dims, get_success_threshold, make_curriculum_env,  # noqa: E402
                                    make_env)
from naf_agent_node.evaluation import (evaluate_agent, random_policy, run_episodes,  # noqa: E402
                                       summarize_final_distances)
from naf_agent_node.train import Trainer  # noqa: E402

torch.set_num_threads(1)

# A short run: the shipped config with the OU annealing compressed to the budget, and 50-step
# episodes (4x more episodes, hence target updates, per step). Measured: 6k steps are not
# enough for any setting tried (the greedy policy only forms after ~10k steps); with these,
# 12k steps give 8.1 mm mean final distance vs 22.3 mm for the random policy (40 episodes).
SHORT_STEPS = 12000
SHORT = ['ou_anneal_steps=12000', 'curriculum=false']
ENV_KW = {'max_episode_steps': 50}


def test_short_training_beats_random_policy():
    env, ev = make_env('point2d_6', **ENV_KW), make_env('point2d_6', **ENV_KW)
    agent = NAFAgent.for_env(env, load_agent_config(None, SHORT), seed=0)
    Trainer(agent, env, None, seed=0, progress=False).run(SHORT_STEPS)
    assert agent.total_steps == SHORT_STEPS and agent.updates > 0.9 * SHORT_STEPS
    naf = evaluate_agent(agent, ev, episodes=40, seed=777).summary()
    rnd = run_episodes(ev, random_policy(ev.action_space, 0), 40, seed=777).summary()
    print('NAF', naf, 'random', rnd)
    # (not the success rate: a random policy re-draws every step and lands within 5 mm by
    # luck in ~1/3 of the 50-step episodes; the greedy policy holds one excitation)
    assert naf['mean'] < 0.6 * rnd['mean'], (naf['mean'], rnd['mean'])


def test_summarize_final_distances():
    s = summarize_final_distances([0.003, 0.004, 0.0, 0.012], threshold=0.005)
    assert s['n'] == 4 and s['success_rate'] == 0.75
    assert s['rmse'] == pytest.approx(np.sqrt(np.mean(np.square([0.003, 0.004, 0.0, 0.012]))))
    assert s['median'] == pytest.approx(0.0035) and s['max'] == 0.012
    assert summarize_final_distances([], 0.1)['n'] == 0


@pytest.mark.parametrize('wrapped', [False, True])
def test_curriculum_env_applies_threshold(wrapped):
    from naf_agent_node.envutil import SuccessThresholdWrapper, set_success_threshold
    if wrapped:   # the generic wrapper, for envs without their own setter
        env = SuccessThresholdWrapper(make_env('point2d_6', success_threshold=1e-12), 0.005, 5.0)
    else:         # our env applies it itself
        env = make_curriculum_env('point2d_6')
    assert get_success_threshold(env) == pytest.approx(0.005)
    assert set_success_threshold(env, 0.5)       # huge: any step succeeds
    assert get_success_threshold(env) == pytest.approx(0.5)
    env.reset(seed=0)
    _, r, term, trunc, info = env.step(np.zeros(6, np.float32))
    assert term and info['success'] and r == 5.0
    set_success_threshold(env, 1e-9)             # impossible: never terminal
    env.reset(seed=1)
    _, r, term, _, info = env.step(np.zeros(6, np.float32))
    assert not term and not info['success'] and r in (1.0, -1.0)


def _run(cli, argv, capsys):
    code = cli.main(argv)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_train_and_evaluate_cli_resume_and_errors(tmp_path, capsys):
    rd = tmp_path / 'run'
    code, out, err = _run(train_cli, ['--env', 'point2d_6', '--steps', '300', '--seed', '1',
                                      '--run-dir', str(rd), '--eval-episodes', '3',
                                      '--ood-episodes', '2', '--quiet',
                                      '--set', 'checkpoint_interval=50'], capsys)
    assert code == 0, err
    res = json.loads(out)
    assert res['total_steps'] == 300 and res['eval']['n'] == 3
    assert 'gap_rmse' in res['out_of_domain'] or 'skipped' in res['out_of_domain']
    for f in ('episodes.csv', 'checkpoint_final.pt', 'eval.json', 'learning_curve.png',
              'error_histogram.png', 'trajectories.png', 'config.json'):
        assert (rd / f).exists(), f
    assert list((rd / 'checkpoints').glob('step_*.pt'))
    # resume: counters continue up to the new total
    code, out, err = _run(train_cli, ['--env', 'point2d_6', '--steps', '450', '--resume',
                                      str(rd / 'checkpoint_final.pt'), '--run-dir', str(rd),
                                      '--eval-episodes', '2', '--ood-episodes', '0', '--quiet',
                                      '--no-plots'], capsys)
    assert code == 0, err
    res2 = json.loads(out)
    assert res2['total_steps'] == 450 and res2['updates'] > res['updates']
    assert res2['episodes'] >= res['episodes']
    # evaluate CLI
    code, out, err = _run(evaluate_cli, ['--checkpoint', str(rd / 'checkpoint_final.pt'),
                                         '--env', 'point2d_6', '--episodes', '2'], capsys)
    assert code == 0, err
    assert json.loads(out)['total_steps'] == 450
    # errors: one line, exit code 2
    for cli, argv in [
        (train_cli, ['--env', 'point2d_6', '--set', 'nope=1']),
        (train_cli, ['--env', 'point2d_6', '--set', 'lr=-3']),
        (train_cli, ['--env', 'no_such_env_v9', '--steps', '10']),
        (train_cli, ['--env', 'point2d_6', '--steps', 'many']),
        (train_cli, ['--env', 'point2d_24', '--resume', str(rd / 'checkpoint_final.pt')]),
        (train_cli, ['--env', 'point2d_6', '--config', str(tmp_path / 'missing.yaml')]),
        (evaluate_cli, ['--checkpoint', str(tmp_path / 'nope.pt'), '--env', 'point2d_6']),
        (evaluate_cli, ['--checkpoint', str(rd / 'episodes.csv'), '--env', 'point2d_6']),
    ]:
        code, out, err = _run(cli, argv, capsys)
        assert code == 2, (argv, err)
        assert err.count('\n') == 1 and 'error' in err, err


def test_hindsight_needs_a_relabel_hook():
    import gymnasium as gym
    from naf_agent_node.config import AgentConfig, ConfigError
    env = gym.make('Pendulum-v1')
    agent = NAFAgent.for_env(env, AgentConfig(hindsight=True), seed=0)
    with pytest.raises(ConfigError, match='relabel'):
        Trainer(agent, env, None, progress=False, checkpoint_interval=0).run(10)
    env.close()


@pytest.mark.parametrize('env_id', ['point3d_8', 'point2d_6'])
def test_out_of_domain_targets_are_outside_the_domain_and_inside_the_box(env_id):
    """The unseen-scenario test runs on every paper env (3D included): each target lies
    beyond the motion domain and inside the observation box, so the agent sees it unclipped."""
    import gymnasium as gym
    import muscle_sim_node.envs  # noqa: F401
    from muscle_sim_node.domain import domain_for
    from naf_agent_node.evaluation import out_of_domain_test
    env = gym.make(env_id)
    dom = domain_for(env.unwrapped.layout)
    lo, hi = env.observation_space.low[:3], env.observation_space.high[:3]
    targets = []
    orig_reset = env.reset

    def reset(**kw):
        if kw.get('options'):
            targets.append(np.asarray(kw['options']['target']))
        return orig_reset(**kw)
    env.reset = reset
    res = out_of_domain_test(env, lambda obs: np.zeros(env.action_space.shape, np.float32),
                             episodes=4)
    assert res['n'] == 4 and 'skipped' not in res, res
    for t in targets:
        assert np.all(t >= lo - 1e-9) and np.all(t <= hi + 1e-9)
        assert not dom.contains(t)
    assert res['closest_reachable_to_target_mean'] > 0
    env.close()


def test_training_envs_draw_the_configs_out_of_domain_share():
    """make_agent_env(training=True) gives a reaching env of ours cfg.out_of_domain_share; the
    evaluation env (training=False) keeps the paper's targets; an env without a motion domain
    refuses a share > 0 with one line."""
    from naf_agent_node.config import ConfigError
    from naf_agent_node.envutil import EnvError, make_agent_env
    cfg = load_agent_config(None, ['out_of_domain_share=0.25'])
    train_env = make_agent_env('point2d_6', cfg, training=True)
    eval_env = make_agent_env('point2d_6', cfg)
    assert train_env.unwrapped.task.out_of_domain_share == 0.25
    assert eval_env.unwrapped.task.out_of_domain_share == 0.0
    train_env.close(), eval_env.close()
    with pytest.raises(EnvError, match='no motion domain'):
        make_agent_env('Pendulum-v1', cfg, training=True)
    with pytest.raises(ConfigError, match='out_of_domain_share'):
        load_agent_config(None, ['out_of_domain_share=1.0'])


def test_agents_observe_the_reachable_point_where_the_config_says_so():
    """observe_reachable (shipped on in config/agent.yaml, off by default): a reaching env of
    ours shows the agent the domain's closest point to each target, also in the unseen-scenario
    test (which runs, not skipped); an env without a motion domain observes as it always does."""
    from muscle_sim_node.domain import domain_for
    from naf_agent_node.envutil import make_agent_env
    from naf_agent_node.evaluation import out_of_domain_test
    from naf_agent_node.envutil import default_config_for
    shipped = load_agent_config(default_config_for('point3d_8'))
    from naf_agent_node.config import AgentConfig
    assert shipped.observe_reachable and not AgentConfig().observe_reachable
    # and mu is taught to land on the domain's edge (objective.py, term 3)
    assert shipped.hindsight_model > 0 and shipped.hindsight_model_edge > 0
    env = make_agent_env('point3d_8', shipped)
    assert env.unwrapped.observe_reachable
    plain = make_agent_env('point3d_8', AgentConfig())
    assert not plain.unwrapped.observe_reachable
    plain.close()
    dom = domain_for(env.unwrapped.layout)
    seen = []

    def policy(obs):
        seen.append(np.asarray(obs, np.float64))
        return np.zeros(env.action_space.shape, np.float32)
    res = out_of_domain_test(env, policy, episodes=3)
    assert res['n'] == 3 and 'skipped' not in res, res
    for obs in seen:
        assert dom.contains(obs[None], tol=1e-6)[0]                # never beyond the domain
    env.close()
    pendulum = make_agent_env('Pendulum-v1', shipped)
    assert not hasattr(pendulum.unwrapped, 'observe_reachable')
    pendulum.close()
