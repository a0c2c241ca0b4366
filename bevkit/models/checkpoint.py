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


def load_checkpoint(path, fix: str, map_location="cpu"):
    """``torch.load(path, weights_only=True)``, refusing a truncated or corrupt file with a
    one-line :class:`BevkitError` that names it and ends with ``fix`` (what to do about it).

    torch's zip reader does not check the CRC-32 of the records, so a flipped byte inside a
    tensor loads silently as a wrong weight; `zipfile.testzip` checks every record first
    (a pass over the file, ~50 ms for 50 MB)."""
    import zipfile
    import torch
    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
        if bad is not None:
            raise ValueError(f"bad CRC-32 in record '{bad}'")
        return torch.load(path, weights_only=True, map_location=map_location)
    except Exception as e:  # noqa: BLE001  (any failure to read means the same to the user)
        why = str(e).splitlines()[0][:80] if str(e) else type(e).__name__
        raise BevkitError(f"{path}: truncated or corrupt checkpoint ({why}); {fix}") from None
