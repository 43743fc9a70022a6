"""The NAF networks: mu(s), V(s) and L(s), and the forward model f(a) -> s. ROS-free.

Q(s, a) = V(s) - 1/2 ||L(s)^T (a - mu(s))||^2 with L lower-triangular and a strictly positive
diagonal (P = L L^T is never formed in training). mu's output goes through the paper's
reduced-slope logistic 1/(1 + exp(-m x)), so it lies in (0, 1): the action box, normalised.

mu is an MLP of its own; V and L are fused layer by layer into one block-diagonal MLP
(``vl``): one matmul per layer for both. Why not all three in one: mu is the wide one (128
against 32), and a single block-diagonal matmul would spend most of its work on zero blocks.
The off-diagonal blocks of ``vl`` start at zero and their gradients are masked to zero
(``param_masks``), so with Adam and no weight decay they stay exactly zero.

Parameters, in ``parameters()`` order (the update kernel and the checkpoints rely on it):
mu's weights, mu's biases, vl's weights, vl's biases, then, with hindsight_model > 0, the
forward model's weights and biases. Weights are stored (in, out), for addmm.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from .config import AgentConfig


def dense_layers(sizes: list) -> tuple[torch.nn.ParameterList, torch.nn.ParameterList]:
    """(weights, biases) of an MLP through these sizes, torch.nn.Linear's default init;
    sizes [] gives none."""
    ws, bs = torch.nn.ParameterList(), torch.nn.ParameterList()
    for prev, size in zip(sizes[:-1], sizes[1:]):
        bound = 1.0 / math.sqrt(prev)
        ws.append(torch.nn.Parameter(torch.empty(prev, size).uniform_(-bound, bound)))
        bs.append(torch.nn.Parameter(torch.empty(size).uniform_(-bound, bound)))
    return ws, bs


def mlp(x: torch.Tensor, ws, bs) -> torch.Tensor:
    """ReLU MLP with a linear output."""
    for w, b in zip(ws[:-1], bs[:-1]):
        x = torch.relu(torch.addmm(b, x, w))
    return torch.addmm(bs[-1], x, ws[-1])


def tril_pairs(n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(rows, cols) of L's strictly lower part, row-major (i, j), i > j: the order of L's
    off-diagonal outputs."""
    pairs = [(i, j) for i in range(n) for j in range(i)]
    return (torch.tensor([p[0] for p in pairs], dtype=torch.long),
            torch.tensor([p[1] for p in pairs], dtype=torch.long))


class NAFNet(torch.nn.Module):
    """mu, V|L fused, and (hindsight_model > 0) the forward model. See the module docstring.

    ``vl_forward`` columns: [V (1) | L diagonal pre-activation (n) | L strictly-lower
    (n(n-1)/2)]."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: AgentConfig):
        super().__init__()
        n = act_dim
        self.obs_dim, self.act_dim = obs_dim, n
        self.hidden_vl = list(zip(cfg.hidden_v, cfg.hidden_l))
        self.mu_weights, self.mu_biases = dense_layers([obs_dim] + list(cfg.hidden_mu) + [n])
        self.vl_weights, self.vl_biases = torch.nn.ParameterList(), torch.nn.ParameterList()
        prev_sizes = None
        out_sizes = (1, n + n * (n - 1) // 2)
        for layer in range(len(self.hidden_vl) + 1):
            sizes = self.hidden_vl[layer] if layer < len(self.hidden_vl) else out_sizes
            rows = obs_dim if prev_sizes is None else sum(prev_sizes)
            w, b = torch.zeros(rows, sum(sizes)), torch.zeros(sum(sizes))
            mask = torch.zeros(rows, sum(sizes))
            r0 = c0 = 0
            for k in range(2):          # block 0: V, block 1: L
                if prev_sizes is None:
                    ra, rb = 0, obs_dim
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
            self.register_buffer(f'vl_mask{layer}', mask, persistent=False)
            prev_sizes = sizes
        self.model_weights, self.model_biases = dense_layers(
            [n] + list(cfg.hidden_model) + [obs_dim] if cfg.hindsight_model > 0 else [])

    @property
    def has_model(self) -> bool:
        return len(self.model_weights) > 0

    def param_masks(self) -> list:
        """Per parameter (``parameters()`` order): its block mask, or None (unmasked)."""
        nm, nv, nf = len(self.mu_weights), len(self.vl_weights), len(self.model_weights)
        return [None] * (2 * nm) + [getattr(self, f'vl_mask{i}') for i in range(nv)] + \
            [None] * (nv + 2 * nf)

    def mu_forward(self, s: torch.Tensor) -> torch.Tensor:
        """mu's pre-activation (before the logistic)."""
        return mlp(s, self.mu_weights, self.mu_biases)

    def vl_forward(self, s: torch.Tensor) -> torch.Tensor:
        return mlp(s, self.vl_weights, self.vl_biases)

    def model_forward(self, a: torch.Tensor) -> torch.Tensor:
        return mlp(a, self.model_weights, self.model_biases)

    def v_block(self) -> tuple[list, list]:
        """Views (shared memory) of V's own block of ``vl``: per layer the rows of V's
        inputs and V's columns. V(s) through these equals vl_forward(s)[:, 0]."""
        hv = [w[0] for w in self.hidden_vl] + [1]
        ws, bs = [], []
        for i, (w, b) in enumerate(zip(self.vl_weights, self.vl_biases)):
            rows = self.obs_dim if i == 0 else hv[i - 1]
            ws.append(w.detach()[:rows, :hv[i]])
            bs.append(b.detach()[:hv[i]])
        return ws, bs

    def block_structure_ok(self) -> bool:
        """True when every masked-out weight is exactly zero (the weights of this config)."""
        return all(m is None or not bool((w.detach()[m == 0] != 0).any())
                   for m, w in zip(self.param_masks(), self.parameters()))


def l_factors(raw: torch.Tensor, n: int, cfg: AgentConfig
              ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """L's diagonal (strictly positive: softplus or exp of the pre-activation, + l_diag_eps)
    and its strictly-lower entries (None for n = 1) from the raw L outputs."""
    dpre = raw[:, :n]
    diag = (torch.nn.functional.softplus(dpre) if cfg.l_diag == 'softplus'
            else torch.exp(dpre)) + cfg.l_diag_eps
    return diag, (raw[:, n:] if n > 1 else None)


def l_matrix(diag: torch.Tensor, off: torch.Tensor | None) -> torch.Tensor:
    """Explicit L (B, n, n) from its factors."""
    L = torch.diag_embed(diag)
    if off is not None:
        rows, cols = tril_pairs(diag.shape[1])
        L = L.index_put((torch.arange(L.shape[0])[:, None], rows, cols), off)
    return L


def hard_update(target_params: list, params: list):
    """target <- online, one foreach copy (late in training episodes last one step, so this
    runs at almost every step)."""
    with torch.no_grad():
        torch._foreach_copy_(target_params, params)


class NumpyMLP:
    """An MLP evaluated in numpy on views (shared memory) of its torch weights: a forward of
    one observation without torch's per-op dispatch (acting runs at every env step)."""

    def __init__(self, ws, bs):
        self.layers = [(w.detach().numpy(), b.detach().numpy()) for w, b in zip(ws, bs)]

    def __call__(self, x: np.ndarray) -> np.ndarray:
        for w, b in self.layers[:-1]:
            x = x @ w
            x += b
            np.maximum(x, 0.0, out=x)
        w, b = self.layers[-1]
        return x @ w + b
