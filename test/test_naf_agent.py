"""NAF agent mechanics: target updates, dual buffer, OU schedule, streams, checkpoints, guards."""
import dataclasses
import threading

import numpy as np
import pytest
import torch

from naf_agent_node import kernel
from naf_agent_node.agent import CheckpointError, NAFAgent, NonFiniteError
from naf_agent_node.config import AgentConfig, ConfigError
from learner_helpers import back_rows as _rows, fill as _fill

torch.set_num_threads(1)


def _target_params(ag):
    return [p.detach().clone() for p in ag.target.parameters()]


def _same(a, b):
    return all(torch.equal(x, y) for x, y in zip(a, b))


def _col_r(ag):
    return ag.obs_dim + ag.act_dim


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


def test_back_buffer_never_holds_running_episode():
    ag = NAFAgent(3, 2, AgentConfig(warmup_steps=0, batch_size=2, buffer_capacity=64), seed=0)
    rng = np.random.default_rng(0)
    for ep in range(20):
        marker = 100.0 + ep                         # reward tags the episode
        for t in range(int(rng.integers(3, 9))):
            o = rng.uniform(-1, 1, 3)
            ag.observe(o, ag.act(o, True), marker, o, False)
            assert not bool((_rows(ag)[:, _col_r(ag)] == marker).any())
            ag.update()
        ag.end_episode()
        assert bool((_rows(ag)[:, _col_r(ag)] == marker).any())
    assert ag.replay.back.size == 64                 # ring buffer wrapped
    assert ag.updates > 0
    # discard_episode drops a partial episode
    n0 = ag.replay.back.size
    o = np.zeros(3)
    ag.observe(o, ag.act(o, True), 999.0, o, False)
    ag.discard_episode()
    ag.end_episode()
    assert not bool((ag.replay.back.data[:, _col_r(ag)] == 999.0).any())
    assert ag.replay.back.size == n0


def test_streams_have_separate_episode_buffers_and_noise():
    ag = NAFAgent(3, 3, AgentConfig(warmup_steps=0, batch_size=1), seed=0)
    o = np.zeros(3)
    for _ in range(5):
        ag.observe(o, ag.act(o, True, stream=0), 1.0, o, False, stream=0)
        ag.observe(o, ag.act(o, True, stream=1), 2.0, o, False, stream=1)
    assert not np.allclose(ag.noise.states[0], ag.noise.states[1])
    assert ag.replay.streams[0].transitions.length == ag.replay.streams[1].transitions.length == 5
    ag.end_episode(stream=1)
    rows = _rows(ag)
    assert ag.replay.back.size == 5 and bool((rows[:, _col_r(ag)] == 2.0).all())
    assert ag.episode_length(0) == 5 and ag.episode_length(1) == 0
    assert ag.replay.streams[1].transitions.length == 0
    assert np.all(ag.noise.states[1] == 0) and not np.all(ag.noise.states[0] == 0)
    assert ag.total_steps == 10 and ag.episodes == 1
    # terminal flag stored as not_done = 0
    ag.observe(o, ag.act(o, True, stream=0), 5.0, o, True, stream=0)
    ag.end_episode(stream=0)
    rows, nd = _rows(ag), _col_r(ag) + 1
    assert ag.replay.back.size == 11
    assert rows[-1, nd] == 0.0 and bool((rows[:-1, nd] == 1.0).all())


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
    assert 0 not in ag.noise.states                  # greedy acting touches no noise state
    # OU stationary spread ~ sigma * sqrt(dt / (1 - (1 - theta dt)^2))
    ag2 = NAFAgent(3, 1, AgentConfig(ou_sigma_start=0.05, ou_sigma_end=0.05))
    xs = []
    for _ in range(4000):
        ag2.act(o, explore=True)
        xs.append(ag2.noise.states[0][0])
    c = ag2.config
    expect = 0.05 * np.sqrt(c.ou_dt / (1 - (1 - c.ou_theta * c.ou_dt) ** 2))
    assert np.std(xs[500:]) == pytest.approx(expect, rel=0.35)


def test_nan_guard_leaves_weights_intact(tmp_path):
    ag = NAFAgent(3, 4, AgentConfig(warmup_steps=10, batch_size=4), seed=0)
    _fill(ag, 30, episode_len=10)
    good = [p.detach().clone() for p in ag.net.parameters()]
    opt_state = [t.clone() for t in ag.optim.exp_avgs]
    steps = ag.optim.step_count.clone()
    updates = ag.updates
    assert updates > 0 and any(bool(t.abs().sum() > 0) for t in opt_state)

    def unchanged(agent):
        return (all(torch.equal(a, b) for a, b in zip(good, agent.net.parameters())) and
                all(torch.equal(a, b) for a, b in zip(opt_state, agent.optim.exp_avgs)) and
                torch.equal(steps, agent.optim.step_count))
    # inject a non-finite reward into the back buffer -> non-finite loss
    size = ag.replay.back.size
    ag.replay.back.data[:size, _col_r(ag)] = float('nan')
    with pytest.raises(NonFiniteError, match='weights left unchanged'):
        ag.update()
    assert ag.updates == updates and unchanged(ag)
    path = ag.save(tmp_path / 'after_nan.pt')
    b = NAFAgent.load(path)
    assert all(torch.equal(a, p) for a, p in zip(good, b.net.parameters()))
    ag.replay.back.data[:size, _col_r(ag)] = 0.0
    # the optimiser's own guard: an inf loss, then a NaN gradient with a finite loss (zero
    # gradients would still move the weights through Adam's momentum)
    grads = [torch.zeros_like(p) for p in ag.net.parameters()]
    with pytest.raises(NonFiniteError, match='loss=inf'):
        ag.optim.step(grads, torch.tensor(float('inf')), torch.zeros(2), 0.01)
    assert unchanged(ag)
    grads[0][0, 0] = float('nan')
    with pytest.raises(NonFiniteError, match='non-finite gradients=True'):
        ag.optim.step(grads, torch.tensor(0.5), torch.zeros(2), 0.01)
    assert unchanged(ag)
    assert ag.update() is not None and not unchanged(ag)      # and it learns again
    # a non-finite action is refused too
    with torch.no_grad():
        ag.net.mu_weights[-1][:, 0] = float('nan')
    with pytest.raises(NonFiniteError, match='action'):
        ag.act(np.ones(3), explore=False)


@pytest.mark.parametrize('flush', [True, False])
@pytest.mark.parametrize('use_kernel', [True, False])
def test_updates_flush_denormals_and_leave_the_callers_mode_as_it_was(flush, use_kernel,
                                                                      monkeypatch):
    """Denormal Adam moments make the fused Adam step ~8x slower (config/agent.yaml): update()
    flushes them to zero while it runs, and restores the calling thread's mode after (the CPU
    mode is per thread: the caller's own numerics, e.g. hypothesis's subnormal floats, stay
    as they were)."""
    from naf_agent_node import agent as agent_module
    from naf_agent_node.float_mode import flushing_now
    seen = {'during': []}
    inner = agent_module.NAFAgent._kernel_result if use_kernel else \
        agent_module.NAFAgent._autograd_update

    def spy(self, *args):
        seen['during'].append(flushing_now())
        return inner(self, *args)
    monkeypatch.setattr(agent_module.NAFAgent,
                        '_kernel_result' if use_kernel else '_autograd_update', spy)

    def worker():
        torch.set_flush_denormal(False)
        ag = NAFAgent(3, 2, AgentConfig(warmup_steps=4, batch_size=4, flush_denormal=flush,
                                        backward='cpp' if use_kernel else 'autograd'))
        _fill(ag, 12, episode_len=4)
        seen['updates'] = ag.updates
        seen['after'] = flushing_now()
        seen['tiny'] = (torch.tensor([1e-39]) * 1.0).item()

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert seen['updates'] > 0 and len(seen['during']) == seen['updates']
    assert all(d == flush for d in seen['during'])
    assert not seen['after'] and seen['tiny'] == pytest.approx(1e-39, rel=1e-3)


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
    # the inverses the diagnostics use
    assert np.allclose(ag.observation_from_normalized([-1.0, 0.5, 7.0]), [-0.1, 0.05, 7.0])
    assert np.allclose(ag.action_from_unit(ag.unit_action([0.2, 0.9])), [0.2, 0.9])
    # the networks see the scaled observation: mu(raw) == mu of an unscaled twin at scaled obs
    twin = NAFAgent(3, 2, AgentConfig(obs_normalize=False), seed=0, obs_low=lo, obs_high=hi)
    twin.net.load_state_dict(ag.net.state_dict())     # in place: mu's numpy views follow
    raw = np.array([0.03, -0.07, 0.2])
    assert np.allclose(ag.mu(raw), twin.mu(ag.normalize_obs(raw)))
    assert np.allclose(twin.normalize_obs(raw), raw)          # obs_normalize=False: identity
    # replay rows hold scaled observations
    ag.observe(raw, [0.5, 0.5], 1.0, 2 * raw, False)
    ag.end_episode()
    assert not np.allclose(ag.normalize_obs(raw), raw)
    assert np.allclose(ag.replay.back.np[0, :3], ag.normalize_obs(raw))
    assert np.allclose(ag.replay.back.np[0, -3:], ag.normalize_obs(2 * raw))
    # the checkpoint keeps the scaling the networks were trained with, even if the config
    # handed to load() says otherwise
    path = ag.save(tmp_path / 'ck.pt')
    for cfg in (None, AgentConfig(obs_normalize=False)):
        b = NAFAgent.load(path, config=cfg)
        assert np.array_equal(b.mu(raw), ag.mu(raw))
    # missing or malformed scaling is refused with a clear error
    st = torch.load(path, weights_only=True)
    for k in ('obs_centre', 'obs_inv_half'):
        torch.save({x: v for x, v in st.items() if x != k}, tmp_path / 'missing.pt')
        with pytest.raises(CheckpointError, match='observation scaling'):
            NAFAgent.load(tmp_path / 'missing.pt')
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
    assert ag.total_steps == 3 and ag.episode_length() == 3 and ag.replay.back.size == 0
    assert ag.replay.streams[0].transitions.length == 6
    ag.discard_episode()                      # a lost episode takes its relabelled rows along
    assert ag.episode_length() == 0 and ag.replay.back.size == 0
    ag.observe(o, [0.2, 0.3], -1.0, o, False)
    ag.observe_relabelled(2 * o, [0.2, 0.3], 5.0, 2 * o, True)
    ag.end_episode()
    assert ag.replay.back.size == 2 and ag.total_steps == 4
    rows = _rows(ag).numpy()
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
            assert ag.replay.back_pairs.size == 3 * ep       # running episode: not sampled
        assert ag.replay.streams[ep % 2].pairs.length == 3
        ag.end_episode(stream=ep % 2)
        assert ag.replay.back_pairs.size == 3 * (ep + 1)
    assert np.allclose(ag.replay.back_pairs.np[0], [0.5, -0.5, 0.75, 0.0, 1.0])
    ag.observe_achieved(reached, label)
    ag.discard_episode()
    ag.end_episode()
    assert ag.replay.back_pairs.size == 12
    # the pairs are sampled by update(): mu at the reached observation moves to the label
    before = np.abs(ag.mu(reached) - label).sum()
    for _ in range(300):
        ag.update()
    after = np.abs(ag.mu(reached) - label).sum()
    assert after < 0.5 * before, (before, after)
    # checkpoint round trip, and an agent without the term neither stores nor needs pairs
    b = NAFAgent.load(ag.save(tmp_path / 'bc.pt'))
    pairs = ag.replay.back_pairs
    assert b.replay.back_pairs.size == pairs.size and torch.equal(
        b.replay.back_pairs.data[:pairs.size], pairs.data[:pairs.size])
    assert ag.update() == b.update()
    off = NAFAgent(2, 3, AgentConfig(hindsight=True), seed=0)
    off.observe_achieved(reached, label)
    off.end_episode()
    assert off.replay.back_pairs.size == 0
    assert 'bc_buffer' not in off.state_dict(include_buffer=True)
    off.load_state(tmp_path / 'bc.pt')                     # pairs ignored, not an error
    assert off.replay.back_pairs.size == 0


_G = np.array([[0.06, -0.06, 0.0], [0.03, 0.03, -0.06]])
_C = np.array([0.0, 0.01])


def _plant(a):
    """A linear plant: the position s = G a + c an excitation a reaches."""
    return _G @ a + _C


def _plant_episode(agent, rng, pairs: int):
    """20 steps of the linear plant, the first `pairs` of them also staged as pairs."""
    for i in range(20):
        a = rng.uniform(0.2, 0.8, 3)
        agent.observe(_plant(a), a, 5.0, _plant(a), True)
        if i < pairs:
            agent.observe_achieved(_plant(a), a)
    agent.end_episode()


@pytest.mark.parametrize('backward', ['autograd', 'cpp'])
def test_updates_before_the_pair_ring_holds_a_batch_leave_the_forward_model_alone(backward):
    """The pair ring fills at episode ends, and the ROS node can start updating before it
    holds a batch: such updates fit no model (and report no model_loss); once it holds one,
    they do."""
    if backward == 'cpp' and kernel.load() is None:
        pytest.skip(f'the C++ update kernel is not available: {kernel.failure()}')
    cfg = AgentConfig(warmup_steps=0, batch_size=16, hindsight=True, hindsight_model=10.0,
                      hidden_model=[8, 8], backward=backward)
    ag = NAFAgent(2, 3, cfg, seed=0, obs_low=[-0.1, -0.1], obs_high=[0.1, 0.1])
    assert (ag._kernel is not None) == (backward == 'cpp')
    rng = np.random.default_rng(0)

    def episode(pairs):
        _plant_episode(ag, rng, pairs)

    def weights(ws):
        return [w.detach().clone() for w in ws]
    episode(pairs=10)
    assert ag.replay.back_pairs.size == 10 < cfg.batch_size
    model0, mu0 = weights(ag.net.model_weights), weights(ag.net.mu_weights)
    out = ag.update()
    assert out is not None and 'model_loss' not in out
    assert _same(model0, list(ag.net.model_weights))
    assert not _same(mu0, list(ag.net.mu_weights))
    episode(pairs=10)
    out = ag.update()
    assert np.isfinite(out['model_loss']) and not _same(model0, list(ag.net.model_weights))


def test_the_distal_teachers_edge_excitations(tmp_path):
    """hindsight_model_edge: each update with pairs draws that many excitations, each
    component at 0 or 1 with probability hindsight_model_edge_bound (objective.py, term 3),
    from the agent's sampling generator (checkpointed: a loaded agent draws the same); none
    before the pair ring holds a batch, and none without the option, whose generator then
    draws the same indices as with it (the edge draw comes after them)."""
    cfg = AgentConfig(warmup_steps=0, batch_size=16, hindsight=True, hindsight_model=10.0,
                      hidden_model=[8, 8], hindsight_model_edge=400,
                      hindsight_model_edge_bound=0.75)
    ag = NAFAgent(2, 3, cfg, seed=0, obs_low=[-0.1, -0.1], obs_high=[0.1, 0.1])
    plain = NAFAgent(2, 3, dataclasses.replace(cfg, hindsight_model_edge=0), seed=0,
                     obs_low=[-0.1, -0.1], obs_high=[0.1, 0.1])
    def episode(pairs):   # the same steps for both agents
        for agent in (ag, plain):
            _plant_episode(agent, np.random.default_rng(pairs), pairs)
    episode(pairs=8)
    assert ag._sample()[2] is None is plain._sample()[2]  # 8 pairs < batch: no pair batch
    episode(pairs=20)
    ag.save(tmp_path / 'edge.pt')
    idx, pair_idx, edge = ag._sample()
    assert pair_idx is not None and edge.shape == (400, 3) and edge.dtype == torch.float32
    at_bound = ((edge == 0) | (edge == 1)).float().mean().item()
    assert 0.7 < at_bound < 0.8 and ((edge >= 0) & (edge <= 1)).all()
    assert 0.4 < (edge == 1).float().sum().item() / ((edge == 0) | (edge == 1)).sum().item() < 0.6
    again = NAFAgent.load(tmp_path / 'edge.pt')._sample()
    assert np.array_equal(again[0], idx) and torch.equal(again[2], edge)
    p_idx, p_pairs, p_edge = plain._sample()
    assert p_edge is None and np.array_equal(p_idx, idx) and np.array_equal(p_pairs, pair_idx)
    no_model = NAFAgent(2, 3, dataclasses.replace(cfg, hindsight_model=0.0), seed=0)
    assert no_model.config.hindsight_model_edge == 400 and len(no_model.net.model_weights) == 0
    for bad in ('hindsight_model_edge=-1', 'hindsight_model_edge_bound=1.5'):
        key, value = bad.split('=')
        with pytest.raises(ConfigError, match=key):
            dataclasses.replace(cfg, **{key: type(getattr(cfg, key))(value)}).validate()


def test_hindsight_model_learns_the_forward_map_and_steers_mu_through_it(tmp_path):
    # hindsight_model: the forward model f is fitted to the (achieved observation, action)
    # pairs, and the distal-teacher term moves mu so that f(mu(s)) = s. Pairs from a known
    # linear plant s = G a + c in which a has a redundant direction (3 actions, 2 coordinates):
    # no single label exists, only the position error counts. No behaviour cloning here.
    rng = np.random.default_rng(0)
    cfg = AgentConfig(warmup_steps=0, batch_size=16, buffer_capacity=4000, hindsight=True,
                      hindsight_model=10.0, hidden_model=[32, 32], lr=0.003, lr_end=0.0)
    ag = NAFAgent(2, 3, cfg, seed=0, obs_low=[-0.1, -0.1], obs_high=[0.1, 0.1])
    assert ag.net.model_weights[0].shape == (3, 32) and ag.net.model_weights[-1].shape == (32, 2)
    for ep in range(100):
        for _ in range(20):
            a = rng.uniform(0.2, 0.8, 3)
            ag.observe(_plant(a), a, 5.0, _plant(a), True)
            ag.observe_achieved(_plant(a), a)
        ag.end_episode()
    targets = [_plant(rng.uniform(0.3, 0.7, 3)) for _ in range(50)]

    def plant_error():   # m, of the real plant under mu
        return float(np.mean([np.linalg.norm(_plant(ag.mu(t)) - t) for t in targets]))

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
