"""Route-generation transformer and red-light classifier (SPEC 11, issue 6): the model modules."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch
from sklearn import metrics as skm

from bevkit import BevkitError
from bevkit.config import get_config
from bevkit.geometry import BevGrid
from bevkit.models import redlight as rl
from bevkit.models import route_transformer as rt


# -------------------------------------------------------------------------------------------------
# route transformer
# -------------------------------------------------------------------------------------------------
def synthetic_batch(grid: BevGrid, n: int = 4, seed: int = 0):
    """Curved roads with a side arm (road mask), their centre line (lane mask), five waypoints
    along the road ahead in ego metres, and the route mask: a band from the ego through them."""
    rng = np.random.default_rng(seed)
    S, k = grid.size_px, grid.px_per_m
    road_px = max(int(round(7.0 * k)), 3)
    masks = np.zeros((n, 2, S, S), np.float32)
    route = np.zeros((n, 1, S, S), np.float32)
    wps = np.zeros((n, 5, 2), np.float32)

    def px(points):
        return np.round(grid.ego_to_px(np.asarray(points))).astype(np.int32).reshape(-1, 1, 2)

    for i in range(n):
        curv = rng.uniform(-0.04, 0.04)
        x = np.linspace(-8.0, 32.0, 81)
        centre = np.stack([x, curv * x.clip(0) ** 2 / 2], -1)
        road, lane, band = (np.zeros((S, S), np.uint8) for _ in range(3))
        cv2.polylines(road, [px(centre)], False, 1, thickness=road_px)
        xj = rng.uniform(8, 20)        # a junction arm the route does not take
        cv2.polylines(road, [px([[xj, curv * xj * xj / 2], [xj, 20.0 * rng.choice([-1, 1])]])],
                      False, 1, thickness=road_px)
        cv2.polylines(lane, [px(centre)], False, 1, thickness=1)
        wx = np.sort(rng.uniform(2.0, 28.0, 5))
        wps[i] = np.stack([wx, curv * wx ** 2 / 2], -1)
        cv2.polylines(band, [px(np.concatenate([[[0.0, 0.0]], wps[i]]))], False, 1,
                      thickness=max(int(round(3.0 * k)), 2))
        masks[i, 0], masks[i, 1], route[i, 0] = road, lane, band
    return torch.from_numpy(masks), torch.from_numpy(wps), torch.from_numpy(route)


@pytest.mark.parametrize("preset", ["paper", "cpu", "tiny"])
def test_route_presets_follow_the_bev_config(preset):
    cfg = rt.preset_config(preset)
    bev = get_config(preset).bev
    assert cfg.bev_px == bev.size_px and cfg.px_per_m == bev.px_per_m
    assert cfg.bev_px == {"paper": 192, "cpu": 96, "tiny": 48}[preset]
    assert cfg.token_grid == cfg.bev_px // 8 and cfg.n_waypoints == 5
    assert rt.RouteTransformerConfig.from_dict(cfg.to_dict()) == cfg


def test_route_parameter_counts_grow_with_the_preset():
    counts = {p: rt.n_params(rt.build(p)) for p in ("tiny", "cpu", "paper")}
    assert 20_000 < counts["tiny"] < counts["cpu"] < counts["paper"]
    assert counts["cpu"] < 1_000_000 and counts["paper"] < 5_000_000


def test_route_tiny_shapes_and_attention_direction():
    torch.manual_seed(0)
    model = rt.build("tiny").eval()
    masks, wps, _ = synthetic_batch(BevGrid(48, 1.25), n=2)
    with torch.no_grad():
        logits, attn = model(masks, wps, return_attention=True)
    assert logits.shape == (2, 1, 48, 48) and torch.isfinite(logits).all()
    # BEV tokens are the queries (one row per location), the five waypoints the keys
    assert len(attn) == model.cfg.cross_layers
    assert attn[0].shape == (2, 6 * 6, 5)
    assert torch.allclose(attn[0].sum(-1), torch.ones(2, 36), atol=1e-5)
    with torch.no_grad():
        other = model(masks, wps + torch.tensor([0.0, 6.0]))
    assert not torch.allclose(logits, other)           # the waypoints matter


def test_route_rejects_wrong_inputs():
    model = rt.build("tiny")
    with pytest.raises(BevkitError, match="masks"):
        model(torch.zeros(1, 2, 96, 96), torch.zeros(1, 5, 2))
    with pytest.raises(BevkitError, match="waypoints"):
        model(torch.zeros(1, 2, 48, 48), torch.zeros(1, 4, 2))


def test_waypoint_token_position_matches_the_bev_raster():
    cfg = rt.preset_config("cpu")
    grid = BevGrid(cfg.bev_px, cfg.px_per_m)
    pts = np.array([[10.0, 0.0], [0.0, 0.0], [25.0, -6.0], [-4.0, 9.5]])
    r, c = rt.waypoints_to_token_grid(torch.tensor(pts), cfg)
    uv = grid.ego_to_px(pts)
    np.testing.assert_allclose(c.numpy(), (uv[:, 0] + 0.5) / 8 - 0.5, atol=1e-9)
    np.testing.assert_allclose(r.numpy(), (uv[:, 1] + 0.5) / 8 - 0.5, atol=1e-9)
    # a BEV token and a waypoint at its centre get the same positional encoding
    pe = rt.bev_positional_encoding(cfg.token_grid, cfg.width)
    row, col = 3, 7
    assert torch.allclose(rt.sincos_2d(torch.tensor(float(row)), torch.tensor(float(col)),
                                       cfg.width), pe[row * cfg.token_grid + col], atol=1e-6)


def test_tiny_route_model_overfits_one_batch():
    torch.manual_seed(0)
    masks, wps, target = synthetic_batch(BevGrid(48, 1.25), n=4, seed=0)
    assert 0.03 < target.mean() < 0.2                   # a band, not the whole road
    model = rt.build("tiny")
    opt = torch.optim.Adam(model.parameters(), lr=2e-2)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)       # tiny tensors: one thread is fastest on a busy machine
    try:
        first = None
        for step in range(80):                           # 10 % after 24-46 steps (seeds 0-4)
            loss = rt.loss(model(masks, wps), target)
            first = loss.item() if first is None else first
            if loss.item() <= 0.1 * first:
                break
            opt.zero_grad()
            loss.backward()
            opt.step()
    finally:
        torch.set_num_threads(threads)
    assert loss.item() <= 0.1 * first, f"loss {first:.3f} -> {loss.item():.3f} in {step} steps"


# -------------------------------------------------------------------------------------------------
# red-light classifier
# -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("preset,backbone,hw", [("paper", "efficientnet_b0", (160, 320)),
                                                ("cpu", "resnet18", (80, 160)),
                                                ("tiny", "mobilenetv3_small_050", (32, 64))])
def test_redlight_presets(preset, backbone, hw):
    cfg = rl.preset_config(preset)
    assert cfg.backbone == backbone and cfg.image_size == hw and cfg.pretrained is None
    assert rl.RedLightConfig.from_dict(cfg.to_dict()) == cfg


def test_redlight_parameter_counts():
    assert 3_900_000 < rl.n_params(rl.build("paper")) < 4_100_000       # efficientnet_b0, 1 out
    assert 11_000_000 < rl.n_params(rl.build("cpu")) < 11_300_000       # resnet18, 1 out


def test_redlight_tiny_forward_and_resize():
    torch.manual_seed(0)
    model = rl.build("tiny", cameras=["cam_front"]).eval()
    with torch.no_grad():
        out = model(torch.rand(3, 3, 32, 64))
        resized = model(torch.rand(2, 1, 3, 160, 320))    # the recorded camera size
    assert out.shape == (3,) and resized.shape == (2,)
    with pytest.raises(BevkitError, match="images"):
        model(torch.rand(1, 4, 32, 64))


def test_redlight_missing_local_weights_is_refused(tmp_path):
    with pytest.raises(BevkitError, match="not found"):
        rl.build("tiny", pretrained=str(tmp_path / "nope.safetensors"))


def test_pos_weight_doubles_the_positive_term():
    logit = torch.tensor([0.3, -1.2, 2.0, -0.5])
    pos = torch.ones(4)
    neg = torch.zeros(4)
    assert torch.allclose(rl.loss(logit, pos, pos_weight=2.0), 2 * rl.loss(logit, pos, 1.0))
    assert torch.allclose(rl.loss(logit, neg, pos_weight=2.0), rl.loss(logit, neg, 1.0))
    label = torch.tensor([1.0, 0.0, 1.0, 0.0])
    sp = torch.nn.functional.softplus
    by_hand = (2 * sp(-logit) * label + sp(logit) * (1 - label)).mean()
    assert torch.allclose(rl.loss(logit, label), by_hand)      # default pos_weight is 2.0


def test_redlight_metrics_on_a_fixed_example():
    labels = [1, 1, 0, 0, 1, 0]
    scores = [0.9, 0.4, 0.6, 0.2, 0.7, 0.55]
    m = rl.metrics(labels, scores)
    # predicted [1, 0, 1, 0, 1, 1]: tp 2, fn 1, fp 2, tn 1
    assert m["confusion"] == [[1, 2], [1, 2]]
    assert m["accuracy"] == pytest.approx(3 / 6)
    assert m["precision"] == pytest.approx(2 / 4)
    assert m["recall"] == pytest.approx(2 / 3)
    assert m["f1"] == pytest.approx(4 / 7)
    assert m["balanced_accuracy"] == pytest.approx((2 / 3 + 1 / 3) / 2)
    assert m["auroc"] == pytest.approx(7 / 9)            # 7 of 9 (pos, neg) pairs ordered
    assert (m["n"], m["n_pos"], m["n_neg"]) == (6, 3, 3)
    pred = (np.array(scores) >= 0.5).astype(int)
    assert m["f1"] == pytest.approx(skm.f1_score(labels, pred))
    assert m["auroc"] == pytest.approx(skm.roc_auc_score(labels, scores))
    assert m["balanced_accuracy"] == pytest.approx(skm.balanced_accuracy_score(labels, pred))
    assert rl.metrics(labels, scores, threshold=0.65)["confusion"] == [[3, 0], [1, 2]]


def test_redlight_metrics_one_class():
    m = rl.metrics([0, 0, 0], [0.1, 0.7, 0.2])
    assert m["auroc"] is None
    assert m["accuracy"] == pytest.approx(2 / 3) and m["balanced_accuracy"] == pytest.approx(2 / 3)
    assert m["precision"] == 0.0 and m["recall"] == 0.0 and m["f1"] == 0.0
    assert m["confusion"] == [[2, 1], [0, 0]]
    m = rl.metrics([1, 1], [0.9, 0.3])
    assert m["auroc"] is None and m["recall"] == 0.5 and m["balanced_accuracy"] == 0.5
    assert m["confusion"] == [[0, 0], [1, 1]]
    assert not any(isinstance(v, float) and math.isnan(v) for v in m.values())


# -------------------------------------------------------------------------------------------------
# checkpoint guards
# -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("mod,preset", [(rt, "tiny"), (rl, "tiny")])
def test_check_compatible(mod, preset):
    spec = mod.model_spec(mod.preset_config(preset))
    mod.check_compatible(spec, dict(spec))                      # identical: accepted
    mod.check_compatible({**spec, "input_shape": tuple(spec["input_shape"])}, spec)  # JSON lists
    other = mod.model_spec(mod.preset_config("cpu"))
    with pytest.raises(BevkitError, match="input_shape") as e:
        mod.check_compatible(spec, {"input_shape": other["input_shape"]})
    assert "\n" not in str(e.value) and str(spec["input_shape"]) in str(e.value)
    with pytest.raises(BevkitError, match="classes"):
        mod.check_compatible(spec, {"classes": ["road", "lane"]})
    with pytest.raises(BevkitError, match="records no 'seed'"):
        mod.check_compatible(spec, {"seed": 1})
