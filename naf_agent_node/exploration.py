"""Exploration noise and the schedules of training. ROS-free.

Ornstein-Uhlenbeck noise on mu's output (the paper's exploration), one state per stream, reset
at each episode's start; its sigma and Adam's learning rate follow linear schedules.
"""
from __future__ import annotations

import math

import numpy as np

from .config import AgentConfig


def linear(start: float, end: float, t: float, duration: float) -> float:
    """start -> end linearly over duration, then end."""
    return start + (end - start) * min(1.0, max(0.0, t / duration))


def ou_sigma(cfg: AgentConfig, env_steps: int) -> float:
    """OU sigma, annealed from ou_sigma_start to ou_sigma_end over ou_anneal_steps env steps."""
    return linear(cfg.ou_sigma_start, cfg.ou_sigma_end, env_steps, cfg.ou_anneal_steps)


def learning_rate(cfg: AgentConfig, updates: int) -> float:
    """lr, or (lr_end > 0) decayed linearly to lr_end over lr_decay_steps updates."""
    if cfg.lr_end <= 0:
        return cfg.lr
    return linear(cfg.lr, cfg.lr_end, updates, cfg.lr_decay_steps)


class OUNoise:
    """x <- x + theta (mu - x) dt + sigma sqrt(dt) N(0, 1), per stream; in units of the
    normalised action box (the agent scales it to the env's bounds)."""

    def __init__(self, cfg: AgentConfig, act_dim: int, rng: np.random.Generator):
        self.cfg, self.act_dim, self.rng = cfg, act_dim, rng
        self.states: dict[int, np.ndarray] = {}

    def state(self, stream: int) -> np.ndarray:
        x = self.states.get(stream)
        if x is None:
            x = self.states[stream] = np.zeros(self.act_dim, dtype=np.float64)
        return x

    def sample(self, stream: int, sigma: float) -> np.ndarray:
        c = self.cfg
        x = self.state(stream)
        x += c.ou_theta * (c.ou_mu - x) * c.ou_dt + \
            sigma * math.sqrt(c.ou_dt) * self.rng.standard_normal(self.act_dim)
        return x

    def reset(self, stream: int):
        self.state(stream)[:] = self.cfg.ou_mu
