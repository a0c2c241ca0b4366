"""The supervised training loop shared by the perception models (SimpleBEV, route, red light).

One loop, three small *tasks* (`bevkit/train/simplebev.py`, `route.py`, `redlight.py`). A task
says which dataset fields it reads, builds its model, turns a batch into inputs and targets,
augments, computes the loss and accumulates the validation metric; the loop does the rest:

- AdamW (or Adam) with a OneCycle (or constant) learning rate, gradient-norm clipping. The
  OneCycle position is ``max(step / max_steps, elapsed / max_minutes)``: on a machine slower
  than planned the schedule still warms up and anneals completely within the wall budget
  (training stops at the budget with a cooled-down model, not mid-cycle at a high rate);
- validation every ``val_every`` steps on a fixed, evenly spaced subset of the val split
  (``val_frames``); the best checkpoint by the task's metric (mIoU, route IoU, F1) is kept
  (``keep="best"``), or with ``keep="last"`` the weights of the latest validation, so that a
  finished run keeps its final weights: a small val subset that swings between checks is a
  noisy judge, and a rule fixed before the run is an honest one (`bevkit train ... --keep last`);
- batches: `RowGroupShuffleSampler` with ``shuffle_window`` = 32 shuffles the frames of 32
  random row groups together (a row group is ~6 s of one episode), so a batch mixes places,
  towns and weathers while each group is still read once (the reader caches the window);
- ``init``: a fresh run may start from another run's ``best.pt`` (same task and model config;
  fine-tuning, `bevkit train ... --init RUN`); the schedule and optimiser start anew;
- resume: ``last.pt`` holds model, optimiser, step, elapsed time, RNG states and the curve; the
  sampler order is a pure function of (seed, epoch), so a resumed run skips exactly the batches
  it had consumed and sees the same data in the same order;
- a tqdm bar with loss and samples/s, ``curve.csv`` and ``curve.png``;
- DistributedDataParallel under ``torchrun`` (gloo on the CPU, nccl on GPUs; see
  docs/ddp.md): ``batch_size`` is per process, rank r trains on the r-th slice of every global
  batch of the same order, rank 0 alone validates and writes the run folder. Without
  ``WORLD_SIZE`` none of it runs and a run is what it was.

Run folder (``--out``)::

    train.json      the run: task, resolved task config, model config, dataset fingerprint, seed
    best.pt         the kept weights: of the best validation step, or of the last one with
                    ``keep="last"`` (``torch.load(weights_only=True)``)
    best.json       its record: task, model config, model spec, metric, step, dataset fingerprint
    last.pt         resume state (weights_only-loadable)
    curve.csv/png   training loss and validation metric against step

`load_run(folder)` returns ``(model, record)`` for evaluation and the closed loop.
"""

from __future__ import annotations

import abc
import atexit
import csv
import dataclasses
import datetime
import hashlib
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from bevkit import BevkitError, __version__
from bevkit.train.runlock import claim, one_trainer_per_run

RUN_FILES = ("train.json", "best.pt", "best.json", "last.pt", "curve.csv", "curve.png")


@dataclasses.dataclass
class TrainConfig:
    """Hyper-parameters common to the supervised trainers (one per task and preset)."""
    preset: str = "cpu"
    batch_size: int = 4
    optimizer: str = "adamw"          # adamw | adam
    lr: float = 2e-3                  # peak learning rate (OneCycle) or the constant rate
    schedule: str = "onecycle"        # onecycle | constant
    weight_decay: float = 1e-2
    grad_clip: float = 5.0
    max_steps: int = 2000             # optimiser steps (the OneCycle length)
    max_minutes: float = 0.0          # wall budget across resumes; 0 = none
    val_every: int = 250
    val_frames: int = 300             # evenly spaced val frames used during training
    keep: str = "best"                # best.pt: the best val step's weights, or the "last" one's
    augment: bool = True
    shuffle_window: int = 32          # row groups whose frames are shuffled together
    num_workers: int = 0
    threads: int = 2
    seed: int = 0
    # a run folder of the same task and model config whose best.pt starts a new run
    # (fine-tuning); a resume takes its weights from last.pt instead
    init: str | None = None
    options: dict = dataclasses.field(default_factory=dict)   # task-specific (classes, ...)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def dataset_fingerprint(meta: dict) -> str:
    """Short hash of a dataset's shard hashes: names the exact data a model was trained on."""
    h = hashlib.sha256()
    for s in meta.get("shards", []):
        h.update(str(s.get("sha256", s.get("path"))).encode())
    return h.hexdigest()[:16]


def datasets_fingerprint(metas: list[dict]) -> str:
    """One dataset's fingerprint, or a hash of several in their order (training on several)."""
    prints = [dataset_fingerprint(m) for m in metas]
    return prints[0] if len(prints) == 1 else hashlib.sha256("+".join(prints).encode()
                                                             ).hexdigest()[:16]


def data_roots(data) -> list[Path]:
    """``data`` (a folder, or a list of folders) as a list of Paths, each named once."""
    roots = [Path(d) for d in ([data] if isinstance(data, (str, Path)) else data)]
    if not roots:
        raise BevkitError("no dataset given; pass --data DATASET (repeat it for several)")
    if len(set(roots)) < len(roots):
        raise BevkitError(f"a dataset is given twice in --data ({', '.join(map(str, roots))}); "
                          "name each once")
    return roots


def check_same_recording(roots: list[Path], metas: list[dict]) -> None:
    """Datasets trained on as one must share the camera rig and the BEV geometry."""
    for key, what in (("cameras", "camera rig (names, size, calibration)"),
                      ("bev", "BEV geometry")):
        for root, meta in zip(roots[1:], metas[1:]):
            if meta.get(key) != metas[0].get(key):
                raise BevkitError(f"{root} and {roots[0]} differ in their {what} ('{key}' in "
                                  "meta.json); train on datasets collected with the same rig "
                                  "and BEV settings")


def git_revision() -> str:
    from bevkit.agents import git_revision as rev
    return rev()


# -------------------------------------------------------------------------------------------------
# the task interface
# -------------------------------------------------------------------------------------------------
class Task(abc.ABC):
    """What a perception model needs from the loop; see the three task modules. Subclasses
    define every abstract method."""
    name = "task"
    metric = "metric"                 # the validation figure the best checkpoint maximises

    def __init__(self, preset: str, options: dict):
        self.preset = preset
        self.options = dict(options)

    # data
    @abc.abstractmethod
    def dataset_kwargs(self) -> dict:
        """(abstract)"""

    def check_data(self, meta: dict) -> None:
        """Raise a BevkitError if the dataset cannot serve this task."""

    def train_episodes(self, root: Path) -> list[int] | None:
        """The train-split episode ids of the dataset ``root`` to train on (None: all of them);
        a task may hold some out, e.g. the red-light threshold calibration."""
        return None

    # model
    @abc.abstractmethod
    def build_model(self) -> torch.nn.Module:
        """(abstract)"""

    def model_config(self, model) -> dict:
        return model.cfg.to_dict()

    def canonical_model_config(self, d: dict) -> dict:
        """A recorded model config with the defaults of fields added since, so that a run
        started before a new field resumes."""
        return d

    def init_config(self, d: dict) -> dict:
        """The part of a model config that ``--init`` weights must match: all of it by
        default; a task drops fields that place the input but leave the weights' meaning."""
        return d

    @abc.abstractmethod
    def model_spec(self, model, meta: dict) -> dict:
        """(abstract)"""

    # steps
    def augment(self, batch: dict, rng: np.random.Generator) -> dict:
        return batch

    @abc.abstractmethod
    def forward(self, model, batch: dict) -> torch.Tensor:
        """(abstract)"""

    @abc.abstractmethod
    def loss(self, out: torch.Tensor, batch: dict) -> torch.Tensor:
        """(abstract)"""

    # validation: accumulate per batch, then reduce to a dict holding self.metric
    @abc.abstractmethod
    def val_start(self):
        """(abstract)"""

    @abc.abstractmethod
    def val_update(self, acc, out: torch.Tensor, batch: dict):
        """(abstract)"""

    @abc.abstractmethod
    def val_result(self, acc) -> dict:
        """(abstract)"""

    def finish(self, out: Path, roots: list[Path], device) -> None:
        """Called once a run is complete (rank 0), with the dataset folders it trained on, e.g.
        to calibrate best.json's threshold."""


def _to(batch: dict, device) -> dict:
    return {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v)
            for k, v in batch.items()}


def _loader(ds, batch_size, sampler, num_workers):
    from torch.utils.data import DataLoader
    return DataLoader(ds, batch_size=batch_size, sampler=sampler, num_workers=num_workers,
                      persistent_workers=False, drop_last=False)


class _EpochSampler(torch.utils.data.Sampler):
    """RowGroupShuffleSampler for one epoch, skipping the first ``skip`` indices (resume).

    With ``world`` > 1 (DDP) the epoch's order is cut into global batches of ``batch_size x
    world`` frames and rank r takes the r-th slice of each: the ranks' batches side by side are
    the single-process batch of the global size, so the ranks see disjoint frames and the
    epoch is the same set in the same order. The last, partial global batch (fewer than
    ``batch_size x world`` frames, other ones each epoch) is dropped so that every rank makes
    the same number of equal steps. ``skip`` counts global frames."""

    def __init__(self, base, epoch: int, skip: int = 0, batch_size: int = 1, rank: int = 0,
                 world: int = 1):
        self.base, self.epoch, self.skip = base, epoch, skip
        self.batch_size, self.rank, self.world = batch_size, rank, world

    def __len__(self):
        n = max(0, len(self.base) - self.skip)
        if self.world == 1:
            return n
        return n // (self.batch_size * self.world) * self.batch_size

    def __iter__(self):
        self.base.set_epoch(self.epoch)
        it = iter(self.base)
        for _ in range(self.skip):
            next(it)
        if self.world == 1:
            yield from it
            return
        rest, g, b = list(it), self.batch_size * self.world, self.batch_size
        for a in range(0, len(rest) - g + 1, g):
            yield from rest[a + self.rank * b:a + (self.rank + 1) * b]


def val_subset(n: int, k: int) -> list[int]:
    """``k`` evenly spaced indices of ``range(n)`` (all of them when k <= 0 or k >= n)."""
    if k <= 0 or k >= n:
        return list(range(n))
    return np.unique(np.linspace(0, n - 1, k).round().astype(int)).tolist()


@torch.no_grad()
def run_validation(task: Task, model, ds, indices, batch_size: int, device, num_workers=0,
                   keep=None) -> dict:
    """The task's validation result over ``ds[indices]`` (model in eval mode, no grad).
    ``keep(out, batch)`` is called per batch when given (evaluations collect examples)."""
    from torch.utils.data import Subset
    was_training = model.training
    model.eval()
    acc = task.val_start()
    for batch in _loader(Subset(ds, indices), batch_size, None, num_workers):
        batch = _to(batch, device)
        out = task.forward(model, batch)
        acc = task.val_update(acc, out, batch)
        if keep is not None:
            keep(out, batch)
    model.train(was_training)
    return task.val_result(acc)


# -------------------------------------------------------------------------------------------------
# DistributedDataParallel: a few helpers, each a no-op in a single process
# -------------------------------------------------------------------------------------------------
def is_distributed() -> bool:
    return torch.distributed.is_available() and torch.distributed.is_initialized()


def rank() -> int:
    return torch.distributed.get_rank() if is_distributed() else 0


def world_size() -> int:
    return torch.distributed.get_world_size() if is_distributed() else 1


def is_main() -> bool:
    return rank() == 0


def setup_distributed(device: str | None) -> torch.device:
    """This process's device. Under torchrun (``WORLD_SIZE`` > 1) the process group starts
    from torchrun's env:// variables, nccl on GPUs and gloo on the CPU, and each rank takes
    ``cuda:LOCAL_RANK`` (``--device cuda`` included). The group lives until the process exits
    (a group destroyed and started again under torchrun hangs), so a second `train` in the
    same processes, or a group the caller started, is used as it is."""
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1 and not is_distributed():
        return dev
    if dev.type == "cuda" and dev.index is None:
        dev = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if not is_distributed():
        # rank 0 validates and writes while the others wait in a collective: allow it an hour
        # (a dead rank is not waited for: torchrun stops the others when one fails)
        torch.distributed.init_process_group("nccl" if dev.type == "cuda" else "gloo",
                                             timeout=datetime.timedelta(minutes=60))
        atexit.register(_teardown)
        global _OWN_GROUP
        _OWN_GROUP = True
    return dev


_OWN_GROUP = False        # True once this module started the process group (under torchrun)


def _teardown():
    if is_distributed():
        # all ranks leave together: gloo aborted a rank at exit ("terminate called without an
        # active exception") when its peer had already torn the group down
        torch.distributed.barrier()
        torch.distributed.destroy_process_group()


def exit_if_distributed(rc: int) -> None:
    """After a command that ran under torchrun in a process group this module started: leave
    the group with the other ranks, then end the process at once with ``rc``. The interpreter's
    own teardown is skipped because gloo's threads have, rarely, aborted it ("terminate called
    without an active exception") after every file was written, failing a finished job."""
    if not (_OWN_GROUP and is_distributed()):
        return
    _teardown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


def wrap_ddp(model, device):
    """``model`` in DistributedDataParallel (``model`` itself in a single process). DDP
    averages the gradients in backward and broadcasts rank 0's BatchNorm buffers in forward."""
    if not is_distributed():
        return model
    from torch.nn.parallel import DistributedDataParallel
    return DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda"
                                   else None)


def _collective_device():
    if torch.distributed.get_backend() == "nccl":
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


def agree(x: float) -> float:
    """Rank 0's ``x`` on every rank. What follows the wall clock (the OneCycle position, the
    budget stop) must be the same on all ranks, or they step with different learning rates,
    or one stops while the others wait in an all-reduce."""
    if not is_distributed():
        return x
    t = torch.tensor([float(x)], dtype=torch.float64, device=_collective_device())
    torch.distributed.broadcast(t, 0)
    return float(t.item())


def mean_over_ranks(t: torch.Tensor) -> torch.Tensor:
    """The mean of a scalar over the ranks (the loss of the global batch); ``t`` itself in a
    single process."""
    if not is_distributed():
        return t
    t = t.detach().clone()
    torch.distributed.all_reduce(t)
    return t / world_size()


def from_main(obj):
    """Rank 0's ``obj`` on every rank; a barrier too (it returns once rank 0 got there)."""
    if not is_distributed():
        return obj
    box = [obj]
    torch.distributed.broadcast_object_list(box, 0)
    return box[0]


def augment_rng(seed: int, step: int) -> np.random.Generator:
    """The augmentation draws of a step: a pure function of (seed, step), and of the rank when
    there are several, so the ranks do not draw the same flips for their different frames."""
    key = [seed, step] if world_size() == 1 else [seed, step, rank()]
    return np.random.default_rng(key)


# -------------------------------------------------------------------------------------------------
# the loop
# -------------------------------------------------------------------------------------------------
@one_trainer_per_run
def train(task: Task, cfg: TrainConfig, data: str | Path, out: str | Path,
          progress: bool = True, device: str | None = None, stop_after: int | None = None) -> dict:
    """Train (or resume) ``task`` on the dataset ``data`` into the run folder ``out``.
    ``data`` may be a list of dataset folders, read as one (their splits concatenated).
    ``stop_after`` stops after that many optimiser steps in this call (tests of resume).
    Under torchrun every rank calls this; see `setup_distributed`."""
    from tqdm import tqdm
    from bevkit.data.dataset import RowGroupShuffleSampler, open_split, read_meta
    from bevkit.models.checkpoint import load_checkpoint

    roots, out = data_roots(data), Path(out)
    data = roots[0] if len(roots) == 1 else " + ".join(map(str, roots))   # for messages
    metas = [read_meta(r) for r in roots]
    check_same_recording(roots, metas)
    for meta in metas:
        task.check_data(meta)
    meta = metas[0]
    fingerprint = datasets_fingerprint(metas)
    device = setup_distributed(device)
    world = world_size()
    torch.set_num_threads(max(1, cfg.threads))
    kw = task.dataset_kwargs()
    train_ds = open_split(roots, "train", preset=cfg.preset,
                          cache_row_groups=max(3, cfg.shuffle_window + 1),
                          episodes=[task.train_episodes(r) for r in roots], **kw)
    val_ds = open_split(roots, "val", preset=cfg.preset, **kw)
    if len(train_ds) == 0:
        raise BevkitError(f"{data}: the train split is empty; collect more episodes (with "
                          f"--val-share below 1: this may be an evaluation-only collection)")
    if len(val_ds) == 0:
        raise BevkitError(f"{data}: the val split is empty; collect with --val-share > 0")
    if len(train_ds) < cfg.batch_size * world:
        raise BevkitError(f"{data}: the train split has {len(train_ds)} frames, fewer than one "
                          f"global batch ({cfg.batch_size} x {world} processes)")
    val_idx = val_subset(len(val_ds), cfg.val_frames)

    torch.manual_seed(cfg.seed)
    model = task.build_model().to(device)
    params = [p for p in model.parameters() if p.requires_grad]
    if cfg.optimizer == "adamw":
        opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    elif cfg.optimizer == "adam":
        opt = torch.optim.Adam(params, lr=cfg.lr)
    else:
        raise BevkitError(f"unknown optimizer '{cfg.optimizer}' (adamw or adam)")
    if cfg.schedule not in ("onecycle", "constant"):
        raise BevkitError(f"unknown schedule '{cfg.schedule}' (onecycle or constant)")
    if cfg.keep not in KEEP:
        raise BevkitError(f"unknown keep '{cfg.keep}' ({' or '.join(KEEP)})")

    run = {"task": task.name, "preset": cfg.preset, "train": cfg.to_dict(),
           "model_config": task.model_config(model),
           "dataset": str(roots[0]) if len(roots) == 1 else [str(r) for r in roots],
           "dataset_fingerprint": fingerprint, "seed": cfg.seed, "bevkit_version": __version__,
           # train.batch_size is per process; a step averages the gradients of all of them
           "batch": {"per_process": cfg.batch_size, "processes": world,
                     "global": cfg.batch_size * world}}
    state = {"step": 0, "epoch": 0, "epoch_pos": 0, "elapsed_s": 0.0, "best": -math.inf,
             "best_step": -1, "curve": [], "vals": [], "resumes": 0}
    out.mkdir(parents=True, exist_ok=True)
    claim(out)      # one trainer per run folder (bevkit.train.runlock)
    last = out / "last.pt"
    if last.exists():
        saved = load_checkpoint(last, "delete it to start the run over (best.pt keeps the best "
                                      "weights so far)", map_location=device)
        prev = saved.get("run") if isinstance(saved, dict) else None
        if not isinstance(prev, dict) or "task" not in prev:   # e.g. a PPO run's last.pt
            raise BevkitError(f"{last} is not the resume state of a perception run; "
                              "choose another --out")
        for key in ("task", "preset", "model_config", "dataset_fingerprint", "seed"):
            was = prev.get(key)
            if key == "model_config" and isinstance(was, dict):
                was = task.canonical_model_config(was)
            if was != json.loads(json.dumps(run[key])):
                raise BevkitError(
                    f"{out} holds a {prev.get('task')} run with a different '{key}' "
                    f"({prev.get(key)!r}); resume it with the same settings or choose another --out")
        was = prev.get("train", {}).get("keep", "best")
        if was != cfg.keep:
            raise BevkitError(f"{out} holds a run that keeps its {was} weights, not its "
                              f"{cfg.keep}; resume it with --keep {was} or choose another --out")
        # the global batch and the frames of each rank follow from the number of processes
        was = prev.get("batch", {}).get("processes", 1)
        if was != world:
            how = "without torchrun" if was == 1 else f"under torchrun with {was} processes"
            raise BevkitError(f"{out} holds a run trained by {was} process(es), not {world}; "
                              f"resume it {how} or choose another --out")
        model.load_state_dict(saved["model"])
        opt.load_state_dict(saved["optimizer"])
        state.update(saved["state"])
        state["resumes"] += 1
        torch.set_rng_state(saved["torch_rng"])
        if progress and is_main():
            print(f"resuming {out} at step {state['step']}", flush=True)
    elif cfg.init:
        init_weights(model, cfg.init, task, run["model_config"])
        if progress and is_main():
            print(f"starting from the weights of {cfg.init}", flush=True)
    if is_main():
        (out / "train.json").write_text(json.dumps({**run, "git_revision": git_revision()},
                                                   indent=2, sort_keys=True))

    base_sampler = RowGroupShuffleSampler(train_ds, shuffle=True, seed=cfg.seed,
                                          window=cfg.shuffle_window)
    budget_s = cfg.max_minutes * 60.0 if cfg.max_minutes > 0 else math.inf
    t0, elapsed0 = time.perf_counter(), state["elapsed_s"]

    def elapsed():
        return elapsed0 + time.perf_counter() - t0

    def save_last():
        state["elapsed_s"] = elapsed()
        tmp = out / "last.pt.tmp"
        torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(),
                    "state": state, "run": run,
                    "torch_rng": torch.get_rng_state()}, tmp)
        tmp.replace(last)
        write_curve(out, state, task.metric)

    def validate():
        res = run_validation(task, model, val_ds, val_idx, cfg.batch_size, device)
        res = {"step": state["step"], **res}
        state["vals"].append(res)
        better = res[task.metric] > state["best"]
        if better:
            state["best"], state["best_step"] = float(res[task.metric]), state["step"]
        if better or cfg.keep == "last":
            save_best(out, model, {**run, "model_spec": task.model_spec(model, meta),
                                   "step": state["step"], "keep": cfg.keep,
                                   "metric": task.metric,
                                   "value": float(res[task.metric]), "val": res,
                                   "val_frames": len(val_idx), "git_revision": git_revision()})
        return res

    # the steps go through DDP; validation and checkpoints use the model itself (no 'module.')
    ddp_model = wrap_ddp(model, device)
    model.train()
    bar = tqdm(total=cfg.max_steps, initial=state["step"], unit="step",
               disable=not (progress and is_main()), desc=f"{task.name} {out.name}",
               dynamic_ncols=True)
    stopped, steps_here, samples_here, t_loop = "max_steps", 0, 0, time.perf_counter()
    loss_ema = None
    def position():
        return max(state["step"] / cfg.max_steps, agree(elapsed()) / budget_s)

    while position() < 1.0:
        sampler = _EpochSampler(base_sampler, state["epoch"], state["epoch_pos"],
                                cfg.batch_size, rank(), world)
        for batch in _loader(train_ds, cfg.batch_size, sampler, cfg.num_workers):
            n = len(batch["frame"]) * world             # frames in this step, all ranks
            if cfg.augment:
                batch = task.augment(batch, augment_rng(cfg.seed, state["step"]))
            batch = _to(batch, device)
            lr = (one_cycle(position(), cfg.lr) if cfg.schedule == "onecycle" else cfg.lr)
            for g in opt.param_groups:
                g["lr"] = lr
            loss = task.loss(task.forward(ddp_model, batch), batch)
            step_loss = mean_over_ranks(loss.detach())   # so that all ranks stop together
            if not torch.isfinite(step_loss):
                raise BevkitError(f"{task.name}: the loss became {step_loss.item()} at step "
                                  f"{state['step']}; lower --lr")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            opt.step()
            state["step"] += 1
            state["epoch_pos"] += n
            steps_here += 1
            samples_here += n
            lv = float(step_loss.item())
            loss_ema = lv if loss_ema is None else 0.95 * loss_ema + 0.05 * lv
            state["curve"].append({"step": state["step"], "loss": lv,
                                   "lr": lr})
            bar.update(1)
            bar.set_postfix(loss=f"{loss_ema:.4f}", best=f"{max(state['best'], 0):.3f}",
                            sps=f"{samples_here / (time.perf_counter() - t_loop):.1f}")
            done = state["step"] >= cfg.max_steps
            out_of_time = agree(elapsed()) >= budget_s
            interrupt = stop_after is not None and steps_here >= stop_after
            if (state["step"] % cfg.val_every == 0 or done or out_of_time) and is_main():
                # the other ranks go on to the next step's all-reduce and wait there
                res = validate()
                bar.write(f"step {state['step']}: val {task.metric} {res[task.metric]:.4f} "
                          f"(best {state['best']:.4f} at {state['best_step']})")
                save_last()
            if done or out_of_time or interrupt:
                stopped = "max_steps" if done else ("max_minutes" if out_of_time else "stop_after")
                break
        else:
            state["epoch"] += 1
            state["epoch_pos"] = 0
            continue
        break
    bar.close()
    if is_main():
        save_last()
        if stopped != "stop_after":          # a complete run (an interrupted one resumes)
            task.finish(out, roots, device)
    wall = time.perf_counter() - t_loop
    # every rank returns rank 0's summary, once the run folder is complete
    return from_main({
        "out": str(out), "task": task.name, "step": state["step"], "stopped": stopped,
        "best": state["best"], "best_step": state["best_step"], "metric": task.metric,
        "keep": cfg.keep, "kept_step": kept_step(state, cfg.keep),
        "elapsed_s": state["elapsed_s"], "samples_per_s": samples_here / max(wall, 1e-9),
        "epochs": state["epoch"] + state["epoch_pos"] / max(1, len(train_ds)),
        "processes": world})


KEEP = ("best", "last")     # TrainConfig.keep: which validated weights best.pt holds


def kept_step(state: dict, keep: str) -> int:
    """The step whose weights best.pt holds (-1 before the first validation)."""
    if keep == "last":
        return state["vals"][-1]["step"] if state["vals"] else -1
    return state["best_step"]


def recorded_run(out) -> dict:
    """The ``train.json`` of the run folder ``out``, which a resume reads its defaults from;
    {} for a new folder, or for one the loop will refuse with the reason."""
    try:
        run = json.loads((Path(out) / "train.json").read_text())
    except (OSError, ValueError, TypeError):
        return {}
    return run if isinstance(run, dict) else {}


def recorded_keep(out) -> str | None:
    """The ``keep`` choice that the run folder ``out`` records (None for a new folder), so that
    a resume without ``--keep`` keeps the run's."""
    run = recorded_run(out)
    return (run.get("train") or {}).get("keep", "best") if run else None


def one_cycle(progress: float, peak: float, pct_start: float = 0.1, div: float = 25.0,
              final_div: float = 1e4) -> float:
    """The learning rate of PyTorch's cosine OneCycleLR at ``progress`` in [0, 1]."""
    p = min(max(float(progress), 0.0), 1.0)
    start, end = peak / div, peak / div / final_div
    if p < pct_start:
        return start + (peak - start) * (1 - math.cos(math.pi * p / pct_start)) / 2
    q = (p - pct_start) / (1 - pct_start)
    return end + (peak - end) * (1 + math.cos(math.pi * q)) / 2


def save_best(out: Path, model, record: dict) -> None:
    tmp = out / "best.pt.tmp"
    torch.save({k: v.detach().cpu() for k, v in model.state_dict().items()}, tmp)
    tmp.replace(out / "best.pt")
    tmp = out / "best.json.tmp"                  # atomic too: a kill leaves no half file
    tmp.write_text(json.dumps(record, indent=2, sort_keys=True, default=float))
    tmp.replace(out / "best.json")


def write_curve(out: Path, state: dict, metric: str) -> None:
    with open(out / "curve.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["step", "loss", "lr", f"val_{metric}"])
        vals = {v["step"]: v[metric] for v in state["vals"]}
        for c in state["curve"]:
            v = vals.get(c["step"])
            w.writerow([c["step"], f"{c['loss']:.5f}", f"{c['lr']:.3g}",
                        "" if v is None else f"{v:.4f}"])
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.5))
    if state["curve"]:
        s = np.array([c["step"] for c in state["curve"]])
        loss = np.array([c["loss"] for c in state["curve"]])
        a.plot(s, loss, color="tab:blue", alpha=0.25, lw=0.8)
        k = max(1, min(50, len(loss) // 10))
        a.plot(s[k - 1:], np.convolve(loss, np.ones(k) / k, "valid"), color="tab:blue",
               label=f"mean of {k}")
        a.set_yscale("log")
        a.legend()
    a.set_xlabel("step")
    a.set_title("training loss")
    if state["vals"]:
        b.plot([v["step"] for v in state["vals"]], [v[metric] for v in state["vals"]], "o-")
    b.set_xlabel("step")
    b.set_title(f"validation {metric}")
    fig.tight_layout()
    fig.savefig(out / "curve.png", dpi=90)
    plt.close(fig)


# -------------------------------------------------------------------------------------------------
# loading a trained run
# -------------------------------------------------------------------------------------------------
def _read_json(path: Path) -> dict:
    """A JSON object from ``path``, or {} when it is missing or unreadable (for hints only)."""
    try:
        d = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return {}
    return d if isinstance(d, dict) else {}


def read_record(run: str | Path, task: str | None = None) -> tuple[Path, dict]:
    """(folder, best.json record) of a run folder (or of a best.json path), checking the task."""
    p = Path(run)
    folder = p.parent if p.name in RUN_FILES else p
    rec_path = folder / "best.json"
    want = f"a run folder of bevkit train {task or 'simplebev|route|redlight'}"
    if not rec_path.is_file():
        if (folder / "agent.json").is_file() or (folder / "agent" / "agent.json").is_file() \
                or "PPO" in _read_json(folder / "train.json").get("algorithm", ""):
            hint = " (it holds a PPO driving agent, not a perception model)"
        elif (folder / "train.json").exists():
            hint = " (training has not reached its first validation yet)"
        else:
            hint = ""
        raise BevkitError(f"'{folder}' is not a trained bevkit model: no best.json{hint}; "
                          f"give {want}")
    try:
        rec = json.loads(rec_path.read_text())
    except ValueError as e:
        raise BevkitError(f"{rec_path}: not valid JSON ({e})") from None
    if task is not None and rec.get("task") != task:
        raise BevkitError(f"'{folder}' holds a {rec.get('task')!r} model, not a {task!r} model; "
                          f"give {want}")
    return folder, rec


def load_state(folder: Path) -> dict:
    path = folder / "best.pt"
    if not path.is_file():
        raise BevkitError(f"{folder}: best.pt is missing")
    from bevkit.models.checkpoint import load_checkpoint
    return load_checkpoint(path, "retrain the run or restore the file")


def load_weights(model, folder: Path, who: str):
    """Load ``folder/best.pt`` into ``model``; a clear error when the weights do not fit."""
    try:
        model.load_state_dict(load_state(Path(folder)))
    except RuntimeError as e:
        raise BevkitError(f"{who}: the weights do not fit its recorded model config "
                          f"({str(e).splitlines()[0]})") from None
    return model


def init_weights(model, init, task: Task, model_config: dict) -> None:
    """Load the best weights of the run folder ``init`` into a new run's ``model``; refused
    clearly when that run is of another task or model config."""
    folder, rec = read_record(init, task.name)
    was = task.init_config(task.canonical_model_config(rec.get("model_config") or {}))
    want = task.init_config(json.loads(json.dumps(model_config)))   # lists, not tuples
    if was != want:
        diff = sorted(k for k in set(was) | set(want) if was.get(k) != want.get(k))
        raise BevkitError(f"--init {init}: its model config differs from this run's in {diff}; "
                          "start from a run of the same model (the same preset and options)")
    load_weights(model, folder, f"--init {folder}")


def write_outputs(out: Path, stem: str, result: dict) -> None:
    """An evaluation's ``stem.json`` (the result without its table) and ``stem.md``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{stem}.json").write_text(json.dumps(
        {k: v for k, v in result.items() if k != "table"}, indent=2))
    (out / f"{stem}.md").write_text(result["table"])


def default_threads() -> int:
    return max(1, min(2, os.cpu_count() or 1))


__all__ = ["TrainConfig", "Task", "train", "run_validation", "val_subset", "read_record",
           "load_state", "load_weights", "init_weights", "write_outputs", "dataset_fingerprint",
           "save_best", "write_curve", "is_distributed", "rank", "world_size", "is_main",
           "setup_distributed", "wrap_ddp", "agree", "mean_over_ranks", "from_main",
           "augment_rng", "KEEP", "kept_step", "recorded_keep", "recorded_run"]
