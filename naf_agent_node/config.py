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


class ConfigError(ValueError):
    """A configuration file or override that cannot be used (message says which key and why)."""


@dataclass
class AgentConfig:
    # --- networks (paper, section 3) ---
    hidden_mu: list[int] = field(default_factory=lambda: [32, 32])
    hidden_v: list[int] = field(default_factory=lambda: [32, 32])
    hidden_l: list[int] = field(default_factory=lambda: [32, 32])
    mu_slope: float = 0.1            # m in 1/(1+exp(-m x)), 0 < m
    l_input: str = 's'               # 's' (paper / NAF) or 'as' (original code: [a, s])
    v_output_relu: bool = False      # original code's ReLU on V's output (V >= 0)
    l_diag: str = 'softplus'         # 'softplus' or 'exp' for L's (strictly positive) diagonal
    l_diag_eps: float = 1e-4         # added to the diagonal
    l_scale: float = 1.0             # L = l_scale * (network's L): prior scale of P = L L^T
    l_preact_clip: float = 0.0       # clamp L's raw outputs to [-c, c] (0 = off): anti-explosion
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
    loss: str = 'mse'                # 'mse' or 'huber'
    huber_delta: float = 1.0
    grad_clip: float = 0.0           # max global grad norm (0 = off)
    updates_per_step: int = 1        # gradient steps per env step (trainer)
    policy_average: float = 0.0      # > 0: greedy actions use mu of an exponential moving
                                     # average of the weights, w_avg <- b_t w_avg + (1 - b_t) w
                                     # per update, b_t = min(b, t / (t + 5)) (Polyak averaging);
                                     # exploration uses the online mu
    hindsight_bc: float = 0.0        # > 0: weight of a behaviour-cloning term on mu, fitted to
                                     # (achieved position, action) pairs (needs hindsight)
    hindsight_model: float = 0.0     # > 0: weight of a 'distal teacher' term on mu: a forward
                                     # model f(a) -> achieved observation is fitted to the same
                                     # pairs, and mu is pulled to minimise ||f(mu(s)) - s||^2
                                     # (a position error: blind to redundant directions)
    hidden_model: list[int] = field(default_factory=lambda: [128, 128])   # f's hidden layers
    hindsight_model_batch: bool = False   # the distal term also on the TD batch's observations
                                          # (the targets played, not only positions reached)
    hindsight_bc_loss: str = 'mse'   # 'mse': ||mu - a||^2 | 'bce': cross-entropy of the logistic
                                     # output with a as a soft label (no vanishing gradient
                                     # where mu saturates at 0 or 1); same minimiser E[a | s]
    backward: str = 'manual'         # 'manual' (hand-written gradients, fast), 'cpp' (the same
                                     # in C++, GIL released; built on first use, falls back to
                                     # 'manual' with a warning) or 'autograd' (reference)
    hindsight: bool = False          # also store each step relabelled with the achieved position
                                     # as the target (needs an env relabel(info) hook)
    hindsight_future: int = 0        # and k more copies per step, relabelled with positions P
                                     # reached later in the episode (HER 'future'), at its end
    # --- replay (dual buffer) ---
    buffer_capacity: int = 50000
    episode_buffer_capacity: int = 5000
    # --- target network V' ---
    target_update: str = 'episode'   # 'episode' (hard, at every episode end), 'steps', 'soft'
    target_update_interval: int = 1000   # K gradient updates between hard copies ('steps')
    tau: float = 0.005               # soft update rate ('soft')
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
    # --- bookkeeping ---
    checkpoint_interval: int = 10000            # env steps between periodic checkpoints
    checkpoint_buffer: bool = True              # store the back buffer in checkpoints
    pipeline: bool = False           # in-process trainer: start each update before the env step
                                     # (update_begin/end; same results, runs on the other core
                                     # with backward='cpp')
    num_threads: int = 1                        # torch.set_num_threads
    flush_denormal: bool = True                 # flush-to-zero CPU mode in the updating thread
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
        need(self.l_input in ('s', 'as'), 'l_input', "must be 's' or 'as'")
        need(self.l_diag in ('softplus', 'exp'), 'l_diag', "must be 'softplus' or 'exp'")
        need(self.l_diag_eps > 0, 'l_diag_eps', 'must be > 0 (strictly positive diagonal)')
        need(self.l_scale > 0, 'l_scale', 'must be > 0')
        need(self.l_preact_clip >= 0, 'l_preact_clip', 'must be >= 0')
        need(self.lr > 0, 'lr', 'must be > 0')
        need(self.lr_end >= 0, 'lr_end', 'must be >= 0 (0 = constant lr)')
        need(self.lr_decay_steps >= 1, 'lr_decay_steps', 'must be >= 1')
        need(self.adam_eps > 0, 'adam_eps', 'must be > 0')
        need(0 <= self.gamma < 1, 'gamma', 'must be in [0, 1)')
        need(self.batch_size >= 1, 'batch_size', 'must be >= 1')
        need(self.warmup_steps >= 0, 'warmup_steps', 'must be >= 0')
        need(self.loss in ('mse', 'huber'), 'loss', "must be 'mse' or 'huber'")
        need(self.huber_delta > 0, 'huber_delta', 'must be > 0')
        need(self.grad_clip >= 0, 'grad_clip', 'must be >= 0 (0 = off)')
        need(self.backward in ('manual', 'cpp', 'autograd'), 'backward',
             "must be 'manual', 'cpp' or 'autograd'")
        need(self.updates_per_step >= 0, 'updates_per_step', 'must be >= 0')
        need(self.hindsight_future >= 0, 'hindsight_future', 'must be >= 0')
        need(self.hindsight_bc >= 0, 'hindsight_bc', 'must be >= 0 (0 = off)')
        need(self.hindsight_bc_loss in ('mse', 'bce'), 'hindsight_bc_loss', "must be 'mse' or 'bce'")
        need(self.hindsight_model >= 0, 'hindsight_model', 'must be >= 0 (0 = off)')
        need(self.hindsight_model == 0 or self.hindsight, 'hindsight_model',
             'needs hindsight=true (the model is fitted to the hindsight pairs)')
        need(self.hindsight_bc == 0 or self.hindsight, 'hindsight_bc',
             'needs hindsight=true (the pairs come from the hindsight relabelling)')
        need(0.0 <= self.policy_average < 1.0, 'policy_average', 'must be in [0, 1) (0 = off)')
        need(self.buffer_capacity >= self.batch_size, 'buffer_capacity', 'must be >= batch_size')
        need(self.episode_buffer_capacity >= 1, 'episode_buffer_capacity', 'must be >= 1')
        need(self.target_update in ('episode', 'steps', 'soft'), 'target_update',
             "must be 'episode', 'steps' or 'soft'")
        need(self.target_update_interval >= 1, 'target_update_interval', 'must be >= 1')
        need(0 < self.tau <= 1, 'tau', 'must be in (0, 1]')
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
        return self

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> 'AgentConfig':
        try:
            data = json.loads(text)
        except (TypeError, ValueError) as e:
            raise ConfigError(f'stored config is not JSON: {e}') from None
        return config_from_dict(data, source='stored config')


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
        # a string field keeps the raw text (e.g. l_input=as)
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
