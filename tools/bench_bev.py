"""Time the privileged BEV (SPEC 7) in a busy Town03 scene: 60 vehicles, 100 pedestrians, many
ego poses along lanes, one core. Prints {"bev_ms": {"paper": ..., "cpu": ..., "tiny": ...}, ...}.

    .venv/bin/python tools/bench_bev.py [--frames 200] [--town Town03]

`bench_bev` (importable from here or from bevkit.render.bev) returns the same dict.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bevkit.render.bev import bench_bev  # noqa: E402

__all__ = ["bench_bev", "main"]


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--town", default="Town03")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    res = bench_bev(a.frames, a.town, seed=a.seed)
    print(json.dumps(res))
    return res


if __name__ == "__main__":
    main()
