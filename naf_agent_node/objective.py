"""The NAF objective, as one readable autograd specification. ROS-free.

This is what an update minimises; ``backward: autograd`` differentiates it with autograd (the
reference, and the fallback where no C++ compiler exists) and ``backward: cpp``
(``csrc/naf_update.cpp``) computes the same gradients by hand, tested against this file
(``test_naf_kernel.py``).

A replay row is [s | a | r | not_done | s'] (observations normalised, actions in the env's
units); a pair row is [s | a] (an achieved observation and the action that reached it, both
normalised). The terms:

1. TD loss (NAF, Gu et al. 2016): mean (Q(s, a) - y)^2 with y = r + gamma * not_done * V'(s')
   from the target network (double Q with the paper's episode-based hard update).
2. hindsight_bc: hindsight_bc * mean ||mu(s_p) - a_p||^2 over the pairs: an achieved position
   and the excitation that reached it is an exact label for mu.
3. hindsight_model: the forward model's fit mean ||f(a_p) - s_p||^2, and the distal teacher
   hindsight_model * (mean ||f(mu(s_p)) - s_p||_w^2 + mean ||f(mu(s)) - s||_w^2) through a
   frozen f: mu learns to land on its target (a position error, blind to redundant directions
   in which the pair labels disagree). ||e||_w^2 = sum_i w_i e_i^2 with w = ``landing_weight``
   (the agent's: (h_i / max h)^2 for the observation box's half-ranges h), i.e. the error in
   the env's own units up to one factor: for a target beyond the domain the optimum is then
   the reachable point closest to it in metres, not in the box's anisotropic [-1, 1] scaling.
   With edge excitations a_e (``hindsight_model_edge`` rows per update, each component at 0 or
   1 with probability ``hindsight_model_edge_bound``, else uniform; the agent draws them) the
   teacher has a third block, mean ||f(mu(s_e)) - s_e||_w^2 on the targets s_e = f(a_e) the
   frozen model predicts for them: the domain's edge and its neighbourhood, where a point
   needs excitations at their bounds and which targets drawn inside the domain (and the pairs
   of an agent that reaches them) almost never show mu.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .config import AgentConfig
from .networks import NAFNet, l_factors, l_matrix, mlp


@dataclass
class Losses:
    total: torch.Tensor          # what the update minimises
    td: torch.Tensor             # term 1 (reported as the update's loss)
    q: torch.Tensor              # Q(s, a) of the batch
    model_fit: torch.Tensor | None = None   # the forward model's fit (term 3), with pairs


def landing_weight(obs_inv_half) -> torch.Tensor:
    """The distal teacher's weights w (term 3): (h_i / max h)^2 for the observation scaling's
    half-ranges h (given as 1 / h), so that its landing error is a distance in the env's units."""
    half = 1.0 / np.asarray(obs_inv_half, dtype=np.float64)
    return torch.from_numpy(((half / half.max()) ** 2).astype(np.float32))


def logistic(z: torch.Tensor, cfg: AgentConfig) -> torch.Tensor:
    """The paper's reduced-slope logistic 1 / (1 + exp(-m z)): mu in (0, 1)."""
    return torch.sigmoid(z * cfg.mu_slope)


def edge_excitations(rng: np.random.Generator, count: int, act_dim: int, bound: float
                     ) -> torch.Tensor:
    """The teacher's edge excitations a_e (term 3), in [0, 1]: each component at 0 or 1 (even
    odds) with probability `bound`, else uniform in between."""
    shape = (count, act_dim)
    a = rng.random(shape)
    at_bound = rng.random(shape) < bound
    a = np.where(at_bound, (rng.random(shape) < 0.5).astype(np.float64), a)
    return torch.from_numpy(a.astype(np.float32))


def q_value(net: NAFNet, s: torch.Tensor, a_unit: torch.Tensor, cfg: AgentConfig
            ) -> tuple[torch.Tensor, torch.Tensor]:
    """(Q(s, a), mu(s)) with a and mu in the normalised action box [0, 1]."""
    n = net.act_dim
    mu = logistic(net.mu_forward(s), cfg)
    vl = net.vl_forward(s)
    v = vl[:, 0]
    L = l_matrix(*l_factors(vl[:, 1:], n, cfg))
    y = torch.bmm(L.transpose(1, 2), (a_unit - mu).unsqueeze(2)).squeeze(2)   # L^T (a - mu)
    return v - 0.5 * y.square().sum(1), mu


def losses(net: NAFNet, target: NAFNet, batch: torch.Tensor, pairs: torch.Tensor | None,
           cfg: AgentConfig, action_low: torch.Tensor, action_scale: torch.Tensor,
           landing_weight: torch.Tensor | None = None, edge: torch.Tensor | None = None
           ) -> Losses:
    """The objective on a replay batch (and, once the pair ring holds a batch, the pairs).
    landing_weight: the distal teacher's per-dimension weights w (None: all 1); edge: the edge
    excitations a_e in [0, 1] (term 3; None: no such block)."""
    d, n = net.obs_dim, net.act_dim
    s, a = batch[:, :d], batch[:, d:d + n]
    r, not_done, s2 = batch[:, d + n], batch[:, d + n + 1], batch[:, d + n + 2:]
    with torch.no_grad():
        y = r + cfg.gamma * not_done * target.vl_forward(s2)[:, 0]
    q, mu = q_value(net, s, (a - action_low) / action_scale, cfg)
    td = (q - y).square().mean()
    total, fit = td, None
    if pairs is not None:
        s_p, a_p = pairs[:, :d], pairs[:, d:]
        mu_p = logistic(net.mu_forward(s_p), cfg)
        if cfg.hindsight_bc > 0:
            total = total + cfg.hindsight_bc * (mu_p - a_p).square().sum(1).mean()
        if cfg.hindsight_model > 0:
            fit = (net.model_forward(a_p) - s_p).square().sum(1).mean()
            frozen = ([w.detach() for w in net.model_weights],
                      [b.detach() for b in net.model_biases])
            w = 1.0 if landing_weight is None else landing_weight
            blocks = [(mu_p, s_p), (mu, s)]
            if edge is not None:
                s_e = mlp(edge, *frozen)
                blocks.append((logistic(net.mu_forward(s_e), cfg), s_e))
            teacher = sum(((mlp(m, *frozen) - obs).square() * w).sum(1).mean()
                          for m, obs in blocks)
            total = total + fit + cfg.hindsight_model * teacher
    return Losses(total, td, q, fit)
