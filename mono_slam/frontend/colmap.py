"""The ``colmap`` pose source: pycolmap's incremental SfM over the same camera frames.

Recipe (pycolmap 4.x API: options objects; ``Image.cam_from_world()`` is a method):

1. select the frames (time window, every N-th, only those on disk);
2. SIFT extraction into a fresh database, one shared OPENCV camera with the sequence's
   intrinsics and radial-tangential distortion (``CameraMode.SINGLE``);
3. sequential matching (``frontend.colmap.overlap``, 10). Loop detection needs a vocabulary-tree file, which
   cannot be fetched here; pass one with ``frontend.colmap.vocab_tree`` to enable it;
4. incremental mapping with the calibration held fixed; the largest reconstruction wins;
5. image names are ns timestamps: each registered image gives ``world_from_cam`` at its
   time. The result is up to scale, in COLMAP's frame, like any monocular SLAM output,
   so it feeds ``mono-slam scale`` and ``mono-slam evaluate`` unchanged.
"""

from __future__ import annotations

import logging
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from mono_slam.datasets.camera import Pinhole
from mono_slam.datasets.errors import DatasetError
from mono_slam.datasets.poses import FrameTable, PoseSourceResult
from mono_slam.datasets.sequence import Sequence
from mono_slam.datasets.trajectory import Trajectory
from mono_slam.frontend.sources import PoseSource, Progress


class Colmap(PoseSource):
    """SIFT, sequential matching, incremental mapping with the calibration held fixed;
    the largest reconstruction's registered images are the tracked frames. COLMAP's
    database and sparse model go to ``work_dir/colmap`` (a temporary folder without one)."""

    name = "colmap"

    def run(self, seq: Sequence, progress: Progress | None = None) -> PoseSourceResult:
        idx = self.frames(seq, on_disk=True)
        cam = seq.camera
        assert cam is not None
        if idx.size < 3:
            raise DatasetError(cam.folder, f"only {idx.size} frames in the selection; COLMAP needs at least 3")
        stamps = cam.timestamps[idx]
        if self.work_dir is not None:
            image_dir, names = cam.export_frames(idx, self.work_dir / "colmap-images")
            return self._reconstruct(image_dir, names, stamps, cam.sensor.model, self.work_dir / "colmap")
        with tempfile.TemporaryDirectory() as tmp:
            image_dir, names = cam.export_frames(idx, Path(tmp) / "images")
            return self._reconstruct(image_dir, names, stamps, cam.sensor.model, Path(tmp) / "colmap")

    def _reconstruct(
        self, image_dir: Path, names: list[str], stamps: np.ndarray, model: Pinhole, work: Path
    ) -> PoseSourceResult:
        import pycolmap

        c = self.cfg.colmap
        if work.exists():
            shutil.rmtree(work)
        (work / "sparse").mkdir(parents=True)
        log_prefix = quiet_colmap(work)
        db = work / "database.db"
        t0 = time.perf_counter()
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = model.colmap_model  # OPENCV (radtan) or OPENCV_FISHEYE (equidistant)
        reader.camera_params = ",".join(f"{v:.9g}" for v in model.colmap_params)
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.sift.max_num_features = c.max_features
        extraction.num_threads = c.threads
        pycolmap.extract_features(
            db, image_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
            reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu,
        )  # fmt: skip
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = c.overlap
        pairing.num_threads = c.threads
        if c.vocab_tree:
            pairing.loop_detection = True
            pairing.vocab_tree_path = c.vocab_tree
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = c.threads
        pycolmap.match_sequential(db, matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu)
        tried = []
        recs: dict = {}
        for name, settings in MAPPER_ATTEMPTS:
            tried.append(name)
            out = work / "sparse" / str(len(tried) - 1)
            out.mkdir()
            recs = pycolmap.incremental_mapping(db, image_dir, out, mapper_options(c.threads, settings))
            if recs and max(r.num_reg_images() for r in recs.values()) >= 3:
                break
        runtime = time.perf_counter() - t0
        log = colmap_log(log_prefix)
        if not recs:
            raise DatasetError(image_dir, f"COLMAP reconstructed nothing from {len(names)} frames (tried the mapper "
                               f"{'; then '.join(tried)})")  # fmt: skip
        best = max(recs.values(), key=lambda r: r.num_reg_images())
        by_name = dict(zip(names, stamps, strict=True))
        rows = []
        for image in best.images.values():
            if not image.has_pose:
                continue
            wTc = image.cam_from_world().inverse()
            rows.append((int(by_name[image.name]), np.asarray(wTc.translation), np.asarray(wTc.rotation.matrix())))
        rows.sort(key=lambda r: r[0])
        traj = Trajectory(
            np.array([r[0] for r in rows], np.int64), np.array([r[1] for r in rows]).reshape(-1, 3),
            Rotation.from_matrix(np.array([r[2] for r in rows]).reshape(-1, 3, 3)).as_quat().reshape(-1, 4),
            "colmap", "cam0",
        )  # fmt: skip
        registered = set(traj.timestamps_ns.tolist())
        table = FrameTable(("t_ns", "tracked"), [(int(t), int(t) in registered) for t in stamps])
        # each further reconstruction is a map of its own, begun at its first image
        others = [r for r in recs.values() if r is not best]
        starts = sorted(min(int(by_name[im.name]) for im in r.images.values()) for r in others if r.images)
        note = f"COLMAP mapper: {tried[-1]} ({len(tried)} of {len(MAPPER_ATTEMPTS)} tried)"
        return PoseSourceResult(self.name, traj, table, reinitialised=starts, runtime_s=runtime, log=[note, *log])


# The incremental mapper's initialisation wants a wide baseline: a camera moving along its
# optical axis (driving, a corridor) rarely gives the 16 deg and the sideways motion it asks
# for by default, and reconstructs nothing. Each further attempt asks for less.
MAPPER_ATTEMPTS: tuple[tuple[str, dict[str, float]], ...] = (
    ("defaults", {}),
    ("for forward motion (initial pair: 4 deg, 50 inliers, any forward motion)",
     {"init_min_tri_angle": 4.0, "init_min_num_inliers": 50, "init_max_forward_motion": 1.0}),
    ("relaxed (initial pair: 1.5 deg, 30 inliers; 15-inlier registration)",
     {"init_min_tri_angle": 1.5, "init_min_num_inliers": 30, "init_max_forward_motion": 1.0,
      "abs_pose_min_num_inliers": 15, "filter_min_tri_angle": 0.5}),
)  # fmt: skip


def mapper_options(threads: int, settings: dict[str, float]) -> Any:
    import pycolmap

    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = threads
    options.ba_refine_focal_length = False  # the camera is calibrated
    options.ba_refine_principal_point = False
    options.ba_refine_extra_params = False
    options.mapper.abs_pose_refine_focal_length = False
    options.mapper.abs_pose_refine_extra_params = False
    for key, value in settings.items():
        setattr(options.mapper, key, type(getattr(options.mapper, key))(value))
    return options


def quiet_colmap(work: Path) -> str:
    """COLMAP's own log (glog) into ``work/colmap.log.*`` instead of the terminal; on the
    terminal too with ``-v`` (debug logging). Returns the file prefix."""
    import pycolmap

    verbose = logging.getLogger("mono_slam").isEnabledFor(logging.DEBUG) or logging.getLogger().isEnabledFor(
        logging.DEBUG)  # fmt: skip
    prefix = str(work / "colmap.log.")
    pycolmap.logging.logtostderr = False
    pycolmap.logging.alsologtostderr = verbose
    pycolmap.logging.stderrthreshold = int(pycolmap.logging.INFO if verbose else pycolmap.logging.FATAL)
    pycolmap.logging.set_log_destination(pycolmap.logging.INFO, prefix)
    return prefix


def colmap_log(prefix: str) -> list[str]:
    """The lines COLMAP logged (its INFO file holds every level)."""
    files = sorted(Path(prefix).parent.glob(Path(prefix).name + "*"))
    return [ln for f in files for ln in f.read_text(errors="replace").splitlines()]
