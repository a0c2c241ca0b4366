"""Checking that a checkpoint's recorded spec matches what the caller needs."""

from __future__ import annotations

from bevkit import BevkitError


def _norm(v):
    if isinstance(v, (list, tuple)):
        return [_norm(x) for x in v]
    if isinstance(v, dict):
        return {k: _norm(x) for k, x in v.items()}
    return v


def check_spec(spec: dict, expected: dict, who: str) -> None:
    """Refuse a checkpoint ``spec`` that differs from ``expected`` in any field ``expected``
    names (lists and tuples compare equal), with a one-line :class:`BevkitError` naming it."""
    for key, want in expected.items():
        if key not in spec:
            raise BevkitError(f"{who} records no '{key}' (expected {want!r}); it was written by "
                              "another model or an older bevkit")
        if _norm(spec[key]) != _norm(want):
            raise BevkitError(f"{who} mismatch in '{key}': checkpoint has {_norm(spec[key])!r}, "
                              f"expected {_norm(want)!r}")
