"""Skeleton models: rigid bodies, revolute joints and muscles as paths over the bones
(config/models/*.yaml), simulated in PyBullet; no ROS. docs/SKELETON.md describes the format.

Importing this package registers the Gymnasium env ids of the shipped models (``arm2d_6``).
"""
from .model import Model, ModelError, available_models, load_model  # noqa: F401

_ENV_MODELS = ('arm2d_6',)
ENTRY_POINT = 'muscle_sim_node.skeleton.env:ArmEnv'


def register_envs():
    """Register the shipped models' env ids (gymnasium.make('arm2d_6'))."""
    import gymnasium as gym
    for name in _ENV_MODELS:
        if name not in gym.registry:
            gym.register(id=name, entry_point=ENTRY_POINT, kwargs={'model': name})


register_envs()
