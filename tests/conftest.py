import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHARED_DATA = os.path.join(ROOT, "..", "shared", "data")

# The CPU worker pinning's 0.25 s calibration runs at every Taichi (re-)initialisation; the tests
# re-initialise often (float32 <-> float64) and time nothing, so they run unpinned (subprocesses
# inherit this). tests/test_runtime.py turns pinning on explicitly to test it.
os.environ.setdefault("TAICHI_FLOW_PIN", "0")


def pytest_addoption(parser):
    parser.addoption(
        "--arch",
        choices=("cpu", "cuda"),
        default=os.environ.get("TAICHI_FLOW_TEST_ARCH") or "cpu",
        help="Taichi arch of the ti32/ti64 fixtures (default: env TAICHI_FLOW_TEST_ARCH, else cpu); "
        "tests marked cpu_only skip under cuda",
    )


def pytest_configure(config):
    config.addinivalue_line("markers", "cpu_only(reason): runs only with --arch cpu (says why it skips otherwise)")


_ARCH = ["cpu"]  # set from --arch when the session collects


@pytest.fixture(scope="session")
def arch_under_test():
    """The arch the tests run Taichi on (``--arch``: "cpu" or "cuda")."""
    return _ARCH[0]


def _precision(item) -> int:
    names = getattr(item, "fixturenames", ())
    return 2 if "ti64" in names else 1 if "ti32" in names else 0


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(session, config, items):
    """Taichi recompiles every kernel after a re-initialisation (float32 <-> float64), so the
    float64 tests (the gradient checks) run after all the others, in one block: one switch for
    the whole session. Under pytest-xdist (``make test`` runs ``-n 2 --dist loadgroup``) the
    float64 tests are one group on one worker and each other file a group of its own, so that a
    worker keeps one precision and a file's module fixtures are built once."""
    _ARCH[0] = config.getoption("--arch")
    if _ARCH[0] != "cpu":
        for it in items:
            m = it.get_closest_marker("cpu_only")
            if m is not None:
                why = m.args[0] if m.args else m.kwargs.get("reason", "a CPU-only test")
                it.add_marker(pytest.mark.skip(reason=f"CPU only ({why}); tests run with --arch {_ARCH[0]}"))
    items.sort(key=lambda it: _precision(it) == 2)
    if config.pluginmanager.hasplugin("xdist"):
        for it in items:
            group = "float64" if _precision(it) == 2 else it.nodeid.split("::")[0]
            it.add_marker(pytest.mark.xdist_group(group))


@pytest.fixture
def ti32():
    """Taichi on the test arch (--arch, default the CPU) in float32 (re-initialises if another
    precision was active)."""
    from taichi_flow.engine import runtime

    return runtime.init(arch=_ARCH[0], fp=32)


@pytest.fixture
def ti64():
    """Taichi on the test arch (--arch, default the CPU) in float64, for gradient checks."""
    from taichi_flow.engine import runtime

    return runtime.init(arch=_ARCH[0], fp=64)


def shared_data(*parts):
    """Path under ../shared/data, or skip the test with a reason when it is absent."""
    p = os.path.join(SHARED_DATA, *parts)
    if not os.path.exists(p):
        pytest.skip(f"shared data not found at {p} (tests on real data need ../shared/data)")
    return p


@pytest.fixture(scope="session")
def small_recording(tmp_path_factory):
    """A 6-frame 160x120 synthetic recording with ground truth, rendered once per session."""
    pytest.importorskip("open3d", reason="the synthetic renderer needs Open3D (not on the GPU device image)")
    from capture import synthetic

    path = str(tmp_path_factory.mktemp("rec") / "rec")
    synthetic.render(path, frames=6, width=160, height=120, fps=15.0, seed=3)
    return path
