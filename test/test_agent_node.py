"""Sim node(s) + agent node over real DDS, started by the bringup command."""
import json
import pathlib
import signal
import subprocess

import numpy as np
import pytest

from ros_helpers import executable, ros_env, stop, wait_for


def bringup(*args, timeout=600):
    return subprocess.run([executable('muscle_naf_bringup'), *args, '--quiet'], env=ros_env(), capture_output=True,
                          text=True, timeout=timeout)


def read_csv_rows(path):
    """The data rows of an episode log (after its header row)."""
    lines = pathlib.Path(path).read_text().splitlines()
    assert lines[0].startswith('mode,namespace,episode,'), lines[:1]
    return [line.split(',') for line in lines[1:] if line]


def random_policy_final_distances(env_id, episodes, seed, **overrides):
    import gymnasium as gym
    import muscle_sim_node.envs  # noqa: F401  (registers the environments)
    env = gym.make(env_id, **overrides)
    env.action_space.seed(seed)
    out = []
    for i in range(episodes):
        env.reset(seed=seed + i)
        done, info = False, {}
        while not done:
            _, _, terminal, truncated, info = env.step(env.action_space.sample())
            done = terminal or truncated
        out.append(info['distance'])
    return np.array(out)


@pytest.fixture(scope='module')
def two_sim_run(tmp_path_factory):
    run = tmp_path_factory.mktemp('two_sims')
    res = bringup('train', '--env', 'point2d_6', '--num-sims', '2', '--steps', '1500',
                  '--eval-episodes', '0', '--no-record', '--run-dir', str(run), '--seed', '3')
    assert res.returncode == 0, res.stdout + res.stderr
    return run


def test_two_simulators_in_two_namespaces_feed_one_agent(two_sim_run):
    stats = json.loads((two_sim_run / 'training.json').read_text())
    assert stats['simulators'] == 2 and stats['total_steps'] >= 1500
    rows = read_csv_rows(two_sim_run / 'episodes_train.csv')
    namespaces = {r[1] for r in rows}
    assert namespaces == {'env_0', 'env_1'}, namespaces
    # Both simulators contributed a real share of the steps (not half each: one simulator
    # process may come up a second or two after the other on a loaded machine).
    steps = {ns: sum(int(r[3]) for r in rows if r[1] == ns) for ns in namespaces}
    assert min(steps.values()) > 0.1 * sum(steps.values()), steps
    assert (two_sim_run / 'checkpoint_final.pt').is_file()


def test_node_scales_observations_like_the_gymnasium_env(two_sim_run):
    """The agent node builds its observation box from the muscle_layout message; it must be
    the env's, so that node- and trainer-made checkpoints are interchangeable."""
    import gymnasium as gym
    import muscle_sim_node.envs  # noqa: F401
    from naf_agent_node.agent import NAFAgent
    agent = NAFAgent.load(two_sim_run / 'checkpoint_final.pt')
    box = gym.make('point2d_6').observation_space
    assert np.allclose(agent.normalize_obs(box.low), -1.0, atol=1e-6)
    assert np.allclose(agent.normalize_obs(box.high), 1.0, atol=1e-6)


def test_node_stores_hindsight_copies_of_every_step(two_sim_run):
    """config/agent.yaml ships hindsight: each step the node learned from is followed in the
    replay by its copy relabelled with the point mass's position (reward omega, terminal);
    at the episode's end come hindsight_future copies per step but the last (later positions
    as targets, scored by the paper's rule). Only finished episodes reach the back buffer,
    whole, in the order they ended (the CSV's order)."""
    from naf_agent_node.checkpoints import read_checkpoint
    from naf_agent_node.config import load_agent_config
    cfg = load_agent_config()
    assert cfg.hindsight
    k = cfg.hindsight_future
    st = read_checkpoint(two_sim_run / 'checkpoint_final.pt')
    rows = st['buffer'].numpy()    # the back buffer in the order rows were pushed (no wrap yet)
    lengths = [int(r[3]) for r in read_csv_rows(two_sim_run / 'episodes_train.csv')]
    assert st['buffer_size'] == len(rows) == sum(2 * s + k * (s - 1) for s in lengths)
    d, n = st['obs_dim'], st['act_dim']
    start = 0
    finals = []
    for s in lengths:
        block = rows[start:start + 2 * s + k * (s - 1)]
        start += len(block)
        real, copy, future = block[0:2 * s:2], block[1:2 * s:2], block[2 * s:]
        finals.append(copy[:, :d + n])
        assert np.all(copy[:, d + n] == 5.0) and np.all(copy[:, d + n + 1] == 0.0)
        assert np.array_equal(real[:, d:d + n], copy[:, d:d + n])      # same excitation
        assert np.all(np.abs(copy[:, :d]) <= 1.0)                    # inside the box
        # a copy's target is where P went: not the real target unless the step hit it
        missed = real[:, d + n + 1] == 1.0
        assert np.all(np.any(real[missed, :d] != copy[missed, :d], axis=1))
        if k:
            # future targets are positions reached in this episode: some step's copy target
            targets = {tuple(t) for t in copy[:, :d]}
            assert all(tuple(t) in targets for t in future[:, :d])
            assert set(np.unique(future[:, d + n + 1])) <= {0.0, 1.0}
    # hindsight_bc: one (achieved position | excitation) pair per learned step, the 'final'
    # copy's, episode by episode in the same order
    if cfg.hindsight_bc > 0:
        pairs = st['bc_buffer'].numpy()
        assert np.array_equal(pairs, np.concatenate(finals)[-len(pairs):])
        assert len(pairs) == min(sum(lengths), cfg.buffer_capacity)
    else:
        assert 'bc_buffer' not in st


def test_evaluate_mode_loads_checkpoint_and_reports(two_sim_run, tmp_path):
    res = bringup('evaluate', '--env', 'point2d_6', '--checkpoint',
                  str(two_sim_run / 'checkpoint_final.pt'), '--eval-episodes', '4',
                  '--no-record', '--run-dir', str(tmp_path))
    assert res.returncode == 0, res.stdout + res.stderr
    stats = json.loads((tmp_path / 'evaluation.json').read_text())
    assert stats['n'] == 4 and 0.0 <= stats['success_rate'] <= 1.0 and stats['rmse'] > 0
    assert 'RMSE' in res.stdout


@pytest.mark.parametrize('compose', [[], ['--compose']], ids=['separate', 'composed'])
def test_bringup_ctrl_c_saves_a_checkpoint(tmp_path, compose):
    from naf_agent_node.agent import NAFAgent
    proc = subprocess.Popen([executable('muscle_naf_bringup'), 'train', '--env', 'point2d_6', '--steps', '1000000',
                             '--no-record', '--run-dir', str(tmp_path), *compose], env=ros_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        wait_for(lambda: (tmp_path / 'episodes_train.csv').is_file()
                 and read_csv_rows(tmp_path / 'episodes_train.csv'), 90, what='an episode')
    finally:
        out = stop(proc, signal.SIGINT, timeout=40)
    assert proc.returncode == 130, out
    agent = NAFAgent.load(tmp_path / 'checkpoint_latest.pt')
    assert agent.total_steps > 0 and agent.episodes >= 1


def test_recorder_started_by_bringup_captures_the_real_agents_episodes(tmp_path):
    """The recorder with the real nodes: each finished episode's bag holds its whole lock-step
    exchange (feedback for steps 0..N, N excitations, one summary)."""
    from rosbags.highlevel import AnyReader
    from muscle_naf.bag_common import build_typestore  # the stack's types, custom ones too
    res = bringup('train', '--env', 'point2d_6', '--steps', '600', '--eval-episodes', '0',
                  '--run-dir', str(tmp_path), '--seed', '5', '--set', 'warmup_steps=100',
                  '--record-split', 'episode')
    assert res.returncode == 0, res.stdout + res.stderr
    log = (tmp_path / 'logs' / 'recorder0.log').read_text()
    assert 'step_feedback lost: 0 steps, 0 whole episodes' in log, log[-2000:]
    rows = read_csv_rows(tmp_path / 'episodes_train.csv')
    assert len(rows) >= 3
    bags = sorted((tmp_path / 'bags' / 'env').iterdir())
    for row in rows:
        episode, steps = int(row[2]), int(row[3])
        bag = next(b for b in bags if b.name.endswith(f'_ep{episode:06d}'))
        with AnyReader([bag], default_typestore=build_typestore()) as reader:
            seen = {'step_feedback': set(), 'excitation': set(), 'episode_summary': 0}
            for conn, _, raw in reader.messages():
                name = conn.topic.rsplit('/', 1)[-1]
                if name in ('step_feedback', 'excitation'):
                    msg = reader.deserialize(raw, conn.msgtype)
                    assert msg.episode == episode
                    seen[name].add(msg.step)
                elif name == 'episode_summary':
                    msg = reader.deserialize(raw, conn.msgtype)
                    assert msg.episode == episode and msg.steps == steps
                    seen[name] += 1
        assert seen['step_feedback'] == set(range(steps + 1)), (episode, steps)
        assert seen['excitation'] == set(range(steps)), (episode, steps)
        assert seen['episode_summary'] == 1


def test_bringup_groups_episodes_into_bags_by_default_and_loses_nothing(two_sim_run, tmp_path):
    """A trained agent ends an episode every step or few, faster than a bag per episode can
    be opened and closed; the bringup's default groups episodes (--episodes-per-bag), and
    the recorder's loss counter (holes in the feedback's episode/step sequence) stays 0."""
    from rosbags.highlevel import AnyReader
    from muscle_naf.bag_common import build_typestore
    res = bringup('evaluate', '--env', 'point2d_6', '--checkpoint',
                  str(two_sim_run / 'checkpoint_final.pt'), '--eval-episodes', '12',
                  '--episodes-per-bag', '5', '--run-dir', str(tmp_path))
    assert res.returncode == 0, res.stdout + res.stderr
    log = (tmp_path / 'logs' / 'recorder0.log').read_text()
    assert 'step_feedback lost: 0 steps, 0 whole episodes' in log, log[-2000:]
    bags = sorted(p.parent for p in (tmp_path / 'bags' / 'env').glob('*/metadata.yaml'))
    assert [b.name.rsplit('_ep', 1)[1] for b in bags][:2] == ['000000-000004', '000005-000009']
    summaries = []
    with AnyReader(bags, default_typestore=build_typestore()) as reader:
        for conn, _, raw in reader.messages():
            if conn.topic.endswith('episode_summary'):
                summaries.append(reader.deserialize(raw, conn.msgtype).episode)
    assert len(summaries) >= 12 and len(set(summaries)) == len(summaries)


def test_composed_stack_plays_the_same_episodes_as_separate_nodes(tmp_path):
    """--compose (the simulator and the agent in one muscle_naf_stack process, each update on
    the kernel's thread) changes the scheduling only: the lock-step exchange and what is
    learned are the same, so a seeded run plays the same episodes, step for step, and the
    recorder (its own process either way) loses nothing."""
    rows = {}
    for how in ('separate', 'composed'):
        run = tmp_path / how
        res = bringup('train', '--env', 'point2d_6', '--steps', '1500', '--eval-episodes', '20',
                      '--run-dir', str(run), '--seed', '4', '--set', 'warmup_steps=100',
                      *(['--compose'] if how == 'composed' else []))
        assert res.returncode == 0, res.stdout + res.stderr
        log = (run / 'logs' / 'recorder0.log').read_text()
        assert 'step_feedback lost: 0 steps, 0 whole episodes' in log, log[-2000:]
        stats = json.loads((run / 'training.json').read_text())
        rows[how] = read_csv_rows(run / 'episodes_train.csv'), stats['steps'], stats['updates']
    assert len(rows['composed'][0]) > 20 and rows['composed'][0][-1][0] == 'evaluate'
    assert rows['composed'] == rows['separate']


def test_composed_stack_refuses_a_bad_layout_with_one_line(tmp_path):
    res = subprocess.run([executable('muscle_naf_stack'), '--node', 'muscle_sim_node', '--ros-args',
                          '-p', f'env:={tmp_path / "missing.yaml"}', '--node', 'naf_agent_node'],
                         env=ros_env(), capture_output=True, text=True, timeout=60)
    lines = [x for x in res.stdout.splitlines() if x.startswith('muscle_naf_stack:')]
    assert res.returncode == 2 and len(lines) == 1 and 'missing.yaml' in lines[0], res.stdout
    res = subprocess.run([executable('muscle_naf_stack'), '--node', 'episode_recorder'],
                         env=ros_env(), capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and 'expected one of muscle_sim_node, naf_agent_node' in \
        res.stdout, res.stdout


def test_short_seeded_training_over_dds_beats_random_policy(tmp_path):
    """The in-process short-run recipe (test_naf_train.py), but through the two nodes over DDS:
    12k steps, 50-step episodes, OU annealing compressed to the budget."""
    params = tmp_path / 'point2d_6_short.yaml'
    params.write_text('/**:\n  ros__parameters:\n    env: point2d_6\n    max_episode_steps: 50\n')
    res = bringup('train', '--env', str(params), '--steps', '12000', '--eval-episodes', '40',
                  '--no-record', '--run-dir', str(tmp_path / 'run'), '--seed', '0',
                  '--set', 'ou_anneal_steps=12000', '--set', 'curriculum=false')
    assert res.returncode == 0, res.stdout + res.stderr
    stats = json.loads((tmp_path / 'run' / 'evaluation.json').read_text())
    assert stats['n'] == 40
    for plot in ('learning_curve', 'error_histogram', 'trajectories'):   # as the trainer's
        assert (tmp_path / 'run' / f'{plot}.png').stat().st_size > 1000, plot
    rnd = random_policy_final_distances('point2d_6', 40, seed=777, max_episode_steps=50)
    print('NAF over DDS', stats, 'random mean', rnd.mean())
    assert stats['mean'] < 0.6 * rnd.mean(), (stats['mean'], rnd.mean())


def test_evaluation_after_training_uses_the_layouts_threshold(tmp_path):
    """The d_thres curriculum (here started at 20 mm) is undone for the evaluation: the
    episode already running with the old threshold is not counted, the others end at 5 mm."""
    res = bringup('train', '--env', 'point2d_6', '--steps', '400', '--eval-episodes', '3',
                  '--no-record', '--run-dir', str(tmp_path), '--seed', '2',
                  '--set', 'curriculum=true', '--set', 'curriculum_initial_threshold=0.02')
    assert res.returncode == 0, res.stdout + res.stderr
    rows = read_csv_rows(tmp_path / 'episodes_train.csv')
    train = [r for r in rows if r[0] == 'train']
    evaluate = [r for r in rows if r[0] == 'evaluate']
    stats = json.loads((tmp_path / 'evaluation.json').read_text())
    assert stats['n'] == 3
    # Not counted: the episode running when the evaluation began, and any the simulator still
    # ended with the old threshold (a success beyond 5 mm: the new d_thres travels on its own
    # topic and may arrive an episode late). Those are the only successes beyond 5 mm.
    stale = [r for r in evaluate[1:] if int(r[6]) and float(r[5]) > 0.005]
    assert len(evaluate) == 4 + len(stale), evaluate
    assert evaluate[1:1 + len(stale)] == stale, evaluate   # late, then never again
    assert stats['skipped_episodes'] == 1 + len(stale)
    # Training episodes succeeded at up to 20 mm
    assert any(int(r[6]) and 0.005 < float(r[5]) <= 0.02 for r in train), train


def test_training_over_dds_meets_targets_beyond_the_domain_and_evaluation_does_not(tmp_path):
    """out_of_domain_share travels in MuscleExcitation: while learning, the simulator draws
    that share of its targets beyond the domain (such an episode is truncated after
    task.BEYOND_EPISODE_STEPS, unsuccessful: an in-domain episode ends only by success or
    after max_episode_steps); while evaluating, the agent asks for 0."""
    from muscle_sim_node.task import BEYOND_EPISODE_STEPS
    res = bringup('train', '--env', 'point2d_6', '--steps', '800', '--eval-episodes', '4',
                  '--no-record', '--run-dir', str(tmp_path), '--seed', '4',
                  '--set', 'out_of_domain_share=0.5')
    assert res.returncode == 0, res.stdout + res.stderr
    rows = read_csv_rows(tmp_path / 'episodes_train.csv')

    def beyond(r):
        return int(r[3]) == BEYOND_EPISODE_STEPS and not int(r[6])
    train = [r for r in rows if r[0] == 'train']
    evaluate = [r for r in rows if r[0] == 'evaluate']
    assert sum(map(beyond, train)) >= 3, train
    assert evaluate and not any(map(beyond, evaluate[1:])), evaluate   # [0]: began while learning
