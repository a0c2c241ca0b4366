"""Keeps numba's on-disk cache of bevkit's kernels in step with their sources.

numba drops a cached kernel when its own source file changes, but not when something it
compiled in from another module does: `traffic._overlapping_pairs` carries its own copy of
`geometry.quads_overlap`, `town`'s kernels of `geometry.wrap_angle_scalar`, `traffic._grant`
the light states of `town`. After an edit of geometry.py the traffic kernel would go on running
the old test from the cache. So, once per process (at `import bevkit`), the contents of every
bevkit module that uses numba are hashed, and when the digest differs from the one stored with
the cache, bevkit's cached kernels are deleted (they compile again on first use) and the new
digest is stored. Where the package folder is read-only, nothing is checked: such an install is
not being edited. With NUMBA_CACHE_DIR set, the cache lives there and this check does not see
it; clear that folder after editing a kernel.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent
STAMP = PACKAGE / "__pycache__" / "numba-kernels.sha256"


def kernel_sources_digest() -> str:
    """SHA-256 over the path and contents of every bevkit module that imports numba."""
    h = hashlib.sha256()
    for path in sorted(PACKAGE.rglob("*.py")):
        text = path.read_bytes()
        if b"from numba import" in text:
            h.update(str(path.relative_to(PACKAGE)).encode() + b"\0" + text)
    return h.hexdigest()


def refresh() -> bool:
    """Delete bevkit's cached kernels when a kernel module changed; True when it did."""
    try:
        digest = kernel_sources_digest()
        if STAMP.exists() and STAMP.read_text() == digest:
            return False
        for cached in [*PACKAGE.rglob("__pycache__/*.nbi"), *PACKAGE.rglob("__pycache__/*.nbc")]:
            cached.unlink(missing_ok=True)
        STAMP.parent.mkdir(exist_ok=True)
        STAMP.write_text(digest)
        return True
    except OSError:  # a read-only install, or a race with another process: leave it be
        return False
