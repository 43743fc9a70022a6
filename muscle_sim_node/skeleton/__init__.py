"""Skeleton models: rigid bodies, revolute joints and muscles as paths over the bones
(config/models/*.yaml), simulated in PyBullet; no ROS. docs/SKELETON.md describes the format.

Importing this package registers the Gymnasium env ids of the shipped models: ``arm2d_6``
(reaching, env.py) and ``arm2d_6_track`` (the hand follows a trajectory, tracking.py).
"""
from .model import Model, ModelError, available_models, load_model  # noqa: F401

_ENV_MODELS = ('arm2d_6',)
ENTRY_POINT = 'muscle_sim_node.skeleton.env:ArmEnv'
TRACK_ENTRY_POINT = 'muscle_sim_node.skeleton.tracking:ArmTrackingEnv'
#: The tracking env ids of skeleton models ('<model>_track').
TRACK_ENV_IDS = tuple(f'{name}_track' for name in _ENV_MODELS)


def register_envs():
    """Register the shipped models' env ids (gymnasium.make('arm2d_6'))."""
    import gymnasium as gym
    for name in _ENV_MODELS:
        if name not in gym.registry:
            gym.register(id=name, entry_point=ENTRY_POINT, kwargs={'model': name})
        if f'{name}_track' not in gym.registry:
            gym.register(id=f'{name}_track', entry_point=TRACK_ENTRY_POINT,
                         kwargs={'model': name})


register_envs()
