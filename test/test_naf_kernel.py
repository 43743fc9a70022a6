"""The C++ update kernel (backward='cpp', naf_agent_node/csrc/naf_update.cpp) against the
objective's specification (objective.py, under autograd): its gradients, its updates, the
pipelined trainer against the sequential one, the in-flight guards, the non-finite guard,
checkpoints and the fallback.

The kernel is built on first use (g++ is part of this machine kind; tools/setup.sh installs
ninja and builds it). If it cannot be built these tests fail with the reason: the shipped
config relies on it.
"""
import dataclasses

import numpy as np
import pytest
import torch

from naf_agent_node import kernel, objective
from naf_agent_node.agent import NAFAgent, NonFiniteError
from naf_agent_node.config import AgentConfig, load_agent_config

torch.set_num_threads(1)


@pytest.fixture(scope='module', autouse=True)
def built():
    assert kernel.load() is not None, f'the C++ update kernel did not build: {kernel.failure()}'


def _filled(n, d=3, rows=200, pairs=100, seed=2, low=0.0, high=1.0, backward='cpp', **kw):
    """An agent whose replay and pair ring hold random rows (actions in [low, high]). Its
    observation box is anisotropic, so the distal teacher's landing weights are not all 1."""
    half = np.linspace(0.05, 0.1, d)
    ag = NAFAgent(d, n, AgentConfig(backward=backward, hindsight=True, warmup_steps=0, **kw),
                  seed=seed, action_low=low, action_high=high, obs_low=-half, obs_high=half)
    assert d == 1 or float(ag._landing_w_t.min()) < 0.5
    assert (ag._kernel is not None) == (backward == 'cpp')
    g = np.random.default_rng(0)
    r = np.zeros((rows, ag.replay.width), np.float32)
    r[:, :d] = g.uniform(-1, 1, (rows, d))
    r[:, d:d + n] = g.uniform(low, high, (rows, n))
    r[:, d + n] = g.normal(size=rows) * 3
    r[:, d + n + 1] = g.random(rows) > 0.1
    r[:, d + n + 2:] = g.uniform(-1, 1, (rows, d))
    ag.replay.back.push(r)
    if ag.replay.pairs_on:
        ag.replay.back_pairs.push(g.uniform(0, 1, (pairs, d + n)).astype(np.float32))
    return ag


PAIRS = {'none': {}, 'bc': dict(hindsight_bc=0.7),
         'model': dict(hindsight_model=1.3, hidden_model=[8, 16]),
         'bc+model': dict(hindsight_bc=0.7, hindsight_model=1.3, hidden_model=[8, 16]),
         'bc+model+edge': dict(hindsight_bc=0.7, hindsight_model=1.3, hidden_model=[8, 16],
                               hindsight_model_edge=7, hindsight_model_edge_bound=0.6)}


@pytest.mark.parametrize('kw', [dict(), dict(l_diag='exp'),
                                dict(hidden_mu=[8, 16], hidden_v=[16, 8], hidden_l=[12, 20])])
@pytest.mark.parametrize('n', [1, 6])
@pytest.mark.parametrize('pairs', list(PAIRS))
@pytest.mark.parametrize('with_pair_batch', [True, False])
def test_kernel_gradients_match_the_specification(kw, n, pairs, with_pair_batch):
    # non-unit action bounds on half the cases (both rescale a to the unit box)
    low, high = (0.0, 1.0) if n == 1 else (-0.5, 2.0)
    ag = _filled(n, low=low, high=high, **kw, **PAIRS[pairs])
    idx = np.arange(0, 64, 2)
    pair_idx = np.arange(5, 29) if with_pair_batch and pairs != 'none' else None
    edge = None
    if pair_idx is not None and 'edge' in pairs:   # the agent's draw: components at 0, 1, between
        edge = ag._sample()[2]
        assert edge.shape == (7, n) and ((edge == 0) | (edge == 1)).any() and \
            ((edge > 0) & (edge < 1)).any()
    grads, loss_k, q_k, fit_k = ag._kernel.gradients(
        torch.from_numpy(idx), None if pair_idx is None else torch.from_numpy(pair_idx), edge)
    batch = ag.replay.back.data[torch.from_numpy(idx)]
    pair_rows = None if pair_idx is None else ag.replay.back_pairs.data[torch.from_numpy(pair_idx)]
    ref = objective.losses(ag.net, ag.target, batch, pair_rows, ag.config, ag._low_t, ag._scale_t,
                           ag._landing_w_t, edge)
    params = list(ag.net.parameters())
    ref_grads = torch.autograd.grad(ref.total, params, allow_unused=True)
    assert torch.allclose(loss_k, ref.td.detach(), rtol=1e-5, atol=1e-6)
    assert torch.allclose(q_k, ref.q.detach(), rtol=1e-5, atol=1e-5)
    assert (fit_k is not None) == (ref.model_fit is not None) == \
        ('model' in pairs and pair_idx is not None)
    if fit_k is not None:
        assert torch.allclose(fit_k, ref.model_fit.detach(), rtol=1e-5, atol=1e-7)
    assert len(grads) == len(params)
    masks = ag.net.param_masks()
    for gk, g, p, m in zip(grads, ref_grads, params, masks):
        g = torch.zeros_like(p) if g is None else g
        if m is not None:       # the kernel's raw gradients: the optimiser masks both alike
            gk, g = gk * m, g * m
        assert gk.shape == p.shape
        assert torch.allclose(gk, g, rtol=1e-4, atol=1e-6), (gk - g).abs().max()


@pytest.mark.parametrize('pairs', ['none', 'bc+model', 'bc+model+edge'])
def test_kernel_updates_track_the_specification(tmp_path, pairs):
    """The same agent stepped 40 times by the kernel and by backward='autograd': the same
    stats and weights up to float rounding. The two order some ops differently, and Adam
    turns rounding in near-zero gradients into steps of up to lr, so the weights are held to
    a few lr-sized steps (a wrong gradient drifts by ~40 lr = 0.4)."""
    ref = _filled(6, low=-0.5, high=2.0, **PAIRS[pairs])
    ref.save(tmp_path / 'start.pt')
    cfg = AgentConfig.from_json(ref.config.to_json())
    ak = NAFAgent.load(tmp_path / 'start.pt', cfg)
    aa = NAFAgent.load(tmp_path / 'start.pt', dataclasses.replace(cfg, backward='autograd'))
    assert ak._kernel is not None and aa._kernel is None
    for k in range(40):
        sk, sa = ak.update(), aa.update()
        assert sk.keys() == sa.keys()
        for key in sk:
            assert sk[key] == pytest.approx(sa[key], rel=1e-3, abs=1e-5), (k, key)
        if k % 10 == 9:
            ak.hard_update_target()
            aa.hard_update_target()
    assert ak.updates == aa.updates == 40
    for net in ('net', 'target'):
        for pk, pa in zip(getattr(ak, net).parameters(), getattr(aa, net).parameters()):
            assert torch.allclose(pk, pa, atol=0.005), (net, (pk - pa).abs().max())
    assert float(ak.optim.step_count) == float(aa.optim.step_count) == 40


def _train(pipeline: bool, steps: int):
    from naf_agent_node.envutil import make_env
    from naf_agent_node.train import Trainer
    env = make_env('point2d_6')
    cfg = load_agent_config(None, [f'pipeline={str(pipeline).lower()}', 'backward=cpp',
                                   'warmup_steps=100'])
    ag = NAFAgent.for_env(env, cfg, seed=3)
    tr = Trainer(ag, env, None, seed=3, progress=False, checkpoint_interval=0)
    tr.run(steps)
    env.close()
    return ag, tr


def test_pipelined_trainer_gives_the_same_run_as_the_sequential_one():
    """pipeline starts each update before the env step (on the kernel's thread); the update
    reads nothing that step changes, so the run is the same to the bit."""
    ap, tp = _train(True, 700)
    aseq, tseq = _train(False, 700)
    assert ap.updates == aseq.updates > 300
    assert ap.episodes == aseq.episodes > 2
    for p, q in zip(list(ap.net.parameters()) + list(ap.target.parameters()),
                    list(aseq.net.parameters()) + list(aseq.target.parameters())):
        assert torch.equal(p, q)
    assert [(r['return'], r['final_distance'], r['loss']) for r in tp.history] == \
        [(r['return'], r['final_distance'], r['loss']) for r in tseq.history]


def test_update_in_flight_guards():
    ag = _filled(6)
    assert ag.update_end() is None                       # nothing started
    assert ag.update_begin()
    for call in (ag.update, ag.update_begin):            # one update at a time
        with pytest.raises(RuntimeError, match='in flight'):
            call()
    out = ag.update_end()
    assert set(out) >= {'loss', 'q'} and ag.updates == 1
    assert ag.update_end() is None
    # what reads or writes the update's data lets it finish first; update_end() then hands
    # over the kept result
    for call in (lambda: ag.act(np.zeros(3), True), ag.end_episode, ag.state_dict,
                 ag.hard_update_target):
        assert ag.update_begin()
        before = ag.updates
        call()
        assert ag._pending[0] == 'done' and ag.updates == before + 1
        assert set(ag.update_end()) >= {'loss', 'q'}
    # not ready (warm-up): nothing starts; steps_ahead counts the step being taken
    fresh = NAFAgent(3, 6, AgentConfig(backward='cpp', warmup_steps=10))
    fresh.replay.back.push(np.zeros((40, fresh.replay.width), np.float32))
    fresh.total_steps = 9
    assert not fresh.update_begin()
    assert fresh.update_begin(steps_ahead=1)
    assert fresh.update_end() is not None


def test_an_episode_buffer_spilling_mid_update_waits_for_it():
    """A running episode longer than the episode buffer spills into the back buffer, which
    the in-flight update reads: the spill waits for the update."""
    ag = _filled(6, episode_buffer_capacity=8, **PAIRS['bc'])
    size = ag.replay.back.size
    assert ag.update_begin()
    for k in range(8):                                   # fills the episode buffer
        ag.observe(np.zeros(3), np.full(6, 0.5), -1.0, np.zeros(3), False)
        ag.observe_achieved(np.zeros(3), np.full(6, 0.5))
    assert ag._pending[0] == 'kernel' and ag.replay.back.size == size
    ag.observe(np.zeros(3), np.full(6, 0.5), -1.0, np.zeros(3), False)   # spills
    assert ag._pending[0] == 'done' and ag.replay.back.size == size + 4
    assert set(ag.update_end()) >= {'loss', 'q'}


def test_kernel_refuses_a_non_finite_update_and_leaves_the_weights_alone():
    ag = _filled(6, **PAIRS['bc+model'])
    ag.update()
    with torch.no_grad():
        ag.net.vl_weights[0][0, 0] = float('nan')
    before = [p.detach().clone() for p in ag.net.parameters()]
    step = float(ag.optim.step_count)
    def settled_by_act():   # act waits for the update; update_end() raises its error
        ag.update_begin()
        ag.act(np.zeros(3), True)
        assert ag._pending[0] == 'done'
        ag.update_end()
    for run in (ag.update, lambda: (ag.update_begin(), ag.update_end()), settled_by_act):
        with pytest.raises(NonFiniteError, match='weights left unchanged'):
            run()
        assert ag._pending is None
        for p, q in zip(ag.net.parameters(), before):
            assert torch.equal(p.isnan(), q.isnan()) and torch.equal(p.nan_to_num(), q.nan_to_num())
        assert float(ag.optim.step_count) == step and ag.updates == 1


def test_checkpoint_round_trip_rebinds_the_kernel(tmp_path):
    ag = _filled(6, **PAIRS['bc+model'])
    for _ in range(5):
        ag.update()
    ag.save(tmp_path / 'c.pt')
    back = NAFAgent.load(tmp_path / 'c.pt')
    assert back._kernel is not None and back._kernel is not ag._kernel
    # the loaded agent's kernel works on its own tensors: the next updates match exactly
    for _ in range(3):
        assert ag.update() == back.update()
    for p, q in zip(ag.net.parameters(), back.net.parameters()):
        assert torch.equal(p, q)


def test_without_a_compiler_the_agent_falls_back_to_autograd_with_a_warning(monkeypatch):
    monkeypatch.setattr(kernel, 'load', lambda verbose=False: None)
    monkeypatch.setattr(kernel, 'failure', lambda: 'RuntimeError: no c++ compiler (test)')
    with pytest.warns(RuntimeWarning, match='no c.. compiler .test.*autograd'):
        ag = NAFAgent(3, 6, AgentConfig(backward='cpp', warmup_steps=0))
    assert ag._kernel is None
    ag.replay.back.push(np.random.default_rng(0).uniform(-1, 1, (64, ag.replay.width))
                        .astype(np.float32))
    assert ag.update_begin() and ag._pending[0] == 'done'
    assert set(ag.update_end()) >= {'loss', 'q'} and ag.updates == 1


def test_build_failure_is_reported_in_one_line(monkeypatch, tmp_path):
    """A source that does not compile: load() returns None and failure() names the compiler's
    error line (not a traceback)."""
    bad = tmp_path / 'naf_update.cpp'
    bad.write_text('#include <ATen/ATen.h>\nint f() { return undefined_thing; }\n')
    monkeypatch.setattr(kernel, 'SOURCE', bad)
    monkeypatch.setattr(kernel, '_module', None)
    monkeypatch.setattr(kernel, '_failure', None)
    assert kernel.load() is None
    msg = kernel.failure()
    assert 'undefined_thing' in msg and '\n' not in msg
