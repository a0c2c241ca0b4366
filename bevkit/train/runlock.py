"""One trainer per run folder. Two processes started on the same ``--out`` would both resume from
its ``last.pt`` and overwrite each other's checkpoints, so the second is refused while the first
runs. The lock is an advisory ``flock`` on the run folder itself: it writes nothing into the
folder, and the operating system drops it when the process ends, however it ends, so a killed
run never leaves a stale lock behind. Under torchrun only rank 0 takes it (the ranks share the
folder)."""

from __future__ import annotations

import functools
import inspect
import os
from pathlib import Path

from bevkit import BevkitError

_held: dict[str, int] = {}      # run folder (real path) -> the descriptor holding its lock


def claim(out: str | Path) -> None:
    """Lock the existing run folder ``out`` for this process until the trainer returns; a
    trainer calls it right after creating the folder (a no-op if this process holds it)."""
    try:
        import fcntl
    except ImportError:          # no flock (Windows): run unguarded
        return
    key = os.path.realpath(out)
    if key in _held or int(os.environ.get("RANK", "0")) != 0:
        return
    fd = os.open(key, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise BevkitError(f"{out} is being trained by another process (`fuser {out}` names "
                          f"it): wait for it to finish or stop it, or choose another "
                          f"--out") from None
    _held[key] = fd


def release(out: str | Path) -> None:
    fd = _held.pop(os.path.realpath(out), None)
    if fd is not None:
        os.close(fd)             # closing the descriptor drops the lock


def one_trainer_per_run(fn):
    """Decorate a trainer whose ``out`` argument is its run folder and which `claim`s it once
    created (after its input checks, so bad input still writes nothing): the claim is released
    when the trainer returns or fails."""
    sig = inspect.signature(fn)

    @functools.wraps(fn)
    def locked(*args, **kwargs):
        bound = sig.bind(*args, **kwargs)
        bound.apply_defaults()
        try:
            return fn(*args, **kwargs)
        finally:
            release(bound.arguments["out"])
    return locked
