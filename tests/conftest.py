import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHARED_DATA = os.path.join(ROOT, "..", "shared", "data")

# The CPU worker pinning's 0.25 s calibration runs at every Taichi (re-)initialisation; the tests
# re-initialise often (float32 <-> float64) and time nothing, so they run unpinned (subprocesses
# inherit this). tests/test_runtime.py turns pinning on explicitly to test it.
os.environ.setdefault("TAICHI_FLOW_PIN", "0")


def _precision(item) -> int:
    names = getattr(item, "fixturenames", ())
    return 2 if "ti64" in names else 1 if "ti32" in names else 0


def pytest_collection_modifyitems(session, config, items):
    """Within each test file, the float32 tests first and the float64 tests after (stable order
    otherwise), so that a file re-initialises Taichi at most once instead of back and forth."""
    order = {}
    for it in items:
        order.setdefault(it.module.__name__ if it.module else "", len(order))
    items.sort(key=lambda it: (order[it.module.__name__ if it.module else ""], _precision(it)))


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
