"""Tracking baselines and their evaluation: computed muscle control and static optimisation.

Computed muscle control (CMC; Thelen, Anderson & Delp 2003, J Biomech 36:321), at each control
step k with P at x, velocity v, activations a, targets r_k (the trajectory resampled to the
control period T), reference velocity v_k and acceleration acc_k (below):

1. desired acceleration  a* = acc_k + Kp (r_k - x) + Kv (v_k - v), with critically damped
   gains Kp = 1 / tau^2, Kv = 2 / tau; tau = 2 T by default (the discrete loop needs tau > T:
   at tau = T it is unstable);
2. required net muscle force  F = m a* + c v' (point damping compensated; muscle damping too),
   v' = v + T a*;
3. activations one step ahead: bounded least squares  min |G a' - (F - f_passive)|^2 +
   eps |a'|^2, G = [alpha_i u_i] and f_passive = sum beta_i u_i (force-length and directions,
   muscles.static_coefficients), with a' bounded by what the activation dynamics can reach in
   one period from a (u = 0 and u = 1; [0, 1] without activation dynamics); eps = 1e-6 picks
   the least-effort solution (as static optimisation's min sum a^2) where the fit is exact;
4. activation dynamics compensated: the excitation that brings a to a' after T
   (ActivationDynamics.excitation_for, exact inverse of the integrated step), in [0, 1].

Reference derivatives (``reference``): 'plant' -- the differences that the simulator's
integrator makes exact, v_k = (r_k - r_{k-1}) / T and acc_k = (r_{k+1} - 2 r_k + r_{k-1}) / T^2
(one semi-implicit Euler substep per period: x_{k+1} = x_k + T v_k + T^2 a, P at rest before
r_0); 'central' -- the textbook ones, numpy.gradient of the trajectory, with the acceleration at
t_{k+1} as in Thelen's CMC; 'auto' (default): 'plant' with one substep per period (the tracking
envs of point2d_6, point2d_14, point3d_8), 'central' otherwise. With 'plant' the controller
inverts the simulated step exactly up to linearisation, so it tracks to micrometres: an upper
bound for a controller that knows the simulator, not a biological one.

Where the muscles' force-length and directions are evaluated (``geometry``): 'predicted' (the
default) at x' = x + T v + (n+1)/(2n) T^2 a*, where the simulator's linearly implicit substeps
(n per period) evaluate the force, or 'current' at x, as OpenSim's CMC does for a multibody
model. This system is dominated by the muscles' stiffness (tens of N/m against a 1 g mass: the
inertial force is mN, the elastic force change over one step ~0.1 N), so forces computed at x
hold P near x and it lags; 'current' is kept to show that (bench/bench_tracking_baselines.py).

Static optimisation per waypoint (StaticTracker): the excitation making the step's target
r_{k+1} a static equilibrium (static_opt, min sum a^2), no feedback, no dynamics.

``run_tracking(task, controller, trajectory)`` runs a controller (a callable task -> excitation,
with an optional reset(task)) over a trajectory and returns a TrackingRun: per-step arrays and
rmse, max_error (m) and mean_lag (s: the time shift of the target that minimises the RMSE of
the achieved path, positive when P trails; ``tracking_metrics``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import lsq_linear

from .physics import geometry
from .tracking import TrackingTask


class ComputedMuscleControl:
    """CMC for a TrackingTask (module doc): call it with the task at step k."""

    def __init__(self, time_constant: float | None = None, geometry: str = 'predicted',
                 reference: str = 'auto', effort: float = 1e-6):
        if geometry not in ('predicted', 'current'):
            raise ValueError(f"geometry must be 'predicted' or 'current', got {geometry!r}")
        if reference not in ('auto', 'plant', 'central'):
            raise ValueError(f"reference must be 'auto', 'plant' or 'central', got {reference!r}")
        if time_constant is not None and not time_constant > 0:
            raise ValueError(f'time_constant must be > 0, got {time_constant}')
        self.time_constant, self.geometry, self.reference = time_constant, geometry, reference
        self.effort = float(effort)
        tag = [] if geometry == 'predicted' else ['current geometry']
        tag += [] if reference == 'auto' else [f'{reference} differences']
        self.name = 'cmc' + (f' tau={time_constant * 1e3:g}ms' if time_constant else '') + \
            (f' ({", ".join(tag)})' if tag else '')
        self._ref = None

    def reset(self, task: TrackingTask):
        r, period = task.targets, task.period
        ref = self.reference
        if ref == 'central' or (ref == 'auto' and task.world.substeps_per_control > 1):
            vel, acc = task.reference.velocity(), task.reference.acceleration()
            self._ref = (r, vel, np.vstack([acc[1:], acc[-1:]]))     # acceleration at t_{k+1}
            return
        prev = np.vstack([r[:1], r[:-1]])                 # r_{k-1}; r_{-1} = r_0: P starts at rest
        nxt = np.vstack([r[1:], 2 * r[-1:] - r[-2:-1]])   # r_{k+1}, extrapolated past the end
        self._ref = (r, (r - prev) / period, (nxt - 2 * r + prev) / period ** 2)

    def __call__(self, task: TrackingTask) -> np.ndarray:
        if self._ref is None or self._ref[0] is not task.targets:
            self.reset(task)
        pos, vel, acc = self._ref
        k = task.step_index
        w, lay = task.world, task.layout
        x, v, act = w.position, w.velocity, w.activation
        tau = self.time_constant or 2.0 * task.period
        a_des = acc[k] + (pos[k] - x) / tau ** 2 + 2.0 * (vel[k] - v) / tau
        if lay.dimension == 2:
            a_des[1] = 0.0
        period, n = task.period, w.substeps_per_control
        v_next = v + period * a_des
        x_geo = x + period * v + (n + 1) / (2 * n) * period ** 2 * a_des \
            if self.geometry == 'predicted' else x
        lengths, u = geometry(w.anchors, x_geo)
        alpha, beta = w.muscles.static_coefficients(lengths)
        force = lay.mass * a_des + lay.point_damping * v_next
        if w.muscles.has_damping:                     # T += d_m dl/dt, dl/dt = -u . v
            force += (w.muscles.damping * (u @ v_next)) @ u
        axes = [0, 2] if lay.dimension == 2 else [0, 1, 2]
        g = (alpha[:, None] * u[:, axes]).T
        rhs = force[axes] - beta @ u[:, axes]
        dyn = w.activation_dynamics
        lo, hi = (np.zeros(w.n), np.ones(w.n)) if dyn is None else dyn.reachable(act, period)
        hi = np.maximum(hi, lo + 1e-12)
        sq = np.sqrt(self.effort)
        sol = lsq_linear(np.vstack([g, sq * np.eye(w.n)]), np.concatenate([rhs, np.zeros(w.n)]),
                         bounds=(lo, hi), method='bvls').x
        target = np.clip(sol, lo, hi)
        if dyn is None:
            return np.clip(target, 0.0, 1.0)
        return dyn.excitation_for(act, target, period)


class StaticTracker:
    """Static optimisation per waypoint: the min sum a^2 equilibrium excitation of r_{k+1}."""

    name = 'static_opt'

    def __call__(self, task: TrackingTask) -> np.ndarray:
        return task.static.excitation(task.targets[min(task.step_index + 1, task.num_steps)])


@dataclass
class TrackingRun:
    """One controller over one trajectory: per-step arrays (index 0: the reset) and metrics
    over steps 1..K."""

    controller: str
    trajectory: str
    t: np.ndarray               # (K+1,) s since the start
    target: np.ndarray          # (K+1, 3) m
    achieved: np.ndarray        # (K+1, 3) m, P
    excitation: np.ndarray      # (K+1, N)
    activation: np.ndarray      # (K+1, N)
    force: np.ndarray           # (K+1, N) muscle tensions, N
    rmse: float                 # m
    max_error: float            # m
    mean_lag: float             # s

    def summary(self) -> dict:
        return {'controller': self.controller, 'trajectory': self.trajectory,
                'steps': len(self.t) - 1, 'duration_s': float(self.t[-1]),
                'rmse_mm': self.rmse * 1e3, 'max_error_mm': self.max_error * 1e3,
                'mean_lag_ms': self.mean_lag * 1e3}


def tracking_metrics(t, target, achieved, max_shift: float = 0.2, resolution: float = 5e-4):
    """(rmse, max_error, lag) of achieved vs target paths sampled at times t (steps 1..K; the
    reset sample at index 0 is left out). lag: the shift s in [-max_shift, max_shift] (s, step
    `resolution`) minimising the RMSE between achieved(t) and target(t - s) (linear
    interpolation, over the times where t - s lies inside the trajectory)."""
    t, target, achieved = (np.asarray(a, dtype=np.float64) for a in (t, target, achieved))
    err = np.linalg.norm(achieved[1:] - target[1:], axis=1)
    rmse, worst = float(np.sqrt(np.mean(err ** 2))), float(err.max())
    best, lag = np.inf, 0.0
    m = int(round(max_shift / resolution))
    for s in resolution * np.arange(-m, m + 1):
        ts = t[1:] - s
        keep = (ts >= t[0]) & (ts <= t[-1])
        if keep.sum() < max(3, 0.5 * len(ts)):
            continue
        shifted = np.stack([np.interp(ts[keep], t, target[:, j]) for j in range(3)], 1)
        e = float(np.mean(np.sum((achieved[1:][keep] - shifted) ** 2, axis=1)))
        if e < best - 1e-30:
            best, lag = e, float(s)
    return rmse, worst, lag


def run_tracking(task: TrackingTask, controller, trajectory=None, name: str | None = None
                 ) -> TrackingRun:
    """Run `controller` over `trajectory` (Trajectory, spec, None: a random one) on `task`."""
    r = task.reset(trajectory)
    if hasattr(controller, 'reset'):
        controller.reset(task)
    rows = [r]
    while not task.done:
        rows.append(task.step(controller(task)))
    t = np.array([q.time for q in rows])
    target = np.array([q.target for q in rows])
    achieved = np.array([q.point_mass for q in rows])
    rmse, worst, lag = tracking_metrics(t, target, achieved)
    label = name or getattr(controller, 'name', type(controller).__name__)
    return TrackingRun(label, task.reference.name, t, target, achieved,
                       np.array([q.excitation for q in rows]),
                       np.array([q.activation for q in rows]),
                       np.array([q.muscle_force for q in rows]), rmse, worst, lag)
