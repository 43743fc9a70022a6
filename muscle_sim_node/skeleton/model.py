"""Skeleton model files (config/models/*.yaml): rigid bodies, revolute joints and muscle paths,
without code. Loading and validation; every problem raises ModelError naming file and field.

A model file (SI units: m, kg, s, rad, N; frame ``world``; lowercase names)::

    name: arm2d_6                  # optional, defaults to the file's stem
    description: free text         # optional
    plane: xz                      # optional: 'xz' = planar model, every body moves in y = 0
                                   # (targets and the hand have y = 0); absent/null: 3D
    gravity: false                 # false (off), true ([0, 0, -9.81]) or [gx, gy, gz] m/s^2
    bodies:                        # rigid bodies (not 'world', which is the fixed ground)
      - name: upper_arm
        mass: 1.4                  # kg, > 0
        center_of_mass: [0.11, 0, 0]   # in the body frame (m); default [0, 0, 0]
        inertia: [ixx, iyy, izz]   # about the centre of mass, body axes (kg m^2), > 0 ...
        shape: {type: capsule, length: 0.30, radius: 0.03, axis: x}
                                   # ... or (inertia absent) the inertia of this uniform solid
                                   # of the body's mass, centred at the centre of mass.
                                   # type: capsule | cylinder (length, radius, axis x|y|z),
                                   # box (size: [sx, sy, sz]), sphere (radius). Also the
                                   # URDF visual.
    joints:                        # one parent joint per body: a tree rooted at world
      - name: shoulder
        type: revolute             # the only type
        parent: world              # 'world' (alias 'ground') or a body
        child: upper_arm
        origin: [0, 0, 0]          # joint = child-frame origin, in the parent's frame (m);
                                   # the child frame is parallel to the parent's at angle 0
        axis: [0, -1, 0]           # rotation axis in the child (= joint) frame, normalised
        limits: [-0.5, 2.3]        # [lower, upper] rad, lower < upper
        damping: 0.05              # N m s/rad, >= 0 (PyBullet joint damping)
    muscle_defaults: {model: linear, max_force: 100.0}   # optional, muscles.PARAM_DEFAULTS keys
    muscles:
      - name: shoulder_flexor
        path:                      # origin, optional via points, insertion
          - {body: world, position: [x, y, z]}       # position in that body's frame (m)
          - {wrap: {body: world, position: [0, 0, 0], radius: 0.02, side: 1}}
                                   # a wrapping cylinder between two fixed points (planar
                                   # models only): centre in that body's frame, axis the
                                   # plane's normal (+y), radius > 0 (m); side +1: from the
                                   # previous to the next point the path turns round it in
                                   # the right-hand sense about +y, -1 the other way; straight
                                   # when the segment clears it on that side (paths.py)
          - {body: upper_arm, position: [x, y, z]}
        max_force: 572             # any muscles.PARAM_DEFAULTS key (model, max_force,
                                   # passive_fraction, rest_length, max_length,
                                   # optimal_length, damping)
    end_effector: {name: hand, body: forearm, position: [0.33, 0, 0]}
    initial_posture: rest          # 'rest' (the zero-excitation equilibrium) or {joint: rad}
    workspace:                     # targets: the hand at joint angles drawn uniformly here
      joints: {shoulder: [0.2, 1.8], elbow: [0.4, 2.0]}
    control_period: 0.02           # s per control (RL) step
    substep: 0.005                 # s per physics step (divides control_period)
    max_episode_steps: 100
    success_threshold: 0.005       # m
    success_reward: 5.0
    activation_dynamics: false     # or true / {tau_act: 0.01, tau_deact: 0.04} (activation.py)

Checks: unknown or missing keys, non-numbers and non-finite numbers, non-positive masses,
inertias and periods, unknown bodies (also in paths and the end effector), a body without or
with two parent joints, loops, inverted limits, a zero axis, a path of fewer than two points,
a path on one body only (it crosses no joint), two consecutive path points that coincide at
the reference pose (all joint angles 0), wraps: unknown body, non-positive radius, side not
+1/-1, a wrap first or last in a path, two wraps in a row, a wrap in a non-planar model, a
neighbouring point inside the cylinder at the reference pose; l_max <= l_0 of a linear
muscle, a broken YAML file (validate.py). Defaults: plane null, gravity false, center_of_mass [0, 0, 0], origin [0, 0, 0],
damping 0, initial_posture rest, workspace = the joint limits, control_period 0.02,
substep 0.005, max_episode_steps 100, success_threshold 0.005, success_reward 5.0,
activation_dynamics false; muscle parameters: muscles.PARAM_DEFAULTS.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..muscles import PARAM_DEFAULTS, MuscleParams
from ..yamlfile import read_mapping

WORLD = 'world'
WORLD_ALIASES = ('world', 'ground')
MODEL_DIR_ENV = 'MUSCLE_NAF_MODEL_PATH'
NAME_RE = re.compile(r'^[a-z][a-z0-9_]*$')
GRAVITY = (0.0, 0.0, -9.81)
#: consecutive path points closer than this (m) at the reference pose are 'coincident'
MIN_SEGMENT = 1e-6

TOP_KEYS = {'name', 'description', 'plane', 'gravity', 'bodies', 'joints', 'muscle_defaults',
            'muscles', 'end_effector', 'initial_posture', 'workspace', 'control_period',
            'substep', 'max_episode_steps', 'success_threshold', 'success_reward',
            'activation_dynamics'}
REQUIRED = ('bodies', 'joints', 'muscles', 'end_effector')
BODY_KEYS = {'name', 'mass', 'center_of_mass', 'inertia', 'shape'}
JOINT_KEYS = {'name', 'type', 'parent', 'child', 'origin', 'axis', 'limits', 'damping'}
MUSCLE_KEYS = {'name', 'path'} | set(PARAM_DEFAULTS)
SHAPES = {'capsule': {'type', 'length', 'radius', 'axis'},
          'cylinder': {'type', 'length', 'radius', 'axis'},
          'box': {'type', 'size'}, 'sphere': {'type', 'radius'}}
#: Keys load_model(..., **overrides) may replace.
OVERRIDABLE = {'control_period', 'substep', 'max_episode_steps', 'success_threshold',
               'success_reward', 'activation_dynamics', 'gravity', 'initial_posture'}


class ModelError(ValueError):
    """A model that cannot be used. One line: '<file>: <field>: <problem>'."""

    def __init__(self, source: str, field_name: str, problem: str):
        self.source, self.field, self.problem = source, field_name, problem
        super().__init__(f'{Path(source).name if source != "<dict>" else source}: '
                         f'{field_name}: {problem}')


@dataclass(frozen=True, eq=False)
class Body:
    name: str
    mass: float
    com: np.ndarray                  # (3,) m, body frame
    inertia: np.ndarray              # (3,) principal moments about the COM (kg m^2)
    shape: dict | None = None


@dataclass(frozen=True, eq=False)
class Joint:
    name: str
    parent: str                      # 'world' or a body name
    child: str
    origin: np.ndarray               # (3,) in the parent frame
    axis: np.ndarray                 # (3,) unit, child frame
    lower: float
    upper: float
    damping: float


@dataclass(frozen=True, eq=False)
class MusclePath:
    name: str
    bodies: tuple                    # body name per point ('world' for the ground)
    positions: np.ndarray            # (k, 3) in each point's body frame (a wrap: its centre)
    radii: np.ndarray | None = None  # (k,) wrap radius (m), 0 for a fixed point; None: no wraps
    sides: np.ndarray | None = None  # (k,) wrap side +1 / -1, 0 for a fixed point

    @property
    def is_wrap(self) -> np.ndarray:
        """(k,) bool: which points are wrapping cylinders."""
        if self.radii is None:
            return np.zeros(len(self.bodies), dtype=bool)
        return np.asarray(self.radii) > 0


@dataclass(frozen=True, eq=False)
class Model:
    """A validated skeleton model. Joints are in file order (the order of q); bodies are in
    tree order (every parent before its children)."""

    name: str
    bodies: tuple                    # Body, tree order
    joints: tuple                    # Joint, file order; joint k moves body joint_child[k]
    muscle_names: tuple
    paths: tuple                     # MusclePath per muscle
    muscles: MuscleParams
    end_effector: tuple              # (name, body, position (3,))
    gravity: np.ndarray              # (3,)
    plane: str | None                # 'xz' or None
    initial_posture: np.ndarray | None   # (nq,) or None = rest
    workspace: np.ndarray            # (nq, 2) joint-angle ranges of the targets
    control_period: float = 0.02
    substep: float = 0.005
    max_episode_steps: int = 100
    success_threshold: float = 0.005
    success_reward: float = 5.0
    activation_dynamics: tuple | None = None
    description: str = ''
    source: str = '<dict>'
    raw: dict = field(default_factory=dict, repr=False)

    @property
    def num_muscles(self) -> int:
        return len(self.muscle_names)

    @property
    def num_joints(self) -> int:
        return len(self.joints)

    @property
    def dimension(self) -> int:
        return 2 if self.plane == 'xz' else 3

    @property
    def joint_names(self) -> tuple:
        return tuple(j.name for j in self.joints)

    @property
    def limits(self) -> np.ndarray:
        return np.array([[j.lower, j.upper] for j in self.joints])

    @property
    def max_forces(self) -> np.ndarray:
        return self.muscles.max_force

    def body(self, name: str) -> Body:
        return next(b for b in self.bodies if b.name == name)

    def with_overrides(self, **overrides) -> 'Model':
        bad = set(overrides) - OVERRIDABLE
        if bad:
            raise ModelError(self.source, sorted(bad)[0],
                             f'cannot be overridden (allowed: {sorted(OVERRIDABLE)})')
        data = dict(self.raw)
        data.update(overrides)
        return model_from_dict(data, source=self.source, default_name=self.name)


# --- files ------------------------------------------------------------------------------------
def model_dirs() -> list:
    """Directories searched for <name>.yaml: $MUSCLE_NAF_MODEL_PATH (os.pathsep separated), the
    installed share/muscle_naf/config/models (when ament_index_python finds it), then the
    source tree's config/models."""
    dirs = []
    extra = os.environ.get(MODEL_DIR_ENV)
    if extra:
        dirs += [Path(d) for d in extra.split(os.pathsep) if d]
    try:
        from ament_index_python.packages import get_package_share_directory
        dirs.append(Path(get_package_share_directory('muscle_naf')) / 'config' / 'models')
    except Exception:  # not installed / not importable
        pass
    dirs.append(Path(__file__).resolve().parents[2] / 'config' / 'models')
    return [d for d in dirs if d.is_dir()]


def available_models() -> list:
    return sorted({p.stem for d in model_dirs() for p in d.glob('*.yaml')})


def resolve_model_path(name_or_path) -> Path:
    text = str(name_or_path)
    path = Path(text).expanduser()
    if path.suffix in ('.yaml', '.yml') or os.sep in text or path.is_file():
        if not path.is_file():
            raise ModelError(text, '<file>', 'no such model file')
        return path
    for d in model_dirs():
        if (d / f'{text}.yaml').is_file():
            return d / f'{text}.yaml'
    raise ModelError(text, '<name>', f'unknown model; available: {available_models()}')


def load_model(name_or_path, **overrides) -> Model:
    """A Model from a name (config/models/<name>.yaml), a YAML path or a Model."""
    if isinstance(name_or_path, Model):
        return name_or_path.with_overrides(**overrides) if overrides else name_or_path
    path = resolve_model_path(name_or_path)
    source = str(path)
    data = read_mapping(path, ModelError, 'model')
    bad = set(overrides) - OVERRIDABLE
    if bad:
        raise ModelError(source, sorted(bad)[0],
                         f'cannot be overridden (allowed: {sorted(OVERRIDABLE)})')
    data.update(overrides)
    return model_from_dict(data, source=source, default_name=path.stem)


# the validation (validate.py) needs the classes above
from .validate import model_from_dict, shape_inertia  # noqa: E402,F401
