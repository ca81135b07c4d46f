"""The pycolmap comparison: an SfM trajectory of the same cam0 frames, as a timestamped TUM file.

Recipe (pycolmap 4.x API: options objects; ``Image.cam_from_world()`` is a method):

1. select the frames (time window, every N-th, only those on disk);
2. SIFT extraction into a fresh database, one shared OPENCV camera with EuRoC's
   intrinsics and radial-tangential distortion (``CameraMode.SINGLE``);
3. sequential matching (overlap 10). Loop detection needs a vocabulary-tree file, which
   cannot be fetched here; pass one with ``vocab_tree`` to enable it;
4. incremental mapping with the calibration held fixed; the largest reconstruction wins;
5. image names are ns timestamps: each registered image gives ``world_from_cam`` at its
   time. The result is up to scale, in COLMAP's frame, like any monocular SLAM output,
   so it feeds ``mono-slam scale`` and ``mono-slam evaluate`` unchanged.
"""

from __future__ import annotations

import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap
from scipy.spatial.transform import Rotation

from datasets.errors import DatasetError
from datasets.euroc import open_sequence
from datasets.trajectory import Trajectory


@dataclass
class ColmapResult:
    trajectory: Trajectory  # sTc: cam0 poses in COLMAP's world, up to scale
    frames: int  # frames given to COLMAP
    registered: int  # frames in the largest reconstruction
    reconstructions: int
    runtime_s: float

    @property
    def registered_fraction(self) -> float:
        return self.registered / self.frames if self.frames else 0.0


def select_frames(
    path: str | Path, every: int = 1, start_s: float | None = None, end_s: float | None = None
) -> tuple[Path, list[str], np.ndarray, object]:
    seq = open_sequence(path)
    if seq.cam0 is None or seq.cam0.frames_on_disk == 0:
        raise DatasetError(seq.mav0, "no cam0 images on disk to reconstruct")
    cam = seq.cam0
    t = (cam.timestamps - cam.timestamps[0]) * 1e-9
    keep = cam.on_disk.copy()
    if start_s is not None:
        keep &= t >= start_s
    if end_s is not None:
        keep &= t <= end_s
    idx = np.flatnonzero(keep)[:: max(1, every)]
    if idx.size < 3:
        raise DatasetError(cam.folder, f"only {idx.size} frames in the selection; COLMAP needs at least 3")
    return cam.folder / "data", [cam.filenames[i] for i in idx], cam.timestamps[idx], cam.sensor.model


def run_colmap(
    path: str | Path, out: str | Path, every: int = 1, start_s: float | None = None, end_s: float | None = None,
    max_features: int = 2048, overlap: int = 10, vocab_tree: str | None = None, threads: int = 2,
) -> ColmapResult:  # fmt: skip
    image_dir, names, stamps, cam = select_frames(path, every, start_s, end_s)
    work = Path(out) / "colmap"
    if work.exists():
        shutil.rmtree(work)
    (work / "sparse").mkdir(parents=True)
    db = work / "database.db"
    t0 = time.perf_counter()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "OPENCV"
    reader.camera_params = ",".join(f"{v:.9g}" for v in (cam.fx, cam.fy, cam.cx, cam.cy, *cam.distortion[:4]))  # type: ignore[attr-defined]
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.sift.max_num_features = max_features
    extraction.num_threads = threads
    pycolmap.extract_features(
        db, image_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu,
    )  # fmt: skip
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = overlap
    pairing.num_threads = threads
    if vocab_tree:
        pairing.loop_detection = True
        pairing.vocab_tree_path = vocab_tree
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = threads
    pycolmap.match_sequential(db, matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu)
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = threads
    options.ba_refine_focal_length = False  # the camera is calibrated
    options.ba_refine_principal_point = False
    options.ba_refine_extra_params = False
    recs = pycolmap.incremental_mapping(db, image_dir, work / "sparse", options)
    runtime = time.perf_counter() - t0
    if not recs:
        raise DatasetError(image_dir, f"COLMAP reconstructed nothing from {len(names)} frames")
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
        np.array([r[0] for r in rows], np.int64), np.array([r[1] for r in rows]),
        Rotation.from_matrix(np.array([r[2] for r in rows])).as_quat(), "colmap", "cam0",
    )  # fmt: skip
    return ColmapResult(traj, len(names), len(rows), len(recs), runtime)
