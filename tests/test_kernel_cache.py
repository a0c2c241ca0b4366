"""numba's on-disk cache follows edits of kernels that other modules' kernels compile in
(`bevkit/kernel_cache.py`): without the refresh, the traffic kernel below would keep running
the old overlap test from the cache."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import bevkit

PROBE = """
import sys
sys.path.insert(0, {root!r})
import numpy as np
import bevkit
assert bevkit.__file__.startswith({root!r}), bevkit.__file__
from bevkit.geometry import box_corners
from bevkit.sim.traffic import _overlapping_pairs
xy = np.array([[0.0, 0.0], [3.0, 0.0]])   # two 2 m x 1 m boxes 1 m apart: no overlap
corners = box_corners(xy, [0.0, 0.0], [2.0, 2.0], [1.0, 1.0])
print(_overlapping_pairs(xy, corners, np.full((2, 2), 100.0)))
"""


def test_an_edit_of_a_kernel_another_module_compiles_in_reaches_the_cached_caller(tmp_path):
    src = Path(bevkit.__file__).parent
    shutil.copytree(src, tmp_path / "bevkit", ignore=shutil.ignore_patterns(
        "__pycache__", "agents", "*.pt", "*.png", "*.json", "*.md"))

    def probe() -> str:
        out = subprocess.run([sys.executable, "-c", PROBE.format(root=str(tmp_path))],
                             capture_output=True, text=True, check=True)
        return out.stdout.strip()

    assert probe() == "[]"
    assert list((tmp_path / "bevkit").rglob("traffic._overlapping_pairs-*.nbc"))  # cached
    geometry = tmp_path / "bevkit" / "geometry.py"
    text = geometry.read_text()
    separated = "            if a_hi < b_lo or b_hi < a_lo:\n                return False\n"
    assert separated in text
    # every pair now overlaps: the separating-axis test never separates
    geometry.write_text(text.replace(separated, separated.replace(" or ", " and ")))
    assert probe() == "[(0, 1)]"
