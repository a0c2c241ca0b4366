"""The imitation label buffer packs the uint8 ROACH stack at 2 bits a pixel, losslessly."""
import numpy as np
import pytest
import torch

from bevkit import BevkitError
from bevkit.env.pipelines import Pipeline
from bevkit.train.stack_buffer import StackBuffer, channel_levels


def random_stacks(names, n, h, w, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.zeros((n, len(names), h, w), dtype=torch.uint8)
    for c, name in enumerate(names):
        lv = channel_levels(name)
        if lv is None:
            x[:, c] = torch.randint(0, 256, (n, h, w), generator=g, dtype=torch.uint8)
        else:
            lv = torch.tensor(lv, dtype=torch.uint8)
            x[:, c] = lv[torch.randint(len(lv), (n, h, w), generator=g)]
    return x


def test_levels_are_the_spec_stack_values():
    assert channel_levels("lane") == (0, 120, 255)
    assert channel_levels("stop_t") == (0, 80, 170, 255)
    assert channel_levels("vehicle_t-5") == channel_levels("tl_binary") == (0, 255)
    assert channel_levels("target_heatmap") is None


@pytest.mark.parametrize("spec,width", [("privileged", 96), ("gt_tl_binary", 48),
                                        ("target_heatmap", 95)])
def test_round_trip_is_exact_at_a_quarter_of_the_memory(spec, width):
    names = Pipeline(spec).channel_names
    x = random_stacks(names, 24, 8, width)
    buf = StackBuffer(24, names, 8, width)
    for i in range(0, 24, 4):
        buf.put(i, x[i:i + 4])
    idx = torch.tensor([5, 0, 23, 5, 11])
    assert torch.equal(buf.get(idx), x[idx])
    raw = sum(channel_levels(n) is None for n in names)
    w4 = (width + 3) // 4
    assert buf.nbytes == 24 * 8 * ((len(names) - raw) * w4 + raw * width)
    if raw == 0 and width % 4 == 0:
        assert buf.nbytes * 4 == x.numel()


def test_real_observation_round_trips():
    from bevkit.env.roach_env import RoachEnv
    env = RoachEnv(preset="tiny", towns=("Town03",))
    o, _ = env.reset(seed=3)
    for _ in range(20):
        o, *_ = env.step(np.array([0.5, 0.0], np.float32))
    env.close()
    bev = torch.as_tensor(o["bev"])[None]
    buf = StackBuffer(1, Pipeline("privileged").channel_names, *bev.shape[2:])
    buf.put(0, bev)
    assert torch.equal(buf.get(torch.tensor([0])), bev)
    assert bev.any()


def test_a_value_outside_a_channels_levels_is_refused():
    names = Pipeline("privileged").channel_names
    x = random_stacks(names, 1, 4, 8)
    x[0, names.index("lane"), 1, 2] = 80            # a stop-zone value in the lane channel
    buf = StackBuffer(1, names, 4, 8)
    with pytest.raises(BevkitError, match=r"channel 'lane' holds the value\(s\) \[80\]"):
        buf.put(0, x)
    with pytest.raises(BevkitError, match="uint8"):
        buf.put(0, x.float())
