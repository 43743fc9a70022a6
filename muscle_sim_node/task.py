"""The ROS-free episode logic (paper, section 3.2): the one reward function and MuscleTask.

MuscleTask is used unchanged by the Gymnasium environment (envs.py) and by the ROS node.

Episode: reset() starts episode e (counting from 0) at step 0 with a target T; every step()
holds the given excitations for exactly one control period (zero-order hold) and scores the move
of P with ``reward``. The episode ends when |P - T| <= d_thres (terminal, reward omega) or after
max_episode_steps steps (truncated, not terminal). Stepping a finished episode raises
EpisodeDoneError.

Point mass at a new episode (layout.reset_point_mass, default true): P is put back at its start
position (layout.initial_position, by default the zero-excitation rest point) with zero velocity
and zero excitation. Default true because (a) the paper says the state is reset, (b) a
Gymnasium reset(seed=...) must be reproducible on its own, which a carried-over P breaks, and
(c) the observation (the target only) then determines the episode's start. false reproduces the
authors' code, where only the target moved and P stayed where the last episode left it (with the
last excitation still held).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .domain import MotionDomain
from .layout import Layout, load_layout, observation_box
from .muscles import validate_excitation
from .physics import MuscleWorld


class EpisodeDoneError(RuntimeError):
    """step() called on an episode that is finished (terminal or truncated) or not started."""


#: Distance decreases smaller than this (m) are rounding drift, not progress (MuscleTask).
MIN_DECREASE = 1e-9

#: Steps after which an episode whose target was drawn beyond the domain is truncated. Such a
#: target is never reached: the point mass settles within ~10 steps, and the rest of a full
#: episode would fill the replay with copies of one settled step (hindsight copies included).
BEYOND_EPISODE_STEPS = 20


def reward(prev_distance: float, new_distance: float, step_index: int, threshold: float,
           success_reward: float, min_decrease: float = 0.0):
    """The paper's reward (eq. 6) for the move from prev_distance to new_distance (m).

    Returns (reward, terminal):
      new_distance <= threshold                      -> (success_reward, True)
      new_distance <  prev_distance - min_decrease   -> (1 / step_index, False)  t counts from 1
      otherwise (no decrease)                        -> (-1, False)

    MuscleTask passes min_decrease = MIN_DECREASE (1 nm) so that a point mass held still does
    not collect 1/t for floating-point drift of 1e-18 m; 0 is the paper's strict rule.
    """
    if step_index < 1:
        raise ValueError(f'step_index counts from 1, got {step_index}')
    if new_distance <= threshold:
        return float(success_reward), True
    if new_distance < prev_distance - min_decrease:
        return 1.0 / step_index, False
    return -1.0, False


def _xyz(v) -> tuple[float, float, float]:
    x, y, z = np.asarray(v, dtype=np.float64).reshape(3).tolist()
    return x, y, z


def hindsight_transition(point_mass, step_index: int, threshold: float, success_reward: float,
                         dimension: int = 3, goal=None, previous_point_mass=None):
    """A step that moved P from previous_point_mass to point_mass, relabelled with another
    target (hindsight experience replay, Andrychowicz et al. 2017): returns (target, reward,
    terminal), scored by ``reward`` like a real step.

    goal None ('final' strategy): the target is where P ended up, so the step is a success
    for any d_thres >= 0 and the previous position does not matter. goal given ('future'
    strategy: a position P reached later in the episode): the distances to it decide, and
    previous_point_mass is needed. Used by the learner during training only; the policy still
    sees nothing but the target."""
    # plain floats, not small numpy arrays: the trainer calls this up to 1 + k times per step
    px, py, pz = _xyz(point_mass)
    if dimension == 2:     # P moves in the plane y = 0; so do targets
        py = 0.0
    tx, ty, tz = (px, py, pz) if goal is None else _xyz(goal)
    if dimension == 2:
        ty = 0.0
    if goal is not None and previous_point_mass is None:
        raise ValueError('a relabelled goal needs previous_point_mass')
    new = math.sqrt((px - tx) ** 2 + (py - ty) ** 2 + (pz - tz) ** 2)
    prev = float('inf')
    if previous_point_mass is not None:
        qx, qy, qz = _xyz(previous_point_mass)
        prev = math.sqrt((qx - tx) ** 2 + (qy - ty) ** 2 + (qz - tz) ** 2)
    target = np.array((tx, ty, tz), dtype=np.float64)
    r, terminal = reward(prev, new, max(1, int(step_index)), threshold, success_reward,
                         MIN_DECREASE)
    return target, r, terminal


def hindsight_observation(box, point_mass, step_index: int, threshold: float,
                          success_reward: float, dimension: int = 3, goal=None,
                          previous_point_mass=None):
    """hindsight_transition with the target as the policy observes it: clipped to the
    observation box (low, high), float32 (the env's and the agent node's relabelling)."""
    target, r, terminal = hindsight_transition(point_mass, step_index, threshold, success_reward,
                                               dimension, goal, previous_point_mass)
    return np.clip(target, *box).astype(np.float32), r, terminal


@dataclass
class StepResult:
    """One observation of the task, after reset() (step 0) or after a step()."""

    episode: int
    step: int
    target: np.ndarray                 # (3,) m
    point_mass: np.ndarray             # (3,) m
    distance: float                    # |P - T|, m
    reward: float                      # 0 at step 0
    terminal: bool
    truncated: bool
    excitation: np.ndarray = field(default_factory=lambda: np.zeros(0))   # (N,), empty at step 0
    muscle_force: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (N,) tensions, N
    sim_time: float = 0.0              # simulated s since the task was created (all episodes)
    #: (N,) activations the forces used at the end of the step (the excitation when the layout
    #: has no activation_dynamics; zeros at a reset from rest)
    activation: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def done(self) -> bool:
        return self.terminal or self.truncated

    @property
    def success(self) -> bool:
        return self.terminal


class MuscleTask:
    """Episodes of point-to-point reaching on one layout (a Layout, an env id or a YAML path)."""

    def __init__(self, layout: Layout | str, seed: int | None = None,
                 out_of_domain_share: float = 0.0):
        """out_of_domain_share: the share of sampled targets that lie beyond the motion domain
        (MotionDomain.sample_beyond, inside the observation box), for training that meets the
        paper's unseen scenario; 0 (the paper's training distribution): all inside."""
        self._layout = load_layout(layout) if not isinstance(layout, Layout) else layout
        self.world = MuscleWorld(self._layout)
        self.domain = MotionDomain(self._layout, self.world.muscles)
        self.rng = np.random.default_rng(seed)
        share = float(out_of_domain_share)
        if not 0.0 <= share < 1.0:
            raise ValueError(f'out_of_domain_share must be in [0, 1), got {out_of_domain_share!r}')
        self.out_of_domain_share = share
        self.box = observation_box(self._layout.anchors, self._layout.dimension,
                                   self.domain.bounds)
        lay = self._layout
        self.start_position = (self.world.rest.copy() if lay.initial_position is None
                               else np.array(lay.initial_position, dtype=np.float64))
        self._episode = -1
        self._step = 0
        self._done = True
        self._started = False
        self._target = np.zeros(3)
        self._reachable: np.ndarray | None = None
        self._distance = float('nan')

    # --- properties -------------------------------------------------------------------------
    @property
    def layout(self) -> Layout:
        return self._layout

    @property
    def num_muscles(self) -> int:
        return self._layout.num_muscles

    @property
    def episode(self) -> int:
        """Current episode number (0 after the first reset; -1 before)."""
        return self._episode

    @property
    def step_index(self) -> int:
        """Steps taken in the current episode (0 right after reset)."""
        return self._step

    @property
    def done(self) -> bool:
        return self._done

    @property
    def target(self) -> np.ndarray:
        return self._target.copy()

    @property
    def reachable_target(self) -> np.ndarray:
        """The point of the motion domain closest to the episode's target: the target itself
        when it lies inside (MotionDomain.closest_reachable). Where P can settle nearest to a
        target beyond the domain; computed once per episode, on first use."""
        if self._reachable is None:
            self._reachable = self.domain.closest_reachable(self._target)
        return self._reachable.copy()

    def set_success_threshold(self, value: float):
        """Change d_thres (m) from the next step on (e.g. a curriculum that shrinks it)."""
        self._layout = self._layout.with_overrides(success_threshold=float(value))
        self.world.layout = self._layout
        self.domain.layout = self._layout

    # --- episode flow -----------------------------------------------------------------------
    def seed(self, seed: int | None):
        """Re-seed the target sampler."""
        self.rng = np.random.default_rng(seed)

    def sample_target(self, rng: np.random.Generator | None = None) -> tuple[np.ndarray, bool]:
        """(target, beyond): a target uniform over the domain or, with probability
        out_of_domain_share, beyond it (beyond True; the generator's stream is the paper's
        when the share is 0)."""
        rng = self.rng if rng is None else rng
        if self.out_of_domain_share and rng.random() < self.out_of_domain_share:
            return self.domain.sample_beyond(rng, self.box)[0], True
        return self.domain.sample(rng), False

    def reset(self, target: np.ndarray | None = None, *, reset_point_mass: bool | None = None,
              beyond: bool = False, sampled: bool = False) -> StepResult:
        """Start a new episode. target: (3,) m, or None to sample one (sample_target). Any
        finite target is accepted (also outside the domain: the out-of-domain test); in 2D its
        y is set to 0, the plane P moves in. beyond: the target came from sample_target's
        beyond-domain draw, so the episode is truncated after BEYOND_EPISODE_STEPS (a given
        target runs the layout's max_episode_steps). reset_point_mass overrides the layout's
        choice for this reset (None: layout.reset_point_mass; the very first episode always
        starts from rest). sampled: the target came from sample_target (so it is known to lie
        inside the domain unless beyond)."""
        if target is None:
            target, beyond = self.sample_target()
            sampled = True
        else:
            target = np.array(target, dtype=np.float64).reshape(-1)
            if target.shape != (3,) or not np.all(np.isfinite(target)):
                raise ValueError(f'target must be 3 finite numbers (x, y, z), got {target}')
            if self._layout.dimension == 2:
                target[1] = 0.0
        back = self._layout.reset_point_mass if reset_point_mass is None else reset_point_mass
        if back or not self._started:
            self.world.reset_state(self.start_position)
            self.world.set_excitation(np.zeros(self.num_muscles))
            if self.world.activation_dynamics is not None:
                self.world.set_activation(np.zeros(self.num_muscles))
        self._started = True
        self._episode += 1
        self._step = 0
        self._done = False
        self._target = target
        # a target sampled inside the domain is its own reachable point (no membership test)
        self._reachable = target.copy() if sampled and not beyond else None
        self._max_steps = min(self._layout.max_episode_steps, BEYOND_EPISODE_STEPS) if beyond \
            else self._layout.max_episode_steps
        p = self.world.position
        self._distance = float(np.linalg.norm(p - target))
        return StepResult(episode=self._episode, step=0, target=target.copy(), point_mass=p,
                          distance=self._distance, reward=0.0, terminal=False, truncated=False,
                          excitation=np.zeros(0), muscle_force=self.world.muscle_forces(),
                          sim_time=self.world.time, activation=self.world.activation)

    def step(self, excitation) -> StepResult:
        """Hold `excitation` (N values; validated, clipped to [0,1]) for one control period."""
        if not self._started:
            raise EpisodeDoneError('no episode: call reset() first')
        if self._done:
            raise EpisodeDoneError(f'episode {self._episode} is finished (step {self._step}); '
                                   f'call reset() to start the next one')
        a = validate_excitation(excitation, self.num_muscles)
        self.world.set_excitation(a, validated=True)
        self.world.advance()
        self._step += 1
        p = self.world.position
        new = float(np.linalg.norm(p - self._target))
        lay = self._layout
        r, terminal = reward(self._distance, new, self._step, lay.success_threshold,
                             lay.success_reward, MIN_DECREASE)
        truncated = (not terminal) and self._step >= self._max_steps
        self._distance = new
        self._done = terminal or truncated
        return StepResult(episode=self._episode, step=self._step, target=self._target.copy(),
                          point_mass=p, distance=new, reward=r, terminal=terminal,
                          truncated=truncated, excitation=a,
                          muscle_force=self.world.muscle_forces(), sim_time=self.world.time,
                          activation=self.world.activation)

    def close(self):
        self.world.close()
