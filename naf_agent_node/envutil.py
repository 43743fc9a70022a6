"""Gymnasium env helpers shared by train/evaluate/bench: creation (env ids, layout paths and
names: make_env; the env an agent config observes: make_agent_env, and the config an env
takes by default: default_config_for), threshold hook, units."""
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


def env_spec(name: str):
    """What ``name`` stands for, for gym.make / gym.make_vec: a registered Gymnasium id (ours,
    another package's, or 'module:Id-v0') as it is, else the EnvSpec of a layout YAML path or of
    a layout name on $MUSCLE_NAF_LAYOUT_PATH or in config/layouts (muscle_sim_node.envs.
    layout_spec). Raises EnvError for a .yaml/.yml path that does not exist."""
    import gymnasium as gym
    if not register_project_envs() or name in gym.registry:
        return name
    from muscle_sim_node.envs import layout_spec
    from muscle_sim_node.layout import LayoutError
    try:
        return layout_spec(name) or name
    except LayoutError as e:
        if name.endswith(('.yaml', '.yml')):
            raise EnvError(f'cannot make env {name!r}: {e}') from None
        return name     # e.g. 'ns/Id-v0' of a namespace not registered: gym.make says so


def make_env(name: str, **kwargs):
    """The env for an env id, a layout YAML path or a layout name (env_spec), made with
    gym.make(..., **kwargs) and checked to be drivable by the agent (1-D Box spaces, bounded
    actions). Any failure (unknown id, missing or broken layout file, the env's own error)
    raises EnvError with a one-line message."""
    import gymnasium as gym
    spec = env_spec(name)
    try:
        env = gym.make(spec, **kwargs)
    except Exception as e:  # noqa: BLE001 - gym raises many kinds for a bad id
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        if isinstance(spec, str) and name not in gym.registry and register_project_envs():
            from muscle_sim_node.layout import layout_dirs
            msg += (f' (nor a layout YAML file or a layout name in '
                    f'{[str(d) for d in layout_dirs()]})')
        raise EnvError(f'cannot make env {name!r}: {msg}') from None
    check_env_spaces(env, name)
    return env


def is_tracking_env(env) -> bool:
    """The env is a tracking env (muscle_sim_node.tracking.TrackingEnv, ids <layout>_track)."""
    return getattr(env.unwrapped, 'evaluation_metric', None) == 'tracking'


def default_config_for(name: str):
    """The agent config an env takes when the user names none: config/agent_track.yaml for a
    tracking env id (a point-mass layout's, muscle_sim_node.layout.tracking_base, or a
    skeleton model's, muscle_sim_node.skeleton.TRACK_ENV_IDS), None (config/agent.yaml) for
    any other."""
    from muscle_sim_node.layout import tracking_base
    from muscle_sim_node.skeleton import TRACK_ENV_IDS
    from .config import TRACK_CONFIG_PATH
    tracking = tracking_base(name) is not None or name in TRACK_ENV_IDS
    return TRACK_CONFIG_PATH if tracking else None


def make_agent_env(name: str, cfg, training: bool = False, **kwargs):
    """make_env(name) for an agent with config cfg: a tracking env observes cfg.observation
    with cfg.lookahead (muscle_sim_node.tracking_obs); any other env observes what it observes
    (ours: the target), so a config with another observation is refused (EnvError). With
    ``training``, a reaching env of ours draws cfg.out_of_domain_share of its targets beyond
    its motion domain (an evaluation env never does); with cfg.observe_reachable it observes
    the point of its domain closest to the target (envs without a motion domain: their own
    observation)."""
    env = make_env(name, **kwargs)
    if is_tracking_env(env):
        u = env.unwrapped
        if (tuple(cfg.observation), cfg.lookahead) == (u.components, u.lookahead):
            return env
        env.close()
        return make_env(name, observation=list(cfg.observation), lookahead=cfg.lookahead,
                        **kwargs)
    if list(cfg.observation) != ['target']:
        env.close()
        raise EnvError(f'observation={list(cfg.observation)}: {name!r} is a reaching env, which '
                       f'observes the target only (observation components are for tracking '
                       f'envs, <layout>_track)')
    share = float(getattr(cfg, 'out_of_domain_share', 0.0)) if training else 0.0
    task = getattr(env.unwrapped, 'task', None)
    has_domain = hasattr(task, 'reachable_target')     # a point-mass layout env of ours
    if share and not has_domain:
        env.close()
        raise EnvError(f'out_of_domain_share={share}: {name!r} has no motion domain to draw '
                       f'targets beyond (a point-mass layout env of muscle_sim_node has); '
                       f'--set out_of_domain_share=0')
    extra = {}
    if share:
        extra['out_of_domain_share'] = share
    if has_domain and getattr(cfg, 'observe_reachable', False):
        extra['observe_reachable'] = True
    if extra:
        env.close()
        env = make_env(name, **extra, **kwargs)
    return env


def env_label(env, name: str) -> str:
    """A short file-name-safe label for an env made from ``name`` (its spec id)."""
    import re
    spec = getattr(env, 'spec', None)
    return re.sub(r'[^\w.-]', '_', spec.id if spec is not None else name)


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
try:
    import gymnasium as _gym

    class SuccessThresholdWrapper(_gym.Wrapper):
        """Applies a (changing) success threshold d_thres to an env that reports
        ``info['distance']``: distance <= d_thres -> reward ``success_reward``, terminal,
        ``info['success'] = info['is_success'] = True``. The wrapped env must be made with a
        threshold <= any value used here (e.g. ``gym.make('point2d_6', success_threshold=1e-9)``):
        the paper's reward (eq. 6) only differs between thresholds in its success branch, so
        every other step's reward is the inner env's own.
        """

        def __init__(self, env, success_threshold: float, success_reward: float = 5.0):
            super().__init__(env)
            self.success_threshold = float(success_threshold)
            self.success_reward = float(success_reward)

        def set_success_threshold(self, value: float):
            self.success_threshold = float(value)

        def step(self, action):
            obs, r, term, trunc, info = self.env.step(action)
            if 'distance' in info and float(info['distance']) <= self.success_threshold:
                r, term, trunc = self.success_reward, True, False
                info = dict(info, success=True, is_success=True)
            return obs, r, term, trunc, info
except ImportError:  # pragma: no cover
    SuccessThresholdWrapper = None


def make_curriculum_env(env_id: str, cfg=None):
    """An env whose success threshold the trainer can move (d_thres curriculum).

    Envs with their own ``set_success_threshold`` (ours: MuscleEnv) are returned as they are:
    the env applies the threshold from the next step on. Others that report
    ``info['distance']`` get our SuccessThresholdWrapper (their own threshold disabled with
    ``success_threshold=1e-12`` at creation).
    """
    base = make_env(env_id) if cfg is None else make_agent_env(env_id, cfg, training=True)
    if callable(getattr(base.unwrapped, 'set_success_threshold', None)):
        return base
    thr = get_success_threshold(base)
    layout = getattr(base.unwrapped, 'layout', None)
    omega = float(getattr(layout, 'success_reward', 5.0))
    base.close()
    if thr is None:
        raise EnvError(f'{env_id}: no success_threshold to start a curriculum from')
    inner = make_env(env_id, success_threshold=1e-12)
    return SuccessThresholdWrapper(inner, thr, omega)


def get_success_threshold(env) -> float | None:
    if SuccessThresholdWrapper is not None and isinstance(env, SuccessThresholdWrapper):
        return env.success_threshold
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
    if callable(getattr(env, 'set_success_threshold', None)):
        env.set_success_threshold(float(value))
        return True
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
    """(label, factor) to display distances: our envs (point-mass layouts, skeleton models)
    are in metres -> mm."""
    if type(env.unwrapped).__module__.startswith('muscle_sim_node.'):
        return 'mm', 1000.0
    return 'env units', 1.0


def anchors_of(env):
    layout = getattr(env.unwrapped, 'layout', None)
    a = getattr(layout, 'anchors', None)
    return None if a is None else np.asarray(a, dtype=np.float64)
