"""The PyBullet world of a skeleton model: the generated URDF loaded in a DIRECT client, the
muscles' joint torques applied every substep.

Per substep: the joint positions and velocities (one getJointStates call) give, through the
numpy kinematics (kinematics.py, exact), the paths' nodes (attachment and via points, wrap
tangent points) and dL/dq (paths.py); the muscle law of muscles.py (ConstantExcitationKernel:
MuscleSet's formulas with the activation folded in) at the paths' lengths, plus the muscle
damping c dL/dt (dL/dt = dL/dq qd; c = d_m + d_a F_max (a + p_f), the kernel's damping at the
activation: MuscleSet.damping_coefficients), gives the tensions T; the joint torques -dL/dq^T T =
r^T T -- the generalised force of the forces the paths exert at their nodes (applied_forces();
tested to do that virtual work) -- go to setJointMotorControlArray(TORQUE_CONTROL) (the
velocity motors are off); then stepSimulation (Bullet's Featherstone multibody, semi-implicit
Euler, joint limits as constraints, the URDF joint damping). An overshoot past a limit, which
Bullet's limit constraint leaves uncorrected, is removed before the next substep and at the
end of each advance() (_onto_limits).

Why joint torques and not applyExternalForce at the nodes: for a
WORLD_FRAME force Bullet takes the lever arm from the link's cached pose, and after a
stepSimulation that cache holds the pose of the step before (getLinkState without
computeForwardKinematics lags by one step; the accelerations differ from M^-1 (J^T F - c) from
the second substep on). The lag pumps energy into oscillations (docs/SKELETON.md); with the
joint torques the energy of an undamped arm stays within 3e-4 J of its start. The torques are also one call
instead of one per node.

Forces are explicit; the substep is the model's (an accuracy and stability choice: for arm2d_6
at full excitation the fastest mode is ~25 rad/s and the fastest damping rate (max eigenvalue
of M^-1 C, with its activation-dependent muscle damping) ~167 /s over the joint limits, so
omega h ~ 0.12 and h c / I ~ 0.84 at h = 5 ms: below 1, an explicit substep does not reverse
the damped velocity).

Activation dynamics (model key activation_dynamics): the held excitation drives the activations
through activation.ActivationDynamics, integrated exactly over each substep before its force;
off: the excitation is the activation.
"""
from __future__ import annotations

import os
import tempfile

import numpy as np
import pybullet as p

from ..activation import ActivationDynamics
from ..muscles import ConstantExcitationKernel, MuscleSet, validate_excitation
from .kinematics import Kinematics
from .model import Model
from .paths import PathSet
from .urdf import model_urdf


class SkeletonWorld:
    """One PyBullet DIRECT world holding the model's multibody."""

    def __init__(self, model: Model):
        self.model = model
        self.kin = Kinematics(model)
        self.paths = PathSet(model, self.kin)
        self.muscles = MuscleSet(model.muscles)
        self.n = model.num_muscles
        self.nq = model.num_joints
        self.substep = float(model.substep)
        self.substeps_per_control = max(1, round(model.control_period / model.substep))
        self.time = 0.0
        self.activation_dynamics = None if model.activation_dynamics is None else \
            ActivationDynamics(*model.activation_dynamics)
        self._excitation = np.zeros(self.n)
        self._activation = self._excitation

        self.client = p.connect(p.DIRECT)
        if self.client < 0:
            raise RuntimeError('pybullet.connect(DIRECT) failed')
        cid = self.client
        p.resetSimulation(physicsClientId=cid)
        p.setGravity(*[float(g) for g in model.gravity], physicsClientId=cid)
        p.setTimeStep(self.substep, physicsClientId=cid)
        p.setPhysicsEngineParameter(numSubSteps=0, physicsClientId=cid)
        fd, path = tempfile.mkstemp(prefix=f'{model.name}_', suffix='.urdf')
        try:
            with os.fdopen(fd, 'w') as f:
                f.write(model_urdf(model))
            self.body = p.loadURDF(path, useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE,
                                   physicsClientId=cid)
        finally:
            os.unlink(path)
        by_name = {p.getJointInfo(self.body, i, physicsClientId=cid)[1].decode(): i
                   for i in range(p.getNumJoints(self.body, physicsClientId=cid))}
        #: PyBullet joint (= link) index of each model joint, in model order
        self.joint_ids = [by_name[j.name] for j in model.joints]
        #: PyBullet link index of each body (tree order)
        self.link_of_body = [self.joint_ids[k] for k in self.kin.joint_of_body]
        for link in self.joint_ids:
            p.changeDynamics(self.body, link, linearDamping=0.0, angularDamping=0.0,
                             activationState=p.ACTIVATION_STATE_DISABLE_SLEEPING,
                             physicsClientId=cid)
        # no motors: the joints move only under the muscles, gravity, damping and limits
        p.setJointMotorControlArray(self.body, self.joint_ids, p.VELOCITY_CONTROL,
                                    forces=[0.0] * self.nq, physicsClientId=cid)
        self._force_links = [self.link_of_body[b] for b in self.paths.force_body]
        self._bounds = [(j.lower, j.upper) for j in model.joints]
        self.reset_state()

    # --- state --------------------------------------------------------------------------------
    @property
    def rest_posture(self) -> np.ndarray:
        from .static_opt import rest_posture
        if not hasattr(self, '_rest'):
            self._rest = rest_posture(self.model, self.paths, self.muscles)
        return self._rest.copy()

    def start_posture(self) -> np.ndarray:
        ini = self.model.initial_posture
        return self.rest_posture if ini is None else np.array(ini)

    def reset_state(self, q=None, qd=None):
        """Joint angles q (default: the start posture) and velocities qd (default 0)."""
        q = self.start_posture() if q is None else np.asarray(q, dtype=np.float64)
        qd = np.zeros(self.nq) if qd is None else np.asarray(qd, dtype=np.float64)
        for k, jid in enumerate(self.joint_ids):
            p.resetJointState(self.body, jid, float(q[k]), float(qd[k]),
                              physicsClientId=self.client)

    def joint_state(self):
        """(q (nq,), qd (nq,)) rad, rad/s."""
        st = p.getJointStates(self.body, self.joint_ids, physicsClientId=self.client)
        return np.array([s[0] for s in st]), np.array([s[1] for s in st])

    @property
    def joint_angles(self) -> np.ndarray:
        return self.joint_state()[0]

    @property
    def hand(self) -> np.ndarray:
        """World position (3,) of the end effector."""
        return self.kin.hand(self.joint_state()[0])

    @property
    def excitation(self) -> np.ndarray:
        return self._excitation.copy()

    @property
    def activation(self) -> np.ndarray:
        return self._activation.copy()

    def set_excitation(self, excitation, validated: bool = False):
        a = np.array(excitation, dtype=np.float64) if validated else \
            validate_excitation(excitation, self.n)
        self._excitation = a
        if self.activation_dynamics is None:
            self._activation = a

    def set_activation(self, activation):
        a = validate_excitation(activation, self.n)
        if self.activation_dynamics is None:
            self.set_excitation(a, validated=True)
        else:
            self._activation = a

    def muscle_lengths(self) -> np.ndarray:
        return self.paths.lengths(self.joint_state()[0])

    def muscle_forces(self) -> np.ndarray:
        """Tensions T_i (N) at the current state and activation, damping included."""
        q, qd = self.joint_state()
        length, rate = self.paths.velocity_state(q, qd)
        return self.muscles.tension(length, self._activation, rate)

    # --- stepping -----------------------------------------------------------------------------
    def _forces(self, q, qd, kernel, frames=None):
        """(body-point forces (K, 3) N, their world positions (K, 3)) at state (q, qd): the
        muscle law through `kernel` (elastic tension at the activation) plus muscle damping
        c dL/dt (c: kernel.damping), distributed along the paths (paths.py)."""
        paths = self.paths
        fr = self.kin.frames(q) if frames is None else frames
        length, u, pts, kin_pts = paths.state(fr)
        t = kernel(length)[0]
        if self.muscles.has_damping:
            t = t + kernel.damping * paths.rates(fr, u, kin_pts, qd)
        return paths.D @ (t[paths.seg_muscle][:, None] * u), pts[paths.on_body]

    def _torques(self, q, qd, kernel):
        """The muscles' joint torques (nq,) N m at state (q, qd): -dL/dq^T T = r^T T, the
        generalised force of the point forces (their virtual work; tested), with T the
        muscle law through `kernel` plus muscle damping c dL/dt (c: kernel.damping),
        dL/dt = dL/dq qd."""
        paths = self.paths
        fr = self.kin.frames(q)
        length, u, _, kin_pts = paths.state(fr)
        g = paths.dldq(fr, u, kin_pts)
        t = kernel(length)[0]
        if self.muscles.has_damping:
            t = t + kernel.damping * (g @ qd)
        return -(t @ g)

    def _onto_limits(self, states):
        """Bullet's multibody joint-limit constraint stops a joint at its limit but leaves the
        overshoot of that step (up to h |qd|): put such a joint back on the limit, its velocity
        into the limit removed (an inelastic stop). Returns the corrected joint states."""
        out = []
        for jid, s, (lo, hi) in zip(self.joint_ids, states, self._bounds):
            q, qd = s[0], s[1]
            if q < lo or q > hi:
                q, qd = (lo, max(qd, 0.0)) if q < lo else (hi, min(qd, 0.0))
                p.resetJointState(self.body, jid, q, qd, physicsClientId=self.client)
            out.append((q, qd))
        return out

    def applied_forces(self):
        """[(link index, force (3,), world point (3,)), ...]: the forces the paths exert at
        their nodes at the current state (without activation dynamics' update); the next
        substep applies their generalised force as joint torques. For tests and inspection."""
        q, qd = self.joint_state()
        f, x = self._forces(q, qd, ConstantExcitationKernel(self.muscles, self._activation))
        return list(zip(self._force_links, f, x))

    def advance(self, substeps: int | None = None):
        """Advance `substeps` substeps (default: one control period) with the held excitation.
        Per substep: one getJointStates, ~40 small numpy operations (kinematics, paths and
        wraps, the muscle law as muscles.ConstantExcitationKernel, which folds the activation
        in, the generalised force of the point forces), one setJointMotorControlArray
        (TORQUE_CONTROL: the muscles' joint torques), one stepSimulation."""
        n = self.substeps_per_control if substeps is None else int(substeps)
        cid, body, ids = self.client, self.body, self.joint_ids
        get_states, motor, step = p.getJointStates, p.setJointMotorControlArray, p.stepSimulation
        torque_mode, torques_at = p.TORQUE_CONTROL, self._torques
        act_dyn, h = self.activation_dynamics, self.substep
        kernel = ConstantExcitationKernel(self.muscles, self._activation)
        array, bounds = np.array, self._bounds
        for _ in range(n):
            st = get_states(body, ids, physicsClientId=cid)
            if any(s[0] < lo or s[0] > hi for s, (lo, hi) in zip(st, bounds)):
                st = self._onto_limits(st)
            q = array([s[0] for s in st])
            qd = array([s[1] for s in st])
            if act_dyn is not None:
                self._activation = act_dyn.step(self._activation, self._excitation, h)
                kernel = ConstantExcitationKernel(self.muscles, self._activation)
            motor(body, ids, torque_mode, forces=torques_at(q, qd, kernel).tolist(),
                  physicsClientId=cid)
            step(physicsClientId=cid)
        st = get_states(body, ids, physicsClientId=cid)     # the state observers will read
        if any(s[0] < lo or s[0] > hi for s, (lo, hi) in zip(st, bounds)):
            self._onto_limits(st)
        self.time += n * h

    def observe(self):
        """(q, hand (3,), tensions (n,)) at the current state, from one joint-state read."""
        q, qd = self.joint_state()
        fr = self.kin.frames(q)
        length, u, _, kin_pts = self.paths.state(fr)
        rate = self.paths.rates(fr, u, kin_pts, qd)
        _, body, pos = self.model.end_effector
        hand = self.kin.world_points(fr, [body], [pos])[0]
        return q, hand, self.muscles.tension(length, self._activation, rate)

    def step_control(self, excitation=None):
        if excitation is not None:
            self.set_excitation(excitation)
        self.advance()

    def close(self):
        if getattr(self, 'client', -1) >= 0:
            try:
                p.disconnect(physicsClientId=self.client)
            except p.error:
                pass
            self.client = -1

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass
