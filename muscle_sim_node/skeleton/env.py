"""Gymnasium environment of a skeleton model: reach a hand target with muscle excitations.

gymnasium.make('arm2d_6') (registered when muscle_sim_node.skeleton or muscle_sim_node.envs is
imported), or ArmEnv(model='<name or YAML path>').

Observation: the target (x, y, z) in m, frame world, float32 (y = 0 in a planar model); the
space is the hand's bounding box over the workspace (task.ArmTask.box; in 2D its y range is
[-h, h] so that scaling by it never divides by zero); a target outside it (reset(options=
{'target': ...})) is clipped in the observation only. The arm is reset to its start posture
every episode, so the target is all the policy needs.
Action: excitations, Box [0, 1]^N float32 (values outside are clipped).
Reward and termination: muscle_sim_node.task.reward (the paper's), success when the hand is
within success_threshold (arm2d_6: 5 mm); truncation at max_episode_steps.
info: point_mass (the hand (3,), under the key the point-mass envs and the trainer use), hand
(the same), distance (m), success, is_success, episode_index (from the last seeded reset), step,
muscle_force (N,) tensions N, joint_angles (nq,) rad, episode_time (s).
reset(seed=s) is reproducible (targets from the env's np_random; the arm always starts from
the same posture at rest).
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ..task import hindsight_observation
from .model import Model, load_model
from .task import ArmTask


class ArmEnv(gym.Env):
    metadata = {'render_modes': []}

    def __init__(self, model: str | Model = 'arm2d_6', render_mode=None, **overrides):
        if render_mode is not None:
            raise ValueError('ArmEnv has no render modes')
        self.render_mode = None
        mod = load_model(model, **overrides) if overrides or not isinstance(model, Model) \
            else model
        self.task = ArmTask(mod)
        # the attribute is 'model', not 'layout': tools that find a 'layout' treat the env
        # as a point-mass env (anchors, motion domain)
        self.model = mod
        lo, hi = self.task.box
        self.observation_space = spaces.Box(lo, hi, dtype=np.float32)
        self.action_space = spaces.Box(0.0, 1.0, shape=(mod.num_muscles,), dtype=np.float32)
        self._first_episode = None
        self._episode_obs = None

    @property
    def success_threshold(self) -> float:
        return self.task.model.success_threshold

    def set_success_threshold(self, value: float):
        """Change d_thres (m) from the next step on (curriculum)."""
        self.task.set_success_threshold(value)
        self.model = self.task.model

    def relabel(self, info, goal=None, previous_point_mass=None):
        """(obs, reward, terminal) of the step that produced `info`, relabelled with the hand's
        achieved position (or `goal`, then previous_point_mass is the hand before the step):
        task.hindsight_observation, the hook the NAF trainer's hindsight replay uses."""
        m = self.task.model
        box = (self.observation_space.low, self.observation_space.high)
        return hindsight_observation(box, info['point_mass'], info['step'], m.success_threshold,
                                     m.success_reward, m.dimension, goal, previous_point_mass)

    def _obs(self, result):
        if result.step == 0:
            self._episode_obs = np.clip(result.target, self.observation_space.low,
                                        self.observation_space.high).astype(np.float32)
        return self._episode_obs.copy()

    def _info(self, result):
        success = bool(result.terminal)
        return {'point_mass': result.point_mass, 'hand': result.point_mass.copy(),
                'distance': result.distance, 'success': success, 'is_success': success,
                'episode_index': result.episode - self._first_episode, 'step': result.step,
                'muscle_force': result.muscle_force,
                'joint_angles': self.task.joint_angles.copy(),
                'episode_time': result.step * self.task.model.control_period}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        target = (options or {}).get('target')
        if target is None:
            target = self.task.sample_target(self.np_random)
        result = self.task.reset(target)
        if seed is not None or self._first_episode is None:
            self._first_episode = result.episode
        return self._obs(result), self._info(result)

    def step(self, action):
        result = self.task.step(action)
        return (self._obs(result), float(result.reward), bool(result.terminal),
                bool(result.truncated), self._info(result))

    def close(self):
        self.task.close()
