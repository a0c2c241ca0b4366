"""SimpleBEV multi-head BEV segmenter (SPEC 11, thesis 4.1.1), in one file.

Pipeline, for images of the three SPEC 8 cameras, ``(B, 3, 3, H, W)`` floats in [0, 1]:

1. ImageNet normalisation, then one timm backbone (``features_only=True``) shared by the cameras.
2. Multi-scale fusion: the backbone levels at strides 8, 16 and 32 are each reduced by a 1x1
   conv, bilinearly upsampled to stride 8, concatenated and mixed by a 3x3 conv -> ``feat_dim``.
3. Voxel lifting (:class:`VoxelLifter`): a voxel grid over the SPEC 7 BEV area (``grid`` x
   ``grid`` cells laid out exactly like the BEV raster of :class:`bevkit.geometry.BevGrid`: row
   0 is the far end, column 0 the left; ``z_bins`` horizontal planes from ``z_min`` to ``z_max``
   metres, **both ends included**, so the lowest plane is the ground itself). Every voxel centre
   is projected into every camera with the rig calibration (intrinsics scaled to the model's
   input size), its feature is sampled bilinearly with ``grid_sample`` and averaged over the
   cameras that see it (in front of the camera and inside the image); voxels no camera sees are
   zero. The normalised sampling grids and validity masks depend only on calibration and config
   and are buffers computed once in ``__init__``.
4. Z folded into channels (``feat_dim * z_bins``) and compressed by a 3x3 conv to ``bev_dim``.
5. A small residual BEV decoder (two residual blocks at full grid resolution, two at half
   resolution, upsampled and added back), bilinear upsampling to ``out_size`` when the voxel grid
   is coarser than the output, and one 1x1 output channel per class (logits).

``forward(images) -> (B, n_classes, out_size, out_size)`` logits in the BEV raster layout.

Nothing is downloaded: the backbone is built with ``pretrained=False`` unless
``SimpleBEVConfig.pretrained`` names a local weights file, which timm then loads from disk.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, replace

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from bevkit import BevkitError
from bevkit.geometry import BEV_AREA_M, BevGrid
from bevkit.models import check_backbone
from bevkit.render.camera import CameraRig, default_rig

DEFAULT_POS_WEIGHT = {"pedestrian": 15.0, "lane": 8.0, "vehicle": 5.0, "road": 1.0}
THESIS_CLASSES_4 = ("road", "lane", "vehicle", "pedestrian")
THESIS_CLASSES_2 = ("road", "lane")

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


# -------------------------------------------------------------------------------------------------
# config and presets
# -------------------------------------------------------------------------------------------------
@dataclass
class SimpleBEVConfig:
    backbone: str = "efficientnet_b0"      # a timm model name (features_only must work)
    pretrained: str | None = None          # local weights file for the backbone, or None
    image_width: int = 160                 # model input per camera (data are resampled to it)
    image_height: int = 80
    grid: int = 96                         # voxel grid X = Y cells over the 38.4 m BEV square
    z_bins: int = 8                        # horizontal voxel planes ...
    z_min: float = 0.0                     # ... from z_min ...
    z_max: float = 4.0                     # ... to z_max metres (both included)
    feat_dim: int = 64                     # image feature width after fusion (stride 8)
    bev_dim: int = 64                      # BEV feature width after the Z compression
    classes: tuple[str, ...] = THESIS_CLASSES_4
    out_size: int = 96                     # output BEV pixels (= the preset's BEV size)

    def __post_init__(self):
        self.classes = tuple(self.classes)
        if not self.classes:
            raise BevkitError("SimpleBEV needs at least one class")
        if len(set(self.classes)) != len(self.classes):
            raise BevkitError(f"duplicate classes in {self.classes}")
        for key in ("image_width", "image_height", "grid", "z_bins", "feat_dim", "bev_dim",
                    "out_size"):
            v = getattr(self, key)
            if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
                raise BevkitError(f"SimpleBEVConfig.{key} must be a positive integer, got {v!r}")
        if self.image_width % 8 or self.image_height % 8:
            raise BevkitError("SimpleBEV image size must be a multiple of 8 (stride-8 features), "
                              f"got {self.image_width}x{self.image_height}")
        if not self.z_max > self.z_min:
            raise BevkitError("SimpleBEVConfig.z_max must be above z_min")
        if self.grid > self.out_size:
            raise BevkitError(f"the voxel grid ({self.grid}) may be coarser than the output "
                              f"({self.out_size}), not finer")

    @property
    def n_classes(self) -> int:
        return len(self.classes)

    @property
    def image_size(self) -> tuple[int, int]:
        """(height, width) of one camera image."""
        return (self.image_height, self.image_width)

    def z_levels(self) -> np.ndarray:
        if self.z_bins == 1:
            return np.array([self.z_min])
        return np.linspace(self.z_min, self.z_max, self.z_bins)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["classes"] = list(self.classes)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "SimpleBEVConfig":
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(d) - known
        if unknown:
            raise BevkitError(f"unknown SimpleBEVConfig fields: {sorted(unknown)}")
        return cls(**d)


def _paper(**kw) -> SimpleBEVConfig:
    return SimpleBEVConfig(backbone="efficientnet_b0", image_width=320, image_height=160,
                           grid=192, feat_dim=128, bev_dim=128, out_size=192, **kw)


def _cpu(**kw) -> SimpleBEVConfig:
    # Backbone chosen by measurement (CPU, 1 thread, batch 1, 3 x 160x80, best of 6):
    # backbone alone resnet18 61 ms, efficientnet_b0 41 ms, mobilenetv3_large_100 24 ms; whole
    # model 339 / 320 / 306 ms; training step (batch 2, fwd+bwd) 1574 / 1602 / 1776 ms. The
    # voxel lifting and BEV decoder dominate, so the backbones are close; efficientnet_b0 is
    # faster than resnet18 at inference with 2.6x fewer parameters, trains as fast, and is the
    # paper backbone (one set of local pretrained weights serves both presets).
    # Voxel grid 48 (0.8 m cells, decoded and upsampled to the 96 px output): tools/
    # bench_models.py at 1 thread, batch 4: a training step 981 ms against 2964 ms at grid 96,
    # inference 75 against 189 ms per frame (the lifting and the 4x larger voxel volume
    # dominate), so a 2-core hour trains 3x more samples.
    return SimpleBEVConfig(backbone="efficientnet_b0", image_width=160, image_height=80,
                           grid=48, feat_dim=64, bev_dim=64, out_size=96, **kw)


def _tiny(**kw) -> SimpleBEVConfig:
    return SimpleBEVConfig(backbone="mobilenetv3_small_050", image_width=64, image_height=32,
                           grid=48, feat_dim=16, bev_dim=16, out_size=48, **kw)


PRESETS = {"paper": _paper, "cpu": _cpu, "tiny": _tiny}


def preset_config(preset: str = "cpu", **overrides) -> SimpleBEVConfig:
    """The SimpleBEV config of a SPEC 2 preset, with field overrides (e.g. ``classes=...``)."""
    if preset not in PRESETS:
        raise BevkitError(f"unknown preset '{preset}'; choose one of {sorted(PRESETS)}")
    cfg = PRESETS[preset]()
    return replace(cfg, **overrides) if overrides else cfg


# -------------------------------------------------------------------------------------------------
# loss
# -------------------------------------------------------------------------------------------------
def pos_weight_for(classes, overrides: dict | None = None) -> torch.Tensor:
    """Per-class BCE ``pos_weight`` (SPEC 11 defaults: pedestrian 15, lane 8, vehicle 5, road 1;
    any other class 1), shape (n_classes,)."""
    table = dict(DEFAULT_POS_WEIGHT)
    table.update(overrides or {})
    return torch.tensor([float(table.get(c, 1.0)) for c in classes], dtype=torch.float32)


def loss(logits: torch.Tensor, target: torch.Tensor,
         pos_weight: torch.Tensor | None = None) -> torch.Tensor:
    """Mean BCE with logits over (B, C, H, W); ``pos_weight`` (C,) scales the positive term."""
    if logits.shape != target.shape:
        raise BevkitError(f"logits {tuple(logits.shape)} and target {tuple(target.shape)} differ")
    pw = None
    if pos_weight is not None:
        pw = torch.as_tensor(pos_weight, dtype=logits.dtype, device=logits.device)
        if pw.numel() != logits.shape[1]:
            raise BevkitError(f"pos_weight has {pw.numel()} entries for {logits.shape[1]} classes")
        pw = pw.view(-1, 1, 1)
    return F.binary_cross_entropy_with_logits(logits, target.to(logits.dtype), pos_weight=pw)


# -------------------------------------------------------------------------------------------------
# voxel lifting
# -------------------------------------------------------------------------------------------------
def voxel_centres_ego(cfg: SimpleBEVConfig) -> np.ndarray:
    """Ego-frame metres of every voxel centre, shape (Z, grid, grid, 3), BEV raster layout."""
    g = BevGrid(cfg.grid, cfg.grid / BEV_AREA_M)
    xy = g.cell_centres_ego()                                     # (Y, X, 2)
    z = cfg.z_levels()
    out = np.empty((len(z), cfg.grid, cfg.grid, 3))
    out[..., :2] = xy[None]
    out[..., 2] = z[:, None, None]
    return out


def voxel_cell_of(cfg: SimpleBEVConfig, xy) -> tuple[int, int]:
    """(row, col) of the voxel-grid cell containing the ego-frame point ``xy`` (metres)."""
    g = BevGrid(cfg.grid, cfg.grid / BEV_AREA_M)
    u, v = g.ego_to_px(np.asarray(xy, dtype=np.float64)[None])[0]
    return int(np.floor(v + 0.5)), int(np.floor(u + 0.5))


class VoxelLifter(nn.Module):
    """Image features of N cameras -> voxel features (B, C, Z, Y, X), averaged over the cameras
    that see each voxel. Works with feature maps of any resolution: pixel coordinates are
    normalised by the input image size with ``align_corners=False`` (the feature map covers the
    image edge to edge), so a stride-8 map and a full-resolution map are sampled at the same
    places. Sampling uses border padding: a voxel whose centre projects inside the image but
    within half a feature pixel of its edge takes the edge feature (no fade to zero); voxels
    outside the image or behind the camera are removed by the validity mask."""

    def __init__(self, cfg: SimpleBEVConfig, rig: CameraRig | None = None, min_depth: float = 0.1):
        super().__init__()
        rig = (rig or default_rig()).scaled(cfg.image_width, cfg.image_height)  # scales K
        self.camera_names = rig.names
        centres = voxel_centres_ego(cfg)                           # (Z, Y, X, 3)
        W, H = cfg.image_width, cfg.image_height
        grids, masks = [], []
        for cam in rig:
            uv, depth = cam.project_ego(centres)                   # NaN uv behind the camera
            ok = (depth > min_depth) & cam.in_image(uv, depth)
            gx = (2.0 * uv[..., 0] + 1.0) / W - 1.0                # pixel centre u -> [-1, 1]
            gy = (2.0 * uv[..., 1] + 1.0) / H - 1.0
            grid = np.stack([gx, gy], -1)
            grid[~ok] = 0.0                                        # finite; masked out below
            grids.append(grid)
            masks.append(ok)
        Z, Y, X = centres.shape[:3]
        self.shape = (Z, Y, X)
        # (N, Z*Y, X, 2) sampling grids and (N, Z, Y, X) validity, float32 buffers
        self.register_buffer("grids", torch.from_numpy(
            np.stack(grids).reshape(len(rig), Z * Y, X, 2)).float(), persistent=False)
        self.register_buffer("masks", torch.from_numpy(np.stack(masks)).float(),
                             persistent=False)
        self.register_buffer("inv_count", 1.0 / self.masks.sum(0).clamp(min=1.0),
                             persistent=False)

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        """feats (B, N, C, h, w) -> voxel features (B, C, Z, Y, X)."""
        B, N, C = feats.shape[:3]
        if N != self.grids.shape[0]:
            raise BevkitError(f"expected features of {self.grids.shape[0]} cameras, got {N}")
        Z, Y, X = self.shape
        acc = feats.new_zeros(B, C, Z, Y, X)
        for i in range(N):
            grid = self.grids[i].to(feats.dtype).expand(B, -1, -1, -1)
            s = F.grid_sample(feats[:, i], grid, mode="bilinear", padding_mode="border",
                              align_corners=False)                  # (B, C, Z*Y, X)
            acc = acc + s.view(B, C, Z, Y, X) * self.masks[i].to(feats.dtype)
        return acc * self.inv_count.to(feats.dtype)


# -------------------------------------------------------------------------------------------------
# network
# -------------------------------------------------------------------------------------------------
def _conv_bn_relu(cin, cout, k=3, stride=1):
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, k // 2, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class ResBlock(nn.Module):
    """A ResNet basic block (optionally strided, with a 1x1 projection shortcut)."""

    def __init__(self, cin, cout, stride=1):
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout),
            nn.ReLU(inplace=True),
            nn.Conv2d(cout, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout))
        self.short = (nn.Identity() if stride == 1 and cin == cout else
                      nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False),
                                    nn.BatchNorm2d(cout)))

    def forward(self, x):
        return F.relu(self.body(x) + self.short(x))


class BevDecoder(nn.Module):
    """Small residual BEV decoder: 2 blocks at 1x, 2 at 1/2, upsample and add, 1x1 class head."""

    def __init__(self, dim: int, n_classes: int, out_size: int):
        super().__init__()
        self.out_size = out_size
        self.stage1 = nn.Sequential(ResBlock(dim, dim), ResBlock(dim, dim))
        self.stage2 = nn.Sequential(ResBlock(dim, 2 * dim, stride=2), ResBlock(2 * dim, 2 * dim))
        self.up = nn.Sequential(nn.Conv2d(2 * dim, dim, 1, bias=False), nn.BatchNorm2d(dim))
        self.fuse = _conv_bn_relu(dim, dim)
        self.head = nn.Conv2d(dim, n_classes, 1)     # the only change from single-class SimpleBEV

    def forward(self, x):
        a = self.stage1(x)
        b = self.stage2(a)
        x = F.relu(a + F.interpolate(self.up(b), size=a.shape[-2:], mode="bilinear",
                                     align_corners=False))
        if x.shape[-1] != self.out_size:
            x = F.interpolate(x, size=(self.out_size, self.out_size), mode="bilinear",
                              align_corners=False)
        return self.head(self.fuse(x))


def _make_backbone(cfg: SimpleBEVConfig) -> nn.Module:
    import timm

    check_backbone(cfg.backbone)
    if cfg.pretrained is None:
        return timm.create_model(cfg.backbone, pretrained=False, features_only=True)
    path = os.fspath(cfg.pretrained)
    if not os.path.isfile(path):
        raise BevkitError(f"pretrained backbone weights not found: {path} (nothing is "
                          "downloaded; give a local file or None)")
    return timm.create_model(cfg.backbone, pretrained=True, features_only=True,
                             pretrained_cfg_overlay={"file": path})


class MultiScaleFusion(nn.Module):
    """Backbone levels at strides 8, 16, 32 -> one stride-8 map of ``dim`` channels."""

    def __init__(self, channels, dim):
        super().__init__()
        red = max(dim // 2, 8)
        self.lateral = nn.ModuleList(nn.Conv2d(c, red, 1) for c in channels)
        self.mix = nn.Sequential(_conv_bn_relu(red * len(channels), dim), nn.Conv2d(dim, dim, 1))

    def forward(self, feats):
        size = feats[0].shape[-2:]
        ups = [lat(f) if i == 0 else
               F.interpolate(lat(f), size=size, mode="bilinear", align_corners=False)
               for i, (lat, f) in enumerate(zip(self.lateral, feats))]
        return self.mix(torch.cat(ups, 1))


class SimpleBEV(nn.Module):
    """SimpleBEV multi-head segmenter; see the module docstring."""

    def __init__(self, cfg: SimpleBEVConfig | None = None, rig: CameraRig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or preset_config("cpu")
        rig = rig or default_rig()
        self.n_cams = len(rig)
        self.backbone = _make_backbone(cfg)
        red = self.backbone.feature_info.reduction()
        chans = self.backbone.feature_info.channels()
        self.levels = [i for i, r in enumerate(red) if r in (8, 16, 32)]
        if not self.levels or red[self.levels[0]] != 8:
            raise BevkitError(f"backbone '{cfg.backbone}' has no stride-8 feature level ({red})")
        self.fusion = MultiScaleFusion([chans[i] for i in self.levels], cfg.feat_dim)
        self.lifter = VoxelLifter(cfg, rig)
        self.compress = _conv_bn_relu(cfg.feat_dim * cfg.z_bins, cfg.bev_dim)
        self.decoder = BevDecoder(cfg.bev_dim, cfg.n_classes, cfg.out_size)
        self.register_buffer("mean", torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1),
                             persistent=False)
        self.register_buffer("std", torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1),
                             persistent=False)

    @property
    def classes(self) -> tuple[str, ...]:
        return self.cfg.classes

    def image_features(self, images: torch.Tensor) -> torch.Tensor:
        """(B, N, 3, H, W) in [0, 1] -> fused stride-8 features (B, N, feat_dim, H/8, W/8)."""
        B, N = images.shape[:2]
        x = (images.flatten(0, 1) - self.mean) / self.std
        feats = self.backbone(x)
        f = self.fusion([feats[i] for i in self.levels])
        return f.view(B, N, *f.shape[1:])

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        cfg = self.cfg
        want = (self.n_cams, 3, cfg.image_height, cfg.image_width)
        if images.dim() != 5 or tuple(images.shape[1:]) != want:
            raise BevkitError(f"SimpleBEV expects images (B, {', '.join(map(str, want))}), got "
                              f"{tuple(images.shape)}")
        vox = self.lifter(self.image_features(images))           # (B, C, Z, Y, X)
        bev = self.compress(vox.flatten(1, 2))                   # Z folded into channels
        return self.decoder(bev)                                 # (B, n_classes, out, out)


def build(preset: str = "cpu", rig: CameraRig | None = None, **overrides) -> SimpleBEV:
    """Convenience: ``SimpleBEV(preset_config(preset, **overrides), rig)``."""
    return SimpleBEV(preset_config(preset, **overrides), rig)


def n_params(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
