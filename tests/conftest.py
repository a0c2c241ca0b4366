"""Shared test settings and helpers."""

import importlib.util
from pathlib import Path

import pytest
import torch

TOOLS = Path(__file__).resolve().parents[1] / "tools"


def load_tool(name: str):
    """A script of tools/ imported as a module (tools/ is not a package)."""
    spec = importlib.util.spec_from_file_location(name, TOOLS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(autouse=True)
def _one_torch_thread():
    # small models on a busy 2-core machine (pytest -n 2) run much faster without thread
    # contention; a test that needs more threads sets them itself
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def two_town_tiny_dataset(tmp_path_factory):
    """2 episodes x 4 s at the tiny preset, Town01 (val) and Town03 (train): 40 frames per
    split; shared by the DDP and training-fault tests, which must not modify it."""
    from bevkit.cli import main
    root = tmp_path_factory.mktemp("two-town") / "tiny"
    assert main(["collect", "--out", str(root), "--episodes", "2", "--seconds", "4",
                 "--preset", "tiny", "--towns", "Town01,Town03", "--val-share", "0.5",
                 "--seed", "1", "--workers", "1", "--quiet"]) == 0
    return root
