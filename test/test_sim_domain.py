"""Motion domain: its size against the original's figures, exact membership against static
optimisation, uniform sampling, projection of unreachable points, the success region's share."""

import numpy as np
import pytest

from muscle_sim_node.domain import MotionDomain
from muscle_sim_node.layout import load_layout
from muscle_sim_node.static_opt import StaticOptimizationController


@pytest.fixture(scope='module')
def domains():
    made = {}

    def get(name):
        if name not in made:
            made[name] = MotionDomain(load_layout(name))
        return made[name]
    return get


@pytest.mark.parametrize('name, lo, hi', [
    ('point2d_6', 0.0399, 0.0446),     # original: about 4.0-4.45 cm, direction dependent
    ('point2d_14', 0.0414, 0.0425),    # 4.15-4.24
    ('point2d_24', 0.0419, 0.0422),    # 4.21
    ('point3d_8', 0.078, 0.095),       # issue: about 8-9.5 cm
])
def test_reach_matches_the_original_model(domains, name, lo, hi):
    d = domains(name)
    assert d.rest == pytest.approx(np.zeros(3), abs=1e-12)
    assert lo <= d.radii.min() and d.radii.max() <= hi
    assert d.radii.max() - d.radii.min() > 0.0001 or name == 'point2d_24'


def test_6_muscle_disc_is_not_round(domains):
    """The original sampled the radius uniformly up to 4.11 cm: in the 6-muscle layout's
    shortest-reach directions such targets are unreachable."""
    d = domains('point2d_6')
    k = int(np.argmin(d.radii))
    assert d.radii[k] < 0.0411
    assert not d.contains(d.rest + 0.0411 * d.directions[k])
    assert d.contains(d.rest + 0.0411 * d.directions[int(np.argmax(d.radii))])


@pytest.mark.parametrize('name', ['point2d_6', 'point3d_8', 'example_ellipse_10'])
def test_membership_agrees_with_static_optimisation(domains, name):
    d = domains(name)
    ctl = StaticOptimizationController(d.layout, d)
    rng = np.random.default_rng(0)
    idx = rng.choice(len(d.radii), 6, replace=False)
    for k in idx:
        inner = d.rest + 0.99 * d.radii[k] * d.directions[k]
        outer = d.rest + 1.01 * d.radii[k] * d.directions[k]
        assert d.contains(inner) and not d.contains(outer)
        g, b = ctl.constraint(inner)
        assert np.linalg.norm(g @ ctl.solve(inner).excitation - b) < 1e-8
        # outside: no excitation in [0,1]^N balances the passive force
        from scipy.optimize import lsq_linear
        g, b = ctl.constraint(outer)
        assert lsq_linear(g, b, bounds=(0, 1)).cost > 1e-10


@pytest.mark.parametrize('name', ['point2d_6', 'point3d_8'])
def test_domain_is_star_shaped_about_rest(domains, name):
    d = domains(name)
    fractions = np.linspace(0.02, 0.98, 25)
    for k in range(0, len(d.radii), max(1, len(d.radii) // 40)):
        pts = d.rest + np.outer(fractions * d.radii[k], d.directions[k])
        assert d.contains(pts).all()


@pytest.mark.parametrize('name, power', [('point2d_6', 2), ('point3d_8', 3)])
def test_samples_are_uniform_over_the_domain(domains, name, power):
    """Uniform over a star-shaped domain: s = r / rho(direction) has P(s < q) = q^dim. The
    original's radius-uniform polar sampling gives P(s < 0.5) = 0.5, far from 0.25 (2D)."""
    d = domains(name)
    rng = np.random.default_rng(1)
    pts = d.sample(rng, 3000)
    assert pts.shape == (3000, 3) and d.contains(pts).all()
    lo, hi = d.bounds
    assert (pts >= lo - 1e-12).all() and (pts <= hi + 1e-12).all()
    if d.dimension == 2:
        assert (pts[:, 1] == 0).all()
    rel = pts - d.rest
    r = np.linalg.norm(rel, axis=1)
    dirs = rel / r[:, None]
    rho = d._radii(dirs)
    s = r / rho
    for q in (0.3, 0.5, 0.8):
        assert np.mean(s < q) == pytest.approx(q ** power, abs=0.035)
    single = d.sample(rng)
    assert single.shape == (3,)


def test_sampling_is_reproducible(domains):
    d = domains('point2d_14')
    a = d.sample(np.random.default_rng(5), 10)
    b = d.sample(np.random.default_rng(5), 10)
    assert np.array_equal(a, b)


@pytest.mark.parametrize('name', ['point2d_6', 'point3d_8'])
def test_closest_reachable(domains, name):
    d = domains(name)
    rng = np.random.default_rng(2)
    inside = d.sample(rng)
    assert np.array_equal(d.closest_reachable(inside), inside)
    boundary = d.boundary_points()
    for _ in range(3):
        direction = rng.normal(size=3)
        if d.dimension == 2:
            direction[1] = 0
        far = d.rest + 1.4 * d.radii.max() * direction / np.linalg.norm(direction)
        c = d.closest_reachable(far)
        assert d.contains(c, tol=1e-7)
        assert abs(d.margin(c)[0]) < 1e-6                # on the boundary
        # no known boundary point is (noticeably) closer
        assert np.linalg.norm(c - far) <= np.linalg.norm(boundary - far, axis=1).min() + 1e-6
    if d.dimension == 2:
        off = d.closest_reachable([0.01, 0.02, 0.0])     # off-plane point projects to y = 0
        assert off[1] == 0.0


def test_2d_off_plane_points_are_outside(domains):
    d = domains('point2d_6')
    assert d.contains([0.0, 0.0, 0.0]) and not d.contains([0.0, 0.001, 0.0])


@pytest.mark.parametrize('name, share', [('point2d_6', 0.0147), ('point2d_14', 0.0143),
                                         ('point2d_24', 0.0142), ('point3d_8', 0.00022)])
def test_success_region_share(domains, name, share):
    d = domains(name)
    assert d.success_share == pytest.approx(share, rel=0.03)
    # the measure agrees with Monte Carlo over the bounding box
    rng = np.random.default_rng(3)
    lo, hi = d.bounds
    box = hi - lo
    dims = [0, 2] if d.dimension == 2 else [0, 1, 2]
    pts = rng.uniform(lo, hi, size=(20000, 3))
    frac = d.contains(pts).mean()
    assert frac * np.prod(box[dims]) == pytest.approx(d.measure, rel=0.03)


@pytest.mark.parametrize('name', ['point2d_6', 'point3d_8'])
def test_beyond_domain_targets_lie_outside_and_inside_the_observation_box(domains, name):
    """sample_beyond: every target is outside the domain, inside the box given, at 1.2-2x the
    reach of the domain's edge from the rest position (or nearer, counted as capped, where the
    box ends first)."""
    from muscle_sim_node.layout import BEYOND_SCALE, observation_box
    dom = domains(name)
    box = observation_box(dom.anchors, dom.dimension, dom.bounds)
    rng = np.random.default_rng(3)
    capped = 0
    for _ in range(40):
        t, cap, _ = dom.sample_beyond(rng, box)
        capped += cap
        assert not dom.contains(t)
        assert np.all(t >= box[0]) and np.all(t <= box[1])
        d = (t - dom.rest) / np.linalg.norm(t - dom.rest)
        edge = dom.rest + dom._radii(d[None])[0] * d
        assert dom.margin(edge[None])[0] == pytest.approx(0.0, abs=1e-6)    # on the boundary
        ratio = np.linalg.norm(t - dom.rest) / np.linalg.norm(edge - dom.rest)
        assert 1.02 * 0.999 - 1e-9 <= ratio <= BEYOND_SCALE[1] + 1e-9
        assert cap or ratio >= BEYOND_SCALE[0] - 1e-9
        if dom.dimension == 2:
            assert t[1] == 0.0
    assert capped < 40


def test_the_observation_box_holds_twice_the_domain(domains):
    """With the domain's bounds, the box grows to hold BEYOND_SCALE[1] x them (3D: the anchors'
    cube alone would clip every out-of-domain target); without, it is the anchors' box."""
    from muscle_sim_node.layout import BEYOND_SCALE, observation_box
    dom = domains('point3d_8')
    lo0, hi0 = observation_box(dom.anchors, 3)
    lo, hi = observation_box(dom.anchors, 3, dom.bounds)
    assert np.allclose(hi0, dom.anchors.max(axis=0)) and np.all(hi0 < BEYOND_SCALE[1] * dom.bounds[1])
    assert np.allclose(hi, BEYOND_SCALE[1] * dom.bounds[1], atol=1e-6)
    assert np.allclose(lo, BEYOND_SCALE[1] * dom.bounds[0], atol=1e-6)


def test_a_box_with_no_room_outside_the_domain_is_an_error(domains):
    dom = domains('point2d_6')
    lo, hi = dom.bounds
    with pytest.raises(ValueError, match='no room'):
        dom.sample_beyond(np.random.default_rng(0), (0.5 * lo, 0.5 * hi))
