"""Reading EuRoC ``sensor.yaml`` / ``body.yaml`` files.

Quirks handled: an OpenCV ``%YAML:1.0`` first line (PyYAML rejects it), CRLF line
endings, OpenCV ``!!opencv-matrix`` tags, and matrices given as
``{rows, cols, data}``. Every problem is a one-line error naming the file, the line
where the parser saw it, and the key.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import yaml

from mono_slam.datasets.errors import ConfigError, MissingPathError, ParseError


class _Loader(yaml.SafeLoader):
    """SafeLoader that reads unknown tags (``!!opencv-matrix``) as plain nodes."""


def _construct_unknown(loader: yaml.SafeLoader, tag_suffix: str, node: yaml.Node) -> Any:
    if isinstance(node, yaml.MappingNode):
        return loader.construct_mapping(node, deep=True)
    if isinstance(node, yaml.SequenceNode):
        return loader.construct_sequence(node, deep=True)
    return loader.construct_scalar(node)  # type: ignore[arg-type]


_Loader.add_multi_constructor("tag:yaml.org,2002:", _construct_unknown)
_Loader.add_multi_constructor("!", _construct_unknown)


class _NoAliasLoader(_Loader):
    """The same, refusing anchors and aliases (``&a`` / ``*a``): a configuration has no need
    of them, and a few hundred bytes of nested aliases expand to gigabytes."""

    def compose_node(self, parent: yaml.Node | None, index: Any) -> yaml.Node | None:  # type: ignore[override]
        if self.check_event(yaml.AliasEvent):
            mark = self.peek_event().start_mark
            raise yaml.composer.ComposerError(None, None, "YAML aliases (*name) are not allowed here", mark)
        return super().compose_node(parent, index)  # type: ignore[no-any-return]


def read_yaml(path: str | Path, aliases: bool = True) -> dict[str, Any]:
    """Parse a YAML mapping, tolerating the OpenCV header. Line numbers are kept.
    ``aliases=False`` refuses YAML anchors and aliases (a configuration file)."""
    path = Path(path)
    if not path.is_file():
        raise MissingPathError(path, "file not found" if not path.exists() else "is not a regular file")
    try:
        text = path.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError:
        raise ParseError(path, "not UTF-8 text") from None
    text = text.replace("\r\n", "\n").replace("\r", "\n")
    if text.startswith("%YAML:"):
        # OpenCV writes "%YAML:1.0", which is not a valid YAML directive; keep the line count.
        text = "#" + text
    try:
        doc = yaml.load(text, Loader=_Loader if aliases else _NoAliasLoader)  # both are safe loaders
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise ParseError(path, f"invalid YAML: {problem}", row=mark.line + 1 if mark else None) from None
    if doc is None:
        raise ParseError(path, "empty YAML file")
    if not isinstance(doc, dict):
        raise ParseError(path, "expected a YAML mapping at the top level")
    return doc


def require(doc: dict[str, Any], key: str, path: Path) -> Any:
    if key not in doc:
        raise ConfigError(path, f"missing key '{key}'")
    return doc[key]


def get_float(doc: dict[str, Any], key: str, path: Path, positive: bool = False) -> float:
    value = require(doc, key, path)
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ConfigError(path, f"'{key}' must be a number, got {value!r}") from None
    if not np.isfinite(x) or (positive and x <= 0):
        raise ConfigError(path, f"'{key}' must be a {'positive' if positive else 'finite'} number, got {value!r}")
    return x


def get_vector(doc: dict[str, Any], key: str, path: Path, sizes: tuple[int, ...]) -> np.ndarray:
    value = require(doc, key, path)
    try:
        v = np.asarray(value, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise ConfigError(path, f"'{key}' must be a list of numbers, got {value!r}") from None
    if v.size not in sizes:
        want = " or ".join(str(s) for s in sizes)
        raise ConfigError(path, f"'{key}' must have {want} numbers, has {v.size}")
    if not np.all(np.isfinite(v)):
        raise ConfigError(path, f"'{key}' holds a NaN or inf")
    return v


def get_matrix(doc: dict[str, Any], key: str, path: Path, shape: tuple[int, int]) -> np.ndarray:
    """A matrix stored as ``{rows, cols, data}`` (EuRoC / OpenCV) or as a nested list."""
    value = require(doc, key, path)
    if isinstance(value, dict):
        if "data" not in value:
            raise ConfigError(path, f"'{key}' has no 'data'")
        rows, cols = value.get("rows", shape[0]), value.get("cols", shape[1])
        data = value["data"]
    else:
        rows, cols, data = shape[0], shape[1], value
    try:
        m = np.asarray(data, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise ConfigError(path, f"'{key}' must hold numbers") from None
    if (int(rows), int(cols)) != shape or m.size != shape[0] * shape[1]:
        raise ConfigError(path, f"'{key}' must be {shape[0]}x{shape[1]}, has {m.size} values ({rows}x{cols})")
    if not np.all(np.isfinite(m)):
        raise ConfigError(path, f"'{key}' holds a NaN or inf")
    return m.reshape(shape)


def get_transform(doc: dict[str, Any], key: str, path: Path) -> np.ndarray:
    """A 4x4 rigid transform; its rotation must be orthonormal (to 1e-4) with det +1."""
    T = get_matrix(doc, key, path, (4, 4))
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
        raise ConfigError(path, f"'{key}' last row must be [0, 0, 0, 1]")
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0:
        raise ConfigError(path, f"'{key}' rotation is not orthonormal with det +1")
    # re-orthonormalise the rounding of the printed values (SVD projection onto SO(3))
    u, _, vt = np.linalg.svd(R)
    T = T.copy()
    T[:3, :3] = u @ vt
    return T


class _Dumper(yaml.SafeDumper):
    """Block mappings, flow lists: what PyYAML and OpenCV's FileStorage both read (OpenCV
    refuses block sequences of sequences, ``- - [...]``)."""


def _flow_list(dumper: yaml.SafeDumper, data: list[Any]) -> yaml.Node:
    return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=True)


_Dumper.add_representer(list, _flow_list)
_Dumper.add_representer(tuple, _flow_list)


def dump_yaml_text(doc: dict[str, Any]) -> str:
    return yaml.dump(doc, Dumper=_Dumper, sort_keys=False, default_flow_style=False)
