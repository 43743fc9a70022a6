"""The PyBullet world: one point mass P pulled by axial muscles towards fixed anchors.

PyBullet (DIRECT, its own physicsClientId, gravity 0) is the integrator of record: every substep
the muscle and damping forces are applied to P with applyExternalForce (WORLD_FRAME) and
stepSimulation advances it with Bullet's semi-implicit (symplectic) Euler:
v' = v + h F/m, x' = x + h v'.

Stiffness. Fully excited, the 24-muscle layout has a natural frequency near 360 rad/s with a
damping ratio ~0.15, so plain explicit forces need substeps well under 5 ms. Instead the force
handed to PyBullet is *linearly implicit* (Baraff & Witkin 1998): with K = df/dx and
C = df/dv at the start of the substep,

    (m I - h C - h^2 K) dv = h (f + h K v),      F_applied = m dv / h,

so Bullet's update lands exactly on a linearly implicit (backward) Euler step. It is stable for
any substep (K is made negative semi-definite, see below), dissipates rather than creates energy,
and keeps static equilibria exact (f = 0, v = 0 gives dv = 0). The substep is then an accuracy
choice, taken from the layout's stiffness bound (choose_substep; docs/SIMULATION.md).

K of one muscle with tension T and dT/dl = k: -k u u^T - (T/l)(I - u u^T). Negative tension or
negative stiffness (possible with Thelen muscles or muscle damping) is left out of the implicit
part (clamped at 0): it is integrated explicitly, which keeps the matrix positive definite.

2D layouts: P stays in the plane y = 0. Every anchor has y = 0, so the muscle forces have no y
component; the y row of the update is dropped (zero y force) and reset puts y = 0 exactly.

Activation dynamics (layout key activation_dynamics, activation.py): when on, the held
excitation drives each muscle's activation, integrated exactly over every substep before that
substep's force, and the forces use the activation; when off (the paper's layouts) the
excitation is the activation and nothing else changes.
"""
from __future__ import annotations

import math

import numpy as np
import pybullet as p

from .activation import ActivationDynamics
from .layout import Layout
from .muscles import ConstantExcitationKernel, MuscleSet, validate_excitation

#: Upper limit of the substep (s): ArtiSynth's maximum step in the authors' model.
MAX_SUBSTEP = 0.01
#: The substep h is chosen so that omega_bound * h <= SUBSTEP_KAPPA (docs/SIMULATION.md).
SUBSTEP_KAPPA = 4.0


# --- statics shared by the physics, the motion domain and static optimisation --------------------
def geometry(anchors: np.ndarray, x: np.ndarray):
    """(lengths (N,), unit vectors from P to the anchors (N, 3)) for P at x."""
    d = anchors - x
    lengths = np.sqrt(np.einsum('ij,ij->i', d, d))
    return lengths, d / lengths[:, None]


def static_force(muscles: MuscleSet, anchors: np.ndarray, x, a) -> np.ndarray:
    """Net elastic muscle force on P at rest at x (N), excitations a."""
    lengths, u = geometry(anchors, np.asarray(x, dtype=np.float64))
    return muscles.tension(lengths, a) @ u


def static_stiffness(muscles: MuscleSet, anchors, x, a):
    """(force (3,), K = d force / dx (3, 3)) at rest at x."""
    lengths, u = geometry(anchors, np.asarray(x, dtype=np.float64))
    t, k = muscles.tension_and_stiffness(lengths, a)
    g = t / lengths
    kmat = -((k - g)[:, None] * u).T @ u - g.sum() * np.eye(3)
    return t @ u, kmat


def equilibrium(muscles: MuscleSet, anchors, a, x0, dimension=3, tol=1e-12, max_iter=200):
    """A stable static equilibrium of P for excitations a, from x0: Newton on the muscles'
    potential energy with a backtracking line search (accepting steps that lower the energy or,
    once the energy is flat to rounding, the force). A saddle or maximum (possible with Thelen
    muscles' negative stiffness) is left by a small push along the unstable direction. In 2D,
    y stays at 0. Returns x (3,)."""
    x = np.array(x0, dtype=np.float64)
    dims = [0, 2] if dimension == 2 else [0, 1, 2]
    if dimension == 2:
        x[1] = 0.0

    def energy(y):
        lengths, _ = geometry(anchors, y)
        return float(muscles.potential(lengths, a).sum())

    scale = float(np.linalg.norm(anchors - x, axis=1).mean())
    e = energy(x)
    for _ in range(max_iter):
        f, kmat = static_stiffness(muscles, anchors, x, a)
        fr = f[dims]
        kr = -kmat[np.ix_(dims, dims)]
        fnorm = np.linalg.norm(fr)
        lam, vec = np.linalg.eigh(kr)
        if fnorm < tol:
            if lam[0] > 0:
                break
            x[dims] += 1e-3 * scale * vec[:, 0]      # unstable stationary point: push off
            e = energy(x)
            continue
        if lam[0] > 1e-12 * max(1.0, lam[-1]):
            step = np.linalg.solve(kr, fr)
        else:                                     # not convex here: a damped gradient step
            step = fr / max(abs(lam).max(), 1e-9)
        t = 1.0
        while True:
            y = x.copy()
            y[dims] += t * step
            ey = energy(y)
            if ey <= e - 1e-4 * t * (step @ fr) or t < 1e-10:
                break
            fy = static_force(muscles, anchors, y, a)[dims]
            if abs(ey - e) <= 1e-13 * max(abs(e), 1e-30) and np.linalg.norm(fy) < fnorm:
                break
            t *= 0.5
        x, e = y, ey
    return x


def rest_position(layout: Layout, muscles: MuscleSet | None = None) -> np.ndarray:
    """Where P rests with zero excitation (passive forces only): the default initial position."""
    muscles = muscles or MuscleSet(layout.muscles)
    x0 = layout.anchors.mean(axis=0)
    return equilibrium(muscles, layout.anchors, np.zeros(layout.num_muscles), x0,
                       layout.dimension)


def stiffness_bound(layout: Layout, muscles: MuscleSet | None = None) -> float:
    """Upper bound (N/m) of the norm of P's stiffness matrix with all muscles fully excited,
    over the muscle lengths met in the motion domain: the lengths at the equilibria for zero,
    full and each single-muscle excitation, widened by 20% (the linear model's bound does not
    depend on that range; the Thelen passive curve does, steeply)."""
    muscles = muscles or MuscleSet(layout.muscles)
    n = layout.num_muscles
    rest = rest_position(layout, muscles)
    excitations = [np.zeros(n), np.ones(n)] + list(np.eye(n))
    lengths = [np.linalg.norm(layout.anchors - equilibrium(muscles, layout.anchors, a, rest,
                                                            layout.dimension), axis=1)
               for a in excitations]
    lengths = np.concatenate(lengths)
    return muscles.stiffness_bound(max_length=1.2 * lengths.max(), min_length=0.8 * lengths.min())


def choose_substep(layout: Layout, muscles: MuscleSet | None = None) -> float:
    """The physics substep h (s): layout.substep if given, else the largest h <= MAX_SUBSTEP with
    omega_bound h <= SUBSTEP_KAPPA, omega_bound = sqrt(stiffness_bound / mass), that divides the
    control period into an integer number of substeps."""
    period = layout.control_period
    if layout.substep is not None:
        h = layout.substep
    else:
        omega = math.sqrt(stiffness_bound(layout, muscles) / layout.mass)
        h = min(MAX_SUBSTEP, SUBSTEP_KAPPA / omega)
    return period / max(1, math.ceil(period / h - 1e-9))


class MuscleWorld:
    """One PyBullet DIRECT world with the layout's point mass and anchors."""

    def __init__(self, layout: Layout, substep: float | None = None):
        self.layout = layout
        self.muscles = MuscleSet(layout.muscles)
        self.n = layout.num_muscles
        self.anchors = np.array(layout.anchors)
        self._anchors2 = np.ascontiguousarray(self.anchors[:, [0, 2]])
        self._anchor_x = np.ascontiguousarray(self.anchors[:, 0])
        self._anchor_z = np.ascontiguousarray(self.anchors[:, 2])
        #: Use the specialised planar loop when it applies (tests switch it off to compare).
        self.fast_planar = True
        self.dimension = layout.dimension
        self.mass = float(layout.mass)
        self.point_damping = float(layout.point_damping)
        self.rest = rest_position(layout, self.muscles)
        if substep is None:
            substep = choose_substep(layout, self.muscles)
        else:   # the largest value <= substep that divides the control period
            substep = layout.control_period / max(1, math.ceil(layout.control_period / substep
                                                               - 1e-9))
        self.substep = float(substep)
        self.substeps_per_control = max(1, round(layout.control_period / self.substep))
        self.time = 0.0
        self._excitation = np.zeros(self.n)
        self._kernel = ConstantExcitationKernel(self.muscles, self._excitation)
        #: ActivationDynamics, or None: the excitation acts directly (the paper's model).
        self.activation_dynamics = None if layout.activation_dynamics is None else \
            ActivationDynamics(*layout.activation_dynamics)
        self._activation = self._excitation

        self.client = p.connect(p.DIRECT)
        if self.client < 0:
            raise RuntimeError('pybullet.connect(DIRECT) failed')
        cid = self.client
        p.resetSimulation(physicsClientId=cid)
        p.setGravity(0.0, 0.0, 0.0, physicsClientId=cid)
        p.setTimeStep(self.substep, physicsClientId=cid)
        p.setPhysicsEngineParameter(numSubSteps=0, physicsClientId=cid)
        start = self.rest if layout.initial_position is None else np.array(layout.initial_position)
        # No collision shape: P touches nothing, so Bullet does no collision work.
        self.body = p.createMultiBody(baseMass=self.mass, baseCollisionShapeIndex=-1,
                                      basePosition=start.tolist(), physicsClientId=cid)
        p.changeDynamics(self.body, -1, linearDamping=0.0, angularDamping=0.0,
                         activationState=p.ACTIVATION_STATE_DISABLE_SLEEPING,
                         physicsClientId=cid)
        # The anchors: fixed (mass 0) bodies, for completeness of the world; they exert nothing.
        self.anchor_bodies = [p.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=-1,
                                                basePosition=a.tolist(), physicsClientId=cid)
                              for a in self.anchors]
        self.reset_state(start)

    # --- state ---------------------------------------------------------------------------
    def reset_state(self, position=None, velocity=None):
        """Put P at position (default: rest) with velocity (default: 0)."""
        x = self.rest.copy() if position is None else np.array(position, dtype=np.float64)
        v = np.zeros(3) if velocity is None else np.array(velocity, dtype=np.float64)
        if self.dimension == 2:
            x[1] = 0.0
            v[1] = 0.0
        p.resetBasePositionAndOrientation(self.body, x.tolist(), (0.0, 0.0, 0.0, 1.0),
                                          physicsClientId=self.client)
        p.resetBaseVelocity(self.body, v.tolist(), (0.0, 0.0, 0.0), physicsClientId=self.client)

    @property
    def position(self) -> np.ndarray:
        return np.array(p.getBasePositionAndOrientation(self.body, physicsClientId=self.client)[0])

    @property
    def velocity(self) -> np.ndarray:
        return np.array(p.getBaseVelocity(self.body, physicsClientId=self.client)[0])

    @property
    def excitation(self) -> np.ndarray:
        return self._excitation.copy()

    def set_excitation(self, excitation, validated: bool = False):
        """Hold these excitations (validated and clipped to [0,1] unless `validated` says the
        caller already did) until changed."""
        a = np.array(excitation, dtype=np.float64) if validated else \
            validate_excitation(excitation, self.n)
        self._excitation = a
        if self.activation_dynamics is None:
            self._activation = a
        self._kernel = ConstantExcitationKernel(self.muscles, self._activation)

    @property
    def activation(self) -> np.ndarray:
        """The activations the muscle forces use (the excitation when activation dynamics are
        off)."""
        return self._activation.copy()

    def set_activation(self, activation):
        """Set the activation state (validated, clipped to [0,1]); without activation dynamics
        this is set_excitation."""
        a = validate_excitation(activation, self.n)
        if self.activation_dynamics is None:
            self.set_excitation(a, validated=True)
            return
        self._activation = a
        self._kernel = ConstantExcitationKernel(self.muscles, a)

    def muscle_lengths(self) -> np.ndarray:
        return geometry(self.anchors, self.position)[0]

    def muscle_forces(self) -> np.ndarray:
        """Tensions T_i (N) at the current state and activation, damping included."""
        x, v = self.position, self.velocity
        lengths, u = geometry(self.anchors, x)
        t = self._kernel(lengths)[0]
        if self.muscles.has_damping:
            t = t - self.muscles.damping * (u @ v)
        return t

    def energy(self) -> float:
        """Kinetic energy of P plus the muscles' elastic energy at the activation (J)."""
        x, v = self.position, self.velocity
        lengths, _ = geometry(self.anchors, x)
        return 0.5 * self.mass * float(v @ v) + float(
            self.muscles.potential(lengths, self._activation).sum())

    # --- stepping -----------------------------------------------------------------------
    def advance(self, substeps: int | None = None):
        """Advance `substeps` physics substeps (default: one control period) with the held
        excitation. The hot loop: a few vectorised numpy operations over the muscles, a closed
        form 2x2 / 3x3 solve, one applyExternalForce and one stepSimulation per substep."""
        n = self.substeps_per_control if substeps is None else int(substeps)
        if self.activation_dynamics is not None:       # activation first, then the force
            if n != 1:
                for _ in range(n):
                    self.advance(1)
                return
            self._activation = self.activation_dynamics.step(self._activation, self._excitation,
                                                             self.substep)
            self._kernel = ConstantExcitationKernel(self.muscles, self._activation)
        cid, body = self.client, self.body
        get_pos, get_vel = p.getBasePositionAndOrientation, p.getBaseVelocity
        apply, step = p.applyExternalForce, p.stepSimulation
        world = p.WORLD_FRAME
        origin = (0.0, 0.0, 0.0)
        kernel = self._kernel
        h = self.substep
        m = self.mass
        c = self.point_damping
        has_damping = self.muscles.has_damping
        damping = self.muscles.damping
        clamp = has_damping or not self.muscles.all_linear   # tension/stiffness may be < 0
        planar = self.dimension == 2
        anchors = self._anchors2 if planar else self.anchors
        h2 = h * h
        base = m + h * c
        ratio = m / h
        if planar and not clamp and not has_damping and self.fast_planar:
            self._advance_planar(n)
            return
        einsum, sqrt, hypot, maximum, array = np.einsum, np.sqrt, np.hypot, np.maximum, np.array
        for _ in range(n):
            pos = get_pos(body, physicsClientId=cid)[0]
            vel = get_vel(body, physicsClientId=cid)[0]
            if planar:
                v0, v1 = vel[0], vel[2]
                d = anchors - array((pos[0], pos[2]))   # P -> anchor, (N, 2)
                v = array((v0, v1))
            else:
                v0, v1, v2 = vel
                d = anchors - array(pos)
                v = array(vel)
            lengths = hypot(d[:, 0], d[:, 1]) if planar else sqrt(einsum('ij,ij->i', d, d))
            q = 1.0 / lengths
            t, k = kernel(lengths)
            dvq = (d @ v) * q                        # u . v = -dl/dt
            if has_damping:
                t = t - damping * dvq
            tq = t * q                               # T / l: force = sum (T/l) d
            if clamp:
                g = maximum(tq, 0.0)
                kk = maximum(k, 0.0) - g
            else:
                g = tq
                kk = k - g
            gs = float(g.sum())
            # f = sum (T/l) d - c v;  K v = -sum kk (u.v) u - gs v
            # A = (m + h c + h^2 gs) I + sum w u u^T,  w = h^2 kk (+ h d_m)
            w = kk * h2 if not has_damping else kk * h2 + h * damping
            fk = (tq, (kk * dvq) * q) @ d             # rows: sum (T/l) d, sum kk (u.v) u
            am = ((w * q * q)[:, None] * d).T @ d
            diag = base + h2 * gs
            (f0, f1, *f2), (k0, k1, *k2) = fk.tolist()
            cg = c + h * gs
            if planar:
                r0 = h * (f0 - cg * v0 - h * k0)
                r1 = h * (f1 - cg * v1 - h * k1)
                (a00, a01), (_, a11) = am.tolist()
                a00 += diag
                a11 += diag
                s = ratio / (a00 * a11 - a01 * a01)
                force = ((a11 * r0 - a01 * r1) * s, 0.0, (a00 * r1 - a01 * r0) * s)
            else:
                r0 = h * (f0 - cg * v0 - h * k0)
                r1 = h * (f1 - cg * v1 - h * k1)
                r2 = h * (f2[0] - cg * v2 - h * k2[0])
                (a00, a01, a02), (_, a11, a12), (_, _, a22) = am.tolist()
                a00 += diag
                a11 += diag
                a22 += diag
                c00 = a11 * a22 - a12 * a12
                c01 = a02 * a12 - a01 * a22
                c02 = a01 * a12 - a02 * a11
                c11 = a00 * a22 - a02 * a02
                c12 = a01 * a02 - a00 * a12
                c22 = a00 * a11 - a01 * a01
                s = ratio / (a00 * c00 + a01 * c01 + a02 * c02)
                force = ((c00 * r0 + c01 * r1 + c02 * r2) * s,
                         (c01 * r0 + c11 * r1 + c12 * r2) * s,
                         (c02 * r0 + c12 * r1 + c22 * r2) * s)
            apply(body, -1, force, origin, world, physicsClientId=cid)
            step(physicsClientId=cid)
        self.time += n * h

    def _advance_planar(self, n: int):
        """advance() specialised for the common case (2D, no muscle damping, tensions and
        stiffnesses >= 0, e.g. all linear muscles): the same update on x and z columns with
        np.dot, ~10% fewer numpy calls. test_sim_physics checks it matches the general loop."""
        cid, body = self.client, self.body
        get_pos, get_vel = p.getBasePositionAndOrientation, p.getBaseVelocity
        apply, step = p.applyExternalForce, p.stepSimulation
        world = p.WORLD_FRAME
        origin = (0.0, 0.0, 0.0)
        kernel = self._kernel
        h = self.substep
        c = self.point_damping
        h2 = h * h
        base = self.mass + h * c
        ratio = self.mass / h
        ax, az = self._anchor_x, self._anchor_z
        hypot, dot = np.hypot, np.dot
        for _ in range(n):
            pos = get_pos(body, physicsClientId=cid)[0]
            vel = get_vel(body, physicsClientId=cid)[0]
            v0, v1 = vel[0], vel[2]
            d0 = ax - pos[0]                          # P -> anchor, x and z columns
            d1 = az - pos[2]
            lengths = hypot(d0, d1)
            q = 1.0 / lengths
            t, k = kernel(lengths)
            tq = t * q                                # T / l
            wq = (k - tq) * q * q                     # (k - T/l) / l^2
            a = wq * lengths * ((d0 * v0 + d1 * v1) * q)   # (k - T/l)(u.v) / l
            wd0 = wq * d0
            gs = float(tq.sum())
            a00 = dot(wd0, d0) * h2 + base + h2 * gs
            a01 = dot(wd0, d1) * h2
            a11 = dot(wq * d1, d1) * h2 + base + h2 * gs
            cg = c + h * gs
            r0 = h * (dot(tq, d0) - cg * v0 - h * dot(a, d0))
            r1 = h * (dot(tq, d1) - cg * v1 - h * dot(a, d1))
            sc = ratio / (a00 * a11 - a01 * a01)
            apply(body, -1, ((a11 * r0 - a01 * r1) * sc, 0.0, (a00 * r1 - a01 * r0) * sc),
                  origin, world, physicsClientId=cid)
            step(physicsClientId=cid)
        self.time += n * h

    def step_control(self, excitation=None):
        """Set the excitation (if given) and advance exactly one control period."""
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
