"""Forward kinematics of a skeleton model in numpy (revolute joints, a tree rooted at world).

Body b's frame: origin at its parent joint, R_b = R_parent Rot(axis_b, q_b), p_b = p_parent +
R_parent origin_b (Rodrigues: Rot = I + sin q K + (1 - cos q) K^2, K the axis' cross matrix).
The world axis of joint b is z_b = R_b axis_b; a point P on body b moves with joint k (an
ancestor of b, or b's own joint) as dP/dq_k = z_k x (P - p_k): the point Jacobian, exact.
This is the same kinematics PyBullet integrates (the URDF of urdf.py): world.py uses it for the
muscle paths every substep; tests check it against PyBullet's link states.
"""
from __future__ import annotations

import numpy as np

from .model import WORLD, Model


_I1, _I2 = np.array([1, 2, 0]), np.array([2, 0, 1])


def cross3(a, b):
    """a x b over the last axis (length 3), broadcasting; np.cross is ~4x slower on small
    arrays (the substep loop calls this)."""
    return a[..., _I1] * b[..., _I2] - a[..., _I2] * b[..., _I1]


def _cross_matrix(a):
    x, y, z = a
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


class Frames:
    """World rotations R (nb, 3, 3), origins p (nb, 3) and joint axes z (nb, 3) of the bodies
    (tree order) at one posture; entry nb is the world (identity, origin). With parallel joint
    axes also sin, cos (nb + 1,) of the bodies' angles about the common axis (world: 0, 1),
    R_b = I + sin K + (1 - cos) K^2; else None."""

    __slots__ = ('_R', 'p', 'z', 'sin', 'cos', '_K')

    def __init__(self, R, p, z, sin=None, cos=None, K=None):
        self._R, self.p, self.z, self.sin, self.cos, self._K = R, p, z, sin, cos, K

    @property
    def R(self):
        """(nb + 1, 3, 3); with parallel axes formed on first use (the substep loop of a
        planar model does not need it)."""
        if self._R is None:
            k, k2 = self._K
            s, c = self.sin, self.cos
            self._R = np.eye(3) + s[:, None, None] * k + (1.0 - c)[:, None, None] * k2
        return self._R


class Kinematics:
    def __init__(self, model: Model):
        self.model = model
        names = [b.name for b in model.bodies]
        self.body_index = {n: i for i, n in enumerate(names)}
        self.body_index[WORLD] = len(names)          # the extra 'world' row
        self.nb = len(names)
        self.nq = model.num_joints
        jointof = {j.child: k for k, j in enumerate(model.joints)}
        self.joint_of_body = np.array([jointof[n] for n in names], dtype=int)
        self.body_of_joint = np.empty(self.nq, dtype=int)
        self.body_of_joint[self.joint_of_body] = np.arange(self.nb)
        self.parent = np.array([self.body_index[model.joints[jointof[n]].parent]
                                for n in names], dtype=int)
        self.origin = np.array([model.joints[jointof[n]].origin for n in names]).reshape(-1, 3)
        self.axis = np.array([model.joints[jointof[n]].axis for n in names]).reshape(-1, 3)
        self.K = np.array([_cross_matrix(a) for a in self.axis]).reshape(-1, 3, 3)
        self.K2 = self.K @ self.K
        # ancestors[b, k]: joint k moves body b (rows: bodies in tree order, + world row)
        anc = np.zeros((self.nb + 1, self.nq), dtype=bool)
        for b in range(self.nb):
            pa = self.parent[b]
            if pa < self.nb:
                anc[b] = anc[pa]
            anc[b, self.joint_of_body[b]] = True
        self.ancestors = anc
        _, ee_body, ee_pos = model.end_effector
        #: the end effector: its body, its position there, the joints that move it (float)
        self._ee = (ee_body, ee_pos, anc[[self.body_index[ee_body]]].astype(np.float64))
        self._eye = np.eye(3)
        # all axes equal (e.g. a planar model): rotations commute, R_b = Rot(axis, theta_b)
        # with theta_b the sum of q over b's joint and its ancestors' -- frames() vectorised
        self.parallel = self.nb > 0 and bool(np.allclose(self.axis, self.axis[0], rtol=0.0,
                                                         atol=1e-15))
        if self.parallel:
            self._theta = anc[:self.nb][:, self.joint_of_body].astype(np.float64)  # (nb, nb)
            self._theta_w = np.vstack([self._theta, np.zeros((1, self.nb))])    # + world row
            self._kv = self.origin @ self.K[0].T                # K origin
            self._k2v = self.origin @ self.K2[0].T
            self._k_pair = (self.K[0], self.K2[0])

    # --- frames -------------------------------------------------------------------------
    def frames(self, q) -> Frames:
        q = np.asarray(q, dtype=np.float64)
        if self.parallel:
            qb = q[self.joint_of_body]
            theta_w = self._theta_w @ qb                    # body angles about the axis, world 0
            s_w, c_w = np.sin(theta_w), np.cos(theta_w)
            sp, cp = s_w[self.parent], c_w[self.parent]     # the parents' angles
            w = self.origin + sp[:, None] * self._kv + (1.0 - cp)[:, None] * self._k2v
            # p_b = sum over b and its ancestors a of R_parent(a) origin_a (_theta is also the
            # body-ancestry matrix); R_b (Frames.R, lazy) = I + sin K + (1 - cos) K^2
            return Frames(None, self._theta_w @ w, self.axis, s_w, c_w, self._k_pair)
        qb = q[self.joint_of_body]
        s, c = np.sin(qb), np.cos(qb)
        rj = self._eye + s[:, None, None] * self.K + (1.0 - c)[:, None, None] * self.K2
        nb = self.nb
        R = np.empty((nb + 1, 3, 3))
        p = np.empty((nb + 1, 3))
        R[nb] = self._eye
        p[nb] = 0.0
        parent, origin = self.parent, self.origin
        for b in range(nb):
            pa = parent[b]
            if pa == nb:
                R[b] = rj[b]
                p[b] = origin[b]
            else:
                R[b] = R[pa] @ rj[b]
                p[b] = p[pa] + R[pa] @ origin[b]
        z = np.einsum('bij,bj->bi', R[:nb], self.axis)
        return Frames(R, p, z)

    def world_points(self, frames: Frames, bodies, positions) -> np.ndarray:
        """World coordinates (k, 3) of points given in their bodies' frames."""
        idx = np.array([self.body_index[b] for b in bodies], dtype=int)
        return frames.p[idx] + np.einsum('kij,kj->ki', frames.R[idx],
                                         np.asarray(positions, dtype=np.float64))

    def point_velocities(self, frames: Frames, moving, points, qd) -> np.ndarray:
        """World velocities (k, 3) of points, v = sum_k m_k qd_k z_k x (P - o_k), with
        moving = self.ancestors[body_idx] as float (k, nq): J qd without forming J."""
        zj = frames.z[self.body_of_joint]
        wq = moving * qd                                  # (k, nq)
        return cross3(wq @ zj, points) - wq @ cross3(zj, frames.p[self.body_of_joint])

    def end_effector_state(self, frames: Frames, qd) -> tuple[np.ndarray, np.ndarray]:
        """(position (3,), velocity J(q) qd (3,)) of the model's end effector."""
        body, pos, moving = self._ee
        point = self.world_points(frames, [body], [pos])
        return point[0], self.point_velocities(frames, moving, point, qd)[0]

    def point_jacobian(self, frames: Frames, body_idx, points) -> np.ndarray:
        """dP/dq (k, 3, nq) of world points on bodies body_idx (world rows give zeros)."""
        zj = frames.z[self.body_of_joint]                 # (nq, 3) world joint axes
        oj = frames.p[self.body_of_joint]                 # (nq, 3) joint positions
        jac = cross3(zj[None, :, :], points[:, None, :] - oj[None, :, :])   # (k, nq, 3)
        jac *= self.ancestors[body_idx][:, :, None]
        return jac.transpose(0, 2, 1)

    # --- the end effector and gravity ---------------------------------------------------------
    def hand(self, q) -> np.ndarray:
        _, body, pos = self.model.end_effector
        return self.world_points(self.frames(q), [body], [pos])[0]

    def hand_jacobian(self, q) -> np.ndarray:
        _, body, pos = self.model.end_effector
        fr = self.frames(q)
        pts = self.world_points(fr, [body], [pos])
        return self.point_jacobian(fr, np.array([self.body_index[body]]), pts)[0]

    def gravity_torque(self, q) -> np.ndarray:
        """Generalised gravity force Q_g(q) = sum_b J_com,b^T m_b g (nq,) N m; zero without
        gravity. Holding posture q needs muscle torques -Q_g(q)."""
        g = self.model.gravity
        if not np.any(g):
            return np.zeros(self.nq)
        fr = self.frames(q)
        names = [b.name for b in self.model.bodies]
        coms = self.world_points(fr, names, [b.com for b in self.model.bodies])
        jac = self.point_jacobian(fr, np.arange(self.nb), coms)         # (nb, 3, nq)
        masses = np.array([b.mass for b in self.model.bodies])
        return np.einsum('bdk,d,b->k', jac, g, masses)
