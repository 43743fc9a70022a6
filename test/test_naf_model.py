"""NAF model: Q maximal at mu, P positive definite, fused networks stay separate; config."""
import math

import numpy as np
import pytest
import torch

from naf_agent_node.agent import NAFAgent
from naf_agent_node.config import AgentConfig, ConfigError, load_agent_config, parse_overrides

torch.set_num_threads(1)


def _agent(n=6, d=3, seed=0, **kw):
    return NAFAgent(d, n, AgentConfig(**kw), seed=seed)


@pytest.mark.parametrize('n,l_input,diag', [(6, 's', 'softplus'), (24, 's', 'exp'),
                                            (8, 'as', 'softplus'), (1, 's', 'softplus')])
def test_q_maximal_at_mu_and_p_positive_definite(n, l_input, diag):
    ag = _agent(n, l_input=l_input, l_diag=diag)
    g = torch.Generator().manual_seed(1)
    s = torch.rand(64, 3, generator=g) * 2 - 1
    with torch.no_grad():
        mu = ag.q_terms(s, torch.zeros(64, n))[2]
        q_mu, v, _, adv_mu = ag.q_terms(s, mu)
        assert torch.allclose(adv_mu, torch.zeros(64), atol=1e-6)
        assert torch.allclose(q_mu, v, atol=1e-6)
        for _ in range(10):
            a = torch.rand(64, n, generator=g)
            q = ag.q_terms(s, a)[0]
            assert bool((q <= q_mu + 1e-6).all())
    # explicit P = L L^T: positive definite, and A = -1/2 (a-mu)^T P (a-mu) matches
    a = torch.rand(64, n, generator=g)
    L = ag.l_matrix(s, a)
    assert bool((torch.diagonal(L, dim1=1, dim2=2) > 0).all())
    assert torch.equal(L, torch.tril(L))
    P = L @ L.transpose(1, 2)
    eig = torch.linalg.eigvalsh(P.double())
    assert bool((eig > 0).all())
    with torch.no_grad():
        _, _, mu, adv = ag.q_terms(s, a)
    dl = (a - mu).unsqueeze(2)
    adv_explicit = -0.5 * (dl.transpose(1, 2) @ P @ dl).reshape(-1)
    assert torch.allclose(adv, adv_explicit, rtol=1e-4, atol=1e-5)


def test_mu_numpy_matches_torch_and_reduced_slope():
    ag = _agent(6, mu_slope=0.1)
    s = np.random.default_rng(0).uniform(-1, 1, (5, 3)).astype(np.float32)
    with torch.no_grad():
        mu_t = ag.q_terms(torch.from_numpy(s), torch.zeros(5, 6))[2].numpy()
    for i in range(5):
        np.testing.assert_allclose(ag.mu(s[i]), mu_t[i], rtol=1e-5, atol=1e-6)
        a = ag.act(s[i], explore=False)
        assert a.dtype == np.float32 and a.shape == (6,)
    # reduced slope: mu = 1/(1+exp(-m x)) of the raw output
    with torch.no_grad():
        raw = ag.net(torch.from_numpy(s))[:, :6]
    np.testing.assert_allclose(mu_t, 1 / (1 + np.exp(-0.1 * raw.numpy())), rtol=1e-5)


def test_action_bounds_rescaled():
    ag = NAFAgent(3, 2, AgentConfig(), action_low=[-2.0, 0.0], action_high=[2.0, 10.0])
    for _ in range(50):
        a = ag.act(np.random.uniform(-1, 1, 3), explore=True)
        assert a[0] >= -2 and a[0] <= 2 and a[1] >= 0 and a[1] <= 10
    s = torch.rand(4, 3)
    with torch.no_grad():
        mu = ag.q_terms(s, torch.zeros(4, 2))[2]
        q_mu, v, _, _ = ag.q_terms(s, mu)
    assert torch.allclose(q_mu, v, atol=1e-6)


def test_fused_blocks_stay_separate_after_training():
    ag = _agent(6, l_input='as', hidden_mu=[16, 8], hidden_v=[8, 16], hidden_l=[24, 12],
                warmup_steps=10)
    rng = np.random.default_rng(0)
    for i in range(300):
        o = rng.uniform(-1, 1, 3)
        a = ag.act(o, True)
        ag.observe(o, a, float(rng.normal()), rng.uniform(-1, 1, 3), i % 17 == 0)
        if i % 20 == 19:
            ag.end_episode()
        ag.update()
    assert ag.updates > 200
    masked = [(w, m) for w, m in zip(ag.net.parameters(), ag.net.param_masks()) if m is not None]
    assert len(masked) == 3          # the V | L layers
    for w, m in masked:
        assert bool((w.detach()[m == 0] == 0).all())
    # separate networks: mu does not depend on V/L weights, V not on L's -> perturb L's block
    # of layer 1 (rows: L's layer-0 units 8..31, cols: L's layer-1 units 16..27)
    s = torch.rand(3, 3)
    with torch.no_grad():
        q0, v0, mu0, _ = (t.clone() for t in ag.q_terms(s, torch.zeros(3, 6)))
        ag.net.vl_weights[1][8:32, 16:28] += 1.0
        q1, v1, mu1, _ = ag.q_terms(s, torch.zeros(3, 6))
    assert torch.equal(mu0, mu1) and torch.equal(v0, v1) and not torch.equal(q0, q1)


# ---------------------------------------------------------------- config
def test_default_yaml_loads_and_matches_paper():
    cfg = load_agent_config()
    assert cfg.lr == 0.01 and cfg.gamma == 0.99 and cfg.batch_size == 32
    assert cfg.warmup_steps == 200 and cfg.buffer_capacity == 50000
    assert cfg.ou_theta == 0.35 and cfg.ou_sigma_start == 0.35
    # the shipped deviations from the paper (docs/RESULTS.md 2c): sigma ends at 0.02 (paper
    # 0.05) after 50k steps; the paper's values stay one --set away
    assert cfg.ou_sigma_end == 0.02 and cfg.ou_anneal_steps == 50000
    assert AgentConfig().ou_sigma_end == 0.05
    # session 5: mu also trained through a learned forward model (docs/RESULTS.md 2d); the
    # dataclass (paper) default has no model
    assert cfg.hindsight_model == 1000.0 and cfg.hidden_model == [128, 128]
    assert cfg.hindsight_model_batch and not AgentConfig().hindsight_model_batch
    assert AgentConfig().hindsight_model == 0.0
    assert cfg.mu_slope == 0.1 and cfg.target_update == 'episode'


def test_overrides_parsed_to_field_types():
    cfg = parse_overrides(['lr=1e-3', 'hidden_mu=[64, 64]', 'curriculum=true', 'l_input=as',
                           'batch_size=64', 'gamma=0.9'], AgentConfig())
    assert cfg.lr == 1e-3 and isinstance(cfg.lr, float)
    assert cfg.hidden_mu == [64, 64] and cfg.curriculum is True and cfg.l_input == 'as'
    assert cfg.batch_size == 64 and cfg.gamma == 0.9


@pytest.mark.parametrize('override,words', [
    ('nope=1', 'unknown key'), ('lr=abc', 'expected a number'), ('batch_size=1.5', 'integer'),
    ('gamma=1.5', 'gamma'), ('lr=-1', 'lr'), ('target_update=sometimes', 'target_update'),
    ('hidden_mu=[32, -1]', 'hidden_mu'), ('curriculum=maybe', 'true/false'), ('lr', 'key=value'),
    ('hidden_l=[32, 32, 32]', 'same number of layers'), ('lr=.nan', 'finite'),
    ('hindsight_bc=-1', 'hindsight_bc'), ('hindsight_bc=1', 'needs hindsight=true'), ('hindsight_bc_loss=l1', 'hindsight_bc_loss'), ('hindsight_model=1', 'needs hindsight=true'),
    ('hidden_model=[]', 'hidden_model'),
])
def test_config_errors_are_clear(override, words):
    with pytest.raises(ConfigError) as e:
        parse_overrides([override], AgentConfig())
    assert words in str(e.value)
    assert isinstance(e.value, ValueError) and '\n' not in str(e.value)


def test_config_file_errors(tmp_path):
    p = tmp_path / 'a.yaml'
    p.write_text('learning:\n  lr: 0.001\n  gamma: 0.95\nhidden_mu: [8, 8]\n')
    cfg = load_agent_config(p, ['gamma=0.9'])
    assert cfg.lr == 0.001 and cfg.gamma == 0.9 and cfg.hidden_mu == [8, 8]
    p.write_text('lr: [1, 2\n')
    with pytest.raises(ConfigError, match='not valid YAML'):
        load_agent_config(p)
    p.write_text('a:\n  lr: 0.1\nb:\n  lr: 0.2\n')
    with pytest.raises(ConfigError, match='given twice'):
        load_agent_config(p)
    p.write_text('learning:\n  lrr: 0.1\n')
    with pytest.raises(ConfigError, match="unknown key 'lrr'"):
        load_agent_config(p)
    with pytest.raises(ConfigError, match='cannot read'):
        load_agent_config(tmp_path / 'missing.yaml')
    assert math.isfinite(AgentConfig.from_json(AgentConfig().to_json()).lr)


@pytest.mark.parametrize('kw', [dict(), dict(l_input='as', l_diag='exp'), dict(v_output_relu=True),
                                dict(loss='huber', huber_delta=0.3), dict(l_preact_clip=0.05), dict(l_scale=7.0, l_diag='exp'),
                                dict(hidden_mu=[8, 16], hidden_v=[16, 8], hidden_l=[12, 20])])
@pytest.mark.parametrize('n', [1, 6])
@pytest.mark.parametrize('with_bc', [False, 'mse', 'bce', 'model', 'bce+model', 'model+batch'])
def test_manual_gradients_match_autograd(kw, n, with_bc):
    # with_bc: + the pair terms on 24 extra (s | a) pairs: hindsight_bc * (mean
    # ||mu(s) - a||^2 | cross-entropy), and/or the forward model's fit + distal teacher
    bc_kw = dict(hindsight_bc=0.0 if with_bc == 'model' else 0.7,
                 hindsight_bc_loss='bce' if with_bc and 'bce' in with_bc else 'mse',
                 hindsight_model=1.3 if with_bc and 'model' in with_bc else 0.0,
                 hindsight_model_batch=with_bc == 'model+batch', hidden_model=[8, 16])
    ag = NAFAgent(3, n, AgentConfig(**kw, hindsight=True, **bc_kw), seed=2)
    g = torch.Generator().manual_seed(0)
    s = torch.rand(32, 3, generator=g) * 0.2 - 0.1
    a = torch.rand(32, n, generator=g)
    y = torch.randn(32, generator=g) * 3
    bc = torch.rand(24, 3 + n, generator=g) if with_bc else None
    grads, loss_m, q_m, _ = ag._manual_grads(s, a, y, bc)
    q, _, _, _ = ag.q_terms(s, a)
    if ag.config.loss == 'mse':
        loss = torch.nn.functional.mse_loss(q, y)
    else:
        loss = torch.nn.functional.huber_loss(q, y, delta=ag.config.huber_delta)
    total = loss + ag._pair_loss(bc, s) if with_bc else loss
    for p in ag.net.parameters():
        p.grad = None
    total.backward()
    assert torch.allclose(loss_m, loss.detach(), rtol=1e-5, atol=1e-6)
    assert torch.allclose(q_m, q.detach(), rtol=1e-5, atol=1e-6)
    assert len(grads) == len(list(ag.net.parameters()))
    for gm, p in zip(grads, ag.net.parameters()):
        assert gm.shape == p.grad.shape
        assert torch.allclose(gm, p.grad, rtol=1e-4, atol=1e-6), (gm - p.grad).abs().max()
