"""All NAF hyper-parameters in one dataclass, loaded from ``config/agent.yaml``.

The YAML file may be flat (``lr: 0.01``) or grouped in sections (``optim: {lr: 0.01}``):
one level of sections is flattened, so every key must be unique across sections. Command
line overrides are ``key=value`` strings (``--set lr=0.001 --set hidden_mu=[64,64]``),
parsed with YAML and checked against the field's type. Unknown keys, wrong types and values
out of range raise :class:`ConfigError` with a one-line message naming the key.

The same file is read by the in-process trainer (``python -m naf_agent_node.train``) and by
the ROS agent node. No ROS imports here.
"""
from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import typing
from dataclasses import dataclass, field
from typing import Any, Iterable

import yaml

DEFAULT_CONFIG_PATH = pathlib.Path(__file__).resolve().parent.parent / 'config' / 'agent.yaml'
#: The shipped config of tracking envs (<layout>_track), chosen by the env (envutil).
TRACK_CONFIG_PATH = DEFAULT_CONFIG_PATH.with_name('agent_track.yaml')


class ConfigError(ValueError):
    """A configuration file or override that cannot be used (message says which key and why)."""


@dataclass
class AgentConfig:
    # --- networks (paper, section 3) ---
    hidden_mu: list[int] = field(default_factory=lambda: [32, 32])
    hidden_v: list[int] = field(default_factory=lambda: [32, 32])
    hidden_l: list[int] = field(default_factory=lambda: [32, 32])
    mu_slope: float = 0.1            # m in 1/(1+exp(-m x)), 0 < m
    l_diag: str = 'softplus'         # 'softplus' or 'exp' for L's (strictly positive) diagonal
    l_diag_eps: float = 1e-4         # added to the diagonal
    obs_normalize: bool = True       # map the observation box's bounds to [-1, 1] (unbounded
                                     # dims unchanged) before any network sees an observation
    # --- learning ---
    lr: float = 0.01
    lr_end: float = 0.0              # > 0: decay lr linearly to lr_end over lr_decay_steps updates
    lr_decay_steps: int = 100000
    adam_eps: float = 1e-8
    gamma: float = 0.99
    batch_size: int = 32
    warmup_steps: int = 200
    hindsight_bc: float = 0.0        # > 0: weight of a behaviour-cloning term on mu, fitted to
                                     # (achieved position, action) pairs (needs hindsight)
    hindsight_model: float = 0.0     # > 0: weight of a 'distal teacher' term on mu: a forward
                                     # model f(a) -> achieved observation is fitted to the same
                                     # pairs, and mu is pulled to minimise ||f(mu(s)) - s||^2 on
                                     # the pairs' and the replay batch's observations
    hidden_model: list[int] = field(default_factory=lambda: [128, 128])   # f's hidden layers
    hindsight_model_edge: int = 0    # > 0 (with hindsight_model): the distal teacher also on
                                     # this many targets per update that f predicts for
                                     # excitations drawn at the action box's faces (the
                                     # domain's edge; objective.py)
    hindsight_model_edge_bound: float = 0.9   # each such excitation at 0 or 1 with this
                                     # probability, else uniform in between
    backward: str = 'autograd'       # 'autograd': the objective's specification differentiated
                                     # by autograd (reference) | 'cpp': the same gradients by
                                     # hand in C++, GIL released (built on first use; falls
                                     # back to 'autograd' with a warning)
    hindsight: bool = False          # also store each step relabelled with the achieved position
                                     # as the target (needs an env relabel(info) hook)
    hindsight_future: int = 0        # and k more copies per step, relabelled with positions P
                                     # reached later in the episode (HER 'future'), at its end
    # --- replay (dual buffer) ---
    buffer_capacity: int = 50000
    episode_buffer_capacity: int = 5000
    # --- exploration: Ornstein-Uhlenbeck on mu's output ---
    ou_theta: float = 0.35
    ou_mu: float = 0.0
    ou_sigma_start: float = 0.35
    ou_sigma_end: float = 0.05
    ou_anneal_steps: int = 100000
    ou_dt: float = 0.1
    # --- d_thres curriculum (paper, discussion) ---
    curriculum: bool = False
    curriculum_initial_threshold: float = 0.0   # 0 = take the env's own threshold
    curriculum_window: int = 100                # episodes looked at
    curriculum_success_rate: float = 0.9        # shrink when the window's rate reaches this
    curriculum_factor: float = 0.8              # new threshold = old * factor
    curriculum_min_threshold: float = 0.0       # floor (0 = none; env units)
    # --- training targets ---
    out_of_domain_share: float = 0.0  # share of training episodes (a reaching env of ours)
                                     # whose target lies beyond the motion domain (the paper's
                                     # unseen scenario; MuscleTask.sample_target); 0: all inside
    observe_reachable: bool = False  # a reaching env of ours (and the ROS agent node) shows the
                                     # agent the point of the motion domain closest to the
                                     # target (MuscleTask.reachable_target): the target itself
                                     # inside the domain; envs without a domain: unchanged
    # --- observation ---
    observation: list[str] = field(default_factory=lambda: ['target'])  # what the agent
                                     # observes in a tracking env (muscle_sim_node.tracking_obs
                                     # components); reaching envs observe the target only
    lookahead: int = 5               # targets ahead of the current one ('targets', 'errors')
    # --- bookkeeping ---
    checkpoint_interval: int = 10000            # env steps between periodic checkpoints
    checkpoint_buffer: bool = True              # store the back buffer in checkpoints
    pipeline: bool = False           # in-process trainer: start each update before the env step
                                     # (update_begin/end; same results; with backward='cpp' it
                                     # runs on the other core meanwhile)
    num_threads: int = 1                        # torch.set_num_threads
    flush_denormal: bool = True                 # flush-to-zero CPU mode during updates
    log_interval: int = 250                     # env steps between progress-bar refreshes

    # ------------------------------------------------------------------
    def validate(self) -> 'AgentConfig':
        def need(cond: bool, key: str, why: str):
            if not cond:
                raise ConfigError(f'{key}={getattr(self, key)!r}: {why}')

        for key in FIELD_TYPES:
            v = getattr(self, key)
            if isinstance(v, float) and not math.isfinite(v):
                raise ConfigError(f'{key}={v!r}: must be finite')

        for key in ('hidden_mu', 'hidden_v', 'hidden_l', 'hidden_model'):
            v = getattr(self, key)
            need(isinstance(v, list) and len(v) >= 1 and all(isinstance(x, int) and x > 0 for x in v),
                 key, 'must be a non-empty list of positive integers')
        need(len(self.hidden_v) == len(self.hidden_l), 'hidden_l',
             'hidden_v and hidden_l must have the same number of layers '
             '(V and L are fused layer by layer)')
        need(0 < self.mu_slope, 'mu_slope', 'must be > 0 (paper: 0 < m < 1)')
        need(self.l_diag in ('softplus', 'exp'), 'l_diag', "must be 'softplus' or 'exp'")
        need(self.hindsight_model_edge >= 0, 'hindsight_model_edge', 'must be >= 0')
        need(0.0 <= self.hindsight_model_edge_bound <= 1.0, 'hindsight_model_edge_bound',
             'must be in [0, 1]')
        need(self.l_diag_eps > 0, 'l_diag_eps', 'must be > 0 (strictly positive diagonal)')
        need(self.lr > 0, 'lr', 'must be > 0')
        need(self.lr_end >= 0, 'lr_end', 'must be >= 0 (0 = constant lr)')
        need(self.lr_decay_steps >= 1, 'lr_decay_steps', 'must be >= 1')
        need(self.adam_eps > 0, 'adam_eps', 'must be > 0')
        need(0 <= self.gamma < 1, 'gamma', 'must be in [0, 1)')
        need(self.batch_size >= 1, 'batch_size', 'must be >= 1')
        need(self.warmup_steps >= 0, 'warmup_steps', 'must be >= 0')
        need(self.backward in ('cpp', 'autograd'), 'backward', "must be 'cpp' or 'autograd'")
        need(self.hindsight_future >= 0, 'hindsight_future', 'must be >= 0')
        need(self.hindsight_bc >= 0, 'hindsight_bc', 'must be >= 0 (0 = off)')
        need(self.hindsight_model >= 0, 'hindsight_model', 'must be >= 0 (0 = off)')
        need(self.hindsight_model == 0 or self.hindsight, 'hindsight_model',
             'needs hindsight=true (the model is fitted to the hindsight pairs)')
        need(self.hindsight_bc == 0 or self.hindsight, 'hindsight_bc',
             'needs hindsight=true (the pairs come from the hindsight relabelling)')
        need(self.buffer_capacity >= self.batch_size, 'buffer_capacity', 'must be >= batch_size')
        need(self.episode_buffer_capacity >= 1, 'episode_buffer_capacity', 'must be >= 1')
        need(self.ou_theta >= 0, 'ou_theta', 'must be >= 0')
        need(self.ou_sigma_start >= 0, 'ou_sigma_start', 'must be >= 0')
        need(self.ou_sigma_end >= 0, 'ou_sigma_end', 'must be >= 0')
        need(self.ou_anneal_steps >= 1, 'ou_anneal_steps', 'must be >= 1')
        need(self.ou_dt > 0, 'ou_dt', 'must be > 0')
        need(self.curriculum_initial_threshold >= 0, 'curriculum_initial_threshold', 'must be >= 0')
        need(self.curriculum_window >= 1, 'curriculum_window', 'must be >= 1')
        need(0 < self.curriculum_success_rate <= 1, 'curriculum_success_rate', 'must be in (0, 1]')
        need(0 < self.curriculum_factor < 1, 'curriculum_factor', 'must be in (0, 1)')
        need(self.curriculum_min_threshold >= 0, 'curriculum_min_threshold', 'must be >= 0')
        need(self.checkpoint_interval >= 0, 'checkpoint_interval', 'must be >= 0 (0 = final only)')
        need(self.num_threads >= 1, 'num_threads', 'must be >= 1')
        need(self.log_interval >= 1, 'log_interval', 'must be >= 1')
        need(0 <= self.out_of_domain_share < 1, 'out_of_domain_share', 'must be in [0, 1)')
        from muscle_sim_node.tracking_obs import check_components
        try:
            check_components(self.observation, self.lookahead)
        except ValueError as e:
            raise ConfigError(str(e)) from None
        return self

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> 'AgentConfig':
        """A config stored in a checkpoint. Keys of options this code no longer has are
        accepted where they hold the behaviour this code implements (RETIRED), so that
        checkpoints of the shipped configs keep loading; any other value is refused."""
        try:
            data = json.loads(text)
        except (TypeError, ValueError) as e:
            raise ConfigError(f'stored config is not JSON: {e}') from None
        if isinstance(data, dict):
            data = dict(data)
            for key, ok in RETIRED.items():
                if key in data and not ok(data.pop(key), data):
                    raise ConfigError(f'stored config: it was trained with an option this code '
                                      f'no longer has ({key}); load it with the version that '
                                      f'wrote it')
            if data.get('backward') == 'manual':      # the same maths as 'autograd'
                data['backward'] = 'autograd'
        return config_from_dict(data, source='stored config')


# Options removed from the code, and the values under which a stored config meant what the
# code now does (docs/CHANGELOG.md).
RETIRED = {
    'l_input': lambda v, d: v == 's',
    'v_output_relu': lambda v, d: v is False,
    'l_scale': lambda v, d: v == 1.0,
    'l_preact_clip': lambda v, d: v == 0.0,
    'loss': lambda v, d: v == 'mse',
    'huber_delta': lambda v, d: True,
    'grad_clip': lambda v, d: v == 0.0,
    'updates_per_step': lambda v, d: v == 1,
    'policy_average': lambda v, d: v == 0.0,
    'hindsight_bc_loss': lambda v, d: v == 'mse' or not d.get('hindsight_bc'),
    'hindsight_model_batch': lambda v, d: v is True or not d.get('hindsight_model'),
    'target_update': lambda v, d: v == 'episode',
    'target_update_interval': lambda v, d: True,
    'tau': lambda v, d: True,
    'mu_bound': lambda v, d: v == 0.0,
}


FIELD_TYPES: dict[str, Any] = {f.name: f.type for f in dataclasses.fields(AgentConfig)}
_HINTS = typing.get_type_hints(AgentConfig)


def _coerce(key: str, value: Any, source: str) -> Any:
    hint = _HINTS[key]
    where = f'{source}: {key}={value!r}'
    if hint in (int, float) and isinstance(value, str):
        try:                      # YAML 1.1 reads 1e-3 as a string
            value = float(value)
        except ValueError:
            pass
    if hint is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f'{where}: expected true/false')
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f'{where}: expected an integer')
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f'{where}: expected a number')
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f'{where}: expected a string')
        return value
    if hint == list[str]:
        if isinstance(value, str):
            value = [value]
        if not isinstance(value, list) or not all(isinstance(x, str) for x in value):
            raise ConfigError(f'{where}: expected a list of names like [targets, velocity]')
        return list(value)
    if typing.get_origin(hint) is list:
        if isinstance(value, int) and not isinstance(value, bool):
            value = [value]
        if not isinstance(value, list) or not all(isinstance(x, int) and not isinstance(x, bool)
                                                  for x in value):
            raise ConfigError(f'{where}: expected a list of integers like [32, 32]')
        return list(value)
    raise ConfigError(f'{where}: unsupported type {hint}')  # pragma: no cover


def _flatten(data: dict, source: str) -> dict:
    flat: dict[str, Any] = {}
    for k, v in data.items():
        if not isinstance(k, str):
            raise ConfigError(f'{source}: key {k!r} is not a string')
        if isinstance(v, dict):       # a section
            for k2, v2 in v.items():
                if not isinstance(k2, str):
                    raise ConfigError(f'{source}: key {k2!r} in section {k!r} is not a string')
                if isinstance(v2, dict):
                    raise ConfigError(f'{source}: section {k!r}, key {k2!r}: only one level of sections')
                if k2 in flat:
                    raise ConfigError(f'{source}: key {k2!r} given twice')
                flat[k2] = v2
        else:
            if k in flat:
                raise ConfigError(f'{source}: key {k!r} given twice')
            flat[k] = v
    return flat


def config_from_dict(data: dict, source: str = 'config', base: AgentConfig | None = None
                     ) -> AgentConfig:
    if not isinstance(data, dict):
        raise ConfigError(f'{source}: expected a mapping of key: value, got {type(data).__name__}')
    flat = _flatten(data, source)
    values = dataclasses.asdict(base) if base is not None else {}
    for k, v in flat.items():
        if k in RETIRED:
            raise ConfigError(f'{source}: key {k!r} is no longer an option (removed: no shipped '
                              f'or documented configuration used it; docs/CHANGELOG.md)')
        if k not in FIELD_TYPES:
            close = [n for n in FIELD_TYPES if n.split('_')[0] == k.split('_')[0]]
            hint = f' (did you mean one of: {", ".join(close)}?)' if close else ''
            raise ConfigError(f'{source}: unknown key {k!r}{hint}')
        values[k] = _coerce(k, v, source)
    return AgentConfig(**values).validate()


def parse_overrides(overrides: Iterable[str], base: AgentConfig) -> AgentConfig:
    data: dict[str, Any] = {}
    for item in overrides:
        if '=' not in item:
            raise ConfigError(f'override {item!r}: expected key=value')
        k, _, raw = item.partition('=')
        k = k.strip()
        try:
            v = yaml.safe_load(raw) if raw.strip() != '' else ''
        except yaml.YAMLError:
            v = raw
        # a string field keeps the raw text (e.g. l_diag=exp)
        if k in _HINTS and _HINTS[k] is str and not isinstance(v, str):
            v = raw.strip()
        data[k] = v
    return config_from_dict(data, source='override', base=base)


def load_agent_config(path: str | pathlib.Path | None = None,
                      overrides: Iterable[str] = ()) -> AgentConfig:
    """Read the YAML config (default ``config/agent.yaml``; built-in defaults if that file does
    not exist and no path was given), then apply ``key=value`` overrides."""
    if path is None:
        p = DEFAULT_CONFIG_PATH
        if not p.exists():
            return parse_overrides(overrides, AgentConfig().validate())
    else:
        p = pathlib.Path(path)
    try:
        text = p.read_text(encoding='utf-8')
    except OSError as e:
        raise ConfigError(f'{p}: cannot read config ({e.strerror or e})') from None
    except UnicodeDecodeError as e:
        raise ConfigError(f'{p}: not UTF-8 text (byte {e.start})') from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        line = getattr(getattr(e, 'problem_mark', None), 'line', None)
        at = f' at line {line + 1}' if line is not None else ''
        raise ConfigError(f'{p}: not valid YAML{at}') from None
    if data is None:
        data = {}
    cfg = config_from_dict(data, source=str(p))
    return parse_overrides(overrides, cfg)
