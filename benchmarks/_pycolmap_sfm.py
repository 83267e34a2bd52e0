"""COLMAP's pipeline through pycolmap: SIFT on the CPU, exhaustive matching, incremental or global mapping.

One thread per stage by default, so that COLMAP and sfm_jax share a machine alike. Used by ``colmap.py``
(the model its bundle adjustment starts from) and ``images_to_cameras.py`` (COLMAP's cameras against ours).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Literal


def run_sfm(
    work: Path,
    images: Path,
    names: list[str],
    *,
    camera_model: str = "SIMPLE_RADIAL",
    camera_params: str | None = None,
    mapper: Literal["incremental", "global"] = "incremental",
    refine_intrinsics: bool = True,
    threads: int = 1,
):
    """Extract, match and map ``names`` under ``images``; the database and models go under ``work``.

    Args:
        work: an existing folder for ``database.db`` and ``sparse/``.
        images: the image folder.
        names: the image file names, in the order COLMAP reads them.
        camera_model: COLMAP's camera model of the one camera shared by all images.
        camera_params: its parameters (COLMAP's convention: the first pixel's centre at 0.5), or None to
            let COLMAP guess them from the image size.
        mapper: COLMAP's incremental mapper or its global one (GLOMAP's).
        refine_intrinsics: refine the focal length, principal point and extra parameters in the bundle
            adjustments (False: held at ``camera_params``).
        threads: threads of each stage.

    Returns:
        ``(reconstructions, times)``: pycolmap's ``{index: Reconstruction}`` and the seconds of
        ``extract_s``, ``match_s`` and ``map_s``.
    """
    import pycolmap

    db = work / "database.db"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    if camera_params is not None:
        reader.camera_params = camera_params
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = threads
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = threads
    t0 = time.perf_counter()
    pycolmap.extract_features(
        db,
        images,
        image_names=names,
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )
    t1 = time.perf_counter()
    pycolmap.match_exhaustive(db, matching_options=matching, device=pycolmap.Device.cpu)
    t2 = time.perf_counter()
    if mapper == "incremental":
        opts = pycolmap.IncrementalPipelineOptions()
        opts.num_threads = threads
        if not refine_intrinsics:
            opts.ba_refine_focal_length = False
            opts.ba_refine_principal_point = False
            opts.ba_refine_extra_params = False
        recs = pycolmap.incremental_mapping(db, images, work / "sparse", options=opts)
    else:
        opts = pycolmap.GlobalPipelineOptions()
        opts.num_threads = threads
        if not refine_intrinsics:
            ba = opts.mapper.bundle_adjustment
            ba.refine_focal_length = False
            ba.refine_principal_point = False
            ba.refine_extra_params = False
        recs = pycolmap.global_mapping(db, images, work / "sparse", options=opts)
    t3 = time.perf_counter()
    return recs, {"extract_s": t1 - t0, "match_s": t2 - t1, "map_s": t3 - t2}
