"""Gymnasium environments over MuscleTask: the same simulator in-process (no ROS).

Importing this module registers the paper's environments 'point2d_6', 'point2d_14',
'point2d_24' and 'point3d_8' (gymnasium.make('point2d_6')). Any other layout, by layout name or
YAML path: make_env('example_ellipse_10') or MuscleEnv(layout='/path/to/layout.yaml'), or for
gym.make / gym.make_vec its EnvSpec, layout_spec('/path/to/layout.yaml'). A layout name is looked
up in layout.layout_dirs() ($MUSCLE_NAF_LAYOUT_PATH first, then the shipped config/layouts).
It also registers the tracking environments 'point2d_6_track', ... (tracking.TrackingEnv: the
same layouts, 10 ms control, activation dynamics on).

Observation: the target position (x, y, z) in m, float32 (y = 0 in 2D); the observation space
is layout.observation_box: the anchors' bounding box, widened to hold every out-of-domain
target of the unseen-scenario test (layout.BEYOND_SCALE); in 2D its y range is [-h, h] (h:
half the box's largest side) although y is always 0, so that scaling observations by the space
never divides by zero. A target given through reset(options=...) outside that box (the task
accepts any finite target) is clipped in the observation only. MuscleEnv(...,
out_of_domain_share=s): that share of the sampled targets lies beyond the domain
(MuscleTask.sample_target), for training.
Action: the excitations, Box [0, 1]^N float32 (values outside are clipped by the task).
Reward, termination: task.reward; truncation at layout.max_episode_steps (not terminal).
info: point_mass (3,), distance (m), success (bool: the target was reached, the step is terminal),
is_success (the same flag under the key Stable-Baselines3 reads at an episode's end),
episode_index (counted from 0 at the last seeded reset, so that seeded runs are identical), step,
muscle_force (N,), episode_time (s). No key that Gymnasium's or SB3's wrappers reserve ('episode',
'final_info', 'final_obs', 'terminal_observation', ...) is used.

reset(seed=s) is reproducible: targets come from the env's np_random, and a seeded reset always
puts P back at rest even when the layout keeps P between episodes (reset_point_mass: false).
reset(options={'target': [x, y, z]}) fixes the target.
"""
from __future__ import annotations

import re

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.envs.registration import EnvSpec

from .layout import PAPER_ENVS, TRACK_SUFFIX, Layout, LayoutError, load_layout, \
    resolve_layout_path
from .task import MuscleTask, hindsight_observation


class MuscleEnv(gym.Env):
    metadata = {'render_modes': []}

    def __init__(self, layout: str | Layout = 'point2d_6', render_mode=None,
                 out_of_domain_share: float = 0.0, observe_reachable: bool = False,
                 **overrides):
        """observe_reachable: the observation is the point of the motion domain closest to
        the target (MuscleTask.reachable_target) instead of the target: the two differ only
        for a target beyond the domain; reward, success and info stay the target's."""
        if render_mode is not None:
            raise ValueError('MuscleEnv has no render modes; use the ROS node with RViz to view')
        self.render_mode = None
        lay = load_layout(layout, **overrides) if overrides or not isinstance(layout, Layout) \
            else layout
        self.task = MuscleTask(lay, out_of_domain_share=out_of_domain_share)
        self.observe_reachable = bool(observe_reachable)
        self.layout = lay
        n = lay.num_muscles
        lo, hi = self.task.box
        self.observation_space = spaces.Box(lo, hi, dtype=np.float32)
        self.action_space = spaces.Box(0.0, 1.0, shape=(n,), dtype=np.float32)
        self._first_episode = None

    @property
    def domain(self):
        return self.task.domain

    @property
    def success_threshold(self) -> float:
        return self.task.layout.success_threshold

    def set_success_threshold(self, value: float):
        """Change d_thres (m) from the next step on (curriculum); validated like the YAML."""
        self.task.set_success_threshold(value)
        self.layout = self.task.layout

    def relabel(self, info, goal=None, previous_point_mass=None):
        """(obs, reward, terminal) of the step that produced `info`, relabelled with another
        target (task.hindsight_observation): by default the achieved point-mass position, or
        `goal` (then previous_point_mass, P before the step, is needed). The hook the NAF
        trainer's hindsight replay looks for."""
        lay = self.task.layout
        box = (self.observation_space.low, self.observation_space.high)
        return hindsight_observation(box, info['point_mass'], info['step'], lay.success_threshold,
                                     lay.success_reward, lay.dimension, goal, previous_point_mass)

    def _obs(self, result):
        if result.step == 0:     # the target is constant within an episode
            seen = self.task.reachable_target if self.observe_reachable else result.target
            self._episode_obs = np.clip(seen, self.observation_space.low,
                                        self.observation_space.high).astype(np.float32)
        return self._episode_obs.copy()

    def _info(self, result):
        success = bool(result.terminal)
        return {'point_mass': result.point_mass, 'distance': result.distance,
                'success': success, 'is_success': success,
                'episode_index': result.episode - self._first_episode, 'step': result.step,
                'muscle_force': result.muscle_force,
                'episode_time': result.step * self.layout.control_period}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = options or {}
        target = options.get('target')
        beyond, sampled = False, target is None
        if sampled:
            target, beyond = self.task.sample_target(self.np_random)
        result = self.task.reset(target, reset_point_mass=True if seed is not None else None,
                                 beyond=beyond, sampled=sampled)
        if seed is not None or self._first_episode is None:
            self._first_episode = result.episode
        return self._obs(result), self._info(result)

    def step(self, action):
        result = self.task.step(action)
        return (self._obs(result), float(result.reward), bool(result.terminal),
                bool(result.truncated), self._info(result))

    def close(self):
        self.task.close()


def make_env(name_or_layout_path: str | Layout = 'point2d_6', **overrides) -> MuscleEnv:
    """A MuscleEnv for an env id (config/layouts/<id>.yaml), a layout YAML path or a Layout;
    overrides as in layout.load_layout (control_period, max_episode_steps, ...)."""
    return MuscleEnv(name_or_layout_path, **overrides)


ENTRY_POINT = 'muscle_sim_node.envs:MuscleEnv'


def layout_spec(name_or_path: str) -> EnvSpec | None:
    """The EnvSpec (for gym.make / gym.make_vec) of a layout YAML path or of a layout name
    found in layout.layout_dirs(); None when ``name_or_path`` is neither a path (no .yaml/.yml
    suffix, no path separator, no such file) nor a layout name there. A path that does not
    exist raises LayoutError; the file itself is read (and validated) when the env is made."""
    text = str(name_or_path)
    try:
        path = resolve_layout_path(text)
    except LayoutError as err:
        if err.field == '<name>':
            return None
        raise
    env_id = re.sub(r'[^\w.-]', '_', path.stem) or 'layout'
    return EnvSpec(id=env_id, entry_point=ENTRY_POINT, kwargs={'layout': str(path.resolve())})


TRACK_ENTRY_POINT = 'muscle_sim_node.tracking:TrackingEnv'


def register_envs():
    for name in PAPER_ENVS:
        if name not in gym.registry:
            gym.register(id=name, entry_point=ENTRY_POINT, kwargs={'layout': name})
        if name + TRACK_SUFFIX not in gym.registry:
            gym.register(id=name + TRACK_SUFFIX, entry_point=TRACK_ENTRY_POINT,
                         kwargs={'layout': name})


register_envs()

# Skeleton models (muscle_sim_node/skeleton, docs/SKELETON.md) register their ids too: arm2d_6.
from . import skeleton as _skeleton  # noqa: E402,F401

# The goal-conditioned view (HER, e.g. SB3's HerReplayBuffer): muscle_sim_node/goal_env.py.
from .goal_env import MuscleGoalEnv  # noqa: E402,F401
