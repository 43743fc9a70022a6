"""A goal-conditioned view of the reaching envs (hindsight experience replay, e.g. SB3's
HerReplayBuffer), ROS-free.

    import gymnasium as gym, muscle_sim_node.envs
    from muscle_sim_node.goal_env import MuscleGoalEnv
    env = MuscleGoalEnv(gym.make('point2d_6'))          # normalize=True: goals in [-1, 1]
    model = SAC('MultiInputPolicy', env, replay_buffer_class=HerReplayBuffer,
                replay_buffer_kwargs={'copy_info_dict': True})

Observation, a Dict of three (3,) float64 vectors (x, y, z; y = 0 in 2D):
  desired_goal   the target T (the task's own, not clipped)
  achieved_goal  the point mass position P (info['point_mass'])
  observation    P as well: the goal-free part of the state the env reports. It is not the
                 target (the plain env's observation), because HER rewrites desired_goal only:
                 a target kept in `observation` would contradict the relabelled goal.
A policy that reads `observation` or `achieved_goal` is closed-loop (it sees where P is); the
plain env's policy, and NAF's, see the target only: feed the policy desired_goal alone for
that (bench/bench_naf_paper.py --algo sac_her does). The spaces are the env's observation box
widened by its own size on every side (goals relabelled from P must lie in the space; nothing
is clipped); normalize=True maps each vector through the env's observation box to [-1, 1]
(the widened space to [-3, 3]), as NAF's obs_normalize does.

Reward: the env's own, task.reward through the env's relabel hook (MuscleEnv.relabel, the rule
the NAF trainer's hindsight uses): it depends on |P - G|, on |P_before - G| and on the step
index t (the 1/t term), plus omega within d_thres. So each step's info also carries
`previous_point_mass` (P before the step; P itself at reset) next to the env's `step`, and
compute_reward(achieved_goal, desired_goal, info) reads them: goals (3,) with one info dict ->
float; goals (n, 3) with n info dicts (a list or an object array, SB3's call) or one dict ->
(n,) float64. With HerReplayBuffer pass copy_info_dict=True (else it hands compute_reward empty
dicts, and it raises KeyError). compute_terminated says whether G was reached (the relabelled
step's terminal flag); SB3 does not call it: its relabelled transitions keep the real step's
done, and real terminations (success, truncation at max_episode_steps) come from the env's step,
which this wrapper passes through unchanged, reward included.

Needs an env with the reaching relabel hook (MuscleEnv, every layout env); the tracking envs
(`*_track`: the target moves, the goal is a path) raise TypeError.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

#: info key added by MuscleGoalEnv: P (m) before the step (at reset: P itself)
PREVIOUS_POINT_MASS = 'previous_point_mass'


class MuscleGoalEnv(gym.Wrapper, gym.utils.RecordConstructorArgs):
    def __init__(self, env: gym.Env, normalize: bool = False):
        gym.utils.RecordConstructorArgs.__init__(self, normalize=normalize)
        gym.Wrapper.__init__(self, env)
        base = env.unwrapped
        if not callable(getattr(base, 'relabel', None)) or not hasattr(base, 'task') \
                or getattr(base, 'relabel_path', None) is not None:
            raise TypeError(f'MuscleGoalEnv needs a reaching muscle env with a relabel(info, '
                            f'goal, previous_point_mass) hook, got {type(base).__name__}')
        self.normalize = bool(normalize)
        lo = np.asarray(base.observation_space.low, dtype=np.float64)
        hi = np.asarray(base.observation_space.high, dtype=np.float64)
        self._centre, self._half = 0.5 * (hi + lo), 0.5 * (hi - lo)
        # the box widened by its own size on every side: P never gets that far, and nothing
        # is clipped (relabelled goals are positions P reached)
        box = spaces.Box(self.from_env(self._centre - 3 * self._half),
                         self.from_env(self._centre + 3 * self._half), dtype=np.float64)
        self.observation_space = spaces.Dict(
            {'observation': box, 'achieved_goal': box, 'desired_goal': box})
        self._prev = None
        self._goal = None

    # --- coordinates ------------------------------------------------------------------------
    def to_env(self, v) -> np.ndarray:
        """Positions (..., 3) as this wrapper reports them -> metres."""
        v = np.asarray(v, dtype=np.float64)
        return self._centre + self._half * v if self.normalize else v

    def from_env(self, v) -> np.ndarray:
        """Positions (..., 3) in metres -> as this wrapper reports them."""
        v = np.asarray(v, dtype=np.float64)
        return (v - self._centre) / self._half if self.normalize else v.copy()

    def _obs(self, point_mass):
        p = self.from_env(point_mass)
        return {'observation': p.copy(), 'achieved_goal': p,
                'desired_goal': self.from_env(self._goal)}

    # --- gymnasium --------------------------------------------------------------------------
    def reset(self, *, seed=None, options=None):
        _, info = self.env.reset(seed=seed, options=options)
        self._goal = np.asarray(self.env.unwrapped.task.target, dtype=np.float64)
        info = dict(info)
        self._prev = np.array(info['point_mass'], dtype=np.float64)
        info[PREVIOUS_POINT_MASS] = self._prev.copy()
        return self._obs(self._prev), info

    def step(self, action):
        _, reward, terminated, truncated, info = self.env.step(action)
        info = dict(info)
        info[PREVIOUS_POINT_MASS] = self._prev
        self._prev = np.array(info['point_mass'], dtype=np.float64)
        return self._obs(self._prev), reward, terminated, truncated, info

    # --- goal-env API -----------------------------------------------------------------------
    def _relabel(self, achieved_goal, desired_goal, info):
        ag = self.to_env(achieved_goal)
        dg = self.to_env(desired_goal)
        single = ag.ndim == 1
        ag, dg = ag.reshape(-1, 3), dg.reshape(-1, 3)
        n = max(len(ag), len(dg))
        ag = np.broadcast_to(ag, (n, 3))
        dg = np.broadcast_to(dg, (n, 3))
        infos = [info] * n if isinstance(info, dict) else list(info)
        if len(infos) != n:
            raise ValueError(f'{n} goal pairs but {len(infos)} info dicts')
        relabel = self.env.unwrapped.relabel
        rewards, terminals = np.empty(n), np.empty(n, dtype=bool)
        for i, inf in enumerate(infos):
            _, rewards[i], terminals[i] = relabel(
                {'point_mass': ag[i], 'step': inf['step']}, goal=dg[i],
                previous_point_mass=inf[PREVIOUS_POINT_MASS])
        return single, rewards, terminals

    def compute_reward(self, achieved_goal, desired_goal, info):
        """The env's reward for the step that ended at achieved_goal, had desired_goal been
        the target (module doc)."""
        single, rewards, _ = self._relabel(achieved_goal, desired_goal, info)
        return float(rewards[0]) if single else rewards

    def compute_terminated(self, achieved_goal, desired_goal, info):
        """Whether that step would have ended the episode (desired_goal within d_thres)."""
        single, _, terminals = self._relabel(achieved_goal, desired_goal, info)
        return bool(terminals[0]) if single else terminals
