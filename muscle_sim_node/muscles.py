"""The one muscle model of the simulator, vectorised over muscles (numpy, no per-muscle loop).

Every muscle runs in a straight line from its fixed anchor A_i to the point mass P. Its length is
l_i = |A_i - P| (m), its lengthening rate dl_i/dt = -u_i . v (m/s) with u_i = (A_i - P) / l_i the
unit vector from P towards the anchor, and it pulls P towards its anchor with tension T_i (N):
the force on P is T_i u_i.

Two force-length models, selectable per muscle (``model`` in the layout YAML):

``linear`` (default) -- ArtiSynth ``LinearAxialMuscle``, as in the authors' model::

    T = F_max * r(l) * (a + p_f) + d_m * dl/dt,   r(l) = clamp((l - l_0) / (l_max - l_0), 0, 1)

  ``rest_length`` is l_0 (ArtiSynth's "optLength": the zero-force length), ``max_length`` is
  l_max, ``passive_fraction`` is p_f, ``damping`` is d_m (N s/m).

``thelen2003`` -- Hill-type, Thelen (2003) with a rigid tendon (force-length only)::

    T = F_max * (a * f_L(l~) + f_PE(l~)) + d_m * dl/dt,   l~ = l / l_opt
    f_L(l~)  = exp(-(l~ - 1)^2 / gamma),                           gamma = 0.45
    f_PE(l~) = (exp(k_PE (l~ - 1) / eps0) - 1) / (exp(k_PE) - 1)   for l~ > 1, else 0
               k_PE = 5, eps0 = 0.6

  ``optimal_length`` is l_opt.

Neither model clamps T at zero: with d_m > 0 a fast-shortening muscle can push, exactly as in
ArtiSynth (the default d_m is 0). Excitations are clipped to [0, 1] (``validate_excitation``).

Opt-in (OPTIONAL_PARAMS, skeleton models only; the point-mass layouts neither accept nor use
it): ``activation_damping`` d_a (s/m), a damping that scales with the activation, the
linearised force-velocity relation of a Hill-type muscle (force F_0 f_V(v) with f_V'(0) ~
(1 + 1/k_Hill) / v_max, the slope growing with the force F_0 the muscle can develop)::

    T = (elastic) + (d_m + d_a * F_max * (a + p)) * dl/dt,   p = p_f (linear), 0 (thelen2003)

  so the damping grows with the activation as the linear law's stiffness does
  (F_max (a + p_f) / (l_max - l_0)): their ratio, the rate at which an overdamped muscle
  relaxes, is then the same at every activation. Default 0: T is exactly the formulas above.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

LINEAR = 'linear'
THELEN = 'thelen2003'
MODELS = (LINEAR, THELEN)

# Thelen 2003 constants.
THELEN_GAMMA = 0.45
THELEN_KPE = 5.0
THELEN_EPS0 = 0.6

#: Per-muscle parameters a layout may set, with their defaults (SI units).
PARAM_DEFAULTS = {
    'model': LINEAR,
    'max_force': 1.0,          # N (F_max)
    'passive_fraction': 0.1,   # linear: p_f (max passive force = p_f * F_max)
    'rest_length': 0.05,       # linear: l_0, zero-force length (m)
    'max_length': 0.20,        # linear: l_max, length of full force (m)
    'optimal_length': 0.10,    # thelen2003: l_opt (m)
    'damping': 0.0,            # d_m (N s/m), both models
}

#: Opt-in per-muscle parameters (not in PARAM_DEFAULTS: the point-mass layouts refuse them and
#: physics.py does not implement them; skeleton models accept them), with their defaults.
OPTIONAL_PARAMS = {
    'activation_damping': 0.0,  # d_a (s/m): damping d_a F_max (a + p) N s/m (module doc)
}


class ExcitationError(ValueError):
    """An excitation vector that cannot be applied (wrong length or non-finite values)."""


def validate_excitation(values, num_muscles: int) -> np.ndarray:
    """Check an excitation vector and return it as float64, clipped to [0, 1].

    Raises ExcitationError when it does not have ``num_muscles`` values ("length" is in the
    message) or when a value is NaN or infinite. Finite values outside [0, 1] are clipped (the
    documented clamp of ArtiSynth's muscles), not rejected.
    """
    try:
        a = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ExcitationError(f'excitation is not a numeric vector: {err}') from None
    if a.ndim != 1 or a.shape[0] != num_muscles:
        raise ExcitationError(f'excitation has length {a.size} (shape {a.shape}), '
                              f'expected length {num_muscles}, one value per muscle')
    bad = ~np.isfinite(a)
    if bad.any():
        raise ExcitationError(f'excitation has non-finite values at indices '
                              f'{np.flatnonzero(bad).tolist()}: {a[bad].tolist()}')
    return np.clip(a, 0.0, 1.0)


def _frozen(a) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class MuscleParams:
    """Per-muscle parameters, one entry per muscle (arrays of shape (N,), SI units)."""

    models: tuple
    max_force: np.ndarray
    passive_fraction: np.ndarray
    rest_length: np.ndarray
    max_length: np.ndarray
    optimal_length: np.ndarray
    damping: np.ndarray
    #: OPTIONAL_PARAMS['activation_damping'] per muscle (s/m); None = all 0
    activation_damping: np.ndarray | None = None

    @classmethod
    def from_dicts(cls, params: list) -> 'MuscleParams':
        """Build from one mapping per muscle; missing keys take PARAM_DEFAULTS (and
        OPTIONAL_PARAMS)."""
        full = [{**PARAM_DEFAULTS, **p} for p in params]
        for i, p in enumerate(full):
            if p['model'] not in MODELS:
                raise ValueError(f'muscle {i}: unknown model {p["model"]!r}, expected one of {MODELS}')
        da = [float(p.get('activation_damping', 0.0)) for p in full]
        return cls(models=tuple(p['model'] for p in full),
                   **{k: _frozen([float(p[k]) for p in full])
                      for k in PARAM_DEFAULTS if k != 'model'},
                   activation_damping=_frozen(da) if any(da) else None)

    def __len__(self):
        return len(self.models)

    def as_dicts(self) -> list:
        """One mapping per muscle (PARAM_DEFAULTS keys; activation_damping only when set)."""
        out = [{'model': self.models[i],
                **{k: float(getattr(self, k)[i]) for k in PARAM_DEFAULTS if k != 'model'}}
               for i in range(len(self))]
        if self.activation_damping is not None:
            for d, v in zip(out, self.activation_damping):
                d['activation_damping'] = float(v)
        return out


class MuscleSet:
    """Vectorised force evaluation for a set of muscles (the only place the formulas live).

    Muscles are grouped by model; each group is evaluated with whole-array numpy operations.
    """

    def __init__(self, params: MuscleParams):
        self.params = params
        self.n = len(params)
        models = np.array(params.models)
        self.linear_idx = np.flatnonzero(models == LINEAR)
        self.thelen_idx = np.flatnonzero(models == THELEN)
        self.all_linear = len(self.linear_idx) == self.n
        self.damping = np.array(params.damping)
        #: d_a F_max (N s/m per unit of a + p) and p (p_f, linear; 0, thelen2003) of the
        #: activation damping; None when it is off (every point-mass layout)
        self.activation_gain = self.activation_offset = None
        if params.activation_damping is not None and np.any(params.activation_damping):
            self.activation_gain = np.array(params.activation_damping) * params.max_force
            self.activation_offset = np.where(models == LINEAR, params.passive_fraction, 0.0)
        self.has_activation_damping = self.activation_gain is not None
        self.has_damping = bool(np.any(self.damping != 0.0)) or self.has_activation_damping
        li = self.linear_idx
        self._fmax_l = np.array(params.max_force[li])
        self._pf = np.array(params.passive_fraction[li])
        self._l0 = np.array(params.rest_length[li])
        self._lmax = np.array(params.max_length[li])
        self._inv_range = 1.0 / (self._lmax - self._l0)
        self._gain_l = self._fmax_l * self._inv_range     # dT/dl per unit (a + p_f)
        ti = self.thelen_idx
        self._fmax_t = np.array(params.max_force[ti])
        self._lopt = np.array(params.optimal_length[ti])
        self._pe_den = math.exp(THELEN_KPE) - 1.0
        self._pe_rate = THELEN_KPE / THELEN_EPS0

    # --- elastic (length-dependent) part, T = alpha(l) * a + beta(l) ---------------------------
    def static_coefficients(self, lengths: np.ndarray):
        """(alpha, beta) with elastic tension T_i = alpha_i * a_i + beta_i at these lengths.

        ``lengths`` has shape (..., N): any leading batch dimensions are kept."""
        lengths = np.asarray(lengths, dtype=np.float64)
        alpha = np.empty(lengths.shape)
        beta = np.empty(lengths.shape)
        li, ti = self.linear_idx, self.thelen_idx
        if len(li):
            r = np.clip((lengths[..., li] - self._l0) * self._inv_range, 0.0, 1.0)
            alpha[..., li] = self._fmax_l * r
            beta[..., li] = alpha[..., li] * self._pf
        if len(ti):
            x = lengths[..., ti] / self._lopt
            alpha[..., ti] = self._fmax_t * np.exp(-(x - 1.0) ** 2 / THELEN_GAMMA)
            beta[..., ti] = self._fmax_t * self._passive_thelen(x)
        return alpha, beta

    def damping_coefficients(self, a) -> np.ndarray:
        """The damping (N s/m) of each muscle at activations a: d_m, plus
        d_a F_max (a + p) with the activation damping (module doc). T = elastic + this dl/dt."""
        if not self.has_activation_damping:
            return self.damping
        return self.damping + self.activation_gain * (np.asarray(a, dtype=np.float64)
                                                      + self.activation_offset)

    def _passive_thelen(self, x):
        return np.where(x > 1.0, np.expm1(self._pe_rate * np.maximum(x - 1.0, 0.0)) / self._pe_den, 0.0)

    def tension(self, lengths, a, lengthening_rate=None) -> np.ndarray:
        """Muscle tensions T_i (N) for lengths (m), excitations a in [0,1] and dl/dt (m/s)."""
        alpha, beta = self.static_coefficients(lengths)
        t = alpha * np.asarray(a, dtype=np.float64) + beta
        if lengthening_rate is not None and self.has_damping:
            t = t + self.damping_coefficients(a) * np.asarray(lengthening_rate, dtype=np.float64)
        return t

    def tension_and_stiffness(self, lengths, a, lengthening_rate=None):
        """(T, k): tensions and their length derivative dT/dl (N/m) at fixed excitation."""
        lengths = np.asarray(lengths, dtype=np.float64)
        a = np.asarray(a, dtype=np.float64)
        t = np.empty(self.n)
        k = np.empty(self.n)
        li, ti = self.linear_idx, self.thelen_idx
        if len(li):
            ll = lengths[li]
            s = (ll - self._l0) * self._inv_range
            ae = a[li] + self._pf
            t[li] = self._fmax_l * np.clip(s, 0.0, 1.0) * ae
            k[li] = np.where((s > 0.0) & (s < 1.0), self._gain_l * ae, 0.0)
        if len(ti):
            x = lengths[ti] / self._lopt
            fl = np.exp(-(x - 1.0) ** 2 / THELEN_GAMMA)
            pos = x > 1.0
            ex = np.exp(self._pe_rate * np.maximum(x - 1.0, 0.0))
            fpe = np.where(pos, (ex - 1.0) / self._pe_den, 0.0)
            dfl = fl * (-2.0 * (x - 1.0) / THELEN_GAMMA)
            dfpe = np.where(pos, self._pe_rate * ex / self._pe_den, 0.0)
            t[ti] = self._fmax_t * (a[ti] * fl + fpe)
            k[ti] = self._fmax_t * (a[ti] * dfl + dfpe) / self._lopt
        if lengthening_rate is not None and self.has_damping:
            t += self.damping_coefficients(a) * np.asarray(lengthening_rate, dtype=np.float64)
        return t, k

    def potential(self, lengths, a) -> np.ndarray:
        """Elastic energy U_i(l) = integral of T_i dl from 0 (J) at fixed excitation (no damping).

        With constant excitations the point mass is a conservative system with potential
        sum_i U_i(l_i) plus the dissipative point/muscle damping: used by the energy tests.
        """
        lengths = np.asarray(lengths, dtype=np.float64)
        a = np.asarray(a, dtype=np.float64)
        u = np.empty(self.n)
        li, ti = self.linear_idx, self.thelen_idx
        if len(li):
            ll = lengths[li]
            rng = self._lmax - self._l0
            inside = np.clip(ll - self._l0, 0.0, rng)
            beyond = np.maximum(ll - self._lmax, 0.0)
            u[li] = self._fmax_l * (a[li] + self._pf) * (inside ** 2 / (2.0 * rng) + beyond)
        if len(ti):
            from scipy.special import erf
            lopt = self._lopt
            x = lengths[ti] / lopt
            sg = math.sqrt(THELEN_GAMMA)
            act = lopt * sg * math.sqrt(math.pi) / 2.0 * (erf((x - 1.0) / sg) - erf(-1.0 / sg))
            y = np.maximum(x - 1.0, 0.0)
            pas = lopt * ((np.expm1(self._pe_rate * y) / self._pe_rate) - y) / self._pe_den
            u[ti] = self._fmax_t * (a[ti] * act + pas)
        return u

    def stiffness_bound(self, max_length: float, min_length: float) -> float:
        """An upper bound (N/m) of sum_i max(|dT_i/dl|, |T_i|/l) over lengths in
        [min_length, max_length] at full excitation: bounds the norm of the point mass's
        stiffness matrix (each muscle adds stiffness dT/dl along itself and T/l across)."""
        grid = np.linspace(min_length, max_length, 400)
        worst = np.zeros(self.n)
        ones = np.ones(self.n)
        for lj in grid:
            t, k = self.tension_and_stiffness(np.full(self.n, lj), ones)
            worst = np.maximum(worst, np.maximum(np.abs(k), np.abs(t) / lj))
        return float(worst.sum())


class ConstantExcitationKernel:
    """Tension and stiffness at fixed excitations, specialised for the physics substep loop.

    Built once per control step (the excitation is held constant over it, zero-order hold), it
    folds the excitation into per-muscle coefficients so each substep costs a handful of numpy
    operations. Same formulas as MuscleSet.tension_and_stiffness (tested to agree).
    """

    def __init__(self, muscles: MuscleSet, a: np.ndarray):
        self.muscles = muscles
        self.fast = muscles.all_linear
        if self.fast:
            ae = np.asarray(a, dtype=np.float64) + muscles._pf
            self._ct = muscles._fmax_l * ae        # T = ct * r
            self._ck = muscles._gain_l * ae        # k = ck inside (l_0, l_max)
            self._inv = muscles._inv_range
            self._off = muscles._l0 * muscles._inv_range
        self.a = np.array(a, dtype=np.float64)
        #: the muscles' damping (N s/m) at these activations (MuscleSet.damping_coefficients)
        self.damping = muscles.damping_coefficients(self.a)

    def __call__(self, lengths):
        """(T_elastic, dT/dl) at these lengths (damping not included)."""
        if self.fast:
            s = lengths * self._inv
            s -= self._off                         # s = (l - l_0) / (l_max - l_0)
            r = np.minimum(np.maximum(s, 0.0), 1.0)
            k = self._ck * (r == s)                # dT/dl: zero where r is clamped
            r *= self._ct
            return r, k
        return self.muscles.tension_and_stiffness(lengths, self.a)
