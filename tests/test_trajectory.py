"""Trajectory type and TUM / EuRoC CSV files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from mono_slam.datasets.errors import ParseError, TimestampError
from mono_slam.datasets.trajectory import Trajectory, TrajectoryError, associate
from mono_slam.datasets.trajio import (
    ns_to_seconds_str,
    read_euroc_csv,
    read_trajectory,
    read_tum,
    seconds_to_ns,
    write_euroc_csv,
    write_tum,
)


def make_traj(n: int = 50, seed: int = 0, t0: int = 1403636579763555584) -> Trajectory:
    rng = np.random.default_rng(seed)
    ts = t0 + np.cumsum(rng.integers(40_000_000, 60_000_000, n))
    return Trajectory(ts, rng.normal(size=(n, 3)), Rotation.random(n, random_state=seed).as_quat())


@pytest.mark.parametrize(
    ("writer", "reader"), [(write_tum, read_tum), (write_euroc_csv, read_euroc_csv)], ids=["tum", "euroc"]
)
def test_file_round_trip_keeps_nanoseconds(tmp_path: Path, writer, reader) -> None:  # type: ignore[no-untyped-def]
    traj = make_traj()
    p = tmp_path / "traj.txt"
    writer(p, traj)
    back = reader(p)
    np.testing.assert_array_equal(back.timestamps_ns, traj.timestamps_ns)
    np.testing.assert_allclose(back.positions, traj.positions, atol=1e-9)
    # q and -q are the same rotation: compare rotations, not numbers
    assert (back.rotations.inv() * traj.rotations).magnitude().max() < 1e-8
    assert read_trajectory(p).timestamps_ns[0] == traj.timestamps_ns[0]


@given(st.integers(-(10**19), 10**19))
def test_seconds_string_round_trip(ns: int) -> None:
    assert seconds_to_ns(ns_to_seconds_str(ns)) == ns


def test_tum_bad_rows(tmp_path: Path) -> None:
    p = tmp_path / "t.txt"
    p.write_text("# tum\n1.0 0 0 0 0 0 0 1\n1.1 0 0 0 0 0 0\n")
    with pytest.raises(ParseError, match=r":3: expected 8 columns, found 7"):
        read_tum(p)
    p.write_text("1.0 0 0 0 0 0 0 1\n1.0 0 0 0 0 0 0 1\n")
    with pytest.raises(TimestampError, match=r":2: duplicate"):
        read_tum(p)
    p.write_text("1.0 0 0 0 0 0 0 2\n")
    with pytest.raises(ParseError, match="quaternion norm"):
        read_tum(p)


def test_interpolation_closed_form() -> None:
    ts = np.array([0, 1_000_000_000], dtype=np.int64)
    rot = Rotation.from_rotvec([[0, 0, 0], [0, 0, np.pi / 2]])
    traj = Trajectory.from_rotations(ts, np.array([[0.0, 0, 0], [2.0, 4.0, -2.0]]), rot)
    mid = traj.interpolate(np.array([250_000_000]))
    np.testing.assert_allclose(mid.positions[0], [0.5, 1.0, -0.5])
    np.testing.assert_allclose(mid.rotations.as_rotvec()[0], [0, 0, np.pi / 8], atol=1e-12)
    with pytest.raises(TrajectoryError, match="outside"):
        traj.interpolate(np.array([2_000_000_000]))


def test_association_with_max_difference() -> None:
    a = make_traj(20)
    shifted = Trajectory(a.timestamps_ns + 3_000_000, a.positions, a.quaternions)  # 3 ms later
    i, j = associate(a, shifted, max_diff_s=0.01)
    np.testing.assert_array_equal(i, np.arange(20))
    np.testing.assert_array_equal(j, np.arange(20))
    with pytest.raises(TrajectoryError, match="no timestamps match"):
        associate(a, shifted, max_diff_s=0.001)
    i, _ = associate(a, shifted, max_diff_s=0.001, offset_s=-0.003)  # the offset applies to the second
    assert i.size == 20
    # evo's rule: the shorter trajectory is the base; a tie goes to the earlier pose
    dense = Trajectory(np.array([0, 2_000_000, 4_000_000]), np.zeros((3, 3)), np.tile([0, 0, 0, 1.0], (3, 1)))
    sparse = Trajectory(np.array([3_000_000]), np.zeros((1, 3)), np.array([[0, 0, 0, 1.0]]))
    i, j = associate(dense, sparse, max_diff_s=0.01)
    assert list(i) == [1] and list(j) == [0]


def test_invalid_trajectories_are_refused() -> None:
    with pytest.raises(TrajectoryError, match="increase strictly"):
        Trajectory(np.array([1, 1]), np.zeros((2, 3)), np.tile([0, 0, 0, 1.0], (2, 1)))
    with pytest.raises(TrajectoryError, match="finite"):
        Trajectory(np.array([1]), np.full((1, 3), np.nan), np.array([[0, 0, 0, 1.0]]))


def test_frame_change_round_trip() -> None:
    traj = make_traj(10)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("zyx", [0.3, -0.2, 0.1]).as_matrix()
    T[:3, 3] = [1, 2, 3]
    back = traj.transformed(T, T).transformed(np.linalg.inv(T), np.linalg.inv(T))
    np.testing.assert_allclose(back.matrices(), traj.matrices(), atol=1e-12)
