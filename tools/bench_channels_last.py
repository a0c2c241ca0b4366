"""Inference speed of the perception models in the two conv memory layouts.

    python tools/bench_channels_last.py [--json] [--presets cpu] [--device cpu] [--threads 1]
                                        [--reps 15]

For each preset and each perception model (random weights, the inputs of
``tools/bench_models.py``), the inference time per frame at batch 1 under ``torch.no_grad()``
with the conv weights in PyTorch's default layout (``contiguous_format``, NCHW) and in
``channels_last`` (NHWC), the ratio, and the largest logit difference between the two. The two
layouts are timed alternately, call after call, so load from other jobs falls on both alike;
the figures are medians over ``--reps`` calls of each after 3 warm-up calls of each, of the wall
time (``*_ms``) and of the process CPU time (``*_cpu_ms``; with one thread, the time the call
computed, which other jobs sharing the cores barely change: the speedup is taken from it).

``default`` says which layout the model class builds with: the red-light classifier is built
channels-last (bevkit.models.redlight), because this benchmark measured 1.2x less CPU time a
frame on one thread; SimpleBEV and the route model gained about 1.1x and stay in the default
layout.
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_models import MODELS, _setup  # noqa: E402  (same folder, shared model set-up)


def _layout(model) -> str:
    import torch
    w = next(p for p in model.parameters() if p.dim() == 4)
    return "channels_last" if w.is_contiguous(memory_format=torch.channels_last) and \
        not w.is_contiguous() else "contiguous_format"


def measure(model_name: str, preset: str, device: str, reps: int) -> dict:
    import torch
    torch.manual_seed(0)
    dev = torch.device(device)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    model, _, inputs, _ = _setup(model_name, preset, 1, dev)
    default = _layout(model)
    variants = {"contiguous_format": copy.deepcopy(model).to(memory_format=torch.contiguous_format),
                "channels_last": copy.deepcopy(model).to(memory_format=torch.channels_last)}
    times = {k: [] for k in variants}
    cpu = {k: [] for k in variants}
    with torch.no_grad():
        logits = {k: m.eval()(*inputs) for k, m in variants.items()}
        for i in range(3 + reps):
            for k, m in variants.items():
                t0, c0 = time.perf_counter(), time.process_time()
                m(*inputs)
                sync()
                if i >= 3:
                    times[k].append(time.perf_counter() - t0)
                    cpu[k].append(time.process_time() - c0)
    ms = {k: statistics.median(v) * 1e3 for k, v in times.items()}
    cms = {k: statistics.median(v) * 1e3 for k, v in cpu.items()}
    diff = float((logits["channels_last"] - logits["contiguous_format"]).abs().max())
    return {"model": model_name, "preset": preset, "default": default,
            "nchw_ms": round(ms["contiguous_format"], 2),
            "channels_last_ms": round(ms["channels_last"], 2),
            "nchw_cpu_ms": round(cms["contiguous_format"], 2),
            "channels_last_cpu_ms": round(cms["channels_last"], 2),
            "speedup": round(cms["contiguous_format"] / cms["channels_last"], 3),
            "max_logit_diff": diff, "reps": reps}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--presets", default="cpu")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    import os

    import torch
    torch.set_num_threads(a.threads)
    rows = [measure(m, p, a.device, a.reps) for p in a.presets.split(",") for m in MODELS]
    res = {"meta": {"torch": torch.__version__, "threads": torch.get_num_threads(),
                    "device": a.device, "loadavg_1m_end": round(os.getloadavg()[0], 2)},
           "rows": rows}
    if a.json:
        print(json.dumps(res, indent=2))
    else:
        print("| preset | model | built as | NCHW ms (CPU ms) | channels-last ms (CPU ms) | "
              "speedup (CPU) | max logit diff |")
        print("|---|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['preset']} | {r['model']} | {r['default']} | {r['nchw_ms']:.1f} "
                  f"({r['nchw_cpu_ms']:.1f}) | {r['channels_last_ms']:.1f} "
                  f"({r['channels_last_cpu_ms']:.1f}) | {r['speedup']:.2f}x | "
                  f"{r['max_logit_diff']:.1e} |")
    return res


if __name__ == "__main__":
    main()
