"""A compact, lossless store of uint8 BEV observations for the imitation warm start.

The DAgger warm start keeps every labelled observation: at the cpu preset 60,000 stacks of
15 x 96 x 96 bytes, 8.3 GB. Every privileged channel takes at most four values (SPEC 7: 0/255;
lane 0/120/255; stop zones 0/80/170/255), so two bits per pixel hold it exactly: a quarter of
the memory. A channel whose values are not a known set (the target heatmap) is kept as bytes.
"""
from __future__ import annotations

import sys

import numpy as np
import torch

from bevkit import BevkitError
from bevkit.render.bev import LANE_BROKEN_VALUE, TL_VALUES, stack_value_u8

ON = stack_value_u8(1.0)


def channel_levels(name: str) -> tuple[int, ...] | None:
    """The uint8 values a channel of this meaning takes, or None when they are not a small set."""
    if name == "lane":
        return (0, stack_value_u8(LANE_BROKEN_VALUE), ON)
    if name.startswith("stop_"):
        return (0,) + tuple(stack_value_u8(v) for v in TL_VALUES)
    if name in ("road", "route", "tl_binary") or name.startswith(("vehicle_", "pedestrian_")):
        return (0, ON)
    return None


class StackBuffer:
    """`capacity` observations of shape (C, H, W) uint8; `put(i, x)` stores x (N, C, H, W) at
    rows i..i+N-1, `get(idx)` returns the rows idx as the uint8 tensor that was stored."""

    def __init__(self, capacity: int, channel_names, height: int, width: int):
        if sys.byteorder != "little":     # the int32 views below read pixel j as byte j
            raise BevkitError("StackBuffer needs a little-endian host (x86, ARM)")
        names = list(channel_names)
        self.shape = (len(names), int(height), int(width))
        self.names = names
        self.levels = levels = [channel_levels(n) for n in names]
        self.packed_ch = [c for c, lv in enumerate(levels) if lv is not None]
        self.raw_ch = [c for c, lv in enumerate(levels) if lv is None]
        self.w4 = (self.shape[2] + 3) // 4
        # a pixel's code is value >> 6: 0, 80, 120, 170, 255 -> 0, 1, 1, 2, 3 (one channel never
        # holds both 80 and 120); a packed byte holds four codes, pixel j in bits 2j..2j+1
        # (pixel j is byte j of a little-endian int32 in `put`).
        # Decoding is one table look-up per byte: table[k, byte] is the four pixel values of
        # channel k as the little-endian bytes of an int32.
        table = np.zeros((len(self.packed_ch), 256), np.uint32)
        byte = np.arange(256)
        for k, c in enumerate(self.packed_ch):
            lv = np.zeros(4, np.uint32)
            for v in levels[c]:
                lv[v >> 6] = v
            for j in range(4):
                table[k] |= lv[(byte >> (2 * j)) & 3] << (8 * j)
        self.table = torch.from_numpy(table.reshape(-1).view(np.int32))
        self.offset = (256 * torch.arange(len(self.packed_ch), dtype=torch.int32)
                       ).reshape(1, -1, 1, 1)
        H = self.shape[1]
        self.packed = torch.zeros((capacity, len(self.packed_ch), H, self.w4), dtype=torch.uint8)
        self.raw = torch.zeros((capacity, len(self.raw_ch), H, self.shape[2]), dtype=torch.uint8)

    @property
    def nbytes(self) -> int:
        return self.packed.numel() + self.raw.numel()

    def put(self, i: int, x: torch.Tensor) -> None:
        x = torch.as_tensor(x)
        if x.dtype != torch.uint8 or tuple(x.shape[1:]) != self.shape:
            raise BevkitError(f"StackBuffer holds uint8 {self.shape} stacks, got "
                              f"{x.dtype} {tuple(x.shape[1:])}")
        n = x.shape[0]
        if self.raw_ch:
            self.raw[i:i + n] = x[:, self.raw_ch]
        if not self.packed_ch:
            return
        v = x if len(self.packed_ch) == self.shape[0] else x[:, self.packed_ch]
        pad = self.w4 * 4 - self.shape[2]
        if pad:
            v = torch.nn.functional.pad(v, (0, pad))
        # four pixels as the bytes of an int32: codes = value >> 6 per byte, then the four
        # 2-bit codes gathered into the low byte (shifts by 6, 12, 18 bring bytes 1-3 down)
        u = v.contiguous().view(torch.int32)
        c = (u >> 6) & 0x03030303
        self.packed[i:i + n] = ((c | (c >> 6) | (c >> 12) | (c >> 18)) & 0xFF).to(torch.uint8)
        v = v[..., :self.shape[2]]
        back = self._unpack(self.packed[i:i + n])
        if not torch.equal(back, v):
            k = int((back != v).nonzero()[0, 1])
            c = self.packed_ch[k]
            bad = sorted(set(torch.unique(v[:, k]).tolist()) - set(self.levels[c]))
            raise BevkitError(f"channel '{self.names[c]}' holds the value(s) {bad}, not its "
                              f"levels {self.levels[c]}; the observation is not the SPEC 7 "
                              f"stack this buffer packs")

    def _unpack(self, p: torch.Tensor) -> torch.Tensor:
        """(B, Cp, H, W4) packed bytes -> (B, Cp, H, W) values."""
        # int32 indices: index_select takes them, and skipping the int64 copy halves the time
        vals = torch.index_select(self.table, 0, (p.int() + self.offset).flatten())
        out = vals.view(torch.uint8).reshape(p.shape[:3] + (-1,))
        return out if out.shape[-1] == self.shape[2] else out[..., :self.shape[2]]

    def get(self, idx) -> torch.Tensor:
        idx = torch.as_tensor(idx)
        if not self.raw_ch:
            return self._unpack(self.packed[idx]).contiguous()
        out = torch.empty((len(idx),) + self.shape, dtype=torch.uint8)
        out[:, self.raw_ch] = self.raw[idx]
        if self.packed_ch:
            out[:, self.packed_ch] = self._unpack(self.packed[idx])
        return out
