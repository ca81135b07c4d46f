"""One top-level package (issue 22, item 7): the folders datasets/, scale/ and eval/ install
as ``mono_slam.datasets``, ``mono_slam.scale`` and ``mono_slam.eval``. Nothing of ours may
import them by their folder names (which would work in the checkout only, and would load a
second copy of every class beside the installed one), and the package list in
pyproject.toml must hold every package folder (setuptools does not find them through the
mapping: a missing one would be a wheel without it)."""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {"mono_slam": "mono_slam", "datasets": "mono_slam.datasets", "scale": "mono_slam.scale",
           "eval": "mono_slam.eval"}  # fmt: skip


def _sources() -> list[Path]:
    return [p for d in (*FOLDERS, "tests", "benchmarks") for p in (ROOT / d).rglob("*.py")]


def test_no_module_imports_a_folder_by_its_top_level_name() -> None:
    bare = []
    for path in _sources():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            bare += [f"{path.relative_to(ROOT)}:{node.lineno}: {n}" for n in names
                     if n.split(".")[0] in {"datasets", "scale", "eval"}]  # fmt: skip
    assert not bare, "import these through mono_slam.: " + "; ".join(bare[:5])


def test_the_package_list_holds_every_package_folder() -> None:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    dirs = config["package-dir"]
    assert {dirs[name] for name in FOLDERS.values()} == set(FOLDERS)
    found = set()
    for folder, name in FOLDERS.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder).parts
            found.add(".".join((name, *rel)))
    listed = set(config["packages"])
    assert found == listed, f"pyproject.toml's packages differ from the folders: {sorted(found ^ listed)}"


# what each layer may import of ours (docs/architecture.md): imports run down only
LAYERS = {
    "datasets": {"mono_slam.datasets"},
    "scale": {"mono_slam.datasets", "mono_slam.scale"},
    "mono_slam/frontend": {"mono_slam.datasets", "mono_slam.frontend"},
    "eval": {"mono_slam.datasets", "mono_slam.scale", "mono_slam.eval"},
}


def test_imports_run_down_the_layers_only() -> None:
    """The picture of docs/architecture.md, checked on every import (those inside functions
    too): no layer imports one above it, and the front end and the scale module stand apart."""
    up = []
    for folder, allowed in LAYERS.items():
        for path in (ROOT / folder).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names = [node.module]
                else:
                    continue
                ours = [n for n in names if n.split(".")[0] == "mono_slam"]
                up += [f"{path.relative_to(ROOT)}:{node.lineno}: {n}" for n in ours
                       if not any(n == a or n.startswith(a + ".") for a in allowed)]  # fmt: skip
    assert not up, "imports that run up (or across): " + "; ".join(up[:8])
