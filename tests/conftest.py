import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHARED_DATA = os.path.join(ROOT, "..", "shared", "data")


@pytest.fixture
def ti32():
    """Taichi on the CPU in float32 (re-initialises if another precision was active)."""
    from taichi_flow.engine import runtime
    return runtime.init(arch="cpu", fp=32)


@pytest.fixture
def ti64():
    """Taichi on the CPU in float64, for gradient checks."""
    from taichi_flow.engine import runtime
    return runtime.init(arch="cpu", fp=64)


def shared_data(*parts):
    """Path under ../shared/data, or skip the test with a reason when it is absent."""
    p = os.path.join(SHARED_DATA, *parts)
    if not os.path.exists(p):
        pytest.skip(f"shared data not found at {p} (tests on real data need ../shared/data)")
    return p


@pytest.fixture(scope="session")
def small_recording(tmp_path_factory):
    """A 6-frame 160x120 synthetic recording with ground truth, rendered once per session."""
    from capture import synthetic
    path = str(tmp_path_factory.mktemp("rec") / "rec")
    synthetic.render(path, frames=6, width=160, height=120, fps=15.0, seed=3)
    return path
