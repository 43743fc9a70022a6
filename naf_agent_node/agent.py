"""The NAF agent (Gu et al. 2016, as used by Abdi et al.): a façade over the learner's parts.
ROS-free, PyTorch, CPU.

| part | module |
|---|---|
| mu, V|L, the forward model | ``networks.py`` |
| the objective (TD loss, hindsight regression, distal teacher) | ``objective.py`` |
| dual buffer replay, episode staging per stream | ``replay.py`` |
| OU noise, sigma and lr schedules | ``exploration.py`` |
| masked, guarded fused Adam | ``optimiser.py`` |
| the d_thres curriculum | ``curriculum.py`` |
| checkpoint files, what they hold | ``checkpoints.py``, ``agent_state.py`` |
| the C++ update (``backward: cpp``) | ``kernel.py``, ``csrc/naf_update.cpp`` |

The agent scales observations (the observation box to [-1, 1]) and actions (the env's box to
[0, 1]), acts (mu in numpy plus OU noise), stages what it observes per stream, updates, and
saves and restores all of it. With ``update_begin`` / ``update_end`` an update runs on the C++
kernel's own thread while the caller steps the simulator; whatever reads or writes what the
update touches first lets it finish (``_settle``), so the results are those of running it in
line.
"""
from __future__ import annotations

import pathlib
import threading
import warnings

import numpy as np
import torch

from . import agent_state, checkpoints, exploration, kernel, objective
from .checkpoints import CheckpointError
from .config import AgentConfig, ConfigError
from .curriculum import ThresholdCurriculum
from .float_mode import flushing_denormals
from .networks import NAFNet, NumpyMLP, hard_update, l_factors, l_matrix
from .optimiser import GuardedAdam, NonFiniteError, check_finite
from .replay import DualReplay


class NAFAgent:
    """NAF learner; see the module docstring."""

    def __init__(self, obs_dim: int, act_dim: int, config: AgentConfig | None = None,
                 seed: int = 0, action_low=0.0, action_high=1.0, obs_low=None, obs_high=None):
        cfg = (config or AgentConfig()).validate()
        self.config = cfg
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        if self.obs_dim < 1 or self.act_dim < 1:
            raise ConfigError(f'obs_dim={obs_dim}, act_dim={act_dim}: both must be >= 1')
        self.seed = int(seed)
        torch.set_num_threads(cfg.num_threads)
        n, d = self.act_dim, self.obs_dim
        low = np.broadcast_to(np.asarray(action_low, dtype=np.float32), (n,)).copy()
        high = np.broadcast_to(np.asarray(action_high, dtype=np.float32), (n,)).copy()
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(high > low)):
            raise ConfigError('action bounds must be finite with high > low')
        self.action_low, self.action_high = low, high
        self._scale = (high - low).astype(np.float64)
        self._scale_t = torch.from_numpy(high - low)
        self._low_t = torch.from_numpy(low.copy())
        self._set_obs_bounds(obs_low, obs_high)

        torch.manual_seed(self.seed)
        self.net = NAFNet(d, n, cfg)
        self.target = NAFNet(d, n, cfg)
        self.target.load_state_dict(self.net.state_dict())
        for p in self.target.parameters():
            p.requires_grad_(False)
        self._params = list(self.net.parameters())
        self._target_params = list(self.target.parameters())
        self.optim = GuardedAdam(self._params, self.net.param_masks(), cfg.lr, cfg.adam_eps)
        self._rng = np.random.default_rng(self.seed)                        # OU noise
        self._srng = np.random.default_rng(np.random.SeedSequence([self.seed, 1]))  # sampling
        self.noise = exploration.OUNoise(cfg, n, self._rng)
        self.replay = DualReplay(d, n, cfg.buffer_capacity, cfg.episode_buffer_capacity,
                                 pairs=cfg.hindsight_bc > 0 or cfg.hindsight_model > 0,
                                 before_write=self._settle)
        self._pending = None       # update_begin()'s update, until update_end()
        self._setup_thread = None
        self.total_steps = 0
        self.episodes = 0
        self.updates = 0
        self.curriculum = ThresholdCurriculum(cfg)
        self._bind()

    @classmethod
    def for_env(cls, env, config: AgentConfig | None = None, seed: int = 0) -> 'NAFAgent':
        """An agent sized for a Gymnasium env with 1-D Box spaces (bounds taken from them)."""
        obs, act = env.observation_space, env.action_space
        return cls(int(obs.shape[0]), int(act.shape[0]), config, seed=seed,
                   action_low=act.low, action_high=act.high, obs_low=obs.low, obs_high=obs.high)

    # -------------------------------------------------------------- scaling
    def _set_obs_bounds(self, obs_low, obs_high):
        """Observation scaling z = (s - centre) / half_range, so that the box [low, high]
        maps to [-1, 1]. Why: our observations are in metres (|s| <= 0.05), and such tiny
        inputs leave a default-initialised ReLU net nearly constant in s. Dimensions without
        finite, distinct bounds (and every dimension when obs_normalize is off) pass unchanged."""
        d = self.obs_dim
        centre, half = np.zeros(d, np.float64), np.ones(d, np.float64)
        self.obs_low = self.obs_high = None
        if obs_low is not None and obs_high is not None:
            lo = np.broadcast_to(np.asarray(obs_low, dtype=np.float64), (d,)).copy()
            hi = np.broadcast_to(np.asarray(obs_high, dtype=np.float64), (d,)).copy()
            self.obs_low, self.obs_high = lo.astype(np.float32), hi.astype(np.float32)
            if self.config.obs_normalize:
                ok = np.isfinite(lo) & np.isfinite(hi) & (hi > lo)
                centre[ok] = 0.5 * (lo[ok] + hi[ok])
                half[ok] = 0.5 * (hi[ok] - lo[ok])
        self._use_scaling(centre, 1.0 / half)

    def _use_scaling(self, centre, inv_half):
        """The observation scaling the networks see, and the distal teacher's landing weights
        that follow from it (at construction, and as a checkpoint stored it)."""
        self._obs_centre = np.asarray(centre, np.float32).copy()
        self._obs_inv_half = np.asarray(inv_half, np.float32).copy()
        self._landing_w_t = objective.landing_weight(self._obs_inv_half)

    def normalize_obs(self, obs) -> np.ndarray:
        """Observation(s) as the networks see them (float32)."""
        return (np.asarray(obs, dtype=np.float32) - self._obs_centre) * self._obs_inv_half

    def observation_from_normalized(self, z) -> np.ndarray:
        """normalize_obs's inverse: normalised observation(s) back in the env's units."""
        return np.asarray(z, dtype=np.float32) / self._obs_inv_half + self._obs_centre

    def unit_action(self, action) -> np.ndarray:
        """An action in the env's box mapped to [0, 1] (mu's range)."""
        return (np.asarray(action, dtype=np.float64) - self.action_low) / self._scale

    def action_from_unit(self, unit) -> np.ndarray:
        """unit_action's inverse: [0, 1] back to the env's action box."""
        return self.action_low + self._scale * np.asarray(unit, dtype=np.float64)

    # -------------------------------------------------------------- schedules
    @property
    def success_threshold(self) -> float | None:
        """Curriculum threshold (env units) the env should use; None = leave the env alone."""
        return self.curriculum.threshold

    def set_success_threshold(self, value: float | None):
        """Start the curriculum from the env's own threshold (the trainer calls it once)."""
        if self.curriculum.enabled and value is not None and self.curriculum.threshold is None:
            self.curriculum.threshold = float(value)

    def sigma(self, step: int | None = None) -> float:
        return exploration.ou_sigma(self.config, self.total_steps if step is None else step)

    def current_lr(self) -> float:
        return exploration.learning_rate(self.config, self.updates)

    # -------------------------------------------------------------- acting
    def mu(self, obs) -> np.ndarray:
        """mu(s) (float64, in the env's action box), in numpy."""
        z = self._mu_np(self.normalize_obs(obs).reshape(-1)).astype(np.float64)
        return self.action_low + self._scale / (1.0 + np.exp(-self.config.mu_slope * z))

    def act(self, obs, explore: bool, stream: int = 0) -> np.ndarray:
        """mu(obs), plus the stream's OU noise when exploring, clipped to the action box."""
        self._settle()
        if np.shape(obs)[-1:] != (self.obs_dim,):
            raise ValueError(f'obs of shape {np.shape(obs)}, expected ({self.obs_dim},)')
        a = self.mu(obs)
        if explore:
            a = a + self.noise.sample(stream, self.sigma()) * self._scale
        if not np.all(np.isfinite(a)):
            raise NonFiniteError(f'non-finite action {a} at step {self.total_steps} '
                                 f'(obs {np.asarray(obs).tolist()})')
        return np.clip(a, self.action_low, self.action_high).astype(np.float32)

    # -------------------------------------------------------------- experience
    def observe(self, obs, action, reward, next_obs, terminal: bool, stream: int = 0):
        """Stage one env step in the stream's episode buffer (counts as an env step)."""
        self._stage(obs, action, reward, next_obs, terminal, stream)
        self.replay.stream(stream).steps += 1
        self.total_steps += 1

    def observe_relabelled(self, obs, action, reward, next_obs, terminal: bool, stream: int = 0):
        """Stage an extra, relabelled copy of a step (hindsight replay): it goes through the
        episode buffer like the real step (discarded with it) but is not an env step."""
        self._stage(obs, action, reward, next_obs, terminal, stream)

    def _stage(self, obs, action, reward, next_obs, terminal: bool, stream: int):
        z = self.normalize_obs(obs)
        # hindsight copies pass the same array as obs and next_obs: normalise it once
        z_next = z if next_obs is obs else self.normalize_obs(next_obs)
        self.replay.add(stream, z, action, reward, terminal, z_next)

    def observe_achieved(self, achieved_obs, action, stream: int = 0):
        """The last step's action with the observation of the target it reached (hindsight
        'final'): the pairs of hindsight_bc and hindsight_model (objective.py). Why: the
        paper's reward is flat inside d_thres, so Q says little about which action lands
        exactly; an achieved position and the action that reached it is an exact label.
        No-op when both are off."""
        self.replay.add_pair(stream, self.normalize_obs(achieved_obs), self.unit_action(action))

    def end_episode(self, stream: int = 0, success: bool | None = None):
        """The stream's episode into the back buffers; the paper's episode-based hard update
        of the target; the curriculum."""
        self._settle()
        self.replay.end_episode(stream)
        self.noise.reset(stream)
        self.episodes += 1
        self.hard_update_target()
        if success is not None:
            self.curriculum.record(success)

    def discard_episode(self, stream: int = 0):
        """Drop the stream's running episode (it never reaches the back buffers)."""
        self.replay.discard(stream)
        self.noise.reset(stream)

    def episode_length(self, stream: int = 0) -> int:
        """Env steps of the stream's running episode (relabelled copies not counted)."""
        s = self.replay.streams.get(stream)
        return 0 if s is None else s.steps

    # -------------------------------------------------------------- learning
    def hard_update_target(self):
        self._settle()
        hard_update(self._target_params, self._params)

    def ready(self, steps_ahead: int = 0) -> bool:
        c = self.config
        return self.total_steps + steps_ahead >= c.warmup_steps and \
            self.replay.back.size >= c.batch_size

    def l_matrix(self, s: torch.Tensor) -> torch.Tensor:
        """Explicit L(s) (B, n, n), for tests and inspection (training never forms it)."""
        with torch.no_grad():
            return l_matrix(*l_factors(self.net.vl_forward(s)[:, 1:], self.act_dim, self.config))

    def q_value(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Q(s, a) for batches of normalised observations and actions in the env's units."""
        return objective.q_value(self.net, s, (a - self._low_t) / self._scale_t, self.config)[0]

    def update(self) -> dict | None:
        """One gradient step on a batch from the back buffers; None while warming up."""
        self._no_update_in_flight('update')
        if not self.ready():
            return None
        self._thread_setup()
        idx, pair_idx, edge = self._sample()
        with flushing_denormals(self.config.flush_denormal):
            if self._kernel is not None:    # the whole update in C++ (GIL released)
                return self._kernel_result(
                    self._kernel.update(*self._kernel_args(idx, pair_idx, edge)),
                    pair_idx is not None)
            return self._autograd_update(idx, pair_idx, edge)

    def _sample(self):
        """An update's rows: replay indices, pair indices (None before the pair ring holds a
        batch) and the distal teacher's edge excitations (None unless hindsight_model_edge
        and pairs; objective.py), all from the sampling generator."""
        c = self.config
        idx, pair_idx = self.replay.sample(self._srng, c.batch_size)
        edge = None
        if pair_idx is not None and c.hindsight_model > 0 and c.hindsight_model_edge > 0:
            edge = objective.edge_excitations(self._srng, c.hindsight_model_edge, self.act_dim,
                                              c.hindsight_model_edge_bound)
        return idx, pair_idx, edge

    def _autograd_update(self, idx, pair_idx, edge) -> dict:
        """objective.losses differentiated by autograd, then the guarded Adam step."""
        batch = self.replay.back.data[torch.from_numpy(idx)]
        pairs = None if pair_idx is None else \
            self.replay.back_pairs.data[torch.from_numpy(pair_idx)]
        terms = objective.losses(self.net, self.target, batch, pairs, self.config,
                                 self._low_t, self._scale_t, self._landing_w_t, edge)
        grads = torch.autograd.grad(terms.total, self._params, allow_unused=True)
        # parameters the loss did not reach (the forward model before a pair batch): zeros
        grads = [torch.zeros_like(p) if g is None else g for g, p in zip(grads, self._params)]
        extra = [] if terms.model_fit is None else [terms.model_fit]
        vals = self.optim.step(grads, terms.td, terms.q, self.current_lr(), extra,
                               where=self._where())
        out = {'loss': vals[0], 'q': vals[1]}
        if extra:
            out['model_loss'] = vals[2]
        self.updates += 1
        return out

    def update_begin(self, steps_ahead: int = 0) -> bool:
        """Start update() and return before it is done, so that the caller can step the
        simulator meanwhile; update_end() returns its result. With the C++ kernel the update
        runs on the kernel's own native thread (it needs no GIL: the caller's Python runs on,
        on the other core); without it, it runs here and now. False: not ready (warm-up),
        nothing started. steps_ahead counts env steps taken but not yet observed: a trainer
        that starts the update before observing the step it is taking passes 1, and the
        warm-up then ends where update() after observe() would end it."""
        self._no_update_in_flight('update_begin')
        if not self.ready(steps_ahead):
            return False
        if self._kernel is None:
            self._pending = ('done', self.update())
            return True
        idx, pair_idx, edge = self._sample()
        self._kernel.start(*self._kernel_args(idx, pair_idx, edge))
        self._pending = ('kernel', pair_idx is not None)
        return True

    def update_end(self) -> dict | None:
        """Wait for the update update_begin() started; its stats (None if none was started)."""
        pending, self._pending = self._pending, None
        if pending is None:
            return None
        kind, value = pending
        if kind == 'kernel':
            return self._kernel_result(self._kernel.wait(), value)
        if isinstance(value, NonFiniteError):
            raise value
        return value

    def _no_update_in_flight(self, what: str):
        if self._pending is not None:
            raise RuntimeError(f'{what}() while an update is in flight: call update_end() first')

    def _settle(self):
        """Let an update running on the kernel's thread finish (its result, or its error,
        kept for update_end()). Called first by everything that reads or writes what the update
        touches: act (mu's weights), end_episode and a spilling episode buffer (the back
        buffers, the target), save and load."""
        if self._pending is None or self._pending[0] != 'kernel':
            return
        had_pairs = self._pending[1]
        self._pending = None
        try:
            result = self._kernel_result(self._kernel.wait(), had_pairs)
        except NonFiniteError as e:
            result = e
        self._pending = ('done', result)

    def _thread_setup(self):
        """OpenMP's thread count, per thread, set in whichever thread updates (the node's
        executor thread, a trainer's): a new thread would run every matmul on as many threads
        as cores, ~2x slower at these sizes. (The C++ kernel's own thread sets it, and the
        denormal mode, itself.)"""
        if self._setup_thread != threading.get_ident():
            torch.set_num_threads(self.config.num_threads)
            self._setup_thread = threading.get_ident()

    def _where(self) -> str:
        return f'at step {self.total_steps} (update {self.updates})'

    def _kernel_args(self, idx, pair_idx, edge) -> tuple:
        return (torch.from_numpy(idx), None if pair_idx is None else torch.from_numpy(pair_idx),
                edge, self.current_lr())

    def _kernel_result(self, stats: list, had_pairs: bool) -> dict:
        loss, q, nonfinite, model_fit = stats
        check_finite(loss, q, nonfinite, self._where())
        out = {'loss': loss, 'q': q}
        if self.config.hindsight_model > 0 and had_pairs:
            out['model_loss'] = model_fit
        self.updates += 1
        return out

    # -------------------------------------------------------------- binding
    def _bind(self):
        """Views and the kernel on the current tensors (at start and after a load)."""
        self._mu_np = NumpyMLP(self.net.mu_weights, self.net.mu_biases)
        self._kernel = None
        if self.config.backward != 'cpp':
            return
        self._kernel = kernel.bind(self.update_state())
        if self._kernel is None:
            warnings.warn(f"backward='cpp': the C++ update kernel is not available "
                          f"({kernel.failure()}); using backward='autograd' (the same maths, "
                          f"slower)", RuntimeWarning, stacklevel=3)

    def update_state(self) -> kernel.UpdateState:
        """What the C++ kernel works on: this agent's live tensors."""
        c, net, opt = self.config, self.net, self.optim
        tv_w, tv_b = self.target.v_block()
        return kernel.UpdateState(
            options={'obs_dim': self.obs_dim, 'act_dim': self.act_dim, 'gamma': c.gamma,
                     'mu_slope': c.mu_slope, 'l_diag': c.l_diag, 'l_diag_eps': c.l_diag_eps,
                     'unit_bounds': bool(np.all(self.action_low == 0.0)
                                         and np.all(self.action_high == 1.0)),
                     'hindsight_bc': c.hindsight_bc, 'hindsight_model': c.hindsight_model,
                     'adam_eps': c.adam_eps, 'beta1': opt.betas[0], 'beta2': opt.betas[1],
                     'num_threads': c.num_threads, 'flush_denormal': c.flush_denormal},
            params=[p.detach() for p in self._params], exp_avgs=opt.exp_avgs,
            exp_avg_sqs=opt.exp_avg_sqs, step=opt.step_count,
            layers=[len(net.mu_weights), len(net.vl_weights), len(net.model_weights)],
            masked_idx=opt.masked_idx, masks=opt.masks, target_v=tv_w + tv_b,
            replay=self.replay.back.data, pairs=self.replay.back_pairs.data,
            action_low=self._low_t, action_scale=self._scale_t,
            landing_weight=self._landing_w_t)

    # -------------------------------------------------------------- checkpoints
    def state_dict(self, include_buffer: bool | None = None) -> dict:
        """Everything a checkpoint holds (agent_state.capture)."""
        return agent_state.capture(self, include_buffer)

    def save(self, path, before_replace=None) -> pathlib.Path:
        """Atomic write (checkpoints.save_atomic; before_replace: see there)."""
        return checkpoints.save_atomic(self.state_dict(), path, before_replace)

    @classmethod
    def load(cls, path, config: AgentConfig | None = None) -> 'NAFAgent':
        """New agent from a checkpoint (its own stored config unless one is given)."""
        st = checkpoints.read_checkpoint(path)
        try:
            cfg = config or AgentConfig.from_json(st['config_json'])
        except ConfigError as e:
            raise CheckpointError(f'{path}: stored config unusable: {e}') from None
        bounds = [np.asarray(st[k]) if k in st and st[k].numel() else None
                  for k in ('obs_low', 'obs_high')]
        try:
            agent = cls(int(st['obs_dim']), int(st['act_dim']), cfg, seed=int(st.get('seed', 0)),
                        action_low=np.asarray(st['action_low']),
                        action_high=np.asarray(st['action_high']),
                        obs_low=bounds[0], obs_high=bounds[1])
        except (ConfigError, ValueError, TypeError, KeyError) as e:
            raise CheckpointError(f'{path}: checkpoint does not fit this code: {e}') from None
        agent._load_state_dict(st, path)
        return agent

    def load_state(self, path):
        """Restore this agent in place (shapes must match)."""
        self._load_state_dict(checkpoints.read_checkpoint(path), path)

    def _load_state_dict(self, st: dict, path):
        agent_state.restore(self, st, path)


__all__ = ['NAFAgent', 'NonFiniteError', 'CheckpointError', 'AgentConfig']
