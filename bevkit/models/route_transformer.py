"""Route-generation transformer (SPEC 11, thesis 4.2.1), in one file.

Predicts the desired-route BEV channel from the road and lane masks and the next five target
waypoints, so a policy no longer needs the privileged route raster.

Inputs
    ``masks``      ``(B, 2, H, W)`` floats in [0, 1]: channel 0 road, channel 1 lane, in the
                   SPEC 7 BEV raster layout (row 0 far ahead, column 0 left, ``H = W`` the
                   preset's ``bev.size_px``). Ground-truth masks in training; SimpleBEV
                   probabilities may be passed at evaluation.
    ``waypoints``  ``(B, 5, 2)`` floats: the next five target waypoints in ego-relative metres
                   (x forward, y left), as a real car gets them from GNSS and compass.

Output
    ``(B, 1, H, W)`` route-mask logits (apply a sigmoid for probabilities).

Pipeline

1. **Conv encoder** over the two masks: three stride-2 conv stages (BatchNorm + ReLU) down to a
   feature map of ``width`` channels at stride 8 (``token_grid = H / 8`` cells a side: 24 in
   ``paper``, 12 in ``cpu``, 6 in ``tiny``). The stride-2 and stride-4 maps are kept as skips.
2. **BEV tokens**: the stride-8 map is flattened to ``token_grid**2`` tokens and a *fixed* 2D
   sinusoidal positional encoding is added (half the channels encode the row, half the column).
3. **Self-attention** over the BEV tokens: ``layers`` pre-norm ``torch.nn.TransformerEncoder``
   layers, so every location sees the global road layout (junction arms, lane continuations).
4. **Waypoint tokens**: each waypoint, scaled by ``1 / waypoint_scale`` (20 m), goes through an
   MLP; a learned index embedding (which of the five it is, i.e. the order along the route) and
   the same fixed sinusoidal encoding evaluated at the waypoint's *continuous* token-grid
   position are added. The latter puts waypoint keys in the same positional "language" as the
   BEV queries, so attention can match locations to nearby waypoints from the first step.
5. **Cross-attention** (``cross_layers`` pre-norm blocks: attention + feed-forward, residual).
   **The BEV tokens are the queries; the waypoint tokens are the keys and values.** Why this
   side: the output must stay spatial - one feature per BEV location - because the task is a
   segmentation. With BEV queries, every location asks "which of the waypoints concern me?"
   and the attention output keeps the ``token_grid**2`` layout, ready to be reshaped to a map.
   The opposite direction (waypoints querying the BEV) would return only five vectors, losing
   the spatial layout the segmentation head needs. Five keys also make it cheap.
6. **Tokens back to a map** ``(B, width, token_grid, token_grid)`` and a **segmentation head**:
   three (bilinear x2 upsample, concatenate the matching encoder skip - and at full resolution
   the input masks themselves - conv + BN + ReLU) stages, then a 1x1 conv to one logit channel.

Loss (:func:`loss`): BCE with logits; the trainer uses Adam, lr 1e-3 (40 epochs in ``paper``).

Device-agnostic: positional-encoding tables are buffers and follow ``.to(device)``.
:func:`check_compatible` refuses a checkpoint whose recorded :func:`model_spec` does not match.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import torch
import torch.nn as nn
import torch.nn.functional as F

from bevkit import BevkitError
from bevkit.geometry import BEV_BEHIND_M
from bevkit.models.checkpoint import check_spec

N_WAYPOINTS = 5


# -------------------------------------------------------------------------------------------------
# config and presets
# -------------------------------------------------------------------------------------------------
@dataclass
class RouteTransformerConfig:
    bev_px: int = 96                  # BEV side in pixels (= the preset's bev.size_px)
    px_per_m: float = 2.5             # BEV resolution (= the preset's bev.px_per_m)
    stride: int = 8                   # encoder output stride -> token grid = bev_px / stride
    width: int = 64                   # token / feature width
    heads: int = 4                    # attention heads (self- and cross-attention)
    layers: int = 2                   # self-attention layers over the BEV tokens
    cross_layers: int = 1             # cross-attention blocks (BEV queries -> waypoint keys)
    ff_mult: int = 4                  # feed-forward width = ff_mult * width
    dropout: float = 0.0
    n_waypoints: int = N_WAYPOINTS
    waypoint_scale: float = 20.0      # waypoints are divided by this (metres) before the MLP

    def __post_init__(self):
        for key in ("bev_px", "stride", "width", "heads", "layers", "cross_layers", "ff_mult",
                    "n_waypoints"):
            v = getattr(self, key)
            if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
                if not (key == "layers" and v == 0):
                    raise BevkitError(f"RouteTransformerConfig.{key} must be a positive "
                                      f"integer, got {v!r}")
        if self.stride != 8:
            raise BevkitError(f"RouteTransformerConfig.stride must be 8 (three stride-2 "
                              f"stages), got {self.stride}")
        if self.bev_px % self.stride:
            raise BevkitError(f"BEV size {self.bev_px} px is not a multiple of the encoder "
                              f"stride {self.stride}")
        if self.width % self.heads:
            raise BevkitError(f"width {self.width} is not divisible by heads {self.heads}")
        if self.width % 4:
            raise BevkitError(f"width {self.width} must be a multiple of 4 (2D sinusoidal "
                              "encoding: sin and cos for rows and columns)")
        if self.px_per_m <= 0 or self.waypoint_scale <= 0:
            raise BevkitError("px_per_m and waypoint_scale must be positive")

    @property
    def token_grid(self) -> int:
        return self.bev_px // self.stride

    @property
    def n_tokens(self) -> int:
        return self.token_grid ** 2

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "RouteTransformerConfig":
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise BevkitError(f"unknown RouteTransformerConfig fields: {sorted(unknown)}")
        return cls(**d)


def _bev(preset: str):
    from bevkit.config import get_config

    bev = get_config(preset).bev
    return bev.size_px, bev.px_per_m


def _paper(**kw) -> RouteTransformerConfig:
    px, k = _bev("paper")        # 192 px -> 24 x 24 = 576 tokens
    return RouteTransformerConfig(bev_px=px, px_per_m=k, width=128, heads=8, layers=4,
                                  cross_layers=2, dropout=0.1, **kw)


def _cpu(**kw) -> RouteTransformerConfig:
    px, k = _bev("cpu")          # 96 px -> 12 x 12 = 144 tokens
    return RouteTransformerConfig(bev_px=px, px_per_m=k, width=64, heads=4, layers=2,
                                  cross_layers=1, **kw)


def _tiny(**kw) -> RouteTransformerConfig:
    px, k = _bev("tiny")         # 48 px -> 6 x 6 = 36 tokens
    return RouteTransformerConfig(bev_px=px, px_per_m=k, width=32, heads=2, layers=1,
                                  cross_layers=1, ff_mult=2, **kw)


PRESETS = {"paper": _paper, "cpu": _cpu, "tiny": _tiny}


def preset_config(preset: str = "cpu", **overrides) -> RouteTransformerConfig:
    """The route-transformer config of a SPEC 2 preset, with field overrides."""
    if preset not in PRESETS:
        raise BevkitError(f"unknown preset '{preset}'; choose one of {sorted(PRESETS)}")
    cfg = PRESETS[preset]()
    return replace(cfg, **overrides) if overrides else cfg


# -------------------------------------------------------------------------------------------------
# positional encodings
# -------------------------------------------------------------------------------------------------
def sincos_2d(rows: torch.Tensor, cols: torch.Tensor, dim: int) -> torch.Tensor:
    """Fixed 2D sinusoidal encoding of (continuous) token-grid positions.

    ``rows``, ``cols``: tensors of the same shape ``S``; returns ``S + (dim,)``. The first half
    of the channels encodes the row, the second the column, each as ``[sin, cos]`` over
    ``dim / 4`` geometric frequencies (periods from 2*pi up to about 2*pi*100 cells).
    """
    quarter = dim // 4
    freq = torch.exp(-math.log(100.0) * torch.arange(quarter, dtype=torch.float32,
                                                     device=rows.device) / max(quarter, 1))

    def enc(p):
        a = p.float().unsqueeze(-1) * freq
        return torch.cat([a.sin(), a.cos()], -1)

    return torch.cat([enc(rows), enc(cols)], -1)


def bev_positional_encoding(grid: int, dim: int) -> torch.Tensor:
    """``(grid*grid, dim)`` encoding of the token-grid cell centres, row-major."""
    r, c = torch.meshgrid(torch.arange(grid, dtype=torch.float32),
                          torch.arange(grid, dtype=torch.float32), indexing="ij")
    return sincos_2d(r.reshape(-1), c.reshape(-1), dim)


def waypoints_to_token_grid(waypoints: torch.Tensor, cfg: RouteTransformerConfig):
    """Ego-relative metres ``(..., 2)`` -> continuous token-grid (row, col), matching the SPEC 7
    BEV raster (:meth:`bevkit.geometry.BevGrid.ego_to_px`) divided by the encoder stride."""
    u0 = cfg.bev_px / 2 - 0.5
    v0 = cfg.bev_px - BEV_BEHIND_M * cfg.px_per_m - 0.5
    u = u0 - waypoints[..., 1] * cfg.px_per_m
    v = v0 - waypoints[..., 0] * cfg.px_per_m
    # pixel centre p of the input covers token (p + 0.5) / stride - 0.5
    return (v + 0.5) / cfg.stride - 0.5, (u + 0.5) / cfg.stride - 0.5


# -------------------------------------------------------------------------------------------------
# building blocks
# -------------------------------------------------------------------------------------------------
def _conv_bn_relu(cin, cout, stride=1):
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


class MaskEncoder(nn.Module):
    """(B, 2, H, W) -> skips at strides 2 and 4 and the stride-8 map of ``width`` channels."""

    def __init__(self, width: int):
        super().__init__()
        c1, c2 = max(width // 4, 8), max(width // 2, 16)
        self.channels = (c1, c2, width)
        self.s2 = nn.Sequential(_conv_bn_relu(2, c1, 2), _conv_bn_relu(c1, c1))
        self.s4 = nn.Sequential(_conv_bn_relu(c1, c2, 2), _conv_bn_relu(c2, c2))
        self.s8 = nn.Sequential(_conv_bn_relu(c2, width, 2), _conv_bn_relu(width, width))

    def forward(self, x):
        f2 = self.s2(x)
        f4 = self.s4(f2)
        return f2, f4, self.s8(f4)


class CrossAttentionBlock(nn.Module):
    """Pre-norm cross-attention: queries = BEV tokens, keys/values = waypoint tokens; + FFN."""

    def __init__(self, dim: int, heads: int, ff: int, dropout: float):
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.norm_ff = nn.LayerNorm(dim)
        self.ff = nn.Sequential(nn.Linear(dim, ff), nn.GELU(), nn.Dropout(dropout),
                                nn.Linear(ff, dim), nn.Dropout(dropout))

    def forward(self, bev: torch.Tensor, wp: torch.Tensor, need_weights: bool = False):
        kv = self.norm_kv(wp)
        out, weights = self.attn(self.norm_q(bev), kv, kv, need_weights=need_weights)
        bev = bev + out
        bev = bev + self.ff(self.norm_ff(bev))
        return bev, weights


class _UpStage(nn.Module):
    def __init__(self, cin, cskip, cout):
        super().__init__()
        self.conv = nn.Sequential(_conv_bn_relu(cin + cskip, cout), _conv_bn_relu(cout, cout))

    def forward(self, x, skip):
        x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        return self.conv(torch.cat([x, skip], 1))


class SegHead(nn.Module):
    """Stride-8 map back to full resolution with the encoder skips (and the input masks)."""

    def __init__(self, channels: tuple[int, int, int]):
        super().__init__()
        c1, c2, w = channels
        self.up4 = _UpStage(w, c2, c2)
        self.up2 = _UpStage(c2, c1, c1)
        self.up1 = _UpStage(c1, 2, c1)
        self.out = nn.Conv2d(c1, 1, 1)

    def forward(self, x, f4, f2, masks):
        x = self.up4(x, f4)
        x = self.up2(x, f2)
        x = self.up1(x, masks)
        return self.out(x)


# -------------------------------------------------------------------------------------------------
# the model
# -------------------------------------------------------------------------------------------------
class RouteTransformer(nn.Module):
    """``forward(masks (B,2,H,W), waypoints (B,5,2)) -> (B,1,H,W)`` route logits."""

    def __init__(self, cfg: RouteTransformerConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or preset_config("cpu")
        w = cfg.width
        self.encoder = MaskEncoder(w)
        self.register_buffer("bev_pe", bev_positional_encoding(cfg.token_grid, w),
                             persistent=False)
        self.bev_in = nn.Linear(w, w)
        if cfg.layers:
            layer = nn.TransformerEncoderLayer(w, cfg.heads, cfg.ff_mult * w, cfg.dropout,
                                               activation="gelu", batch_first=True,
                                               norm_first=True)
            self.self_attn = nn.TransformerEncoder(layer, cfg.layers, enable_nested_tensor=False)
        else:
            self.self_attn = nn.Identity()
        self.wp_mlp = nn.Sequential(nn.Linear(2, w), nn.GELU(), nn.Linear(w, w), nn.GELU(),
                                    nn.Linear(w, w))
        self.wp_index = nn.Parameter(torch.randn(cfg.n_waypoints, w) * 0.02)
        self.cross = nn.ModuleList(
            CrossAttentionBlock(w, cfg.heads, cfg.ff_mult * w, cfg.dropout)
            for _ in range(cfg.cross_layers))
        self.norm_out = nn.LayerNorm(w)
        self.head = SegHead(self.encoder.channels)

    # -- pieces, exposed for inspection and tests --
    def waypoint_tokens(self, waypoints: torch.Tensor) -> torch.Tensor:
        """``(B, 5, 2)`` metres -> ``(B, 5, width)`` tokens (MLP + index + position encoding)."""
        cfg = self.cfg
        r, c = waypoints_to_token_grid(waypoints, cfg)
        pe = sincos_2d(r, c, cfg.width)
        return self.wp_mlp(waypoints / cfg.waypoint_scale) + self.wp_index + pe

    def _check_inputs(self, masks, waypoints):
        cfg = self.cfg
        want = (2, cfg.bev_px, cfg.bev_px)
        if masks.dim() != 4 or tuple(masks.shape[1:]) != want:
            raise BevkitError(f"route model expects masks (B, {', '.join(map(str, want))}), "
                              f"got {tuple(masks.shape)}")
        if (waypoints.dim() != 3 or tuple(waypoints.shape[1:]) != (cfg.n_waypoints, 2)
                or waypoints.shape[0] != masks.shape[0]):
            raise BevkitError(f"route model expects waypoints ({masks.shape[0]}, "
                              f"{cfg.n_waypoints}, 2) in ego metres, got "
                              f"{tuple(waypoints.shape)}")

    def forward(self, masks: torch.Tensor, waypoints: torch.Tensor,
                return_attention: bool = False):
        self._check_inputs(masks, waypoints)
        masks = masks.float()
        waypoints = waypoints.to(masks.dtype)
        B, g, w = masks.shape[0], self.cfg.token_grid, self.cfg.width
        f2, f4, f8 = self.encoder(masks)
        tokens = self.bev_in(f8.flatten(2).transpose(1, 2)) + self.bev_pe   # (B, g*g, w)
        tokens = self.self_attn(tokens)
        wp = self.waypoint_tokens(waypoints)                                  # (B, 5, w)
        attn = []
        for block in self.cross:
            tokens, a = block(tokens, wp, need_weights=return_attention)
            attn.append(a)
        fmap = self.norm_out(tokens).transpose(1, 2).reshape(B, w, g, g)
        logits = self.head(fmap, f4, f2, masks)
        if return_attention:
            return logits, attn        # each (B, g*g, 5): BEV location -> waypoint weights
        return logits


def build(preset: str = "cpu", **overrides) -> RouteTransformer:
    """Convenience: ``RouteTransformer(preset_config(preset, **overrides))``."""
    return RouteTransformer(preset_config(preset, **overrides))


def loss(logits: torch.Tensor, target: torch.Tensor, pos_weight: float | None = None):
    """BCE with logits against the route mask ``(B, 1, H, W)`` in {0, 1}."""
    if logits.shape != target.shape:
        raise BevkitError(f"logits {tuple(logits.shape)} and target {tuple(target.shape)} differ")
    pw = None if pos_weight is None else torch.tensor(float(pos_weight), device=logits.device)
    return F.binary_cross_entropy_with_logits(logits, target.float(), pos_weight=pw)


def n_params(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


# -------------------------------------------------------------------------------------------------
# checkpoint guard
# -------------------------------------------------------------------------------------------------
def model_spec(cfg: RouteTransformerConfig) -> dict:
    """What a checkpoint records so a later load can be checked (JSON-friendly)."""
    return {"model": "route_transformer",
            "input_shape": [2, cfg.bev_px, cfg.bev_px],
            "n_waypoints": cfg.n_waypoints,
            "waypoint_frame": "ego_m",
            "waypoint_scale": cfg.waypoint_scale,
            "px_per_m": cfg.px_per_m,
            "classes": ["route"],
            "output_shape": [1, cfg.bev_px, cfg.bev_px]}


def check_compatible(spec: dict, expected: dict, who: str = "route checkpoint") -> None:
    """Refuse a checkpoint whose spec differs from ``expected`` (see `checkpoint.check_spec`)."""
    check_spec(spec, expected, who)


__all__ = ["RouteTransformerConfig", "RouteTransformer", "PRESETS", "preset_config", "build",
           "loss", "n_params", "model_spec", "check_compatible", "sincos_2d",
           "bev_positional_encoding", "waypoints_to_token_grid", "N_WAYPOINTS"]
