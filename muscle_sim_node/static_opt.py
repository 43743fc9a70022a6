"""Static optimisation: the conventional inverse method the paper contrasts itself with.

For a target x the muscles' elastic tensions are affine in the excitations,
T_i = alpha_i(x) a_i + beta_i(x), so "x is a static equilibrium" is the linear constraint
G a = b with G = [alpha_i u_i] (u_i: unit vector from x to anchor i; x-z components in 2D) and
b = -sum_i beta_i u_i. The controller solves the quadratic programme

    min sum_i a_i^2   s.t.   G a = b,   0 <= a_i <= 1

with scipy's SLSQP (analytic gradients), started from the bounded least-squares solution. A
target outside the motion domain is first replaced by the closest reachable point
(MotionDomain.closest_reachable); if SLSQP still fails, the bounded least-squares excitation
(min |G a - b|^2, scipy lsq_linear) is returned: a best-effort equilibrium.

As an env controller: the excitation depends on the target only, so hold it for the episode
(``controller(obs)`` returns it for an observation).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import lsq_linear, minimize

from .domain import MotionDomain
from .layout import Layout, load_layout
from .muscles import MuscleSet
from .physics import geometry


@dataclass
class StaticSolution:
    excitation: np.ndarray     # (N,)
    target: np.ndarray         # the point solved for (the closest reachable one if projected)
    projected: bool            # the requested target was outside the domain
    residual: float            # |G a - b| (N): the static force left at the target
    method: str                # 'slsqp' or 'lsq'


class StaticOptimizationController:
    """Minimum sum-of-squares excitations holding P at a target (see module doc)."""

    def __init__(self, layout: Layout | str, domain: MotionDomain | None = None):
        self.layout = load_layout(layout) if not isinstance(layout, Layout) else layout
        self.muscles = MuscleSet(self.layout.muscles)
        self.domain = domain if domain is not None else MotionDomain(self.layout, self.muscles)
        self._axes = [0, 2] if self.layout.dimension == 2 else [0, 1, 2]

    def constraint(self, target):
        """(G, b) of the equilibrium constraint G a = b at the target."""
        lengths, u = geometry(self.layout.anchors, np.asarray(target, dtype=np.float64))
        alpha, beta = self.muscles.static_coefficients(lengths)
        ur = u[:, self._axes]
        return (alpha[:, None] * ur).T, -(beta @ ur)

    def solve(self, target) -> StaticSolution:
        x = np.array(target, dtype=np.float64).reshape(3)
        if self.layout.dimension == 2:
            x[1] = 0.0
        projected = not self.domain.contains(x)
        if projected:
            x = self.domain.closest_reachable(x)
        g, b = self.constraint(x)
        n = g.shape[1]
        start = lsq_linear(g, b, bounds=(0.0, 1.0), method='bvls').x
        scale = max(1.0, float(np.abs(g).max()))
        res = minimize(lambda a: 0.5 * a @ a, start, jac=lambda a: a, method='SLSQP',
                       bounds=[(0.0, 1.0)] * n,
                       constraints=[{'type': 'eq', 'fun': lambda a: (g @ a - b) / scale,
                                     'jac': lambda a: g / scale}],
                       options={'ftol': 1e-12, 'maxiter': 200})
        a = np.clip(res.x, 0.0, 1.0)
        resid = float(np.linalg.norm(g @ a - b))
        resid_ls = float(np.linalg.norm(g @ start - b))
        if res.success and resid <= max(1e-9, 10 * resid_ls):
            return StaticSolution(a, x, projected, resid, 'slsqp')
        return StaticSolution(np.clip(start, 0.0, 1.0), x, projected, resid_ls, 'lsq')

    def excitation(self, target) -> np.ndarray:
        """Excitations (N,) in [0,1] that make `target` (3,) the static equilibrium."""
        return self.solve(target).excitation

    def __call__(self, observation) -> np.ndarray:
        """Env policy: the observation is the target; returns a float32 action."""
        return self.excitation(np.asarray(observation, dtype=np.float64)).astype(np.float32)


def evaluate(name: str, episodes: int = 500, seed: int = 0) -> dict:
    """Run the controller for `episodes` episodes of the env (targets uniform over the domain,
    reset(seed=seed) first): final distances (m) at episode end (terminal on success, as for
    the paper's RMSE), plus the steady-state error after holding the excitation 1 s more."""
    from .envs import make_env
    env = make_env(name)
    ctl = StaticOptimizationController(env.layout, env.domain)
    final, steady, steps, successes = [], [], [], 0
    try:
        obs, _ = env.reset(seed=seed)
        for _ in range(episodes):
            action = ctl(obs)
            while True:
                obs_next, _, terminated, truncated, info = env.step(action)
                if terminated or truncated:
                    break
            final.append(info['distance'])
            steps.append(info['step'])
            successes += bool(terminated)
            world = env.task.world
            world.advance(round(1.0 / world.substep))
            steady.append(float(np.linalg.norm(world.position - env.task.target)))
            obs, _ = env.reset()
    finally:
        env.close()
    final, steady = np.array(final), np.array(steady)
    return {'env': name, 'episodes': episodes, 'rmse_final': float(np.sqrt(np.mean(final ** 2))),
            'max_final': float(final.max()), 'rmse_steady': float(np.sqrt(np.mean(steady ** 2))),
            'success_rate': successes / episodes, 'mean_steps': float(np.mean(steps))}


def main(argv=None):
    import argparse
    from .layout import PAPER_ENVS
    ap = argparse.ArgumentParser(description='Static-optimisation baseline: final-distance RMSE.')
    ap.add_argument('--envs', nargs='+', default=list(PAPER_ENVS))
    ap.add_argument('--episodes', type=int, default=500)
    ap.add_argument('--seed', type=int, default=0)
    args = ap.parse_args(argv)
    print(f'{"env":<18} {"episodes":>8} {"RMSE final mm":>13} {"max mm":>7} '
          f'{"RMSE steady mm":>14} {"success":>7} {"steps":>5}')
    for name in args.envs:
        r = evaluate(name, args.episodes, args.seed)
        print(f'{name:<18} {r["episodes"]:>8} {r["rmse_final"] * 1e3:>13.4f} '
              f'{r["max_final"] * 1e3:>7.3f} {r["rmse_steady"] * 1e3:>14.2e} '
              f'{r["success_rate"]:>7.1%} {r["mean_steps"]:>5.2f}')


if __name__ == '__main__':
    main()
