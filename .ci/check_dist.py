"""What the wheel and the sdist may hold: one top-level package, ``mono_slam`` (the folders
datasets/, scale/ and eval/ install under it), and in the sdist the project's files; never
tests' data, runs, caches or the docs' images."""

from __future__ import annotations

import sys
import tarfile
import zipfile

TOP_LEVEL = {"mono_slam"}  # a wheel that installs `datasets` or `eval` would shadow somebody's
FORBIDDEN = (".png", ".rrd", ".mp4", ".npz", "runs/", ".venv/", "__pycache__/", ".pytest_cache/")


def main(wheel: str, sdist: str) -> None:
    names = zipfile.ZipFile(wheel).namelist()
    code = [n for n in names if ".dist-info/" not in n]
    top = {n.split("/", 1)[0] for n in code}
    assert top == TOP_LEVEL, f"{wheel}: top-level names {sorted(top)}, expected only {sorted(TOP_LEVEL)}"
    stray = [n for n in code if not n.endswith(".py")]
    assert not stray, f"{wheel}: files that are not modules: {stray[:5]}"
    for sub in ("datasets", "scale", "eval"):
        assert f"mono_slam/{sub}/__init__.py" in code, f"{wheel}: mono_slam.{sub} is missing"
    assert any(n == "mono_slam/__main__.py" for n in code), "python -m mono_slam needs mono_slam/__main__.py"
    with tarfile.open(sdist) as t:
        members = [m.name.split("/", 1)[1] for m in t.getmembers() if "/" in m.name]
    bad = [m for m in members if m.endswith(FORBIDDEN) or any(f in m for f in FORBIDDEN)]
    assert not bad, f"{sdist}: holds {bad[:5]}"
    print(f"dist ok: wheel {len(code)} modules; sdist {len(members)} entries, no data or images")


if __name__ == "__main__":
    main(*sys.argv[1:3])
