"""The C++ update kernel (``backward: cpp``): build, load, bind to an update state. ROS-free.

``csrc/naf_update.cpp`` does one NAF update (TD target, forward, hand-written backward of
``objective.py``'s terms, the non-finite guard, fused Adam) in ATen, with the GIL released;
``test_naf_kernel.py`` checks it against the objective under autograd.

It is compiled on first use with torch.utils.cpp_extension (g++ and ninja; about 15 s) into
``csrc/build/`` beside the source (gitignored; where that is not writable, and whenever
``$TORCH_EXTENSIONS_DIR`` is set, into torch's extension cache instead), in a folder whose
name carries a hash of the source, its path and torch's version, so an edited source,
another checkout or another torch gets its own build, and concurrent processes share one
(torch locks the folder). Not in ``~/.cache``: a node must not write to its user's home.
``tools/setup.sh`` builds it once (``python -m naf_agent_node.kernel``). Where it cannot be
built (no compiler), ``load()`` returns None with the reason, and the agent falls back to
``backward: autograd`` with a warning: the same maths, slower.
"""
from __future__ import annotations

import hashlib
import os
import pathlib
import shutil
import sys
import threading
from dataclasses import dataclass

import torch

from .networks import tril_pairs

SOURCE = pathlib.Path(__file__).resolve().with_name('csrc') / 'naf_update.cpp'

_lock = threading.Lock()
_module = None
_failure: str | None = None


def build_name() -> str:
    """The build's folder name: a hash of the source, its path and torch's version. The
    path is in it because torch's ninja file names the source by path: two checkouts sharing
    one folder would rebuild each other's build at every load."""
    digest = hashlib.sha256(SOURCE.read_bytes() + str(SOURCE).encode()
                            + torch.__version__.encode()).hexdigest()[:12]
    return f'muscle_naf_update_{digest}'


def load(verbose: bool = False):
    """The compiled module, built if needed; None if it cannot be built (see failure())."""
    global _module, _failure
    with _lock:
        if _module is not None or _failure is not None:
            return _module
        try:
            _ninja_on_path()
            from torch.utils.cpp_extension import load as cpp_load
            name = build_name()
            _module = cpp_load(name=name, sources=[str(SOURCE)], extra_cflags=['-O3'],
                               build_directory=_build_directory(name), verbose=verbose)
        except Exception as e:  # noqa: BLE001 - a missing compiler/ninja, a build error, ...
            lines = [x.strip() for x in str(e).strip().splitlines() if x.strip()]
            # the compiler's own first error line, else torch's summary
            errors = [x for x in lines if 'error:' in x] + [x for x in lines if 'rror' in x]
            detail = (errors or lines or [type(e).__name__])[0]
            _failure = f'{type(e).__name__}: {detail[:300]}'
        return _module


def _build_directory(name: str) -> str | None:
    """csrc/build/<name> (made here), or None for torch's own choice: when
    $TORCH_EXTENSIONS_DIR is set, or where the package's folder is not writable."""
    if os.environ.get('TORCH_EXTENSIONS_DIR'):
        return None
    folder = SOURCE.parent / 'build' / name
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    return str(folder) if os.access(folder, os.W_OK) else None


def _ninja_on_path():
    """torch runs `ninja` from PATH; the pinned ninja wheel's binary may not be on it (a venv
    used without activating it)."""
    if shutil.which('ninja') is None:
        try:
            import ninja
        except ImportError:
            return
        os.environ['PATH'] = ninja.BIN_DIR + os.pathsep + os.environ.get('PATH', '')


def failure() -> str | None:
    """Why load() returned None (None if it did not, or was not called yet)."""
    return _failure


@dataclass
class UpdateState:
    """Everything one update reads and writes, as the agent's live tensors (shared memory: the
    kernel writes the parameters and Adam's state in place and reads the replay rings where
    they are). The agent builds it (NAFAgent.update_state) and rebuilds it after anything
    replaces those tensors (a checkpoint load)."""
    options: dict               # obs_dim, act_dim, gamma, mu_slope, l_diag, l_diag_eps,
                                # unit_bounds, hindsight_bc, hindsight_model,
                                # adam_eps, beta1, beta2, num_threads, flush_denormal
    params: list                # net.parameters() order (networks.NAFNet)
    exp_avgs: list
    exp_avg_sqs: list
    step: torch.Tensor          # Adam's step count, shared by all parameters
    layers: list                # [mu layers, vl layers, forward model layers]
    masked_idx: list            # parameters whose gradients are block-masked, and their masks
    masks: list
    target_v: list              # the target net's V block: weights, then biases (views)
    replay: torch.Tensor        # the back ring of transitions
    pairs: torch.Tensor         # the back ring of (achieved observation, action) pairs
    action_low: torch.Tensor    # the env's action box: a_unit = (a - low) / scale
    action_scale: torch.Tensor
    landing_weight: torch.Tensor  # the distal teacher's per-dimension weights (objective.py)


def _tril_helpers(n: int) -> list:
    """L's strictly-lower (row, col) indices and their one-hot maps to columns and rows: the
    kernel forms L^T (a - mu) without forming L."""
    rows, cols = tril_pairs(n)
    k = len(rows)
    scatter, rows_onehot = torch.zeros(k, n), torch.zeros(k, n)
    if k:
        scatter[torch.arange(k), cols] = 1.0
        rows_onehot[torch.arange(k), rows] = 1.0
    return [rows, cols, scatter, rows_onehot]


def bind(state: UpdateState):
    """An UpdateKernel on these tensors, or None if the module cannot be built."""
    mod = load()
    if mod is None:
        return None
    helpers = _tril_helpers(int(state.options['act_dim'])) + [
        state.action_low, state.action_scale, state.landing_weight]
    return mod.UpdateKernel(state.options, state.params, state.exp_avgs, state.exp_avg_sqs,
                            state.step, state.layers, state.masked_idx, state.masks,
                            state.target_v, state.replay, state.pairs, helpers)


def main(argv=None) -> int:
    """Build (or find) the kernel; exit 1 with the reason if it cannot be built."""
    verbose = '--verbose' in (argv if argv is not None else sys.argv[1:])
    mod = load(verbose=verbose)
    if mod is None:
        print(f'naf update kernel: NOT available ({failure()}); agents with backward: cpp '
              f'fall back to backward: autograd', file=sys.stderr)
        return 1
    print(f'naf update kernel: ready ({build_name()})')
    return 0


if __name__ == '__main__':
    sys.exit(main())
