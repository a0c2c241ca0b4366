"""Perception models and the PPO policy, one model per file (timm style): each file holds its
config dataclass, its presets and its ``nn.Module``."""
from bevkit import BevkitError


def check_backbone(name: str) -> str:
    """``name`` if timm knows the model (a backbone of SimpleBEV or the red-light classifier),
    else a clear error that names valid ones."""
    import timm

    if name not in timm.list_models():
        raise BevkitError(f"unknown timm backbone '{name}' (a name of timm.list_models(), "
                          "e.g. resnet18, resnet10t, efficientnet_b0)")
    return name
