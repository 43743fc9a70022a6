"""The optimiser step: block masks, the non-finite guard, fused Adam. ROS-free.

torch.optim.Adam holds the state (so its state_dict is the checkpoint format), but is stepped
through its fused kernel directly: ``Adam.step`` costs ~150 us of Python per call here, the
kernel ~30 us. All parameters share one step-count tensor (they are always stepped together),
so one add_ advances all.
"""
from __future__ import annotations

import math

import torch


class NonFiniteError(RuntimeError):
    """A loss, gradient or action became NaN/inf. Raised before anything is applied."""


def check_finite(loss: float, q: float, nonfinite: float, where: str):
    """The non-finite guard on an update's host read (before anything is applied)."""
    if nonfinite != 0 or not (math.isfinite(loss) and math.isfinite(q)):
        raise NonFiniteError(f'non-finite update {where}: loss={loss}, mean q={q}, '
                             f'non-finite gradients={bool(nonfinite)}; weights left unchanged')


class GuardedAdam:
    """Adam over params with per-parameter block masks on the gradients (None = unmasked)."""

    def __init__(self, params: list, masks: list, lr: float, eps: float):
        self.params = list(params)
        self.optim = torch.optim.Adam(self.params, lr=lr, eps=eps, fused=True)
        for p in self.params:
            self.optim.state[p] = {
                'step': torch.tensor(0.0, dtype=torch.float32),
                'exp_avg': torch.zeros_like(p, memory_format=torch.preserve_format),
                'exp_avg_sq': torch.zeros_like(p, memory_format=torch.preserve_format)}
        self.masked_idx = [i for i, m in enumerate(masks) if m is not None and not bool(m.all())]
        self.masks = [masks[i] for i in self.masked_idx]
        self.eps = eps
        self._found = torch.zeros(1)
        self._one = torch.ones(1)
        self.bind()

    def bind(self):
        """(Re)share the state tensors: after construction and after load_state_dict."""
        st = [self.optim.state[p] for p in self.params]
        self.exp_avgs = [x['exp_avg'] for x in st]
        self.exp_avg_sqs = [x['exp_avg_sq'] for x in st]
        step = st[0]['step']
        for x in st:
            x['step'] = step
        self.step_count = step
        self._steps = [step] * len(st)
        self.betas = tuple(self.optim.param_groups[0]['betas'])

    def state_dict(self) -> dict:
        return self.optim.state_dict()

    def load_state_dict(self, state: dict):
        self.optim.load_state_dict(state)
        self.bind()

    def step(self, grads: list, loss: torch.Tensor, q: torch.Tensor, lr: float,
             extra: list | None = None, where: str = '') -> list[float]:
        """Mask, check, step. Returns [loss, mean q, *extra] read from the device in one read
        (which is also the guard); raises NonFiniteError, changing nothing, if any of loss, q
        or the gradients is not finite."""
        if self.masked_idx:   # keep the fused networks apart: zero cross-block gradients
            torch._foreach_mul_([grads[i] for i in self.masked_idx], self.masks)
        self._found.zero_()
        torch._amp_foreach_non_finite_check_and_unscale_(grads, self._found, self._one)
        vals = torch.stack([loss.detach(), q.detach().mean(), self._found[0],
                            *[x.detach() for x in extra or []]]).tolist()
        check_finite(vals[0], vals[1], vals[2], where)
        self.step_count.add_(1)
        torch._fused_adam_(self.params, grads, self.exp_avgs, self.exp_avg_sqs, [], self._steps,
                           amsgrad=False, lr=lr, beta1=self.betas[0], beta2=self.betas[1],
                           weight_decay=0.0, eps=self.eps, maximize=False,
                           grad_scale=None, found_inf=None)
        return [vals[0], vals[1], *vals[3:]]
