"""Gymnasium env helpers shared by train/evaluate/bench: creation, threshold hook, units."""
from __future__ import annotations

import importlib

import numpy as np


class EnvError(ValueError):
    """An env id that cannot be made or an env the agent cannot drive."""


def register_project_envs() -> bool:
    """Import muscle_sim_node.envs (registers point2d_6, ... ); False if it is not there."""
    try:
        importlib.import_module('muscle_sim_node.envs')
        return True
    except ImportError:
        return False


def make_env(env_id: str, **kwargs):
    import gymnasium as gym
    register_project_envs()
    try:
        env = gym.make(env_id, **kwargs)
    except Exception as e:  # noqa: BLE001 - gym raises many kinds for a bad id
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise EnvError(f'cannot make env {env_id!r}: {msg}') from None
    check_env_spaces(env, env_id)
    return env


def check_env_spaces(env, env_id: str = 'env'):
    from gymnasium import spaces
    if not isinstance(env.action_space, spaces.Box) or len(env.action_space.shape) != 1:
        raise EnvError(f'{env_id}: action space {env.action_space} is not a 1-D Box')
    if not isinstance(env.observation_space, spaces.Box) or len(env.observation_space.shape) != 1:
        raise EnvError(f'{env_id}: observation space {env.observation_space} is not a 1-D Box')
    lo, hi = env.action_space.low, env.action_space.high
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise EnvError(f'{env_id}: action space must be bounded')


def env_dims(env):
    return (int(env.observation_space.shape[0]), int(env.action_space.shape[0]),
            env.action_space.low.astype(np.float32), env.action_space.high.astype(np.float32))


# ---- d_thres curriculum hook: the agent decides, the env applies ----
def get_success_threshold(env) -> float | None:
    u = env.unwrapped
    for name in ('success_threshold', 'd_thres'):
        v = getattr(u, name, None)
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            return float(v)
    layout = getattr(u, 'layout', None)
    v = getattr(layout, 'success_threshold', None)
    return float(v) if isinstance(v, (int, float)) else None


def set_success_threshold(env, value: float) -> bool:
    """Apply a success threshold to the env; False if the env has no such knob."""
    u = env.unwrapped
    setter = getattr(u, 'set_success_threshold', None)
    if callable(setter):
        setter(float(value))
        return True
    for name in ('success_threshold', 'd_thres'):
        if isinstance(getattr(u, name, None), (int, float)):
            setattr(u, name, float(value))
            return True
    return False


def distance_unit(env) -> tuple[str, float]:
    """(label, factor) to display distances: our envs are in metres -> mm."""
    if getattr(env.unwrapped, 'layout', None) is not None:
        return 'mm', 1000.0
    return 'env units', 1.0


def anchors_of(env):
    layout = getattr(env.unwrapped, 'layout', None)
    a = getattr(layout, 'anchors', None)
    return None if a is None else np.asarray(a, dtype=np.float64)
