"""NAF agent (Gu et al. 2016, as used by Abdi et al.): ROS-free, PyTorch, CPU, fast.

Model: three MLPs of the state s -- mu(s) (reduced-slope logistic output), V(s) (linear
output) and L(s) ((n^2+n)/2 outputs, lower-triangular, strictly positive diagonal) -- with
Q(s, a) = V(s) - 1/2 ||L(s)^T (a - mu(s))||^2, i.e. P = L L^T is never formed.

Beyond the paper (each an option, measured in docs/RESULTS.md): observation scaling,
hindsight relabelling, a regression of mu onto (achieved position, action) pairs
(hindsight_bc) and a forward model f(a) -> achieved observation, learned from the same pairs,
through which mu is trained to land on its target (hindsight_model, a 'distal teacher').

Speed: V and L are fused layer by layer into one block-diagonal MLP (one matmul per layer
for both; off-diagonal blocks start at zero and their gradients are masked to zero, so with
Adam and no weight decay they stay exactly zero); mu and f are plain MLPs. Gradients are
hand-written (checked against autograd in test_naf_model.py). Replay lives in one
preallocated float32 array, acting runs mu in numpy on views of the parameters (no torch
dispatch), and an update does a single host read (loss, q, ...) which is also the
non-finite guard.

Dual buffer replay: ``observe`` writes to the stream's episode buffer; ``end_episode`` moves
it to the back buffer, the only one sampled. Several streams (simulators) can run at once,
each with its own episode buffer and OU noise state.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import pathlib
import tempfile
import threading
import warnings
from collections import deque

import numpy as np
import torch

from .config import AgentConfig, ConfigError

CHECKPOINT_FORMAT = 'muscle_naf/naf_agent'
CHECKPOINT_VERSION = 2
# version 1 (up to 9911a5c): mu, V and L as one block-diagonal MLP; converted on load
READABLE_VERSIONS = (1, 2)


class NonFiniteError(RuntimeError):
    """A loss, gradient or action became NaN/inf. Raised before anything is applied."""


def _load_failure(e: BaseException) -> str:
    """One line on why torch.load(weights_only=True) refused a file (torch's own message
    spans lines and suggests weights_only=False, which must not be done for untrusted files)."""
    text = str(e)
    if 'WeightsUnpickler error:' in text:
        detail = text.split('WeightsUnpickler error:', 1)[1].strip().splitlines()[0].strip()
        detail = detail.split('. Please use')[0].split(' was not an allowed global')[0]
        return (f'the file holds code or objects other than tensors ({detail[:160]}); '
                'nothing in it was run')
    if isinstance(e, EOFError) or 'central directory' in text or 'PytorchStreamReader' in text:
        return f'truncated or corrupt file ({type(e).__name__})'
    first = text.strip().splitlines()[0] if text.strip() else ''
    return f'not a torch checkpoint ({type(e).__name__}: {first[:120]})'


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be loaded (corrupt, foreign, unsafe or of other shapes)."""


# ----------------------------------------------------------------------------------------
# Network
# ----------------------------------------------------------------------------------------
class NAFNet(torch.nn.Module):
    """mu(s), V(s) and L(s) as two MLPs: mu on its own, V and L fused layer by layer into one
    block-diagonal MLP (``vl``).

    Why two and not one fused MLP of all three: mu is the wide one (128 against 32 for V and
    L) and, with hindsight_bc, it also sees the pair rows; a single block-diagonal matmul would
    spend most of its flops and Adam work on zero blocks (a 192x192 middle layer holding
    128^2 + 2 * 32^2 useful weights). V and L are the same size, so fusing them costs little.
    Off-diagonal blocks of ``vl`` start at zero and their gradients are masked to zero, so
    (Adam, no weight decay) they stay exactly zero.

    Input of ``forward``: s (obs_dim) or, with ``l_input='as'``, [s, a] where only L's block
    sees a. Output columns: [mu_pre (n) | V (1) | L diagonal pre (n) | L strictly-lower
    (n(n-1)/2)]. Parameters, in ``parameters()`` order: mu's weights, mu's biases, vl's
    weights, vl's biases (``mu_weights``, ``mu_biases``, ``vl_weights``, ``vl_biases``), then,
    with hindsight_model > 0, the forward model f(a) -> s's (``model_weights``,
    ``model_biases``; not part of Q, it trains mu through the distal-teacher term).
    """

    def __init__(self, obs_dim: int, act_dim: int, cfg: AgentConfig):
        super().__init__()
        n = act_dim
        self.obs_dim, self.act_dim = obs_dim, n
        self.l_input_action = cfg.l_input == 'as'
        vl_in = obs_dim + (n if self.l_input_action else 0)
        self.hidden_vl = list(zip(cfg.hidden_v, cfg.hidden_l))
        # mu: s -> hidden_mu -> n
        self.mu_weights, self.mu_biases = _dense_layers([obs_dim] + list(cfg.hidden_mu) + [n])
        self.vl_weights, self.vl_biases = torch.nn.ParameterList(), torch.nn.ParameterList()
        # V | L, block-diagonal: V sees s only; L sees s (and a with l_input='as')
        masks = []
        prev_sizes = None
        out_sizes = (1, n + n * (n - 1) // 2)
        for layer in range(len(self.hidden_vl) + 1):
            sizes = self.hidden_vl[layer] if layer < len(self.hidden_vl) else out_sizes
            rows = vl_in if prev_sizes is None else sum(prev_sizes)
            w, b = torch.zeros(rows, sum(sizes)), torch.zeros(sum(sizes))
            mask = torch.zeros(rows, sum(sizes))
            r0 = c0 = 0
            for k, in_rows in enumerate(((0, obs_dim), (0, vl_in))):
                if prev_sizes is None:
                    ra, rb = in_rows
                else:
                    ra, rb = r0, r0 + prev_sizes[k]
                    r0 = rb
                bound = 1.0 / math.sqrt(rb - ra)
                w[ra:rb, c0:c0 + sizes[k]].uniform_(-bound, bound)
                b[c0:c0 + sizes[k]].uniform_(-bound, bound)
                mask[ra:rb, c0:c0 + sizes[k]] = 1.0
                c0 += sizes[k]
            self.vl_weights.append(torch.nn.Parameter(w))
            self.vl_biases.append(torch.nn.Parameter(b))
            masks.append(mask)
            prev_sizes = sizes
        for i, m in enumerate(masks):
            self.register_buffer(f'vl_mask{i}', m, persistent=False)
        # forward model f: action (normalised) -> the observation it achieves (normalised)
        self.model_weights, self.model_biases = _dense_layers(
            [n] + list(cfg.hidden_model) + [obs_dim] if cfg.hindsight_model > 0 else [])

    def param_masks(self) -> list:
        """Per parameter (``parameters()`` order): its block mask, or None (unmasked)."""
        nm, nv, nf = len(self.mu_weights), len(self.vl_weights), len(self.model_weights)
        return [None] * (2 * nm) + [getattr(self, f'vl_mask{i}') for i in range(nv)] + \
            [None] * (nv + 2 * nf)

    def mu_forward(self, s: torch.Tensor) -> torch.Tensor:
        return _mlp(s, self.mu_weights, self.mu_biases)

    def vl_forward(self, x: torch.Tensor) -> torch.Tensor:
        return _mlp(x, self.vl_weights, self.vl_biases)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.mu_forward(x[:, :self.obs_dim]), self.vl_forward(x)], 1)


def _dense_layers(sizes: list) -> tuple:
    """(weights, biases) ParameterLists of an MLP through these sizes (torch.nn.Linear's
    default init; weights stored (in, out) for addmm). sizes [] gives none."""
    ws, bs = torch.nn.ParameterList(), torch.nn.ParameterList()
    for prev, size in zip(sizes[:-1], sizes[1:]):
        bound = 1.0 / math.sqrt(prev)
        ws.append(torch.nn.Parameter(torch.empty(prev, size).uniform_(-bound, bound)))
        bs.append(torch.nn.Parameter(torch.empty(size).uniform_(-bound, bound)))
    return ws, bs


def _mlp(x, ws, bs, hs: list | None = None):
    """ReLU MLP (linear output); hs, if given, collects each layer's input (for the
    hand-written backward)."""
    for i in range(len(ws) - 1):
        if hs is not None:
            hs.append(x)
        x = torch.relu(torch.addmm(bs[i], x, ws[i]))
    if hs is not None:
        hs.append(x)
    return torch.addmm(bs[-1], x, ws[-1])


def _mlp_grads(hs: list, ws: list, dout: torch.Tensor, rows: int | None = None,
               input_grad: bool = False) -> tuple[list, list, torch.Tensor | None]:
    """Weight and bias gradients of a ReLU MLP from its layer inputs hs (hs[0] = the input,
    hs[i] = relu output of layer i-1) and the output's gradient dout; with rows, from the
    first rows only (the rest only carry a gradient to the input); with input_grad, also
    the gradient wrt the input, else None."""
    gw, gb = [None] * len(ws), [None] * len(ws)
    dz = dout
    for i in range(len(ws) - 1, -1, -1):
        h, g = (hs[i], dz) if rows is None else (hs[i][:rows], dz[:rows])
        gw[i] = torch.mm(h.t(), g)
        gb[i] = g.sum(0)
        if i or input_grad:
            dz = torch.mm(dz, ws[i].t())
            if i:
                dz = torch.ops.aten.threshold_backward(dz, hs[i], 0)
    return gw, gb, dz if input_grad else None


def fused_layout_to_split(tensors: list, obs_dim: int, act_dim: int, cfg: AgentConfig) -> list:
    """Checkpoint version 1 (up to 9911a5c) stored mu, V and L as ONE block-diagonal MLP:
    per layer a weight [mu | V | L] columns x rows, then the biases. Slice its per-parameter
    tensors (weights, Adam moments) into this layout's order: mu's weights, mu's biases, vl's
    weights, vl's biases. Exact: the slices are the blocks the old masks kept."""
    n = act_dim
    widths = list(zip(cfg.hidden_mu, cfg.hidden_v, cfg.hidden_l))
    layers = len(widths) + 1
    if len(cfg.hidden_mu) != len(cfg.hidden_v) or len(tensors) != 2 * layers:
        raise ValueError(f'a fused-layout checkpoint has {len(tensors) // 2} layers; this '
                         f'configuration has {len(cfg.hidden_mu) + 1} (mu) and '
                         f'{len(cfg.hidden_v) + 1} (V, L)')
    sizes = widths + [(n, 1, n + n * (n - 1) // 2)]
    ws, bs = tensors[:layers], tensors[layers:]
    mw, mb, vw, vb = [], [], [], []
    for i in range(layers):
        m, v, l = sizes[i]
        if i == 0:
            mu_rows, vl_rows = slice(0, obs_dim), slice(0, ws[0].shape[0])
        else:
            pm = sizes[i - 1][0]
            mu_rows, vl_rows = slice(0, pm), slice(pm, ws[i].shape[0])
        mw.append(ws[i][mu_rows, :m])
        mb.append(bs[i][:m])
        vw.append(ws[i][vl_rows, m:m + v + l])
        vb.append(bs[i][m:m + v + l])
    return [t.contiguous() for t in mw + mb + vw + vb]


def _tril_helpers(n: int):
    """Row/col one-hot maps for the strictly lower part of L (row-major (i, j), i > j)."""
    pairs = [(i, j) for i in range(n) for j in range(i)]
    rows = torch.tensor([p[0] for p in pairs], dtype=torch.long)
    cols = torch.tensor([p[1] for p in pairs], dtype=torch.long)
    scatter = torch.zeros(len(pairs), n)
    if pairs:
        scatter[torch.arange(len(pairs)), cols] = 1.0
    return rows, cols, scatter


# ----------------------------------------------------------------------------------------
# Curriculum on the success threshold d_thres
# ----------------------------------------------------------------------------------------
class ThresholdCurriculum:
    """Tracks recent successes; shrinks the threshold when the success rate is high.

    The agent only decides: whoever runs the env reads ``agent.success_threshold`` and applies
    it (the trainer does it after every episode; the ROS node would set a sim parameter).
    """

    def __init__(self, cfg: AgentConfig):
        self.enabled = cfg.curriculum
        self.cfg = cfg
        self.threshold: float | None = (cfg.curriculum_initial_threshold
                                        if cfg.curriculum and cfg.curriculum_initial_threshold > 0
                                        else None)
        self.window: deque[bool] = deque(maxlen=cfg.curriculum_window)
        self.changes = 0

    def record(self, success: bool) -> bool:
        """Feed one episode outcome; returns True when the threshold changed."""
        if not self.enabled or self.threshold is None:
            return False
        self.window.append(bool(success))
        c = self.cfg
        if len(self.window) == c.curriculum_window and \
                sum(self.window) >= c.curriculum_success_rate * c.curriculum_window:
            new = max(self.threshold * c.curriculum_factor, c.curriculum_min_threshold)
            self.window.clear()
            if new < self.threshold:
                self.threshold = new
                self.changes += 1
                return True
        return False

    def state(self) -> dict:
        return {'threshold': self.threshold, 'window': [int(x) for x in self.window],
                'changes': self.changes}

    def load(self, st: dict):
        self.threshold = st.get('threshold')
        self.window = deque((bool(x) for x in st.get('window', [])), maxlen=self.cfg.curriculum_window)
        self.changes = int(st.get('changes', 0))


# ----------------------------------------------------------------------------------------
# Agent
# ----------------------------------------------------------------------------------------
def _ring_push(ring: np.ndarray, pos: int, size: int, rows: np.ndarray) -> tuple[int, int]:
    """Append rows to a ring buffer (oldest overwritten); returns the new (pos, size)."""
    k = rows.shape[0]
    cap = ring.shape[0]
    if k >= cap:
        rows, k = rows[-cap:], cap
    first = min(k, cap - pos)
    ring[pos:pos + first] = rows[:first]
    if first < k:
        ring[:k - first] = rows[first:]
    return (pos + k) % cap, min(cap, size + k)


def _spill_half(staged: np.ndarray, length: int, push) -> int:
    """Push the oldest half of a full episode buffer on (push(rows)) and shift the rest
    down; returns how many rows left."""
    half = length // 2 or 1
    push(staged[:half])
    staged[:length - half] = staged[half:length]
    return half


class _Stream:
    __slots__ = ('buf', 'length', 'steps', 'noise', 'spilled', 'bc', 'bc_length')

    def __init__(self, cap: int, width: int, act_dim: int, bc_width: int = 0):
        self.buf = np.zeros((cap, width), dtype=np.float32)
        self.length = 0      # rows held (env steps + relabelled copies)
        self.steps = 0       # env steps of the running episode
        self.noise = np.zeros(act_dim, dtype=np.float64)
        self.spilled = 0
        # hindsight_bc: the running episode's (achieved position, action) pairs
        self.bc = np.zeros((cap if bc_width else 0, bc_width), dtype=np.float32)
        self.bc_length = 0


class NAFAgent:
    """NAF learner. See module docstring; the public API is the issue-4 contract."""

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
        self._unit_bounds = bool(np.all(low == 0.0) and np.all(high == 1.0))
        self._set_obs_bounds(obs_low, obs_high)

        torch.manual_seed(self.seed)
        self.net = NAFNet(d, n, cfg)
        self.target = NAFNet(d, n, cfg)
        self.target.load_state_dict(self.net.state_dict())
        for p in self.target.parameters():
            p.requires_grad_(False)
        # Polyak-averaged copy for greedy acting (policy_average), one fused lerp per update.
        # Why: on point2d_6 much of the final error is update noise (averaged snapshots cut
        # it); measured gain there 1.65 -> 1.48 mm, none on the other envs (docs/RESULTS.md 2b)
        self.avg = None
        if cfg.policy_average > 0:
            self.avg = NAFNet(d, n, cfg)
            self.avg.load_state_dict(self.net.state_dict())
            for p in self.avg.parameters():
                p.requires_grad_(False)
        self._avg_params = list(self.avg.parameters()) if self.avg is not None else []
        self._target_params = list(self.target.parameters())
        self.optim = self._make_optim()
        self._bind_optim_state()
        self._rng = np.random.default_rng(self.seed)                        # OU noise
        self._srng = np.random.default_rng(np.random.SeedSequence([self.seed, 1]))  # sampling
        self._found_inf = torch.zeros(1)
        self._one = torch.ones(1)
        self._ftz_thread = None
        self._pending = None       # update_begin()'s update, until update_end()

        self._rows, self._cols, self._scatter = _tril_helpers(n)
        self._rows_onehot = torch.zeros(len(self._rows), n)
        if len(self._rows):
            self._rows_onehot[torch.arange(len(self._rows)), self._rows] = 1.0
        # replay: [s | a | r | not_done | s'] float32, one row per transition
        self._w = 2 * d + n + 2
        self._col_a, self._col_r, self._col_nd, self._col_s2 = d, d + n, d + n + 1, d + n + 2
        self.buffer = torch.zeros(cfg.buffer_capacity, self._w)
        self._buf_np = self.buffer.numpy()
        self.buffer_size = 0
        self._buf_pos = 0
        # hindsight_bc: back buffer of (normalised achieved position | action) pairs, one per
        # env step, sampled like the replay (never the running episode's)
        # (also the forward model's data, hindsight_model)
        self._pairs_on = cfg.hindsight_bc > 0 or cfg.hindsight_model > 0
        self.bc_buffer = torch.zeros(cfg.buffer_capacity if self._pairs_on else 0, d + n)
        self._bc_np = self.bc_buffer.numpy()
        self.bc_size = 0
        self._bc_pos = 0
        self.streams: dict[int, _Stream] = {}

        self.total_steps = 0
        self.episodes = 0
        self.updates = 0
        self.curriculum = ThresholdCurriculum(cfg)
        self._refresh_views()
        self._bind_kernel()

    @classmethod
    def for_env(cls, env, config: AgentConfig | None = None, seed: int = 0) -> 'NAFAgent':
        """An agent sized for a Gymnasium env with 1-D Box spaces (bounds taken from them)."""
        obs, act = env.observation_space, env.action_space
        return cls(int(obs.shape[0]), int(act.shape[0]), config, seed=seed,
                   action_low=act.low, action_high=act.high, obs_low=obs.low, obs_high=obs.high)

    # -------------------------------------------------------------- helpers
    def _set_obs_bounds(self, obs_low, obs_high):
        """Observation scaling z = (s - centre) / half_range, so that the box [low, high]
        maps to [-1, 1]. Why: our observations are in metres (|s| <= 0.05), and such tiny
        inputs leave a default-initialised ReLU net nearly constant in s; normalising made
        learning much faster and more precise (docs/RESULTS.md). Dimensions without finite,
        distinct bounds (and every dimension when obs_normalize is off) pass unchanged."""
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
        self._obs_centre = centre.astype(np.float32)
        self._obs_inv_half = (1.0 / half).astype(np.float32)

    def normalize_obs(self, obs) -> np.ndarray:
        """Observation(s) as the networks see them (float32; see _set_obs_bounds)."""
        return (np.asarray(obs, dtype=np.float32) - self._obs_centre) * self._obs_inv_half

    def _make_optim(self):
        """torch.optim.Adam (for its state_dict format) stepped through the fused kernel.

        ``Adam.step`` costs ~150 us of Python per call here; the same fused kernel called
        directly costs ~30 us. The state tensors are the optimiser's own, so
        ``optim.state_dict()`` / ``load_state_dict`` keep working.
        """
        params = list(self.net.parameters())
        opt = torch.optim.Adam(params, lr=self.config.lr, eps=self.config.adam_eps, fused=True)
        for p in params:
            opt.state[p] = {'step': torch.tensor(0.0, dtype=torch.float32),
                            'exp_avg': torch.zeros_like(p, memory_format=torch.preserve_format),
                            'exp_avg_sq': torch.zeros_like(p, memory_format=torch.preserve_format)}
        return opt

    def _bind_optim_state(self):
        params = list(self.net.parameters())
        st = [self.optim.state[p] for p in params]
        self._params = params
        self._exp_avgs = [x['exp_avg'] for x in st]
        self._exp_avg_sqs = [x['exp_avg_sq'] for x in st]
        # One Adam step count for all parameters (they are always stepped together): each
        # parameter's state holds the same tensor, so one add_ advances all (a foreach add
        # over 12 scalar tensors cost 12 separate ops here). Re-shared after every load.
        step = st[0]['step']
        for x in st:
            x['step'] = step
        self._step = step
        self._steps = [step] * len(st)
        g = self.optim.param_groups[0]
        self._betas = tuple(g['betas'])
        masks = self.net.param_masks()
        self._masked_idx = [i for i, m in enumerate(masks) if m is not None and not bool(m.all())]
        self._masks = [masks[i] for i in self._masked_idx]
        net = self.net
        assert params == [*net.mu_weights, *net.mu_biases, *net.vl_weights, *net.vl_biases,
                          *net.model_weights, *net.model_biases]
        self._mu_wd = [w.detach() for w in net.mu_weights]
        self._mu_bd = [b.detach() for b in net.mu_biases]
        self._vl_wd = [w.detach() for w in net.vl_weights]
        self._vl_bd = [b.detach() for b in net.vl_biases]
        self._model_wd = [w.detach() for w in net.model_weights]
        self._model_bd = [b.detach() for b in net.model_biases]
        self._model_zero_grads = [torch.zeros_like(w) for w in self._model_wd + self._model_bd]

    @staticmethod
    def _mu_views_of(net: NAFNet) -> list:
        return [(w.detach().numpy(), b.detach().numpy())
                for w, b in zip(net.mu_weights, net.mu_biases)]

    def _refresh_views(self):
        """numpy views (shared memory) of mu's weights, for allocation-free acting, and of
        the target's V block, for the TD targets."""
        self._mu_views = self._mu_views_of(self.net)
        self._greedy_views = self._mu_views_of(self.avg) if self.avg is not None else self._mu_views
        tw, tb = self._target_v_block()
        self._tv_views = [(w.numpy(), b.numpy()) for w, b in zip(tw, tb)]

    def _target_v_block(self) -> tuple[list, list]:
        """Views (shared memory) of the V block of the TARGET net's vl: per layer the weight
        rows of s (also with l_input='as') and V's columns, and V's biases."""
        hv = [w[0] for w in self.target.hidden_vl] + [1]
        ws, bs = [], []
        for i, (w, b) in enumerate(zip(self.target.vl_weights, self.target.vl_biases)):
            rows = self.obs_dim if i == 0 else hv[i - 1]
            ws.append(w.detach()[:rows, :hv[i]])
            bs.append(b.detach()[:hv[i]])
        return ws, bs

    def _bind_kernel(self):
        """backward='cpp': the C++ update kernel on this agent's live tensors (rebound after
        a checkpoint load). Falls back to 'manual' with a warning where it cannot be built."""
        self._kernel = None
        if self.config.backward != 'cpp':
            return
        from . import kernel
        self._kernel = kernel.bind(self)
        if self._kernel is None:
            warnings.warn(f"backward='cpp': the C++ update kernel is not available "
                          f"({kernel.failure()}); using backward='manual' (same maths, ~"
                          f"1.6x the update time)", RuntimeWarning, stacklevel=3)

    def _stream(self, stream: int) -> _Stream:
        s = self.streams.get(stream)
        if s is None:
            s = self.streams[stream] = _Stream(
                self.config.episode_buffer_capacity, self._w, self.act_dim,
                self._bc_np.shape[1] if self._pairs_on else 0)
        return s

    @property
    def success_threshold(self) -> float | None:
        """Curriculum threshold (env units) the env should use; None = leave the env alone."""
        return self.curriculum.threshold

    def set_success_threshold(self, value: float | None):
        """Start the curriculum from the env's own threshold (trainer calls it once)."""
        if self.curriculum.enabled and value is not None and self.curriculum.threshold is None:
            self.curriculum.threshold = float(value)

    def sigma(self, step: int | None = None) -> float:
        """OU sigma, annealed linearly from ou_sigma_start to ou_sigma_end over ou_anneal_steps."""
        c = self.config
        t = self.total_steps if step is None else step
        frac = min(1.0, max(0.0, t / c.ou_anneal_steps))
        return c.ou_sigma_start + (c.ou_sigma_end - c.ou_sigma_start) * frac

    def current_lr(self) -> float:
        """Adam's learning rate now: lr, or linear decay lr -> lr_end over lr_decay_steps."""
        c = self.config
        if c.lr_end <= 0:
            return c.lr
        frac = min(1.0, self.updates / c.lr_decay_steps)
        return c.lr + (c.lr_end - c.lr) * frac

    # -------------------------------------------------------------- acting
    def average_rate(self, updates: int | None = None) -> float:
        """b_t of the policy average after ``updates`` updates: min(b, t / (t + 5)). The
        average's horizon 1 / (1 - b_t) grows as a fifth of the updates so far (it averages
        roughly the last 20 % of training) until it reaches the configured b; with a constant
        b the greedy policy would stay near the initial weights for the first ~1/(1 - b)
        updates."""
        t = self.updates if updates is None else updates
        return min(self.config.policy_average, t / (t + 5.0))

    def mu(self, obs, averaged: bool = False) -> np.ndarray:
        """mu(s) of the online network (float64, in [low, high]) computed in numpy;
        averaged=True: of the Polyak-averaged weights (policy_average; the online ones if off)."""
        x = self.normalize_obs(obs).reshape(-1)
        views = self._greedy_views if averaged else self._mu_views
        for w, b in views[:-1]:
            x = x @ w
            x += b
            np.maximum(x, 0.0, out=x)
        w, b = views[-1]
        z = (x @ w + b).astype(np.float64)
        return self.action_low + self._scale / (1.0 + np.exp(-self.config.mu_slope * z))

    def act(self, obs, explore: bool, stream: int = 0) -> np.ndarray:
        self._settle()
        if np.shape(obs)[-1:] != (self.obs_dim,):
            raise ValueError(f'obs of shape {np.shape(obs)}, expected ({self.obs_dim},)')
        a = self.mu(obs, averaged=not explore)
        if explore:
            c = self.config
            st = self._stream(stream)
            x = st.noise
            x += c.ou_theta * (c.ou_mu - x) * c.ou_dt + \
                self.sigma() * math.sqrt(c.ou_dt) * self._rng.standard_normal(self.act_dim)
            a = a + x * self._scale
        if not np.all(np.isfinite(a)):
            raise NonFiniteError(f'non-finite action {a} at step {self.total_steps} '
                                 f'(obs {np.asarray(obs).tolist()})')
        return np.clip(a, self.action_low, self.action_high).astype(np.float32)

    # -------------------------------------------------------------- experience
    def observe(self, obs, action, reward, next_obs, terminal: bool, stream: int = 0):
        """Store one env step in the stream's episode buffer (counts as an env step)."""
        self._store(obs, action, reward, next_obs, terminal, stream)
        self._stream(stream).steps += 1
        self.total_steps += 1

    def observe_relabelled(self, obs, action, reward, next_obs, terminal: bool, stream: int = 0):
        """Store an extra, relabelled copy of the last step (hindsight replay): it goes through
        the episode buffer like the real step (discarded with it) but is not an env step."""
        self._store(obs, action, reward, next_obs, terminal, stream)

    def observe_achieved(self, achieved_obs, action, stream: int = 0):
        """The last step's action with the observation of the target it reached (hindsight
        'final'): with hindsight_bc > 0, mu is also regressed onto these pairs (a
        behaviour-cloning term, as in goal-conditioned supervised learning). Why: the paper's
        reward is flat inside d_thres, so Q says little about which action lands exactly; an
        achieved position and the action that reached it is an exact label (the point mass
        settles within a control period). The same pairs train the forward model of
        hindsight_model. No-op when both are 0."""
        if not self._pairs_on:
            return
        st = self._stream(stream)
        if st.bc_length == st.bc.shape[0]:      # as in _store
            self._settle()
            st.bc_length -= _spill_half(st.bc, st.bc_length, self._push_bc)
        row = st.bc[st.bc_length]
        row[:self.obs_dim] = self.normalize_obs(achieved_obs)
        row[self.obs_dim:] = (np.asarray(action, dtype=np.float64) - self.action_low) / self._scale
        st.bc_length += 1

    def _push_bc(self, rows: np.ndarray):
        self._bc_pos, self.bc_size = _ring_push(self._bc_np, self._bc_pos, self.bc_size, rows)

    def _store(self, obs, action, reward, next_obs, terminal: bool, stream: int):
        st = self._stream(stream)
        if st.length == st.buf.shape[0]:
            # running episode longer than the episode buffer: spill its oldest half to the
            # back buffer (documented limitation; counted in st.spilled)
            self._settle()
            half = _spill_half(st.buf, st.length, self._push)
            st.length -= half
            st.spilled += half
        row = st.buf[st.length]
        d, n = self.obs_dim, self.act_dim
        z = self.normalize_obs(obs)            # replay holds normalised observations
        row[:d] = z
        row[d:d + n] = action
        row[d + n] = reward
        row[d + n + 1] = 0.0 if terminal else 1.0
        # hindsight copies pass the same array as obs and next_obs: normalise it once
        row[d + n + 2:] = z if next_obs is obs else self.normalize_obs(next_obs)
        st.length += 1

    def _push(self, rows: np.ndarray):
        self._buf_pos, self.buffer_size = _ring_push(self._buf_np, self._buf_pos,
                                                     self.buffer_size, rows)

    def end_episode(self, stream: int = 0, success: bool | None = None):
        self._settle()
        st = self._stream(stream)
        if st.length:
            self._push(st.buf[:st.length])
        if st.bc_length:
            self._push_bc(st.bc[:st.bc_length])
        st.length = st.steps = st.bc_length = 0
        st.noise[:] = self.config.ou_mu
        self.episodes += 1
        if self.config.target_update == 'episode':
            self.hard_update_target()
        if success is not None:
            self.curriculum.record(success)

    def discard_episode(self, stream: int = 0):
        st = self._stream(stream)
        st.length = st.steps = st.bc_length = 0
        st.noise[:] = self.config.ou_mu

    def episode_length(self, stream: int = 0) -> int:
        """Env steps of the stream's running episode (relabelled copies not counted)."""
        s = self.streams.get(stream)
        return 0 if s is None else s.steps

    # -------------------------------------------------------------- learning
    def hard_update_target(self):
        self._settle()
        with torch.no_grad():   # one foreach op: copies through Module.parameters() were most
            # of end_episode (130 -> 63 us), and late in training episodes last a step
            torch._foreach_copy_(self._target_params, self._params)

    def q_terms(self, s: torch.Tensor, a: torch.Tensor):
        """(q, v, mu, adv) for batches s (B, obs_dim), a (B, act_dim); differentiable."""
        c = self.config
        n = self.act_dim
        x = torch.cat([s, a], 1) if self.net.l_input_action else s
        out = self.net(x)
        mu = torch.sigmoid(out[:, :n] * c.mu_slope)
        if not self._unit_bounds:
            mu = mu * self._scale_t + self._low_t
            a = (a - self._low_t) / self._scale_t
            mu_n = (mu - self._low_t) / self._scale_t
        else:
            mu_n = mu
        v = out[:, n]
        if c.v_output_relu:
            v = torch.relu(v)
        diag, off = self._l_parts(out)
        dlt = a - mu_n
        y = dlt * diag
        if off is not None:
            y = torch.addmm(y, dlt[:, self._rows] * off, self._scatter)
        adv = y.square().sum(1) * -0.5
        return v + adv, v, mu, adv

    def _l_parts(self, out):
        c, n = self.config, self.act_dim
        raw = out[:, n + 1:]
        if c.l_preact_clip > 0:
            raw = raw.clamp(-c.l_preact_clip, c.l_preact_clip)
        dpre = raw[:, :n]
        diag = (torch.nn.functional.softplus(dpre) if c.l_diag == 'softplus' else torch.exp(dpre)) \
            + c.l_diag_eps
        off = raw[:, n:] if n > 1 else None
        if c.l_scale != 1.0:
            diag = diag * c.l_scale
            off = off * c.l_scale if off is not None else None
        return diag, off

    def l_matrix(self, s: torch.Tensor, a: torch.Tensor | None = None) -> torch.Tensor:
        """Explicit L(s) (B, n, n), for tests and inspection (training never forms it)."""
        n = self.act_dim
        with torch.no_grad():
            if self.net.l_input_action:
                a = torch.zeros(s.shape[0], n) if a is None else a
                out = self.net(torch.cat([s, a], 1))
            else:
                out = self.net(s)
            diag, off = self._l_parts(out)
            L = torch.diag_embed(diag)
            if off is not None:
                rows, cols, _ = _tril_helpers(n)
                L[:, rows, cols] = off
        return L

    def ready(self, steps_ahead: int = 0) -> bool:
        c = self.config
        return self.total_steps + steps_ahead >= c.warmup_steps and self.buffer_size >= c.batch_size

    def target_v(self, s2: np.ndarray) -> np.ndarray:
        """V'(s') in numpy on views of the target net's V block (no torch dispatch)."""
        x = s2
        views = self._tv_views
        for w, b in views[:-1]:
            x = x @ w
            x += b
            np.maximum(x, 0.0, out=x)
        w, b = views[-1]
        v = (x @ w)[:, 0] + b[0]
        if self.config.v_output_relu:
            np.maximum(v, 0.0, out=v)
        return v

    def update(self) -> dict | None:
        """One gradient step on a batch from the back buffer; None while warming up."""
        self._no_update_in_flight('update')
        if not self.ready():
            return None
        self._thread_setup()
        c = self.config
        d, n = self.obs_dim, self.act_dim
        idx, bc_idx = self._sample_indices()
        if self._kernel is not None:    # the whole update in C++ (GIL released)
            return self._kernel_result(self._kernel.update(*self._kernel_args(idx, bc_idx)),
                                       bc_idx is not None)
        b = self._buf_np[idx]
        y = b[:, d + n] + np.float32(c.gamma) * b[:, d + n + 1] * self.target_v(b[:, d + n + 2:])
        bt = torch.from_numpy(b)
        yt = torch.from_numpy(y)
        bc = None if bc_idx is None else torch.from_numpy(self._bc_np[bc_idx])
        if c.backward != 'autograd':    # 'manual', or 'cpp' fallen back to it
            grads, loss, q, model_fit = self._manual_grads(bt[:, :d], bt[:, d:d + n], yt, bc)
            return self._apply_grads(grads, loss, q, model_fit)
        q, _, _, _ = self.q_terms(bt[:, :d], bt[:, d:d + n])
        if c.loss == 'mse':
            loss = torch.nn.functional.mse_loss(q, yt)
        else:
            loss = torch.nn.functional.huber_loss(q, yt, delta=c.huber_delta)
        total = loss if bc is None else loss + self._pair_loss(bc, bt[:, :d])
        return self._apply(total, q, loss)

    def update_begin(self, steps_ahead: int = 0) -> bool:
        """Start update() and return before it is done, so that the caller can step the
        simulator meanwhile; update_end() returns its result. With the C++ kernel the update
        runs on the kernel's own native thread (it needs no GIL: the caller's Python runs on,
        on the other core); without it, it runs here and now and update_end() only hands
        its result over. False: not ready (warm-up), nothing started.

        Same results as update(): the update reads the back buffers and the networks; what
        else reads or writes them (act, end_episode, an episode buffer spilling into the back
        buffer, a target copy, save, load) first lets it finish (update_end() then returns
        the kept result); update() and update_begin() refuse to run while one is in flight.
        steps_ahead counts env steps taken but not yet observed: a trainer that starts the
        update before observing the step it is taking passes 1, and the warm-up then ends
        where update() after observe() would end it."""
        self._no_update_in_flight('update_begin')
        if not self.ready(steps_ahead):
            return False
        if self._kernel is None:
            self._pending = ('done', self.update())
            return True
        idx, bc_idx = self._sample_indices()
        self._kernel.start(*self._kernel_args(idx, bc_idx))
        self._pending = ('kernel', bc_idx is not None)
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
        self._pending = None    # (_kernel_result may copy the target, which settles again)
        try:
            result = self._kernel_result(self._kernel.wait(), had_pairs)
        except NonFiniteError as e:
            result = e
        self._pending = ('done', result)

    def _thread_setup(self):
        """Per-thread CPU state, set in whichever thread updates (the node's executor thread,
        a trainer's). The denormal mode is per thread (config/agent.yaml flush_denormal), and
        so is OpenMP's thread count: a new thread would run every matmul on as many threads
        as cores, ~2x slower at these sizes. (The C++ kernel's own thread sets both itself.)"""
        if self._ftz_thread != threading.get_ident():
            torch.set_num_threads(self.config.num_threads)
            if self.config.flush_denormal:
                torch.set_flush_denormal(True)
            self._ftz_thread = threading.get_ident()

    def _sample_indices(self) -> tuple[np.ndarray, np.ndarray | None]:
        """The batch's replay rows, and its pair rows (None: no pairs, or too few yet)."""
        c = self.config
        idx = self._srng.integers(0, self.buffer_size, c.batch_size)
        bc_idx = None
        if self._pairs_on and self.bc_size >= c.batch_size:
            bc_idx = self._srng.integers(0, self.bc_size, c.batch_size)
        return idx, bc_idx

    def _kernel_args(self, idx, bc_idx) -> tuple:
        # the policy average's rate is the one after this update (as in _apply_grads)
        return (torch.from_numpy(idx), None if bc_idx is None else torch.from_numpy(bc_idx),
                self.current_lr(), self.average_rate(self.updates + 1))

    def _kernel_result(self, stats: list, had_pairs: bool) -> dict:
        loss, q, nonfinite, grad_norm, model_fit, _ = stats
        self._check_finite(loss, q, nonfinite)
        out = {'loss': loss, 'q': q}
        if self.config.hindsight_model > 0 and had_pairs:
            out['model_loss'] = model_fit
        if self.config.grad_clip > 0:
            out['grad_norm'] = grad_norm
        self._count_update()
        return out

    def _pair_loss(self, bc: torch.Tensor, s_batch: torch.Tensor | None = None) -> torch.Tensor:
        """The terms on (s | a) pairs, both normalised (autograd reference of the manual
        gradients): hindsight_bc * (mean ||mu(s) - a||^2, or with hindsight_bc_loss='bce' the
        summed cross-entropy of the logistic output against a as a soft label), and with
        hindsight_model the forward model's fit mean ||f(a) - s||^2 plus hindsight_model *
        mean ||f(mu(s)) - s||^2 through a frozen f (the distal teacher moves mu only), with
        hindsight_model_batch plus the same mean over the TD batch's observations s_batch."""
        c = self.config
        s, a = bc[:, :self.obs_dim], bc[:, self.obs_dim:]
        z = self.net.mu_forward(s) * c.mu_slope
        total = torch.zeros(())
        if c.hindsight_bc > 0:
            if c.hindsight_bc_loss == 'bce':
                err = torch.nn.functional.binary_cross_entropy_with_logits(z, a, reduction='none')
            else:
                err = (torch.sigmoid(z) - a).square()
            total = total + c.hindsight_bc * err.sum(1).mean()
        if c.hindsight_model > 0:
            net = self.net
            fit = _mlp(a, net.model_weights, net.model_biases)
            frozen = ([w.detach() for w in net.model_weights],
                      [b.detach() for b in net.model_biases])
            total = total + (fit - s).square().sum(1).mean()
            blocks = [(s, torch.sigmoid(z))]
            if c.hindsight_model_batch:
                blocks.append((s_batch, torch.sigmoid(net.mu_forward(s_batch) * c.mu_slope)))
            for obs, mu in blocks:
                total = total + c.hindsight_model * (_mlp(mu, *frozen) - obs).square().sum(1).mean()
        return total

    def _manual_grads(self, s: torch.Tensor, a: torch.Tensor, y: torch.Tensor,
                      bc: torch.Tensor | None = None):
        """Loss gradients of the net by hand (no autograd graph): ~half the ops' cost.

        Same maths as ``q_terms`` + the TD loss (+ ``_pair_loss`` on the pairs bc, run
        through mu as extra rows: in the gradients, not in the returned loss, which stays the
        TD loss); ``test_naf_model`` checks it against autograd.
        Returns (grads in net.parameters() order, TD loss, q, forward model's fit or None).
        """
        c = self.config
        n = self.act_dim
        bsz = s.shape[0]
        # ---- forward: mu on the batch (+ the pair rows), V | L on the batch
        hm, hv = [], []
        out_mu = _mlp(s if bc is None else torch.cat([s, bc[:, :self.obs_dim]], 0),
                      self._mu_wd, self._mu_bd, hm)
        out_vl = _mlp(torch.cat([s, a], 1) if self.net.l_input_action else s,
                      self._vl_wd, self._vl_bd, hv)
        # ---- head: Q = V - 1/2 ||L^T (a - mu)||^2
        mu_all = mu = torch.sigmoid(out_mu * c.mu_slope)
        # d mu / d (mu's pre-activation) = m mu (1 - mu), for every mu row (batch and pairs)
        dmu_dz_all = dmu_dz = torch.addcmul(mu_all, mu_all, mu_all, value=-1.0).mul_(c.mu_slope)
        if bc is not None:   # the pair rows' mu is used below; the head sees the batch only
            mu, dmu_dz = mu_all[:bsz], dmu_dz_all[:bsz]
        v = out_vl[:, 0]
        raw = out_vl[:, 1:]
        if c.l_preact_clip > 0:
            raw_c = raw.clamp(-c.l_preact_clip, c.l_preact_clip)
        else:
            raw_c = raw
        dpre = raw_c[:, :n]
        if c.l_diag == 'softplus':
            diag = torch.nn.functional.softplus(dpre)
            ddiag = torch.sigmoid(dpre)
            diag = diag + c.l_diag_eps
        else:
            ddiag = torch.exp(dpre)
            diag = ddiag + c.l_diag_eps
        if c.l_scale != 1.0:
            diag = diag * c.l_scale
            ddiag = ddiag * c.l_scale
        if not self._unit_bounds:
            a = (a - self._low_t) / self._scale_t
        dl = a - mu
        if n > 1:
            off = raw_c[:, n:] * c.l_scale if c.l_scale != 1.0 else raw_c[:, n:]
            gi = dl.index_select(1, self._rows)
            yv = torch.addmm(dl * diag, gi * off, self._scatter)
        else:
            yv = dl * diag
        if c.v_output_relu:
            v = torch.relu(v)
        q = torch.add(v, yv.square().sum(1), alpha=-0.5)
        e = q - y
        if c.loss == 'mse':
            loss = torch.dot(e, e) / bsz
            dq = e * (2.0 / bsz)
        else:
            loss = torch.nn.functional.huber_loss(q, y, delta=c.huber_delta)
            dq = e.clamp(-c.huber_delta, c.huber_delta) / bsz
        # ---- head backward
        dyv = yv * dq.unsqueeze(1)          # = -dLoss/dyv
        if n > 1:
            dyc = dyv.index_select(1, self._cols)
            d_off = gi * dyc
            d_dl = torch.addmm(dyv * diag, dyc * off, self._rows_onehot)   # = -dLoss/ddl
        else:
            d_dl = dyv * diag
        d_dpre = (dyv * dl).mul_(ddiag).neg_()
        d_mu_pre = d_dl * dmu_dz
        dv = dq.unsqueeze(1)
        if c.v_output_relu:
            dv = dv * (v > 0).unsqueeze(1)
        if n > 1:
            d_off = d_off.mul_(-c.l_scale) if c.l_scale != 1.0 else d_off.neg_()
        dout_vl = torch.cat([dv, d_dpre] + ([d_off] if n > 1 else []), 1)
        if c.l_preact_clip > 0:
            dout_vl[:, 1:] *= (raw.abs() <= c.l_preact_clip)
        dout_mu = d_mu_pre
        # no pair batch yet (the ring fills at episode ends): the forward model stands still
        model_grads, model_fit = self._model_zero_grads, None
        if bc is not None:   # the pair rows (mu only): hindsight_bc, hindsight_model
            mu_bc = mu_all[bsz:]
            nb = mu_bc.shape[0]
            s_bc, a_bc = bc[:, :self.obs_dim], bc[:, self.obs_dim:]
            dmu_dz_bc = dmu_dz_all[bsz:]
            d_bc = None
            if c.hindsight_bc > 0:
                d_bc = mu_bc - a_bc
                if c.hindsight_bc_loss == 'bce':      # d/dz of the cross-entropy: m (mu - a)
                    d_bc.mul_(c.hindsight_bc * c.mu_slope / nb)
                else:                                 # 2 m mu (1 - mu) (mu - a)
                    d_bc.mul_(dmu_dz_bc).mul_(2.0 * c.hindsight_bc / nb)
            if c.hindsight_model > 0:
                # the distal term on the pairs' mu (and, hindsight_model_batch, the batch's)
                batch = c.hindsight_model_batch
                d_mu, model_grads, model_fit = self._model_grads(
                    a_bc, s_bc, [mu_bc, mu] if batch else [mu_bc], [s_bc, s] if batch else [s_bc])
                if batch:
                    d_mu_pre.add_(d_mu[nb:].mul_(dmu_dz))
                d_mu_model = d_mu[:nb].mul_(dmu_dz_bc)
                d_bc = d_mu_model if d_bc is None else d_bc.add_(d_mu_model)
            dout_mu = torch.cat([d_mu_pre, d_bc], 0)
        # ---- MLP backward, in net.parameters() order: mu's weights, biases, vl's weights,
        # biases (then the forward model's)
        gw_mu, gb_mu, _ = _mlp_grads(hm, self._mu_wd, dout_mu)
        gw_vl, gb_vl, _ = _mlp_grads(hv, self._vl_wd, dout_vl)
        return gw_mu + gb_mu + gw_vl + gb_vl + model_grads, loss, q, model_fit

    def _model_grads(self, a: torch.Tensor, s: torch.Tensor, mus: list, targets: list):
        """Forward model f (hindsight_model), by hand: rows [a | *mus] in one pass; f's own
        gradients from the fit rows only (mean over the pairs of ||f(a) - s||^2), the distal
        teacher's gradient hindsight_model * d (sum over the blocks mus[k] of the block's mean
        of ||f(mus[k]) - targets[k]||^2) / d mu from the mu rows only (f frozen for it).
        Returns (that gradient wrt the mu rows, stacked, f's [weights + biases] gradients,
        the fit)."""
        ws = self._model_wd
        nb = a.shape[0]
        hs = []
        res = _mlp(torch.cat([a, *mus], 0), ws, self._model_bd, hs).sub_(torch.cat([s, *targets], 0))
        fit = res[:nb].square().sum(1).mean()
        scale = [res[:nb] * (2.0 / nb)]
        r0 = nb
        for m in mus:
            k = m.shape[0]
            scale.append(res[r0:r0 + k] * (2.0 * self.config.hindsight_model / k))
            r0 += k
        gw, gb, d_in = _mlp_grads(hs, ws, torch.cat(scale, 0), rows=nb, input_grad=True)
        return d_in[nb:], gw + gb, fit

    def _apply(self, total: torch.Tensor, q: torch.Tensor, loss: torch.Tensor | None = None
               ) -> dict:
        """Autograd path: backward of the total loss, then the common guarded step (which
        reports the TD loss, if given apart)."""
        for p in self._params:
            p.grad = None
        total.backward()
        # parameters the loss did not reach (the forward model without a pair batch): zeros
        grads = [torch.zeros_like(p) if p.grad is None else p.grad for p in self._params]
        return self._apply_grads(grads, total if loss is None else loss, q)

    def _apply_grads(self, grads, loss: torch.Tensor, q: torch.Tensor,
                     model_fit: torch.Tensor | None = None) -> dict:
        """Mask cross-block grads, non-finite guard, optional clipping, fused Adam, target.
        Reports the TD loss, mean q (and the grad norm, the forward model's fit if given)."""
        c = self.config
        params = self._params
        grads = list(grads)
        if self._masks:   # keep the fused networks separate: zero cross-block gradients
            torch._foreach_mul_([grads[i] for i in self._masked_idx], self._masks)
        found = self._found_inf
        found.zero_()
        torch._amp_foreach_non_finite_check_and_unscale_(grads, found, self._one)
        vals = [loss.detach(), q.detach().mean(), found[0]]
        if c.grad_clip > 0:
            vals.append(torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads))))
        if model_fit is not None:
            vals.append(model_fit.detach())
        stats = torch.stack(vals).tolist()     # the update's one host read
        self._check_finite(stats[0], stats[1], stats[2])
        out = {'loss': stats[0], 'q': stats[1]}
        if model_fit is not None:
            out['model_loss'] = stats[-1]
        if c.grad_clip > 0:
            out['grad_norm'] = stats[3]
            if stats[3] > c.grad_clip:
                torch._foreach_mul_(grads, c.grad_clip / (stats[3] + 1e-6))
        self._step.add_(1)
        torch._fused_adam_(params, grads, self._exp_avgs, self._exp_avg_sqs, [], self._steps,
                           amsgrad=False, lr=self.current_lr(), beta1=self._betas[0], beta2=self._betas[1],
                           weight_decay=0.0, eps=c.adam_eps, maximize=False,
                           grad_scale=None, found_inf=None)
        if self._avg_params:   # the rate after this update
            with torch.no_grad():
                torch._foreach_lerp_(self._avg_params, params,
                                     1.0 - self.average_rate(self.updates + 1))
        if c.target_update == 'soft':
            with torch.no_grad():
                torch._foreach_lerp_(self._target_params, params, c.tau)
        self._count_update()
        return out

    def _check_finite(self, loss: float, q: float, nonfinite: float):
        """The non-finite guard on the update's host read (before anything is applied)."""
        if nonfinite != 0 or not (math.isfinite(loss) and math.isfinite(q)):
            for p in self._params:
                p.grad = None
            raise NonFiniteError(f'non-finite update at step {self.total_steps} '
                                 f'(update {self.updates}): loss={loss}, mean q={q}, '
                                 f'non-finite gradients={bool(nonfinite)}; weights left unchanged')

    def _count_update(self):
        self.updates += 1
        c = self.config
        if c.target_update == 'steps' and self.updates % c.target_update_interval == 0:
            self.hard_update_target()

    # -------------------------------------------------------------- checkpoints
    def state_dict(self, include_buffer: bool | None = None) -> dict:
        self._settle()
        inc = self.config.checkpoint_buffer if include_buffer is None else include_buffer
        stream_ids = sorted(self.streams)
        noise = torch.tensor(np.stack([self.streams[i].noise for i in stream_ids])) \
            if stream_ids else torch.zeros(0, self.act_dim, dtype=torch.float64)
        st = {
            'format': CHECKPOINT_FORMAT,
            'version': CHECKPOINT_VERSION,
            'obs_dim': self.obs_dim,
            'act_dim': self.act_dim,
            'seed': self.seed,
            'action_low': torch.from_numpy(self.action_low.copy()),
            'action_high': torch.from_numpy(self.action_high.copy()),
            'obs_low': torch.from_numpy(self.obs_low.copy()) if self.obs_low is not None
            else torch.zeros(0),
            'obs_high': torch.from_numpy(self.obs_high.copy()) if self.obs_high is not None
            else torch.zeros(0),
            # the scaling the networks were trained with (restored as is by load: a resumed
            # run keeps it even when the config's obs_normalize changed)
            'obs_centre': torch.from_numpy(self._obs_centre.copy()),
            'obs_inv_half': torch.from_numpy(self._obs_inv_half.copy()),
            'config_json': self.config.to_json(),
            'net': self.net.state_dict(),
            'target': self.target.state_dict(),
            'optim': self.optim.state_dict(),
            'counters': {'total_steps': self.total_steps, 'episodes': self.episodes,
                         'updates': self.updates},
            'noise_streams': stream_ids,
            'noise': noise,
            'np_rng_json': json.dumps(self._rng.bit_generator.state),
            'sample_rng_json': json.dumps(self._srng.bit_generator.state),
            'curriculum_json': json.dumps(self.curriculum.state()),
            'buffer_size': self.buffer_size if inc else 0,
            'buffer_pos': self._buf_pos if inc else 0,
        }
        if self.avg is not None:
            st['policy_average'] = self.avg.state_dict()
        if inc:
            st['buffer'] = self.buffer[:self.buffer_size].clone()
            if self.bc_size:
                st['bc_buffer'] = self.bc_buffer[:self.bc_size].clone()
                st['bc_buffer_pos'] = self._bc_pos
        return st

    def save(self, path, before_replace=None) -> pathlib.Path:
        """Atomic write (temp file in the same folder + os.replace). before_replace: called
        once the temp file is complete, just before it replaces path (the node keeps the
        checkpoint it replaces as checkpoint_previous.pt there: the two then differ at every
        moment but the microseconds between that and the replace)."""
        path = pathlib.Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=path.name + '.', suffix='.tmp', dir=path.parent)
        try:
            with os.fdopen(fd, 'wb') as f:
                torch.save(self.state_dict(), f)
                f.flush()
                os.fsync(f.fileno())
            if before_replace is not None:
                before_replace()
            os.replace(tmp, path)
        except BaseException:
            try:
                os.unlink(tmp)
            except OSError:
                pass
            raise
        return path

    @staticmethod
    def read_checkpoint(path) -> dict:
        path = pathlib.Path(path)
        if not path.is_file():
            raise CheckpointError(f'{path}: no such checkpoint file')
        try:
            with warnings.catch_warnings():  # e.g. "pickle protocol 4": the error says it all
                warnings.simplefilter('ignore')
                st = torch.load(path, map_location='cpu', weights_only=True)
        except Exception as e:  # noqa: BLE001 - any unpickling failure is a bad checkpoint
            raise CheckpointError(f'{path}: not a loadable NAF checkpoint (refused by the safe '
                                  f'loader: {_load_failure(e)})') from None
        if not isinstance(st, dict) or st.get('format') != CHECKPOINT_FORMAT:
            raise CheckpointError(f'{path}: not a muscle_naf NAF agent checkpoint')
        if st.get('version') not in READABLE_VERSIONS:
            raise CheckpointError(f'{path}: checkpoint version {st.get("version")!r}, '
                                  f'this code reads {", ".join(map(str, READABLE_VERSIONS))}')
        missing = [k for k in ('obs_dim', 'act_dim', 'config_json', 'net', 'target', 'optim',
                               'counters') if k not in st]
        if missing:
            raise CheckpointError(f'{path}: checkpoint lacks {", ".join(missing)}')
        return st

    @classmethod
    def load(cls, path, config: AgentConfig | None = None) -> 'NAFAgent':
        """New agent from a checkpoint (its own stored config unless one is given)."""
        st = cls.read_checkpoint(path)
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
        except (ConfigError, ValueError, TypeError) as e:
            raise CheckpointError(f'{path}: checkpoint does not fit this code: {e}') from None
        agent._load_state_dict(st, path)
        return agent

    def load_state(self, path):
        """Restore this agent in place (shapes must match)."""
        self._load_state_dict(self.read_checkpoint(path), path)

    def _split_fused_layout(self, st: dict) -> dict:
        """A version-1 checkpoint's nets and Adam state in this layout (a shallow copy)."""
        st = dict(st)
        names = [k for k, _ in self.net.named_parameters()]
        d, n, cfg = self.obs_dim, self.act_dim, self.config

        def split_net(sd):
            layers = sum(1 for k in sd if k.startswith('weights.'))
            old = [sd[f'weights.{i}'] for i in range(layers)] + \
                [sd[f'biases.{i}'] for i in range(layers)]
            return dict(zip(names, fused_layout_to_split(old, d, n, cfg)))

        for key in ('net', 'target', 'policy_average'):
            if key in st:
                st[key] = split_net(st[key])
        opt = st['optim']
        old_state = [opt['state'][i] for i in sorted(opt['state'])]
        moments = {m: fused_layout_to_split([s[m] for s in old_state], d, n, cfg)
                   for m in ('exp_avg', 'exp_avg_sq')}
        steps = old_state[0]['step']   # one Adam step count for all (updated together)
        state = {i: {'step': steps.clone(), 'exp_avg': moments['exp_avg'][i],
                     'exp_avg_sq': moments['exp_avg_sq'][i]} for i in range(len(names))}
        groups = [dict(g, params=list(range(len(names)))) for g in opt['param_groups']]
        st['optim'] = {'state': state, 'param_groups': groups}
        return st

    def _load_state_dict(self, st: dict, path):
        self._settle()
        if (int(st['obs_dim']), int(st['act_dim'])) != (self.obs_dim, self.act_dim):
            raise CheckpointError(f'{path}: checkpoint is for obs_dim={st["obs_dim"]}, '
                                  f'act_dim={st["act_dim"]}; this agent has obs_dim={self.obs_dim}, '
                                  f'act_dim={self.act_dim}')
        try:
            if st.get('version') == 1:
                st = self._split_fused_layout(st)
            has_model = any(k.startswith('model_weights.') for k in st['net'])
            if has_model != bool(len(self.net.model_weights)):
                raise CheckpointError(
                    f'{path}: checkpoint does not fit this agent: it was saved '
                    f'{"with" if has_model else "without"} the forward model of hindsight_model, '
                    f'this agent has {"none" if has_model else "one"} (hindsight_model='
                    f'{self.config.hindsight_model}); load it with its own config '
                    f'(NAFAgent.load(path)) or set hindsight_model to match')
            self.net.load_state_dict(st['net'])
            self.target.load_state_dict(st['target'])
            self.optim.load_state_dict(st['optim'])
            if self.avg is not None:
                # a checkpoint trained without averaging: start the average from its weights
                self.avg.load_state_dict(st.get('policy_average', st['net']))
            for net in (self.net,) if self.avg is None else (self.net, self.avg):
                for m, w in zip(net.param_masks(), net.parameters()):
                    if m is not None and bool((w.detach()[m == 0] != 0).any()):
                        raise CheckpointError(f'{path}: network weights do not have this '
                                              f'configuration\'s block structure (different '
                                              f'config?)')
            c = st['counters']
            self.total_steps, self.episodes, self.updates = (int(c['total_steps']),
                                                             int(c['episodes']), int(c['updates']))
            if 'np_rng_json' in st:
                self._rng.bit_generator.state = json.loads(st['np_rng_json'])
            if 'sample_rng_json' in st:
                self._srng.bit_generator.state = json.loads(st['sample_rng_json'])
            self.streams.clear()
            noise = st.get('noise')
            for k, sid in enumerate(st.get('noise_streams', [])):
                self._stream(int(sid)).noise[:] = noise[k].numpy()
            if 'curriculum_json' in st:
                self.curriculum.load(json.loads(st['curriculum_json']))
            # checkpoints from before observation scaling existed: identity (what they used)
            centre = st.get('obs_centre', torch.zeros(self.obs_dim))
            inv_half = st.get('obs_inv_half', torch.ones(self.obs_dim))
            if tuple(centre.shape) != (self.obs_dim,) or tuple(inv_half.shape) != (self.obs_dim,) \
                    or not (bool(torch.isfinite(centre).all()) and bool(torch.isfinite(inv_half).all())
                            and bool((inv_half > 0).all())):
                raise CheckpointError(f'{path}: observation scaling is malformed')
            self._obs_centre = centre.numpy().astype(np.float32).copy()
            self._obs_inv_half = inv_half.numpy().astype(np.float32).copy()
            size = int(st.get('buffer_size', 0))
            self.buffer.zero_()
            self.buffer_size, self._buf_pos = 0, 0
            if size and 'buffer' in st:
                buf = st['buffer']
                if buf.shape[1] != self._w:
                    raise CheckpointError(f'{path}: replay rows of width {buf.shape[1]}, '
                                          f'expected {self._w}')
                self._push(buf.numpy())
                if self.buffer_size == self.buffer.shape[0]:
                    self._buf_pos = int(st.get('buffer_pos', 0)) % self.buffer.shape[0]
            # hindsight_bc pairs: restored when both sides use them (a checkpoint without
            # them, or hindsight_bc turned on at resume, starts with an empty pair buffer)
            self.bc_buffer.zero_()
            self.bc_size, self._bc_pos = 0, 0
            if 'bc_buffer' in st and self.bc_buffer.shape[0]:
                bc = st['bc_buffer']
                if bc.shape[1] != self.bc_buffer.shape[1]:
                    raise CheckpointError(f'{path}: hindsight_bc pairs of width {bc.shape[1]}, '
                                          f'expected {self.bc_buffer.shape[1]}')
                self._push_bc(bc.numpy())
                if self.bc_size == self.bc_buffer.shape[0]:
                    self._bc_pos = int(st.get('bc_buffer_pos', 0)) % self.bc_size
        except CheckpointError:
            raise
        except (RuntimeError, KeyError, ValueError, TypeError, IndexError) as e:
            # torch's state_dict errors put the reason (e.g. a size mismatch) on line 2
            first = ' '.join(x.strip() for x in str(e).strip().splitlines()[:2]) \
                if str(e).strip() else type(e).__name__
            raise CheckpointError(f'{path}: checkpoint does not fit this agent: {first[:300]}'
                                  ) from None
        self._bind_optim_state()
        self._refresh_views()
        self._bind_kernel()


__all__ = ['NAFAgent', 'NonFiniteError', 'CheckpointError', 'NAFNet', 'AgentConfig',
           'ThresholdCurriculum']


def agent_config_dict(agent: NAFAgent) -> dict:
    return dataclasses.asdict(agent.config)
