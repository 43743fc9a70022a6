"""Muscle layouts: the YAML files in config/layouts/ that define an environment, without code.

A layout file (all lengths in m, masses in kg, forces in N, times in s)::

    name: point2d_6                 # optional, defaults to the file's stem
    description: free text          # optional
    dimension: 2                    # 2: P moves in the x-z plane (y = 0); 3: free in space
    anchors:                        # either an explicit list of [x, y, z] ...
      ring: {count: 6, radius: 0.10}  # ... or one generator (see below)
    muscle_names: [m0, m1, ...]     # optional, lowercase identifiers; default m0..m{N-1}
    muscle:                         # optional defaults for every muscle (muscles.PARAM_DEFAULTS)
      model: linear                 # linear | thelen2003
      max_force: 1.0
      passive_fraction: 0.1
      rest_length: 0.05             # l_0
      max_length: 0.20              # l_max
      optimal_length: 0.10          # l_opt (thelen2003)
      damping: 0.0                  # d_m
    muscles:                        # optional, per-muscle overrides: a list of N mappings
      - {max_force: 2.0}
      - {}
    mass: 0.001                     # point mass (kg)
    point_damping: 0.1              # N s/m, viscous force -c v on P
    initial_position: rest          # 'rest' (the zero-excitation equilibrium) or [x, y, z]
    reset_point_mass: true          # P returns to rest (zero velocity) at each new episode
    control_period: 0.1             # simulated time per control (RL) step
    substep: auto                   # physics substep: 'auto' (stiffness bound) or seconds
    max_episode_steps: 200          # truncation (not terminal)
    success_threshold: 0.005        # d_thres
    success_reward: 5.0             # omega
    activation_dynamics:            # optional; absent (or false): excitation = activation
      {tau_act: 0.01, tau_deact: 0.04}   # first-order dynamics (activation.py); true: these

Anchor generators (exactly one key):

- ``ring: {count: N, radius: R, phase: 0.0}``: anchor i at (R sin(phi_i), 0, R cos(phi_i)),
  phi_i = phase + 2 pi i / N (radians), in the x-z plane: the paper's 2D layouts.
- ``ellipse: {count: N, radius_x: A, radius_z: B, phase: 0.0}``: (A sin(phi_i), 0, B cos(phi_i)).
- ``cube: {side: S}``: the 8 corners (+-S/2, +-S/2, +-S/2) of an axis-aligned cube centred on
  the origin: the paper's 3D layout.

Every 2D anchor must have y = 0. Unknown keys, missing or non-numeric anchors, a wrong dimension,
l_max <= l_0, non-positive masses/periods etc. raise LayoutError naming the file and the field.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .muscles import LINEAR, MODELS, PARAM_DEFAULTS, MuscleParams, _frozen
from .yamlfile import read_mapping

LAYOUT_DIR_ENV = 'MUSCLE_NAF_LAYOUT_PATH'
PAPER_ENVS = ('point2d_6', 'point2d_14', 'point2d_24', 'point3d_8')
#: The tracking env of a paper layout is '<layout>_track' (muscle_sim_node.envs registers them).
TRACK_SUFFIX = '_track'


def tracking_base(env_id: str) -> str | None:
    """The paper layout of a tracking env id ('point2d_6_track' -> 'point2d_6'), else None: the
    one rule for the env registry, the ROS stack and the config an env takes (no PyBullet)."""
    base = env_id[:-len(TRACK_SUFFIX)] if env_id.endswith(TRACK_SUFFIX) else None
    return base if base in PAPER_ENVS else None

TOP_KEYS = {'name', 'description', 'dimension', 'anchors', 'muscle_names', 'muscle', 'muscles',
            'mass', 'point_damping', 'initial_position', 'reset_point_mass', 'control_period',
            'substep', 'max_episode_steps', 'success_threshold', 'success_reward',
            'activation_dynamics'}
#: Keys load_layout(..., **overrides) may replace after loading.
OVERRIDABLE = {'control_period', 'max_episode_steps', 'success_threshold', 'success_reward',
               'reset_point_mass', 'substep', 'mass', 'point_damping', 'activation_dynamics'}
NAME_RE = re.compile(r'^[a-z][a-z0-9_]*$')


#: Out-of-domain targets (the paper's unseen scenario) lie 1.2-2x as far from the origin as the
#: domain's edge in their direction (muscle_sim_node.domain.MotionDomain.sample_beyond): the
#: training share, the test, and the observation box that must not clip them away.
BEYOND_SCALE = (1.2, 2.0)


def observation_box(anchors, dimension: int, domain=None):
    """Bounds (low, high), float32 (3,) m, of the target observation: the anchors' bounding
    box (the motion domain lies inside the anchors' convex hull), widened where needed to hold
    BEYOND_SCALE[1] x the domain's bounds ``domain = (domain_min, domain_max)`` (reaching
    envs pass them, so that an out-of-domain target is seen, not clipped). In 2D, y is always
    0 and its range is set to [-h, h] (h: half the box's largest side) so that scaling
    observations by the box never divides by zero. One definition for the Gymnasium env and
    the agent node (which has the domain's bounds from MuscleLayout)."""
    a = np.asarray(anchors, dtype=np.float64).reshape(-1, 3)
    lo, hi = a.min(axis=0), a.max(axis=0)
    if domain is not None:
        far = BEYOND_SCALE[1] * np.asarray(domain, dtype=np.float64).reshape(2, 3)
        lo, hi = np.minimum(lo, far.min(axis=0)), np.maximum(hi, far.max(axis=0))
    if int(dimension) == 2:
        half = 0.5 * float(np.max(hi - lo))
        lo[1], hi[1] = -half, half
    return lo.astype(np.float32), hi.astype(np.float32)


class LayoutError(ValueError):
    """A layout file that cannot be used; the message names the file and the field."""

    def __init__(self, source: str, field_name: str, problem: str):
        self.source, self.field, self.problem = source, field_name, problem
        super().__init__(f'{source}: field {field_name!r}: {problem}')


@dataclass(frozen=True, eq=False)
class Layout:
    """An environment definition (SI units). Arrays are read-only."""

    name: str
    dimension: int
    muscle_names: tuple
    anchors: np.ndarray                 # (N, 3), m
    muscles: MuscleParams
    mass: float = 0.001
    point_damping: float = 0.1
    control_period: float = 0.1
    substep: float | None = None        # None: chosen from the stiffness bound (physics.py)
    max_episode_steps: int = 200
    success_threshold: float = 0.005
    success_reward: float = 5.0
    reset_point_mass: bool = True
    initial_position: np.ndarray | None = None   # None: the zero-excitation equilibrium
    activation_dynamics: tuple | None = None     # (tau_act, tau_deact) s; None: off
    description: str = ''
    source: str = '<dict>'
    raw: dict = field(default_factory=dict, repr=False)

    @property
    def num_muscles(self) -> int:
        return len(self.muscle_names)

    @property
    def muscle_models(self) -> tuple:
        return self.muscles.models

    @property
    def max_forces(self) -> np.ndarray:
        return self.muscles.max_force

    @property
    def digest(self) -> str:
        """Hash of the anchors, muscles, mass and damping, which determine the domain (for
        caches); activation dynamics are left out: they change no equilibrium."""
        payload = {'dimension': self.dimension, 'anchors': np.round(self.anchors, 12).tolist(),
                   'muscles': self.muscles.as_dicts(), 'mass': self.mass,
                   'point_damping': self.point_damping}
        return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]

    def with_overrides(self, **overrides) -> 'Layout':
        unknown = set(overrides) - OVERRIDABLE
        if unknown:
            raise LayoutError(self.source, sorted(unknown)[0],
                              f'cannot be overridden (allowed: {sorted(OVERRIDABLE)})')
        data = dict(self.raw)
        data.update(overrides)
        return layout_from_dict(data, source=self.source, default_name=self.name)


# --- search path ----------------------------------------------------------------------------
def layout_dirs() -> list:
    """Directories searched for <name>.yaml, in order: $MUSCLE_NAF_LAYOUT_PATH (os.pathsep
    separated), the installed share/muscle_naf/config/layouts (via ament_index_python, when
    importable), then the source tree's config/layouts next to this package."""
    dirs = []
    extra = os.environ.get(LAYOUT_DIR_ENV)
    if extra:
        dirs += [Path(d) for d in extra.split(os.pathsep) if d]
    try:
        from ament_index_python.packages import get_package_share_directory
        dirs.append(Path(get_package_share_directory('muscle_naf')) / 'config' / 'layouts')
    except Exception:  # not installed / not importable: the source tree below
        pass
    dirs.append(Path(__file__).resolve().parent.parent / 'config' / 'layouts')
    return [d for d in dirs if d.is_dir()]


def available_layouts() -> list:
    names = set()
    for d in layout_dirs():
        names.update(p.stem for p in d.glob('*.yaml'))
    return sorted(names)


def resolve_layout_path(name_or_path) -> Path:
    text = str(name_or_path)
    path = Path(text).expanduser()
    if path.suffix in ('.yaml', '.yml') or os.sep in text or path.is_file():
        if not path.is_file():
            raise LayoutError(text, '<file>', 'no such layout file')
        return path
    for d in layout_dirs():
        candidate = d / f'{text}.yaml'
        if candidate.is_file():
            return candidate
    raise LayoutError(text, '<name>', f'unknown layout; available: {available_layouts()} '
                      f'(searched {[str(d) for d in layout_dirs()]})')


def load_layout(name_or_path, **overrides) -> Layout:
    """Load a layout by environment id (config/layouts/<id>.yaml) or by a YAML file path.

    ``overrides`` replace top-level values after loading (keys in OVERRIDABLE) and are
    validated like the file's own.
    """
    if isinstance(name_or_path, Layout):
        return name_or_path.with_overrides(**overrides) if overrides else name_or_path
    path = resolve_layout_path(name_or_path)
    source = str(path)
    data = read_mapping(path, LayoutError, 'layout')
    bad = set(overrides) - OVERRIDABLE
    if bad:
        raise LayoutError(source, sorted(bad)[0],
                          f'cannot be overridden (allowed: {sorted(OVERRIDABLE)})')
    data.update(overrides)
    return layout_from_dict(data, source=source, default_name=path.stem)


# --- validation -----------------------------------------------------------------------------
def _number(source, name, value, *, positive=False, nonneg=False, integer=False):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise LayoutError(source, name, f'expected a number, got {value!r}')
    if integer and (not float(value).is_integer()):
        raise LayoutError(source, name, f'expected an integer, got {value!r}')
    v = float(value)
    if not math.isfinite(v):
        raise LayoutError(source, name, f'must be finite, got {value!r}')
    if positive and v <= 0:
        raise LayoutError(source, name, f'must be > 0, got {value!r}')
    if nonneg and v < 0:
        raise LayoutError(source, name, f'must be >= 0, got {value!r}')
    return int(v) if integer else v


def _vector3(source, name, value):
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise LayoutError(source, name, f'expected [x, y, z] (3 numbers), got {value!r}')
    return [_number(source, f'{name}[{j}]', v) for j, v in enumerate(value)]


def _mapping(source, name, value, allowed):
    if not isinstance(value, dict):
        raise LayoutError(source, name, f'expected a mapping, got {value!r}')
    unknown = set(value) - set(allowed)
    if unknown:
        raise LayoutError(source, f'{name}.{sorted(map(str, unknown))[0]}',
                          f'unknown key (allowed: {sorted(allowed)})')
    return value


def _anchors(source, spec, dimension):
    name = 'anchors'
    if spec is None:
        raise LayoutError(source, name, 'missing: give a list of [x, y, z] or a generator')
    if isinstance(spec, dict):
        if len(spec) != 1:
            raise LayoutError(source, name, f'expected exactly one generator of '
                              f'ring/ellipse/cube, got keys {sorted(map(str, spec))}')
        (kind, args), = spec.items()
        field_name = f'{name}.{kind}'
        if kind == 'ring':
            args = _mapping(source, field_name, args, {'count', 'radius', 'phase'})
            rx = rz = _number(source, f'{field_name}.radius', args.get('radius'), positive=True)
        elif kind == 'ellipse':
            args = _mapping(source, field_name, args, {'count', 'radius_x', 'radius_z', 'phase'})
            rx = _number(source, f'{field_name}.radius_x', args.get('radius_x'), positive=True)
            rz = _number(source, f'{field_name}.radius_z', args.get('radius_z'), positive=True)
        elif kind == 'cube':
            args = _mapping(source, field_name, args, {'side'})
            half = _number(source, f'{field_name}.side', args.get('side'), positive=True) / 2
            return [[sx * half, sy * half, sz * half]
                    for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
        else:
            raise LayoutError(source, field_name, 'unknown generator (ring, ellipse, cube)')
        count = _number(source, f'{field_name}.count', args.get('count'), positive=True,
                        integer=True)
        phase = _number(source, f'{field_name}.phase', args.get('phase', 0.0))
        angles = phase + 2 * np.pi * np.arange(count) / count
        return np.stack([rx * np.sin(angles), np.zeros(count), rz * np.cos(angles)], 1).tolist()
    if not isinstance(spec, list) or not spec:
        raise LayoutError(source, name, f'expected a non-empty list of [x, y, z] or a generator, '
                          f'got {spec!r}')
    return [_vector3(source, f'{name}[{i}]', a) for i, a in enumerate(spec)]


def _muscle_params(source, field_name, value):
    value = _mapping(source, field_name, value, PARAM_DEFAULTS)
    out = {}
    for k, v in value.items():
        if k == 'model':
            if v not in MODELS:
                raise LayoutError(source, f'{field_name}.model',
                                  f'unknown model {v!r} (one of {list(MODELS)})')
            out[k] = v
        elif k == 'damping':
            out[k] = _number(source, f'{field_name}.{k}', v, nonneg=True)
        elif k == 'passive_fraction':
            out[k] = _number(source, f'{field_name}.{k}', v, nonneg=True)
        else:
            out[k] = _number(source, f'{field_name}.{k}', v, positive=True)
    return out


def layout_from_dict(data: dict, source: str = '<dict>', default_name: str = 'custom') -> Layout:
    """Validate a layout mapping (as read from YAML) and build the Layout."""
    if not isinstance(data, dict):
        raise LayoutError(source, '<top>', 'a layout must be a mapping')
    unknown = set(data) - TOP_KEYS
    if unknown:
        raise LayoutError(source, sorted(map(str, unknown))[0],
                          f'unknown key (allowed: {sorted(TOP_KEYS)})')
    name = data.get('name', default_name)
    if not isinstance(name, str) or not name:
        raise LayoutError(source, 'name', f'expected a non-empty string, got {name!r}')
    if 'dimension' not in data:
        raise LayoutError(source, 'dimension', 'missing (2 or 3)')
    dimension = data['dimension']
    if isinstance(dimension, bool) or dimension not in (2, 3):
        raise LayoutError(source, 'dimension', f'must be 2 or 3, got {dimension!r}')
    anchors = np.array(_anchors(source, data.get('anchors'), dimension), dtype=np.float64)
    n = len(anchors)
    if dimension == 2:
        off = np.flatnonzero(np.abs(anchors[:, 1]) > 1e-12)
        if len(off):
            raise LayoutError(source, f'anchors[{off[0]}][1]',
                              f'a 2D layout lives in the x-z plane: y must be 0, got '
                              f'{anchors[off[0], 1]}')
    if n < dimension + 1:
        raise LayoutError(source, 'anchors', f'{n} anchors cannot hold a point in {dimension}D '
                          f'(need at least {dimension + 1})')
    spread = anchors - anchors.mean(axis=0)
    if np.linalg.matrix_rank(spread, tol=1e-9 * max(1.0, float(np.abs(spread).max()))) < dimension:
        raise LayoutError(source, 'anchors', f'the anchors do not span the '
                          f'{"x-z plane" if dimension == 2 else "space"}: they are '
                          f'{"collinear" if dimension == 2 else "coplanar or collinear"}')

    names = data.get('muscle_names')
    if names is None:
        names = [f'm{i}' for i in range(n)]
    if not isinstance(names, list) or len(names) != n:
        raise LayoutError(source, 'muscle_names', f'expected a list of {n} names (one per anchor), '
                          f'got {names!r}')
    for i, nm in enumerate(names):
        if not isinstance(nm, str) or not NAME_RE.match(nm):
            raise LayoutError(source, f'muscle_names[{i}]',
                              f'expected a lowercase identifier [a-z][a-z0-9_]*, got {nm!r}')
    if len(set(names)) != n:
        raise LayoutError(source, 'muscle_names', 'names must be unique')

    defaults = _muscle_params(source, 'muscle', data.get('muscle', {}) or {})
    per = data.get('muscles')
    if per is None:
        per = [{} for _ in range(n)]
    if not isinstance(per, list) or len(per) != n:
        raise LayoutError(source, 'muscles', f'expected a list of {n} mappings (one per anchor), '
                          f'got {per!r}')
    params = []
    for i, p in enumerate(per):
        merged = {**PARAM_DEFAULTS, **defaults, **_muscle_params(source, f'muscles[{i}]', p or {})}
        where = f'muscles[{i}]' if per[i] else 'muscle'
        if merged['model'] == LINEAR and merged['max_length'] <= merged['rest_length']:
            raise LayoutError(source, f'{where}.max_length',
                              f'l_max must be > l_0 (rest_length): got max_length '
                              f'{merged["max_length"]} <= rest_length {merged["rest_length"]}')
        params.append(merged)
    muscles = MuscleParams.from_dicts(params)

    kw = {}
    for key, opts in (('mass', dict(positive=True)), ('point_damping', dict(nonneg=True)),
                      ('control_period', dict(positive=True)),
                      ('success_threshold', dict(positive=True)),
                      ('success_reward', dict())):
        if key in data:
            kw[key] = _number(source, key, data[key], **opts)
    if 'max_episode_steps' in data:
        kw['max_episode_steps'] = _number(source, 'max_episode_steps', data['max_episode_steps'],
                                          positive=True, integer=True)
    if 'reset_point_mass' in data:
        if not isinstance(data['reset_point_mass'], bool):
            raise LayoutError(source, 'reset_point_mass',
                              f'expected true or false, got {data["reset_point_mass"]!r}')
        kw['reset_point_mass'] = data['reset_point_mass']
    sub = data.get('substep', 'auto')
    if sub != 'auto' and sub is not None:
        sub = _number(source, 'substep', sub, positive=True)
        period = kw.get('control_period', 0.1)
        if sub > period:
            raise LayoutError(source, 'substep', f'{sub} s is longer than the control period '
                              f'{period} s')
        kw['substep'] = sub
    init = data.get('initial_position', 'rest')
    if init != 'rest' and init is not None:
        init = _vector3(source, 'initial_position', init)
        if dimension == 2 and init[1] != 0:
            raise LayoutError(source, 'initial_position[1]', 'must be 0 in a 2D layout')
        kw['initial_position'] = _frozen(init)
    act = data.get('activation_dynamics')
    if act is True:
        act = {}
    if act is not None and act is not False:
        act = _mapping(source, 'activation_dynamics', act, {'tau_act', 'tau_deact'})
        kw['activation_dynamics'] = tuple(
            _number(source, f'activation_dynamics.{k}', act.get(k, default), positive=True)
            for k, default in (('tau_act', 0.01), ('tau_deact', 0.04)))
    desc = data.get('description', '')
    if not isinstance(desc, str):
        raise LayoutError(source, 'description', 'expected a string')
    raw = dict(data)
    raw.setdefault('name', name)
    return Layout(name=name, dimension=int(dimension), muscle_names=tuple(names),
                  anchors=_frozen(anchors), muscles=muscles, description=desc, source=source,
                  raw=raw, **kw)
