"""``transforms.json`` for view synthesis (nerfstudio, instant-ngp, Gaussian splatting trainers).

The file (nerfstudio's data format, read by instant-ngp too) holds the intrinsics and, per image, a
``file_path`` and a 4 x 4 ``transform_matrix``: the **camera-to-world** transform with the camera axes of
OpenGL / Blender, x right, **y up, z backwards** (the camera looks down -z). The package's (and COLMAP's)
camera axes are x right, y down, z forwards, so with ``R``, ``t`` a camera's rotation (rows: its axes) and
centre,

``transform_matrix = [[R^T D, t], [0, 1]]`` with ``D = diag(1, -1, -1)``:

its columns are the camera's right, up and backward directions and its centre, in world coordinates. The
world frame is the model's (no re-centring, re-scaling or axis swap; nerfstudio's own COLMAP import swaps
the world's axes, its data parser re-centres and scales on loading anyway).

Intrinsics are written in COLMAP's pixel convention (the centre of the first pixel at (0.5, 0.5), which is
how nerfstudio and instant-ngp cast rays through ``pixel + 0.5``): ``cx = cx_package + 0.5``. The
camera model is ``"OPENCV"`` (``fl_x, fl_y, cx, cy, k1, k2, p1, p2``; the pinhole and radial models are
special cases of it) or ``"OPENCV_FISHEYE"`` (``k1 .. k4``). Shared intrinsics go at the top level,
per-image ones in each frame. With points, a PLY point cloud (``ply_file_path``, binary-free ASCII with
the points' colours) seeds Gaussian splatting.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ._files import atomic_write_files

if TYPE_CHECKING:
    from ..bundle._problem import BundleProblem
    from ._colmap import ColmapModel

__all__ = ["save_transforms_json", "OPENGL_FROM_CAMERA"]

OPENGL_FROM_CAMERA = np.diag([1.0, -1.0, -1.0])
"""``D``: OpenGL camera coordinates are ``D`` times the package's (y and z flipped)."""


def _opencv_params(model: str, names: tuple[str, ...], k: np.ndarray) -> dict[str, float]:
    v = dict(zip(names, (float(x) for x in k), strict=True))
    fx = v.get("fx", v.get("f"))
    fy = v.get("fy", v.get("f"))
    out = {"fl_x": fx, "fl_y": fy, "cx": v["cx"] + 0.5, "cy": v["cy"] + 0.5}
    if model == "OPENCV_FISHEYE":
        out.update({n: v[n] for n in ("k1", "k2", "k3", "k4")})
    else:
        out.update({"k1": v.get("k1", v.get("k", 0.0)), "k2": v.get("k2", 0.0)})
        out.update({"p1": v.get("p1", 0.0), "p2": v.get("p2", 0.0)})
    return out


def save_transforms_json(
    path: str | os.PathLike[str],
    model: ColmapModel | BundleProblem,
    *,
    image_dir: str = "images",
    ply_file: str | None = "sparse_pc.ply",
) -> Path:
    """Write a model's cameras as a nerfstudio / instant-ngp ``transforms.json`` (module docstring).

    Args:
        path: the JSON file to write (its directory is the dataset's root).
        model: a :class:`~sfm_jax.io.ColmapModel` (image names and sizes from it) or a ``BundleProblem``
            (names ``image_000001.png``, ...; sizes twice the principal point: ``ColmapModel.from_problem``).
            Its camera model: one of COLMAP's (``sfm_jax.intrinsics``) or ``pinhole``,
            ``pinhole_fxfy``, ``radial``.
        image_dir: the images' folder, relative to the JSON file (``file_path = image_dir/name``).
        ply_file: also write the points (with their colours) as this PLY file beside the JSON and name it
            in ``ply_file_path``; None writes no points.

    Returns:
        ``path``. The JSON and the PLY are written together (no partial output on failure).
    """
    from ..bundle._problem import BundleProblem
    from ..intrinsics import get_model
    from ._colmap import ColmapModel, _colmap_model_name

    if isinstance(model, BundleProblem):
        model = ColmapModel.from_problem(model)
    if not isinstance(model, ColmapModel):
        raise ValueError(
            f"`save_transforms_json(model=...)` must be a ColmapModel or a BundleProblem; got "
            f"{type(model).__name__}"
        )
    problem = model.problem
    colmap = _colmap_model_name(problem.camera_model)
    kind = "OPENCV_FISHEYE" if colmap == "OPENCV_FISHEYE" else "OPENCV"
    names = get_model(problem.camera_model).names
    K = np.asarray(problem.per_camera_intrinsics(), float)
    R = np.asarray(problem.rotations, float)
    t = np.asarray(problem.positions, float)
    sizes = np.asarray(model.image_sizes, np.int64)
    frames = []
    for i in range(problem.num_cameras):
        M = np.eye(4)
        M[:3, :3] = R[i].T @ OPENGL_FROM_CAMERA
        M[:3, 3] = t[i]
        frame: dict = {
            "file_path": f"{image_dir}/{model.image_names[i]}" if image_dir else model.image_names[i]
        }
        frame["transform_matrix"] = M.tolist()
        frame["colmap_im_id"] = int(model.image_ids[i])
        if not problem.shared_intrinsics:
            frame.update(_opencv_params(colmap, names, K[i]))
            frame.update({"w": int(sizes[i, 0]), "h": int(sizes[i, 1])})
        frames.append(frame)
    doc: dict = {"camera_model": kind}
    if problem.shared_intrinsics:
        p = _opencv_params(colmap, names, K[0])
        w, h = int(sizes[0, 0]), int(sizes[0, 1])
        doc.update({"w": w, "h": h, **p})
        doc["camera_angle_x"] = 2.0 * math.atan(w / (2.0 * p["fl_x"]))  # instant-ngp's
        doc["camera_angle_y"] = 2.0 * math.atan(h / (2.0 * p["fl_y"]))
    doc["frames"] = frames
    path = Path(path)
    files: dict[Path, bytes] = {}
    if ply_file is not None:
        doc["ply_file_path"] = ply_file
        X = np.asarray(problem.points, float)
        rgb = np.asarray(model.point_colors, np.uint8).reshape(-1, 3)
        head = [
            "ply",
            "format ascii 1.0",
            f"element vertex {len(X)}",
            "property double x",
            "property double y",
            "property double z",
            "property uchar red",
            "property uchar green",
            "property uchar blue",
            "end_header",
        ]
        body = [
            f"{x!r} {y!r} {z!r} {r} {g} {b}"
            for (x, y, z), (r, g, b) in zip(X.tolist(), rgb.tolist(), strict=True)
        ]
        files[path.parent / ply_file] = ("\n".join(head + body) + "\n").encode()
    files[path] = (json.dumps(doc, indent=2) + "\n").encode()
    atomic_write_files(files)
    return path
