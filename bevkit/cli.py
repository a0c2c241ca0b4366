"""The one command line: `bevkit <command> ...`. Every command takes --preset and --set."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from bevkit import BevkitError, __version__


def _add_config_args(p: argparse.ArgumentParser):
    p.add_argument("--preset", default="cpu", choices=["paper", "cpu", "tiny"],
                   help="scale of everything (default: cpu)")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="SECTION.FIELD=VALUE", help="override a config field, repeatable")


def _add_backend_args(p: argparse.ArgumentParser):
    from bevkit.distributed import BACKENDS
    p.add_argument("--backend", default="process", choices=BACKENDS,
                   help="process: --workers local processes; ray: Ray tasks (docs/scale.md)")
    p.add_argument("--address", help="with --backend ray: the cluster to join, e.g. auto or "
                   "HOST:6379 (default: a local cluster of --workers CPUs)")


def _config(args):
    from bevkit.config import get_config
    return get_config(args.preset, args.overrides)


# -- checks of the command line, made before a command creates or writes anything (docs/errors.md)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def _number(kind, strict: bool):
    """An argparse type: a `kind` number > 0 (strict) or >= 0. argparse reports a bad value as
    its usage line and `error: argument --x: ...`, exit 2."""
    def parse(text: str):
        value = kind(text)      # a ValueError here is argparse's "invalid int value: 'abc'"
        if not (value > 0 if strict else value >= 0):        # `not` also refuses nan
            raise argparse.ArgumentTypeError(
                f"must be {'positive' if strict else 'zero or more'}, got {text}")
        return value
    parse.__name__ = kind.__name__
    return parse


def _positive(kind):
    return _number(kind, strict=True)


def _non_negative(kind):
    return _number(kind, strict=False)


def _creatable(path: Path, flag: str) -> None:
    """The nearest existing ancestor of `path` must be a folder, or mkdir fails later."""
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise BevkitError(f"{flag} '{path}' lies under the file '{parent}'; choose a "
                                  "path in a folder")
            return


def _out_folder(path, flag: str = "--out") -> Path:
    """An output folder: new (it is created later) or an existing folder, never a file."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise BevkitError(f"{flag} '{p}' is a file; give a folder (created if missing)")
    _creatable(p, flag)
    return p


def _out_file(path, suffixes: tuple[str, ...], flag: str = "--out") -> Path:
    p = Path(path)
    if p.suffix.lower() not in suffixes:
        raise BevkitError(f"{flag} must end in {', '.join(suffixes)}, got '{p}'")
    if p.is_dir():
        raise BevkitError(f"{flag} '{p}' is a folder; give a file name, e.g. "
                          f"{p / ('out' + suffixes[0])}")
    _creatable(p, flag)
    return p


def _device(name: str | None) -> str | None:
    """--device, checked before any data is opened (a typo should not cost a dataset scan)."""
    if name is None:
        return None
    import torch
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise BevkitError(f"unknown --device '{name}'; use cpu, cuda or cuda:N") from None
    if dev.type == "cuda" and (dev.index or 0) >= torch.cuda.device_count():
        raise BevkitError(f"--device {name}: this machine has {torch.cuda.device_count()} "
                          "visible CUDA device(s); use --device cpu or another index")
    return name


def cmd_towns(args) -> int:
    from bevkit.sim.layouts import TOWNS, get_town
    out = _out_folder(args.map, "--map") if args.map else None
    rows = [get_town(n).summary() for n in TOWNS]
    if out:
        import cv2
        from bevkit.render.topdown import town_map
        out.mkdir(parents=True, exist_ok=True)
        for n in TOWNS:
            town = get_town(n)
            cv2.imwrite(str(out / f"{n}.png"), town_map(town, args.px_per_m,
                                                        [0] * len(town.lights)))
        print(f"wrote {len(TOWNS)} maps to {out}", file=sys.stderr)
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        print(f"{'town':8} {'road m':>8} {'lanes':>6} {'junctions':>9} {'signalised':>10} "
              f"{'approaches':>10} {'lights':>6} {'area m':>14}")
        for r in rows:
            area = f"{r['area_m'][0]:.0f}x{r['area_m'][1]:.0f}"
            print(f"{r['name']:8} {r['road_length_m']:8.0f} {r['lanes']:6d} {r['junctions']:9d} "
                  f"{r['signalised_junctions']:10d} {r['signalised_approaches']:10d} "
                  f"{r['light_style']:>6} {area:>14}")
    return 0


def cmd_config(args) -> int:
    print(_config(args).to_json())
    return 0


def cmd_sim_video(args) -> int:
    from bevkit.sim.video import write_sim_video
    out = _out_file(args.out, (".mp4",))
    cfg = _config(args)
    stats = write_sim_video(args.town, cfg, args.seed, args.seconds, out, cameras=args.cameras,
                            weather=args.weather)
    print(json.dumps(stats))
    return 0


def cmd_sim_cameras(args) -> int:
    from bevkit.sim.video import write_camera_montage
    out = _out_file(args.out, IMAGE_SUFFIXES)
    write_camera_montage(args.town, _config(args), args.seed, args.weather, out,
                         warmup_s=args.warmup)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


def cmd_collect(args) -> int:
    from bevkit.data.collect import cli_collect
    _out_folder(args.out)
    return cli_collect(args)


def cmd_dataset(args) -> int:
    from bevkit.data import tools
    if args.dataset_command == "show":
        _out_file(args.out, IMAGE_SUFFIXES)
    return {"info": tools.cli_info, "validate": tools.cli_validate,
            "show": tools.cli_show}[args.dataset_command](args)


def cmd_quickstart(args) -> int:
    from bevkit.quickstart import run_quickstart
    out = _out_folder(args.out)
    # resuming is fine (the tour's sim/ and the study's .study/ records are there); writing
    # into some other non-empty folder is most likely a typo
    if out.is_dir() and any(out.iterdir()) and not any((out / m).exists()
                                                        for m in ("sim", ".study")):
        raise BevkitError(f"--out '{out}' is a non-empty folder that holds no quickstart run; "
                          "choose a new or empty folder")
    run_quickstart(out, _config(args))
    return 0


def cmd_train_ppo(args) -> int:
    from bevkit.train.ppo import train_command
    _out_folder(args.out)
    summary = train_command(args.preset, args.seed, args.obs, args.out, args.steps, args.minutes,
                            hyperparameters=args.hp, init=args.init, steps_like=args.steps_like)
    print(json.dumps(summary))
    return 0


def _pos_weight(items) -> dict:
    from bevkit.config import split_assignment
    out = {}
    for item in items or []:
        name, value = split_assignment(item, "--pos-weight", "CLASS=NUMBER", "lane=4")
        try:
            out[name] = float(value)
        except ValueError:
            raise BevkitError(f"--pos-weight expects CLASS=NUMBER (e.g. lane=4), got "
                              f"'{item}'") from None
    return out


def cmd_train_supervised(args) -> int:
    """`bevkit train simplebev|route|redlight`: the shared supervised loop of bevkit.train."""
    import importlib
    from bevkit.train.supervised import recorded_keep, train
    _out_folder(args.out)
    device = _device(args.device)
    module = importlib.import_module(f"bevkit.train.{args.train_command}")
    data = [d for item in args.data for d in item.split(",") if d]
    data = data[0] if len(data) == 1 else data      # one folder is recorded as before
    opts = {}
    if args.train_command == "simplebev":
        opts = {"classes": _classes(args.classes), "pos_weight": _pos_weight(args.pos_weight)}
    elif args.train_command == "redlight":
        opts = {"data": data,           # to count the train split's positives
                "backbone": args.backbone, "cameras": _cameras(args.cameras),
                "crops": _crops(args.crop),
                "calib_episodes": args.calib_episodes,
                "apply_calibration": True if args.apply_calibrated_threshold else None,
                "hold_s": args.hold_s, "crop_jitter": _crop_jitter(args.crop_jitter),
                "turn_jitter": args.turn_jitter,
                "out": args.out}        # a resume keeps the cameras the run records
    elif args.train_command == "route":
        opts = {"shift_m": args.ego_shift, "shift_p": args.ego_shift_p}
    task, cfg = module.task_and_config(
        args.preset, **opts, max_steps=args.steps, max_minutes=args.minutes,
        batch_size=args.batch_size, lr=args.lr, threads=args.threads, seed=args.seed,
        init=args.init, keep=args.keep or recorded_keep(args.out),
        num_workers=args.workers)
    summary = train(task, cfg, data, args.out, progress=not args.quiet, device=device)
    from bevkit.train.supervised import is_main
    if is_main():           # under torchrun every rank returns the summary; one line is printed
        print(json.dumps(summary))
    return 0


def _name_list(text, option: str, what: str, example: str):
    """``"a, b"`` -> ["a", "b"] for a comma-separated option (None stays None)."""
    if text is None:
        return None
    names = [c.strip() for c in text.split(",") if c.strip()]
    if not names:
        raise BevkitError(f"{option} '{text}' names no {what}; give e.g. {example}")
    return names


def _cameras(text):
    return _name_list(text, "--cameras", "camera", "cam_front,cam_right")


def _crops(items):
    """``--crop`` values -> [[camera, x0, y0, w, h], ...]; ``none`` -> []; absent -> None."""
    if not items:
        return None
    if [i.strip().lower() for i in items] == ["none"]:
        return []
    out = []
    for item in items:
        cam, _, box = item.partition(":")
        try:
            vals = [float(v) for v in box.split(",")]
        except ValueError:
            vals = []
        if not cam.strip() or len(vals) != 4:
            raise BevkitError(f"--crop '{item}': give CAM:X0,Y0,W,H in fractions of the image "
                              "(e.g. cam_front:0.375,0.125,0.5,0.5), or 'none'")
        out.append([cam.strip(), *vals])
    return out


def _crop_jitter(text):
    """``"16,8"`` -> [16, 8] (absent -> None; the task checks the values)."""
    if text is None:
        return None
    vals = [v.strip() for v in str(text).split(",")]
    try:
        return [int(v) for v in vals] if len(vals) == 2 else vals
    except ValueError:
        return vals


def _holds(text):
    """``"0.3,0.5"`` -> [0.3, 0.5] (seconds, >= 0)."""
    try:
        vals = [float(v) for v in str(text).split(",") if v.strip()]
    except ValueError:
        vals = []
    if not vals or min(vals) < 0:
        raise argparse.ArgumentTypeError(f"'{text}': give holds in seconds >= 0, e.g. 0.3,0.5")
    return vals


def _classes(text):
    return _name_list(text, "--classes", "BEV layer", "road,lane")


def cmd_eval_supervised(args) -> int:
    """`bevkit eval iou|route|redlight`: offline metrics of a trained run on a dataset split."""
    import importlib
    modules = {"iou": "segmentation", "route": "route", "redlight": "redlight"}
    if args.out:
        _out_folder(args.out)
    _device(args.device)
    module = importlib.import_module(f"bevkit.eval.{modules[args.eval_command]}")
    result = module.evaluate_command(args)
    print(json.dumps(result, indent=2) if args.json else result["table"])
    return 0


def cmd_study(args) -> int:
    import dataclasses
    from bevkit.data.dataset import read_meta
    from bevkit.eval.drive import suite_episodes
    from bevkit.study import PRESETS, run
    cfg = dataclasses.replace(PRESETS[args.preset])
    for key in ("data", "runs", "out", "suite"):
        if getattr(args, key):
            setattr(cfg, key, getattr(args, key))
    if args.seeds:
        try:
            cfg.seeds = tuple(int(s) for s in args.seeds.split(","))
        except ValueError:
            raise BevkitError(f"--seeds must be integers joined by commas, e.g. 0,1,2; got "
                              f"'{args.seeds}'") from None
    if args.ppo_minutes is not None:
        cfg.ppo_minutes = args.ppo_minutes
    if args.workers:
        cfg.workers = args.workers
    # the steps run one after another as subprocesses: refuse here what would otherwise fail a
    # step only after the steps before it ran (a foreign --data folder, an unknown suite)
    for key in ("data", "runs", "out"):
        _out_folder(getattr(cfg, key), f"--{key}")
    data = Path(cfg.data)
    if data.is_dir() and any(data.iterdir()):
        read_meta(data)
    suite_episodes(cfg.suite)
    run(cfg, only=args.only.split(",") if args.only else None, dry_run=args.dry_run)
    return 0


def cmd_report(args) -> int:
    from bevkit.report.study import write_report
    text = write_report(Path(args.out), args.preset)
    print(text if args.print else f"wrote {Path(args.out) / 'README.md'}")
    return 0


def cmd_eval_drive(args) -> int:
    from bevkit.eval.drive import drive_command
    if args.video:
        _out_folder(args.video, "--video")
    result = drive_command(args.agent, args.suite, obs=args.obs, workers=args.workers,
                           video=args.video, video_episodes=args.video_episodes,
                           limit=args.limit, models=args.models, backend=args.backend,
                           address=args.address, cache=args.cache)
    print(json.dumps(result, indent=2) if args.json else result["table"])
    return 0


def cmd_eval_strip(args) -> int:
    from bevkit.report.figures import closed_loop_strip
    out = _out_file(args.out, IMAGE_SUFFIXES)
    res = closed_loop_strip(args.agent, args.obs, out, suite=args.suite, episode=args.episode,
                            frames=args.frames, every_s=args.every, start_s=args.start,
                            models=args.models)
    print(json.dumps(res))
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="bevkit", description=__doc__)
    ap.add_argument("--version", action="version", version=f"bevkit {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("towns", help="list the six towns; --map DIR writes a PNG map of each")
    p.add_argument("--json", action="store_true")
    p.add_argument("--map", metavar="DIR")
    p.add_argument("--px-per-m", type=_positive(float), default=2.0)
    p.set_defaults(func=cmd_towns)

    p = sub.add_parser("config", help="print the resolved config of a preset as JSON")
    _add_config_args(p)
    p.set_defaults(func=cmd_config)

    sim = sub.add_parser("sim", help="look at the simulator").add_subparsers(dest="sim_command",
                                                                              required=True)
    p = sim.add_parser("video", help="drive a route and write an MP4 of the BEV and the town")
    p.add_argument("--town", default="Town03")
    p.add_argument("--seconds", type=_positive(float), default=60.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True)
    p.add_argument("--cameras", action="store_true", help="add the three cameras to the video")
    p.add_argument("--weather", default="random", help="a weather preset name or 'random'")
    _add_config_args(p)
    p.set_defaults(func=cmd_sim_video)

    p = sim.add_parser("cameras", help="write a montage: three cameras above the BEV")
    p.add_argument("--town", default="Town03")
    p.add_argument("--weather", default="noon")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--warmup", type=_non_negative(float), default=5.0,
                   help="seconds simulated first")
    p.add_argument("--out", required=True)
    _add_config_args(p)
    p.set_defaults(func=cmd_sim_cameras)

    train = sub.add_parser("train", help="train models").add_subparsers(dest="train_command",
                                                                         required=True)
    p = train.add_parser("ppo", help="train the privileged PPO (ROACH) agent; resumes from --out")
    p.add_argument("--preset", default="cpu", choices=["paper", "cpu", "tiny"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--obs", default="privileged", help="observation pipeline (see docs/rl.md)")
    p.add_argument("--out", required=True, help="run folder (checkpoints, curve, agent/)")
    steps = p.add_mutually_exclusive_group()
    steps.add_argument("--steps", type=_non_negative(int),
                       help="total environment steps (default: the preset's; 0: the imitation "
                            "warm start only)")
    steps.add_argument("--steps-like", metavar="RUN",
                       help="as many PPO steps as the PPO run folder RUN reached (its last.pt), "
                            "e.g. to train a slower pipeline as long as a faster one in steps; "
                            "add --minutes 0 to lift the time budget")
    p.add_argument("--minutes", type=_non_negative(float),
                   help="wall-time budget (default: the preset's; 0: none)")
    p.add_argument("--hp", action="append", default=[], metavar="NAME=VALUE",
                   help="override a PPO hyper-parameter of the preset, repeatable "
                        "(e.g. --hp bc_steps=48000); kept in train.json")
    p.add_argument("--init", metavar="AGENT",
                   help="start from this frozen agent's weights (name or folder) instead of "
                        "the imitation warm start: fine-tuning, e.g. --init gt-tl-binary-cpu-s0 "
                        "--obs pred_tl_binary; its pipeline must mean the same channels")
    p.set_defaults(func=cmd_train_ppo)

    for name, what in (("simplebev", "the SimpleBEV multi-head BEV segmenter"),
                       ("route", "the route-generation transformer"),
                       ("redlight", "the red-light classifier")):
        p = train.add_parser(name, help=f"train {what}; resumes from --out")
        p.add_argument("--data", required=True, action="append", metavar="DATASET",
                       help="a bevkit dataset folder; repeat it (or separate folders with "
                            "commas) to train on several as one (same rig and BEV settings)")
        p.add_argument("--out", required=True, help="run folder (best.pt, last.pt, curve.png)")
        p.add_argument("--preset", default="cpu", choices=["paper", "cpu", "tiny"])
        if name == "simplebev":
            p.add_argument("--classes", default="road,lane,vehicle,pedestrian",
                           help="comma-separated BEV layers (default: the thesis' 4 classes)")
            p.add_argument("--pos-weight", action="append", metavar="CLASS=W",
                           help="override a class's BCE pos_weight, repeatable")
        if name == "route":
            p.add_argument("--ego-shift", type=_non_negative(float), metavar="M",
                           help="augment with the ego moved sideways by up to M metres "
                                "(whole BEV pixels, same heading; default: off; "
                                "docs/perception.md)")
            p.add_argument("--ego-shift-p", type=_non_negative(float), metavar="P",
                           help="share of the training samples shifted (default 0.5)")
        if name == "redlight":
            p.add_argument("--backbone", metavar="TIMM_NAME",
                           help="the timm backbone (default: the preset's; cpu resnet18; a "
                                "resume keeps the run's)")
            p.add_argument("--cameras", metavar="CAM,CAM",
                           help="dataset cameras to read (default: the preset's; cpu "
                                "cam_front,cam_right, paper cam_front; a resume keeps the run's)")
            p.add_argument("--crop", action="append", metavar="CAM:X0,Y0,W,H",
                           help="a full-resolution view cut from a camera, in fractions of the "
                                "image, repeatable; 'none' for none (default: the preset's, cpu "
                                "the far-side light box of cam_front; a resume keeps the run's)")
            p.add_argument("--crop-jitter", metavar="DX,DY",
                           help="move each training frame's crop boxes by up to DX, DY pixels "
                                "of the recorded image (default: none; a resume keeps the run's)")
            p.add_argument("--turn-jitter", metavar="DEG",
                           help="warp each training frame's views as if the ego were turned by "
                                "up to DEG degrees (default: none; a resume keeps the run's; "
                                "docs/perception.md)")
            p.add_argument("--calib-episodes", type=_non_negative(int),
                           help="train episodes held out to calibrate the decision threshold "
                                "(default: the preset's, cpu 6; 0: the training frames)")
            p.add_argument("--apply-calibrated-threshold", action="store_true",
                           help="make the calibrated threshold the decision threshold of the "
                                "closed loop (default: 0.5; the calibration is recorded either "
                                "way; docs/perception.md)")
            p.add_argument("--hold-s", type=_non_negative(float), metavar="S",
                           help="the closed loop holds a red decision S seconds after the "
                                "classifier's last red frame (default 0, or what the run "
                                "records; on a finished run it only rewrites best.json)")
        p.add_argument("--steps", type=_positive(int),
                       help="optimiser steps (default: the preset's)")
        p.add_argument("--minutes", type=_non_negative(float),
                       help="wall budget across resumes (0: none)")
        p.add_argument("--batch-size", type=_positive(int))
        p.add_argument("--lr", type=_positive(float), help="peak learning rate")
        p.add_argument("--init", metavar="RUN",
                       help="start from the best weights of RUN, a run of the same model "
                            "(fine-tuning; a resume keeps its own weights)")
        p.add_argument("--keep", choices=["best", "last"],
                       help="which weights best.pt holds: the best validation step's (default) "
                            "or the last one's, the final weights of a finished run (a resume "
                            "keeps the run's choice)")
        p.add_argument("--threads", type=_positive(int), help="torch CPU threads")
        p.add_argument("--workers", type=_non_negative(int), help="DataLoader worker processes")
        p.add_argument("--seed", type=int)
        p.add_argument("--device", help="cpu, cuda, cuda:1 ... (default: cuda if available)")
        p.add_argument("--quiet", action="store_true", help="no progress bar")
        p.set_defaults(func=cmd_train_supervised)

    ev = sub.add_parser("eval", help="evaluate").add_subparsers(dest="eval_command",
                                                                required=True)
    for name, what in (("iou", "per-class IoU of a SimpleBEV run"),
                       ("route", "route IoU of a route-transformer run"),
                       ("redlight", "accuracy/precision/recall/F1/AUROC of a red-light run")):
        p = ev.add_parser(name, help=f"{what} on a dataset split")
        p.add_argument("--ckpt", required=True, help="a run folder (or its best.json)")
        p.add_argument("--data", required=True, help="a bevkit dataset folder")
        p.add_argument("--split", default="val", choices=["train", "val", "all"])
        p.add_argument("--frames", type=_non_negative(int), default=0,
                       help="evaluate N evenly spaced frames (default 0: the whole split)")
        p.add_argument("--batch-size", type=_positive(int), default=8)
        p.add_argument("--examples", type=_non_negative(int), default=4,
                       help="frames in the example PNG")
        p.add_argument("--out", help="where the table and PNG go (default: the run folder)")
        p.add_argument("--threads", type=_positive(int), default=2)
        p.add_argument("--device", help="cpu, cuda ... (default: cuda if available)")
        if name == "route":
            p.add_argument("--masks-from", metavar="SIMPLEBEV_RUN",
                           help="feed the route model SimpleBEV road/lane predictions")
            p.add_argument("--ego-shift", type=_non_negative(float), metavar="M",
                           help="see every frame from an ego moved M metres sideways (left "
                                "and right in turn): the states a lane off the route")
        if name == "redlight":
            p.add_argument("--hold-s", type=_holds, metavar="S[,S...]",
                           help="also report the closed-loop decision held S seconds after each "
                                "red frame, per episode (default: the run's hold_s, if any)")
        p.add_argument("--json", action="store_true")
        p.set_defaults(func=cmd_eval_supervised)
    p = ev.add_parser("drive", help="closed-loop DS/RC/IS of a frozen agent on a suite")
    p.add_argument("--agent", required=True, help="a shipped agent name, an agent folder, or "
                   "'autopilot' (the privileged expert, as a reference)")
    p.add_argument("--suite", default="endless-cpu", help="endless|routes[-cpu|-cpu-x3|-tiny]")
    p.add_argument("--obs", help="observation pipeline (default: the agent's own)")
    p.add_argument("--workers", type=_positive(int), default=1, help="parallel processes")
    _add_backend_args(p)
    p.add_argument("--video", metavar="DIR", help="write MP4s of chosen episodes here")
    p.add_argument("--video-episodes", default="0", help="episode indices for --video, or all")
    p.add_argument("--limit", type=_positive(int),
                   help="run only the first N episodes of the suite")
    p.add_argument("--models", metavar="KIND=PATH,...",
                   help="perception checkpoints of pred_* pipelines, e.g. simplebev=PATH,"
                        "route=PATH,redlight=PATH (default: checkpoints/*-cpu; env BEVKIT_MODELS)")
    p.add_argument("--cache", metavar="DIR", help="keep each finished episode here and reuse "
                   "them when the same evaluation runs again (resume after an interruption)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_eval_drive)
    p = ev.add_parser("strip", help="a closed-loop frame strip: cameras, privileged BEV and "
                      "what the agent saw, for frames of one suite episode")
    p.add_argument("--agent", required=True, help="a shipped agent name or an agent folder")
    p.add_argument("--obs", help="observation pipeline (default: the agent's own)")
    p.add_argument("--suite", default="endless-cpu", help="endless[-cpu|-tiny]")
    p.add_argument("--episode", type=int, default=0, help="episode index in the suite")
    p.add_argument("--frames", type=_positive(int), default=6)
    p.add_argument("--every", type=_positive(float), default=5.0, help="seconds between frames")
    p.add_argument("--start", type=_non_negative(float), default=5.0, help="first frame [s]")
    p.add_argument("--models", metavar="KIND=PATH,...", help="as for eval drive")
    p.add_argument("--out", required=True, help="PNG or JPG to write")
    p.set_defaults(func=cmd_eval_strip)

    p = sub.add_parser("collect", help="record a dataset with the perturbed autopilot "
                       "(resumes an existing --out with the same config)")
    p.add_argument("--out", required=True, help="dataset folder, e.g. datasets/NAME")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--episodes", type=int, help="number of episodes")
    g.add_argument("--hours", type=float, help="hours of driving (episodes = ceil(h*3600/seconds))")
    p.add_argument("--towns", default="Town01-Town06", help="e.g. Town01-Town06 or Town01,Town03")
    p.add_argument("--seconds", type=float, default=60.0, help="episode length (simulated s)")
    p.add_argument("--workers", type=int, default=1, help="worker processes")
    _add_backend_args(p)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--val-share", type=float, default=0.1,
                   help="validation share, by episode (1: an evaluation-only test collection)")
    p.add_argument("--noise-lateral", type=float, default=0.2, help="share of episodes with "
                   "lateral perturbations")
    p.add_argument("--noise-longitudinal", type=float, default=0.2, help="share of episodes "
                   "with longitudinal perturbations")
    p.add_argument("--driver", default="autopilot",
                   help="who drives: autopilot (default) or frozen agents taking episodes in "
                        "turn, e.g. roach-cpu-s0,roach-cpu-s1 (labels stay the autopilot's)")
    p.add_argument("--driver-obs", default="",
                   help="observation pipeline the agent drivers see (default: their own), "
                        "e.g. pred_route")
    p.add_argument("--models", default=None,
                   help="perception checkpoints for --driver-obs: KIND=PATH,... (default: "
                        "checkpoints/*-cpu; env BEVKIT_MODELS)")
    p.add_argument("--jpeg-quality", type=int, default=92, help="90-95")
    p.add_argument("--shard-mb", type=float, default=256.0, help="close a shard at this size")
    p.add_argument("--resume", action="store_true", help="require an existing dataset to resume")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_config_args(p)
    p.set_defaults(func=cmd_collect)

    ds = sub.add_parser("dataset", help="inspect datasets").add_subparsers(
        dest="dataset_command", required=True)
    p = ds.add_parser("info", help="episodes, frames, hours per town and split, weather, noise")
    p.add_argument("path")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_dataset)
    p = ds.add_parser("validate", help="check schema, counts and hashes (exit 1 if invalid)")
    p.add_argument("path")
    p.add_argument("--deep", action="store_true", help="also decode every JPEG and BEV blob")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_dataset)
    p = ds.add_parser("show", help="write a PNG of one frame: cameras and BEV layers")
    p.add_argument("path")
    p.add_argument("--episode", type=int, default=0)
    p.add_argument("--frame", type=int, default=0)
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_dataset)

    p = sub.add_parser("study", help="the whole study: collect, train, evaluate, report "
                       "(resumable; finished steps are skipped)")
    p.add_argument("--preset", default="cpu", choices=["paper", "cpu", "tiny"])
    p.add_argument("--data", help="dataset folder (default datasets/PRESET)")
    p.add_argument("--runs", help="run folders (default runs/study-PRESET)")
    p.add_argument("--out", help="results and report (default reports/PRESET)")
    p.add_argument("--suite", help="closed-loop suite (default: the preset's)")
    p.add_argument("--seeds", help="agent seeds, e.g. 0,1,2")
    p.add_argument("--ppo-minutes", type=_non_negative(float),
                   help="PPO budget per agent (0: the preset's steps)")
    p.add_argument("--workers", type=_positive(int), help="closed-loop evaluation processes")
    p.add_argument("--only", help="run only the steps whose names start with these (comma list)")
    p.add_argument("--dry-run", action="store_true", help="print the plan, run nothing")
    p.set_defaults(func=cmd_study)

    p = sub.add_parser("report", help="assemble the thesis tables from the result files "
                       "under --out into --out/README.md")
    p.add_argument("--preset", default="cpu", choices=["paper", "cpu", "tiny"])
    p.add_argument("--out", default="reports/cpu", help="the study's results folder")
    p.add_argument("--print", action="store_true", help="also print the report")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("quickstart", help="the main job at a small default; writes a report")
    p.add_argument("--out", default="reports/quickstart")
    _add_config_args(p)
    p.set_defaults(func=cmd_quickstart)
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        rc = int(args.func(args) or 0)
    except BevkitError as e:      # bad input: one line (a message may quote a multi-line cause)
        print(f"bevkit: error: {' '.join(str(e).splitlines())}", file=sys.stderr)
        rc = 2
    except KeyboardInterrupt:
        print("bevkit: interrupted", file=sys.stderr)
        return 130
    if "torch.distributed" in sys.modules:       # a torchrun rank ends here (docs/ddp.md)
        from bevkit.train.supervised import exit_if_distributed
        exit_if_distributed(rc)
    return rc


if __name__ == "__main__":
    sys.exit(main())
