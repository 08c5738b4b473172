"""Every Python block of the README and the docs runs (small sizes), so the docs cannot rot."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
BLOCKS = [(p, i, code) for p in PAGES for i, code in enumerate(re.findall(r"```python\n(.*?)```", p.read_text(), re.S))]


@pytest.mark.parametrize(("page", "index", "code"), BLOCKS, ids=[f"{p.name}#{i}" for p, i, _ in BLOCKS])
def test_doc_block_runs(page, index, code, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    exec(compile(code, f"{page.name}[{index}]", "exec"), {"__name__": "__doc_block__"})


def test_there_are_doc_blocks():
    assert len(BLOCKS) >= 4


def test_site_builds_without_warnings(tmp_path):
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "WARNING" not in out.stderr
    assert (tmp_path / "site" / "env" / "index.html").is_file()


TESTED = [(p, code) for p in PAGES
          for code in re.findall(r"<!-- tested -->\n```bash\n(.*?)```", p.read_text(), re.S)]


@pytest.mark.slow
@pytest.mark.parametrize(("page", "code"), TESTED, ids=[p.name for p, _ in TESTED])
def test_tested_shell_blocks_run(page, code, tmp_path):
    import shlex
    import subprocess
    import sys

    for line in filter(None, (ln.strip() for ln in code.splitlines())):
        argv = shlex.split(line)
        launcher = argv[1:3] == ["-m", "torch.distributed.run"]  # torchrun, spelt so it uses this interpreter
        script = next((a for a in argv if a.startswith("recipes/")), "")
        assert argv[0] == "python" and (argv[1] == script or launcher), line
        argv = [sys.executable, *(str(ROOT / a) if a == script else a for a in argv[1:])]
        out = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, timeout=600)
        assert out.returncode == 0, f"{page.name}: {line}\n{out.stderr[-2000:]}"


def test_each_tutorial_has_a_tested_block():
    pages = {p.name for p, _ in TESTED}
    assert {"teachers.md", "policy.md", "evaluation.md", "playback.md"} <= pages
