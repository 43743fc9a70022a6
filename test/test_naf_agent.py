"""NAF agent mechanics: target updates, dual buffer, OU schedule, streams, checkpoints, guards."""
import dataclasses
import json
import os
import pathlib
import pickle
import threading

import numpy as np
import pytest
import torch

from naf_agent_node.agent import CheckpointError, NAFAgent, NonFiniteError
from naf_agent_node.config import AgentConfig

torch.set_num_threads(1)


def _target_params(ag):
    return [p.detach().clone() for p in ag.target.parameters()]


def _same(a, b):
    return all(torch.equal(x, y) for x, y in zip(a, b))


def _fill(ag, steps, episode_len=10, seed=0, stream=0, learn=True):
    rng = np.random.default_rng(seed)
    for i in range(steps):
        o = rng.uniform(-1, 1, ag.obs_dim)
        a = ag.act(o, True, stream=stream)
        ag.observe(o, a, float(rng.choice([-1.0, 0.5, 5.0])), rng.uniform(-1, 1, ag.obs_dim),
                   False, stream=stream)
        if learn:
            ag.update()
        if (i + 1) % episode_len == 0:
            ag.end_episode(stream=stream, success=False)


def test_target_changes_exactly_at_episode_ends():
    ag = NAFAgent(3, 4, AgentConfig(warmup_steps=20, batch_size=8), seed=1)
    _fill(ag, 40, episode_len=20)                      # past warm-up, learning
    rng = np.random.default_rng(5)
    before = _target_params(ag)
    for ep in range(3):
        for t in range(15):
            o = rng.uniform(-1, 1, 3)
            ag.observe(o, ag.act(o, True), -1.0, o, False)
            assert ag.update() is not None
            assert _same(before, _target_params(ag)), 'target moved inside an episode'
        online = [p.detach().clone() for p in ag.net.parameters()]
        assert not _same(before, online)
        ag.end_episode()
        after = _target_params(ag)
        assert _same(after, online), "target is not V's copy right after the episode end"
        before = after


@pytest.mark.parametrize('mode', ['steps', 'soft'])
def test_other_target_modes(mode):
    ag = NAFAgent(3, 2, AgentConfig(warmup_steps=8, batch_size=4, target_update=mode,
                                    target_update_interval=5, tau=0.5), seed=0)
    _fill(ag, 10, episode_len=10, learn=False)
    t0 = _target_params(ag)
    rng = np.random.default_rng(0)
    for i in range(5):
        o = rng.uniform(-1, 1, 3)
        ag.observe(o, ag.act(o, True), -1.0, o, False)
        ag.update()
        t1 = _target_params(ag)
        if mode == 'steps':
            assert _same(t0, t1) == ((ag.updates % 5) != 0)
        else:
            assert not _same(t0, t1)
        t0 = t1
    ag.end_episode()
    assert _same(t0, _target_params(ag))      # no hard copy at episode end in these modes


def test_back_buffer_never_holds_running_episode():
    ag = NAFAgent(3, 2, AgentConfig(warmup_steps=0, batch_size=2, buffer_capacity=64), seed=0)
    rng = np.random.default_rng(0)
    for ep in range(20):
        marker = 100.0 + ep                         # reward tags the episode
        for t in range(int(rng.integers(3, 9))):
            o = rng.uniform(-1, 1, 3)
            ag.observe(o, ag.act(o, True), marker, o, False)
            rows = ag.buffer[:ag.buffer_size]
            assert not bool((rows[:, ag._col_r] == marker).any())
            ag.update()
        ag.end_episode()
        rows = ag.buffer[:ag.buffer_size]
        assert bool((rows[:, ag._col_r] == marker).any())
    assert ag.buffer_size == 64                      # ring buffer wrapped
    # discard_episode drops a partial episode
    n0 = ag.buffer_size
    o = np.zeros(3)
    ag.observe(o, ag.act(o, True), 999.0, o, False)
    ag.discard_episode()
    ag.end_episode()
    assert not bool((ag.buffer[:, ag._col_r] == 999.0).any()) and ag.buffer_size == n0


def test_streams_have_separate_episode_buffers_and_noise():
    ag = NAFAgent(3, 3, AgentConfig(warmup_steps=0, batch_size=1), seed=0)
    o = np.zeros(3)
    for _ in range(5):
        ag.observe(o, ag.act(o, True, stream=0), 1.0, o, False, stream=0)
        ag.observe(o, ag.act(o, True, stream=1), 2.0, o, False, stream=1)
    assert not np.allclose(ag.streams[0].noise, ag.streams[1].noise)
    ag.end_episode(stream=1)
    rows = ag.buffer[:ag.buffer_size]
    assert ag.buffer_size == 5 and bool((rows[:, ag._col_r] == 2.0).all())
    assert ag.episode_length(0) == 5 and ag.episode_length(1) == 0
    assert np.all(ag.streams[1].noise == 0) and not np.all(ag.streams[0].noise == 0)
    assert ag.total_steps == 10 and ag.episodes == 1
    # terminal flag stored as not_done = 0
    ag.observe(o, ag.act(o, True, stream=0), 5.0, o, True, stream=0)
    ag.end_episode(stream=0)
    rows = ag.buffer[:ag.buffer_size]
    assert rows[-1, ag._col_nd] == 0.0 and bool((rows[:-1, ag._col_nd] == 1.0).all())


def test_ou_sigma_schedule_and_noise_off():
    cfg = AgentConfig(ou_sigma_start=0.35, ou_sigma_end=0.05, ou_anneal_steps=1000)
    ag = NAFAgent(3, 2, cfg)
    assert ag.sigma(0) == pytest.approx(0.35)
    assert ag.sigma(500) == pytest.approx(0.20)
    assert ag.sigma(1000) == pytest.approx(0.05)
    assert ag.sigma(10 ** 6) == pytest.approx(0.05)
    ag.total_steps = 250
    assert ag.sigma() == pytest.approx(0.275)
    o = np.ones(3) * 0.3
    a0 = ag.act(o, explore=False)
    assert np.array_equal(a0, ag.act(o, explore=False))
    assert 0 not in ag.streams                       # greedy acting touches no noise state
    # OU stationary spread ~ sigma * sqrt(dt / (1 - (1 - theta dt)^2))
    ag2 = NAFAgent(3, 1, AgentConfig(ou_sigma_start=0.05, ou_sigma_end=0.05))
    xs = []
    for _ in range(4000):
        ag2.act(o, explore=True)
        xs.append(ag2.streams[0].noise[0])
    c = ag2.config
    expect = 0.05 * np.sqrt(c.ou_dt / (1 - (1 - c.ou_theta * c.ou_dt) ** 2))
    assert np.std(xs[500:]) == pytest.approx(expect, rel=0.35)


def test_checkpoint_round_trip_identical_actions_and_counters(tmp_path):
    cfg = AgentConfig(warmup_steps=20, batch_size=8, curriculum=True,
                      curriculum_initial_threshold=0.01)
    ag = NAFAgent(3, 5, cfg, seed=3)
    _fill(ag, 120, episode_len=15)
    o = np.array([0.1, -0.2, 0.3])
    ag.observe(o, ag.act(o, True, stream=2), 0.0, o, False, stream=2)   # stream-2 noise state
    path = ag.save(tmp_path / 'ck.pt')
    assert not [p for p in os.listdir(tmp_path) if p.endswith('.tmp')]
    torch.load(path, weights_only=True)                # loadable by the safe loader
    b = NAFAgent.load(path)
    assert (b.total_steps, b.episodes, b.updates) == (ag.total_steps, ag.episodes, ag.updates)
    assert b.success_threshold == ag.success_threshold == 0.01
    assert b.buffer_size == ag.buffer_size and torch.equal(b.buffer[:b.buffer_size],
                                                           ag.buffer[:ag.buffer_size])
    for s in (0, 2):
        assert np.array_equal(ag.act(o, explore=False), b.act(o, explore=False))
        assert np.array_equal(ag.act(o, True, stream=s), b.act(o, True, stream=s))
    # identical learning afterwards (optimiser state, sampling RNG, noise RNG restored)
    ra, rb = ag.update(), b.update()
    assert ra == rb
    for x, y in zip(ag.net.parameters(), b.net.parameters()):
        assert torch.equal(x, y)
    # load_state in place, and the shape check
    c = NAFAgent(3, 5, cfg, seed=99)
    c.load_state(path)
    assert c.total_steps == ag.total_steps - 0 and np.array_equal(
        c.act(o, False), NAFAgent.load(path).act(o, False))
    with pytest.raises(CheckpointError, match='act_dim'):
        NAFAgent(3, 6, cfg).load_state(path)
    with pytest.raises(CheckpointError):
        NAFAgent(3, 5, AgentConfig(hidden_mu=[16, 32])).load_state(path)


class _Evil:
    def __reduce__(self):
        return (os.system, ('touch ' + str(_Evil.flag),))


def test_save_hands_over_before_replacing_once_the_new_file_is_complete(tmp_path):
    """The node keeps the replaced checkpoint as checkpoint_previous.pt in before_replace: by
    then the new file must be complete and the old one still in place."""
    ag = NAFAgent(3, 6, AgentConfig(), seed=0)
    path = tmp_path / 'c.pt'
    ag.save(path)
    old = path.read_bytes()
    ag.total_steps = 7
    seen = {}

    def hook():
        tmps = list(tmp_path.glob('c.pt.*.tmp'))
        seen['old in place'] = path.read_bytes() == old
        seen['new complete'] = len(tmps) == 1 and int(torch.load(
            tmps[0], weights_only=True)['counters']['total_steps']) == 7
    ag.save(path, before_replace=hook)
    assert seen == {'old in place': True, 'new complete': True}
    assert NAFAgent.load(path).total_steps == 7 and not list(tmp_path.glob('*.tmp'))


def test_malicious_and_foreign_checkpoints_refused(tmp_path):
    flag = tmp_path / 'pwned'
    _Evil.flag = flag
    evil = tmp_path / 'evil.pt'
    with open(evil, 'wb') as f:
        pickle.dump({'format': 'muscle_naf/naf_agent', 'x': _Evil()}, f)
    with pytest.raises(CheckpointError, match='safe loader'):
        NAFAgent.load(evil)
    assert not flag.exists()
    torch.save({'hello': torch.zeros(2)}, tmp_path / 'foreign.pt')
    with pytest.raises(CheckpointError, match='not a muscle_naf'):
        NAFAgent.load(tmp_path / 'foreign.pt')
    (tmp_path / 'junk.pt').write_bytes(b'not a checkpoint at all')
    with pytest.raises(CheckpointError):
        NAFAgent.load(tmp_path / 'junk.pt')
    with pytest.raises(CheckpointError, match='no such'):
        NAFAgent.load(tmp_path / 'missing.pt')


DATA = pathlib.Path(__file__).parent / 'data'


@pytest.mark.parametrize('name', ['fused_layout_s', 'fused_layout_as_avg'])
def test_checkpoint_of_the_fused_layout_loads_exactly(name, tmp_path):
    """Checkpoints up to 9911a5c (version 1) kept mu, V and L in one block-diagonal MLP.
    test/data/make_fused_layout_checkpoints.py wrote these with that commit's code, with mu
    on three probes before and after one more update; the split layout must reproduce both
    (weights and Adam moments sliced, not re-learned) and re-save as version 2."""
    exp = json.loads((DATA / 'fused_layout_expected.json').read_text())[name]
    ag = NAFAgent.load(DATA / f'{name}.pt')
    assert torch.load(DATA / f'{name}.pt', weights_only=True)['version'] == 1
    probe = np.array(exp['probe'], np.float32)
    np.testing.assert_allclose([ag.mu(p) for p in probe], exp['mu'], rtol=0, atol=1e-6)
    assert ag.update() is not None
    np.testing.assert_allclose([ag.mu(p) for p in probe], exp['mu_after_update'], rtol=0, atol=1e-7)
    np.testing.assert_allclose([ag.mu(p, averaged=True) for p in probe],
                               exp['greedy_after_update'], rtol=0, atol=1e-7)
    np.testing.assert_allclose(ag.target_v(ag.normalize_obs(probe)), exp['target_v_after_update'],
                               rtol=0, atol=1e-5)
    again = NAFAgent.load(ag.save(tmp_path / 'v2.pt'))
    assert torch.load(tmp_path / 'v2.pt', weights_only=True)['version'] == 2
    assert _same(list(again.net.parameters()), list(ag.net.parameters()))
    # a fused checkpoint into an agent of another shape: a clear error, not a crash
    with pytest.raises(CheckpointError, match='does not fit'):
        NAFAgent.load(DATA / f'{name}.pt', AgentConfig(**dict(exp['config'], hidden_mu=[8])))


def test_nan_guard_leaves_weights_intact(tmp_path):
    ag = NAFAgent(3, 4, AgentConfig(warmup_steps=10, batch_size=4), seed=0)
    _fill(ag, 30, episode_len=10)
    good = [p.detach().clone() for p in ag.net.parameters()]
    opt_state = [t.clone() for t in ag._exp_avgs]
    updates = ag.updates
    # inject a non-finite reward into the back buffer -> non-finite loss
    ag.buffer[:ag.buffer_size, ag._col_r] = float('nan')
    with pytest.raises(NonFiniteError, match='weights left unchanged'):
        ag.update()
    assert ag.updates == updates
    assert all(torch.equal(a, b) for a, b in zip(good, ag.net.parameters()))
    assert all(torch.equal(a, b) for a, b in zip(opt_state, ag._exp_avgs))
    path = ag.save(tmp_path / 'after_nan.pt')
    b = NAFAgent.load(path)
    assert all(torch.equal(a, p) for a, p in zip(good, b.net.parameters()))
    # an injected inf loss through the generic path
    ag.buffer[:ag.buffer_size, ag._col_r] = 0.0
    q = ag.q_terms(torch.zeros(2, 3), torch.zeros(2, 4))[0]
    with pytest.raises(NonFiniteError):
        ag._apply((q * float('inf')).mean(), q)
    assert all(torch.equal(a, b) for a, b in zip(good, ag.net.parameters()))
    # a non-finite action is refused too
    with torch.no_grad():
        ag.net.mu_weights[-1][:, 0] = float('nan')
    with pytest.raises(NonFiniteError, match='action'):
        ag.act(np.ones(3), explore=False)


@pytest.mark.parametrize('flush', [True, False])
def test_flush_denormal_is_set_in_the_thread_that_updates(flush):
    """Denormal Adam moments made the fused Adam step ~8x slower (config/agent.yaml). The CPU
    mode is per thread (a new thread inherits its creator's), so it is set by update()."""
    seen = {}

    def worker():
        torch.set_flush_denormal(False)
        ag = NAFAgent(3, 2, AgentConfig(warmup_steps=4, batch_size=4, flush_denormal=flush))
        _fill(ag, 12, episode_len=4)
        seen['updates'] = ag.updates
        seen['tiny'] = (torch.tensor([1e-39]) * 1.0).item()

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert seen['updates'] > 0
    assert (seen['tiny'] == 0.0) == flush
    assert flush or seen['tiny'] == pytest.approx(1e-39, rel=1e-3)


def test_curriculum_shrinks_threshold():
    cfg = AgentConfig(curriculum=True, curriculum_window=10, curriculum_success_rate=0.8,
                      curriculum_factor=0.5, curriculum_min_threshold=0.001)
    ag = NAFAgent(3, 2, cfg)
    assert ag.success_threshold is None
    ag.set_success_threshold(0.005)                 # trainer: from the env's own threshold
    assert ag.success_threshold == 0.005
    for i in range(10):
        ag.end_episode(success=i % 2 == 0)           # 50 %: no change
    assert ag.success_threshold == 0.005
    for i in range(10):
        ag.end_episode(success=True)
    assert ag.success_threshold == 0.0025
    for _ in range(40):
        ag.end_episode(success=True)
    assert ag.success_threshold == 0.001            # floor
    off = NAFAgent(3, 2, AgentConfig())
    off.set_success_threshold(0.005)
    assert off.success_threshold is None            # disabled: env left alone


def test_observation_scaling_maps_the_box_to_unit_range_and_survives_checkpoints(tmp_path):
    lo, hi = np.array([-0.1, -0.1, 0.0]), np.array([0.1, 0.1, np.inf])   # last dim unbounded
    ag = NAFAgent(3, 2, AgentConfig(warmup_steps=0, batch_size=2), seed=0, obs_low=lo,
                  obs_high=hi)
    assert np.allclose(ag.normalize_obs([-0.1, 0.1, 7.0]), [-1.0, 1.0, 7.0])
    assert np.allclose(ag.normalize_obs([0.0, 0.05, 0.0]), [0.0, 0.5, 0.0])
    # the networks see the scaled observation: mu(raw) == mu of an unscaled twin at scaled obs
    twin = NAFAgent(3, 2, AgentConfig(obs_normalize=False), seed=0, obs_low=lo, obs_high=hi)
    twin.net.load_state_dict(ag.net.state_dict())
    twin._refresh_views()
    raw = np.array([0.03, -0.07, 0.2])
    assert np.allclose(ag.mu(raw), twin.mu(ag.normalize_obs(raw)))
    assert np.allclose(twin.normalize_obs(raw), raw)          # obs_normalize=False: identity
    # replay rows hold scaled observations
    ag.observe(raw, [0.5, 0.5], 1.0, 2 * raw, False)
    ag.end_episode()
    assert np.allclose(ag.buffer[0, :3].numpy(), ag.normalize_obs(raw))
    assert np.allclose(ag.buffer[0, -3:].numpy(), ag.normalize_obs(2 * raw))
    # the checkpoint keeps the scaling the networks were trained with, even if the config
    # handed to load() says otherwise
    path = ag.save(tmp_path / 'ck.pt')
    for cfg in (None, AgentConfig(obs_normalize=False)):
        b = NAFAgent.load(path, config=cfg)
        assert np.array_equal(b.mu(raw), ag.mu(raw))
    # a checkpoint from before scaling existed (no scaling keys) loads as identity
    st = torch.load(path, weights_only=True)
    for k in ('obs_centre', 'obs_inv_half', 'obs_low', 'obs_high'):
        st.pop(k)
    torch.save(st, tmp_path / 'old.pt')
    assert np.allclose(NAFAgent.load(tmp_path / 'old.pt').normalize_obs(raw), raw)
    # malformed scaling is refused with a clear error
    st['obs_centre'] = torch.zeros(3)
    st['obs_inv_half'] = torch.tensor([1.0, float('nan'), 1.0])
    torch.save(st, tmp_path / 'bad.pt')
    with pytest.raises(CheckpointError, match='observation scaling'):
        NAFAgent.load(tmp_path / 'bad.pt')


def test_for_env_takes_both_boxes():
    import gymnasium as gym
    import muscle_sim_node.envs  # noqa: F401
    env = gym.make('point2d_14')
    ag = NAFAgent.for_env(env, AgentConfig(), seed=0)
    assert (ag.obs_dim, ag.act_dim) == (3, 14)
    assert np.allclose(ag.normalize_obs(env.observation_space.high), 1.0)
    assert np.allclose(ag.normalize_obs(env.observation_space.low), -1.0)
    env.close()


def test_relabelled_rows_follow_the_episode_but_are_not_env_steps():
    ag = NAFAgent(3, 2, AgentConfig(warmup_steps=0, batch_size=2), seed=0)
    o = np.array([0.1, 0.0, 0.2])
    for _ in range(3):
        ag.observe(o, [0.2, 0.3], -1.0, o, False)
        ag.observe_relabelled(2 * o, [0.2, 0.3], 5.0, 2 * o, True)
    assert ag.total_steps == 3 and ag.episode_length() == 3 and ag.buffer_size == 0
    ag.discard_episode()                      # a lost episode takes its relabelled rows along
    assert ag.episode_length() == 0 and ag.buffer_size == 0
    ag.observe(o, [0.2, 0.3], -1.0, o, False)
    ag.observe_relabelled(2 * o, [0.2, 0.3], 5.0, 2 * o, True)
    ag.end_episode()
    assert ag.buffer_size == 2 and ag.total_steps == 4
    rows = ag.buffer[:2].numpy()
    assert rows[1, 5] == 5.0 and rows[1, 6] == 0.0          # reward omega, terminal
    assert np.allclose(rows[1, :3], 2 * o)


def test_future_relabeller_uses_later_positions_only():
    from naf_agent_node.hindsight import FutureRelabeller
    fr = FutureRelabeller(k=3, seed=0)
    ps = [np.array([0.001 * i, 0.0, 0.0]) for i in range(6)]
    for t in range(1, 6):
        fr.add([0.1 * t], ps[t - 1], ps[t], t)
    seen = []

    def relabel(p, step, goal, prev):
        seen.append((step, float(goal[0])))
        return np.asarray(goal), -1.0, False
    out = list(fr.relabelled(relabel, episode=0))
    assert len(out) == 3 * 4 and not fr.steps          # k per step but the last; cleared
    assert all(goal > 0.001 * step - 1e-12 for step, goal in seen)   # goals come from later
    again = FutureRelabeller(k=3, seed=0)
    for t in range(1, 6):
        again.add([0.1 * t], ps[t - 1], ps[t], t)
    seen_first, seen[:] = list(seen), []
    list(again.relabelled(relabel, episode=0))
    assert seen == seen_first                            # deterministic per (seed, episode)


def test_policy_average_is_the_polyak_average_of_the_weights_and_survives_checkpoints(tmp_path):
    beta = 0.9
    cfg = AgentConfig(warmup_steps=20, batch_size=8, policy_average=beta)
    ag = NAFAgent(3, 4, cfg, seed=2)
    _fill(ag, 40, episode_len=20)                         # past warm-up
    o = np.array([0.2, -0.1, 0.4])
    # the rate warms up as t / (t + 5), capped by beta
    assert ag.average_rate(0) == 0.0 and ag.average_rate(20) == 0.8
    assert ag.average_rate(10_000) == beta
    # one update, checked against the formula w_avg <- b_t w_avg + (1 - b_t) w
    avg0 = [p.detach().clone() for p in ag.avg.parameters()]
    ag.observe(o, ag.act(o, True), -1.0, o, False)
    b_t = ag.average_rate(ag.updates + 1)
    assert ag.update() is not None
    for a0, a1, w in zip(avg0, ag.avg.parameters(), ag.net.parameters()):
        torch.testing.assert_close(a1, b_t * a0 + (1 - b_t) * w.detach(), rtol=1e-6, atol=1e-7)
    for m, w in zip(ag.avg.param_masks(), ag.avg.parameters()):   # V, L still separate
        assert m is None or not bool((w[m == 0] != 0).any())
    # greedy actions come from the average, exploration from the online network
    assert np.allclose(ag.act(o, explore=False), ag.mu(o, averaged=True), atol=1e-6)
    assert not np.allclose(ag.mu(o, averaged=True), ag.mu(o), atol=1e-6)
    off = NAFAgent(3, 4, AgentConfig(warmup_steps=20, batch_size=8), seed=2)
    _fill(off, 40, episode_len=20)
    assert off.avg is None and np.array_equal(off.mu(o, averaged=True), off.mu(o))
    # checkpoints keep the average; one saved without it starts the average from its weights
    path = ag.save(tmp_path / 'avg.pt')
    b = NAFAgent.load(path)
    assert np.array_equal(b.act(o, explore=False), ag.act(o, explore=False))
    plain = off.save(tmp_path / 'plain.pt')
    c = NAFAgent(3, 4, cfg, seed=7)
    c.load_state(plain)
    assert np.allclose(c.act(o, explore=False), off.act(o, explore=False), atol=1e-6)
    with pytest.raises(Exception, match='policy_average'):
        AgentConfig(policy_average=1.0).validate()


def test_hindsight_bc_pairs_follow_the_dual_buffer_and_pull_mu_onto_them(tmp_path):
    # hindsight_bc: (achieved position, action) pairs are staged per stream like the replay,
    # reach the pair buffer only at episode end, are dropped with a discarded episode, are
    # stored normalised (observation box -> [-1, 1], action bounds -> [0, 1]), survive a
    # checkpoint, and the regression term moves mu towards the labelled action
    cfg = AgentConfig(warmup_steps=0, batch_size=4, buffer_capacity=40, hindsight=True,
                      hindsight_bc=1.0, lr=0.01)
    ag = NAFAgent(2, 3, cfg, seed=0, action_low=-1.0, action_high=1.0,
                  obs_low=[-0.1, -0.1], obs_high=[0.1, 0.1])
    reached, label = np.array([0.05, -0.05]), np.array([0.5, -1.0, 1.0])
    for ep in range(4):
        for _ in range(3):
            ag.observe(reached, label, 5.0, reached, False, stream=ep % 2)
            ag.observe_achieved(reached, label, stream=ep % 2)
            assert ag.bc_size == 3 * ep                      # running episode: not sampled
        ag.end_episode(stream=ep % 2)
        assert ag.bc_size == 3 * (ep + 1)
    assert np.allclose(ag.bc_buffer[0].numpy(), [0.5, -0.5, 0.75, 0.0, 1.0])
    ag.observe_achieved(reached, label)
    ag.discard_episode()
    ag.end_episode()
    assert ag.bc_size == 12
    # the pairs are sampled by update(): mu at the reached observation moves to the label
    before = np.abs(ag.mu(reached) - label).sum()
    for _ in range(300):
        ag.update()
    after = np.abs(ag.mu(reached) - label).sum()
    assert after < 0.5 * before, (before, after)
    # checkpoint round trip, and an agent without the term neither stores nor needs pairs
    b = NAFAgent.load(ag.save(tmp_path / 'bc.pt'))
    assert b.bc_size == ag.bc_size and torch.equal(b.bc_buffer[:b.bc_size],
                                                   ag.bc_buffer[:ag.bc_size])
    assert ag.update() == b.update()
    off = NAFAgent(2, 3, AgentConfig(hindsight=True), seed=0)
    off.observe_achieved(reached, label)
    off.end_episode()
    assert off.bc_size == 0 and 'bc_buffer' not in off.state_dict(include_buffer=True)
    off.load_state(tmp_path / 'bc.pt')                     # pairs ignored, not an error
    assert off.bc_size == 0


def test_hindsight_model_learns_the_forward_map_and_steers_mu_through_it(tmp_path):
    # hindsight_model: the forward model f is fitted to the (achieved observation, action)
    # pairs, and the distal-teacher term moves mu so that f(mu(s)) = s. Pairs from a known
    # linear plant s = G a + c in which a has a redundant direction (3 actions, 2 coordinates):
    # no single label exists, only the position error counts. No behaviour cloning here.
    rng = np.random.default_rng(0)
    G = np.array([[0.06, -0.06, 0.0], [0.03, 0.03, -0.06]])
    c = np.array([0.0, 0.01])

    def plant(a):
        return G @ a + c

    cfg = AgentConfig(warmup_steps=0, batch_size=16, buffer_capacity=4000, hindsight=True,
                      hindsight_model=10.0, hidden_model=[32, 32], lr=0.003, lr_end=0.0)
    ag = NAFAgent(2, 3, cfg, seed=0, obs_low=[-0.1, -0.1], obs_high=[0.1, 0.1])
    assert ag.net.model_weights[0].shape == (3, 32) and ag.net.model_weights[-1].shape == (32, 2)
    # updates before the pair ring holds a batch (it fills at episode ends; the ROS node can
    # start updating first): the model stands still, both backward paths
    for backward in ('manual', 'autograd'):
        early = NAFAgent(2, 3, dataclasses.replace(cfg, backward=backward), seed=0)
        for _ in range(20):
            early.observe(plant(np.full(3, 0.5)), np.full(3, 0.5), 5.0, plant(np.full(3, 0.5)), True)
        early.end_episode()
        model0 = [w.detach().clone() for w in early.net.model_weights]
        assert early.bc_size == 0 and 'model_loss' not in early.update()
        assert _same(model0, list(early.net.model_weights))
    for ep in range(100):
        for _ in range(20):
            a = rng.uniform(0.2, 0.8, 3)
            ag.observe(plant(a), a, 5.0, plant(a), True)
            ag.observe_achieved(plant(a), a)
        ag.end_episode()
    targets = [plant(rng.uniform(0.3, 0.7, 3)) for _ in range(50)]

    def plant_error():   # m, of the real plant under mu
        return float(np.mean([np.linalg.norm(plant(ag.mu(t)) - t) for t in targets]))

    before = plant_error()
    fits = [ag.update()['model_loss'] for _ in range(1500)]
    after = plant_error()
    assert np.mean(fits[-100:]) < 0.05 * np.mean(fits[:100]), (fits[:3], fits[-3:])
    assert after < 0.3 * before, (before, after)
    # the model's weights are parameters of the net: checkpointed, and the next update agrees
    b = NAFAgent.load(ag.save(tmp_path / 'model.pt'))
    assert _same(list(b.net.model_weights), list(ag.net.model_weights))
    assert ag.update() == b.update()
    # an agent without the model has none, and a checkpoint with one does not fit it
    off = NAFAgent(2, 3, AgentConfig(hindsight=True), seed=0)
    assert len(off.net.model_weights) == 0
    with pytest.raises(CheckpointError, match='saved with the forward model'):
        off.load_state(tmp_path / 'model.pt')
    with pytest.raises(CheckpointError, match='saved without the forward model'):
        ag.load_state(off.save(tmp_path / 'no_model.pt'))
    assert NAFAgent.load(tmp_path / 'no_model.pt').config.hindsight_model == 0   # own config
