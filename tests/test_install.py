"""Package data: a wheel built from this checkout, installed into a fresh venv outside it, builds an env from
the scene, task and shape files it ships (nothing read from the source tree)."""

import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.slow

SCRIPT = """
import sys
import sidiff
from sidiff.config import ENVS_DIR
from sidiff.env import PegInHoleEnv
from sidiff.shapes import available_shapes
assert sys.argv[1] in sidiff.__file__, sidiff.__file__
assert sys.argv[1] in str(ENVS_DIR), ENVS_DIR
assert len(available_shapes()) >= 6, available_shapes()
env = PegInHoleEnv("usb_a", num_envs=1)
td = env.rollout(2)
print("ok", td["observation"].shape, ENVS_DIR)
"""


def test_wheel_installs_and_builds_an_env_outside_the_checkout(tmp_path):
    import shutil

    src = tmp_path / "src"  # a copy: setuptools writes build/ beside the sources it builds
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    shutil.copytree(ROOT / "sidiff", src / "sidiff", ignore=shutil.ignore_patterns("__pycache__"))
    dist = tmp_path / "dist"
    cmd = [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(dist), str(src)]
    try:
        import setuptools

        if int(setuptools.__version__.split(".")[0]) >= 68:
            cmd.insert(4, "--no-build-isolation")   # no download of the build backend
    except ImportError:
        pass
    subprocess.run(cmd, check=True, cwd=tmp_path, timeout=300)
    wheel = next(dist.glob("sidiff-*.whl"))
    fresh = tmp_path / "fresh"
    venv.create(fresh, with_pip=False)
    py = fresh / "bin" / "python"
    site = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                               capture_output=True, text=True, check=True).stdout.strip())
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-compile", "-q", "--target", str(site),
                    str(wheel)], check=True, timeout=300)
    # the dependencies come from this interpreter's site-packages, appended after the fresh venv's own
    (site / "deps.pth").write_text(sysconfig.get_path("purelib") + "\n")
    out = subprocess.run([str(py), "-c", SCRIPT, str(fresh)], cwd=tmp_path, capture_output=True, text=True,
                         timeout=600, env={"PATH": "/usr/bin:/bin", "HOME": str(Path.home())})
    assert out.returncode == 0, out.stderr[-3000:]
    assert "ok torch.Size([1, 2, 36])" in out.stdout
