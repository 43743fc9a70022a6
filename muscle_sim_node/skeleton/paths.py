"""Muscle paths over the bones, vectorised over all muscles and points (numpy).

A muscle i is an ordered list of points q_0..q_m (origin, via points, insertion), each fixed in
a body frame (or in the world). At posture q with joint velocities qd:

- length          L_i = sum_j |q_{j+1} - q_j|
- lengthening     dL_i/dt = sum_j u_j . (v_{j+1} - v_j),  u_j = (q_{j+1} - q_j) / |...|
                  (v: the points' world velocities, v = J_point qd)
- moment arms     r_i = -dL_i/dq = -sum_j u_j^T (J_{j+1} - J_j)   (exact: the point Jacobians
                  of kinematics.py), so that the joint torque of tension T_i is r_i T_i
- forces          at point j: T_i (u towards q_{j-1}) + T_i (u towards q_{j+1}) (an end point
                  has one side); a force on a 'world' point acts on the ground and is dropped.

All points of all muscles are stacked in one array; segments are index pairs into it. The
forces at the body points are D (T_seg u), D the (points x segments) incidence matrix.
"""
from __future__ import annotations

import numpy as np

from .kinematics import Frames, Kinematics
from .model import WORLD, Model


class PathSet:
    def __init__(self, model: Model, kin: Kinematics | None = None):
        self.model = model
        self.kin = kin or Kinematics(model)
        n = model.num_muscles
        body_idx, local, mus = [], [], []
        seg_a, seg_b, seg_m = [], [], []
        for i, path in enumerate(model.paths):
            start = len(body_idx)
            for b, pos in zip(path.bodies, path.positions):
                body_idx.append(self.kin.body_index[b])
                local.append(pos)
                mus.append(i)
            for k in range(len(path.bodies) - 1):
                seg_a.append(start + k)
                seg_b.append(start + k + 1)
                seg_m.append(i)
        self.n = n
        self.body_idx = np.array(body_idx, dtype=int)
        self.local = np.array(local, dtype=np.float64).reshape(-1, 3)
        self.point_muscle = np.array(mus, dtype=int)
        self.seg_a = np.array(seg_a, dtype=int)
        self.seg_b = np.array(seg_b, dtype=int)
        self.seg_muscle = np.array(seg_m, dtype=int)
        world = self.kin.body_index[WORLD]
        self.on_body = np.flatnonzero(self.body_idx != world)     # points that get a force
        self.world_fixed = self.body_idx == world
        #: summation matrix (muscles x segments)
        self.S = np.zeros((n, len(seg_a)))
        self.S[self.seg_muscle, np.arange(len(seg_a))] = 1.0
        #: incidence (body points x segments): +1 at a segment's start, -1 at its end
        inc = np.zeros((len(body_idx), len(seg_a)))
        inc[self.seg_a, np.arange(len(seg_a))] = 1.0
        inc[self.seg_b, np.arange(len(seg_a))] = -1.0
        self.D = inc[self.on_body]
        #: (P, nq) float: joint k moves point j (Kinematics.point_velocities)
        self.moving = self.kin.ancestors[self.body_idx].astype(np.float64)
        #: link of each body point, for world.py (body rows are in tree order)
        self.force_body = self.body_idx[self.on_body]

    # --- geometry -------------------------------------------------------------------------------
    def points(self, frames: Frames) -> np.ndarray:
        """World positions (P, 3) of all path points."""
        R, p = frames.R[self.body_idx], frames.p[self.body_idx]
        return p + np.einsum('kij,kj->ki', R, self.local)

    def segments(self, pts):
        """(segment lengths (S,), unit vectors a -> b (S, 3))."""
        d = pts[self.seg_b] - pts[self.seg_a]
        seg = np.sqrt(np.einsum('ij,ij->i', d, d))
        return seg, d / seg[:, None]

    def lengths(self, q) -> np.ndarray:
        seg, _ = self.segments(self.points(self.kin.frames(q)))
        return self.S @ seg

    def jacobians(self, frames: Frames, pts) -> np.ndarray:
        return self.kin.point_jacobian(frames, self.body_idx, pts)

    def evaluate(self, q, qd=None):
        """(L (n,), dL/dt (n,) or None, moment arms r (n, nq), unit vectors (S, 3), points)."""
        fr = self.kin.frames(q)
        pts = self.points(fr)
        seg, u = self.segments(pts)
        jac = self.jacobians(fr, pts)                                   # (P, 3, nq)
        dseg = np.einsum('sd,sdk->sk', u, jac[self.seg_b] - jac[self.seg_a])   # dl_s/dq
        dldq = self.S @ dseg
        speed = None if qd is None else dldq @ np.asarray(qd, dtype=np.float64)
        return self.S @ seg, speed, -dldq, u, pts

    def moment_arms(self, q) -> np.ndarray:
        """r (n muscles, nq joints) = -dL/dq (m): positive flexes (raises q)."""
        return self.evaluate(q)[2]

    def velocity_state(self, q, qd):
        """(L, dL/dt) from the points' world velocities v = J qd."""
        fr = self.kin.frames(q)
        pts = self.points(fr)
        seg, u = self.segments(pts)
        vel = self.kin.point_velocities(fr, self.moving, pts, np.asarray(qd, dtype=np.float64))
        rate = np.einsum('sd,sd->s', u, vel[self.seg_b] - vel[self.seg_a])
        return self.S @ seg, self.S @ rate

    # --- forces ---------------------------------------------------------------------------------
    def point_forces(self, u, tension) -> np.ndarray:
        """Forces (N) at the body points (rows of self.on_body), world frame, for muscle
        tensions (n,) and segment unit vectors u (S, 3)."""
        return self.D @ (tension[self.seg_muscle][:, None] * u)

    def joint_torques(self, q, tension) -> np.ndarray:
        """Generalised force of the tensions, r^T T (nq,) N m (the virtual-work equivalent of
        the point forces)."""
        return self.moment_arms(q).T @ np.asarray(tension, dtype=np.float64)
