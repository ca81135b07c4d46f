"""The Python API: the README's example runs as written (on a generated sequence), and the
public names are what ``mono_slam.__all__`` says."""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def _example() -> str:
    text = README.read_text()
    m = re.search(r"<!-- api-example -->\n```python\n(.*?)```", text, re.S)
    assert m, "README.md has no <!-- api-example --> python block"
    return m.group(1)


def test_every_public_name_resolves_and_the_front_end_does_not_load_the_application() -> None:
    import subprocess
    import sys

    import mono_slam

    for name in mono_slam.__all__:
        assert getattr(mono_slam, name) is not None
    with pytest.raises(AttributeError):
        mono_slam.no_such_name  # noqa: B018
    code = "import sys, mono_slam.frontend.slam; print(any(m.startswith('mono_slam.app') for m in sys.modules))"
    shown = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert shown.strip() == "False"


@pytest.mark.slow
def test_the_readme_example_runs_as_written(flight8: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Only the sequence's path changes (the README's is a download); the run folder is
    relative, so it lands in a temporary working directory."""
    code = _example()
    assert code.count('"MH_01_easy"') == 1
    monkeypatch.chdir(tmp_path)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(code.replace('"MH_01_easy"', repr(str(flight8))), str(README), "exec"), {})
    line = out.getvalue().strip()
    m = re.fullmatch(r"(\S+): ATE (\d+\.\d+) m \(SE\(3\)\), up to scale (\d+\.\d+) m( - not to be trusted: .*)?", line)
    assert m, line
    assert float(m.group(3)) < 0.05  # the front end on the 8 s flight: a few millimetres after Sim(3)
    assert (tmp_path / "runs" / "mh01" / "trajectory.tum").is_file()
