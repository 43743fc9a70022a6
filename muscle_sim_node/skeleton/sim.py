"""A skeleton model as the simulator node runs it: ArmTask (task.py) with the face the node uses
of a point-mass MuscleTask, plus what the node publishes about the arm. No ROS.

- `SkeletonSim.reset` / `step` return `SkeletonStep`s: ArmTask's StepResult (`point_mass` is
  the hand) plus the hand's velocity (m/s), the joint angles q (rad) and velocities qd (rad/s)
  in the model's joint order; `joint_torques()`: the muscles' joint torques r^T T (N m, T the
  tensions of the last result, damping included: the torques the next substep applies), on
  demand (one more pass of the paths, ~30 % of a step: the node computes them only for a
  subscriber).
- `SkeletonSim.layout` (`SkeletonLayout`): the facts MuscleLayout carries, for a skeleton.
  `anchors` are the muscles' origins in world at the start posture (the whole paths are in
  the skeleton_model message); `domain_bounds` is the hand's workspace box (the hand over the
  workspace grid of task.workspace_hands); `SkeletonSim.box` (MuscleLayout's observation box,
  what the agent node scales by) is ArmTask.box, the box the in-process ArmEnv observes in.
- `path_polylines()`: each muscle's path through its nodes in frame world, a wrap's arc sampled
  on its cylinder; `bones()`: segments joint to joint and to the end effector.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..task import StepResult
from .model import Model, load_model
from .task import ArmTask, workspace_hands

#: the arc of a wrap is drawn with chords of at most this angle (rad)
ARC_STEP = 0.1


@dataclass
class SkeletonStep(StepResult):
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))   # hand (3,) m/s
    joint_positions: np.ndarray = field(default_factory=lambda: np.zeros(0))   # (nq,) rad
    joint_velocities: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (nq,) rad/s


@dataclass(frozen=True)
class SkeletonLayout:
    """What MuscleLayout says of a skeleton (module doc: anchors, domain_bounds)."""
    name: str
    dimension: int
    muscle_names: tuple
    muscle_models: tuple
    max_forces: np.ndarray
    anchors: np.ndarray                 # (N, 3) m: the muscles' origins, in world
    domain_bounds: tuple                # (low (3,), high (3,)) m: the hand's workspace box
    success_threshold: float
    success_reward: float
    mass: float                         # the bodies' total mass (kg)
    control_period: float
    max_episode_steps: int


@dataclass(frozen=True)
class Box:
    """The motion domain's face the node uses (`bounds`)."""
    bounds: tuple


def skeleton_layout(model: Model, hands: np.ndarray, origins: np.ndarray) -> SkeletonLayout:
    """The layout facts of `model`, with `hands` (K, 3) the hand over the workspace and
    `origins` (N, 3) the muscles' origins in world."""
    lo, hi = hands.min(axis=0), hands.max(axis=0)
    anchors = np.asarray(origins, dtype=np.float64).reshape(model.num_muscles, 3)
    return SkeletonLayout(
        name=model.name, dimension=model.dimension, muscle_names=tuple(model.muscle_names),
        muscle_models=tuple(model.muscles.models), max_forces=np.asarray(model.max_forces),
        anchors=anchors, domain_bounds=(lo, hi),
        success_threshold=float(model.success_threshold),
        success_reward=float(model.success_reward),
        mass=float(sum(b.mass for b in model.bodies)),
        control_period=float(model.control_period),
        max_episode_steps=int(model.max_episode_steps))


def arc_points(centre, radius: float, side: float, start, end, step: float = ARC_STEP):
    """Points (k, 3) strictly between `start` and `end` on the circle (centre, radius) about
    +y, going from start to end in the right-hand sense about +y (side 1) or the other way
    (side -1): the wrap's arc as paths.py defines it (polar angle atan2(x, z))."""
    c = np.asarray(centre, dtype=np.float64)
    p0, p1 = np.asarray(start) - c, np.asarray(end) - c
    phi0, phi1 = np.arctan2(p0[0], p0[2]), np.arctan2(p1[0], p1[2])
    delta = np.mod(side * (phi1 - phi0), 2.0 * np.pi)
    k = int(np.ceil(delta / step))
    if k < 2:
        return np.zeros((0, 3))
    phi = phi0 + side * delta * np.arange(1, k) / k
    return np.stack([c[0] + radius * np.sin(phi), np.full(k - 1, c[1]),
                     c[2] + radius * np.cos(phi)], axis=1)


def path_polylines(paths, frames, step: float = ARC_STEP) -> list:
    """Each muscle's path (k_i, 3) in frame world at `frames`: its nodes in order (origin, via
    points, the tangent points of its wraps, insertion), each wrap's arc sampled between its
    tangent points. paths: a paths.PathSet."""
    pts, kin_pts, _ = paths.nodes(frames)
    nf, nw = paths.nf, paths.nw
    lines = [[] for _ in range(paths.n)]
    for a, b, m in zip(paths.seg_a, paths.seg_b, paths.seg_muscle):
        line = lines[m]
        if not line:
            line.append(pts[a])
        elif a >= nf + nw:                       # leaves wrap w at its T2: the arc from T1
            w = a - nf - nw
            if not np.array_equal(line[-1], pts[a]):   # in contact (else T1 = T2)
                line.extend(arc_points(kin_pts[nf + w], paths.wrap_radius[w],
                                       paths.wrap_side[w], line[-1], pts[a], step))
                line.append(pts[a])
        line.append(pts[b])
    return [np.array(line) for line in lines]


class SkeletonSim:
    """Reaching episodes on a skeleton model (a Model, a model name or a YAML path)."""

    def __init__(self, model, seed: int | None = None, **overrides):
        model = load_model(model, **overrides)
        self.arm = ArmTask(model, seed=seed)
        w = self.arm.world
        self._q = w.joint_state()[0]
        self._fr, self._tension = w.kin.frames(self._q), np.zeros(model.num_muscles)
        origins = np.array([line[0] for line in path_polylines(w.paths, self._fr)])
        self.layout = skeleton_layout(model, workspace_hands(model, w), origins)
        self.domain = Box(self.layout.domain_bounds)

    @property
    def box(self):
        """(low, high) of the target observation: ArmTask's (the hand's workspace box)."""
        return self.arm.box

    @property
    def model(self) -> Model:
        return self.arm.model

    @property
    def num_muscles(self) -> int:
        return self.arm.num_muscles

    @property
    def episode(self) -> int:
        return self.arm.episode

    @property
    def step_index(self) -> int:
        return self.arm.step_index

    @property
    def start_posture(self) -> np.ndarray:
        return np.array(self.arm.start_posture)

    def set_success_threshold(self, value: float):
        self.arm.set_success_threshold(value)
        self.layout = SkeletonLayout(**{**self.layout.__dict__,
                                        'success_threshold': float(value)})

    def _with_state(self, r: StepResult) -> SkeletonStep:
        w = self.arm.world
        kin = w.kin
        q, qd = w.joint_state()
        self._q, self._fr, self._tension = q, kin.frames(q), np.asarray(r.muscle_force)
        _, velocity = kin.end_effector_state(self._fr, qd)
        return SkeletonStep(**r.__dict__, velocity=velocity, joint_positions=q,
                            joint_velocities=qd)

    def joint_torques(self) -> np.ndarray:
        """The muscles' joint torques r^T T (nq,) N m at the last result's state and tensions."""
        paths = self.arm.world.paths
        _, u, _, kin_pts = paths.state(self._fr)
        return -(self._tension @ paths.dldq(self._fr, u, kin_pts))

    def reset(self, target=None, reset_point_mass=None) -> SkeletonStep:
        """A new episode from the start posture (the arm always starts there:
        reset_point_mass is accepted for the node's sake and ignored)."""
        return self._with_state(self.arm.reset(target))

    def step(self, excitation) -> SkeletonStep:
        return self._with_state(self.arm.step(excitation))

    def path_polylines(self) -> list:
        """path_polylines() at the state of the last result."""
        return path_polylines(self.arm.world.paths, self._fr)

    def bones(self) -> np.ndarray:
        """(k, 2, 3) segments in frame world at the last result's state: each body's joint to
        its child bodies' joints, and the end effector's body's joint to the end effector."""
        kin, fr = self.arm.world.kin, self._fr
        segs = [(fr.p[kin.parent[b]], fr.p[b]) for b in range(kin.nb) if kin.parent[b] < kin.nb]
        _, body, pos = self.model.end_effector
        segs.append((fr.p[kin.body_index[body]], kin.world_points(fr, [body], [pos])[0]))
        return np.array(segs, dtype=np.float64).reshape(-1, 2, 3)

    def close(self):
        self.arm.close()
