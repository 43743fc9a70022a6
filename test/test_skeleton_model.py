"""Skeleton models: the YAML format and its validation, the URDF, the kinematics and muscle
paths (moment arms, forces), against PyBullet and the point-mass muscle model. Real PyBullet."""
import copy
import math
import pathlib
import xml.etree.ElementTree as ET

import numpy as np
import pybullet as p
import pytest
import yaml

from muscle_sim_node.muscles import MuscleSet
from muscle_sim_node.physics import geometry
from muscle_sim_node.skeleton.kinematics import Kinematics
from muscle_sim_node.skeleton.model import ModelError, load_model, model_from_dict
from muscle_sim_node.skeleton.paths import PathSet
from muscle_sim_node.skeleton.urdf import model_urdf
from muscle_sim_node.skeleton.world import SkeletonWorld

REPO = pathlib.Path(__file__).resolve().parent.parent
ARM = REPO / 'config' / 'models' / 'arm2d_6.yaml'


@pytest.fixture(scope='module')
def arm():
    return load_model('arm2d_6')


def raw_arm():
    return yaml.safe_load(ARM.read_text())


# --- the reference model ------------------------------------------------------------------------
def test_arm2d_6_is_the_published_arm(arm):
    assert arm.name == 'arm2d_6' and arm.dimension == 2 and arm.plane == 'xz'
    assert arm.joint_names == ('shoulder', 'elbow') and arm.num_muscles == 6
    ua, fa = arm.body('upper_arm'), arm.body('forearm')
    assert (ua.mass, fa.mass) == (1.4, 1.0)
    # Li & Todorov's inertias are about the joints: I_com + m s^2
    assert ua.inertia[2] + 1.4 * 0.11 ** 2 == pytest.approx(0.025, abs=1e-5)
    assert fa.inertia[2] + 1.0 * 0.16 ** 2 == pytest.approx(0.045, abs=1e-5)
    kin = Kinematics(arm)
    assert np.linalg.norm(kin.frames([0, 0]).p[1]) == pytest.approx(0.30)     # elbow
    assert np.linalg.norm(kin.hand([0, 0])) == pytest.approx(0.63)            # l1 + l2
    assert arm.max_forces.tolist() == [572.0, 445.0, 700.0, 382.0, 159.0, 318.0]
    assert not np.any(arm.gravity)
    assert np.all(arm.limits[:, 0] < arm.limits[:, 1])


#: Li & Todorov 2004's constant moment arms (m): rows shoulder, elbow; columns the muscles in
#: file order (flexors +, extensors -)
LI_TODOROV_MOMENT_ARMS = np.array([[2.0, -2.0, 0.0, 0.0, 1.5, -2.0],
                                   [0.0, 0.0, 2.0, -2.0, 2.0, -1.5]]) * 0.01


def test_arm2d_6_moment_arms_are_li_and_todorovs_constants(arm):
    """Every path stays on its wrapping cylinders (radius = the published moment arm) over
    the whole joint range, so the moment arms are the published constants there."""
    paths = PathSet(arm)
    lim = arm.limits
    for q1 in np.linspace(lim[0, 0], lim[0, 1], 15):
        for q2 in np.linspace(lim[1, 0], lim[1, 1], 15):
            assert paths.contact([q1, q2]).all()
            r = paths.moment_arms([q1, q2]).T                  # (2 joints, 6 muscles)
            assert np.allclose(r, LI_TODOROV_MOMENT_ARMS, rtol=0.0, atol=1e-9)
    radii = sorted(r for path in arm.paths for r in path.radii if r > 0)
    assert radii == sorted([0.02, 0.02, 0.02, 0.02, 0.015, 0.02, 0.02, 0.015])


def test_arm2d_6_muscle_lengths_bracket_the_linear_law(arm):
    """l_0 and l_max bracket each path's length range over the joint limits by a quarter of
    that range on each side (the header's rule, to 0.1 mm)."""
    paths = PathSet(arm)
    lim = arm.limits
    grid = [np.array([a, b]) for a in np.linspace(*lim[0], 21) for b in np.linspace(*lim[1], 21)]
    lengths = np.array([paths.lengths(q) for q in grid])
    lo, hi = lengths.min(0), lengths.max(0)
    assert np.allclose(arm.muscles.rest_length, lo - (hi - lo) / 4, atol=1.5e-4)
    assert np.allclose(arm.muscles.max_length, hi + (hi - lo) / 4, atol=1.5e-4)


# --- kinematics and paths ---------------------------------------------------------------------
def test_kinematics_matches_pybullet_link_frames(arm):
    world = SkeletonWorld(arm)
    try:
        kin = world.kin
        for q in ([0.3, 0.5], [1.7, 2.2], [-0.4, 0.1]):
            world.reset_state(q)
            fr = kin.frames(q)
            for b, link in enumerate(world.link_of_body):
                st = p.getLinkState(world.body, link, computeForwardKinematics=1,
                                    physicsClientId=world.client)
                # (PyBullet reports link states to ~1e-8)
                assert np.allclose(st[4], fr.p[b], atol=1e-7)           # link frame origin
                rot = np.array(p.getMatrixFromQuaternion(st[5])).reshape(3, 3)
                assert np.allclose(rot, fr.R[b], atol=1e-7)
    finally:
        world.close()


def spatial_model():
    """3D: a two-axis shoulder (two bodies) and an elbow with tilted axes, offsets off-axis."""
    seg = {'type': 'capsule', 'length': 0.2, 'radius': 0.02, 'axis': 'x'}
    return model_from_dict({
        'gravity': [0.0, 0.0, -9.81],
        'bodies': [{'name': 'gimbal', 'mass': 0.1, 'inertia': [1e-4, 1e-4, 1e-4]},
                   {'name': 'upper', 'mass': 1.0, 'center_of_mass': [0.1, 0.01, 0], 'shape': seg},
                   {'name': 'lower', 'mass': 0.8, 'center_of_mass': [0.1, 0, 0.01], 'shape': seg}],
        'joints': [{'name': 'yaw', 'parent': 'world', 'child': 'gimbal', 'origin': [0, 0.05, 0.1],
                    'axis': [0, 0, 1], 'limits': [-2, 2]},
                   {'name': 'pitch', 'parent': 'gimbal', 'child': 'upper', 'origin': [0.01, 0, 0],
                    'axis': [0, 1, 0.2], 'limits': [-2, 2]},
                   {'name': 'elbow', 'parent': 'upper', 'child': 'lower',
                    'origin': [0.2, 0.0, 0.02], 'axis': [0.3, -1, 0], 'limits': [-0.1, 2.5]}],
        'muscles': [{'name': 'a', 'path': [{'body': 'world', 'position': [0.05, 0.1, 0.15]},
                                           {'body': 'upper', 'position': [0.05, 0.02, 0.02]},
                                           {'body': 'lower', 'position': [0.05, 0, 0.02]}]},
                    {'name': 'b', 'path': [{'body': 'world', 'position': [-0.05, 0.0, 0.05]},
                                           {'body': 'gimbal', 'position': [0.0, 0.03, 0.0]},
                                           {'body': 'upper', 'position': [0.15, -0.02, 0.0]}]}],
        'end_effector': {'body': 'lower', 'position': [0.2, 0, 0]},
        'initial_posture': {'yaw': 0.1, 'pitch': 0.2, 'elbow': 0.5}})


def test_spatial_model_kinematics_moment_arms_and_gravity():
    model = spatial_model()
    world = SkeletonWorld(model)
    try:
        kin, paths = world.kin, world.paths
        assert not kin.parallel and model.dimension == 3
        rng = np.random.default_rng(5)
        for _ in range(4):
            q = rng.uniform(-1.0, 1.0, 3) * [1, 1, 0.5] + [0, 0, 1.0]
            world.reset_state(q)
            fr = kin.frames(q)
            for b, link in enumerate(world.link_of_body):
                st = p.getLinkState(world.body, link, computeForwardKinematics=1,
                                    physicsClientId=world.client)
                assert np.allclose(st[4], fr.p[b], atol=1e-7)
                rot = np.array(p.getMatrixFromQuaternion(st[5])).reshape(3, 3)
                assert np.allclose(rot, fr.R[b], atol=1e-7)
            eps = 1e-6
            fd = np.stack([(paths.lengths(q + eps * e) - paths.lengths(q - eps * e)) / (2 * eps)
                           for e in np.eye(3)], 1)
            assert np.allclose(-paths.moment_arms(q), fd, atol=1e-8)
            tau = p.calculateInverseDynamics(world.body, list(q), [0.0] * 3, [0.0] * 3,
                                             physicsClientId=world.client)
            assert kin.gravity_torque(q) == pytest.approx(-np.array(tau), abs=1e-9)
        world.set_excitation([0.7, 0.3])
        world.advance(40)
        assert np.all(np.isfinite(world.joint_angles))
    finally:
        world.close()


def test_parallel_axes_fast_path_equals_the_general_chain(arm):
    kin = Kinematics(arm)
    assert kin.parallel
    general = Kinematics(arm)
    general.parallel = False
    for q in ([0.3, 0.5], [2.0, 0.1], [-0.4, 2.5]):
        a, b = kin.frames(q), general.frames(q)
        assert np.allclose(a.R, b.R, atol=1e-15) and np.allclose(a.p, b.p, atol=1e-15)
        assert np.allclose(a.z, b.z)


def test_moment_arms_and_lengthening_speed_match_finite_differences(arm):
    paths = PathSet(arm)
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = rng.uniform(arm.limits[:, 0] + 0.05, arm.limits[:, 1] - 0.05)
        qd = rng.normal(size=2)
        eps = 1e-6
        fd = np.stack([(paths.lengths(q + eps * e) - paths.lengths(q - eps * e)) / (2 * eps)
                       for e in np.eye(2)], 1)
        length, speed, r, _, _ = paths.evaluate(q, qd)
        assert np.allclose(-r, fd, atol=1e-8)
        assert np.allclose(speed, fd @ qd, atol=1e-8)
        assert np.allclose(paths.velocity_state(q, qd)[1], speed, atol=1e-12)
        assert np.allclose(length, paths.lengths(q))


def test_point_forces_do_the_virtual_work_of_the_moment_arms(arm):
    """The forces at the attachment/via points produce the joint torques r^T T."""
    world = SkeletonWorld(arm)
    try:
        q = np.array([0.8, 1.3])
        world.reset_state(q)
        world.set_excitation(np.linspace(0.1, 0.9, 6))
        fr = world.kin.frames(q)
        tau = np.zeros(2)
        for (link, f, x), bidx in zip(world.applied_forces(), world.paths.force_body):
            jac = world.kin.point_jacobian(fr, np.array([bidx]), np.array([x]))[0]
            tau += jac.T @ f
        assert np.allclose(tau, world.paths.joint_torques(q, world.muscle_forces()), atol=1e-9)
    finally:
        world.close()


# --- wrapping cylinders -------------------------------------------------------------------------
def wrap_model(side=1, law=None):
    """Two links (a on a hinge at the origin, b on a hinge at a's tip, both about -y) and three
    wrapped muscles: a world cylinder on the shoulder hinge (contact only for q_a < ~0.61
    rad with side +1), a cylinder on a off its axis between points on world and b, and one on
    b's hinge between a point on a and one on b."""
    law = law or {'model': 'linear', 'rest_length': 0.05, 'max_length': 0.40,
                  'max_force': 60.0, 'damping': 5.0}
    seg = {'type': 'cylinder', 'length': 0.2, 'radius': 0.01, 'axis': 'x'}

    def fixed(body, pos):
        return {'body': body, 'position': pos}

    def wrap(body, pos, radius, s):
        return {'wrap': {'body': body, 'position': pos, 'radius': radius, 'side': s}}
    return model_from_dict({
        'plane': 'xz',
        'bodies': [{'name': 'a', 'mass': 0.5, 'center_of_mass': [0.1, 0, 0], 'shape': seg},
                   {'name': 'b', 'mass': 0.4, 'center_of_mass': [0.1, 0, 0], 'shape': seg}],
        'joints': [{'name': 'ja', 'parent': 'world', 'child': 'a', 'axis': [0, -1, 0],
                    'limits': [-1.5, 1.5]},
                   {'name': 'jb', 'parent': 'a', 'child': 'b', 'origin': [0.2, 0, 0],
                    'axis': [0, -1, 0], 'limits': [-2.0, 2.0]}],
        'muscles': [
            {'name': 'm0', 'path': [fixed('world', [-0.05, 0, 0]),
                                    wrap('world', [0, 0, 0], 0.02, side),
                                    fixed('a', [0.1, 0, 0])], **law},
            {'name': 'm1', 'path': [fixed('world', [0.0, 0, 0.08]),
                                    wrap('a', [0.12, 0, 0.015], 0.01, -1),
                                    fixed('b', [0.15, 0, 0.0])], **law},
            {'name': 'm2', 'path': [fixed('a', [0.05, 0, -0.01]),
                                    wrap('b', [0.0, 0, 0.0], 0.015, -1),
                                    fixed('b', [0.1, 0, -0.02])], **law}],
        'end_effector': {'body': 'b', 'position': [0.2, 0, 0]},
        'initial_posture': {'ja': 0.0, 'jb': 0.0}})


def test_wrap_length_is_tangents_plus_arc_or_the_straight_segment():
    paths = PathSet(wrap_model())
    rho_p, rho_s, r = 0.05, 0.1, 0.02
    tangents = math.sqrt(rho_p ** 2 - r ** 2) + math.sqrt(rho_s ** 2 - r ** 2)
    alphas = math.acos(r / rho_p) + math.acos(r / rho_s)
    for q in (-1.0, 0.0, 0.5):              # P at -90 deg, S at 90 deg - q: Delta = pi - q
        assert paths.contact([q, 0.0])[0]
        assert paths.lengths([q, 0.0])[0] == pytest.approx(
            tangents + r * (math.pi - q - alphas), abs=1e-12)
        assert paths.moment_arms([q, 0.0])[0, 0] == pytest.approx(0.02, abs=1e-12)  # side +1
    for q in (0.7, 1.4):                     # the straight segment clears the circle
        assert not paths.contact([q, 0.0])[0]
        s = np.array([0.1 * math.cos(q), 0.0, 0.1 * math.sin(q)])
        assert paths.lengths([q, 0.0])[0] == pytest.approx(np.linalg.norm(s - [-0.05, 0, 0]),
                                                           abs=1e-12)
        # the moment arm of a straight path: the hinge's distance from its line, > r
        d = s - np.array([-0.05, 0, 0])
        lever = abs(d[0] * 0.0 - d[2] * 0.05) / np.linalg.norm(d)
        assert paths.moment_arms([q, 0.0])[0, 0] == pytest.approx(lever, abs=1e-12)
        assert lever > 0.02
    # the other side: Delta = pi + q, contact for q > -0.61 rad, moment arm -r
    other = PathSet(wrap_model(side=-1))
    assert other.contact([0.0, 0.0])[0] and not other.contact([-1.0, 0.0])[0]
    assert other.moment_arms([0.5, 0.0])[0, 0] == pytest.approx(-0.02, abs=1e-12)


def test_wrap_moment_arms_and_speed_match_finite_differences():
    model = wrap_model()
    paths = PathSet(model)
    rng = np.random.default_rng(11)
    seen = set()
    for _ in range(40):
        q = rng.uniform(model.limits[:, 0] + 0.05, model.limits[:, 1] - 0.05)
        qd = rng.normal(size=2)
        eps = 1e-6
        fd = np.stack([(paths.lengths(q + eps * e) - paths.lengths(q - eps * e)) / (2 * eps)
                       for e in np.eye(2)], 1)
        length, speed, r, _, _ = paths.evaluate(q, qd)
        assert np.allclose(-r, fd, atol=1e-8), q
        assert np.allclose(speed, fd @ qd, atol=1e-8)
        assert np.allclose(paths.velocity_state(q, qd)[1], speed, atol=1e-12)
        seen.update((k, bool(c)) for k, c in enumerate(paths.contact(q)))
    assert seen == {(k, c) for k in range(3) for c in (True, False)}   # both states tested


def test_wrapped_forces_do_the_virtual_work_of_minus_t_dl_dq():
    """The forces applied at the wrapped paths' points (tangent points on the cylinder's body
    included) have the generalised force -T dL/dq (finite differences of the lengths), and
    PyBullet's response to the world's joint torques is M^-1 of it."""
    model = wrap_model()
    world = SkeletonWorld(model)
    try:
        for q in ([0.3, 0.8], [1.0, -1.2], [-0.8, 1.6], [0.9, 0.2]):
            q = np.array(q)
            world.reset_state(q)
            world.set_excitation([0.6, 0.3, 0.9])
            tension = world.muscle_forces()
            eps = 1e-6
            fd = np.stack([(world.paths.lengths(q + eps * e) -
                            world.paths.lengths(q - eps * e)) / (2 * eps) for e in np.eye(2)], 1)
            fr = world.kin.frames(q)
            tau = np.zeros(2)
            for (link, f, x), bidx in zip(world.applied_forces(), world.paths.force_body):
                jac = world.kin.point_jacobian(fr, np.array([bidx]), np.array([x]))[0]
                tau += jac.T @ f
            assert np.allclose(tau, -tension @ fd, atol=1e-7)
            mass = np.array(p.calculateMassMatrix(world.body, list(q),
                                                  physicsClientId=world.client))
            world.advance(1)
            qd = world.joint_state()[1]
            assert np.allclose(qd, world.substep * np.linalg.solve(mass, tau), rtol=1e-6,
                               atol=1e-9)
    finally:
        world.close()


def test_pybullet_follows_the_muscle_torques_while_moving(arm):
    """Over consecutive substeps of a moving arm, PyBullet's acceleration is M^-1 (r^T T - c)
    (c: Coriolis, from its inverse dynamics). (applyExternalForce at world points would not
    do: Bullet takes the lever arms from the link poses of the step before, and that lag fed
    energy into the oscillations; world.py applies the joint torques instead.)"""
    world = SkeletonWorld(arm)
    try:
        world.set_excitation(np.full(6, 0.4))
        world.reset_state([0.8, 1.8], [1.0, -2.0])
        for _ in range(4):
            q0, qd0 = world.joint_state()
            tau = world.paths.joint_torques(q0, world.muscle_forces())
            tau = tau - np.array([j.damping for j in arm.joints]) * qd0
            mass = np.array(p.calculateMassMatrix(world.body, list(q0),
                                                  physicsClientId=world.client))
            c = np.array(p.calculateInverseDynamics(world.body, list(q0), list(qd0), [0.0, 0.0],
                                                    physicsClientId=world.client))
            world.advance(1)
            qd1 = world.joint_state()[1]
            assert np.allclose((qd1 - qd0) / world.substep, np.linalg.solve(mass, tau - c),
                               rtol=1e-3, atol=1e-3)
    finally:
        world.close()


def straight_model(law):
    """One body (a rod on a hinge at the origin) and one straight muscle world -> rod."""
    muscle = {'name': 'm', 'path': [{'body': 'world', 'position': [0.05, 0.0, 0.12]},
                                    {'body': 'rod', 'position': [0.2, 0.0, 0.01]}],
              'max_force': 80.0, 'damping': 15.0, **law}
    return model_from_dict({
        'plane': 'xz',
        'bodies': [{'name': 'rod', 'mass': 0.5, 'center_of_mass': [0.1, 0, 0],
                    'shape': {'type': 'cylinder', 'length': 0.2, 'radius': 0.01, 'axis': 'x'}}],
        'joints': [{'name': 'hinge', 'parent': 'world', 'child': 'rod', 'axis': [0, -1, 0],
                    'limits': [-1.0, 1.5]}],
        'muscles': [muscle],
        'end_effector': {'body': 'rod', 'position': [0.2, 0, 0]},
        'initial_posture': {'hinge': 0.0}})


@pytest.mark.parametrize('law', [
    {'model': 'linear', 'rest_length': 0.05, 'max_length': 0.30, 'passive_fraction': 0.1},
    {'model': 'thelen2003', 'optimal_length': 0.15}])
def test_straight_muscle_force_equals_the_point_mass_model(law):
    model = straight_model(law)
    world = SkeletonWorld(model)
    try:
        anchor = model.paths[0].positions[0][None, :]
        muscles = MuscleSet(model.muscles)
        for q, qd, a in ((0.3, 1.5, 0.4), (-0.5, -2.0, 0.9), (1.2, 0.0, 0.0)):
            world.reset_state([q], [qd])
            world.set_excitation([a])
            (link, force, x), = world.applied_forces()
            assert link == world.joint_ids[0]
            # the point-mass model (physics.geometry, MuscleSet) with P at the insertion
            length, u = geometry(anchor, x)
            velocity = world.kin.point_velocities(world.kin.frames([q]),
                                                  np.ones((1, 1)), x[None], np.array([qd]))[0]
            rate = -(u @ velocity)                      # dl/dt = -u . v
            tension = muscles.tension(length, [a], rate)
            assert np.allclose(force, tension[0] * u[0], rtol=1e-12, atol=1e-12)
            assert world.muscle_forces() == pytest.approx(tension, rel=1e-12)
    finally:
        world.close()


def test_one_substep_accelerates_like_the_joint_torques(arm):
    """applyExternalForce (WORLD_FRAME, at the points) gives PyBullet's multibody the
    acceleration M^-1 (r^T T) over one substep from rest (gravity off, damping 0 at rest)."""
    world = SkeletonWorld(arm)
    try:
        q = [0.7, 1.1]
        world.reset_state(q)
        a = np.array([0.5, 0.1, 0.2, 0.6, 0.3, 0.0])
        world.set_excitation(a)
        tau = world.paths.joint_torques(q, world.muscle_forces())
        mass = np.array(p.calculateMassMatrix(world.body, q, physicsClientId=world.client))
        world.advance(1)
        qd = world.joint_state()[1]
        assert np.allclose(qd, world.substep * np.linalg.solve(mass, tau), rtol=1e-6, atol=1e-9)
    finally:
        world.close()


def test_joint_limits_and_damping_are_enforced():
    model = straight_model({'model': 'linear', 'rest_length': 0.05, 'max_length': 0.3,
                            'max_force': 1e-9, 'damping': 0.0})
    model = model_from_dict({**model.raw, 'joints': [
        {**model.raw['joints'][0], 'damping': 0.02}]})
    world = SkeletonWorld(model)
    try:
        inertia = model.bodies[0].inertia[2] + 0.5 * 0.1 ** 2       # about the hinge
        world.reset_state([0.0], [1.0])
        world.advance(20)                                          # 0.1 s
        qd = world.joint_state()[1][0]
        # Bullet applies the URDF joint damping explicitly: qd <- qd (1 - h b / I) per step
        assert qd == pytest.approx((1 - world.substep * 0.02 / inertia) ** 20, rel=1e-4)
        assert qd == pytest.approx(math.exp(-0.02 / inertia * 0.1), rel=5e-3)
        world.reset_state([1.0], [20.0])                           # into the upper limit
        seen = []
        for _ in range(100):
            world.advance(2)
            seen.append(world.joint_angles[0])
        # a substep may overshoot (h qd = 0.1 rad): put back before anyone reads the state
        assert max(seen) <= 1.5 + 1e-9 and seen[-1] == pytest.approx(1.5)
        world.reset_state([-0.9], [-20.0])                         # into the lower limit
        world.advance(50)
        assert world.joint_angles[0] == pytest.approx(-1.0)
    finally:
        world.close()


def test_gravity_torque_matches_pybullet():
    raw = straight_model({'model': 'linear', 'rest_length': 0.05, 'max_length': 0.3}).raw
    model = model_from_dict({**raw, 'gravity': True})
    world = SkeletonWorld(model)
    try:
        for q in (0.0, 0.7, -0.9):
            tau = p.calculateInverseDynamics(world.body, [q], [0.0], [0.0],
                                             physicsClientId=world.client)
            # inverse dynamics at rest: the torque that holds the rod = -Q_g
            assert world.kin.gravity_torque([q]) == pytest.approx(-np.array(tau), abs=1e-9)
        assert world.kin.gravity_torque([0.0])[0] < 0          # a horizontal rod falls
    finally:
        world.close()


# --- the URDF -----------------------------------------------------------------------------------
def test_urdf_has_the_model_and_loads(arm):
    text = model_urdf(arm)
    root = ET.fromstring(text)
    assert root.get('name') == 'arm2d_6'
    assert [ln.get('name') for ln in root.findall('link')] == ['world', 'upper_arm', 'forearm']
    joints = {j.get('name'): j for j in root.findall('joint')}
    assert set(joints) == {'shoulder', 'elbow'}
    el = joints['elbow']
    assert (el.find('parent').get('link'), el.find('child').get('link')) == ('upper_arm',
                                                                              'forearm')
    assert [float(v) for v in el.find('origin').get('xyz').split()] == [0.30, 0.0, 0.0]
    assert float(el.find('limit').get('upper')) == 2.6
    assert float(el.find('dynamics').get('damping')) == 0.05
    ua = root.find("link[@name='upper_arm']/inertial")
    assert float(ua.find('mass').get('value')) == 1.4
    world = SkeletonWorld(arm)
    try:
        for k, j in enumerate(arm.joints):
            info = p.getJointInfo(world.body, world.joint_ids[k], physicsClientId=world.client)
            assert info[2] == p.JOINT_REVOLUTE and (info[8], info[9]) == (j.lower, j.upper)
            assert info[6] == pytest.approx(j.damping)
            dyn = p.getDynamicsInfo(world.body, world.joint_ids[k],
                                    physicsClientId=world.client)
            body = arm.body(j.child)
            assert dyn[0] == body.mass and np.allclose(dyn[2], body.inertia)
            assert np.allclose(dyn[3], body.com)
    finally:
        world.close()


# --- bad input ----------------------------------------------------------------------------------
def _set(path, value):
    def edit(d):
        node = d
        for k in path[:-1]:
            node = node[k]
        if value is KeyError:
            del node[path[-1]]
        else:
            node[path[-1]] = value
    return edit


def _path(muscle, edit):
    def apply(d):
        d['muscles'][muscle]['path'] = edit(d['muscles'][muscle]['path'])
    return apply


WRAP0 = ['muscles', 0, 'path', 1, 'wrap']        # shoulder_flexor: origin, wrap, insertion

BAD = [
    ('unknown body in a path', _set(['muscles', 3, 'path', 2, 'body'], 'forearm2'),
     'muscles[3].path[2].body', "unknown body 'forearm2'"),
    ('via point on a missing body', _set(['muscles', 4, 'path', 2, 'body'], 'scapula'),
     'muscles[4].path[2].body', "unknown body 'scapula'"),
    ('zero-length segment', _path(4, lambda p: p[:3] + [copy.deepcopy(p[2])] + p[3:]),
     'muscles[4].path[3]', 'zero-length segment'),
    ('wrap on an unknown body', _set(WRAP0 + ['body'], 'humerus'), 'muscles[0].path[1].wrap.body',
     "unknown body 'humerus'"),
    ('zero wrap radius', _set(WRAP0 + ['radius'], 0.0), 'muscles[0].path[1].wrap.radius',
     'must be > 0'),
    ('negative wrap radius', _set(WRAP0 + ['radius'], -0.02), 'muscles[0].path[1].wrap.radius',
     'must be > 0'),
    ('missing wrap radius', _set(WRAP0 + ['radius'], KeyError), 'muscles[0].path[1].wrap.radius',
     'missing'),
    ('bad wrap side', _set(WRAP0 + ['side'], 2), 'muscles[0].path[1].wrap.side',
     'expected +1 or -1'),
    ('named wrap side', _set(WRAP0 + ['side'], 'positive'), 'muscles[0].path[1].wrap.side',
     'expected +1 or -1'),
    ('boolean wrap side', _set(WRAP0 + ['side'], True), 'muscles[0].path[1].wrap.side',
     'expected +1 or -1'),
    ('unknown wrap key', _set(WRAP0 + ['axis'], [0, 1, 0]), 'muscles[0].path[1].wrap.axis',
     'unknown key'),
    ('wrap with point keys', _set(['muscles', 0, 'path', 1, 'body'], 'world'),
     'muscles[0].path[1].body', 'unknown key'),
    ('wrap centre out of plane', _set(WRAP0 + ['position'], [0.0, 0.01, 0.0]),
     'muscles[0].path[1].wrap.position[1]', 'planar'),
    ('wrap first', _path(0, lambda p: p[1:]), 'muscles[0].path[0].wrap', 'first or last'),
    ('wrap last', _path(0, lambda p: p[:2]), 'muscles[0].path[1].wrap', 'first or last'),
    ('two wraps in a row', _path(0, lambda p: p[:2] + [copy.deepcopy(p[1])] + p[2:]),
     'muscles[0].path[2].wrap', 'two wraps in a row'),
    ('wrap in a 3D model', _set(['plane'], None), 'muscles[0].path[1].wrap', 'planar model'),
    ('point inside a wrap cylinder', _set(WRAP0 + ['radius'], 0.05),
     'muscles[0].path[1].wrap.radius', 'path[0] lies inside the cylinder'),
    ('inverted limits', _set(['joints', 1, 'limits'], [2.6, 0.0]),
     'joints[1].limits', 'lower must be < upper'),
    ('non-positive mass', _set(['bodies', 0, 'mass'], 0.0), 'bodies[0].mass', 'must be > 0'),
    ('negative mass', _set(['bodies', 1, 'mass'], -1.0), 'bodies[1].mass', 'must be > 0'),
    ('non-finite number', _set(['muscles', 0, 'max_force'], float('nan')),
     'muscles[0].max_force', 'finite'),
    ('infinite position', _set(['end_effector', 'position'], [float('inf'), 0, 0]),
     'end_effector.position[0]', 'finite'),
    ('missing field', _set(['muscles'], KeyError), 'muscles', 'missing'),
    ('missing joint axis', _set(['joints', 0, 'axis'], KeyError), 'joints[0].axis', 'missing'),
    ('missing mass', _set(['bodies', 0, 'mass'], KeyError), 'bodies[0].mass', 'missing'),
    ('unknown joint parent', _set(['joints', 1, 'parent'], 'humerus'), 'joints[1].parent',
     "unknown body 'humerus'"),
    ('unknown key', _set(['muscles', 0, 'maxforce'], 3.0), 'muscles[0].maxforce',
     'unknown key'),
    ('unknown law', _set(['muscles', 0, 'model'], 'hill'), 'muscles[0].model', 'unknown model'),
    ('bad name', _set(['muscles', 0, 'name'], 'Biceps'), 'muscles[0].name', 'lowercase'),
    ('zero axis', _set(['joints', 0, 'axis'], [0, 0, 0]), 'joints[0].axis', 'zero'),
    ('l_max <= l_0', _set(['muscles', 1, 'max_length'], 0.01), 'muscles[1].max_length',
     'l_max must be > l_0'),
    ('one-body path', _set(['muscles', 0, 'path', 2, 'body'], 'world'), 'muscles[0].path',
     'crosses no joint'),
    ('substep', _set(['substep'], 0.003), 'substep', 'does not divide'),
    ('workspace outside limits', _set(['workspace', 'joints', 'elbow'], [-0.5, 1.0]),
     'workspace.joints.elbow', 'joint limits'),
    ('second parent joint', _set(['joints', 1, 'child'], 'upper_arm'), 'joints[1].child',
     'already has a parent joint'),
    ('out-of-plane point', _set(['muscles', 0, 'path', 2, 'position'], [0.1, 0.02, 0.0]),
     'muscles[0].path[2].position[1]', 'planar'),
    ('out-of-plane hand', _set(['end_effector', 'position'], [0.33, 0.01, 0.0]),
     'end_effector.position[1]', 'planar'),
    ('out-of-plane joint', _set(['joints', 1, 'axis'], [0, 0, 1]), 'joints[1].axis', 'planar'),
    ('unknown end-effector body', _set(['end_effector', 'body'], 'hand'), 'end_effector.body',
     "unknown body 'hand'"),
    ('initial posture outside the limits', _set(['initial_posture'], {'shoulder': 0.0,
                                                                       'elbow': 3.0}),
     'initial_posture.elbow', 'outside the joint limits'),
    ('broken shape', _set(['bodies', 0, 'shape'], {'type': 'cone'}), 'bodies[0].shape.type',
     'expected one of'),
]


@pytest.mark.parametrize('case, edit, field, problem', BAD, ids=[b[0] for b in BAD])
def test_bad_model_names_file_and_field(tmp_path, case, edit, field, problem):
    data = copy.deepcopy(raw_arm())
    edit(data)
    path = tmp_path / 'arm2d_6.yaml'
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ModelError) as err:
        load_model(path)
    msg = str(err.value)
    assert '\n' not in msg
    assert msg.startswith(f'arm2d_6.yaml: {field}: '), msg
    assert problem in msg, msg
    assert err.value.field == field and isinstance(err.value, ValueError)


def test_broken_and_missing_files(tmp_path):
    bad = tmp_path / 'broken.yaml'
    bad.write_text('bodies: [\n  - name: x\n')
    with pytest.raises(ModelError, match=r'^broken\.yaml: <yaml>: not valid YAML at line'):
        load_model(bad)
    with pytest.raises(ModelError, match='no such model file'):
        load_model(tmp_path / 'none.yaml')
    with pytest.raises(ModelError, match='unknown model'):
        load_model('no_such_model')
    top = tmp_path / 'list.yaml'
    top.write_text('- 1\n- 2\n')
    with pytest.raises(ModelError, match='mapping'):
        load_model(top)


def test_shape_gives_inertia_and_overrides_are_validated():
    data = raw_arm()
    del data['bodies'][1]['inertia']                # capsule r 0.03, length 0.33, 1 kg
    model = model_from_dict(data)
    i_across = model.body('forearm').inertia[2]
    rod = 1.0 * 0.33 ** 2 / 12                      # thin rod of the same mass and length
    assert rod < i_across < 1.0 * (0.33 + 0.06) ** 2 / 12 + 1e-3
    assert load_model('arm2d_6', control_period=0.04).control_period == 0.04
    with pytest.raises(ModelError, match='cannot be overridden'):
        load_model('arm2d_6', bodies=[])
    with pytest.raises(ModelError, match='success_threshold'):
        load_model('arm2d_6', success_threshold=-1.0)
