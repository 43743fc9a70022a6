"""PyBullet world: Bullet is the integrator, energy never grows, constant excitations settle on
the static equilibrium, the substep rule, and agreement with an exact ODE solution."""
import math

import numpy as np
import pybullet as p
import pytest
from scipy.integrate import solve_ivp

from muscle_sim_node.layout import PAPER_ENVS, load_layout
from muscle_sim_node.muscles import MuscleSet
from muscle_sim_node.physics import (MAX_SUBSTEP, SUBSTEP_KAPPA, MuscleWorld, choose_substep,
                                     equilibrium, geometry, static_force, static_stiffness,
                                     stiffness_bound)

ENVS = list(PAPER_ENVS) + ['example_ellipse_10', 'example_thelen_6']


@pytest.fixture(scope='module')
def worlds():
    made = {}

    def get(name, **overrides):
        key = (name, tuple(sorted(overrides.items())))
        if key not in made:
            made[key] = MuscleWorld(load_layout(name, **overrides))
        return made[key]
    yield get
    for w in made.values():
        w.close()


def random_state(world, rng, spread=0.03):
    x = world.rest + rng.uniform(-spread, spread, 3)
    v = rng.uniform(-0.5, 0.5, 3)
    if world.dimension == 2:
        x[1] = v[1] = 0.0
    return x, v


def test_bullet_is_the_integrator_semi_implicit_euler(worlds):
    """One substep with a known force is Bullet's v' = v + hF/m, x' = x + hv' (the update the
    linearly implicit force relies on)."""
    w = MuscleWorld(load_layout('point2d_6'))
    try:
        h, m = w.substep, w.mass
        w.reset_state([0.01, 0.0, -0.02], [0.1, 0.0, 0.3])
        force = [0.002, 0.0, -0.001]
        p.applyExternalForce(w.body, -1, force, [0, 0, 0], p.WORLD_FRAME,
                             physicsClientId=w.client)
        p.stepSimulation(physicsClientId=w.client)
        v_new = np.array([0.1, 0.0, 0.3]) + h * np.array(force) / m
        assert w.velocity == pytest.approx(v_new, rel=1e-9)
        assert w.position == pytest.approx(np.array([0.01, 0.0, -0.02]) + h * v_new, rel=1e-9)
    finally:
        w.close()


@pytest.mark.parametrize('name', ENVS)
def test_energy_never_grows_with_zero_excitation(worlds, name):
    w = worlds(name)
    rng = np.random.default_rng(3)
    w.set_excitation(np.zeros(w.n))
    for _ in range(3):
        w.reset_state(*random_state(w, rng))
        e = [w.energy()]
        for _ in range(4 * w.substeps_per_control):
            w.advance(1)
            e.append(w.energy())
        e = np.array(e)
        assert np.all(np.diff(e) <= 1e-12 * e[0]), np.diff(e).max()
        assert e[-1] < e[0]


@pytest.mark.parametrize('name', ['point2d_24', 'point3d_8'])
def test_energy_never_grows_without_any_damping(name):
    """Undamped (point_damping 0), fully excited: the stiffest case. A plain explicit force at
    this substep would be at its stability limit; the linearly implicit one only dissipates."""
    w = MuscleWorld(load_layout(name, point_damping=0.0))
    try:
        rng = np.random.default_rng(4)
        w.set_excitation(np.ones(w.n))
        w.reset_state(*random_state(w, rng))
        e = [w.energy()]
        for _ in range(200):
            w.advance(1)
            e.append(w.energy())
        assert np.all(np.diff(e) <= 1e-12 * e[0])
    finally:
        w.close()


@pytest.mark.parametrize('name', [n for n in ENVS if 'thelen' not in n])
def test_constant_excitation_converges_to_static_equilibrium(worlds, name):
    """From rest (and from a moving start) constant excitations bring P within 0.1 mm of the
    static equilibrium in 0.5 s of simulated time (an episode lasts 20 s). With linear muscles
    the elastic energy is convex, so the equilibrium is unique."""
    w = worlds(name)
    rng = np.random.default_rng(5)
    for trial in range(4):
        a = rng.uniform(0, 1, w.n) if trial % 2 == 0 else (rng.uniform(0, 1, w.n) > 0.5) * 1.0
        x_eq = equilibrium(w.muscles, w.anchors, a, w.rest, w.dimension)
        dims = [0, 2] if w.dimension == 2 else [0, 1, 2]
        assert np.linalg.norm(static_force(w.muscles, w.anchors, x_eq, a)[dims]) < 1e-9
        if trial < 2:
            w.reset_state()
        else:
            w.reset_state(*random_state(w, rng))
        w.set_excitation(a)
        steps = round(0.5 / w.layout.control_period)
        for _ in range(steps):
            w.advance()
        assert np.linalg.norm(w.position - x_eq) < 1e-4
        assert np.linalg.norm(w.velocity) < 1e-2


def test_thelen_muscles_settle_on_a_stable_equilibrium(worlds):
    """Thelen muscles have negative stiffness beyond l_opt, so an excitation can have several
    equilibria (the symmetric one may be unstable): P must settle on a stable one."""
    w = worlds('example_thelen_6')
    rng = np.random.default_rng(8)
    for _ in range(4):
        a = rng.uniform(0, 1, w.n)
        w.reset_state()
        w.set_excitation(a)
        for _ in range(5):
            w.advance()
        x_eq = equilibrium(w.muscles, w.anchors, a, w.position, w.dimension)
        _, kmat = static_stiffness(w.muscles, w.anchors, x_eq, a)
        assert np.linalg.eigvalsh(-kmat[np.ix_([0, 2], [0, 2])]).min() > 0
        assert np.linalg.norm(w.position - x_eq) < 1e-4


def test_equilibrium_solver_leaves_unstable_points():
    lay = load_layout('example_thelen_6')
    ms = MuscleSet(lay.muscles)
    a = np.array([1.0, 0.0, 0.0, 1.0, 0.0, 0.0])     # two opposite muscles: centre is a saddle
    _, k0 = static_stiffness(ms, lay.anchors, np.zeros(3), a)
    assert np.linalg.eigvalsh(-k0[np.ix_([0, 2], [0, 2])]).min() < 0
    x = equilibrium(ms, lay.anchors, a, np.zeros(3), 2)
    assert np.linalg.norm(x) > 1e-3
    _, kmat = static_stiffness(ms, lay.anchors, x, a)
    assert np.linalg.eigvalsh(-kmat[np.ix_([0, 2], [0, 2])]).min() > 0


def test_planar_layouts_stay_in_plane(worlds):
    w = worlds('point2d_14')
    rng = np.random.default_rng(6)
    w.reset_state()
    for _ in range(20):
        w.step_control(rng.uniform(0, 1, w.n))
        assert w.position[1] == 0.0 and w.velocity[1] == 0.0


def test_24_muscle_natural_frequency_and_substep_rule():
    lay = load_layout('point2d_24')
    ms = MuscleSet(lay.muscles)
    _, kmat = static_stiffness(ms, lay.anchors, np.zeros(3), np.ones(24))
    omega = math.sqrt(np.linalg.eigvalsh(-kmat[np.ix_([0, 2], [0, 2])]).max() / lay.mass)
    assert 340 < omega < 380                                   # the issue's ~360 rad/s
    zeta = lay.point_damping / (2 * lay.mass * omega)
    assert 0.12 < zeta < 0.16
    bound = math.sqrt(stiffness_bound(lay, ms) / lay.mass)
    assert bound >= omega                                     # it is a bound
    h = choose_substep(lay, ms)
    assert bound * h <= SUBSTEP_KAPPA + 1e-12 and h <= MAX_SUBSTEP
    n = lay.control_period / h
    assert abs(n - round(n)) < 1e-9


def test_explicit_substep_is_honoured():
    w = MuscleWorld(load_layout('point2d_6', substep=0.002))
    try:
        assert w.substep == pytest.approx(0.002) and w.substeps_per_control == 50
        t0 = w.time
        w.step_control(np.full(6, 0.3))
        assert w.time - t0 == pytest.approx(0.1)
    finally:
        w.close()


def exact_trajectory(w, a, y0, duration):
    def rhs(_, y):
        x, v = y[:3], y[3:]
        lengths, u = geometry(w.anchors, x)
        force = w.muscles.tension(lengths, a, -(u @ v)) @ u - w.point_damping * v
        if w.dimension == 2:
            force[1] = 0.0
        return np.concatenate([v, force / w.mass])
    return solve_ivp(rhs, (0, duration), y0, method='DOP853', rtol=1e-10, atol=1e-13).y[:, -1]


@pytest.mark.parametrize('name', ['point2d_6', 'point2d_24', 'point3d_8'])
def test_control_step_close_to_exact_dynamics(worlds, name):
    """At control instants the simulator is within 1 mm (a fifth of d_thres) of the exact ODE
    solution of the same model, for random excitation switches. (The gap is the remnant of the
    exact transient, which backward Euler damps faster: docs/SIMULATION.md.)"""
    w = worlds(name)
    rng = np.random.default_rng(7)
    w.reset_state()
    errors = []
    for _ in range(6):
        a = rng.uniform(0, 1, w.n)
        y0 = np.concatenate([w.position, w.velocity])
        w.step_control(a)
        ref = exact_trajectory(w, a, y0, w.layout.control_period)
        errors.append(np.linalg.norm(w.position - ref[:3]))
    assert max(errors) < 1e-3, errors


def test_forces_reported_match_model(worlds):
    w = worlds('point2d_6')
    w.reset_state([0.01, 0.0, 0.02], [0.0, 0.0, 0.0])
    w.set_excitation(np.linspace(0, 1, 6))
    lengths = np.linalg.norm(w.anchors - np.array([0.01, 0.0, 0.02]), axis=1)
    assert w.muscle_forces() == pytest.approx(
        (lengths - 0.05) / 0.15 * (np.linspace(0, 1, 6) + 0.1))


@pytest.mark.parametrize('name', ['point2d_6', 'point2d_24', 'example_ellipse_10'])
def test_specialised_planar_loop_matches_general_loop(name):
    lay = load_layout(name)
    fast, general = MuscleWorld(lay), MuscleWorld(lay)
    general.fast_planar = False
    try:
        rng = np.random.default_rng(9)
        for w in (fast, general):
            w.reset_state([0.01, 0.0, -0.015], [0.2, 0.0, -0.1])
        for _ in range(5):
            a = rng.uniform(0, 1, lay.num_muscles)
            fast.step_control(a)
            general.step_control(a)
            assert np.abs(fast.position - general.position).max() < 1e-12
            assert np.abs(fast.velocity - general.velocity).max() < 1e-9
    finally:
        fast.close()
        general.close()
