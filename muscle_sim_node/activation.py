"""First-order muscle activation dynamics: excitation u -> activation a (both in [0, 1]).

    da/dt = (u - a) / tau(u, a),
    tau   = tau_act * (0.5 + 1.5 a)     if u > a   (activation)
            tau_deact / (0.5 + 1.5 a)   otherwise  (deactivation)

This is the form of Thelen (2003, J Biomech Eng 125:70), as used by OpenSim's
MuscleFirstOrderActivationDynamicModel (Thelen2003Muscle defaults: tau_act 15 ms, tau_deact
50 ms), and by MuJoCo's muscle actuators (``mju_muscleDynamics`` in engine_util_misc.c, which
cites Millard et al. 2013) with hard switching (smoothing width 0). The defaults here are
MuJoCo's ``timeconst`` defaults, tau_act = 10 ms, tau_deact = 40 ms. Unlike OpenSim there is
no minimum activation (a may reach 0). The small-signal time constant at activation a is
tau_act (0.5 + 1.5 a) rising (5 ms at a = 0, 20 ms at a = 1) and tau_deact / (0.5 + 1.5 a)
falling (80 ms at a = 0, 20 ms at a = 1).

Integration is exact for an excitation held constant over the interval (zero-order hold, as
the simulator holds it over a control period), so any step length is stable and a never
leaves [0, 1] nor overshoots u:

- rising, w = u - a, c = 0.5 + 1.5 u, b = 1.5 / c: separating variables gives
  t / tau_act = c ln(w0 / w) - 1.5 (w0 - w), solved by w = -W0(-b w0 exp(-b w0 - t/(c tau_act))) / b
  (W0: the principal branch of Lambert's W; b w0 < 1 keeps the argument in [-1/e, 0]);
- falling, w = a - u: dw/dt = -w (c + 1.5 w) / tau_deact, a logistic equation:
  w / (c + 1.5 w) = w0 / (c + 1.5 w0) exp(-c t / tau_deact).

``excitation_for`` inverts one step (the excitation that reaches a given activation after dt,
clamped to [0, 1] when out of reach): computed muscle control's activation compensation.
"""
from __future__ import annotations

import numpy as np
from scipy.special import lambertw

#: MuJoCo's default muscle time constants (s).
TAU_ACT = 0.01
TAU_DEACT = 0.04


class ActivationDynamics:
    """Activation dynamics with time constants tau_act, tau_deact (s), vectorised over muscles."""

    def __init__(self, tau_act: float = TAU_ACT, tau_deact: float = TAU_DEACT):
        if not (tau_act > 0 and tau_deact > 0 and np.isfinite(tau_act) and np.isfinite(tau_deact)):
            raise ValueError(f'time constants must be finite and > 0, got {tau_act}, {tau_deact}')
        self.tau_act = float(tau_act)
        self.tau_deact = float(tau_deact)

    def __repr__(self):
        return f'ActivationDynamics(tau_act={self.tau_act}, tau_deact={self.tau_deact})'

    def time_constant(self, u, a) -> np.ndarray:
        """tau(u, a) (s)."""
        u, a = np.broadcast_arrays(np.asarray(u, float), np.clip(np.asarray(a, float), 0, 1))
        g = 0.5 + 1.5 * a
        return np.where(u > a, self.tau_act * g, self.tau_deact / g)

    def derivative(self, u, a) -> np.ndarray:
        """da/dt (1/s) for excitations u and activations a."""
        u = np.clip(np.asarray(u, float), 0.0, 1.0)
        return (u - np.asarray(a, float)) / self.time_constant(u, a)

    def step(self, a, u, dt: float) -> np.ndarray:
        """Activations after holding excitations u for dt seconds from activations a (exact;
        a and u of the same shape, or scalars)."""
        a = np.clip(np.asarray(a, dtype=np.float64), 0.0, 1.0)
        u = np.clip(np.asarray(u, dtype=np.float64), 0.0, 1.0)
        c = 0.5 + 1.5 * u
        rise = np.maximum(u - a, 0.0)                       # w0 of the rising branch
        fall = np.maximum(a - u, 0.0)                       # w0 of the falling branch
        b = 1.5 / c
        with np.errstate(over='ignore', under='ignore'):     # extreme time constants: 0 or inf
            z = -b * rise * np.exp(-b * rise - dt / (c * self.tau_act))
            r = fall / (c + 1.5 * fall) * np.exp(-c * dt / self.tau_deact)
        w_rise = np.minimum(-lambertw(z).real / b, rise)
        w_fall = np.minimum(c * r / (1.0 - 1.5 * r), fall)
        return u - w_rise + w_fall                          # one of the two is 0

    def reachable(self, a, dt: float):
        """(lowest, highest) activations reachable after dt from a (u = 0 and u = 1)."""
        a = np.asarray(a, dtype=np.float64)
        return self.step(a, np.zeros_like(a), dt), self.step(a, np.ones_like(a), dt)

    def excitation_for(self, a, target, dt: float, iterations: int = 48) -> np.ndarray:
        """Excitations in [0, 1] that bring activations a to `target` after dt (the step is
        monotone in u: bisection to 2^-iterations); the nearest bound where out of reach."""
        a = np.clip(np.asarray(a, dtype=np.float64), 0.0, 1.0)
        target = np.clip(np.asarray(target, dtype=np.float64), 0.0, 1.0)
        lo, hi = np.zeros_like(a), np.ones_like(a)
        for _ in range(iterations):
            mid = 0.5 * (lo + hi)
            below = self.step(a, mid, dt) < target
            lo = np.where(below, mid, lo)
            hi = np.where(below, hi, mid)
        return 0.5 * (lo + hi)
