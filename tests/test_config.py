"""The typed nested config: defaults, YAML override, strict errors, CLI."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from mono_slam.app.cli import app
from mono_slam.app.config import Config, dump_yaml, from_dict, load_config, to_dict
from mono_slam.datasets.errors import ConfigError, DatasetError


def test_dump_then_load_gives_the_defaults(tmp_path: Path) -> None:
    f = tmp_path / "c.yaml"
    f.write_text(dump_yaml(Config()))
    assert to_dict(load_config(f)) == to_dict(Config())


def test_a_partial_file_overrides_only_what_it_names(tmp_path: Path) -> None:
    f = tmp_path / "c.yaml"
    f.write_text("%YAML:1.0\n---\nfrontend:\n  tracker:\n    target_features: 60\nscale:\n  svsf:\n    gamma: 0.3\n"
                 "filters: [ekf, asvsf]\nsmoother: {enabled: false}\n")  # fmt: skip
    cfg = load_config(f)
    assert cfg.frontend.tracker.target_features == 60 and cfg.scale.svsf.gamma == 0.3
    assert cfg.filters == ["ekf", "asvsf"] and cfg.smoother.enabled is False
    assert cfg.frontend.tracker.patch == Config().frontend.tracker.patch  # untouched
    assert cfg.scale.initial.scale_from_motion is True  # the pipeline's default


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("frontend:\n  trackr: {}\n", "unknown key 'frontend.trackr'"),
        ("frontend:\n  tracker:\n    target_features: many\n", "'frontend.tracker.target_features': expected int"),
        ("frontend:\n  tracker:\n    sigma_pixel: .nan\n", "must be finite"),
        ("smoother:\n  enabled: 1\n", "'smoother.enabled': expected bool"),
        ("frontend:\n  source: orb\n", "expected one of ['mono', 'colmap', 'file']"),
        ("filters: [ekf, kalman]\n", "unknown ['kalman']"),
        ("scale: 3\n", "'scale' must be a mapping"),
        ("scale:\n  backend: fortran\n", "'scale.backend'"),
        # every value has a range (issue 14): positive and finite unless the field says otherwise
        ("scale:\n  process:\n    velocity: -1.0e-4\n", "'scale.process.velocity': must be in (0, inf]"),
        ("smoother:\n  keyframe_every: 0\n", "'smoother.keyframe_every': must be in (0, inf]"),
        ("filters: []\n", "filters: unknown (none given)"),
        ("frontend:\n  tracker:\n    min_ncc: 1.5\n", "'frontend.tracker.min_ncc': must be in (0, 1]"),
        ("frontend:\n  start_s: 5\n  end_s: 2\n", "'frontend.end_s' (2 s) must come after"),
        ("scale:\n  svsf:\n    pi: 2\n", "'scale.svsf.pi': must be in [0, 1]"),
        ("frontend:\n  tracker:\n    grid: [8, 0]\n", "'frontend.tracker.grid': must be in (0, inf]"),
        ("frontend:\n  tracker:\n    patch: 10\n", "an odd number of pixels"),
        ("scale:\n  safeguards:\n    scale_max: 0.5\n", "scale_min < 1 < scale_max"),
        ("frontend:\n  backend:\n    fixed: 30\n", "'frontend.backend': fixed must be at least 2 and below window"),
        ("frontend:\n  backend:\n    kind: bogus\n", "'frontend.backend.kind': expected one of ['none', 'window']"),
        ("scale:\n  svsf:\n    combined: sideways\n", "'scale.svsf.combined': expected one of"),
        # issue 21: a list's length is the schema's, a patch has a size a template can have
        ("frontend:\n  tracker:\n    grid: [8, 6, 4]\n", "'frontend.tracker.grid': expected 2 values, got 3"),
        ("frontend:\n  tracker:\n    patch: 1000001\n", "an odd number of pixels from 3 to 63"),
        # a gap of frames is a spacing beyond gap_factor times the median: at most 1 would be every frame
        ("frontend:\n  gap_factor: 1.0\n", "'frontend.gap_factor': must be in (1, inf]"),
        # a wider prediction is wider: a factor of 1 would track the frame again as it was
        ("frontend:\n  tracker:\n    widen: 1.0\n", "'frontend.tracker.widen': must be in (1, inf]"),
        ("frontend:\n  tracker:\n    widen_below: 1.5\n", "'frontend.tracker.widen_below': must be in [0, 1]"),
    ],
)
def test_bad_values_name_the_file_and_the_key(tmp_path: Path, text: str, words: str) -> None:
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_config(f)
    assert str(e.value).startswith(str(f)) and words in str(e.value)


def test_floats_accept_integers_and_none_where_optional() -> None:
    cfg = from_dict(Config, {"frontend": {"start_s": 5, "end_s": None}, "scale": {"process": {"scale": 1}}})
    assert cfg.frontend.start_s == 5.0 and isinstance(cfg.frontend.start_s, float) and cfg.frontend.end_s is None
    assert cfg.scale.process.scale == 1.0


def test_config_dump_cli_and_a_bad_config_is_one_line(tmp_path: Path) -> None:
    r = CliRunner().invoke(app, ["config", "dump"])
    assert r.exit_code == 0
    assert yaml.safe_load(r.stdout)["frontend"]["tracker"]["target_features"] == 40
    bad = tmp_path / "bad.yaml"
    bad.write_text("evaluation:\n  max_diff: 0.1\n")
    r = CliRunner().invoke(app, ["run", "--config", str(bad), "--out", str(tmp_path / "runs")])
    assert r.exit_code == 1
    assert "unknown key 'evaluation.max_diff'" in r.stderr and "Traceback" not in r.output
    assert not (tmp_path / "runs").exists()  # failed before anything was written


def test_verbose_flag_is_accepted() -> None:
    r = CliRunner().invoke(app, ["-v", "config", "dump"])
    assert r.exit_code == 0


def test_yaml_12_floats_are_numbers(tmp_path: Path) -> None:
    """PyYAML reads 1e-4 (no dot) as a string (YAML 1.1); a configuration means a number."""
    f = tmp_path / "c.yaml"
    f.write_text("scale:\n  process:\n    velocity: 1e-4\n    scale: -2E+3\n")
    with pytest.raises(ConfigError, match=r"'scale\.process\.scale': must be in"):  # a number, out of range
        load_config(f)
    f.write_text("scale:\n  process:\n    velocity: 1e-4\n")
    assert load_config(f).scale.process.velocity == pytest.approx(1e-4)


def test_yaml_aliases_are_refused_at_once(tmp_path: Path) -> None:
    """A 320-byte file of nested aliases expands to gigabytes (85 s and a MemoryError, when
    the reader built its error text from the whole value): refused before it is built."""
    lines = ["a: &a [1, 1, 1, 1, 1, 1, 1, 1, 1]"]
    for k in range(1, 9):
        prev, cur = chr(ord("a") + k - 1), chr(ord("a") + k)
        lines.append(f"{cur}: &{cur} [*{prev}, *{prev}, *{prev}, *{prev}, *{prev}, *{prev}, *{prev}, *{prev}]")
    lines.append("frontend:\n  tracker:\n    grid: *i")
    f = tmp_path / "bomb.yaml"
    f.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError) as e:
        load_config(f)
    assert "aliases" in str(e.value) and str(e.value).startswith(str(f)) and len(str(e.value)) < 300


def test_an_error_line_shows_a_short_preview_of_a_large_value(tmp_path: Path) -> None:
    f = tmp_path / "c.yaml"
    f.write_text("scale:\n  process:\n    velocity: [" + ", ".join(["1"] * 5000) + "]\n")
    with pytest.raises(ConfigError, match="expected float") as e:
        load_config(f)
    assert len(str(e.value)) < 300
