"""Perception in the loop (SPEC 7, 11, 13): the trained models behind the ``pred_*`` pipelines.

A `Perception` is owned by a `RoachEnv` whose observation pipeline has model-backed transforms
(``pred_road_lane``, ``pred_route``, ``pred_tl_binary``). It loads the models it needs once per
process (eval mode, ``torch.no_grad``, on cuda when available, else cpu; the number of torch
threads is left to the caller) and, per environment step:

1. renders the cameras for the current world state with `bevkit.render.scene.CameraRenderer`
   at the *recorded* resolution (320x160, SPEC 8) and with the calibration the SimpleBEV
   checkpoint recorded -- all three cameras when SimpleBEV runs, only the cameras the red-light
   checkpoint reads (its record decides: ``cam_front`` for the thesis' model, ``cam_front`` and
   ``cam_right`` for the cpu one) when it alone needs images (rendering is per camera, so an
   image is the same bytes either way); a fresh renderer per episode, seeded with the world
   seed, as the collector does;
2. encodes each image as JPEG at the collector's quality (92, `bevkit.data.writer.encode_jpeg`)
   and decodes it exactly as the dataset reader does for training (`decode_camera` =
   `BevDataset._decode` with ``fast_decode=True``: libjpeg's reduced decode when the model size
   is the recorded size / 2, 4 or 8, else a full decode and an INTER_AREA resize; BGR -> RGB),
   so the in-loop inputs are the training inputs;
3. runs SimpleBEV once on the three cameras batched as ``(1, 3, 3, H, W)`` and keeps the road and
   lane masks (sigmoid >= 0.5); the route model on ``(1, 2, S, S)`` road + lane masks and the
   next five target waypoints (ego frame, from GNSS + compass, ``world.next_targets(5)``); the
   red-light classifier on its cameras, ``(1, N, 3, H, W)`` in the checkpoint's camera order
   ("affected by a red light" when the probability >= the checkpoint's decision threshold,
   best.json ``threshold``: 0.5 unless the run applied its calibrated one, `bevkit.train.redlight`;
   held for best.json's ``hold_s`` seconds after the last red frame of the episode, 0 -- no
   hold -- unless the run records one, `bevkit.models.redlight.HeldDecision`).

Only what the pipeline needs is computed, once per step (a cache per frame). Wall time per
step is recorded per stage -- ``render`` (cameras + JPEG round trip + resize), ``simplebev``,
``route``, ``redlight`` -- in milliseconds; `mean_ms` gives the mean per step, which
`bevkit eval drive` reports as ``perception_ms``.

Models (`resolve_models`): a mapping ``{"simplebev": PATH, "route": PATH, "redlight": PATH}`` of
run folders (``bevkit train ...`` output with ``best.json`` + ``best.pt``). Defaults:
`DEFAULT_MODELS`, the committed cpu checkpoints under ``checkpoints/`` of the repository (found
from the package location; the current directory when bevkit is not run from a checkout).
Overrides, later wins: the environment variable ``BEVKIT_MODELS`` and then
``RoachEnv(models=...)`` / ``bevkit eval drive --models``, both as ``simplebev=PATH,route=PATH``
(or a dict). A relative override path is taken from the current directory, else from the
repository root.

A pipeline whose checkpoint is missing or does not fit (`check_model`: SimpleBEV without road
and lane classes, a BEV size or area other than the env's, a red-light input other than the
preset's camera size or a red-light camera the rig does not render, weights that do not load) is refused before any episode starts, with a
one-line `BevkitError` naming the path and how to fix it.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import cv2
import numpy as np

from bevkit import BevkitError
from bevkit.config import split_assignment

KINDS = ("simplebev", "route", "redlight")
STAGES = ("render", "simplebev", "route", "redlight")
DEFAULT_MODELS = {"simplebev": "checkpoints/simplebev-cpu-2c", "route": "checkpoints/route-cpu",
                  "redlight": "checkpoints/redlight-cpu"}
ENV_VAR = "BEVKIT_MODELS"
JPEG_QUALITY = 92              # `bevkit.data.collect.CollectConfig.jpeg_quality`
N_WAYPOINTS = 5
ROAD_LANE = ("road", "lane")

LABEL = {"simplebev": "SimpleBEV segmenter", "route": "route-generation transformer",
         "redlight": "red-light classifier"}
_TRAIN = {"simplebev": "bevkit train simplebev --data DATASET --classes road,lane --preset {p} "
                       "--out {path}",
          "route": "bevkit train route --data DATASET --preset {p} --out {path}",
          "redlight": "bevkit train redlight --data DATASET --preset {p} --out {path}"}


# ---------------------------------------------------------------------------------------------
# model paths

def repo_root() -> Path:
    """The checkout holding the package (``pyproject.toml`` next to ``bevkit/``), else the
    current directory."""
    here = Path(__file__).resolve().parents[2]
    return here if (here / "pyproject.toml").is_file() else Path.cwd()


def parse_models(text: str) -> dict:
    """``"simplebev=PATH,route=PATH"`` -> ``{"simplebev": PATH, "route": PATH}``."""
    out = {}
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        kind, path = split_assignment(part, "--models", "KIND=PATH joined by commas",
                                      "simplebev=runs/sb,route=runs/rt")
        if kind not in KINDS:
            raise BevkitError(f"--models: unknown model kind '{kind}' in '{part}'; use KIND=PATH "
                              f"with KIND one of {', '.join(KINDS)} (e.g. "
                              f"simplebev=runs/sb,route=runs/rt)")
        out[kind] = path
    return out


def _user_path(path) -> str:
    p = Path(path).expanduser()
    if not p.is_absolute():
        cand = Path.cwd() / p
        p = cand if cand.exists() or not (repo_root() / p).exists() else repo_root() / p
    return str(p)


def resolve_models(models=None, trained=None) -> dict:
    """{kind: absolute path} from the defaults, ``trained`` (the checkpoints an agent was trained
    with, `trained_models`; paths relative to the checkout), ``$BEVKIT_MODELS`` and ``models``
    (a dict or a ``KIND=PATH,...`` string), later ones winning."""
    root = repo_root()
    out = {k: str(root / v) for k, v in DEFAULT_MODELS.items()}
    out.update({k: str(root / v) for k, v in (trained or {}).items() if k in KINDS})
    env = os.environ.get(ENV_VAR, "").strip()
    if env:
        out.update({k: _user_path(v) for k, v in parse_models(env).items()})
    if models:
        if isinstance(models, str):
            models = parse_models(models)
        bad = [k for k in models if k not in KINDS]
        if bad:
            raise BevkitError(f"unknown model kind '{bad[0]}'; use {', '.join(KINDS)}")
        out.update({k: _user_path(v) for k, v in models.items() if v})
    return out


def trained_models(meta: dict) -> dict:
    """{kind: path} of the perception checkpoints an agent's ``agent.json`` (or a PPO run's
    record) says it was trained with: evaluating it as trained means feeding it the same ones."""
    return {k: d["path"] for k, d in (meta.get("models") or {}).items()
            if k in KINDS and isinstance(d, dict) and d.get("path")}


# ---------------------------------------------------------------------------------------------
# checking a checkpoint against a pipeline and an env config

def _refuse(kind: str, path, reason: str, cfg=None, pipeline: str = "") -> BevkitError:
    preset = getattr(cfg, "preset", None) or "cpu"
    who = f"observation pipeline '{pipeline}'" if pipeline else "the pipeline"
    out = "RUN" if Path(path).exists() else path      # never suggest overwriting a run
    fix = (f"train it with `{_TRAIN[kind].format(p=preset, path=out)}` or pass "
           f"--models {kind}=PATH (or {ENV_VAR}={kind}=PATH)")
    reason = " ".join(str(reason).split())
    return BevkitError(f"{who} needs a {LABEL[kind]} checkpoint at '{path}': {reason}; {fix}")


def check_model(kind: str, path, cfg=None, pipeline: str = "") -> tuple[Path, dict]:
    """(folder, best.json record) of the ``kind`` checkpoint at ``path`` after checking that it
    can serve ``pipeline`` in an env of config ``cfg`` (sizes are checked only with ``cfg``);
    reads JSON only, loads no weights."""
    from bevkit.train.supervised import read_record
    if kind not in KINDS:
        raise BevkitError(f"unknown model kind '{kind}'; use {', '.join(KINDS)}")
    p = Path(path)
    if not p.exists():
        raise _refuse(kind, path, "it does not exist", cfg, pipeline)
    try:
        folder, rec = read_record(p, kind)
    except BevkitError as e:
        raise _refuse(kind, path, str(e), cfg, pipeline) from None
    if not (folder / "best.pt").is_file():
        raise _refuse(kind, path, "best.pt is missing", cfg, pipeline)
    spec, mc = rec.get("model_spec") or {}, rec.get("model_config") or {}
    bev = getattr(cfg, "bev", None)
    try:
        if kind == "simplebev":
            from bevkit.data.schema import CAMERA_COLUMNS
            classes = list(mc.get("classes") or spec.get("classes") or [])
            if not all(c in classes for c in ROAD_LANE):
                raise ValueError(f"it predicts {','.join(classes) or 'nothing'}, not road and "
                                 "lane")
            if tuple(spec.get("cameras") or ()) != tuple(CAMERA_COLUMNS) or \
                    "calibration" not in spec:
                raise ValueError(f"it records cameras {spec.get('cameras')}, not "
                                 f"{list(CAMERA_COLUMNS)} with a calibration")
            if bev is not None:
                out = int(mc.get("out_size", -1))
                if out != bev.size_px:
                    raise ValueError(f"its BEV is {out} px; the {cfg.preset} env's BEV is "
                                     f"{bev.size_px} px")
                area = float(spec.get("bev_area_m", -1))
                if abs(area - bev.size_px / bev.px_per_m) > 1e-6:
                    raise ValueError(f"its BEV covers {area:g} m; the env's covers "
                                     f"{bev.size_px / bev.px_per_m:g} m")
        elif kind == "route":
            if spec.get("model") != "route_transformer" or \
                    spec.get("waypoint_frame") != "ego_m" or \
                    int(spec.get("n_waypoints", -1)) != N_WAYPOINTS:
                raise ValueError("it is not a route transformer on 5 ego-frame waypoints")
            if bev is not None:
                n = int(mc.get("bev_px", -1))
                if n != bev.size_px or abs(float(mc.get("px_per_m", -1)) - bev.px_per_m) > 1e-9:
                    raise ValueError(f"its BEV is {n} px at {mc.get('px_per_m')} px/m; the "
                                     f"{cfg.preset} env's is {bev.size_px} px at "
                                     f"{bev.px_per_m:g} px/m")
        else:
            from bevkit.data.schema import CAMERA_COLUMNS
            from bevkit.models.redlight import spec_cameras
            cams_read = spec_cameras(spec)
            if spec.get("model") != "redlight" or not cams_read:
                raise ValueError("it is not a red-light classifier on named cameras")
            missing = [c for c in cams_read if c not in CAMERA_COLUMNS]
            if missing:
                raise ValueError(f"it reads the camera(s) {missing}; the env's rig renders "
                                 f"{list(CAMERA_COLUMNS)}")
            cams = getattr(cfg, "cameras", None)
            if cams is not None:
                hw = (int(mc.get("image_height", -1)), int(mc.get("image_width", -1)))
                if hw != (cams.height, cams.width):
                    raise ValueError(f"its input is {hw[1]}x{hw[0]}; the {cfg.preset} preset's "
                                     f"cameras are {cams.width}x{cams.height}")
    except ValueError as e:
        raise _refuse(kind, path, str(e), cfg, pipeline) from None
    return folder, rec


def describe(kind: str, folder, rec: dict) -> dict:
    """What the harness reports about a model: path and best.json metric."""
    p = Path(folder).resolve()
    try:                       # reported relative to the checkout: no machine paths in results
        shown = str(p.relative_to(repo_root().resolve()))
    except ValueError:
        shown = str(folder)
    d = {"path": shown, "metric": rec.get("metric"), "value": rec.get("value"),
         "step": rec.get("step"), "preset": rec.get("preset"),
         "dataset": rec.get("dataset"), "git_revision": rec.get("git_revision")}
    if kind == "simplebev":
        d["classes"] = list((rec.get("model_config") or {}).get("classes") or [])
    if kind == "redlight":                       # its decision rule in the loop
        from bevkit.train.redlight import hold_of, threshold_of
        d["threshold"], d["hold_s"] = threshold_of(rec), hold_of(rec)
    return d


def models_in_use(pipeline, cfg=None, models=None) -> dict:
    """{kind: `describe`} of the checkpoints the `Pipeline` ``pipeline`` would load, each checked
    as `check_model` does ({} for a pipeline without models). Drive results and PPO runs record
    it, so a number always names the models behind it."""
    paths = resolve_models(models)
    return {k: describe(k, *check_model(k, paths[k], cfg, pipeline.spec))
            for k in pipeline.model_kinds}


# ---------------------------------------------------------------------------------------------
# camera preprocessing shared with the dataset reader

def decode_camera(data: bytes, size: tuple[int, int], recorded_hw: tuple[int, int]) -> np.ndarray:
    """JPEG bytes -> RGB uint8 (H, W, 3) at ``size`` = (W, H), exactly as
    `bevkit.data.dataset.BevDataset._decode` with ``fast_decode=True`` (recorded images of
    ``recorded_hw`` = (H, W), 160x320)."""
    W, H = size
    buf = np.frombuffer(data, np.uint8)
    flag = cv2.IMREAD_COLOR
    for k, fl in ((2, cv2.IMREAD_REDUCED_COLOR_2), (4, cv2.IMREAD_REDUCED_COLOR_4),
                  (8, cv2.IMREAD_REDUCED_COLOR_8)):
        if (W * k, H * k) == (recorded_hw[1], recorded_hw[0]):
            flag = fl
    img = cv2.imdecode(buf, flag)
    if img is None:
        raise BevkitError("a rendered camera image does not decode")
    if img.shape[1] != W or img.shape[0] != H:
        img = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)
    return img[:, :, ::-1]


def encode_camera(img_bgr: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    """The collector's encoding of a rendered BGR frame."""
    from bevkit.data.writer import encode_jpeg
    return encode_jpeg(img_bgr, quality)


# ---------------------------------------------------------------------------------------------
# the models, loaded once per process

_CACHE: dict = {}


def _load(kind: str, folder: Path, device, cfg, pipeline: str):
    w = folder / "best.pt"
    st = w.stat()
    key = (kind, str(folder.resolve()), st.st_mtime_ns, st.st_size, str(device))
    if key not in _CACHE:
        try:
            if kind == "simplebev":
                from bevkit.train.simplebev import load
                model, _ = load(folder, classes=None, device=device)
            elif kind == "route":
                from bevkit.train.route import load
                model, _ = load(folder, device=device)
            else:
                from bevkit.train.redlight import load
                model, _ = load(folder, device=device)
        except BevkitError as e:
            raise _refuse(kind, folder, str(e), cfg, pipeline) from None
        for p in model.parameters():
            p.requires_grad_(False)
        _CACHE[key] = model
    return _CACHE[key]


class Perception:
    """The perception models of one env and their per-step outputs (module docstring)."""

    def __init__(self, needs, cfg, models=None, device=None, pipeline: str = ""):
        import torch
        self.cfg = cfg
        self.pipeline = pipeline
        self.paths = resolve_models(models)
        self.needs = tuple(k for k in KINDS if k in set(needs))
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.records, self.folders, self.models = {}, {}, {}
        for k in self.needs:
            folder, rec = check_model(k, self.paths[k], cfg, pipeline)
            self.folders[k], self.records[k] = folder, rec
            self.models[k] = _load(k, folder, self.device, cfg, pipeline)
        from bevkit.data import schema as S
        from bevkit.render.camera import CameraRig, default_rig
        self.recorded_hw = tuple(S.CAMERA_SHAPE[:2])
        self.sizes = {}          # model -> (W, H) of its camera input
        if "simplebev" in self.needs:
            rec = self.records["simplebev"]
            mc = rec["model_config"]
            self.sizes["simplebev"] = (int(mc["image_width"]), int(mc["image_height"]))
            classes = list(mc["classes"])
            self.sb_channels = [classes.index(c) for c in ROAD_LANE]
            rig = CameraRig.from_dict(rec["model_spec"]["calibration"])
        else:
            rig = default_rig(self.recorded_hw[1], self.recorded_hw[0])
        if "redlight" in self.needs:
            from bevkit.models.redlight import HeldDecision, hold_steps
            from bevkit.train.redlight import hold_of, threshold_of
            rec = self.records["redlight"]
            cfg_rl = self.models["redlight"].cfg        # the checkpoint decides its cameras
            self.sizes["redlight"] = cfg_rl.camera_size   # recorded size when it crops
            self.rl_cameras = cfg_rl.cameras
            self.rl_threshold = threshold_of(rec)
            self.rl_hold_s = hold_of(rec)
            self._held = HeldDecision(hold_steps(self.rl_hold_s, cfg.sim.dt))   # reset per episode
            missing = [c for c in self.rl_cameras if c not in rig.names]
            if missing:
                raise _refuse("redlight", self.folders["redlight"],
                              f"it reads the camera(s) {missing}; the rig renders "
                              f"{list(rig.names)}", cfg, pipeline)
            if "simplebev" not in self.needs:
                rig = CameraRig(tuple(rig[n] for n in self.rl_cameras))
        self.rig = rig
        for cam in rig:
            if (cam.height, cam.width) != self.recorded_hw:
                raise _refuse("simplebev", self.folders.get("simplebev", "?"),
                              f"its calibration has {cam.name} at {cam.width}x{cam.height}, not "
                              f"the recorded {self.recorded_hw[1]}x{self.recorded_hw[0]}",
                              cfg, pipeline)
        self._renderer = None
        self._render_world = None
        self._world = self._snap = None
        self._frame: dict = {}
        self.reset_stats()

    # -- bookkeeping ---------------------------------------------------------------------------
    def reset_stats(self) -> None:
        self.steps = 0
        self.total_ms = {s: 0.0 for s in STAGES}
        self.last_ms = {s: 0.0 for s in STAGES}

    def mean_ms(self) -> dict:
        """Mean milliseconds per step of each stage this pipeline uses (``render`` only when a
        camera model runs), and their sum."""
        n = max(1, self.steps)
        cams = bool({"simplebev", "redlight"} & set(self.needs))
        used = [s for s in STAGES if (s == "render" and cams) or s in self.needs]
        out = {s: self.total_ms[s] / n for s in used}
        out["total"] = sum(out.values())
        return out

    def describe(self) -> dict:
        return {k: describe(k, self.folders[k], self.records[k]) for k in self.needs}

    def _time(self, stage: str, t0: float) -> None:
        ms = (time.perf_counter() - t0) * 1e3
        self.total_ms[stage] += ms
        self.last_ms[stage] += ms

    def new_frame(self, world, snap) -> None:
        """Called by the env before each observation: forget the last step's outputs."""
        if world is not self._render_world:
            self._renderer = None            # a new episode: a fresh renderer, built lazily
            self._render_world = world
            if "redlight" in self.needs:
                self._held.reset()
        self._world, self._snap = world, snap
        self._frame = {}
        self.steps += 1
        self.last_ms = {s: 0.0 for s in STAGES}

    # -- per-step outputs ----------------------------------------------------------------------
    def camera_images(self, model: str) -> np.ndarray:
        """uint8 (n_cam, 3, H, W) RGB inputs of ``model`` for the current frame (cameras in the
        rig's order; the red-light classifier's in its checkpoint's order)."""
        key = ("images", model)
        if key in self._frame:
            return self._frame[key]
        t0 = time.perf_counter()
        if "jpeg" not in self._frame:
            if self._renderer is None:
                from bevkit.render.scene import CameraRenderer
                w = self._render_world
                self._renderer = CameraRenderer(w.town, self.rig, seed=int(w.seed))
            imgs = self._renderer.render(self._snap, self._world.weather)
            self._frame["jpeg"] = {n: encode_camera(imgs[n]) for n in self.rig.names}
        jpeg = self._frame["jpeg"]
        names = self.rl_cameras if model == "redlight" else self.rig.names
        size = self.sizes[model]
        out = np.stack([decode_camera(jpeg[n], size, self.recorded_hw) for n in names])
        out = np.ascontiguousarray(out.transpose(0, 3, 1, 2))
        self._frame[key] = out
        self._time("render", t0)
        return out

    def road_lane(self) -> tuple[np.ndarray, np.ndarray]:
        """SimpleBEV's road and lane masks (S, S) float32 in {0, 1} for the current frame."""
        if "road_lane" not in self._frame:
            import torch
            imgs = self.camera_images("simplebev")
            t0 = time.perf_counter()
            with torch.no_grad():
                x = torch.from_numpy(imgs).to(self.device).float().div_(255.0)[None]
                prob = torch.sigmoid(self.models["simplebev"](x))[0, self.sb_channels]
                m = (prob >= 0.5).float().cpu().numpy()
            self._time("simplebev", t0)
            self._frame["road_lane"] = (m[0], m[1])
        return self._frame["road_lane"]

    def route(self, road: np.ndarray, lane: np.ndarray) -> np.ndarray:
        """The route model's mask (S, S) float32 in {0, 1} from road and lane masks (anything
        above 0 counts as a marking) and the world's next 5 target waypoints (ego frame, from
        GNSS + compass)."""
        import torch
        t0 = time.perf_counter()
        _, _, rel = self._world.next_targets(N_WAYPOINTS)
        masks = np.stack([np.asarray(road) >= 0.5, np.asarray(lane) > 0]).astype(np.float32)
        with torch.no_grad():
            m = torch.from_numpy(masks)[None].to(self.device)
            wp = torch.as_tensor(np.asarray(rel, np.float32).reshape(1, N_WAYPOINTS, 2),
                                 device=self.device)
            prob = torch.sigmoid(self.models["route"](m, wp))[0, 0]
            out = (prob >= 0.5).float().cpu().numpy()
        self._time("route", t0)
        return out

    def red_light(self) -> bool:
        """The classifier's "affected by a red light": probability >= its checkpoint's decision
        threshold, held for the checkpoint's ``hold_s`` after the episode's last red frame
        (called once a step: the hold counts frames)."""
        if "red" not in self._frame:
            import torch
            imgs = self.camera_images("redlight")
            t0 = time.perf_counter()
            with torch.no_grad():
                x = torch.from_numpy(imgs).to(self.device).float().div_(255.0)[None]
                p = float(torch.sigmoid(self.models["redlight"](x))[0])
            self._time("redlight", t0)
            self._frame["red_raw"] = p >= self.rl_threshold
            self._frame["red"] = self._held(self._frame["red_raw"])
            self._frame["red_p"] = p
        return self._frame["red"]

    def red_light_probability(self) -> float:
        """The classifier's probability behind this step's `red_light` (computed once a step;
        diagnostics, e.g. tools/redlight_trace.py)."""
        self.red_light()
        return self._frame["red_p"]

    def red_light_raw(self) -> bool:
        """This step's decision before the hold (probability >= threshold)."""
        self.red_light()
        return self._frame["red_raw"]


def perception_of(ctx) -> Perception:
    """The env's `Perception` (an env constructed with a model-backed pipeline owns one)."""
    p = getattr(ctx, "perception", None)
    if p is None:
        raise BevkitError("model-backed observation pipelines run inside a RoachEnv (which "
                          "loads the models); construct RoachEnv(obs=..., models=...)")
    return p


__all__ = ["Perception", "KINDS", "STAGES", "DEFAULT_MODELS", "ENV_VAR", "resolve_models",
           "parse_models", "check_model", "decode_camera", "encode_camera", "repo_root",
           "perception_of", "describe"]
