"""Skeleton kinematics and muscle paths: moment arms, lengthening speeds, wrapping cylinders
and the forces along paths, against finite differences, PyBullet and the point-mass muscle
model. Real PyBullet."""
import math

import numpy as np
import pybullet as p
import pytest

from muscle_sim_node.muscles import MuscleSet
from muscle_sim_node.physics import geometry
from muscle_sim_node.skeleton.kinematics import Kinematics
from muscle_sim_node.skeleton.model import load_model, model_from_dict
from muscle_sim_node.skeleton.paths import PathSet
from muscle_sim_node.skeleton.world import SkeletonWorld


@pytest.fixture(scope='module')
def arm():
    return load_model('arm2d_6')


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


def assert_matches_finite_differences(paths, q, qd, eps=1e-6):
    """evaluate()'s lengths, moment arms r = -dl/dq and lengthening speed dl/dq q_dot (and
    velocity_state's speed) against lengths() and its central differences."""
    fd = np.stack([(paths.lengths(q + eps * e) - paths.lengths(q - eps * e)) / (2 * eps)
                   for e in np.eye(len(q))], 1)
    length, speed, r, _, _ = paths.evaluate(q, qd)
    assert np.allclose(length, paths.lengths(q)), q
    assert np.allclose(-r, fd, atol=1e-8), q
    assert np.allclose(speed, fd @ qd, atol=1e-8), q
    assert np.allclose(paths.velocity_state(q, qd)[1], speed, atol=1e-12), q


def test_moment_arms_and_lengthening_speed_match_finite_differences(arm):
    paths = PathSet(arm)
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = rng.uniform(arm.limits[:, 0] + 0.05, arm.limits[:, 1] - 0.05)
        assert_matches_finite_differences(paths, q, rng.normal(size=2))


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
        assert_matches_finite_differences(paths, q, rng.normal(size=2))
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
