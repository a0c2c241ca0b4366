"""The ROACH policy (SPEC 11): BEV conv encoder, measurement MLP, joint layers, a Beta policy
head and a value head.

Paper sizes (192 px): six conv layers with ReLU and no padding, 15->8 (k5 s2), 8->16 (k5 s2),
16->32 (k5 s2), 32->64 (k3 s2), 64->128 (k3 s2), 128->256 (k3 s1), flattened (1024 = 256 x 2 x 2);
measurements 6->256->256; joint (flat + 256) -> 512 -> 256; policy 256->256->256 then two
Linear(256->2) + Softplus giving Beta alpha and beta per action dimension (acceleration, steer);
value 256->256->256->1.

alpha = softplus(.) + 1 and beta = softplus(.) + 1: ROACH's choice, which keeps both above 1 so the
Beta is unimodal and its mode (alpha-1)/(alpha+beta-2) is defined (evaluation uses the mode).
Action a = 2x - 1 with x ~ Beta(alpha, beta).

Other input sizes (`conv_strides`): the kernels and channels stay; strides change so that the
flattened map is at least 1x1 without padding. 96 px (cpu): (2, 2, 2, 1, 2, 1) -> 256 x 1 x 1;
48 px (tiny): (2, 1, 2, 1, 1, 1) -> 256 x 1 x 1. The SPEC (after the thesis) adapts the *first*
layers; at 96 px that means a stride-1 first layer (96->92, then ROACH's strides, 1024 flat),
which we measured at 5.4 ms per sample forward+backward on one core against 1.7 ms for the
variant used here, so the cpu preset changes layer 4 instead. Both are recorded in the
checkpoint (`RoachPolicy.spec()`), which is what loading checks.
"""

from __future__ import annotations

import copy
import math

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.distributions import Beta

CHANNELS = (8, 16, 32, 64, 128, 256)
KERNELS = (5, 5, 5, 3, 3, 3)
ROACH_STRIDES = (2, 2, 2, 2, 2, 1)
STRIDES = {192: ROACH_STRIDES, 96: (2, 2, 2, 1, 2, 1), 48: (2, 1, 2, 1, 1, 1)}
X_EPS = 1e-4     # Beta samples are kept inside (eps, 1 - eps) for finite log-probs
# measurements[:3] are the previous step's throttle, steer, brake (bevkit.env.roach_env)
N_CONTROLS = 3


def conv_out(size: int, strides) -> int:
    for k, s in zip(KERNELS, strides):
        size = (size - k) // s + 1
        if size < 1:
            return 0
    return size


def conv_strides(size: int) -> tuple[int, ...]:
    """Strides for a square input of `size` px (see the module docstring)."""
    if size in STRIDES:
        return STRIDES[size]
    strides = list(ROACH_STRIDES)
    # relax stride-2 layers to stride 1, deepest first, until the output is at least 1x1
    for i in reversed(range(len(strides))):
        if conv_out(size, strides) >= 1:
            break
        strides[i] = 1
    if conv_out(size, strides) < 1:
        raise ValueError(f"BEV of {size} px is too small for the ROACH encoder")
    return tuple(strides)


def beta_mode(alpha: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """Mode of Beta(alpha, beta) for alpha, beta >= 1; 0.5 where both are 1 (uniform)."""
    den = alpha + beta - 2
    return torch.where(den > 1e-6, (alpha - 1) / den.clamp(min=1e-6), torch.full_like(den, 0.5))


class RoachPolicy(nn.Module):
    def __init__(self, in_channels: int = 15, size: int = 192, n_measurements: int = 6,
                 n_actions: int = 2, strides=None, ignore_controls: bool = False):
        super().__init__()
        self.in_channels, self.size, self.n_measurements = in_channels, size, n_measurements
        # zero the previous controls in the measurements: an imitating policy copies them
        # ("copycat": it holds the brake at a stop forever); see bevkit.train.ppo
        self.ignore_controls = bool(ignore_controls)
        self.strides = tuple(strides) if strides else conv_strides(size)
        layers, c = [], in_channels
        for co, k, s in zip(CHANNELS, KERNELS, self.strides):
            layers += [nn.Conv2d(c, co, k, s), nn.ReLU()]
            c = co
        self.cnn = nn.Sequential(*layers, nn.Flatten())
        out = conv_out(size, self.strides)
        if out < 1:
            raise ValueError(f"strides {self.strides} do not fit a {size} px BEV")
        self.flat = CHANNELS[-1] * out * out
        self.measure = nn.Sequential(nn.Linear(n_measurements, 256), nn.ReLU(),
                                     nn.Linear(256, 256), nn.ReLU())
        self.joint = nn.Sequential(nn.Linear(self.flat + 256, 512), nn.ReLU(),
                                   nn.Linear(512, 256), nn.ReLU())
        self.pi = nn.Sequential(nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU())
        self.alpha = nn.Linear(256, n_actions)
        self.beta = nn.Linear(256, n_actions)
        self.value = nn.Sequential(nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, 256),
                                   nn.ReLU(), nn.Linear(256, 1))

    def spec(self) -> dict:
        return {"in_channels": self.in_channels, "size": self.size,
                "n_measurements": self.n_measurements, "strides": list(self.strides),
                "input_shape": [self.in_channels, self.size, self.size],
                "ignore_controls": self.ignore_controls}

    @classmethod
    def from_spec(cls, spec: dict) -> "RoachPolicy":
        return cls(spec["in_channels"], spec["size"], spec["n_measurements"],
                   strides=spec.get("strides"),
                   ignore_controls=bool(spec.get("ignore_controls", False)))

    def features(self, bev: torch.Tensor, meas: torch.Tensor) -> torch.Tensor:
        if (bev.dim() == 4 and not bev.is_contiguous(memory_format=torch.channels_last)
                and self.cnn[0].weight.is_contiguous(memory_format=torch.channels_last)):
            # weights made channels-last (`bevkit.train.ppo`): the input follows, while still
            # uint8 (a quarter of the bytes of the float copy)
            bev = bev.contiguous(memory_format=torch.channels_last)
        if bev.dtype == torch.uint8:
            bev = bev.float().div_(255.0)   # the same values as bev.float() / 255, one copy
        if self.ignore_controls:
            meas = torch.cat([torch.zeros_like(meas[..., :N_CONTROLS]), meas[..., N_CONTROLS:]],
                             -1)
        return self.joint(torch.cat([self.cnn(bev), self.measure(meas.float())], -1))

    def forward(self, bev, meas):
        """-> alpha (B, 2), beta (B, 2), value (B,)."""
        h = self.features(bev, meas)
        p = self.pi(h)
        alpha = F.softplus(self.alpha(p)) + 1.0
        beta = F.softplus(self.beta(p)) + 1.0
        return alpha, beta, self.value(h).squeeze(-1)

    def dist(self, bev, meas):
        alpha, beta, value = self(bev, meas)
        return Beta(alpha, beta), value

    @torch.no_grad()
    def act(self, bev, meas, deterministic: bool = True):
        """Actions in [-1, 1]^2 (the Beta mode when deterministic) and x in (0, 1)."""
        alpha, beta, value = self(bev, meas)
        x = beta_mode(alpha, beta) if deterministic else Beta(alpha, beta).sample()
        x = x.clamp(X_EPS, 1 - X_EPS)
        return 2 * x - 1, x, value


def default_layout(policy: nn.Module) -> nn.Module:
    """The policy with every parameter in the default (contiguous) memory layout: itself when it
    is, else a copy. Saved agents load in that layout, and a channels-last copy of the same
    weights rounds differently, so a check that drives this one scores what the saved agent
    will drive."""
    if all(p.is_contiguous() for p in policy.parameters()):
        return policy
    return copy.deepcopy(policy).to(memory_format=torch.contiguous_format)


def log_prob_x(dist: Beta, x: torch.Tensor) -> torch.Tensor:
    """Sum over action dims of log Beta(x) (x in (0, 1)); the action a = 2x - 1 adds
    -2 log 2, a constant dropped in PPO ratios."""
    return dist.log_prob(x.clamp(X_EPS, 1 - X_EPS)).sum(-1)


def log_prob_action(dist: Beta, a: torch.Tensor) -> torch.Tensor:
    """log density of the action a = 2x - 1 (change of variables)."""
    return log_prob_x(dist, (a + 1) / 2) - a.shape[-1] * math.log(2.0)
