"""The typed, nested configuration of ``mono-slam run`` (and ``batch``), with a YAML override.

One tree of dataclasses, each with its defaults, each defined by the layer it configures::

    frontend:    which pose source, which frames, the tracker (mono_slam.frontend.sources.FrontendConfig)
    scale:       the scale module (scale.config.ScaleConfig: noises, initial state, SVSF
                 family parameters, safeguards, backend)
    filters:     which estimators run (scale.filters.FILTERS)
    smoother:    the GTSAM offline smoother (scale.smoother.smooth_scale)
    evaluation:  association and scale-error settings (eval.scale_results.EvaluationConfig)

The application's scale settings differ from the scale module's own defaults (which are
the paper's filter) in two ways, used alike by ``run``, ``scale`` and ``batch``: lambda_0
is fitted to the first motion (a pose source's unit is arbitrary), and vision poses
with an implausible innovation are gated (:func:`application_scale`).

``mono-slam config dump`` prints the defaults as YAML; ``--config FILE`` reads such a file
(any subset of it) over the defaults. The reader is strict: an unknown key, or a value of
the wrong type, is one error line naming the file and the dotted key, never a silently
ignored setting. The config used is saved beside every result (``config.yaml``).
"""

from __future__ import annotations

import dataclasses
import math
import re
import reprlib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from mono_slam.datasets.errors import ConfigError, InputError
from mono_slam.datasets.ranges import out_of_range
from mono_slam.datasets.sequence import SequenceOptions
from mono_slam.datasets.yamlio import dump_yaml_text, read_yaml
from mono_slam.eval.scale_results import EvaluationConfig
from mono_slam.frontend.sources import FrontendConfig
from mono_slam.scale.config import ScaleConfig
from mono_slam.scale.filters import FILTERS


@dataclass
class SmootherConfig:
    enabled: bool = True
    keyframe_every: int = 10  # poses between keyframes (2 Hz at EuRoC's 20 Hz)
    sigma_position_m: float = 0.02
    sigma_rotation: float = 0.01


@dataclass
class Config:
    sequence: SequenceOptions = field(default_factory=SequenceOptions)  # --calib, --gt
    frontend: FrontendConfig = field(default_factory=FrontendConfig)
    scale: ScaleConfig = field(default_factory=lambda: application_scale())
    filters: list[str] = field(default_factory=lambda: list(FILTERS))
    smoother: SmootherConfig = field(default_factory=SmootherConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    # each trajectory also in these formats (TUM always): euroc (CSV), kitti (3x4 poses and their times)
    formats: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        from mono_slam.datasets.trajio import EXTRA_FORMATS

        if unknown_formats := [f for f in self.formats if f not in EXTRA_FORMATS]:
            raise InputError(f"formats: unknown {unknown_formats}; choose from {list(EXTRA_FORMATS)} (TUM is always "
                             "written)")  # fmt: skip
        unknown = [f for f in self.filters if f not in FILTERS]
        if unknown or not self.filters:
            raise InputError(f"filters: unknown {unknown or '(none given)'}; choose from {list(FILTERS)}")


def application_scale() -> ScaleConfig:
    """The scale settings of the application (run, scale, batch)."""
    cfg = ScaleConfig()
    cfg.initial.scale_from_motion = True  # an arbitrary pose source: fit lambda_0 to the first motion
    # gate vision poses with NIS > 200 (6 dof; the largest on our front end's MH_01 run was 53):
    # a tracking glitch of the front end (MH_03's landing) otherwise doubles the scale
    cfg.safeguards.vision_gate_nis = 200.0
    # The acceleration state must follow the manoeuvres and the rotor vibration the IMU
    # measures, and the velocity must take some of the unmodelled accelerometer bias (the 16
    # states have none), or the scale takes what they cannot: with the paper-like 4 and 1e-4
    # the EKF's scale RMSE was 1.0 % on MH_01 and 1.65 % on the built-in sequence, with these
    # 0.37 and 0.91 % (docs/scale.md, "The process noise"). A looser velocity noise (1e-2) took
    # more of a slow flight's bias but hid a bias step from the NIS, the scale 6 sigma off and
    # trusted; with 1e-3 a step of 0.5 m/s^2 is flagged, and the cross-check flags the rest.
    cfg.process.acceleration = 40.0
    cfg.process.velocity = 1e-3
    # Not the SVSF's: it corrects the unmeasured states through P's correlations and applies
    # its whole bound outside its layer, and with a looser Q its lambda converged slower from
    # MH_05's take-off (4.2 % against 2.8 %); it keeps the paper-like Q (``svsf_process``)
    return cfg


# ----------------------------------------------------------------------------- dict <-> dataclass
def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain dict of a config tree (tuples as lists), ready for YAML or JSON."""

    def plain(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, list | tuple):
            return [plain(x) for x in v]
        return v

    out = plain(cfg)
    assert isinstance(out, dict)
    return out


def from_dict(cls: type, data: dict[str, Any], source: Path | str = "<config>", prefix: str = "") -> Any:
    """A ``cls`` with the defaults, overridden by ``data`` (nested dicts for nested configs)."""
    obj = _apply(cls(), data, Path(source), prefix)
    _validate(obj, source)
    return obj


def _validate(obj: Any, source: Path | str) -> None:
    """Run every nested dataclass's own checks (``__post_init__``) on the merged values."""
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            _validate(v, source)
    if hasattr(obj, "__post_init__"):
        try:
            obj.__post_init__()
        except InputError as e:
            raise ConfigError(source, str(e)) from None


def _apply(obj: Any, data: Any, source: Path, prefix: str) -> Any:
    """``obj`` with the values of ``data``: mutated in place, or replaced if it is frozen."""
    if not isinstance(data, dict):
        raise ConfigError(source, f"'{prefix.rstrip('.') or '<top>'}' must be a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(type(obj))
    fields = {f.name: f for f in dataclasses.fields(obj)}
    names = set(fields)
    changes = {}
    for key, value in data.items():
        dotted = f"{prefix}{key}"
        if key not in names:
            raise ConfigError(source, f"unknown key '{dotted}' (known here: {', '.join(sorted(names))})")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current) and not isinstance(current, type):
            changes[key] = _apply(current, value, source, dotted + ".")
        else:
            changes[key] = _coerce(value, hints[key], source, dotted)
            why = out_of_range(changes[key], fields[key])
            if why:
                raise ConfigError(source, f"'{dotted}': {why}")
    if type(obj).__dataclass_params__.frozen:  # type: ignore[attr-defined]
        return dataclasses.replace(obj, **changes)
    for key, value in changes.items():
        setattr(obj, key, value)
    return obj


def _coerce(value: Any, tp: Any, source: Path, key: str) -> Any:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    bad = ConfigError(source, f"'{key}': expected {_name(tp)}, got {_preview(value)}")
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, source, key)
            except ConfigError:
                continue
        raise bad
    if origin is Literal:
        if value in args:
            return value
        raise ConfigError(source, f"'{key}': expected one of {list(args)}, got {_preview(value)}")
    if origin in (list, tuple):
        if not isinstance(value, list | tuple):
            raise bad
        fixed = origin is tuple and args and args[-1] is not Ellipsis
        if fixed and len(value) != len(args):  # tuple[int, int]: exactly two
            raise ConfigError(source, f"'{key}': expected {len(args)} values, got {len(value)}: {_preview(value)}")
        item_types = args if fixed else [args[0] if args else Any] * len(value)
        items = [_coerce(v, t, source, f"{key}[{i}]") for i, (v, t) in enumerate(zip(value, item_types, strict=False))]
        return items if origin is list else tuple(items)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise bad
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise bad
    if tp is float:
        if isinstance(value, str) and _YAML12_FLOAT.fullmatch(value.strip()):
            value = float(value)  # YAML 1.2 reads 1e-4 as a number; PyYAML (YAML 1.1) as a string
        if isinstance(value, int | float) and not isinstance(value, bool):
            if not math.isfinite(value):
                raise ConfigError(source, f"'{key}': must be finite, got {_preview(value)}")
            return float(value)
        raise bad
    if tp is str:
        if isinstance(value, str):
            return value
        raise bad
    return value


_YAML12_FLOAT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?")


def _preview(value: Any, limit: int = 80) -> str:
    """A short repr of ``value`` for an error line (never the whole of a large value)."""
    r = reprlib.Repr()  # (its keyword arguments are Python 3.12's)
    r.maxlevel, r.maxlist, r.maxtuple, r.maxdict, r.maxstring, r.maxother = 2, 6, 6, 6, 40, 40
    text = r.repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


# ----------------------------------------------------------------------------- files
def load_config(path: str | Path | None) -> Config:
    """The defaults, overridden by the YAML file ``path`` (None: the defaults)."""
    if path is None:
        return Config()
    data = read_yaml(Path(path), aliases=False)
    return from_dict(Config, data or {}, path)  # type: ignore[no-any-return]


def with_overrides(cfg: Config, overrides: dict[str, Any], source: str = "the command line") -> Config:
    """``cfg`` with dotted keys set (``{"frontend.start_s": 2.0}``); None values are left
    out. Checked like a YAML file: an unknown key or a bad value is a ConfigError."""
    tree: dict[str, Any] = {}
    for dotted, value in overrides.items():
        if value is None:
            continue
        *parents, leaf = dotted.split(".")
        node = tree
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    cfg = _apply(cfg, tree, Path(source), "")
    _validate(cfg, source)
    return cfg


def dump_yaml(cfg: Any) -> str:
    return dump_yaml_text(to_dict(cfg))
