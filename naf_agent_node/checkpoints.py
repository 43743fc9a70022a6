"""Checkpoint files: atomic save, validated safe load, rotation and fallback. ROS-free.

A checkpoint is a dict of tensors and plain values (``NAFAgent.state_dict``) written with
``torch.save`` and read with ``torch.load(weights_only=True)``, which runs no code from the
file. What is in it is the agent's business; this module only knows the envelope (format and
version) and the files.
"""
from __future__ import annotations

import os
import pathlib
import shutil
import tempfile
import warnings
from typing import Callable

import torch

FORMAT = 'muscle_naf/naf_agent'
VERSION = 2
PREVIOUS = 'checkpoint_previous.pt'
REQUIRED = ('obs_dim', 'act_dim', 'config_json', 'net', 'target', 'optim', 'counters')


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be loaded (corrupt, foreign, unsafe or of other shapes)."""


def save_atomic(state: dict, path, before_replace: Callable[[], None] | None = None
                ) -> pathlib.Path:
    """torch.save to a temp file in the same folder, fsync, then os.replace: a reader sees the
    old file or the new one, never half of one. before_replace: called once the temp file is
    complete, just before it replaces path (rotation keeps the file being replaced)."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + '.', suffix='.tmp', dir=path.parent)
    try:
        with os.fdopen(fd, 'wb') as f:
            torch.save(state, f)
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


def read_checkpoint(path) -> dict:
    """The checkpoint's dict, checked to be ours, of this version and complete; else
    CheckpointError with a one-line reason."""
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
    if not isinstance(st, dict) or st.get('format') != FORMAT:
        raise CheckpointError(f'{path}: not a muscle_naf NAF agent checkpoint')
    if st.get('version') != VERSION:
        raise CheckpointError(f'{path}: checkpoint version {st.get("version")!r}; this code '
                              f'reads version {VERSION} only')
    missing = [k for k in REQUIRED if k not in st]
    if missing:
        raise CheckpointError(f'{path}: checkpoint lacks {", ".join(missing)}')
    return st


def candidates(path, fallback: bool) -> list[pathlib.Path]:
    """path, then (with fallback) the checkpoint_previous.pt next to it."""
    first = pathlib.Path(path)
    out = [first]
    previous = first.parent / PREVIOUS
    if fallback and previous.resolve() != first.resolve():
        out.append(previous)
    return out


def load_with_fallback(path, fallback: bool, load: Callable, warn: Callable[[str], None] = print):
    """load(path) (e.g. NAFAgent.load, or read_checkpoint to validate only); if that raises
    CheckpointError and fallback is set, load(checkpoint_previous.pt next to it).

    Returns (load's result, path used, [paths found bad]); raises CheckpointError (one line,
    naming every file tried) when none is usable."""
    bad, reasons = [], []
    tried = candidates(path, fallback)
    for candidate in tried:
        if candidate is not tried[0] and not candidate.is_file():
            continue
        try:
            result = load(candidate)
        except CheckpointError as err:
            bad.append(candidate)
            reasons.append(str(err))
            continue
        if bad:
            warn(f'{reasons[0]}; using the previous good checkpoint {candidate}')
        return result, candidate, bad
    raise CheckpointError('; '.join(reasons) + ('' if len(reasons) > 1 or not fallback
                                                else f' (and no {PREVIOUS} to fall back to)'))


def rotate(latest, previous):
    """Make previous the current latest (a hard link, so latest never disappears; a copy
    where the file system has no hard links)."""
    latest, previous = pathlib.Path(latest), pathlib.Path(previous)
    if not latest.is_file():
        return
    tmp = previous.with_name(previous.name + '.link')
    if tmp.exists():
        tmp.unlink()
    try:
        os.link(latest, tmp)
    except OSError:
        shutil.copyfile(latest, tmp)
    os.replace(tmp, previous)
