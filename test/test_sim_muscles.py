"""Muscle model: forces against hand-computed values, derivatives, excitation validation."""
import math

import numpy as np
import pytest

from muscle_sim_node.muscles import (ConstantExcitationKernel, ExcitationError, MuscleParams,
                                     MuscleSet, validate_excitation)
from muscle_sim_node.physics import geometry, static_force


def linear(n=1, **kw):
    return MuscleSet(MuscleParams.from_dicts([dict(model='linear', **kw)] * n))


def thelen(n=1, **kw):
    return MuscleSet(MuscleParams.from_dicts([dict(model='thelen2003', **kw)] * n))


def test_activation_damping_scales_with_activation():
    # linear: damping d_m + d_a F_max (a + p_f) = 0.5 + 2 * 3 * (0.25 + 0.1) = 2.6 N s/m
    ms = linear(max_force=3.0, damping=0.5, activation_damping=2.0)
    assert ms.has_activation_damping and ms.has_damping
    t = ms.tension(np.array([0.125]), np.array([0.25]), np.array([0.2]))
    elastic = 3.0 * 0.5 * 0.35
    assert t[0] == pytest.approx(elastic + 2.6 * 0.2, rel=1e-12)
    t2, _ = ms.tension_and_stiffness(np.array([0.125]), np.array([0.25]), np.array([0.2]))
    assert t2[0] == pytest.approx(t[0], rel=1e-12)
    # the damping grows with the activation like the linear law's stiffness (a + p_f)
    c = [ms.damping_coefficients(np.array([a]))[0] - 0.5 for a in (0.0, 0.4, 0.9)]
    k = [ms.tension_and_stiffness(np.array([0.125]), np.array([a]))[1][0] for a in (0.0, 0.4, 0.9)]
    assert np.array(c) / np.array(k) == pytest.approx([c[0] / k[0]] * 3, rel=1e-12)
    # thelen2003: no passive share, d_a F_max a
    mt = thelen(max_force=3.0, activation_damping=2.0)
    at_rate = mt.tension(np.array([0.11]), np.array([0.25]), np.array([0.2]))
    assert at_rate[0] - mt.tension(np.array([0.11]), np.array([0.25]))[0] == \
        pytest.approx(2.0 * 3.0 * 0.25 * 0.2, rel=1e-12)
    # the kernel the substep loops use carries the same damping
    kern = ConstantExcitationKernel(ms, np.array([0.25]))
    assert kern.damping == pytest.approx([2.6])


def test_activation_damping_is_opt_in():
    """Off by default: the same MuscleSet as without the key, dicts and damping unchanged
    (every point-mass layout and their caches' digests stay as they were)."""
    plain = MuscleParams.from_dicts([dict(model='linear', damping=0.3)] * 2)
    zero = MuscleParams.from_dicts([dict(model='linear', damping=0.3, activation_damping=0.0)] * 2)
    assert plain.activation_damping is None and zero.activation_damping is None
    assert plain.as_dicts() == zero.as_dicts()
    assert 'activation_damping' not in plain.as_dicts()[0]
    ms = MuscleSet(plain)
    assert not ms.has_activation_damping
    assert ms.damping_coefficients(np.array([0.7, 0.1])) is ms.damping
    on = MuscleParams.from_dicts([dict(model='linear', activation_damping=1.5)] * 2)
    assert on.as_dicts()[0]['activation_damping'] == 1.5
    assert MuscleParams.from_dicts(on.as_dicts()).as_dicts() == on.as_dicts()


def test_point_mass_layouts_refuse_activation_damping(tmp_path):
    from muscle_sim_node.layout import LayoutError, load_layout
    import yaml
    from muscle_sim_node.layout import resolve_layout_path
    data = yaml.safe_load(open(resolve_layout_path('point2d_6')))
    data.setdefault('muscle', {})['activation_damping'] = 1.0
    path = tmp_path / 'pm.yaml'
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(LayoutError, match='activation_damping'):
        load_layout(str(path))


@pytest.mark.parametrize('length, a, expected', [
    (0.10, 0.5, 1.0 * (0.05 / 0.15) * 0.6),     # mid-range: F_max r (a + p_f)
    (0.10, 0.0, 1.0 * (0.05 / 0.15) * 0.1),     # passive only
    (0.20, 1.0, 1.1),                           # r = 1 at l_max: F_max (1 + p_f)
    (0.35, 1.0, 1.1),                           # r clamped at 1 beyond l_max
    (0.05, 1.0, 0.0),                           # zero-force length
    (0.02, 1.0, 0.0),                           # slack below l_0
    (0.125, 0.25, 0.5 * 0.35),                  # r = 0.5
])
def test_linear_tension_hand_values(length, a, expected):
    t = linear().tension(np.array([length]), np.array([a]))
    assert t[0] == pytest.approx(expected, rel=1e-12, abs=1e-15)


def test_linear_parameters_are_used():
    ms = linear(max_force=2.0, passive_fraction=0.2, rest_length=0.04, max_length=0.14)
    # r = (0.09 - 0.04) / 0.10 = 0.5; T = 2 * 0.5 * (0.3 + 0.2) = 0.5
    assert ms.tension(np.array([0.09]), np.array([0.3]))[0] == pytest.approx(0.5)


def test_muscle_damping_adds_rate_term():
    ms = linear(damping=0.5)
    # lengthening at 0.2 m/s adds 0.5 * 0.2 = 0.1 N
    t = ms.tension(np.array([0.125]), np.array([0.25]), np.array([0.2]))
    assert t[0] == pytest.approx(0.175 + 0.1)


def test_force_direction_and_magnitude_on_point_mass():
    # Anchors straight above (+z) and to the right (+x) of P at the origin.
    anchors = np.array([[0.0, 0.0, 0.10], [0.125, 0.0, 0.0]])
    ms = linear(2)
    f = static_force(ms, anchors, np.zeros(3), np.array([0.5, 0.25]))
    assert f == pytest.approx([0.175, 0.0, 0.2], abs=1e-12)
    # A diagonal anchor: the force points along the muscle towards the anchor.
    anchors = np.array([[0.06, 0.0, 0.08]])      # l = 0.1
    f = static_force(linear(1), anchors, np.zeros(3), np.array([1.0]))
    assert np.linalg.norm(f) == pytest.approx(1.1 / 3)
    assert f / np.linalg.norm(f) == pytest.approx([0.6, 0.0, 0.8])


def test_thelen_hand_values():
    ms = thelen(max_force=2.0, optimal_length=0.1)
    # at l_opt: active = F_max a, passive 0
    assert ms.tension(np.array([0.1]), np.array([0.7]))[0] == pytest.approx(1.4)
    # at l~ = 1 + eps0 = 1.6: passive = F_max, active = F_max a exp(-0.36/0.45)
    t = ms.tension(np.array([0.16]), np.array([0.5]))[0]
    assert t == pytest.approx(2.0 * (0.5 * math.exp(-0.8) + 1.0))
    # below l_opt no passive force: a = 0 gives zero
    assert ms.tension(np.array([0.08]), np.array([0.0]))[0] == 0.0
    # active Gaussian at l~ = 0.5
    assert ms.tension(np.array([0.05]), np.array([1.0]))[0] == pytest.approx(
        2.0 * math.exp(-0.25 / 0.45))


def test_mixed_models_are_vectorised_per_muscle():
    params = MuscleParams.from_dicts([{'model': 'linear'}, {'model': 'thelen2003'},
                                      {'model': 'linear', 'max_force': 3.0}])
    ms = MuscleSet(params)
    t = ms.tension(np.array([0.125, 0.1, 0.125]), np.array([0.25, 0.5, 0.25]))
    assert t == pytest.approx([0.175, 0.5, 0.525])


@pytest.mark.parametrize('factory', [linear, thelen])
def test_stiffness_and_potential_are_consistent(factory):
    ms = factory(5)
    rng = np.random.default_rng(0)
    lengths = rng.uniform(0.06, 0.19, 5)
    a = rng.uniform(0, 1, 5)
    t, k = ms.tension_and_stiffness(lengths, a)
    eps = 1e-7
    tp = ms.tension(lengths + eps, a)
    tm = ms.tension(lengths - eps, a)
    assert k == pytest.approx((tp - tm) / (2 * eps), rel=1e-5, abs=1e-8)
    up = ms.potential(lengths + eps, a)
    um = ms.potential(lengths - eps, a)
    assert t == pytest.approx((up - um) / (2 * eps), rel=1e-5, abs=1e-8)
    assert t == pytest.approx(ms.tension(lengths, a))


@pytest.mark.parametrize('factory', [linear, thelen])
def test_substep_kernel_matches_model(factory):
    ms = factory(7)
    rng = np.random.default_rng(1)
    lengths = rng.uniform(0.0, 0.3, 7)
    a = rng.uniform(0, 1, 7)
    t, k = ConstantExcitationKernel(ms, a)(lengths.copy())
    t_ref, k_ref = ms.tension_and_stiffness(lengths, a)
    assert t == pytest.approx(t_ref, abs=1e-15)
    assert k == pytest.approx(k_ref, abs=1e-15)


def test_geometry_units_and_directions():
    lengths, u = geometry(np.array([[0.0, 0.0, 0.1], [0.1, 0.0, 0.0]]), np.array([0.0, 0.0, -0.1]))
    assert lengths == pytest.approx([0.2, math.sqrt(0.02)])
    assert u[0] == pytest.approx([0, 0, 1])


# --- validate_excitation ----------------------------------------------------------------------
def test_validate_excitation_clips_and_returns_float64():
    a = validate_excitation([-0.5, 0.2, 1.7], 3)
    assert a.dtype == np.float64
    assert a.tolist() == [0.0, 0.2, 1.0]
    b = validate_excitation(np.array([0.5, 0.5], dtype=np.float32), 2)
    assert b.dtype == np.float64


@pytest.mark.parametrize('values', [[0.1, 0.2], [0.1] * 4, [], [[0.1, 0.2, 0.3]]])
def test_validate_excitation_rejects_wrong_length(values):
    with pytest.raises(ExcitationError, match='length'):
        validate_excitation(values, 3)


@pytest.mark.parametrize('bad', [float('nan'), float('inf'), -float('inf')])
def test_validate_excitation_rejects_non_finite(bad):
    with pytest.raises(ExcitationError, match='non-finite') as err:
        validate_excitation([0.1, bad, 0.3], 3)
    assert 'length' not in str(err.value)   # the ROS node tells the two kinds apart by this
    assert isinstance(err.value, ValueError)


def test_validate_excitation_rejects_non_numeric():
    with pytest.raises(ExcitationError):
        validate_excitation(['a', 'b', 'c'], 3)
