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


def _config(args):
    from bevkit.config import get_config
    return get_config(args.preset, args.overrides)


def cmd_towns(args) -> int:
    from bevkit.sim.layouts import TOWNS, get_town
    rows = [get_town(n).summary() for n in TOWNS]
    if args.map:
        import cv2
        from bevkit.render.topdown import town_map
        out = Path(args.map)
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
    cfg = _config(args)
    out = Path(args.out)
    if out.suffix.lower() != ".mp4":
        raise BevkitError(f"--out must end in .mp4, got '{out}'")
    stats = write_sim_video(args.town, cfg, args.seed, args.seconds, out, cameras=args.cameras,
                            weather=args.weather)
    print(json.dumps(stats))
    return 0


def cmd_sim_cameras(args) -> int:
    from bevkit.sim.video import write_camera_montage
    write_camera_montage(args.town, _config(args), args.seed, args.weather, Path(args.out),
                         warmup_s=args.warmup)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


def cmd_quickstart(args) -> int:
    from bevkit.quickstart import run_quickstart
    run_quickstart(Path(args.out), _config(args))
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="bevkit", description=__doc__)
    ap.add_argument("--version", action="version", version=f"bevkit {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("towns", help="list the six towns; --map DIR writes a PNG map of each")
    p.add_argument("--json", action="store_true")
    p.add_argument("--map", metavar="DIR")
    p.add_argument("--px-per-m", type=float, default=2.0)
    p.set_defaults(func=cmd_towns)

    p = sub.add_parser("config", help="print the resolved config of a preset as JSON")
    _add_config_args(p)
    p.set_defaults(func=cmd_config)

    sim = sub.add_parser("sim", help="look at the simulator").add_subparsers(dest="sim_command",
                                                                              required=True)
    p = sim.add_parser("video", help="drive a route and write an MP4 of the BEV and the town")
    p.add_argument("--town", default="Town03")
    p.add_argument("--seconds", type=float, default=60.0)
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
    p.add_argument("--warmup", type=float, default=5.0, help="seconds simulated first")
    p.add_argument("--out", required=True)
    _add_config_args(p)
    p.set_defaults(func=cmd_sim_cameras)

    p = sub.add_parser("quickstart", help="the main job at a small default; writes a report")
    p.add_argument("--out", default="reports/quickstart")
    _add_config_args(p)
    p.set_defaults(func=cmd_quickstart)
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except BevkitError as e:
        print(f"bevkit: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("bevkit: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
