"""Trajectory tracking with a skeleton model: the hand follows a given motion. No ROS.

The point-mass tracking episode (muscle_sim_node/tracking.py) on an arm: a hand trajectory
(a spec string, a Trajectory, or by default a random smooth curve inside the hand's workspace)
resampled to the control period T (10 ms); reset() puts the arm at rest in the posture that
puts the hand on r_0 (inverse kinematics), with the static-optimisation excitation that holds
it there (ArmStaticOptimization, min sum a^2) and the activations equal to it, so nothing moves
until the controller acts; step k holds the excitation for one period and scores the hand at
t_{k+1} against r_{k+1} with tracking.tracking_reward (the one definition); the arm is never
reset along the way; the episode is truncated after its last target. The arm's scale sets two
constants the point mass has smaller: the reward's scale (ARM_REWARD_SCALE, 1 cm: r = -d / 1 cm)
and the 'errors' observation's box (ARM_ERROR_BOX, +-10 cm), both measured (docs/SKELETON.md).

The model: the file's, with control_period T (its substep if it divides T, else T) and, by
default, first-order activation dynamics (the file's time constants, else 10 / 40 ms).

Workspace (the `domain` the trajectory generators and checks use): the hand positions whose
inverse kinematics lies inside the model's workspace joint ranges; its `rest` is the hand at
the start posture (random curves are centred between it and a random workspace point), and
`_radii` bisects along rays from it (used only to say how far outside a point is).

ArmTrackingEnv (ids '<model>_track', e.g. arm2d_6_track) observes what TrackingEnv observes
(tracking_obs.py; "point_mass" and "velocity" are the hand's), in the hand's workspace box.
"""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
from gymnasium import spaces

from ..activation import TAU_ACT, TAU_DEACT
from ..tracking import TRACK_PERIOD, TrackingEnv, TrackingEpisodes, TrackingStep, tracking_reward
from ..tracking_obs import DEFAULT_COMPONENTS, LOOKAHEAD, TrackingObservation, check_components
from ..trajectories import TrajectoryError
from .model import Model, load_model
from .static_opt import ArmStaticOptimization, _planar_chain
from .task import workspace_hands
from .world import SkeletonWorld

#: Default random curves on an arm: excursions of 1-8 cm (an arm's workspace is ~50 cm wide).
ARM_RANDOM_OPTIONS = {'size': (0.01, 0.08)}
#: Distance (m) that costs a reward of -1 per step: an arm's errors early in training are
#: decimetres, and at the point mass's 1 mm the rewards (-100s per step) made the agent diverge.
ARM_REWARD_SCALE = 0.01
#: Bound (m) of the 'errors' observation (the point mass's 2 cm would clip an arm's errors
#: until it already tracks to 2 cm).
ARM_ERROR_BOX = 0.1


class Workspace:
    """The hand positions a planar two-joint model reaches with joint angles inside its
    workspace ranges (module doc): the face of a MotionDomain the trajectories use."""

    def __init__(self, model: Model, world: SkeletonWorld):
        self.dimension = model.dimension
        self.rest = world.kin.hand(world.start_posture())
        self._chain = _planar_chain(model, world.paths)
        self._ws = np.asarray(model.workspace, dtype=np.float64)
        self._kin = world.kin
        self._model = model

    def angles(self, points) -> tuple[np.ndarray, np.ndarray]:
        """(q (K, 2), ok (K,)): both inverse-kinematics branches tried, the one inside the
        workspace ranges kept (the one nearer their centre if both are)."""
        o1, l1, l2, phi1, phi2, (s1, s2) = self._chain
        x = np.atleast_2d(np.asarray(points, dtype=np.float64))
        dx, dz = x[:, 0] - o1[0], x[:, 2] - o1[2]
        c = (dx * dx + dz * dz - l1 * l1 - l2 * l2) / (2 * l1 * l2)
        reach = np.abs(c) <= 1 + 1e-12
        g0 = np.arccos(np.clip(c, -1.0, 1.0))
        lo, hi, mid = self._ws[:, 0], self._ws[:, 1], self._ws.mean(axis=1)
        best, ok = np.zeros((len(x), 2)), np.zeros(len(x), bool)
        cost = np.full(len(x), np.inf)
        for g in (g0, -g0):
            q2 = (g - (phi2 - phi1)) / s2
            q1 = (np.arctan2(dz, dx) - np.arctan2(l2 * np.sin(g), l1 + l2 * np.cos(g)) - phi1) / s1
            q = np.stack([q1, q2], axis=1)
            q = q - 2 * math.pi * np.round((q - mid) / (2 * math.pi))   # nearest the centre
            inside = reach & np.all((q >= lo - 1e-9) & (q <= hi + 1e-9), axis=1)
            d = np.linalg.norm(q - mid, axis=1)
            take = inside & (d < cost)
            best[take], cost[take] = q[take], d[take]
            ok |= inside
        return np.clip(best, lo, hi), ok

    def contains(self, points):
        pts = np.asarray(points, dtype=np.float64)
        ok = self.angles(pts)[1]
        if self.dimension == 2:
            ok &= np.abs(np.atleast_2d(pts)[:, 1]) <= 1e-12
        return bool(ok[0]) if pts.ndim == 1 else ok

    def sample(self, rng: np.random.Generator, count: int | None = None) -> np.ndarray:
        """Hands at joint angles uniform in the workspace ranges."""
        k = 1 if count is None else int(count)
        q = rng.uniform(self._ws[:, 0], self._ws[:, 1], (k, len(self._ws)))
        h = np.array([self._kin.hand(qi) for qi in q])
        return h[0] if count is None else h

    def _radii(self, directions, reach: float = 1.0, iterations: int = 30) -> np.ndarray:
        """Distance from rest to the workspace's edge along each unit direction (bisection)."""
        d = np.atleast_2d(np.asarray(directions, dtype=np.float64))
        lo, hi = np.zeros(len(d)), np.full(len(d), reach)
        for _ in range(iterations):
            mid = 0.5 * (lo + hi)
            inside = self.contains(self.rest + mid[:, None] * d)
            lo, hi = np.where(inside, mid, lo), np.where(inside, hi, mid)
        return lo


def tracking_model(model, control_period: float = TRACK_PERIOD, activation_dynamics=True) -> Model:
    """The model (Model, name or path) for tracking: control_period, the model's substep if it
    divides it (else the period), activation dynamics True (the file's time constants, else
    10 / 40 ms), False (off) or (tau_act, tau_deact)."""
    m = model if isinstance(model, Model) else load_model(model)
    over = {'control_period': float(control_period)}
    ratio = control_period / m.substep
    if m.substep > control_period or abs(ratio - round(ratio)) > 1e-9:
        over['substep'] = float(control_period)
    if activation_dynamics is True:
        tau = m.activation_dynamics or (TAU_ACT, TAU_DEACT)
    elif activation_dynamics is False or activation_dynamics is None:
        tau = None
    else:
        tau = tuple(activation_dynamics)
    over['activation_dynamics'] = False if tau is None else \
        {'tau_act': float(tau[0]), 'tau_deact': float(tau[1])}
    return m.with_overrides(**over)


class ArmTrackingTask(TrackingEpisodes):
    """Tracking episodes of the hand of one skeleton model (module doc)."""

    domain_tolerance = 0.002       # m: points this far outside the workspace are refused

    def __init__(self, model, seed: int | None = None, *, control_period: float = TRACK_PERIOD,
                 activation_dynamics=True, reward_scale: float = ARM_REWARD_SCALE,
                 random_options: dict | None = None):
        self._model = tracking_model(model, control_period, activation_dynamics)
        self.world = SkeletonWorld(self._model)
        self.domain = Workspace(self._model, self.world)
        self.static = ArmStaticOptimization(self._model)
        self.rng = np.random.default_rng(seed)
        self.reward_scale = float(reward_scale)
        #: keyword arguments of trajectories.random_smooth for the default trajectories
        self.random_options = {**ARM_RANDOM_OPTIONS, **(random_options or {})}
        self.hands = workspace_hands(self._model, self.world)
        self._hand = self._velocity = np.zeros(3)
        self._init_episodes()

    @property
    def model(self) -> Model:
        return self._model

    @property
    def num_muscles(self) -> int:
        return self._model.num_muscles

    @property
    def period(self) -> float:
        return self._model.control_period

    @property
    def hand(self) -> np.ndarray:
        return self._hand.copy()

    @property
    def hand_velocity(self) -> np.ndarray:
        return self._velocity.copy()

    def reset(self, trajectory=None, rng: np.random.Generator | None = None) -> TrackingStep:
        """Start following `trajectory` (Trajectory, spec string, or None: a random curve)."""
        ref, targets = self._begin(trajectory, rng)
        q, ok = self.domain.angles(targets[0])
        if not ok[0]:
            raise TrajectoryError(ref.name or 'trajectory',
                                  f'its first point ({", ".join(f"{v:.4g}" for v in targets[0])})'
                                  f' m is outside the hand\'s workspace: the arm starts there')
        sol = self.static.solve_posture(q[0])
        self.world.reset_state(q[0])
        self.world.set_excitation(sol.excitation, validated=True)
        if self.world.activation_dynamics is not None:
            self.world.set_activation(sol.excitation)
        self._started(ref, targets)
        return self._result(0.0, sol.excitation)

    def step(self, excitation) -> TrackingStep:
        """Hold `excitation` (N values, clipped to [0, 1]) for one period; score the hand."""
        u = self._advance(excitation)
        r = self._result(0.0, u)
        r.reward = tracking_reward(r.distance, self.reward_scale)
        return r

    def _result(self, reward: float, excitation) -> TrackingStep:
        w, kin = self.world, self.world.kin
        q, qd = w.joint_state()
        fr = kin.frames(q)
        self._hand, self._velocity = kin.end_effector_state(fr, qd)
        target = self.targets[self._step].copy()
        return TrackingStep(
            episode=self._episode, step=self._step, target=target, point_mass=self._hand.copy(),
            distance=float(np.linalg.norm(self._hand - target)), reward=reward, terminal=False,
            truncated=self._done, excitation=np.array(excitation, dtype=np.float64),
            muscle_force=w.muscle_forces(), sim_time=w.time, activation=w.activation,
            velocity=self._velocity.copy(), time=self._step * self.period)

    def close(self):
        self.world.close()


class ArmTrackingEnv(TrackingEnv):
    """Gymnasium env of ArmTrackingTask (module doc): TrackingEnv's reset, step and hindsight on
    the hand; info adds `hand` and `joint_angles`."""

    def __init__(self, model='arm2d_6', observation=DEFAULT_COMPONENTS,
                 lookahead: int = LOOKAHEAD, control_period: float = TRACK_PERIOD,
                 activation_dynamics=True, reward_scale: float = ARM_REWARD_SCALE,
                 random_options: dict | None = None, error_box: float = ARM_ERROR_BOX,
                 render_mode=None):
        if render_mode is not None:
            raise ValueError('ArmTrackingEnv has no render modes')
        self.render_mode = None
        observation, lookahead = check_components(observation, lookahead)  # before PyBullet
        self.task = ArmTrackingTask(model, control_period=control_period,
                                    activation_dynamics=activation_dynamics,
                                    reward_scale=reward_scale, random_options=random_options)
        # 'model', not 'layout': tools that find a 'layout' treat the env as a point-mass env
        self.model = self.task.model
        shape = SimpleNamespace(anchors=self.task.hands, dimension=self.model.dimension,
                                num_muscles=self.model.num_muscles)
        self._observe = TrackingObservation(shape, observation, lookahead, error_box)
        self.components, self.lookahead = self._observe.components, self._observe.lookahead
        self.observation_space = spaces.Box(self._observe.low, self._observe.high,
                                            dtype=np.float32)
        self.action_space = spaces.Box(0.0, 1.0, shape=(self.model.num_muscles,),
                                       dtype=np.float32)

    def observation(self) -> np.ndarray:
        t = self.task
        return self._observe.observe(t.targets, t.step_index, t.period, t.hand,
                                     t.hand_velocity, t.world.activation)

    def _info(self, r: TrackingStep) -> dict:
        return {**super()._info(r), 'hand': r.point_mass.copy(),
                'joint_angles': self.task.world.joint_angles}
