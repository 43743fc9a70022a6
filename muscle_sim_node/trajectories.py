"""Reference trajectories for tracking: positions (m, frame world) of the point mass over time.

``Trajectory(t, positions)``: t (K,) s, finite and strictly increasing; positions (K, 3) m.
Resampling to a control period (linear or cubic spline), velocity and acceleration by
second-order finite differences (numpy.gradient).

Generators (each returns samples every ``dt`` s; ``centre`` is where the shape is centred, the
layout's rest point when made through ``parse_spec`` with a domain). Periodic shapes trace
``laps`` laps of ``lap`` s each; with ``ramp`` > 0 the speed along the curve rises from 0 by a
minimum-jerk profile over ``ramp`` s (P starts at rest), the duration is laps * lap + ramp / 2
and the curve still closes (the last point is the first). ``plane`` picks the axes (x, z
default: the plane of the 2D layouts), ``tilt`` (degrees) turns the plane about its first axis.

- ``circle``; ``figure8`` (lemniscate of Gerono, size sin(phi), size sin(phi) cos(phi), or of
  Bernoulli); ``lissajous`` (size sin(a phi + phase), size sin(b phi)); in 3D ``lissajous3d``
  and ``trefoil`` (the trefoil knot);
- test shapes the training generator never makes: ``polygon`` (``square``, ``triangle``) at
  constant speed along the perimeter (velocity jumps at the corners), ``rose`` r = size cos(k th);
- ``minimum_jerk``: rest-to-rest fifth-order segments through waypoints (Flash & Hogan 1985);
- ``random_smooth``: the training distribution, a sum of random sinusoids below a cut-off
  frequency per axis, faded in from rest, scaled so that speed <= vmax, acceleration <= amax
  and every point is inside the motion domain with a margin; redrawn when it cannot be.

``parse_spec('circle:radius=0.02,lap=0.5', domain=...)`` builds one from a CLI string;
``load_csv`` / ``save_csv`` read and write ``t,x,y,z`` files. Bad input raises
TrajectoryError (a ValueError) naming the source and, for files, the row (the header is row 1).
"""
from __future__ import annotations

import csv
import inspect
import math
from dataclasses import dataclass
from functools import partial

import numpy as np

AXES = {'x': 0, 'y': 1, 'z': 2}


class TrajectoryError(ValueError):
    """A trajectory that cannot be used; the message names the source (file, spec) and row."""

    def __init__(self, source: str, problem: str, row: int | None = None):
        self.source, self.row, self.problem = source, row, problem
        where = f'{source}: row {row}: ' if row is not None else f'{source}: '
        super().__init__(where + problem)


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Positions (K, 3) m at times t (K,) s; arrays read-only."""

    t: np.ndarray
    positions: np.ndarray
    name: str = ''

    def __post_init__(self):
        t = np.array(self.t, dtype=np.float64).reshape(-1)
        x = np.array(self.positions, dtype=np.float64)
        src = self.name or 'trajectory'
        if x.ndim != 2 or x.shape != (len(t), 3):
            raise TrajectoryError(src, f'positions must have shape ({len(t)}, 3), got {x.shape}')
        if len(t) < 2:
            raise TrajectoryError(src, f'needs at least 2 samples, got {len(t)}')
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(x))):
            raise TrajectoryError(src, 'times and positions must be finite')
        if np.any(np.diff(t) <= 0):
            raise TrajectoryError(src, 'times must increase strictly')
        t.setflags(write=False)
        x.setflags(write=False)
        object.__setattr__(self, 't', t)
        object.__setattr__(self, 'positions', x)

    def __len__(self):
        return len(self.t)

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    def at(self, times, method: str = 'cubic') -> np.ndarray:
        """Positions (M, 3) at these times (clamped to [t0, t_end]); method linear or cubic."""
        times = np.clip(np.asarray(times, dtype=np.float64), self.t[0], self.t[-1])
        if method == 'linear':
            return np.stack([np.interp(times, self.t, self.positions[:, j]) for j in range(3)], 1)
        if method == 'cubic':
            from scipy.interpolate import CubicSpline
            return CubicSpline(self.t, self.positions, axis=0)(times)
        raise ValueError(f'unknown interpolation {method!r} (linear, cubic)')

    def resample(self, period: float, method: str = 'cubic') -> 'Trajectory':
        """Samples every `period` s from t0 up to the end (the last sample at or before t_end);
        `self` when the samples are already on that grid."""
        if not period > 0:
            raise ValueError(f'period must be > 0, got {period}')
        k = int(math.floor(self.duration / period + 1e-9))
        times = self.t[0] + period * np.arange(k + 1)
        if len(times) == len(self.t) and np.allclose(times, self.t, rtol=0, atol=1e-9 * period):
            return self
        if k < 1:
            raise TrajectoryError(self.name or 'trajectory', f'shorter than one period {period} s')
        return Trajectory(times, self.at(times, method), self.name)

    def velocity(self) -> np.ndarray:
        """(K, 3) m/s, second-order finite differences."""
        return np.gradient(self.positions, self.t, axis=0, edge_order=2)

    def acceleration(self) -> np.ndarray:
        """(K, 3) m/s^2, finite differences of the velocity."""
        return np.gradient(self.velocity(), self.t, axis=0, edge_order=2)

    def speed(self) -> np.ndarray:
        return np.linalg.norm(self.velocity(), axis=1)


# --- shapes ---------------------------------------------------------------------------------
def _plane(plane: str, tilt: float = 0.0):
    """Unit vectors (e1, e2) of a plane 'xz' / 'xy' / 'yz' (any order), e2 turned by `tilt`
    degrees about e1 towards the third axis."""
    if len(plane) != 2 or plane[0] == plane[1] or set(plane) - set(AXES):
        raise ValueError(f'plane must be two of x, y, z (e.g. xz), got {plane!r}')
    e1, e2 = np.eye(3)[AXES[plane[0]]], np.eye(3)[AXES[plane[1]]]
    n = np.cross(e1, e2)
    th = math.radians(tilt)
    return e1, math.cos(th) * e2 + math.sin(th) * n


def _ramped_phase(t, ramp: float):
    """s(t) = integral of a minimum-jerk step from 0 to 1 over [0, ramp]: t - ramp/2 after."""
    if ramp <= 0:
        return t
    x = np.clip(t / ramp, 0.0, 1.0)
    return np.where(t < ramp, ramp * x ** 4 * (2.5 - 3.0 * x + x * x), t - 0.5 * ramp)


def periodic(curve, lap: float, laps: float = 1.0, ramp: float = 0.2, dt: float = 0.001,
             centre=(0.0, 0.0, 0.0), name: str = 'curve') -> Trajectory:
    """Sample curve(phi) -> (M, 3) offsets for phi = 2 pi s(t) / lap, t over laps * lap +
    ramp / 2 (s: the ramped phase), around `centre`."""
    if not (lap > 0 and laps > 0 and ramp >= 0 and dt > 0):
        raise ValueError(f'{name}: lap, laps, dt must be > 0 and ramp >= 0')
    end = laps * lap + 0.5 * ramp
    t = np.linspace(0.0, end, max(2, int(round(end / dt)) + 1))
    phi = 2 * np.pi * _ramped_phase(t, ramp) / lap
    phi[-1] = 2 * np.pi * laps
    return Trajectory(t, np.asarray(centre, float) + curve(phi), name)


def planar(uv, lap, plane='xz', tilt=0.0, **kw) -> Trajectory:
    """periodic() of the plane curve uv(phi) -> (u, v): centre + u e1 + v e2."""
    e1, e2 = _plane(plane, tilt)

    def curve(p):
        u, v = uv(p)
        return np.outer(u, e1) + np.outer(v, e2)
    return periodic(curve, lap, **kw)


def circle(radius=0.02, lap=1.0, plane='xz', tilt=0.0, **kw) -> Trajectory:
    """Circle of `radius` m starting at centre + radius e1, counter-clockwise in (e1, e2)."""
    kw.setdefault('name', f'circle r={radius} lap={lap}')
    return planar(lambda p: (radius * np.cos(p), radius * np.sin(p)), lap, plane, tilt, **kw)


def figure8(size=0.02, lap=1.0, kind='gerono', plane='xz', tilt=0.0, **kw) -> Trajectory:
    """Figure-eight of half-width `size` m through the centre (where it starts): Gerono's
    (sin p, sin p cos p) or Bernoulli's (sin p, sin p cos p) / (1 + cos^2 p), times size."""
    if kind not in ('gerono', 'bernoulli'):
        raise ValueError(f'figure8 kind must be gerono or bernoulli, got {kind!r}')
    kw.setdefault('name', f'figure8 {kind} size={size} lap={lap}')

    def uv(p):
        g = size / (1 + np.cos(p) ** 2) if kind == 'bernoulli' else size
        return g * np.sin(p), g * np.sin(p) * np.cos(p)
    return planar(uv, lap, plane, tilt, **kw)


def lissajous(size=0.02, lap=2.0, a=3, b=2, phase=90.0, size2=None, plane='xz', tilt=0.0,
              **kw) -> Trajectory:
    """(size sin(a phi + phase), size2 sin(b phi)) in the plane; a, b integers (it closes)."""
    a, b, ph = _integer('a', a), _integer('b', b), math.radians(phase)
    s2 = size if size2 is None else size2
    kw.setdefault('name', f'lissajous {a}:{b} size={size}')
    return planar(lambda p: (size * np.sin(a * p + ph), s2 * np.sin(b * p)), lap, plane, tilt,
                  **kw)


def rose(size=0.02, lap=2.0, k=3, plane='xz', tilt=0.0, **kw) -> Trajectory:
    """Rose r = size cos(k th) (k petals for odd k, 2k for even k), traced once per lap."""
    k = _integer('k', k)
    scale = 0.5 if k % 2 else 1.0            # odd k closes after th = pi
    kw.setdefault('name', f'rose k={k} size={size}')
    return planar(lambda p: (size * np.cos(k * scale * p) * np.cos(scale * p),
                             size * np.cos(k * scale * p) * np.sin(scale * p)),
                  lap, plane, tilt, **kw)


def polygon(size=0.02, lap=1.0, sides=4, rotation=None, plane='xz', tilt=0.0, **kw):
    """Regular polygon of circumradius `size` m traced at constant speed (after the ramp);
    default rotation puts a side parallel to e1 (a square is axis-aligned)."""
    sides = _integer('sides', sides)
    if sides < 3:
        raise ValueError(f'a polygon needs sides >= 3, got {sides}')
    rot = math.radians(rotation) if rotation is not None else -math.pi / 2 + math.pi / sides
    ang = rot + 2 * np.pi * np.arange(sides + 1) / sides
    cu, cv = size * np.cos(ang), size * np.sin(ang)
    kw.setdefault('name', f'polygon n={sides} size={size}')

    def uv(p):
        f = (p / (2 * np.pi)) % 1.0 * sides
        i = np.minimum(f.astype(int), sides - 1)
        w = f - i
        return (1 - w) * cu[i] + w * cu[i + 1], (1 - w) * cv[i] + w * cv[i + 1]
    return planar(uv, lap, plane, tilt, **kw)


def lissajous3d(size=0.03, lap=3.0, a=1, b=2, c=3, phase=90.0, **kw) -> Trajectory:
    """(size sin(a phi + phase), size sin(b phi + phase / 2), size sin(c phi)): a closed 3D
    curve (integers a, b, c)."""
    a, b, c, ph = _integer('a', a), _integer('b', b), _integer('c', c), math.radians(phase)
    kw.setdefault('name', f'lissajous3d {a}:{b}:{c} size={size}')
    return periodic(lambda p: size * np.stack([np.sin(a * p + ph), np.sin(b * p + ph / 2),
                                               np.sin(c * p)], 1), lap, **kw)


def trefoil(size=0.03, lap=3.0, **kw) -> Trajectory:
    """Trefoil knot (sin p + 2 sin 2p, cos p - 2 cos 2p, -sin 3p) * size / 3."""
    kw.setdefault('name', f'trefoil size={size}')
    return periodic(lambda p: size / 3 * np.stack([np.sin(p) + 2 * np.sin(2 * p),
                                                   np.cos(p) - 2 * np.cos(2 * p),
                                                   -np.sin(3 * p)], 1), lap, **kw)


def minimum_jerk(waypoints, segment=0.5, dwell=0.0, dt=0.001, centre=(0.0, 0.0, 0.0),
                 name='minjerk') -> Trajectory:
    """Rest-to-rest minimum-jerk moves x0 + (x1 - x0)(10 s^3 - 15 s^4 + 6 s^5) between
    consecutive waypoints (offsets from `centre`, (M, 3) m), `segment` s each (a number or one
    per move), holding `dwell` s at each inner waypoint."""
    pts = np.asarray(waypoints, dtype=np.float64).reshape(-1, 3) + np.asarray(centre, float)
    durs = np.broadcast_to(np.asarray(segment, dtype=np.float64), (len(pts) - 1,))
    if len(pts) < 2 or np.any(durs <= 0) or dwell < 0:
        raise ValueError('minimum_jerk needs >= 2 waypoints, segments > 0 and dwell >= 0')
    pieces, t0 = [], 0.0                     # (start time, from, to, duration)
    for i, d in enumerate(durs):
        pieces.append((t0, pts[i], pts[i + 1], d))
        t0 += d
        if dwell > 0 and i < len(durs) - 1:
            pieces.append((t0, pts[i + 1], pts[i + 1], dwell))
            t0 += dwell
    t = np.linspace(0.0, t0, max(2, int(round(t0 / dt)) + 1))
    x = np.empty((len(t), 3))
    for start, a, b, d in pieces:
        m = (t >= start - 1e-12) & (t <= start + d + 1e-12)
        s = np.clip((t[m] - start) / d, 0.0, 1.0)
        x[m] = a + np.outer(s ** 3 * (10 - 15 * s + 6 * s * s), b - a)
    return Trajectory(t, x, name)


def _integer(key, v) -> int:
    if float(v) != int(float(v)):
        raise ValueError(f'{key} must be an integer, got {v}')
    return int(float(v))


# --- the training distribution ----------------------------------------------------------------
def inside(domain, points, margin: float = 0.0) -> np.ndarray:
    """Per point: inside the motion domain and still inside when pushed `margin` m outwards
    along the ray from the rest point (the domain is star-shaped about it)."""
    pts = np.atleast_2d(np.asarray(points, dtype=np.float64))
    ok = np.asarray(domain.contains(pts))
    if margin > 0:
        d = pts - domain.rest
        n = np.linalg.norm(d, axis=1, keepdims=True)
        ok &= np.asarray(domain.contains(pts + margin * d / np.maximum(n, 1e-12)))
    return ok


def random_smooth(domain, rng: np.random.Generator, duration=4.0, vmax=0.4, amax=8.0,
                  cutoff=4.0, components=3, margin=0.002, ramp=0.3, size=(0.005, 0.03),
                  dt=0.01, tries=100, name='random') -> Trajectory:
    """A random band-limited curve in the motion domain (module doc): per axis the sum of
    `components` sinusoids with frequencies uniform in [0.25 Hz, cutoff], amplitudes ~ 1/f,
    random phases; p(t) = c + lam w(t) (s(t) - s(0)) with w a minimum-jerk fade-in over `ramp`
    s (P starts at rest at c), c drawn uniformly in the domain and pulled halfway to the rest
    point, lam for a peak speed drawn uniformly in [0.1, 1] vmax (m/s), reduced to meet amax
    (m/s^2), a peak excursion <= size[1] (m) and the domain with `margin` (m) (checked on a grid
    of ~1/(40 cutoff) s); redrawn when the excursion would fall below size[0]."""
    dims = [0, 2] if domain.dimension == 2 else [0, 1, 2]
    h = min(dt, 1.0 / (40.0 * cutoff))
    tc = np.linspace(0.0, duration, int(math.ceil(duration / h)) + 1)
    ts = np.linspace(0.0, duration, int(round(duration / dt)) + 1)
    for _ in range(tries):
        f = rng.uniform(0.25, cutoff, (components, len(dims)))
        amp = rng.uniform(0.2, 1.0, f.shape) / f
        ph = rng.uniform(0, 2 * np.pi, f.shape)

        def shape(t):
            w_ = 2 * np.pi * f
            arg = w_ * t[:, None, None] + ph
            s = (amp * np.sin(arg)).sum(1) - (amp * np.sin(ph)).sum(0)
            ds = (amp * w_ * np.cos(arg)).sum(1)
            dds = -(amp * w_ ** 2 * np.sin(arg)).sum(1)
            x = np.clip(t / ramp, 0, 1)[:, None] if ramp > 0 else np.ones((len(t), 1))
            w = x ** 3 * (10 - 15 * x + 6 * x * x)
            dw = 30 * x ** 2 * (1 - x) ** 2 / ramp if ramp > 0 else 0 * x
            ddw = 60 * x * (1 - x) * (1 - 2 * x) / ramp ** 2 if ramp > 0 else 0 * x
            return w * s, dw * s + w * ds, ddw * s + 2 * dw * ds + w * dds

        p, v, a = shape(tc)
        peak = np.linalg.norm(p, axis=1).max()
        lam = min(rng.uniform(0.1, 1.0) * vmax / np.linalg.norm(v, axis=1).max(),
                  amax / np.linalg.norm(a, axis=1).max(), size[1] / peak)
        centre = domain.rest + 0.5 * (domain.sample(rng) - domain.rest)
        while lam * peak >= size[0]:
            pts = np.tile(centre, (len(tc), 1))
            pts[:, dims] += lam * p
            if inside(domain, pts, margin).all():
                out = np.tile(centre, (len(ts), 1))
                out[:, dims] += lam * shape(ts)[0]
                return Trajectory(ts, out, name)
            lam *= 0.8
    raise TrajectoryError(name, f'no random curve met the limits in {tries} draws')


# --- checks, CLI specs, CSV files -----------------------------------------------------------
def check_domain(traj: Trajectory, domain, tolerance: float = 0.002, source: str | None = None,
                 rows=None):
    """Raise TrajectoryError for the first sample off the plane y = 0 in a 2D layout or more
    than `tolerance` m outside the motion domain (measured along the ray from the rest point,
    an upper bound of the distance); `rows` numbers the samples in messages (default: their
    index from 0)."""
    src = source or traj.name or 'trajectory'
    rows = list(range(len(traj))) if rows is None else list(rows)
    x = traj.positions
    if domain.dimension == 2:
        off = np.flatnonzero(np.abs(x[:, 1]) > 1e-9)
        if len(off):
            raise TrajectoryError(src, f'y = {x[off[0], 1]} m, but the layout is 2D: points '
                                  f'must lie in the plane y = 0', rows[off[0]])
    out = np.flatnonzero(~np.asarray(domain.contains(x))) if np.isfinite(tolerance) else []
    if len(out):
        d = x[out] - domain.rest
        r = np.linalg.norm(d, axis=1)
        excess = r - domain._radii(d / np.maximum(r, 1e-12)[:, None])
        far = np.flatnonzero(excess > tolerance)
        if len(far):
            i = out[far[0]]
            raise TrajectoryError(src, f'point ({", ".join(f"{v:.4g}" for v in x[i])}) m is '
                                  f'{excess[far[0]] * 1e3:.2f} mm outside the motion domain '
                                  f'(tolerance {tolerance * 1e3:g} mm)', rows[i])


SHAPES = {'circle': circle, 'figure8': figure8, 'lissajous': lissajous,
          'lissajous3d': lissajous3d, 'trefoil': trefoil, 'rose': rose, 'polygon': polygon,
          'square': partial(polygon, sides=4), 'triangle': partial(polygon, sides=3)}
_KEYS = {k: {n for n, q in inspect.signature(f).parameters.items() if q.kind != q.VAR_KEYWORD}
         - set(getattr(f, 'keywords', {})) | {'laps', 'ramp', 'dt', 'cx', 'cy', 'cz'}
         for k, f in SHAPES.items()}
_KEYS.update(random={'seed', 'duration', 'vmax', 'amax', 'cutoff', 'components', 'margin',
                     'ramp', 'size_min', 'size_max', 'dt'},
             minjerk={'waypoints', 'segment', 'dwell', 'dt', 'seed', 'count', 'cx', 'cy', 'cz'},
             csv={'path'})
_TEXT = {'plane', 'kind', 'path', 'waypoints'}


def parse_spec(spec: str, domain=None, centre=None, period: float | None = None,
               tolerance: float = 0.002) -> Trajectory:
    """A trajectory from 'kind:key=value,...' (SI units, angles in degrees), e.g.
    'circle:radius=0.02,lap=0.5,laps=3', 'figure8:size=0.02,lap=0.5,kind=bernoulli',
    'lissajous:size=0.02,a=3,b=2,lap=2', 'trefoil:size=0.03,lap=3', 'square:size=0.02,lap=1',
    'rose:k=3,size=0.02', 'minjerk:waypoints=0;0;0/0.02;0;0/0;0;0.02,segment=0.5',
    'minjerk:seed=1,count=5', 'random:seed=3,duration=4', 'csv:path=run.csv' (or a path
    ending in .csv). Shapes are centred on `centre` (default: the domain's rest point, else
    the origin; cx, cy, cz override it); minjerk waypoints are offsets from it. With a domain
    the result is checked (check_domain); with a period it is resampled (cubic)."""
    text = str(spec).strip()
    if text.lower().endswith('.csv') and not text.startswith('csv:'):
        text = f'csv:path={text}'
    kind, _, rest = text.partition(':')
    kind = kind.strip().lower()
    if kind not in _KEYS:
        raise TrajectoryError(text, f'unknown trajectory kind {kind!r} (one of {sorted(_KEYS)})')
    args = {}
    for item in filter(None, (i.strip() for i in (rest.split(',') if kind != 'csv' else [rest]))):
        key, eq, value = (s.strip() for s in item.partition('='))
        if not eq or key not in _KEYS[kind]:
            what = f'unknown key {key!r}' if eq else f'expected key=value, got {item!r}'
            raise TrajectoryError(text, f'{what} (keys for {kind}: {sorted(_KEYS[kind])})')
        if key in _TEXT:
            args[key] = value
            continue
        try:
            args[key] = float(value)
        except ValueError:
            raise TrajectoryError(text, f'{key}: not a number: {value!r}') from None
        if not math.isfinite(args[key]):
            raise TrajectoryError(text, f'{key}: must be finite, got {value!r}')
    c = np.array(centre if centre is not None else
                 (domain.rest if domain is not None else np.zeros(3)), dtype=np.float64)
    for j, k in enumerate(('cx', 'cy', 'cz')):
        if k in args:
            c[j] = args.pop(k)
    try:
        if kind == 'csv':
            if 'path' not in args:
                raise ValueError('csv needs path=<file>')
            return load_csv(args['path'], period, domain, tolerance)
        if kind == 'random':
            if domain is None:
                raise ValueError('random curves need the layout\'s motion domain')
            rng = np.random.default_rng(int(args.pop('seed', 0)))
            size = (args.pop('size_min', 0.005), args.pop('size_max', 0.03))
            if 'components' in args:
                args['components'] = int(args['components'])
            traj = random_smooth(domain, rng, size=size, name=text, **args)
        elif kind == 'minjerk':
            if 'waypoints' in args:
                pts = [[float(v) for v in p.split(';')] for p in args.pop('waypoints').split('/')]
                if any(len(p) != 3 for p in pts):
                    raise ValueError('waypoints are x;y;z triples separated by /')
                args.pop('seed', None), args.pop('count', None)
            else:
                if domain is None:
                    raise ValueError('random waypoints need the motion domain (or give waypoints)')
                rng = np.random.default_rng(int(args.pop('seed', 0)))
                n = int(args.pop('count', 4))
                pts = 0.5 * (domain.sample(rng, max(n, 1)) - domain.rest) + domain.rest - c
                pts = np.vstack([np.zeros(3), pts])
            traj = minimum_jerk(pts, centre=c, name=text, **args)
        else:
            traj = SHAPES[kind](centre=c, name=text, **args)
    except (ValueError, TypeError) as err:
        if isinstance(err, TrajectoryError):
            raise
        raise TrajectoryError(text, str(err)) from None
    if domain is not None:
        check_domain(traj, domain, tolerance, text)
    return traj.resample(period) if period else traj


def load_csv(path, period: float | None = None, domain=None, tolerance: float = 0.002,
             method: str = 'cubic') -> Trajectory:
    """Read a 't,x,y,z' file (header row, then one sample per row: s, m). With a domain, points
    are checked (check_domain); with a period the samples are resampled to it if they are not
    on that grid already. Errors name the file and the row."""
    src = str(path)
    try:
        with open(path, encoding='utf-8', newline='') as fh:
            rows = list(csv.reader(fh))
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise TrajectoryError(src, f'cannot read: {err}') from None
    head = [c.strip().lower() for c in rows[0]] if rows else []
    if head != ['t', 'x', 'y', 'z']:
        got = ','.join(rows[0]) if rows else 'an empty file'
        raise TrajectoryError(src, f"expected the header row 't,x,y,z' (s, m), got {got!r}", 1)
    data, lines = [], []
    for i, row in enumerate(rows[1:], start=2):
        if not any(c.strip() for c in row):
            continue
        if len(row) != 4:
            raise TrajectoryError(src, f'expected 4 values t,x,y,z, got {len(row)}', i)
        vals = []
        for name, cell in zip('txyz', row):
            try:
                v = float(cell)
            except ValueError:
                raise TrajectoryError(src, f'column {name!r}: not a number: {cell.strip()!r}',
                                      i) from None
            if not math.isfinite(v):
                raise TrajectoryError(src, f'column {name!r}: non-finite value {cell.strip()}', i)
            vals.append(v)
        if data and vals[0] <= data[-1][0]:
            raise TrajectoryError(src, f't = {vals[0]!r} s is not after the previous row\'s '
                                  f't = {data[-1][0]!r} s (times must increase strictly)', i)
        data.append(vals)
        lines.append(i)
    if len(data) < 2:
        raise TrajectoryError(src, f'needs at least 2 data rows, got {len(data)}')
    arr = np.array(data)
    traj = Trajectory(arr[:, 0], arr[:, 1:], name=src)
    if domain is not None:
        check_domain(traj, domain, tolerance, src, lines)
    return traj.resample(period, method) if period else traj


def save_csv(traj: Trajectory, path):
    """Write 't,x,y,z' (exact float round trip)."""
    with open(path, 'w', encoding='utf-8', newline='') as fh:
        fh.write('t,x,y,z\n')
        for ti, (x, y, z) in zip(traj.t.tolist(), traj.positions.tolist()):
            fh.write(f'{ti!r},{x!r},{y!r},{z!r}\n')
