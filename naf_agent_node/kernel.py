"""The C++ update kernel (``backward: cpp``): build, load, bind to an agent. ROS-free.

``csrc/naf_update.cpp`` does one NAF update (TD target, forward, hand-written backward,
non-finite guard, fused Adam, policy average) in ATen, with the GIL released. It is the
``backward: manual`` maths op for op; ``test_naf_kernel.py`` checks it against autograd.

It is compiled on first use with torch.utils.cpp_extension (g++ and ninja; about 15 s) into
``csrc/build/`` beside the source (gitignored; where that is not writable, and whenever
``$TORCH_EXTENSIONS_DIR`` is set, into torch's extension cache instead), in a folder whose
name carries a hash of the source, its path and torch's version, so an edited source,
another checkout or another torch gets its own build, and concurrent processes share one
(torch locks the folder). Not in ``~/.cache``: a node must not write to its user's home.
``tools/setup.sh`` builds it once (``python -m naf_agent_node.kernel``). Where it cannot be
built (no compiler), ``load()`` returns None with the reason, and the agent falls back to
``backward: manual`` with a warning: the same maths, ~1.6x the update time.
"""
from __future__ import annotations

import hashlib
import os
import pathlib
import shutil
import sys
import threading

import torch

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


def bind(agent):
    """An UpdateKernel on the agent's live tensors (parameters, Adam state, replay, target),
    or None if the module cannot be built. Rebind after anything replaces those tensors
    (NAFAgent._bind_optim_state does)."""
    mod = load()
    if mod is None:
        return None
    c = agent.config
    net = agent.net
    opt = {
        'obs_dim': agent.obs_dim, 'act_dim': agent.act_dim, 'gamma': c.gamma,
        'mu_slope': c.mu_slope, 'loss': c.loss, 'huber_delta': c.huber_delta,
        'l_diag': c.l_diag, 'l_diag_eps': c.l_diag_eps, 'l_scale': c.l_scale,
        'l_preact_clip': c.l_preact_clip, 'v_output_relu': c.v_output_relu,
        'unit_bounds': agent._unit_bounds, 'l_input_action': net.l_input_action,
        'hindsight_bc': c.hindsight_bc, 'hindsight_bc_loss': c.hindsight_bc_loss,
        'hindsight_model': c.hindsight_model, 'hindsight_model_batch': c.hindsight_model_batch,
        'grad_clip': c.grad_clip, 'adam_eps': c.adam_eps, 'beta1': agent._betas[0],
        'beta2': agent._betas[1], 'tau': c.tau, 'num_threads': c.num_threads,
        'flush_denormal': c.flush_denormal,
    }
    layers = [len(net.mu_weights), len(net.vl_weights), len(net.model_weights)]
    params = [p.detach() for p in agent._params]
    tv_w, tv_b = agent._target_v_block()
    helpers = [agent._rows, agent._cols, agent._scatter, agent._rows_onehot,
               agent._low_t, agent._scale_t]
    avg = [p.detach() for p in agent._avg_params]
    soft = agent._target_params if c.target_update == 'soft' else []
    return mod.UpdateKernel(opt, params, agent._exp_avgs, agent._exp_avg_sqs, agent._step,
                            layers, agent._masked_idx, agent._masks, tv_w + tv_b,
                            agent.buffer, agent.bc_buffer, helpers, avg, soft)


def main(argv=None) -> int:
    """Build (or find) the kernel; exit 1 with the reason if it cannot be built."""
    verbose = '--verbose' in (argv if argv is not None else sys.argv[1:])
    mod = load(verbose=verbose)
    if mod is None:
        print(f'naf update kernel: NOT available ({failure()}); agents with backward: cpp '
              f'fall back to backward: manual', file=sys.stderr)
        return 1
    print(f'naf update kernel: ready ({build_name()})')
    return 0


if __name__ == '__main__':
    sys.exit(main())
