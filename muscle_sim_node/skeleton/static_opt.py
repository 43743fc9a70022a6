"""Static optimisation with moment arms: the excitations that hold the hand at a target.

1. Inverse kinematics (closed form, planar two-joint chain): for the hand target T, the joint
   angles q with hand(q) = T. Of the two solutions (elbow flexed one way or the other) the one
   inside the joint limits is taken; when both are, the one nearer the workspace's centre (for
   arm2d_6 the elbow limits [0, 2.6] rad admit only the flexed branch q_elbow >= 0).
2. Equilibrium at q: the muscles' elastic tensions are affine in the excitations, T_i =
   alpha_i(L_i) a_i + beta_i(L_i) (MuscleSet.static_coefficients, both muscle laws), so
   holding q, r(q)^T T + Q_g(q) = 0 (r: the moment arms, Q_g: the generalised gravity force),
   is the linear constraint G a = b with G = r^T diag(alpha), b = -(r^T beta + Q_g).
3. min sum a_i^2 s.t. G a = b, 0 <= a <= 1: scipy SLSQP from the bounded least-squares start
   (scipy lsq_linear), as muscle_sim_node/static_opt.py does for the point mass; the bounded
   least-squares excitation is kept when SLSQP fails.
4. Stability (``stability_margin`` kappa > 0, default 2 N m/rad): the equilibrium must also
   be stable, i.e. the joint stiffness K(q, a) = -d(r^T T + Q_g)/dq must have its smallest
   eigenvalue >= kappa. Where a muscle's moment arm varies with the angle (straight path
   segments), its tension times dr/dq is a 'geometric' stiffness of either sign that can make
   the minimum-effort equilibrium unstable or barely stable. arm2d_6's moment arms are
   constant (wrapping cylinders), so its plain minimum is stable, but soft (smallest
   stiffness eigenvalue ~0.27 N m/rad in the workspace): the arm takes ~10 s to get within
   0.5 mm of it; with kappa = 2 it is on the target to 1 um after 10 s (docs/SKELETON.md has
   the figures).
   K is affine in a (tension is, and so is its length derivative: T = alpha a + beta), so
   K(a) = K_0 + sum_i a_i K_i (central differences in q, exact for that affine form up to
   rounding): the constraint lambda_min(K(a)) >= kappa (gradient v^T K_i v) asks for the
   least co-contraction that makes the posture an attractor. kappa = 0 gives plain static
   optimisation.

rest_posture / equilibrium: the posture where a held excitation leaves the arm at rest (a
minimum of the muscles' elastic energy minus the gravity work, L-BFGS-B inside the limits).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import lsq_linear, minimize

from ..muscles import MuscleSet
from .model import Model, load_model
from .paths import PathSet


class IKError(ValueError):
    """A hand target without a joint-space solution inside the limits."""


def equilibrium(model: Model, a, q0=None, paths: PathSet | None = None,
                muscles: MuscleSet | None = None) -> np.ndarray:
    """A stable rest posture (nq,) for held activations a, from q0 (default: the workspace
    centre): minimises sum_i U_i(L_i(q)) - sum_b m_b g . c_b(q) inside the joint limits."""
    paths = paths or PathSet(model)
    muscles = muscles or MuscleSet(model.muscles)
    kin = paths.kin
    a = np.asarray(a, dtype=np.float64)
    masses = np.array([b.mass for b in model.bodies])
    names = [b.name for b in model.bodies]
    coms = [b.com for b in model.bodies]
    g = np.asarray(model.gravity)

    def energy(q):
        length, _, r, _, _ = paths.evaluate(q)
        e = float(muscles.potential(length, a).sum())
        grad = -(r.T @ muscles.tension(length, a))
        if np.any(g):
            pts = kin.world_points(kin.frames(q), names, coms)
            e -= float(masses @ (pts @ g))
            grad -= kin.gravity_torque(q)
        return e, grad

    start = model.workspace.mean(axis=1) if q0 is None else np.asarray(q0, dtype=np.float64)
    res = minimize(energy, start, jac=True, method='L-BFGS-B', bounds=model.limits.tolist(),
                   options={'ftol': 1e-15, 'gtol': 1e-12, 'maxiter': 2000})
    return np.asarray(res.x)


def rest_posture(model: Model, paths=None, muscles=None) -> np.ndarray:
    """The zero-excitation rest posture (the default start of an episode)."""
    return equilibrium(model, np.zeros(model.num_muscles), None, paths, muscles)


# --- inverse kinematics -------------------------------------------------------------------------
def _planar_chain(model: Model, paths: PathSet):
    kin = paths.kin
    if model.plane != 'xz' or model.num_joints != 2:
        raise IKError('closed-form IK needs a planar (xz) model with two joints')
    j0, j1 = model.joints
    if j1.parent != j0.child or model.end_effector[1] != j1.child:
        raise IKError('closed-form IK needs a chain world -> joint 0 -> joint 1 -> hand')
    fr = kin.frames(np.zeros(2))
    o1 = fr.p[kin.body_index[j0.child]]
    o2 = fr.p[kin.body_index[j1.child]]
    hand = kin.hand(np.zeros(2))
    ang = lambda v: math.atan2(v[2], v[0])        # noqa: E731 - angle in the x-z plane
    sig = (-float(j0.axis[1]), -float(j1.axis[1]))   # +1: q rotates x towards z
    return o1, float(np.hypot(*(o2 - o1)[[0, 2]])), float(np.hypot(*(hand - o2)[[0, 2]])), \
        ang(o2 - o1), ang(hand - o2), sig


def inverse_kinematics(model: Model, target, paths: PathSet | None = None) -> np.ndarray:
    """Joint angles (2,) that put the hand at target (3,) (y ignored); IKError when out of
    reach or outside the limits."""
    paths = paths or PathSet(model)
    o1, l1, l2, phi1, phi2, (s1, s2) = _planar_chain(model, paths)
    t = np.asarray(target, dtype=np.float64).reshape(3)
    dx, dz = t[0] - o1[0], t[2] - o1[2]
    dist2 = dx * dx + dz * dz
    c = (dist2 - l1 * l1 - l2 * l2) / (2 * l1 * l2)
    if c > 1 + 1e-12 or c < -1 - 1e-12:
        raise IKError(f'target {t.tolist()} is out of reach ({math.sqrt(dist2):.4f} m from '
                      f'the shoulder; reach {abs(l1 - l2):.4f}..{l1 + l2:.4f} m)')
    lim, centre = model.limits, model.workspace.mean(axis=1)
    best = None
    for gamma in (math.acos(min(1.0, max(-1.0, c))), -math.acos(min(1.0, max(-1.0, c)))):
        q2 = (gamma - (phi2 - phi1)) / s2
        theta1 = math.atan2(dz, dx) - math.atan2(l2 * math.sin(gamma), l1 + l2 * math.cos(gamma))
        q1 = (theta1 - phi1) / s1
        q = np.array([q1, q2])
        for k in range(2):       # the 2 pi representative inside the limits, if any
            while q[k] > lim[k, 1] + 1e-9:
                q[k] -= 2 * math.pi
            while q[k] < lim[k, 0] - 1e-9:
                q[k] += 2 * math.pi
        if np.all(q >= lim[:, 0] - 1e-9) and np.all(q <= lim[:, 1] + 1e-9):
            if best is None or np.linalg.norm(q - centre) < np.linalg.norm(best - centre):
                best = np.clip(q, lim[:, 0], lim[:, 1])
    if best is None:
        raise IKError(f'target {t.tolist()} needs joint angles outside the limits')
    return best


# --- the excitations ----------------------------------------------------------------------------
@dataclass
class ArmStaticSolution:
    excitation: np.ndarray     # (n,)
    posture: np.ndarray        # (nq,) joint angles solved for
    residual: float            # |G a - b| (N m): the torque left unbalanced
    method: str                # 'slsqp' or 'lsq'


class ArmStaticOptimization:
    """Minimum sum-of-squares excitations holding the hand at a target (module doc)."""

    def __init__(self, model: Model | str, stability_margin: float = 2.0):
        self.model = load_model(model) if not isinstance(model, Model) else model
        self.paths = PathSet(self.model)
        self.muscles = MuscleSet(self.model.muscles)
        self.stability_margin = float(stability_margin)

    def torque(self, q, a) -> np.ndarray:
        """Elastic muscle torque plus gravity, r^T T + Q_g (nq,) N m, at rest at q."""
        length, _, r, _, _ = self.paths.evaluate(q)
        return r.T @ self.muscles.tension(length, a) + self.paths.kin.gravity_torque(q)

    def stiffness_terms(self, q, eps: float = 1e-6):
        """(K_0 (nq, nq), K_i (n, nq, nq)): joint stiffness K(a) = K_0 + sum a_i K_i."""
        q = np.asarray(q, dtype=np.float64)
        n, nq = self.model.num_muscles, self.model.num_joints
        basis = np.vstack([np.zeros(n), np.eye(n)])
        cols = []
        for k in range(nq):
            dq = np.zeros(nq)
            dq[k] = eps
            cols.append([-(self.torque(q + dq, a) - self.torque(q - dq, a)) / (2 * eps)
                         for a in basis])
        kmat = np.array(cols).transpose(1, 2, 0)            # (n + 1, nq, nq): [i, row, col]
        kmat = 0.5 * (kmat + kmat.transpose(0, 2, 1))       # symmetric (conservative forces)
        return kmat[0], kmat[1:] - kmat[0]

    def stiffness(self, q, a) -> np.ndarray:
        k0, ki = self.stiffness_terms(q)
        return k0 + np.tensordot(np.asarray(a, dtype=np.float64), ki, axes=1)

    def constraint(self, q):
        """(G (nq, n), b (nq,)) of the equilibrium constraint G a = b at posture q."""
        length, _, r, _, _ = self.paths.evaluate(q)
        alpha, beta = self.muscles.static_coefficients(length)
        g = (r * alpha[:, None]).T
        return g, -(r.T @ beta + self.paths.kin.gravity_torque(q))

    def solve_posture(self, q) -> ArmStaticSolution:
        q = np.asarray(q, dtype=np.float64)
        g, b = self.constraint(q)
        n = g.shape[1]
        start = lsq_linear(g, b, bounds=(0.0, 1.0), method='bvls').x
        scale = max(1.0, float(np.abs(g).max()))
        cons = [{'type': 'eq', 'fun': lambda a: (g @ a - b) / scale, 'jac': lambda a: g / scale}]
        kappa = self.stability_margin
        if kappa > 0:
            k0, ki = self.stiffness_terms(q)

            def lam(a):
                w, v = np.linalg.eigh(k0 + np.tensordot(a, ki, axes=1))
                return w[0], v[:, 0]

            cons.append({'type': 'ineq', 'fun': lambda a: np.array([lam(a)[0] - kappa]),
                         'jac': lambda a: np.einsum('r,irc,c->i', lam(a)[1], ki,
                                                    lam(a)[1])[None, :]})
        resid_ls = float(np.linalg.norm(g @ start - b))
        # SLSQP may stop on a line-search warning at the optimum (tight ftol): a result is
        # judged by the constraints it meets; from the least-squares start, then from a
        # co-contracted one
        for x0 in (start, np.full(n, 0.3)):
            res = minimize(lambda a: 0.5 * a @ a, x0, jac=lambda a: a, method='SLSQP',
                           bounds=[(0.0, 1.0)] * n, constraints=cons,
                           options={'ftol': 1e-14, 'maxiter': 300})
            a = np.clip(res.x, 0.0, 1.0)
            resid = float(np.linalg.norm(g @ a - b))
            stable = kappa <= 0 or lam(a)[0] >= kappa - 1e-6
            if stable and resid <= max(1e-9, 10 * resid_ls):
                return ArmStaticSolution(a, q, resid, 'slsqp')
        return ArmStaticSolution(np.clip(start, 0.0, 1.0), q, resid_ls, 'lsq')

    def solve(self, target) -> ArmStaticSolution:
        return self.solve_posture(inverse_kinematics(self.model, target, self.paths))

    def excitation(self, target) -> np.ndarray:
        return self.solve(target).excitation

    def __call__(self, observation) -> np.ndarray:
        """Env policy: the observation is the target; a float32 action."""
        return self.excitation(np.asarray(observation, dtype=np.float64)).astype(np.float32)


def hold_error(world, controller: ArmStaticOptimization, target, seconds: float = 3.0) -> float:
    """|hand - target| (m) after holding the static excitation for `seconds` from the world's
    start posture (at rest)."""
    world.reset_state()
    a = controller.excitation(target)
    if world.activation_dynamics is not None:
        world.set_activation(np.zeros(world.n))
    world.set_excitation(a)
    world.advance(int(round(seconds / world.substep)))
    return float(np.linalg.norm(world.hand - np.asarray(target, dtype=np.float64)))


def main(argv=None):
    """Hold test of the baseline: for random workspace targets, the excitations' size, the
    stiffness margin, and |hand - target| after holding them from the start posture."""
    import argparse
    from .world import SkeletonWorld
    ap = argparse.ArgumentParser(description=main.__doc__.split('\n')[0])
    ap.add_argument('--model', default='arm2d_6')
    ap.add_argument('--targets', type=int, default=40)
    ap.add_argument('--seconds', type=float, nargs='+', default=[10.0, 15.0])
    ap.add_argument('--margins', type=float, nargs='+', default=[0.0, 1.0, 2.0])
    ap.add_argument('--seed', type=int, default=1)
    ap.add_argument('--episodes', type=int, default=50,
                    help='env episodes with the baseline as the policy (0: skip)')
    args = ap.parse_args(argv)
    model = load_model(args.model)
    world = SkeletonWorld(model)
    ws = model.workspace
    grid = [np.array([a, b]) for a in np.linspace(*ws[0], 8) for b in np.linspace(*ws[1], 8)] \
        if model.num_joints == 2 else []
    try:
        for kappa in args.margins:
            ctl = ArmStaticOptimization(model, stability_margin=kappa)
            lam = [np.linalg.eigvalsh(ctl.stiffness(q, ctl.solve_posture(q).excitation))[0]
                   for q in grid]
            rng = np.random.default_rng(args.seed)
            amax, methods, errors = [], [], {s: [] for s in args.seconds}
            for _ in range(args.targets):
                target = world.kin.hand(rng.uniform(ws[:, 0], ws[:, 1]))
                sol = ctl.solve(target)
                amax.append(sol.excitation.max())
                methods.append(sol.method)
                for sec in args.seconds:
                    errors[sec].append(hold_error(world, ctl, target, sec))
            print(f'{model.name} margin {kappa:g} N m/rad: {args.targets} targets, '
                  f'{methods.count("slsqp")} solved by SLSQP; max excitation: max '
                  f'{max(amax):.3f}, mean {np.mean(amax):.3f}'
                  + (f'; min stiffness eigenvalue on an 8x8 workspace grid {min(lam):.3f} '
                     f'N m/rad' if grid else ''))
            for sec, err in errors.items():
                e = np.array(err) * 1e3
                print(f'  |hand - target| after holding {sec:g} s: median {np.median(e):.4f} mm, '
                      f'max {e.max():.4f} mm, over 1 mm: {int((e > 1).sum())}')
        if args.episodes:
            print(evaluate_env(model, args.episodes, args.seed))
    finally:
        world.close()


def evaluate_env(model, episodes: int = 50, seed: int = 0) -> str:
    """The baseline as an env policy (its excitation held for the whole episode): success
    rate and final distances over `episodes` episodes of ArmEnv (reset(seed) first)."""
    from .env import ArmEnv
    env = ArmEnv(model)
    ctl = ArmStaticOptimization(env.model)
    final, steps, success = [], [], 0
    try:
        obs, _ = env.reset(seed=seed)
        for _ in range(episodes):
            action = ctl(obs)
            while True:
                _, _, term, trunc, info = env.step(action)
                if term or trunc:
                    break
            final.append(info['distance'])
            steps.append(info['step'])
            success += bool(term)
            obs, _ = env.reset()
    finally:
        env.close()
    final = np.array(final) * 1e3
    return (f'{env.model.name} env, baseline policy, {episodes} episodes (max '
            f'{env.model.max_episode_steps} steps of {env.model.control_period:g} s): success '
            f'{success / episodes:.1%}, final distance RMSE {np.sqrt(np.mean(final ** 2)):.2f} mm, '
            f'median {np.median(final):.2f} mm, max {final.max():.2f} mm, mean steps '
            f'{np.mean(steps):.1f}')


if __name__ == '__main__':
    main()
