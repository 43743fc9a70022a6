"""Hindsight relabelling, 'future' strategy (Andrychowicz et al. 2017), ROS-free.

The 'final' copy of a step (its own end position as the target) is stored right after the
step. The 'future' copies need positions reached later, so a FutureRelabeller keeps one
episode's steps and, at the episode's end, relabels each step t with k positions P_j reached
at steps j > t. The env's rule scores them (MuscleEnv.relabel / task.hindsight_observation):
near misses get the paper's -1 or 1/t, hits its omega. Used by the in-process trainer and the
agent node alike.
"""
from __future__ import annotations

import numpy as np


class FutureRelabeller:
    def __init__(self, k: int, seed: int = 0):
        self.k = int(k)
        self.seed = int(seed)
        self.steps: list[tuple] = []     # (action, P before, P after, step index)

    def add(self, action, previous_point_mass, point_mass, step_index: int):
        if self.k:
            self.steps.append((np.array(action, dtype=np.float32),
                               np.array(previous_point_mass, dtype=np.float64),
                               np.array(point_mass, dtype=np.float64), int(step_index)))

    def clear(self):
        self.steps.clear()

    def relabelled(self, relabel, episode: int):
        """Yield (obs, action, reward, terminal) copies; relabel(point_mass, step, goal,
        previous_point_mass) -> (obs, reward, terminal). Deterministic per (seed, episode).
        Clears the episode."""
        steps, n = self.steps, len(self.steps)
        if n < 2:      # no later positions (a one-step episode); skip making the generator
            self.clear()
            return
        rng = np.random.default_rng([self.seed, 2, int(episode)])
        for t in range(n - 1):
            action, prev, p, step = steps[t]
            for j in rng.integers(t + 1, n, size=self.k):
                obs, r, terminal = relabel(p, step, steps[j][2], prev)
                yield obs, action, r, terminal
        self.clear()
