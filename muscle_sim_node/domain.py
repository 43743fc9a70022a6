"""The motion domain of a layout: the set of static equilibria of P for excitations in [0,1]^N.

Exact membership. At a point x every muscle's elastic tension is affine in its excitation,
T_i = alpha_i(x) a_i + beta_i(x) (both models), so x is an equilibrium for some a in [0,1]^N iff

    sum_i alpha_i a_i u_i = -sum_i beta_i u_i,

i.e. iff the passive force's opposite lies in the zonotope Z(x) = {sum_i a_i g_i : a in [0,1]^N}
spanned by the generators g_i = alpha_i u_i (in the x-z plane for 2D layouts). A zonotope is the
intersection of the slabs orthogonal to its facet normals -- perp(g_i) in 2D, g_i x g_j in 3D --
so membership is a closed-form, vectorised test (no LP): ``margin(x) <= 0``.

Sampling. Targets are drawn uniformly over the domain by rejection: uniform points in the
axis-aligned bounding box (widened by 1 mm), kept if ``contains``. This is exactly uniform over
the true domain (unlike the original's radius-uniform polar sampling).

Bounds, size and the closest reachable point come from a ray cast from the rest position (the
zero-excitation equilibrium, always inside) along many directions, bisecting ``margin`` on each
ray. That assumes the domain is star-shaped about the rest position, which the tests check for
the shipped layouts. Everything is computed in well under a second at start-up (no file cache
needed) and memoised per layout digest in-process.

Stability. The set above contains every equilibrium; for the linear model all of them are
stable (the elastic energy is convex in x). Thelen muscles beyond l_opt have negative stiffness,
so some of their equilibria may be unstable; the domain is not pruned for that.
"""
from __future__ import annotations

import math

import numpy as np

from .layout import BEYOND_SCALE, Layout
from .muscles import MuscleSet
from .physics import rest_position

_CACHE: dict = {}


def _fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(1.0 - z * z)
    phi = math.pi * (3.0 - math.sqrt(5.0)) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


class MotionDomain:
    """The reachable set of P's static equilibria for one layout (points are (3,) in m)."""

    def __init__(self, layout: Layout, muscles: MuscleSet | None = None, rays: int | None = None):
        self.layout = layout
        self.dimension = layout.dimension
        self.muscles = muscles or MuscleSet(layout.muscles)
        self.anchors = np.array(layout.anchors)
        self.rest = rest_position(layout, self.muscles)
        self._axes = [0, 2] if self.dimension == 2 else [0, 1, 2]
        self._a_red = self.anchors[:, self._axes]
        n = layout.num_muscles
        if self.dimension == 3:
            iu, ju = np.triu_indices(n, 1)
            self._pairs = (iu, ju)
        key = (layout.digest, rays)
        cached = _CACHE.get(key)
        if cached is None:
            cached = self._ray_cast(rays)
            _CACHE[key] = cached
        self.directions, self.radii = cached
        self.domain_min, self.domain_max = self._refined_bounds()
        if self.dimension == 2:
            self.domain_min[1] = self.domain_max[1] = 0.0
        self._box_lo = self.domain_min - 1e-3
        self._box_hi = self.domain_max + 1e-3
        if self.dimension == 2:
            self._box_lo[1] = self._box_hi[1] = 0.0

    # --- membership ------------------------------------------------------------------------
    def margin(self, points) -> np.ndarray:
        """Signed slab violation (N / unit normal) at each point: <= 0 inside the domain.

        points: (3,) or (K, 3). In 2D only x and z are used (y is taken as 0)."""
        pts = np.atleast_2d(np.asarray(points, dtype=np.float64))
        xr = pts[:, self._axes]
        d = self._a_red[None, :, :] - xr[:, None, :]            # (K, N, D)
        lengths = np.linalg.norm(d, axis=2)
        lengths = np.maximum(lengths, 1e-12)
        u = d / lengths[..., None]
        alpha, beta = self.muscles.static_coefficients(lengths)  # (K, N)
        gen = alpha[..., None] * u                              # (K, N, D)
        rhs = -np.einsum('kn,knd->kd', beta, u)                  # needed sum a_i g_i
        centre = 0.5 * gen.sum(axis=1)
        off = rhs - centre                                       # (K, D)
        if self.dimension == 2:
            normals = np.stack([-gen[..., 1], gen[..., 0]], axis=2)        # (K, N, 2)
        else:
            iu, ju = self._pairs
            normals = np.cross(gen[:, iu, :], gen[:, ju, :])               # (K, P, 3)
        norm = np.linalg.norm(normals, axis=2)
        ok = norm > 1e-12 * max(1.0, float(np.abs(gen).max(initial=0.0)) ** 2)
        safe = np.where(ok, norm, 1.0)
        nh = normals / safe[..., None]
        support = 0.5 * np.abs(np.einsum('kpd,knd->kpn', nh, gen)).sum(axis=2)   # (K, P)
        viol = np.abs(np.einsum('kpd,kd->kp', nh, off)) - support
        viol = np.where(ok, viol, -np.inf)
        out = viol.max(axis=1)
        # No usable normal (all generators ~0 or parallel): only the trivial case is feasible.
        none = ~ok.any(axis=1)
        if none.any():
            out[none] = np.linalg.norm(off[none], axis=1) - 0.5 * np.abs(gen[none]).sum(axis=(1, 2))
        return out

    def contains(self, points, tol: float = 1e-9):
        """True where the point is a static equilibrium for some excitation in [0,1]^N. In 2D a
        point off the plane y = 0 is never contained."""
        pts = np.asarray(points, dtype=np.float64)
        inside = self.margin(pts) <= tol
        if self.dimension == 2:
            inside &= np.abs(np.atleast_2d(pts)[:, 1]) <= 1e-12
        return bool(inside[0]) if pts.ndim == 1 else inside

    # --- ray cast ---------------------------------------------------------------------------
    def _ray_cast(self, rays):
        if self.dimension == 2:
            rays = rays or 1440
            ang = 2 * math.pi * np.arange(rays) / rays
            dirs = np.stack([np.sin(ang), np.zeros(rays), np.cos(ang)], axis=1)
        else:
            dirs = _fibonacci_sphere(rays or 3000)
        return dirs, self._radii(dirs)

    def _radii(self, dirs, iterations: int = 34) -> np.ndarray:
        """Distance from the rest position to the boundary along unit directions (bisection)."""
        hi = np.full(len(dirs), 1.01 * np.linalg.norm(self.anchors - self.rest, axis=1).max())
        lo = np.zeros(len(dirs))
        for _ in range(iterations):
            mid = 0.5 * (lo + hi)
            inside = self.margin(self.rest + mid[:, None] * dirs) <= 0.0
            lo = np.where(inside, mid, lo)
            hi = np.where(inside, hi, mid)
        return lo

    def _refined_bounds(self):
        """Axis-aligned extremes of the boundary: the best ray per axis and sign, refined by a
        few rounds of local ray casts around it (vectorised; about 0.01 mm or better)."""
        pts = self.boundary_points()
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        spacing = 2 * math.pi / len(self.radii) if self.dimension == 2 else \
            math.sqrt(4 * math.pi / len(self.radii))
        offsets = np.linspace(-2, 2, 5)
        for axis in self._axes:
            for sign in (-1.0, 1.0):
                best = self.directions[int(np.argmax(sign * pts[:, axis]))]
                step = spacing
                for _ in range(5):
                    t1 = np.cross(best, [0.0, 1.0, 0.0] if self.dimension == 2 or abs(best[1]) < 0.9
                                  else [1.0, 0.0, 0.0])
                    t1 /= np.linalg.norm(t1)
                    if self.dimension == 2:
                        cand = best + step * offsets[:, None] * t1
                    else:
                        t2 = np.cross(best, t1)
                        a, b = np.meshgrid(offsets, offsets)
                        cand = best + step * (a.ravel()[:, None] * t1 + b.ravel()[:, None] * t2)
                    cand /= np.linalg.norm(cand, axis=1, keepdims=True)
                    values = self.rest[axis] + self._radii(cand) * cand[:, axis]
                    k = int(np.argmax(sign * values))
                    best = cand[k]
                    if sign > 0:
                        hi[axis] = max(hi[axis], values[k])
                    else:
                        lo[axis] = min(lo[axis], values[k])
                    step /= 2.5
        return lo, hi

    def boundary_points(self) -> np.ndarray:
        return self.rest + self.radii[:, None] * self.directions

    @property
    def bounds(self):
        """(domain_min, domain_max): the domain's axis-aligned bounding box (m)."""
        return self.domain_min.copy(), self.domain_max.copy()

    @property
    def measure(self) -> float:
        """Area (m^2, 2D) or volume (m^3, 3D) of the domain (star-shaped integration)."""
        if self.dimension == 2:
            return float(0.5 * np.mean(self.radii ** 2) * 2 * math.pi)
        return float(np.mean(self.radii ** 3) / 3.0 * 4 * math.pi)

    @property
    def success_share(self) -> float:
        """Share of the domain covered by a success region (disc in 2D, ball in 3D of radius
        d_thres) around a target well inside the domain."""
        d = self.layout.success_threshold
        region = math.pi * d * d if self.dimension == 2 else 4.0 / 3.0 * math.pi * d ** 3
        return region / self.measure

    # --- sampling and projection ------------------------------------------------------------
    def sample(self, rng: np.random.Generator, count: int | None = None) -> np.ndarray:
        """Targets uniform over the domain: (3,) if count is None, else (count, 3)."""
        want = 1 if count is None else int(count)
        got = []
        total = 0
        while total < want:
            batch = max(16, 2 * (want - total))
            cand = rng.uniform(self._box_lo, self._box_hi, size=(batch, 3))
            if self.dimension == 2:
                cand[:, 1] = 0.0
            keep = cand[self.margin(cand) <= 0.0]
            got.append(keep)
            total += len(keep)
        pts = np.concatenate(got)[:want]
        return pts[0] if count is None else pts

    def sample_beyond(self, rng: np.random.Generator, box=None, scale=BEYOND_SCALE):
        """A target outside the domain (the paper's unseen scenario): a direction d (in the
        x-z plane in 2D), the domain's edge along the ray rest + r d (the domain is star-shaped
        about the rest position), the target at U(scale) x the edge's r, and no farther than
        ``box`` (low, high), the observation box, beyond which an observation would be
        clipped. A direction in which the box leaves no room beyond 1.02 x the edge is drawn
        again. Returns (target, capped: the box brought the outer scale nearer, redrawn:
        directions drawn again); ValueError if the box leaves no room at all."""
        redrawn = 0
        rel = None if box is None else (np.asarray(box[0]) - self.rest, np.asarray(box[1]) - self.rest)
        while True:
            if self.dimension == 2:
                ang = rng.uniform(0, 2 * math.pi)
                direction = np.array([math.sin(ang), 0.0, math.cos(ang)])
            else:
                v = rng.normal(size=3)
                direction = v / np.linalg.norm(v)
            r_edge = float(self._radii(direction[None])[0])
            room = 0.999 * box_reach(direction, rel) / max(r_edge, 1e-12)
            if room >= 1.02:
                break
            redrawn += 1
            if redrawn > 200:
                raise ValueError('the observation box leaves no room outside the domain')
        lo, hi = min(scale[0], room), min(scale[1], room)
        return self.rest + direction * r_edge * rng.uniform(lo, hi), bool(hi < scale[1]), redrawn

    def closest_reachable(self, point) -> np.ndarray:
        """The point of the domain nearest to `point` (itself if it is inside). In 2D the point
        is first projected onto the plane y = 0."""
        x = np.array(point, dtype=np.float64)
        if self.dimension == 2:
            x[1] = 0.0
        if self.contains(x):
            return x
        from scipy.optimize import minimize, minimize_scalar
        pts = self.boundary_points()
        best = int(np.argmin(np.linalg.norm(pts - x, axis=1)))
        if self.dimension == 2:
            step = 2 * math.pi / len(self.radii)
            theta0 = math.atan2(self.directions[best, 0], self.directions[best, 2])

            def point_at(theta):
                dvec = np.array([[math.sin(theta), 0.0, math.cos(theta)]])
                return self.rest + self._radii(dvec)[0] * dvec[0]

            res = minimize_scalar(lambda th: np.linalg.norm(point_at(th) - x),
                                  bounds=(theta0 - 2 * step, theta0 + 2 * step), method='bounded',
                                  options={'xatol': 1e-7})
            cand = point_at(res.x)
        else:
            d0 = self.directions[best]
            # local tangent basis around d0
            t1 = np.cross(d0, [1.0, 0.0, 0.0] if abs(d0[0]) < 0.9 else [0.0, 1.0, 0.0])
            t1 /= np.linalg.norm(t1)
            t2 = np.cross(d0, t1)

            def point_at(ab):
                dvec = d0 + ab[0] * t1 + ab[1] * t2
                dvec = dvec / np.linalg.norm(dvec)
                return self.rest + self._radii(dvec[None])[0] * dvec

            res = minimize(lambda ab: np.linalg.norm(point_at(ab) - x), np.zeros(2),
                           method='Nelder-Mead', options={'xatol': 1e-7, 'fatol': 1e-9,
                                                          'initial_simplex': [[0, 0], [0.05, 0], [0, 0.05]]})
            cand = point_at(res.x)
        if np.linalg.norm(cand - x) > np.linalg.norm(pts[best] - x):
            cand = pts[best]
        return cand


def box_reach(direction, box) -> float:
    """How far from the origin along the unit vector ``direction`` the box (low, high of three
    coordinates, containing the origin) reaches (inf: no box)."""
    if box is None:
        return math.inf
    t = math.inf
    for d, a, b in zip(direction, box[0], box[1]):
        if d > 1e-12:
            t = min(t, b / d)
        elif d < -1e-12:
            t = min(t, a / d)
    return t


def domain_for(layout: Layout) -> MotionDomain:
    return MotionDomain(layout)


def main(argv=None):
    """Print each layout's motion domain: reach, bounds, size, success-region share."""
    import argparse
    import time
    from .layout import PAPER_ENVS, load_layout
    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument('--envs', nargs='+', default=list(PAPER_ENVS))
    args = ap.parse_args(argv)
    print(f'{"env":<18} {"reach cm (min-max)":>18} {"domain_max (cm)":>24} {"size":>14} '
          f'{"d_thres mm":>10} {"share":>8} {"build s":>7}')
    for name in args.envs:
        lay = load_layout(name)
        t = time.perf_counter()
        d = MotionDomain(lay)
        built = time.perf_counter() - t
        unit = 'cm^2' if d.dimension == 2 else 'cm^3'
        size = d.measure * (1e4 if d.dimension == 2 else 1e6)
        hi = ', '.join(f'{v * 100:.2f}' for v in d.domain_max)
        print(f'{name:<18} {d.radii.min() * 100:>8.3f} - {d.radii.max() * 100:<7.3f} '
              f'{"(" + hi + ")":>24} {size:>9.2f} {unit} {lay.success_threshold * 1e3:>10.1f} '
              f'{d.success_share:>8.3%} {built:>7.2f}')


if __name__ == '__main__':
    main()
