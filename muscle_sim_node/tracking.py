"""Trajectory tracking: the point mass follows a moving target (ROS-free task and Gymnasium env).

Episode (TrackingTask): a trajectory (trajectories.Trajectory, a spec string, or by default a
random smooth curve of the training distribution) is resampled to the control period T
(10 ms by default): targets r_0 .. r_K at t_k = k T, K = floor(duration / T). reset() puts P at
r_0 (or, if r_0 is outside the motion domain, at the closest reachable point) at rest, with the
static-optimisation excitation that holds it there (static_opt, min sum a^2) and the
activations equal to it, so nothing moves until the controller acts: no start-up jump. Step k
holds the excitation for one period and scores P at t_{k+1} against r_{k+1}; P is never reset
along the way; the episode is truncated after step K, never terminal.

Reward (``tracking_reward``, the one definition): r = -|P - r_k| / scale, scale = 1 mm. Linear
in the distance: the signal never saturates far from the target (unlike exp(-d^2/s^2)) and does
not vanish near it (unlike -d^2), so precision at the 0.1 mm level still pays; r = -0.3 per
step at the 0.3 mm goal.

Layout (``tracking_layout``): the layout with control_period T and, by default, first-order
activation dynamics (activation.py; tau_act 10 ms, tau_deact 40 ms unless the layout sets its
own); the physics substep is the layout's rule for that period unless given.

Env (TrackingEnv, ids '<paper layout>_track'): flat Box observation, float32, of the components
the env is made with (tracking_obs.py; default: the current target and the next 5, P, dP/dt,
the activations; 30 values for point2d_6). Action: excitations, Box [0, 1]^N. reset(seed=s)
draws the random trajectory from the env's np_random; reset(options={'trajectory': Trajectory
or spec}) follows that one. Its evaluation_metric is 'tracking': evaluation scores the distance
at every step (naf_agent_node.evaluation), not the final one.
info: target (r_k), point_mass, velocity, distance (m), activations, excitation, muscle_force
(N tensions), step, time (s since the start of the episode).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .activation import TAU_ACT, TAU_DEACT
from .domain import MotionDomain
from .layout import Layout, load_layout, observation_box
from .muscles import validate_excitation
from .physics import MuscleWorld
from .static_opt import StaticOptimizationController
from .task import EpisodeDoneError, StepResult
from .tracking_obs import DEFAULT_COMPONENTS, LOOKAHEAD, TrackingObservation, check_components
from .trajectories import Trajectory, TrajectoryError, check_domain, parse_spec, random_smooth

#: Control period (s) of tracking episodes.
TRACK_PERIOD = 0.01
#: Distance (m) that costs a reward of -1 per step.
REWARD_SCALE = 1e-3


def tracking_reward(distance: float, scale: float = REWARD_SCALE) -> float:
    """The tracking reward of a step that leaves P at `distance` m from its target: -d / scale."""
    return -float(distance) / scale


def tracking_layout(layout, control_period: float = TRACK_PERIOD, activation_dynamics=True,
                    substep: float | None = None) -> Layout:
    """The layout (Layout, id or path) for tracking: control_period, activation dynamics True
    (the layout's own time constants, else 10 / 40 ms), False (off) or (tau_act, tau_deact)."""
    lay = load_layout(layout) if not isinstance(layout, Layout) else layout
    over = {'control_period': control_period}
    if activation_dynamics is True:
        tau = lay.activation_dynamics or (TAU_ACT, TAU_DEACT)
    elif activation_dynamics is False or activation_dynamics is None:
        tau = None
    else:
        tau = tuple(activation_dynamics)
    over['activation_dynamics'] = False if tau is None else {'tau_act': tau[0], 'tau_deact': tau[1]}
    if substep is not None:
        over['substep'] = substep
    elif lay.substep is not None and lay.substep > control_period:
        over['substep'] = 'auto'
    return lay.with_overrides(**over)


@dataclass
class TrackingStep(StepResult):
    """StepResult of a tracking step: target is r_k, excitation the one held (at step 0: the
    static excitation holding P at r_0); plus P's velocity and the time since the reset."""

    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))   # m/s
    time: float = 0.0                                                   # s since the reset


class TrackingEpisodes:
    """The episode bookkeeping of a tracking task, shared by the point mass's (TrackingTask) and
    a skeleton's (skeleton/tracking.py): the targets r_0 .. r_K of the running episode, the step
    index, the end after step K. A subclass has ``world`` (set_excitation, advance), ``domain``,
    ``period``, ``num_muscles``, ``rng``, ``random_options``, and says how far outside the
    domain a trajectory may go (``domain_tolerance``, m; inf: only the plane check)."""

    domain_tolerance = np.inf

    def _init_episodes(self):
        self._episode, self._step, self._done = -1, 0, True
        self.reference: Trajectory | None = None     # the trajectory resampled to the period
        self.targets = np.zeros((0, 3))

    @property
    def num_steps(self) -> int:
        """Steps in the current episode (K)."""
        return len(self.targets) - 1

    @property
    def step_index(self) -> int:
        return self._step

    @property
    def episode(self) -> int:
        return self._episode

    @property
    def done(self) -> bool:
        return self._done

    def random_trajectory(self, rng: np.random.Generator | None = None) -> Trajectory:
        """A curve of the training distribution (trajectories.random_smooth, random_options)."""
        return random_smooth(self.domain, self.rng if rng is None else rng,
                             **self.random_options)

    def _begin(self, trajectory, rng) -> np.ndarray:
        """(reference, targets): `trajectory` (Trajectory, spec string, or None: a random curve
        drawn with `rng`, default the task's) resampled to the period, checked against the
        domain, and its targets (K + 1, 3) (2D: y = 0). _started() then starts the episode."""
        if trajectory is None:
            trajectory = self.random_trajectory(rng)
        elif isinstance(trajectory, str):
            trajectory = parse_spec(trajectory, domain=self.domain)
        elif not isinstance(trajectory, Trajectory):
            raise TypeError(f'trajectory must be a Trajectory or a spec string, got '
                            f'{type(trajectory).__name__}')
        ref = trajectory.resample(self.period)
        check_domain(ref, self.domain, tolerance=self.domain_tolerance)   # 2D: the plane y = 0
        targets = np.array(ref.positions)
        if self.domain.dimension == 2:
            targets[:, 1] = 0.0
        return ref, targets

    def _started(self, ref, targets):
        self.reference, self.targets = ref, targets
        self._episode += 1
        self._step, self._done = 0, False

    def _advance(self, excitation) -> np.ndarray:
        """Hold `excitation` (validated, clipped to [0, 1]) for one period; the step counted."""
        if self._done:
            raise EpisodeDoneError('no tracking episode running: call reset()' if self._episode < 0
                                   else f'episode {self._episode} ended at step {self._step}; '
                                        f'call reset()')
        u = validate_excitation(excitation, self.num_muscles)
        self.world.set_excitation(u, validated=True)
        self.world.advance()
        self._step += 1
        self._done = self._step >= self.num_steps
        return u


class TrackingTask(TrackingEpisodes):
    """Tracking episodes on one layout (module doc); the same MuscleWorld and MotionDomain as
    MuscleTask, with its own episode logic and reward."""

    def __init__(self, layout, seed: int | None = None, *, control_period: float = TRACK_PERIOD,
                 activation_dynamics=True, substep: float | None = None,
                 reward_scale: float = REWARD_SCALE, random_options: dict | None = None):
        self._layout = tracking_layout(layout, control_period, activation_dynamics, substep)
        self.world = MuscleWorld(self._layout)
        self.domain = MotionDomain(self._layout, self.world.muscles)
        self.static = StaticOptimizationController(self._layout, self.domain)
        self.rng = np.random.default_rng(seed)
        self.reward_scale = float(reward_scale)
        #: keyword arguments of trajectories.random_smooth for the default trajectories
        self.random_options = dict(random_options or {})
        self._init_episodes()

    @property
    def layout(self) -> Layout:
        return self._layout

    @property
    def box(self):
        """(low, high) of a target observation: the anchors' box (layout.observation_box; the
        trajectories stay inside the domain)."""
        return observation_box(self._layout.anchors, self._layout.dimension)

    @property
    def num_muscles(self) -> int:
        return self._layout.num_muscles

    @property
    def period(self) -> float:
        return self._layout.control_period

    def upcoming(self, count: int) -> np.ndarray:
        """(count, 3): r_k, r_{k+1}, ... from the current step, the last target repeated."""
        idx = np.minimum(self._step + np.arange(count), self.num_steps)
        return self.targets[idx]

    def reset(self, trajectory=None, rng: np.random.Generator | None = None) -> TrackingStep:
        """Start following `trajectory` (Trajectory, spec string, or None: a random curve drawn
        with `rng`, default the task's)."""
        ref, targets = self._begin(trajectory, rng)
        sol = self.static.solve(targets[0])
        self.world.reset_state(sol.target)
        self.world.set_excitation(sol.excitation, validated=True)
        self.world.set_activation(sol.excitation)
        self._started(ref, targets)
        return self._result(0.0, sol.excitation)

    def trajectory_from_points(self, points, name: str = 'trajectory') -> Trajectory:
        """Points r_0, r_1, ... spaced at the control period (r_0 at t = 0) as a Trajectory this
        task may follow; TrajectoryError (a ValueError) for fewer than 2 points, a non-finite
        one, or one more than 2 mm outside the motion domain (off y = 0 in 2D)."""
        x = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if len(x) < 2:
            raise TrajectoryError(name, f'needs at least 2 points, got {len(x)}')
        if not np.all(np.isfinite(x)):
            raise TrajectoryError(name, 'has a non-finite coordinate')
        traj = Trajectory(self.period * np.arange(len(x)), x, name)
        check_domain(traj, self.domain)
        return traj

    def steer(self, point):
        """From r_{k+1} on, every target is `point` (a live target stream), with at least two
        targets left so that the episode does not end at the next step (it is truncated after
        its last target); the array grows by doubling, not by a copy per call."""
        k, targets = self._step, self.targets
        if len(targets) < k + 3:
            targets = np.vstack([targets, np.repeat(np.asarray(point, np.float64)[None],
                                                    max(len(targets), 16), axis=0)])
        targets[k + 1:] = point
        self.targets = targets

    def step(self, excitation) -> TrackingStep:
        """Hold `excitation` (N values, clipped to [0, 1]) for one period; score P at r_{k+1}."""
        u = self._advance(excitation)
        d = float(np.linalg.norm(self.world.position - self.targets[self._step]))
        return self._result(tracking_reward(d, self.reward_scale), u)

    def _result(self, reward: float, excitation) -> TrackingStep:
        p = self.world.position
        target = self.targets[self._step].copy()
        return TrackingStep(
            episode=self._episode, step=self._step, target=target, point_mass=p,
            distance=float(np.linalg.norm(p - target)), reward=reward, terminal=False,
            truncated=self._done, excitation=np.array(excitation, dtype=np.float64),
            muscle_force=self.world.muscle_forces(), sim_time=self.world.time,
            activation=self.world.activation, velocity=self.world.velocity,
            time=self._step * self.period)

    def close(self):
        self.world.close()


# --- Gymnasium ------------------------------------------------------------------------------
class TrackingEnv(gym.Env):
    """Gymnasium env of TrackingTask (module doc)."""

    metadata = {'render_modes': []}
    evaluation_metric = 'tracking'

    def __init__(self, layout='point2d_6', observation=DEFAULT_COMPONENTS,
                 lookahead: int = LOOKAHEAD, control_period: float = TRACK_PERIOD,
                 activation_dynamics=True, substep: float | None = None, reward_scale: float = REWARD_SCALE,
                 random_options: dict | None = None, render_mode=None):
        if render_mode is not None:
            raise ValueError('TrackingEnv has no render modes')
        self.render_mode = None
        observation, lookahead = check_components(observation, lookahead)  # before PyBullet
        self.task = TrackingTask(layout, control_period=control_period,
                                 activation_dynamics=activation_dynamics, substep=substep,
                                 reward_scale=reward_scale, random_options=random_options)
        self.layout = self.task.layout
        self._observe = TrackingObservation(self.layout, observation, lookahead)
        self.components, self.lookahead = self._observe.components, self._observe.lookahead
        self.observation_space = spaces.Box(self._observe.low, self._observe.high,
                                            dtype=np.float32)
        self.action_space = spaces.Box(0.0, 1.0, shape=(self.layout.num_muscles,),
                                       dtype=np.float32)

    @property
    def domain(self) -> MotionDomain:
        return self.task.domain

    def observation(self) -> np.ndarray:
        return self._observe(self.task)

    def relabel_path(self, infos) -> list:
        """Hindsight for the agent (naf_agent_node.episode): the observations of an episode's
        steps 0..K-1 with the path P took as the reference; infos: the reset's and each step's
        info, in order (tracking_obs.TrackingObservation.along_path)."""
        return self._observe.along_path([i['point_mass'] for i in infos],
                                        [i['velocity'] for i in infos],
                                        [i['activations'] for i in infos], self.task.period)

    def _info(self, r: TrackingStep) -> dict:
        return {'target': r.target, 'point_mass': r.point_mass, 'velocity': r.velocity,
                'distance': r.distance, 'activations': r.activation, 'excitation': r.excitation,
                'muscle_force': r.muscle_force, 'step': r.step, 'time': r.time}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        traj = (options or {}).get('trajectory')
        r = self.task.reset(traj if traj is not None else
                            self.task.random_trajectory(self.np_random))
        return self.observation(), self._info(r)

    def step(self, action):
        r = self.task.step(action)
        return self.observation(), float(r.reward), False, bool(r.truncated), self._info(r)

    def close(self):
        self.task.close()
