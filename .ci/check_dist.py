"""What the wheel and the sdist may hold: the four packages (and, in the sdist, the
project's files); never tests' data, runs, caches or the docs' images."""

from __future__ import annotations

import sys
import tarfile
import zipfile

PACKAGES = ("datasets/", "eval/", "mono_slam/", "scale/")
FORBIDDEN = (".png", ".rrd", ".mp4", ".npz", "runs/", ".venv/", "__pycache__/", ".pytest_cache/")


def main(wheel: str, sdist: str) -> None:
    names = zipfile.ZipFile(wheel).namelist()
    code = [n for n in names if ".dist-info/" not in n]
    stray = [n for n in code if not n.startswith(PACKAGES) or not n.endswith(".py")]
    assert not stray, f"{wheel}: files outside the packages: {stray[:5]}"
    assert any(n == "mono_slam/__main__.py" for n in code), "python -m mono_slam needs mono_slam/__main__.py"
    with tarfile.open(sdist) as t:
        members = [m.name.split("/", 1)[1] for m in t.getmembers() if "/" in m.name]
    bad = [m for m in members if m.endswith(FORBIDDEN) or any(f in m for f in FORBIDDEN)]
    assert not bad, f"{sdist}: holds {bad[:5]}"
    print(f"dist ok: wheel {len(code)} modules; sdist {len(members)} entries, no data or images")


if __name__ == "__main__":
    main(*sys.argv[1:3])
