"""The CPU's denormal mode, which is per thread: updates flush denormal floats to zero (config
flush_denormal: Adam's second moments of near-dead weights decay into denormals, ~8x slower
in the fused Adam step), and leave the calling thread's own numerics as they were."""
from __future__ import annotations

import contextlib
import sys

import torch


def flushing_now() -> bool:
    """Whether this thread's CPU flushes denormal results to zero."""
    tiny = sys.float_info.min
    return tiny / 2 == 0.0


@contextlib.contextmanager
def flushing_denormals(enabled: bool):
    """Denormals flushed to zero inside, the thread's mode restored after."""
    if not enabled or flushing_now():
        yield
        return
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(False)
