"""SimpleBEV model (SPEC 11): shapes, voxel projection geometry, pos_weight, overfitting."""

import numpy as np
import pytest
import torch
from conftest import load_tool

from bevkit import BevkitError
from bevkit.geometry import BEV_AREA_M, BevGrid
from bevkit.models.simplebev import (SimpleBEV, SimpleBEVConfig, VoxelLifter, build, loss,
                                     n_params, pos_weight_for, preset_config, voxel_cell_of)
from bevkit.render.camera import default_rig


# -------------------------------------------------------------------------------------------------
# shapes and presets
# -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("classes", [("road", "lane", "vehicle", "pedestrian"), ("road", "lane"),
                                     ("vehicle",)])
def test_tiny_output_shape_per_class_list(classes):
    torch.manual_seed(0)
    m = build("tiny", classes=classes).eval()
    c = m.cfg
    x = torch.rand(2, 3, 3, c.image_height, c.image_width)
    with torch.no_grad():
        y = m(x)
    assert y.shape == (2, len(classes), 48, 48)
    assert torch.isfinite(y).all()
    assert m.classes == tuple(classes)


def test_preset_configs_match_spec():
    p, c, t = (preset_config(k) for k in ("paper", "cpu", "tiny"))
    assert p.backbone == "efficientnet_b0" and (p.image_width, p.image_height) == (320, 160)
    assert p.grid == p.out_size == 192
    assert (c.image_width, c.image_height, c.out_size) == (160, 80, 96)
    assert (t.image_width, t.image_height, t.out_size, t.grid) == (64, 32, 48, 48)
    for cfg in (p, c, t):
        assert cfg.z_bins == 8 and cfg.z_min == 0.0 and cfg.z_max == 4.0
        assert cfg.pretrained is None
        assert SimpleBEVConfig.from_dict(cfg.to_dict()) == cfg


def test_cpu_preset_forward_shape():
    torch.manual_seed(0)
    m = build("cpu", classes=("road", "lane")).eval()
    x = torch.rand(1, 3, 3, 80, 160)
    with torch.no_grad():
        y = m(x)
    assert y.shape == (1, 2, 96, 96)
    assert 1e6 < n_params(m) < 30e6


def test_paper_preset_builds_with_full_grid():
    torch.manual_seed(0)
    m = build("paper")
    assert m.lifter.grids.shape == (3, 8 * 192, 192, 2)
    assert m.decoder.head.out_channels == 4
    assert 3e6 < n_params(m) < 30e6
    # one stride-8 feature map per camera at the paper input size
    with torch.no_grad():
        f = m.eval().image_features(torch.rand(1, 3, 3, 160, 320))
    assert f.shape == (1, 3, 128, 20, 40)


def test_coarser_voxel_grid_is_upsampled():
    torch.manual_seed(0)
    m = build("tiny", grid=24).eval()
    with torch.no_grad():
        y = m(torch.rand(1, 3, 3, 32, 64))
    assert y.shape == (1, 4, 48, 48)


def test_bad_inputs_are_refused():
    m = build("tiny")
    with pytest.raises(BevkitError, match="expects images"):
        m(torch.rand(1, 3, 3, 64, 64))
    with pytest.raises(BevkitError, match="not found"):
        build("tiny", pretrained="/nonexistent/weights.safetensors")
    with pytest.raises(BevkitError):
        preset_config("huge")
    with pytest.raises(BevkitError, match=r"unknown timm backbone 'resnet_nope'.*e\.g\. resnet18"):
        build("tiny", backbone="resnet_nope")


# -------------------------------------------------------------------------------------------------
# voxel projection
# -------------------------------------------------------------------------------------------------
def _ground_points():
    """Per camera, ground points (ego metres) in its view and inside the BEV area."""
    pts = {}
    for name, yaw in (("cam_left", 60.0), ("cam_front", 0.0), ("cam_right", -60.0)):
        a = np.radians(yaw)
        pts[name] = [(1.3 + d * np.cos(a), d * np.sin(a)) for d in (7.0, 11.0, 16.0)]
    pts["cam_front"] += [(24.0, -4.0), (9.0, 3.5)]
    return pts


@pytest.mark.parametrize("preset", ["tiny", "cpu", "paper"])
def test_painted_ground_feature_lands_in_its_bev_cell(preset):
    cfg = preset_config(preset)
    rig = default_rig().scaled(cfg.image_width, cfg.image_height)   # the model's cameras
    lifter = VoxelLifter(cfg, default_rig())
    grid = BevGrid(cfg.grid, cfg.grid / BEV_AREA_M)
    # a synthetic feature map finer than the image (the lifter samples in normalised image
    # coordinates, so any resolution works): a narrow Gaussian at the point's projection
    up = 8
    H, W = cfg.image_height * up, cfg.image_width * up
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
    for cam_name, points in _ground_points().items():
        for xy in points:
            row, col = voxel_cell_of(cfg, xy)
            centre = grid.px_to_ego(np.array([[col, row]], dtype=np.float64))[0]
            p = np.array([centre[0], centre[1], 0.0])
            feats = np.zeros((1, len(rig), 1, H, W), np.float32)
            seen_by = []
            for i, cam in enumerate(rig):
                uv, depth = cam.project_ego(p[None])
                if not cam.in_image(uv, depth)[0]:
                    continue
                seen_by.append(cam.name)
                # feature-map pixel centres in image pixels: (k + 0.5) / up - 0.5
                u_f = (uv[0, 0] + 0.5) * up - 0.5
                v_f = (uv[0, 1] + 0.5) * up - 0.5
                feats[0, i, 0] = np.exp(-((uu - u_f) ** 2 + (vv - v_f) ** 2) / (2 * 2.0 ** 2))
            assert cam_name in seen_by, (cam_name, xy)
            vox = lifter(torch.from_numpy(feats))                     # (1, 1, Z, Y, X)
            assert vox.shape == (1, 1, cfg.z_bins, cfg.grid, cfg.grid)
            ground = vox[0, 0, 0]                                      # z = 0 plane
            r, c = divmod(int(ground.argmax()), cfg.grid)
            assert (r, c) == (row, col), (preset, cam_name, xy, seen_by)
            assert ground[row, col] > 0.9       # averaged over the cameras that see it


def test_lifting_masks_follow_camera_views():
    cfg = preset_config("tiny")
    lifter = VoxelLifter(cfg)
    m = lifter.masks                                                   # (3, Z, Y, X)
    names = lifter.camera_names
    g = BevGrid(cfg.grid, cfg.grid / BEV_AREA_M)

    def seen(xy, z=0):
        r, c = voxel_cell_of(cfg, xy)
        return {n for n, k in zip(names, m[:, z, r, c].tolist()) if k}

    assert seen((-6.0, 0.0)) == set()                                  # behind the ego
    assert seen((15.0, 0.0)) == {"cam_front"}
    assert seen((5.0, 12.0)) == {"cam_left"}                           # + y is left
    assert seen((5.0, -12.0)) == {"cam_right"}
    assert seen((12.0, 6.0)) == {"cam_front", "cam_left"}              # overlap: averaged
    # BEV raster layout: row 0 is the far end, column 0 the left
    assert g.ego_to_px(np.array([[30.0, 19.0]]))[0].round().tolist() == [0.0, 0.0]
    # unseen voxels are zero, whatever the features
    vox = lifter(torch.ones(1, 3, 2, 4, 8))
    assert float(vox[0, :, 0, 47, 24].abs().max()) == 0.0
    np.testing.assert_allclose(vox[0, 0][m.sum(0) > 0].numpy(), 1.0, atol=1e-5)


# -------------------------------------------------------------------------------------------------
# loss
# -------------------------------------------------------------------------------------------------
def test_pos_weight_defaults_and_effect():
    w = pos_weight_for(("road", "lane", "vehicle", "pedestrian"))
    assert w.tolist() == [1.0, 8.0, 5.0, 15.0]
    assert pos_weight_for(("lane",), {"lane": 3.0}).tolist() == [3.0]
    torch.manual_seed(0)
    logits = torch.randn(2, 2, 8, 8)
    pos = torch.ones(2, 2, 8, 8)
    neg = torch.zeros(2, 2, 8, 8)
    lo, hi = torch.tensor([1.0, 1.0]), torch.tensor([1.0, 10.0])
    # positives: a higher weight raises the loss, exactly by the weight on that class
    assert loss(logits, pos, hi) > loss(logits, pos, lo)
    np.testing.assert_allclose(float(loss(logits[:, 1:], pos[:, 1:], hi[1:])),
                               10 * float(loss(logits[:, 1:], pos[:, 1:], lo[1:])), rtol=1e-5)
    # negatives are untouched by pos_weight
    np.testing.assert_allclose(float(loss(logits, neg, hi)), float(loss(logits, neg, lo)),
                               rtol=1e-6)
    with pytest.raises(BevkitError):
        loss(logits, pos, torch.ones(3))


# -------------------------------------------------------------------------------------------------
# training
# -------------------------------------------------------------------------------------------------
def test_tiny_model_overfits_one_batch():
    torch.manual_seed(0)
    m = build("tiny", classes=("road", "lane"))
    c, g = m.cfg, 48
    x = torch.rand(2, 3, 3, c.image_height, c.image_width)
    yy, xx = torch.meshgrid(torch.arange(g), torch.arange(g), indexing="ij")
    t = torch.zeros(2, 2, g, g)
    t[0, 0] = (xx > g // 2).float()
    t[1, 0] = (yy < g // 3).float()
    t[0, 1] = ((xx - g // 4).abs() < 2).float()
    t[1, 1] = ((yy - g // 4).abs() < 2).float()
    pw = pos_weight_for(c.classes)
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    first = last = None
    for _ in range(150):
        val = loss(m(x), t, pw)
        opt.zero_grad()
        val.backward()
        opt.step()
        last = val.item()
        first = last if first is None else first
        if last < 0.1 * first:
            break
    assert last < 0.1 * first, (first, last)


def test_model_is_device_agnostic_buffers():
    m = SimpleBEV(preset_config("tiny"))
    names = {n for n, _ in m.named_buffers()}
    assert {"lifter.grids", "lifter.masks", "lifter.inv_count", "mean", "std"} <= names
    # sampling grids are not part of the checkpoint (they come from calibration and config)
    assert not any(k.startswith("lifter.") for k in m.state_dict())


def test_pretrained_backbone_loads_from_a_local_file(tmp_path):
    import timm
    from safetensors.torch import save_file

    torch.manual_seed(1)
    full = timm.create_model("mobilenetv3_small_050", pretrained=False)
    path = tmp_path / "backbone.safetensors"
    save_file(full.state_dict(), str(path))
    m = build("tiny", pretrained=str(path))
    np.testing.assert_array_equal(m.backbone.state_dict()["conv_stem.weight"].numpy(),
                                  full.state_dict()["conv_stem.weight"].numpy())


# -------------------------------------------------------------------------------------------------
# tools/mask_iou_bounds.py (what the raster allows, reports/cpu/simplebev.md)
# -------------------------------------------------------------------------------------------------
def test_mask_bounds_perturb_exactly():
    import numpy as np
    tool = load_tool("mask_iou_bounds")
    m = np.zeros((8, 8), bool)
    m[2:6, 3] = True                                     # a 1 px line, 4 px long
    right = tool.shifted(m, 0, 1)
    assert right[2:6, 4].all() and right.sum() == 4 and not (right & m).any()
    edge = np.zeros((8, 8), bool)
    edge[0, 0] = True
    assert not tool.shifted(edge, -1, 0).any()          # leaves the grid, does not wrap
    p = tool.perturbations(m[None], 4, ("lane",))         # a stack of one class
    p = {kind: [x[0] for x in preds] for kind, preds in p.items()}
    assert len(p["shift_1px"]) == 4 and all(s.sum() == 4 for s in p["shift_1px"][2:])
    assert p["dilate_1px"][0].sum() == 4 + 4 + 4 + 2    # both sides and both ends
    assert not p["erode_1px"][0].any()                   # a 1 px line vanishes
    # max pooling (lane) to 4x4 cells of 2 px, then back up: the line becomes 2 px wide
    vox = p["voxel_grid"][0]
    assert vox.shape == (8, 8) and vox[2:6, 2:4].all() and vox.sum() == 8


def test_mask_bounds_cli_prints_bounds_for_a_dataset(two_town_tiny_dataset, capsys):
    import json
    tool = load_tool("mask_iou_bounds")
    tool.main(["--data", str(two_town_tiny_dataset), "--split", "all", "--preset", "tiny",
               "--frames", "10", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert out["frames"] == 10 and out["bev_px"] == 48 and out["voxel_grid"] == 48
    lane = out["iou"]["lane"]
    assert lane["voxel_grid"] == 1.0                     # the tiny grid is the output size
    assert 0.0 <= lane["shift_1px"] < 1.0 and 0.0 < out["pixel_share"]["road"] < 1.0
