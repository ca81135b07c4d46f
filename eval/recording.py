"""A Rerun recording of a run (``--rerun FILE.rrd``; ``pip install 'mono-slam[viz]'``).

Entities, on the timeline ``sensor_time`` (the sequence's own clock):

=====================================  ===================================================
``world/camera``                       the camera's pose (SLAM frame, up to scale) at every frame
``world/camera/image``                 the frame (its file as it is), with the camera's pinhole
``world/camera/image/features``        the features of that frame, one class each (labelled and
                                       coloured by an annotation context): inliers (1-point RANSAC,
                                       low innovation), rescued, rejected (matched, then refused),
                                       unmatched (predicted, not found), new
``world/map``                          the map's points at every frame
``world/trajectory``                   the tracked camera positions (at the end)
``world/groundtruth``                  the ground truth moved into the SLAM frame by the inverse of
                                       the report's Sim(3) alignment
``metric/groundtruth``, ``metric/<f>`` each filter's metric trajectory after the report's SE(3)
                                       alignment, with the ground truth (metres)
``scale/<filter>``, ``scale/reference`` each filter's scale at every IMU step; the windowed
                                       Sim(3) scale it is compared with
=====================================  ===================================================

The file is written under a temporary name and renamed when the recording closes.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from mono_slam.datasets.atomic import follow_umask
from mono_slam.datasets.camera import Pinhole
from mono_slam.datasets.errors import DatasetError, MonoSlamError
from mono_slam.datasets.poses import FrameEvent
from mono_slam.datasets.trajectory import Trajectory
from mono_slam.eval.scale_results import EvaluationConfig, ScaleReference
from mono_slam.scale.estimate import ScaleRun

TIMELINE = "sensor_time"
COLOURS = {"inliers": (60, 200, 60), "rescued": (255, 220, 0), "rejected": (230, 40, 40),
           "unmatched": (150, 150, 150), "new": (0, 140, 255)}  # fmt: skip
CLASS_IDS = {kind: k for k, kind in enumerate(COLOURS)}


def _rerun() -> Any:
    try:
        import rerun as rr
    except ImportError:
        raise DatasetError("--rerun", "a Rerun recording needs rerun-sdk: pip install 'mono-slam[viz]'") from None
    return rr


def free_port(preferred: int) -> int:
    """``preferred`` if nothing listens on it on localhost, else a free port the system gives."""
    import socket

    for port in (preferred, 0):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return int(s.getsockname()[1])
    raise DatasetError("--rerun-serve", "no free port on localhost for the web viewer")


JPEG_QUALITY = 75  # the frames in a recording: 0.21 of EuRoC's PNGs at 39 dB PSNR (tests/test_recording.py)


class RerunRecorder:
    """Logs a run to ``path`` (and serves it to a local web viewer with ``serve``). The
    camera's frames are logged JPEG-encoded (Rerun's ``EncodedImage``; the viewer decodes
    them), ``raw`` keeps each image file's own bytes (PNG: lossless, about 5 times larger)."""

    def __init__(self, path: Path | None, serve: bool = False, name: str = "mono-slam", raw: bool = False) -> None:
        rr = _rerun()
        self.rr = rr
        self.raw = raw
        self.path = Path(path) if path is not None else None
        self.rec = rr.RecordingStream(name)
        self.tmp: Path | None = None
        sinks = []
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
            sinks.append(rr.FileSink(str(self.tmp)))
        self.url: str | None = None  # the gRPC server the web viewer reads from
        self.viewer_url: str | None = None  # the web viewer itself
        if serve:  # on localhost; Rerun's ports (9876, 9090), or free ones where those are taken
            server = rr.GrpcServerSink(bind_ip="127.0.0.1", port=free_port(9876))
            sinks.append(server)
            self.url = server.uri
        self.rec.set_sinks(*sinks)  # the file and the server both get everything
        if serve:
            web_port = free_port(9090)
            rr.serve_web_viewer(web_port=web_port, connect_to=self.url, open_browser=False)
            self.viewer_url = f"http://localhost:{web_port}"
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.rec.log("world/camera/image/features", rr.AnnotationContext(
            [(CLASS_IDS[k], k, c) for k, c in COLOURS.items()]), static=True)  # fmt: skip
        # styles once, statically: per frame only the positions (colours cost 1 ms a call)
        self.rec.log("world/map", rr.Points3D.from_fields(colors=[(200, 200, 200)], radii=[0.01]), static=True)
        self.rec.log("world/camera/image/features", rr.Points2D.from_fields(radii=[3.0]), static=True)
        self._camera_logged = False
        self._positions: list[np.ndarray] = []

    # ------------------------------------------------------------------------- the front end
    def camera(self, model: Pinhole) -> None:
        rr = self.rr
        self.rec.log("world/camera/image", rr.Pinhole(focal_length=[model.fx, model.fy],
                                                      principal_point=[model.cx, model.cy],
                                                      resolution=[model.width, model.height]), static=True)  # fmt: skip
        self._camera_logged = True

    def on_frame(self, event: FrameEvent) -> None:
        rr, rec = self.rr, self.rec
        if not self._camera_logged:
            self.camera(event.camera)
        rec.set_time(TIMELINE, timestamp=np.datetime64(int(event.t_ns), "ns"))
        # quaternion= rather than rotation=rr.Quaternion(...): the same transform, 10x cheaper to log
        rec.log("world/camera", rr.Transform3D(translation=event.position, quaternion=event.quaternion_xyzw))
        rec.log("world/camera/image", rr.EncodedImage(contents=self._frame(event), media_type=self._media(
            event.image_path)))  # fmt: skip
        by_kind = features(event.view)
        uv = np.concatenate(list(by_kind.values()))
        ids = np.concatenate([np.full(len(v), CLASS_IDS[k], np.uint16) for k, v in by_kind.items()])
        rec.log("world/camera/image/features", rr.Points2D(uv, class_ids=ids))
        rec.log("world/map", rr.Points3D(event.map_points))
        if event.tracked:
            self._positions.append(np.asarray(event.position, float))

    def _media(self, path: Path) -> str:
        raw_png = path.suffix.lower() == ".png" or not path.is_file()  # a bag's or a video's frame goes as PNG
        return "image/png" if self.raw and raw_png else "image/jpeg"

    def _frame(self, event: FrameEvent) -> bytes:
        """The bytes logged for one frame: the file's own when raw or already JPEG, else the
        image (as the source decoded it, or read again) JPEG-encoded at ``JPEG_QUALITY``."""
        import cv2

        path = event.image_path
        if (self.raw or path.suffix.lower() in (".jpg", ".jpeg")) and path.is_file():
            return path.read_bytes()
        if self.raw and event.image is not None:  # a frame of a bag or a video: no file to copy, PNG is lossless
            ok, png = cv2.imencode(".png", event.image)
            if ok:
                return png.tobytes()

        image = event.image if event.image is not None else cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        quality = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]
        ok, jpeg = (False, None) if image is None else cv2.imencode(".jpg", image, quality)
        if not ok or jpeg is None:  # the front end read this image, so this is not expected
            raise DatasetError(path, "could not be JPEG-encoded for the recording")
        return jpeg.tobytes()

    # ------------------------------------------------------------------------- after the run
    def scale(self, histories: dict[str, Any], reference: Any = None) -> None:
        """Each filter's lambda(t) and, when there is one, the windowed Sim(3) reference."""
        rr = self.rr
        for name, h in histories.items():
            self.rec.send_columns(f"scale/{name}", indexes=[rr.TimeColumn(TIMELINE, timestamp=h.t_ns.astype(
                "datetime64[ns]"))], columns=rr.Scalars.columns(scalars=h.scale))  # fmt: skip
        if reference is not None and reference.windowed is not None and histories:
            origin = next(iter(histories.values())).origin_ns
            t, s = reference.windowed
            stamps = (origin + np.round(t * 1e9)).astype("datetime64[ns]")
            self.rec.send_columns("scale/reference", indexes=[rr.TimeColumn(TIMELINE, timestamp=stamps)],
                                  columns=rr.Scalars.columns(scalars=s))  # fmt: skip

    def results(
        self, poses: Trajectory, gt_cam0: Trajectory | None, cfg: EvaluationConfig, run: ScaleRun | None = None,
        reference: ScaleReference | None = None,
    ) -> None:  # fmt: skip
        """What a run adds after its frames: the ground truth moved into the SLAM frame; with
        a scale run, each filter's scale and metric trajectory (the report's top view)."""
        from mono_slam.eval.run_report import metric_top_view

        slam = groundtruth_in_slam_frame(poses, gt_cam0, cfg.max_diff_s) if gt_cam0 is not None else None
        if run is not None:
            self.scale(run.histories, reference)
        self.groundtruth(slam, metric_top_view(run, reference, cfg) if run is not None else {})

    def groundtruth(self, slam_frame: np.ndarray | None, metric: dict[str, np.ndarray]) -> None:
        """The ground truth in the SLAM frame (N, 3), and the metric trajectories by name
        ("truth" and each filter) after their SE(3) alignment."""
        rr = self.rr
        if slam_frame is not None:
            self.rec.log("world/groundtruth", rr.LineStrips3D([slam_frame], colors=(30, 30, 30)), static=True)
        for name, p in metric.items():
            entity = "metric/groundtruth" if name == "truth" else f"metric/{name}"
            self.rec.log(entity, rr.LineStrips3D([p]), static=True)

    def close(self) -> None:
        """Flush, and move the file into place."""
        if self._positions:
            self.rec.log("world/trajectory", self.rr.LineStrips3D([np.array(self._positions)], colors=(255, 140, 0)),
                         static=True)  # fmt: skip
        self.rec.flush()
        if self.tmp is not None and self.path is not None:
            self.rec.disconnect()
            follow_umask(self.tmp)
            os.replace(self.tmp, self.path)
            self.tmp = None

    def __enter__(self) -> RerunRecorder:
        return self

    def __exit__(self, kind: type[BaseException] | None, *_: Any) -> None:
        if kind is not None:  # the run failed: no half recording is left
            self.discard()

    def discard(self) -> None:
        if self.tmp is not None:
            self.rec.disconnect()
            self.tmp.unlink(missing_ok=True)
            self.tmp = None


def groundtruth_in_slam_frame(est: Trajectory, gt: Trajectory, max_diff_s: float) -> np.ndarray | None:
    """The ground truth's positions over the estimate's time span, moved into the estimate's
    (SLAM) frame: the inverse of the report's Sim(3) alignment, fitted the other way round
    (None: too little overlap)."""
    from mono_slam.eval.align import apply, umeyama
    from mono_slam.eval.metrics import associate

    try:
        i, j = associate(est, gt, max_diff_s)
        R, t, s = umeyama(gt.positions[j], est.positions[i], with_scale=True)
    except MonoSlamError:
        return None
    span = gt.between(int(est.timestamps_ns[0]), int(est.timestamps_ns[-1]))
    return apply(R, t, s, span.positions)


def features(view: Any) -> dict[str, np.ndarray]:
    """A tracker FrameView's features by verdict, as pixel arrays."""
    out: dict[str, list[Any]] = {k: [] for k in COLOURS}
    for k, fid in enumerate(view.ids):
        if fid in view.matches:
            kind = "inliers" if fid in view.inliers else "rescued" if fid in view.rescued else "rejected"
            out[kind].append(view.matches[fid])
        else:
            out["unmatched"].append(view.uv[k])
    out["new"] = list(view.new)
    return {k: np.array(v, float).reshape(-1, 2) for k, v in out.items()}
