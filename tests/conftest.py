"""Test tiers: the default run is the fast tier (a few minutes on 2 cores); ``--slow`` adds the tests marked
``slow`` (MuJoCo Warp on Warp's CPU device, recipe runs, collection, the wheel install); tests marked ``gpu``
run only where torch sees a CUDA device. CI runs ``pytest --slow``: everything that can run on its machine."""

import os

import pytest
import torch

os.environ.setdefault("WARP_CACHE_PATH", os.path.expanduser("~/.cache/warp"))
torch.set_num_threads(1)


def pytest_addoption(parser):
    parser.addoption("--slow", action="store_true", default=False, help="also run the tests marked slow")


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: minutes on a 2-core CPU; run with --slow")
    config.addinivalue_line("markers", "gpu: needs a CUDA device; skipped where torch sees none")


def pytest_collection_modifyitems(config, items):
    skip_slow = pytest.mark.skip(reason="slow tier: run with --slow")
    skip_gpu = pytest.mark.skip(reason="needs a CUDA device")
    has_gpu = torch.cuda.is_available()
    for item in items:
        if "slow" in item.keywords and not config.getoption("--slow"):
            item.add_marker(skip_slow)
        if "gpu" in item.keywords and not has_gpu:
            item.add_marker(skip_gpu)


@pytest.fixture(scope="session", autouse=True)
def _quiet_warp():
    try:  # the tests that need no simulator (the policy's, the Triton chain's) run where Warp is absent
        import warp as wp

        wp.config.quiet = True
    except ImportError:
        pass
    yield


@pytest.fixture
def sim_scenes(monkeypatch):
    """The scene config of every ``PegInHoleSim`` built while the test runs, in order (a list to inspect)."""
    import sidiff.sim.core as core

    seen = []
    real = core.PegInHoleSim.__init__

    def spy(self, *a, **kw):
        real(self, *a, **kw)
        seen.append(self.cfg)

    monkeypatch.setattr(core.PegInHoleSim, "__init__", spy)
    return seen
