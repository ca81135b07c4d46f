"""ROS bags in (issue 22, item 1): a ROS 1 bag and a ROS 2 bag written with ``rosbags`` from
a folder read as that folder does: the same frames, times, IMU and ground truth, hence the
same trajectory and the same scale to 1e-9; several image topics, a missing topic and a
truncated bag are one line each."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from mono_slam.app.cli import app
from mono_slam.datasets.errors import DatasetError
from mono_slam.datasets.formats.rosbag import RosBag, write_bag
from mono_slam.datasets.sequence import SequenceOptions, open_sequence
from mono_slam.datasets.trajio import read_tum

runner = CliRunner()


def _bag(seq: Path, out: Path, ros: int, compressed: bool = False) -> Path:
    return write_bag(open_sequence(seq), out / ("seq.bag" if ros == 1 else "seq_ros2"), ros=ros, compressed=compressed)


def _same_trajectory(a: Path, b: Path) -> None:
    ta, tb = read_tum(a), read_tum(b)
    np.testing.assert_array_equal(ta.timestamps_ns, tb.timestamps_ns)
    np.testing.assert_allclose(tb.positions, ta.positions, atol=1e-9, rtol=0)
    np.testing.assert_allclose(np.abs(np.sum(tb.quaternions * ta.quaternions, axis=1)), 1.0, atol=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize(("ros", "compressed"), [(1, False), (2, True)], ids=["ros1-image", "ros2-compressed"])
def test_a_bag_of_a_synthetic_flight_gives_the_folder_s_trajectory_and_scale(
    short_synth: Path, tmp_path: Path, ros: int, compressed: bool
) -> None:
    bag = _bag(short_synth, tmp_path, ros, compressed)
    seq, folder = open_sequence(bag), open_sequence(short_synth)
    assert isinstance(seq, RosBag) and seq.camera is not None and seq.imu is not None and folder.camera is not None
    np.testing.assert_array_equal(seq.camera.timestamps, folder.camera.timestamps)
    np.testing.assert_array_equal(seq.imu.accel, folder.imu.accel)  # type: ignore[union-attr]
    calib = str(short_synth / "mav0" / "cam0" / "sensor.yaml")  # the generator's own bTc, not EuRoC's published
    for name, path in (("folder", short_synth), ("bag", bag)):
        extra = ["--calib", calib] if name == "bag" else []
        r = runner.invoke(app, ["run", str(path), "--out", str(tmp_path / name), "--no-smoother", *extra])
        assert r.exit_code == 0, r.output
    _same_trajectory(tmp_path / "folder" / "latest" / "frontend" / "trajectory.tum",
                     tmp_path / "bag" / "latest" / "frontend" / "trajectory.tum")  # fmt: skip
    metrics = [json.loads((tmp_path / n / "latest" / "metrics.json").read_text()) for n in ("folder", "bag")]
    rows = [{row["filter"]: row for row in m["filters"]} for m in metrics]
    assert rows[0].keys() == rows[1].keys() and len(rows[0]) >= 4
    for name in rows[0]:
        assert rows[1][name]["scale"] == pytest.approx(rows[0][name]["scale"], rel=0, abs=1e-9), name


@pytest.mark.realdata
@pytest.mark.parametrize("ros", [1, 2])
def test_a_bag_of_a_real_clip_gives_the_folder_s_trajectory(realseq_root: Path, tmp_path: Path, ros: int) -> None:
    clip = realseq_root / "TUM_fr2_desk"
    bag = _bag(clip, tmp_path, ros, compressed=True)  # the clip's own PNG bytes in CompressedImage messages
    calib = str(clip / "mav0" / "cam0" / "sensor.yaml")
    for name, path in (("folder", clip), ("bag", bag)):
        extra = ["--calib", calib] if name == "bag" else []
        r = runner.invoke(app, ["slam", str(path), "--out", str(tmp_path / name), *extra])
        assert r.exit_code == 0, r.output
    _same_trajectory(tmp_path / "folder" / "trajectory.tum", tmp_path / "bag" / "trajectory.tum")
    ev = [runner.invoke(app, ["evaluate", "--est", str(tmp_path / "folder" / "trajectory.tum"), "--gt", str(g),
                              "--json"]) for g in (clip, bag)]  # fmt: skip
    assert ev[0].exit_code == 0 and ev[1].exit_code == 0, ev[1].output
    assert json.loads(ev[1].stdout)["ate_rmse"] == pytest.approx(json.loads(ev[0].stdout)["ate_rmse"], abs=1e-9)


def _two_camera_bag(path: Path) -> Path:
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    T = store.types
    with Writer(path) as w:
        for topic in ("/left/image_raw", "/right/image_raw"):
            conn = w.add_connection(topic, "sensor_msgs/msg/Image", typestore=store)
            for k in range(3):
                stamp = T["builtin_interfaces/msg/Time"](sec=k, nanosec=0)
                msg = T["sensor_msgs/msg/Image"](header=T["std_msgs/msg/Header"](seq=k, stamp=stamp, frame_id="c"),
                                                 height=4, width=6, encoding="mono8", is_bigendian=0, step=6,
                                                 data=np.full(24, 10 * k, np.uint8))  # fmt: skip
                w.write(conn, k * 1_000_000_000, store.serialize_ros1(msg, msg.__msgtype__))
    return path


def test_two_image_topics_without_image_topic_is_one_line_naming_both(tmp_path: Path) -> None:
    bag = _two_camera_bag(tmp_path / "stereo.bag")
    r = runner.invoke(app, ["dataset", "info", str(bag)])
    assert r.exit_code != 0 and "stereo.bag" in r.output and "/left/image_raw" in r.output
    assert "/right/image_raw" in r.output and "--image-topic" in r.output and "Traceback" not in r.output
    camchain = tmp_path / "camchain.yaml"
    camchain.write_text("cam0:\n  camera_model: pinhole\n  distortion_model: none\n  intrinsics: [5, 5, 3, 2]\n"
                        "  resolution: [6, 4]\n")  # fmt: skip
    seq = open_sequence(bag, SequenceOptions(calib=str(camchain), image_topic="/right/image_raw"))
    assert seq.camera is not None and seq.camera.frames == 3
    np.testing.assert_array_equal(seq.camera.image(2), np.full((4, 6), 20, np.uint8))
    np.testing.assert_array_equal(seq.camera.image(0), np.zeros((4, 6), np.uint8))  # back: the bag is reopened
    with pytest.raises(DatasetError, match=r"no topic /mid/image_raw .*/left/image_raw"):
        open_sequence(bag, SequenceOptions(calib=str(camchain), image_topic="/mid/image_raw"))
    r = runner.invoke(app, ["dataset", "info", str(bag), "--image-topic", "/left/image_raw"])
    assert r.exit_code != 0 and "no calibration for /left/image_raw" in r.output and "--calib" in r.output


@pytest.mark.parametrize("ros", [1, 2])
def test_a_truncated_bag_is_one_line_naming_it(short_synth: Path, tmp_path: Path, ros: int) -> None:
    bag = _bag(short_synth, tmp_path, ros)
    target = bag if ros == 1 else next(bag.glob("*.db3"))
    data = target.read_bytes()
    target.write_bytes(data[: len(data) // 2])
    for args in (["dataset", "info", str(bag)], ["slam", str(bag), "--out", str(tmp_path / "o")]):
        r = runner.invoke(app, args)
        assert r.exit_code != 0 and bag.name in r.output and "Traceback" not in r.output, r.output
        assert "truncated" in r.output or "cannot be read" in r.output, r.output
        assert len(r.output.strip().splitlines()) <= 2, r.output
    assert not (tmp_path / "o" / "trajectory.tum").exists()


def test_dataset_info_of_a_bag_names_its_topics_and_calibration(short_synth: Path, tmp_path: Path) -> None:
    bag = _bag(short_synth, tmp_path, 1)
    r = runner.invoke(app, ["dataset", "info", str(bag), "--json"])
    assert r.exit_code == 0, r.output
    info = json.loads(r.stdout)
    assert info["format"] == "rosbag" and info["topics"] == {"image": "/cam0/image_raw", "imu": "/imu0",
                                                             "gt": "/groundtruth"}  # fmt: skip
    assert info["calibration"] == "EuRoC's published cam0 calibration"  # its topics are EuRoC's bags'
    assert info["cam0"]["frames"] == open_sequence(short_synth).camera.frames  # type: ignore[union-attr]


def _tf_bag(path: Path, moving: tuple[str, ...], pose_topic: bool = False) -> Path:
    """A bag with /tf (and /tf_static, empty): each child in ``moving`` walks 1 m along x
    (world > child), and a mount (kinect > camera) stays put; with ``pose_topic``, also a
    PoseStamped ground truth that walks 2 m."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)  # it lacks tf2_msgs: the one-line definition is registered
    store.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    T = store.types
    with Writer(path) as w:
        conn = w.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=store)
        w.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", typestore=store)
        poses = (
            w.add_connection("/mocap/pose", "geometry_msgs/msg/PoseStamped", typestore=store) if pose_topic else None
        )
        for k in range(11):
            stamp = T["builtin_interfaces/msg/Time"](sec=100 + k, nanosec=0)
            if poses is not None:
                pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=0.2 * k, y=0.0, z=0.0),
                                                   orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0,
                                                                                                 w=1.0))  # fmt: skip
                ps = T["geometry_msgs/msg/PoseStamped"](
                    header=T["std_msgs/msg/Header"](seq=k, stamp=stamp, frame_id="world"), pose=pose
                )
                w.write(poses, (100 + k) * 1_000_000_000, store.serialize_ros1(ps, ps.__msgtype__))
            tfs = []
            for parent, child, x in [*(("world", c, 0.1 * k) for c in moving), ("kinect", "camera", 0.05)]:
                tr = T["geometry_msgs/msg/Transform"](translation=T["geometry_msgs/msg/Vector3"](x=x, y=0.0, z=0.0),
                                                      rotation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0,
                                                                                                 w=1.0))  # fmt: skip
                header = T["std_msgs/msg/Header"](seq=k, stamp=stamp, frame_id=parent)
                tfs.append(T["geometry_msgs/msg/TransformStamped"](header=header, child_frame_id=child, transform=tr))
            msg = T["tf2_msgs/msg/TFMessage"](transforms=tfs)
            w.write(conn, (100 + k) * 1_000_000_000, store.serialize_ros1(msg, msg.__msgtype__))
    return path


def test_tf_gives_the_ground_truth_of_the_one_frame_that_moves(tmp_path: Path) -> None:
    seq = open_sequence(_tf_bag(tmp_path / "one.bag", ("kinect",)))
    gt = seq.groundtruth_cam0()
    assert gt is not None and len(gt) == 11 and gt.positions[-1, 0] == pytest.approx(1.0)
    assert seq.describe()["topics"]["gt"] == "/tf:world>kinect"
    two = _tf_bag(tmp_path / "two.bag", ("kinect", "marker"))
    with pytest.raises(DatasetError, match=r"2 child frames move \(world>kinect, world>marker\).*--gt-topic /tf:CHILD"):
        open_sequence(two)
    chosen = open_sequence(two, SequenceOptions(gt_topic="/tf:marker")).groundtruth_cam0()
    assert chosen is not None and len(chosen) == 11
    with pytest.raises(DatasetError, match="no child frame base"):
        open_sequence(two, SequenceOptions(gt_topic="/tf:base"))
    beside = open_sequence(_tf_bag(tmp_path / "pose.bag", ("kinect", "marker"), pose_topic=True))
    assert beside.describe()["topics"]["gt"] == "/mocap/pose"  # a pose topic beside /tf is the ground truth
    assert beside.groundtruth_cam0().positions[-1, 0] == pytest.approx(2.0)  # type: ignore[union-attr]


def test_batch_finds_bags_as_sequences(short_synth: Path, tmp_path: Path) -> None:
    from mono_slam.app.batch import find_sequences

    (tmp_path / "bags").mkdir()
    bag, ros2 = _bag(short_synth, tmp_path / "bags", 1), _bag(short_synth, tmp_path / "bags", 2)
    assert find_sequences([bag]) == [bag.resolve()]
    assert set(find_sequences([tmp_path / "bags"])) == {bag.resolve(), ros2.resolve()}


def test_a_bag_s_frames_export_as_files_for_colmap(short_synth: Path, tmp_path: Path) -> None:
    """COLMAP reads files: a streamed camera writes the selected frames as PNGs that decode to
    the frames it streams; a folder's camera hands over its own files."""
    from mono_slam.datasets.sequence import load_grey_image

    bag = _bag(short_synth, tmp_path, 1)
    cam = open_sequence(bag, SequenceOptions(calib=str(short_synth / "mav0" / "cam0" / "sensor.yaml"))).camera
    assert cam is not None
    idx = np.array([0, 7, 30])
    folder, names = cam.export_frames(idx, tmp_path / "frames")
    assert [int(n.removesuffix(".png")) for n in names] == list(cam.timestamps[idx])
    for k, name in zip(idx, names, strict=True):
        np.testing.assert_array_equal(load_grey_image(folder / name), cam.image(int(k)))
    own = open_sequence(short_synth).camera
    assert own is not None and own.export_frames(idx, tmp_path / "unused") == (
        own.image_dir,
        [own.filenames[k] for k in idx],
    )
    assert not (tmp_path / "unused").exists()
