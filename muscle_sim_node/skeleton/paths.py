"""Muscle paths over the bones, vectorised over all muscles and points (numpy).

A muscle i is an ordered list of points (origin, via points, insertion), each fixed in a body
frame (or in the world), and optional **wrapping cylinders** between two fixed points (planar
models only; the cylinder axis is the plane's normal, +y for plane 'xz').

Straight parts. Consecutive fixed points q_j, q_{j+1}: a segment of length |q_{j+1} - q_j|.

Wraps. A wrap w between fixed points P (before) and S (after): a circle of centre C (fixed on
its body) and radius R, and a side s = +1 / -1: going from P to S the path turns round the
circle in the right-hand sense about +y (s = +1) or the other way (s = -1). With d_X = X - C,
rho_X = |d_X|, l_X = sqrt(rho_X^2 - R^2) (the tangent length), alpha_X = atan2(l_X, R), phi_X
the polar angle of d_X about +y (atan2(x, z)) and perp(d) = (d_z, 0, -d_x) (d turned by
+90 deg about +y):

- the angle from P round to S on side s: Delta = (s (phi_S - phi_P)) mod 2 pi in [0, 2 pi);
- contact when theta = Delta - alpha_P - alpha_S > 0 (and both points outside the circle):
  the path is P -> T1 (tangent), the arc T1 -> T2 of angle theta, T2 -> S (tangent), with
  T1 = C + (R / rho_P^2) (R d_P + s l_P perp(d_P)), T2 = C + (R / rho_S^2) (R d_S - s l_S
  perp(d_S)), length l_P + R theta + l_S;
- otherwise (the straight segment P-S clears the circle on side s) the straight segment: the
  two tangent nodes are put at the midpoint of P-S (two collinear segments of the same total
  length). theta = 0 at the switch, where both forms agree in length and slope. A point
  inside a circle (only possible when it and the cylinder are on bodies that move relative
  to each other) counts as no contact. theta reaches 2 pi - alpha_P - alpha_S when P and S
  line up on the same ray from C: there the path would wrap fully round and jumps to straight
  (stay away from it, e.g. keep the wrapped range well below 2 pi - alpha_P - alpha_S).

Both forms are chains of straight segments between nodes: the fixed points and, per wrap, the
tangent nodes T1, T2; a wrap adds R theta to the length. Derivatives: dL/dP = unit(P - T1),
dL/dS = unit(S - T2), dL/dC = -(dL/dP + dL/dS) (exact; rotating the circle about its axis
changes nothing), so every formula below holds with the tangent nodes moving like the
cylinder's centre (velocity v_C, Jacobian J_C) -- the same holds for the straight fallback,
where the middle node drops out:

- length          L_i = sum_segments |b - a| + sum_wraps R theta
- lengthening     dL_i/dt = sum_segments u . (v_b - v_a),  u = (b - a) / |b - a|
- moment arms     r_i = -dL_i/dq = -sum_segments u^T (J_b - J_a)   (so tension T_i gives the
                  joint torque r_i T_i)
- forces          at each node: T_i (u towards the previous node) + T_i (u towards the next
                  one), the tangent nodes' at the tangent points on the cylinder's body.
                  Segments with both ends on the same body (or both on the world) are left
                  out of the forces: their two end forces are equal, opposite and on one line
                  (no net force or moment on that body); forces on the world are dropped.
                  The two tangent forces of a wrap have opposite moments R T about C, so their
                  virtual work is (their sum) . J_C: the forces do exactly r^T T (tested).

All nodes of all muscles are stacked in one array; segments are index pairs into it. The forces
at the body nodes are D (T_seg u), D the (force nodes x segments) incidence matrix.
"""
from __future__ import annotations

import numpy as np

from .kinematics import Frames, Kinematics
from .model import WORLD, Model

_TWO_PI = 2.0 * np.pi
_PERP_IDX = np.array([2, 1, 0])
_PERP_SIGN = np.array([1.0, 0.0, -1.0])


class PathSet:
    def __init__(self, model: Model, kin: Kinematics | None = None):
        self.model = model
        self.kin = kin or Kinematics(model)
        n = model.num_muscles
        world = self.kin.body_index[WORLD]
        # material points: the fixed path points, then the wrap centres
        body_idx, local = [], []
        w_body, w_local, w_radius, w_side, w_prev, w_next, w_muscle = [], [], [], [], [], [], []
        chains = []                      # per muscle: node references ('f', k) / ('w', w)
        for i, path in enumerate(model.paths):
            radii = getattr(path, 'radii', None)
            chain = []
            for k, (b, pos) in enumerate(zip(path.bodies, path.positions)):
                if radii is not None and radii[k] > 0:
                    chain.append(('w', len(w_body)))
                    w_body.append(self.kin.body_index[b])
                    w_local.append(pos)
                    w_radius.append(float(radii[k]))
                    w_side.append(float(path.sides[k]))
                    w_muscle.append(i)
                else:
                    chain.append(('f', len(body_idx)))
                    body_idx.append(self.kin.body_index[b])
                    local.append(pos)
            for k, (kind, idx) in enumerate(chain):
                if kind == 'w':          # validate.py: never first/last, never two in a row
                    w_prev.append(chain[k - 1][1])
                    w_next.append(chain[k + 1][1])
            chains.append(chain)
        nf, nw = len(body_idx), len(w_body)
        self.n, self.nf, self.nw = n, nf, nw
        #: material-point rows of (P, S) and (C, C) of all wraps, stacked (wrap())
        self._ps_rows = np.array(w_prev + w_next, dtype=int)
        self._cc_rows = nf + np.concatenate([np.arange(nw), np.arange(nw)]).astype(int)
        self.body_idx = np.array(body_idx, dtype=int)               # fixed points
        self.local = np.array(local, dtype=np.float64).reshape(-1, 3)
        self.wrap_body = np.array(w_body, dtype=int)
        self.wrap_local = np.array(w_local, dtype=np.float64).reshape(-1, 3)
        self.wrap_radius = np.array(w_radius, dtype=np.float64)
        self.wrap_side = np.array(w_side, dtype=np.float64)
        self.wrap_prev = np.array(w_prev, dtype=int)
        self.wrap_next = np.array(w_next, dtype=int)
        self._wrap_r_2 = np.concatenate([self.wrap_radius, self.wrap_radius])
        self._wrap_r2_2 = self._wrap_r_2 ** 2
        self._wrap_r_col = self._wrap_r_2[:, None]
        self._wrap_s_2 = np.concatenate([self.wrap_side, -self.wrap_side])   # T1: +s, T2: -s
        self._mat_body = np.concatenate([self.body_idx, self.wrap_body])
        self._mat_local = np.concatenate([self.local, self.wrap_local])
        if self.kin.parallel:
            self._mat_kl = self._mat_local @ self.kin.K[0].T
            self._mat_k2l = self._mat_local @ self.kin.K2[0].T
        else:
            self._mat_kl = self._mat_k2l = None
        # nodes: fixed points (0..nf-1), T1 of wrap w (nf + w), T2 of wrap w (nf + nw + w);
        # a node's kinematics is its material point's (a tangent node moves like the centre)
        self.node_mat = np.concatenate([np.arange(nf), nf + np.arange(nw), nf + np.arange(nw)]
                                       ).astype(int)
        self.node_body = self._mat_body[self.node_mat]
        # the rows computed every substep: [P; S] of the wraps (2W), then the nodes' kinematic
        # points (fixed points, C, C) -- slices of one array, no gathers afterwards
        ext = np.concatenate([self._ps_rows, self.node_mat]).astype(int)
        self._ext_body = self._mat_body[ext]
        self._ext_local = self._mat_local[ext]
        self._ext_kl = None if self._mat_kl is None else self._mat_kl[ext]
        self._ext_k2l = None if self._mat_k2l is None else self._mat_k2l[ext]
        seg_a, seg_b, seg_m = [], [], []
        for i, chain in enumerate(chains):
            prev = None
            for kind, idx in chain:
                if kind == 'f':
                    node_in = node_out = idx
                else:
                    node_in, node_out = nf + idx, nf + nw + idx
                if prev is not None:
                    seg_a.append(prev)
                    seg_b.append(node_in)
                    seg_m.append(i)
                prev = node_out
        self.seg_a = np.array(seg_a, dtype=int)
        self.seg_b = np.array(seg_b, dtype=int)
        self.seg_muscle = np.array(seg_m, dtype=int)
        ns = len(seg_a)
        #: (segments x nodes): row s gives node b - node a
        self._dseg = np.zeros((ns, nf + 2 * nw))
        self._dseg[np.arange(ns), self.seg_b] += 1.0
        self._dseg[np.arange(ns), self.seg_a] -= 1.0
        #: summation matrices (muscles x segments), (muscles x wraps)
        self.S = np.zeros((n, ns))
        self.S[self.seg_muscle, np.arange(ns)] = 1.0
        self.Sw = np.zeros((n, nw))
        self.Sw[np.array(w_muscle, dtype=int), np.arange(nw)] = 1.0
        # forces: segments joining two bodies; nodes on a body touched by such a segment
        crossing = self.node_body[self.seg_a] != self.node_body[self.seg_b]
        inc = np.zeros((nf + 2 * nw, ns))
        cols = np.flatnonzero(crossing)
        inc[self.seg_a[cols], cols] = 1.0
        inc[self.seg_b[cols], cols] = -1.0
        self.on_body = np.flatnonzero((self.node_body != world) & np.any(inc != 0.0, axis=1))
        self.D = inc[self.on_body]
        self.world_fixed = self.body_idx == world
        #: (nodes, nq) float: joint k moves node j (Kinematics.point_velocities)
        self.moving = self.kin.ancestors[self.node_body].astype(np.float64)
        #: body (tree-order row) of each force node, for world.py
        self.force_body = self.node_body[self.on_body]
        #: planar model: the joint axes' y components (+-1; the axes are +-y), else None
        self._axis_y = np.array([j.axis[1] for j in model.joints]) if model.plane == 'xz' \
            else None
        if self._axis_y is not None:      # m_jk a_k (perp's signs folded in), (N, nq, 3)
            self._jac_weight = (self.moving * self._axis_y)[:, :, None] * _PERP_SIGN

    # --- geometry -------------------------------------------------------------------------------
    def material_points(self, frames: Frames) -> np.ndarray:
        """World positions (nf + nw, 3): the fixed points, then the wrap centres."""
        idx = self._mat_body
        if frames.sin is not None and self._mat_kl is not None:
            # parallel axes: R l = l + sin K l + (1 - cos) K^2 l, K l and K^2 l precomputed
            return (frames.p[idx] + self._mat_local + frames.sin[idx][:, None] * self._mat_kl
                    + (1.0 - frames.cos[idx])[:, None] * self._mat_k2l)
        return frames.p[idx] + np.einsum('kij,kj->ki', frames.R[idx], self._mat_local)

    def wrap(self, P, S, C):
        """(T1 (W, 3), T2 (W, 3), arc lengths R theta (W,), contact (W,) bool) of the wraps
        between points P and S round centres C (module doc)."""
        t, arc, contact = self._wrap(np.concatenate([P, S]), np.concatenate([C, C]))
        return t[:self.nw], t[self.nw:], arc, contact

    def _wrap(self, ps, cc):
        """wrap() on stacked arrays: ps = [P; S], cc = [C; C] (2W, 3); returns the tangent
        nodes [T1; T2] (2W, 3), the arcs (W,) and contact (W,) (the substep loop calls this:
        fewer, larger numpy operations)."""
        nw = self.nw
        d = ps - cc
        x, z = d[:, 0], d[:, 2]
        rho2 = x * x + z * z
        r, r2 = self._wrap_r_2, self._wrap_r2_2
        tl = np.sqrt(np.maximum(rho2 - r2, 0.0))                      # tangent lengths
        phi = np.arctan2(x, z)
        alpha = np.arctan2(tl, r)
        theta = np.mod(self.wrap_side * (phi[nw:] - phi[:nw]), _TWO_PI) - alpha[:nw] - alpha[nw:]
        contact = theta > 0.0
        inside = rho2 <= r2
        if inside.any():
            contact &= ~(inside[:nw] | inside[nw:])
        k = (r / np.maximum(rho2, r2))[:, None]
        t = cc + k * (self._wrap_r_col * d + (self._wrap_s_2 * tl)[:, None]
                      * (d[:, _PERP_IDX] * _PERP_SIGN))
        if not contact.all():
            mid = 0.5 * (ps[:nw] + ps[nw:])
            c = np.concatenate([contact, contact])[:, None]
            t = np.where(c, t, np.concatenate([mid, mid]))
        return t, self.wrap_radius * theta * contact, contact

    def nodes(self, frames: Frames):
        """(node positions (N, 3), kinematic positions (N, 3), wrap arc lengths (W,) or None):
        a tangent node's kinematic position is its cylinder's centre."""
        idx = self._ext_body
        if frames.sin is not None and self._ext_kl is not None:
            ext = (frames.p[idx] + self._ext_local + frames.sin[idx][:, None] * self._ext_kl
                   + (1.0 - frames.cos[idx])[:, None] * self._ext_k2l)
        else:
            ext = frames.p[idx] + np.einsum('kij,kj->ki', frames.R[idx], self._ext_local)
        nw2 = 2 * self.nw
        kin_pts = ext[nw2:]
        if not nw2:
            return kin_pts, kin_pts, None
        t, arc, _ = self._wrap(ext[:nw2], kin_pts[self.nf:])
        return np.concatenate([kin_pts[:self.nf], t]), kin_pts, arc

    def state(self, frames: Frames):
        """(L (n,), unit vectors u (S, 3), node positions, kinematic positions)."""
        pts, kin_pts, arc = self.nodes(frames)
        d = self._dseg @ pts
        seg = np.sqrt(np.einsum('ij,ij->i', d, d))
        u = d / seg[:, None]
        length = self.S @ seg
        if arc is not None:
            length += self.Sw @ arc
        return length, u, pts, kin_pts

    def rates(self, frames: Frames, u, kin_pts, qd) -> np.ndarray:
        """dL/dt (n,) from the nodes' velocities v = J qd."""
        qd = np.asarray(qd, dtype=np.float64)
        if self._axis_y is not None:
            # planar: v_j = sum_k m_jk qd_k a_k y x (P_j - o_k) = perp(P_j w_j - sum_k w_jk o_k)
            wq = self.moving * (qd * self._axis_y)
            arg = kin_pts * wq.sum(axis=1)[:, None] - wq @ frames.p[self.kin.body_of_joint]
            vel = arg[:, _PERP_IDX] * _PERP_SIGN
        else:
            vel = self.kin.point_velocities(frames, self.moving, kin_pts, qd)
        return self.S @ np.einsum('sd,sd->s', u, self._dseg @ vel)

    def points(self, frames: Frames) -> np.ndarray:
        """World positions (N, 3) of all nodes (fixed points, then the tangent nodes)."""
        return self.nodes(frames)[0]

    def lengths(self, q) -> np.ndarray:
        return self.state(self.kin.frames(q))[0]

    def evaluate(self, q, qd=None):
        """(L (n,), dL/dt (n,) or None, moment arms r (n, nq), unit vectors (S, 3), nodes)."""
        fr = self.kin.frames(q)
        length, u, pts, kin_pts = self.state(fr)
        dldq = self.dldq(fr, u, kin_pts)
        speed = None if qd is None else dldq @ np.asarray(qd, dtype=np.float64)
        return length, speed, -dldq, u, pts

    def dldq(self, frames: Frames, u, kin_pts) -> np.ndarray:
        """dL/dq (n, nq) = sum_segments u^T (J_b - J_a), the nodes' Jacobians J at their
        kinematic points (exact; = -r). world.py applies -dL/dq^T T as the joint torques."""
        ns, nq = len(u), self.kin.nq
        if self._axis_y is not None:
            # planar: J_jk = m_jk a_k (y x (P_j - o_k)) = m_jk a_k perp(P_j - o_k)
            rel = kin_pts[:, None, :] - frames.p[self.kin.body_of_joint][None, :, :]
            jac = rel[:, :, _PERP_IDX] * self._jac_weight                   # (N, nq, 3)
            dj = (self._dseg @ jac.reshape(len(kin_pts), -1)).reshape(ns, nq, 3)
            return self.S @ np.einsum('sd,skd->sk', u, dj)
        jac = self.kin.point_jacobian(frames, self.node_body, kin_pts)       # (N, 3, nq)
        dj = (self._dseg @ jac.reshape(len(kin_pts), -1)).reshape(ns, 3, nq)
        return self.S @ np.einsum('sd,sdk->sk', u, dj)

    def moment_arms(self, q) -> np.ndarray:
        """r (n muscles, nq joints) = -dL/dq (m): positive flexes (raises q)."""
        return self.evaluate(q)[2]

    def velocity_state(self, q, qd):
        """(L, dL/dt) from the nodes' world velocities v = J qd."""
        fr = self.kin.frames(q)
        length, u, _, kin_pts = self.state(fr)
        return length, self.rates(fr, u, kin_pts, qd)

    def contact(self, q) -> np.ndarray:
        """(W,) bool: which wraps touch their cylinder at posture q (order: muscles, then
        path order)."""
        mat = self.material_points(self.kin.frames(q))
        fixed = mat[:self.nf]
        return self.wrap(fixed[self.wrap_prev], fixed[self.wrap_next], mat[self.nf:])[3]

    # --- forces ---------------------------------------------------------------------------------
    def point_forces(self, u, tension) -> np.ndarray:
        """Forces (N) at the force nodes (rows of self.on_body), world frame, for muscle
        tensions (n,) and segment unit vectors u (S, 3)."""
        return self.D @ (tension[self.seg_muscle][:, None] * u)

    def joint_torques(self, q, tension) -> np.ndarray:
        """Generalised force of the tensions, r^T T (nq,) N m (the virtual-work equivalent of
        the point forces)."""
        return self.moment_arms(q).T @ np.asarray(tension, dtype=np.float64)
