import os

import pytest
import torch

os.environ.setdefault("WARP_CACHE_PATH", os.path.expanduser("~/.cache/warp"))
torch.set_num_threads(1)


@pytest.fixture(scope="session", autouse=True)
def _quiet_warp():
    import warp as wp

    wp.config.quiet = True
    yield
