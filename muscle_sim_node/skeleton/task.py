"""Reaching with a skeleton model: hand targets, the paper's reward, success. No ROS.

Episode: reset() puts the arm at its start posture (model.initial_posture, or the zero-
excitation rest posture) with zero joint velocities, zero excitation and zero activation, and
picks a target; every step() holds the excitations for one control period and scores the
hand's move with muscle_sim_node.task.reward (the same function MuscleTask uses, with its
MIN_DECREASE): terminal with success_reward when |hand - target| <= success_threshold,
truncated after max_episode_steps. The arm is reset at every episode (the point-mass envs'
default), so the target alone determines an episode's start: the observation is the target.

Targets: the hand at joint angles drawn uniformly from the model's workspace ranges (so every
target is reachable, inside the joint limits, and held by the static-optimisation baseline);
not uniform in Cartesian space. In a planar model targets have y = 0.
"""
from __future__ import annotations

import numpy as np

from ..layout import observation_box
from ..muscles import validate_excitation
from ..task import MIN_DECREASE, EpisodeDoneError, StepResult, reward
from .model import Model, load_model
from .world import SkeletonWorld


def workspace_hands(model: Model, world: SkeletonWorld, per_joint: int = 25) -> np.ndarray:
    """Hand positions (K, 3) on a grid of the workspace's joint ranges."""
    axes = [np.linspace(lo, hi, per_joint) for lo, hi in model.workspace]
    grid = np.stack(np.meshgrid(*axes, indexing='ij'), -1).reshape(-1, model.num_joints)
    return np.array([world.kin.hand(q) for q in grid])


class ArmTask:
    """Episodes of reaching on one skeleton model (a Model, a model name or a YAML path)."""

    def __init__(self, model: Model | str, seed: int | None = None):
        self._model = load_model(model) if not isinstance(model, Model) else model
        self.world = SkeletonWorld(self._model)
        self.rng = np.random.default_rng(seed)
        self.start_posture = self.world.start_posture()
        #: observation bounds (low, high) float32: the workspace's hand bounding box
        #: (layout.observation_box: y range [-h, h] in a planar model)
        self.box = observation_box(workspace_hands(self._model, self.world),
                                   self._model.dimension)
        self._episode, self._step, self._done, self._started = -1, 0, True, False
        self._target = np.zeros(3)
        self._distance = float('nan')

    @property
    def model(self) -> Model:
        return self._model

    @property
    def num_muscles(self) -> int:
        return self._model.num_muscles

    @property
    def episode(self) -> int:
        return self._episode

    @property
    def step_index(self) -> int:
        return self._step

    @property
    def done(self) -> bool:
        return self._done

    @property
    def target(self) -> np.ndarray:
        return self._target.copy()

    def set_success_threshold(self, value: float):
        """Change d_thres (m) from the next step on (validated like the YAML)."""
        self._model = self._model.with_overrides(success_threshold=float(value))

    def seed(self, seed: int | None):
        self.rng = np.random.default_rng(seed)

    def sample_target(self, rng: np.random.Generator | None = None) -> np.ndarray:
        rng = self.rng if rng is None else rng
        ws = self._model.workspace
        return self.world.kin.hand(rng.uniform(ws[:, 0], ws[:, 1]))

    def _result(self, r=0.0, terminal=False, truncated=False, excitation=None) -> StepResult:
        q, hand, tension = self._observed
        res = StepResult(episode=self._episode, step=self._step, target=self._target.copy(),
                         point_mass=hand, distance=self._distance, reward=r,
                         terminal=terminal, truncated=truncated,
                         excitation=np.zeros(0) if excitation is None else excitation,
                         muscle_force=tension, sim_time=self.world.time,
                         activation=self.world.activation)
        #: the joint angles (rad) of this result (ArmEnv's info['joint_angles'])
        self.joint_angles = q
        return res

    def reset(self, target=None) -> StepResult:
        """Start an episode; target (3,) m or None (sampled). Any finite target is accepted
        (in a planar model its y is set to 0)."""
        if target is None:
            target = self.sample_target()
        target = np.array(target, dtype=np.float64).reshape(-1)
        if target.shape != (3,) or not np.all(np.isfinite(target)):
            raise ValueError(f'target must be 3 finite numbers (x, y, z), got {target}')
        if self._model.dimension == 2:
            target[1] = 0.0
        w = self.world
        w.reset_state(self.start_posture)
        w.set_excitation(np.zeros(self.num_muscles), validated=True)
        if w.activation_dynamics is not None:
            w.set_activation(np.zeros(self.num_muscles))
        self._started, self._done = True, False
        self._episode += 1
        self._step = 0
        self._target = target
        self._observed = w.observe()
        self._distance = float(np.linalg.norm(self._observed[1] - target))
        return self._result()

    def step(self, excitation) -> StepResult:
        """Hold `excitation` (validated, clipped to [0, 1]) for one control period."""
        if not self._started:
            raise EpisodeDoneError('no episode: call reset() first')
        if self._done:
            raise EpisodeDoneError(f'episode {self._episode} is finished (step {self._step}); '
                                   f'call reset() to start the next one')
        a = validate_excitation(excitation, self.num_muscles)
        self.world.set_excitation(a, validated=True)
        self.world.advance()
        self._step += 1
        self._observed = self.world.observe()
        new = float(np.linalg.norm(self._observed[1] - self._target))
        m = self._model
        r, terminal = reward(self._distance, new, self._step, m.success_threshold,
                             m.success_reward, MIN_DECREASE)
        truncated = (not terminal) and self._step >= m.max_episode_steps
        self._distance = new
        self._done = terminal or truncated
        return self._result(r, terminal, truncated, a)

    def close(self):
        self.world.close()
