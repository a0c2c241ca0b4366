"""Perception-model figures (SPEC 11): parameters, latency, training throughput, peak memory.

    python tools/bench_models.py [--json] [--presets cpu,paper] [--device cpu|cuda]
                                 [--threads 1] [--train-batch N] [--budget-s 10]
                                 [--redlight-backbones resnet10t,...]

For each preset and each of the three perception models - SimpleBEV (4 classes: road, lane,
vehicle, pedestrian; three cameras), the route transformer and the red-light classifier - with
random weights (nothing is downloaded) and random inputs of the model's own input size:

- params: parameter count.
- infer_ms: inference time per frame, batch 1, ``model.eval()`` under ``torch.no_grad()``,
  median over ``infer_reps`` calls after ``infer_warmup`` warm-up calls. One SimpleBEV frame is
  the three cameras; one route frame is the two masks plus five waypoints; one red-light frame
  is the preset config's cameras (cpu: front and right at the recorded size, the far-side crop
  cut from the front).
- train_samples_per_s: ``model.train()``, one AdamW step (zero_grad, forward, the model's own
  ``loss``, backward, ``optimizer.step``) at batch ``train_batch``; samples/s = batch / median
  step time over ``train_steps`` steps after ``train_warmup`` warm-up steps (the first step
  allocates the AdamW state).
- infer_peak_mb / train_peak_mb: peak memory of the measurement loop. On CPU this is the peak
  RSS growth: ``getrusage(RUSAGE_SELF).ru_maxrss`` after the loop minus the current RSS
  (``VmRSS``) after model construction and input allocation, each measurement in a fresh
  subprocess of this script so no earlier allocation hides it; where the kernel allows, the
  RSS high-water mark is reset to the current RSS at the baseline (``/proc/self/clear_refs``,
  reported as ``peak_reset``). The growth includes one-off runtime allocations made by the
  first calls (kernel caches, allocator arenas: about 15 MB for the tiny models). On CUDA it
  is ``torch.cuda.max_memory_allocated`` minus the memory allocated at the baseline (the peak
  counter is reset there).

``--redlight-backbones A,B`` adds a row ``redlight:A`` per timm backbone: the preset's red-light
classifier with only its backbone changed (`bevkit train redlight --backbone`), beside the
preset's own in the same run.

Repeat counts adapt to the time each call takes: after the warm-up, a loop runs at most
``--infer-reps`` / ``--train-steps`` iterations, fewer when they would exceed ``--budget-s``
seconds, never fewer than 2 (the paper SimpleBEV gets 1 warm-up and 2 timed calls of each
kind). The counts used are part of the output. ``--threads`` sets ``torch.set_num_threads`` (and
OMP/MKL threads) in every measurement process. The meta records torch and timm versions,
threads, device, date and the machine load average before and after; each row also records
the 1-minute load average at the end of its inference and training loops (other jobs sharing
the cores inflate the times).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

MODELS = ("simplebev", "route_transformer", "redlight")
DEFAULT_PRESETS = ("cpu", "paper")
INFER_WARMUP = 3
TRAIN_WARMUP = 2


# -------------------------------------------------------------------------------------------------
# measurement (runs in a fresh subprocess per model and kind)
# -------------------------------------------------------------------------------------------------
def _rss_mb() -> float | None:
    """Current resident set size in MB (Linux ``/proc``), or None elsewhere."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def _maxrss_mb() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / (1024.0 * 1024.0) if sys.platform == "darwin" else r / 1024.0   # bytes vs kB


def _reset_peak_rss() -> bool:
    """Reset the RSS high-water mark (hence ru_maxrss) to the current RSS, Linux >= 4.0."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _setup(model_name: str, preset: str, batch: int, device):
    """(model, config summary dict, inputs tuple, loss closure) for one model."""
    import torch

    g = torch.Generator().manual_seed(0)
    if model_name == "simplebev":
        from bevkit.models import simplebev as m

        cfg = m.preset_config(preset, classes=m.THESIS_CLASSES_4)
        model = m.SimpleBEV(cfg)
        images = torch.rand(batch, model.n_cams, 3, cfg.image_height, cfg.image_width,
                            generator=g)
        target = (torch.rand(batch, cfg.n_classes, cfg.out_size, cfg.out_size,
                             generator=g) < 0.2).float()
        pw = m.pos_weight_for(cfg.classes).to(device)
        inputs = (images.to(device),)
        target = target.to(device)

        def loss_fn(out):
            return m.loss(out, target, pw)

        summary = {"backbone": cfg.backbone, "cameras": model.n_cams,
                   "image_hw": [cfg.image_height, cfg.image_width], "grid": cfg.grid,
                   "z_bins": cfg.z_bins, "feat_dim": cfg.feat_dim, "bev_dim": cfg.bev_dim,
                   "out_size": cfg.out_size, "classes": list(cfg.classes)}
    elif model_name == "route_transformer":
        from bevkit.models import route_transformer as m

        model = m.build(preset)
        cfg = model.cfg
        S = cfg.bev_px
        masks = (torch.rand(batch, 2, S, S, generator=g) < 0.3).float()
        # five waypoints ahead, 4 to 20 m, small lateral offsets (ego metres, x forward)
        wp = torch.stack([torch.linspace(4.0, 20.0, cfg.n_waypoints).expand(batch, -1),
                          torch.randn(batch, cfg.n_waypoints, generator=g)], -1)
        target = (torch.rand(batch, 1, S, S, generator=g) < 0.1).float().to(device)
        inputs = (masks.to(device), wp.to(device))

        def loss_fn(out):
            return m.loss(out, target)

        summary = {"bev_px": S, "token_grid": cfg.token_grid, "width": cfg.width,
                   "heads": cfg.heads, "layers": cfg.layers, "cross_layers": cfg.cross_layers,
                   "ff_mult": cfg.ff_mult}
    elif model_name.split(":")[0] == "redlight":      # "redlight:NAME": another backbone
        from bevkit.models import redlight as m

        backbone = model_name.partition(":")[2]
        model = m.build(preset, **({"backbone": backbone} if backbone else {}))
        cfg = model.cfg
        w, h = cfg.camera_size            # the recorded size when the model cuts crops
        images = torch.rand(batch, cfg.n_cameras, 3, h, w, generator=g)
        label = (torch.rand(batch, generator=g) < 0.5).float().to(device)
        inputs = (images.to(device),)

        def loss_fn(out):
            return m.loss(out, label)

        summary = {"backbone": cfg.backbone, "image_hw": [cfg.image_height, cfg.image_width],
                   "cameras": list(cfg.cameras), "crops": cfg.to_dict()["crops"]}
    else:
        raise SystemExit(f"unknown model {model_name!r}")
    return model.to(device), summary, inputs, loss_fn


def _timed_loop(fn, sync, warmup: int, reps: int, budget_s: float) -> tuple[list[float], int]:
    """Warm-up calls, then timed calls (seconds each); counts adapt to ``budget_s``."""
    done_warm, last = 0, 0.0
    for i in range(warmup):
        t0 = time.perf_counter()
        fn()
        sync()
        last = time.perf_counter() - t0
        done_warm += 1
        if last * (warmup - i - 1) > budget_s / 2:   # slow model: one warm-up is enough
            break
    n = max(2, min(reps, int(budget_s / max(last, 1e-6))))
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t0)
    return times, done_warm


def measure(model_name: str, preset: str, kind: str, device: str, threads: int, batch: int,
            reps: int, budget_s: float) -> dict:
    """One measurement (``kind`` 'infer' or 'train'), meant to run in a fresh process."""
    import gc

    import timm
    import torch

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    dev = torch.device(device)
    cuda = dev.type == "cuda"
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    model, summary, inputs, loss_fn = _setup(model_name, preset, batch, dev)
    n_params = sum(p.numel() for p in model.parameters())

    if kind == "infer":
        model.eval()

        def step():
            with torch.no_grad():
                model(*inputs)
        warmup = INFER_WARMUP
    else:
        model.train()
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4)

        def step():
            opt.zero_grad(set_to_none=True)
            loss_fn(model(*inputs)).backward()
            opt.step()
        warmup = TRAIN_WARMUP

    gc.collect()
    mem = {}
    if cuda:
        sync()
        base = torch.cuda.memory_allocated(dev)
        torch.cuda.reset_peak_memory_stats(dev)
        mem["base_mb"] = base / 2**20
    else:
        mem["base_mb"] = _rss_mb()
        mem["peak_reset"] = _reset_peak_rss()
    times, done_warm = _timed_loop(step, sync, warmup, reps, budget_s)
    if cuda:
        mem["peak_mb"] = (torch.cuda.max_memory_allocated(dev) - base) / 2**20
        mem["definition"] = "torch.cuda.max_memory_allocated - allocated at baseline"
    else:
        peak = _maxrss_mb()
        base = mem["base_mb"] if mem["base_mb"] is not None else 0.0
        mem["peak_mb"] = peak - base
        mem["definition"] = "ru_maxrss after - VmRSS at baseline (model + inputs built)"
    med = statistics.median(times)
    return {"model": model_name, "preset": preset, "kind": kind, "params": n_params,
            "config": summary, "batch": batch, "warmup": done_warm, "reps": len(times),
            "median_s": med, "min_s": min(times), "memory": mem,
            "loadavg_1m": round(os.getloadavg()[0], 2),
            "torch": torch.__version__, "timm": timm.__version__,
            "threads": torch.get_num_threads(),
            "device_name": torch.cuda.get_device_name(dev) if cuda else platform.processor()
            or platform.machine()}


def _run_worker(spec: dict, threads: int) -> dict:
    """Run :func:`measure` in a fresh interpreter; returns its JSON result."""
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    p = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--_worker",
                        json.dumps(spec)], capture_output=True, text=True, env=env, cwd=ROOT,
                       check=False)
    if p.returncode != 0:
        raise RuntimeError(f"measurement {spec} failed:\n{p.stderr[-4000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


# -------------------------------------------------------------------------------------------------
# driver
# -------------------------------------------------------------------------------------------------
def bench_models(presets=DEFAULT_PRESETS, device: str = "cpu", threads: int = 1,
                 train_batch: int | None = None, infer_reps: int = 20, train_steps: int = 5,
                 budget_s: float = 10.0, log=None, redlight_backbones=()) -> dict:
    load0 = os.getloadavg()
    t_start = time.perf_counter()
    out: dict = {}
    versions = {}
    for preset in presets:
        tb = train_batch if train_batch is not None else (2 if preset == "paper" else 4)
        out[preset] = {}
        for name in MODELS + tuple(f"redlight:{b}" for b in redlight_backbones):
            rows = {}
            for kind, batch, reps in (("infer", 1, infer_reps), ("train", tb, train_steps)):
                if log:
                    log(f"{preset} {name} {kind} ...")
                spec = {"model_name": name, "preset": preset, "kind": kind, "device": device,
                        "threads": threads, "batch": batch, "reps": reps, "budget_s": budget_s}
                rows[kind] = _run_worker(spec, threads)
            inf, tr = rows["infer"], rows["train"]
            versions = {k: inf[k] for k in ("torch", "timm", "threads", "device_name")}
            out[preset][name] = {
                "params": inf["params"],
                "config": inf["config"],
                "infer_ms": round(inf["median_s"] * 1e3, 2),
                "infer_ms_min": round(inf["min_s"] * 1e3, 2),
                "infer_warmup": inf["warmup"],
                "infer_reps": inf["reps"],
                "infer_peak_mb": round(inf["memory"]["peak_mb"], 1),
                "infer_base_mb": _r(inf["memory"]["base_mb"]),
                "train_batch": tr["batch"],
                "train_step_ms": round(tr["median_s"] * 1e3, 1),
                "train_samples_per_s": round(tr["batch"] / tr["median_s"], 2),
                "train_warmup": tr["warmup"],
                "train_steps": tr["reps"],
                "train_peak_mb": round(tr["memory"]["peak_mb"], 1),
                "train_base_mb": _r(tr["memory"]["base_mb"]),
                "peak_reset": inf["memory"].get("peak_reset"),
                "loadavg_1m": [inf["loadavg_1m"], tr["loadavg_1m"]],
            }
            mem_def = inf["memory"]["definition"]
    out["meta"] = {
        **versions,
        "python": platform.python_version(),
        "device": device,
        "cpu_count": os.cpu_count(),
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "loadavg_start": [round(x, 2) for x in load0],
        "loadavg_end": [round(x, 2) for x in os.getloadavg()],
        "memory_definition": mem_def + ("; each measurement in a fresh subprocess"
                                        if device == "cpu" else ""),
        "optimizer": "AdamW lr 1e-4",
        "weights": "random init (no pretrained backbone)",
        "budget_s": budget_s, "max_infer_reps": infer_reps, "max_train_steps": train_steps,
        "wall_s": round(time.perf_counter() - t_start, 1),
    }
    return out


def _r(x):
    return None if x is None else round(x, 1)


def _config_str(name: str, c: dict) -> str:
    if name == "simplebev":
        return (f"{c['backbone']}, {c['cameras']} x {c['image_hw'][1]}x{c['image_hw'][0]}, "
                f"grid {c['grid']}x{c['grid']}x{c['z_bins']}, feat {c['feat_dim']}, "
                f"bev {c['bev_dim']}, out {c['out_size']} px, {len(c['classes'])} classes")
    if name == "route_transformer":
        return (f"{c['bev_px']} px, {c['token_grid']}x{c['token_grid']} tokens, width "
                f"{c['width']}, {c['heads']} heads, {c['layers']} self + {c['cross_layers']} "
                "cross layers")
    return f"{c['backbone']}, {c['image_hw'][1]}x{c['image_hw'][0]}"


def format_table(res: dict) -> str:
    meta = res["meta"]
    lines = [(f"torch {meta['torch']}, timm {meta['timm']}, device {meta['device']} "
              f"({meta['device_name']}), {meta['threads']} thread(s), {meta['date']}, load "
              f"average {meta['loadavg_start'][0]} -> {meta['loadavg_end'][0]}, "
              f"{meta['wall_s']} s"),
             f"memory: {meta['memory_definition']}", ""]
    head = ("| preset | model | params (M) | infer ms/frame | infer peak MB | train batch | "
            "train step ms | train samples/s | train peak MB | reps (inf / train) | "
            "load (inf / train) |")
    lines += [head, "|---" * (head.count("|") - 1) + "|"]
    for preset, models in res.items():
        if preset == "meta":
            continue
        for name, f in models.items():
            lines.append(
                f"| {preset} | {name} | {f['params'] / 1e6:.2f} | {f['infer_ms']:.1f} | "
                f"{f['infer_peak_mb']:.0f} | {f['train_batch']} | {f['train_step_ms']:.0f} | "
                f"{f['train_samples_per_s']:.2f} | {f['train_peak_mb']:.0f} | "
                f"{f['infer_warmup']}+{f['infer_reps']} / {f['train_warmup']}+"
                f"{f['train_steps']} | {f['loadavg_1m'][0]:.1f} / {f['loadavg_1m'][1]:.1f} |")
    lines += ["", "configs:"]
    for preset, models in res.items():
        if preset != "meta":
            for name, f in models.items():
                lines.append(f"  {preset:6s} {name:18s} {_config_str(name, f['config'])}")
    return "\n".join(lines)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--presets", default=",".join(DEFAULT_PRESETS),
                    help="comma-separated presets (paper, cpu, tiny)")
    ap.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    ap.add_argument("--threads", type=int, default=1, help="torch.set_num_threads")
    ap.add_argument("--train-batch", type=int, default=None,
                    help="training batch (default 2 for paper, 4 otherwise)")
    ap.add_argument("--infer-reps", type=int, default=20, help="most timed inference calls")
    ap.add_argument("--train-steps", type=int, default=5, help="most timed training steps")
    ap.add_argument("--budget-s", type=float, default=10.0,
                    help="seconds per timed loop before the repeat count is cut (min 2)")
    ap.add_argument("--redlight-backbones", default="", metavar="NAME,...",
                    help="also time the red-light classifier with these timm backbones")
    ap.add_argument("--_worker", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a._worker:
        res = measure(**json.loads(a._worker))
        print(json.dumps(res))
        return res
    presets = [p.strip() for p in a.presets.split(",") if p.strip()]
    res = bench_models(presets, a.device, a.threads, a.train_batch, a.infer_reps,
                       a.train_steps, a.budget_s,
                       log=lambda s: print(s, file=sys.stderr, flush=True),
                       redlight_backbones=[b for b in a.redlight_backbones.split(",") if b])
    print(json.dumps(res, indent=1) if a.json else format_table(res))
    return res


if __name__ == "__main__":
    main()
