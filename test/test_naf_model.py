"""NAF model: Q maximal at mu, P positive definite, the fused V|L networks stay separate;
the configuration (YAML, overrides, stored configs of checkpoints)."""
import json
import math

import numpy as np
import pytest
import torch

from naf_agent_node import objective
from naf_agent_node.agent import NAFAgent
from naf_agent_node.config import (RETIRED, AgentConfig, ConfigError, load_agent_config,
                                   parse_overrides)

torch.set_num_threads(1)


def _agent(n=6, d=3, seed=0, **kw):
    return NAFAgent(d, n, AgentConfig(**kw), seed=seed)


def _q_terms(ag, s, a):
    """(Q(s, a), V(s), mu(s), A(s, a) = Q - V) for normalised s and a, mu in env units."""
    with torch.no_grad():
        q = ag.q_value(s, a)
        v = ag.net.vl_forward(s)[:, 0]
        low = torch.from_numpy(ag.action_low)
        scale = torch.from_numpy(ag.action_high - ag.action_low)
        mu = low + scale * objective.logistic(ag.net.mu_forward(s), ag.config)
    return q, v, mu, q - v


@pytest.mark.parametrize('n,diag', [(6, 'softplus'), (24, 'exp'), (8, 'softplus'),
                                    (1, 'softplus')])
def test_q_maximal_at_mu_and_p_positive_definite(n, diag):
    ag = _agent(n, l_diag=diag)
    g = torch.Generator().manual_seed(1)
    s = torch.rand(64, 3, generator=g) * 2 - 1
    mu = _q_terms(ag, s, torch.zeros(64, n))[2]
    q_mu, v, _, adv_mu = _q_terms(ag, s, mu)
    assert torch.allclose(adv_mu, torch.zeros(64), atol=1e-6)
    assert torch.allclose(q_mu, v, atol=1e-6)
    for _ in range(10):
        a = torch.rand(64, n, generator=g)
        q = _q_terms(ag, s, a)[0]
        assert bool((q <= q_mu + 1e-6).all())
    # explicit P = L L^T: positive definite, and A = -1/2 (a-mu)^T P (a-mu) matches Q - V
    a = torch.rand(64, n, generator=g)
    L = ag.l_matrix(s)
    assert L.shape == (64, n, n)
    assert bool((torch.diagonal(L, dim1=1, dim2=2) > 0).all())
    assert torch.equal(L, torch.tril(L))
    P = L @ L.transpose(1, 2)
    eig = torch.linalg.eigvalsh(P.double())
    assert bool((eig > 0).all())
    _, _, mu, adv = _q_terms(ag, s, a)
    dl = (a - mu).unsqueeze(2)
    adv_explicit = -0.5 * (dl.transpose(1, 2) @ P @ dl).reshape(-1)
    assert torch.allclose(adv, adv_explicit, rtol=1e-4, atol=1e-5)


def test_mu_numpy_matches_torch_and_reduced_slope():
    ag = _agent(6, mu_slope=0.1)
    s = np.random.default_rng(0).uniform(-1, 1, (5, 3)).astype(np.float32)
    mu_t = _q_terms(ag, torch.from_numpy(s), torch.zeros(5, 6))[2].numpy()
    for i in range(5):
        np.testing.assert_allclose(ag.mu(s[i]), mu_t[i], rtol=1e-5, atol=1e-6)
        a = ag.act(s[i], explore=False)
        assert a.dtype == np.float32 and a.shape == (6,)
    # reduced slope: mu = 1/(1+exp(-m x)) of mu's raw output
    with torch.no_grad():
        raw = ag.net.mu_forward(torch.from_numpy(s))
    np.testing.assert_allclose(mu_t, 1 / (1 + np.exp(-0.1 * raw.numpy())), rtol=1e-5)


def test_action_bounds_rescaled():
    low, high = np.array([-2.0, 0.0]), np.array([2.0, 10.0])
    ag = NAFAgent(3, 2, AgentConfig(), action_low=low, action_high=high)
    rng = np.random.default_rng(0)
    for _ in range(50):
        a = ag.act(rng.uniform(-1, 1, 3), explore=True)
        assert np.all(a >= low) and np.all(a <= high)
    s = torch.rand(4, 3)
    mu = _q_terms(ag, s, torch.zeros(4, 2))[2]
    np.testing.assert_allclose(mu.numpy(), [ag.mu(x) for x in s.numpy()], rtol=1e-5, atol=1e-5)
    q_mu, v, _, _ = _q_terms(ag, s, mu)          # Q peaks at mu in the env's units
    assert torch.allclose(q_mu, v, atol=1e-6)
    assert bool((_q_terms(ag, s, mu + torch.tensor([0.5, 1.0]))[0] < q_mu).all())


def test_distal_teacher_measures_landing_in_the_envs_units():
    """The teacher's landing error is ||f(mu(s)) - s|| in the env's units, up to one factor
    (1 / the largest half-range): on an anisotropic box its normalised error is reweighted,
    and on a cube it is the plain normalised error."""
    half = np.array([0.089, 0.1, 0.05])
    cfg = dict(hindsight=True, hindsight_bc=0.0, hindsight_model=1.0, hidden_model=[8],
               backward='autograd')
    ag = NAFAgent(3, 2, AgentConfig(**cfg), obs_low=-half, obs_high=half)
    np.testing.assert_allclose(ag._landing_w_t.numpy(), (half / 0.1) ** 2, rtol=1e-6)
    g = torch.Generator().manual_seed(0)
    pairs = torch.cat([torch.rand(16, 3, generator=g) * 2 - 1, torch.rand(16, 2, generator=g)], 1)
    width = ag.replay.width
    batch = torch.zeros(8, width)
    batch[:, :3] = torch.rand(8, 3, generator=g) * 2 - 1
    c = ag.config
    with torch.no_grad():
        terms = objective.losses(ag.net, ag.target, batch, pairs, c, ag._low_t, ag._scale_t,
                                 ag._landing_w_t)
        fit = terms.model_fit
        h = torch.from_numpy(half).float()

        def metres(s_norm):         # squared landing distance in m, over (0.1 m)^2
            mu = objective.logistic(ag.net.mu_forward(s_norm), c)
            return (((ag.net.model_forward(mu) - s_norm) * h).square().sum(1) / 0.01).mean()
        teacher = metres(pairs[:, :3]) + metres(batch[:, :3])
        expected = terms.td + fit + c.hindsight_model * teacher
    assert torch.allclose(terms.total, expected, rtol=1e-5)
    cube = NAFAgent(3, 2, AgentConfig(**cfg), obs_low=-0.1 * np.ones(3), obs_high=0.1 * np.ones(3))
    assert bool((cube._landing_w_t == 1.0).all())


def test_fused_blocks_stay_separate_after_training():
    ag = _agent(6, hidden_mu=[16, 8], hidden_v=[8, 16], hidden_l=[24, 12], warmup_steps=10)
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
    # layer 0: V and L both read s (nothing masked); layers 1, 2: block-diagonal
    assert [bool((m == 0).any()) for _, m in masked] == [False, True, True]
    for w, m in masked:
        assert bool((w.detach()[m == 0] == 0).all())
    assert ag.net.block_structure_ok()
    # separate networks: mu does not depend on V/L weights, V not on L's -> perturb L's block
    # of layer 1 (rows: L's layer-0 units 8..31, cols: L's layer-1 units 16..27)
    s = torch.rand(3, 3)
    q0, v0, mu0, _ = _q_terms(ag, s, torch.zeros(3, 6))
    with torch.no_grad():
        ag.net.vl_weights[1][8:32, 16:28] += 1.0
    q1, v1, mu1, _ = _q_terms(ag, s, torch.zeros(3, 6))
    assert torch.equal(mu0, mu1) and torch.equal(v0, v1) and not torch.equal(q0, q1)
    assert ag.net.block_structure_ok()          # the L block itself is not masked
    with torch.no_grad():                       # a weight between V's and L's blocks is
        ag.net.vl_weights[1][0, 20] = 1.0
    assert not ag.net.block_structure_ok()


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
    # mu is also trained through a learned forward model (docs/RESULTS.md 2d); the
    # dataclass (paper) default has no model
    assert cfg.hindsight_model == 1000.0 and cfg.hidden_model == [128, 128]
    assert AgentConfig().hindsight_model == 0.0
    assert cfg.mu_slope == 0.1
    # the shipped config updates in C++; the dataclass default is the autograd reference
    assert cfg.backward == 'cpp' and AgentConfig().backward == 'autograd'


def test_overrides_parsed_to_field_types():
    cfg = parse_overrides(['lr=1e-3', 'hidden_mu=[64, 64]', 'curriculum=true', 'l_diag=exp',
                           'batch_size=64', 'gamma=0.9'], AgentConfig())
    assert cfg.lr == 1e-3 and isinstance(cfg.lr, float)
    assert cfg.hidden_mu == [64, 64] and cfg.curriculum is True and cfg.l_diag == 'exp'
    assert cfg.batch_size == 64 and cfg.gamma == 0.9


@pytest.mark.parametrize('override,words', [
    ('nope=1', 'unknown key'), ('lr=abc', 'expected a number'), ('batch_size=1.5', 'integer'),
    ('gamma=1.5', 'gamma'), ('lr=-1', 'lr'), ('l_diag=square', 'l_diag'),
    ('hidden_mu=[32, -1]', 'hidden_mu'), ('curriculum=maybe', 'true/false'), ('lr', 'key=value'),
    ('hidden_l=[32, 32, 32]', 'same number of layers'), ('lr=.nan', 'finite'),
    ('hindsight_bc=-1', 'hindsight_bc'), ('hindsight_bc=1', 'needs hindsight=true'),
    ('hindsight_model=1', 'needs hindsight=true'), ('hidden_model=[]', 'hidden_model'),
    ('backward=manual', "must be 'cpp' or 'autograd'"),
])
def test_config_errors_are_clear(override, words):
    with pytest.raises(ConfigError) as e:
        parse_overrides([override], AgentConfig())
    assert words in str(e.value)
    assert isinstance(e.value, ValueError) and '\n' not in str(e.value)


@pytest.mark.parametrize('key,value', [('policy_average', '0.5'), ('policy_average', '0.0'),
                                       ('target_update', 'episode'), ('tau', '0.005'),
                                       ('updates_per_step', '1'), ('l_input', 'as'),
                                       ('hindsight_model_batch', 'true')])
def test_removed_options_are_refused_in_overrides_and_yaml(key, value, tmp_path):
    """A removed option is refused even at the value the code implements: a file or command
    line that sets it expects a knob that does nothing."""
    with pytest.raises(ConfigError) as e:
        parse_overrides([f'{key}={value}'], AgentConfig())
    msg = str(e.value)
    assert f"'{key}'" in msg and 'no longer an option' in msg and '\n' not in msg
    p = tmp_path / 'agent.yaml'
    p.write_text(f'learning:\n  lr: 0.001\n  {key}: {value}\n')
    with pytest.raises(ConfigError) as e:
        load_agent_config(p)
    msg = str(e.value)
    assert f"'{key}'" in msg and str(p) in msg and '\n' not in msg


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


# every retired option at the value under which it meant what the code now does
IMPLEMENTED = {'l_input': 's', 'v_output_relu': False, 'l_scale': 1.0, 'l_preact_clip': 0.0,
               'loss': 'mse', 'huber_delta': 1.0, 'grad_clip': 0.0, 'updates_per_step': 1,
               'policy_average': 0.0, 'hindsight_bc_loss': 'mse',
               'hindsight_model_batch': True, 'target_update': 'episode',
               'target_update_interval': 1, 'tau': 0.005, 'mu_bound': 0.0}
WITH_PAIRS = dict(hindsight=True, hindsight_bc=1.0, hindsight_model=2.0)


def test_every_retired_key_has_an_implemented_value():
    assert set(IMPLEMENTED) == set(RETIRED)


@pytest.mark.parametrize('base,extra', [
    ({}, {'target_update': 'episode', 'policy_average': 0.0}),
    ({}, IMPLEMENTED),
    (WITH_PAIRS, IMPLEMENTED),
    ({}, {'target_update_interval': 50, 'tau': 0.5, 'huber_delta': 0.3}),  # meant nothing here
    ({}, {'hindsight_bc_loss': 'bce', 'hindsight_model_batch': False}),   # their terms were off
    ({}, {'backward': 'manual'}),               # the same gradients as autograd, by hand
])
def test_stored_config_with_retired_keys_at_implemented_values_loads(base, extra):
    data = json.loads(AgentConfig(**base).to_json())
    data.update(extra)
    cfg = AgentConfig.from_json(json.dumps(data))
    expect = dict(base, backward='autograd') if extra.get('backward') == 'manual' else base
    assert cfg == AgentConfig(**expect)


@pytest.mark.parametrize('base,extra,key', [
    ({}, {'target_update': 'episode', 'policy_average': 0.5}, 'policy_average'),
    ({}, {'target_update': 'soft'}, 'target_update'),
    ({}, {'updates_per_step': 4}, 'updates_per_step'),
    ({}, {'l_input': 'as'}, 'l_input'),
    ({}, {'mu_bound': 60.0}, 'mu_bound'),
    (WITH_PAIRS, {'hindsight_bc_loss': 'bce'}, 'hindsight_bc_loss'),
    (WITH_PAIRS, {'hindsight_model_batch': False}, 'hindsight_model_batch'),
])
def test_stored_config_with_retired_keys_at_other_values_is_refused(base, extra, key):
    data = json.loads(AgentConfig(**base).to_json())
    data.update(extra)
    with pytest.raises(ConfigError) as e:
        AgentConfig.from_json(json.dumps(data))
    msg = str(e.value)
    assert f'({key})' in msg and '\n' not in msg
