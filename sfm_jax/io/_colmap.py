"""COLMAP sparse models in and out: :class:`ColmapModel`, :func:`load_colmap`, :func:`save_colmap`.

A COLMAP model (``cameras``, ``images``, ``points3D``, text or binary: ``sfm_jax.io._colmap_format``)
becomes a :class:`sfm_jax.bundle.BundleProblem` plus what the problem does not hold (ids, names, image
sizes, colours, the 2D points without a 3D point), and back.

Conventions, exactly converted both ways:

* **Poses.** COLMAP's ``cam_from_world`` ``(q, t)`` is the package's camera: ``rotations[c] = R(q)``
  (rows: the camera axes, x right, y down, z the viewing direction; COLMAP's and the package's camera
  frames are the same) and ``translations[c] = t``, so ``X_c = R s + T`` in both.
* **Pixels.** COLMAP puts the centre of the first pixel at (0.5, 0.5), the package at (0, 0): observed
  points and the principal point ``cx, cy`` are shifted by -0.5 on reading and +0.5 on writing. Every
  COLMAP camera model is ``pixel = K(distort(X/Z, Y/Z))`` with the principal point added last, so the shift
  changes no residual.
* **Cameras.** ``problem.camera_model`` is the COLMAP model's name (``"OPENCV"``, ...; see
  :mod:`sfm_jax.intrinsics`), one for the whole model. One COLMAP camera shared by all images gives
  shared intrinsics ``(K,)``; otherwise the intrinsics are per image ``(C, K)``, each image holding its
  COLMAP camera's parameters. On writing, images with the same camera id and equal intrinsics share one
  camera again; an image whose intrinsics have drifted from its camera's other images (after a per-image
  adjustment) gets a camera of its own, with a new id above the existing ones.
* **Ids.** Image, camera and point ids, image names and the order of each image's 2D points are kept, so
  a load / save round trip gives the same ids and indices. A ``BundleProblem`` saved without a
  ``ColmapModel`` gets ids 1, 2, ... and names ``image_000001.png``, ...
* ``rigs`` and ``frames`` files (COLMAP 3.12 and later) are not read (the poses in ``images`` are the
  composed ones) and not written: COLMAP then builds one trivial rig per camera and one frame per image.
  Stale ``rigs`` / ``frames`` files of the format written are removed from the output directory, since
  they would describe another model.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import equinox as eqx
import numpy as np

from .._checks import warn_float32_once
from . import _colmap_format as fmt
from ._files import atomic_write_files, file_errors

if TYPE_CHECKING:
    from ..bundle._problem import BundleProblem

__all__ = ["ColmapModel", "load_colmap", "save_colmap", "PACKAGE_TO_COLMAP", "mean_reprojection_error"]

#: The package's own models written as COLMAP models (same formula and parameter order).
PACKAGE_TO_COLMAP = {"pinhole": "SIMPLE_PINHOLE", "pinhole_fxfy": "PINHOLE", "radial": "RADIAL"}


class ColmapModel(eqx.Module):
    """A COLMAP sparse model: a bundle-adjustment problem plus COLMAP's ids, names, sizes and colours.

    ``C`` images (registered, in file order), ``P`` points, ``N`` observations (image-major, in each
    image's 2D-point order), ``M`` 2D points without a 3D point. Pixels in the package convention (0-based
    pixel centres; COLMAP's minus 0.5).
    """

    problem: BundleProblem
    """The cameras, intrinsics, points and observations; ``camera_model`` is the COLMAP model's name."""
    image_names: tuple[str, ...] = eqx.field(static=True)
    """``C`` image names (file names relative to COLMAP's image folder)."""
    image_ids: np.ndarray
    """``(C,)`` int64: COLMAP's image ids."""
    camera_ids: np.ndarray
    """``(C,)`` int64: each image's COLMAP camera id."""
    image_sizes: np.ndarray
    """``(C, 2)`` int64: each image's (width, height) in pixels (its camera's)."""
    point_ids: np.ndarray
    """``(P,)`` int64: COLMAP's 3D point ids."""
    point_colors: np.ndarray
    """``(P, 3)`` uint8: the points' RGB colours."""
    point_errors: np.ndarray
    """``(P,)`` float64: COLMAP's per-point mean reprojection error (pixels) as read."""
    observation_index2d: np.ndarray
    """``(N,)`` int64: each observation's index among its image's 2D points (COLMAP's POINT2D_IDX)."""
    untriangulated: np.ndarray
    """``(M, 2)`` float64: the 2D points (pixels) that have no 3D point."""
    untriangulated_image: np.ndarray
    """``(M,)`` int64: the image (index in ``[0, C)``) of each."""
    untriangulated_index2d: np.ndarray
    """``(M,)`` int64: the index of each among its image's 2D points."""

    @property
    def num_images(self) -> int:
        """C."""
        return len(self.image_names)

    def mean_reprojection_error(self) -> float:
        """COLMAP's mean reprojection error (pixels) of :attr:`problem` (:func:`mean_reprojection_error`)."""
        return mean_reprojection_error(self.problem)

    @classmethod
    def from_problem(
        cls,
        problem: BundleProblem,
        *,
        image_names: tuple[str, ...] | list[str] | None = None,
        image_sizes=None,
    ) -> ColmapModel:
        """A model of a bare ``BundleProblem``: ids 1, 2, ...; one camera if shared, else one per image.

        Args:
            problem: a problem whose camera model is a COLMAP model or one of :data:`PACKAGE_TO_COLMAP`.
            image_names: ``C`` names (default ``image_000001.png``, ...).
            image_sizes: ``(C, 2)`` or ``(2,)`` (width, height); default twice the principal point (COLMAP's
                pixel convention), rounded.
        """
        _colmap_model_name(problem.camera_model)  # a model COLMAP has, or a ValueError
        from ..intrinsics import get_model

        names = get_model(problem.camera_model).names
        C, P, N = problem.num_cameras, problem.num_points, problem.num_observations
        if image_names is None:
            image_names = tuple(f"image_{i + 1:06d}.png" for i in range(C))
        image_names = tuple(str(n) for n in image_names)
        if len(image_names) != C:
            raise ValueError(
                f"`ColmapModel.from_problem(image_names=...)` must have {C} entries (one per camera); got "
                f"{len(image_names)}"
            )
        K = np.asarray(problem.per_camera_intrinsics(), float)
        if image_sizes is None:
            sizes = np.stack(
                [2.0 * (K[:, names.index("cx")] + 0.5), 2.0 * (K[:, names.index("cy")] + 0.5)], -1
            )
            sizes = np.maximum(np.rint(sizes), 1).astype(np.int64)
        else:
            sizes = np.broadcast_to(np.asarray(image_sizes, np.int64), (C, 2)).copy()
        cam = np.asarray(problem.camera_index, np.int64)
        return cls(
            problem=problem,
            image_names=image_names,
            image_ids=np.arange(1, C + 1, dtype=np.int64),
            camera_ids=np.ones(C, np.int64)
            if problem.shared_intrinsics
            else np.arange(1, C + 1, dtype=np.int64),
            image_sizes=sizes,
            point_ids=np.arange(1, P + 1, dtype=np.int64),
            point_colors=np.zeros((P, 3), np.uint8),
            point_errors=np.full(P, -1.0),
            observation_index2d=_rank_within(cam, np.arange(N)),
            untriangulated=np.zeros((0, 2)),
            untriangulated_image=np.zeros(0, np.int64),
            untriangulated_index2d=np.zeros(0, np.int64),
        )


def _colmap_model_name(name: str) -> str:
    name = PACKAGE_TO_COLMAP.get(name, name)
    if name not in fmt.COLMAP_MODEL_IDS:
        raise ValueError(
            f"`save_colmap(model=...)` must use a COLMAP camera model {sorted(fmt.COLMAP_MODEL_IDS)} or "
            f"one of {sorted(PACKAGE_TO_COLMAP)}; got camera_model={name!r}"
        )
    return name


def _rank_within(group: np.ndarray, key: np.ndarray) -> np.ndarray:
    """For each entry, its rank by ``key`` among the entries of the same ``group``."""
    order = np.lexsort((key, group))
    g = group[order]
    start = np.r_[0, np.flatnonzero(np.diff(g)) + 1] if len(g) else np.zeros(0, np.int64)
    first = np.repeat(start, np.diff(np.r_[start, len(g)]))
    rank = np.empty(len(group), np.int64)
    rank[order] = np.arange(len(g)) - first
    return rank


# --------------------------------------------------------------------------------------------------
# Rotations


def rotation_from_quaternion(q: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` rotation matrices of quaternions ``(..., 4)`` ``(w, x, y, z)`` (normalized first)."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def quaternion_from_rotation(R: np.ndarray) -> np.ndarray:
    """``(C, 4)`` unit quaternions ``(w, x, y, z)``, ``w >= 0``, of rotations ``(C, 3, 3)`` (Shepperd)."""
    R = np.asarray(R, float).reshape(-1, 3, 3)
    q = np.empty((len(R), 4))
    tr = np.trace(R, axis1=1, axis2=2)
    diag = np.diagonal(R, axis1=1, axis2=2)
    case = np.argmax(np.concatenate([tr[:, None], diag], axis=1), axis=1)
    for n, (M, k) in enumerate(zip(R, case, strict=True)):
        if k == 0:
            s = 2.0 * np.sqrt(max(1.0 + tr[n], 0.0))
            q[n] = [0.25 * s, (M[2, 1] - M[1, 2]) / s, (M[0, 2] - M[2, 0]) / s, (M[1, 0] - M[0, 1]) / s]
        else:
            i = k - 1
            j, m = (i + 1) % 3, (i + 2) % 3
            s = 2.0 * np.sqrt(max(1.0 + M[i, i] - M[j, j] - M[m, m], 0.0))
            v = np.empty(4)
            v[0] = (M[m, j] - M[j, m]) / s
            v[1 + i] = 0.25 * s
            v[1 + j] = (M[j, i] + M[i, j]) / s
            v[1 + m] = (M[m, i] + M[i, m]) / s
            q[n] = v
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


# --------------------------------------------------------------------------------------------------
# Reading


def _files(path: Path) -> tuple[str, dict[str, Path]]:
    names = ("cameras", "images", "points3D")
    for ext in ("bin", "txt"):
        found = {n: path / f"{n}.{ext}" for n in names}
        if found["cameras"].exists():
            missing = [str(p) for p in found.values() if not p.is_file()]
            if missing:
                raise ValueError(f"{missing[0]}: expected this file of the COLMAP model; it is missing")
            return ext, found
    raise ValueError(
        f"{path}: expected a COLMAP sparse model (cameras, images and points3D as .bin or .txt); found none"
    )


@file_errors
def load_colmap(path: str | os.PathLike[str]) -> ColmapModel:
    """Read a COLMAP sparse model (a directory of ``cameras``, ``images``, ``points3D``; binary or text).

    Binary files are read when ``cameras.bin`` exists (as COLMAP does), else the text files. Conventions
    (poses, the 0.5-pixel shift, shared or per-image intrinsics): see the module docstring and
    docs/colmap.md.

    Args:
        path: the model's directory (e.g. COLMAP's ``sparse/0``).

    Returns:
        A :class:`ColmapModel`.

    Raises:
        FileNotFoundError: the directory does not exist.
        ValueError: one line naming the file, the line (text) or record (binary) and what was expected:
            malformed or truncated records, non-finite values, a camera model sfm_jax does not implement,
            cameras of different models, an image naming a missing camera, a track element naming a missing
            image or 2D point, or a 2D point and a track that disagree.
    """
    from ..bundle._problem import BundleProblem

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such directory")
    if not path.is_dir():
        raise ValueError(f"{path}: expected a directory holding a COLMAP sparse model; got a file")
    ext, files = _files(path)
    if ext == "bin":
        cams = fmt.read_cameras_binary(files["cameras"])
        imgs = fmt.read_images_binary(files["images"])
        pts = fmt.read_points_binary(files["points3D"])
    else:
        cams = fmt.read_cameras_text(files["cameras"])
        imgs = fmt.read_images_text(files["images"])
        pts = fmt.read_points_text(files["points3D"])
    # cameras: unique ids, one model
    cam_row: dict[int, int] = {}
    for j, cid in enumerate(cams.ids.tolist()):
        if cid in cam_row:
            raise ValueError(f"{cams.where[j]}: expected unique camera ids; camera {cid} appears twice")
        cam_row[cid] = j
        if cams.models[j] != cams.models[0]:
            raise ValueError(
                f"{cams.where[j]}: expected one camera model for all cameras (a BundleProblem has one); "
                f"camera {cid} is {cams.models[j]}, camera {int(cams.ids[0])} is {cams.models[0]}"
            )
    # images: unique ids, known cameras, unit-able quaternions
    img_row: dict[int, int] = {}
    for i, iid in enumerate(imgs.ids.tolist()):
        if iid in img_row:
            raise ValueError(f"{imgs.where[i]}: expected unique image ids; image {iid} appears twice")
        img_row[iid] = i
        if int(imgs.camera_ids[i]) not in cam_row:
            raise ValueError(
                f"{imgs.where[i]}: expected a camera of {files['cameras']}; got camera id "
                f"{imgs.camera_ids[i]}"
            )
        if not np.linalg.norm(imgs.poses[i, :4]) > 1e-12:
            raise ValueError(
                f"{imgs.where[i]}: expected a nonzero quaternion QW QX QY QZ; got {imgs.poses[i, :4]}"
            )
    C = len(imgs.ids)
    model_name = cams.models[0] if len(cams.ids) else "SIMPLE_PINHOLE"
    if C == 0:
        raise ValueError(f"{files['images']}: expected at least one image; got none")
    # points: unique ids; tracks against the images' 2D points
    claimed = [np.full(len(p), -1, np.int64) for p in imgs.point3d_ids]
    seen: set[int] = set()
    obs_img, obs_pt, obs_k = [], [], []
    for j, pid in enumerate(pts.ids.tolist()):
        if pid in seen:
            raise ValueError(f"{pts.where[j]}: expected unique point ids; point {pid} appears twice")
        seen.add(pid)
        for iid, k in zip(pts.track_images[j].tolist(), pts.track_index2d[j].tolist(), strict=True):
            i = img_row.get(iid)
            if i is None:
                raise ValueError(
                    f"{pts.where[j]}: point {pid}'s track names image {iid}, which is not in "
                    f"{files['images']}"
                )
            if not 0 <= k < len(claimed[i]):
                raise ValueError(
                    f"{pts.where[j]}: point {pid}'s track names 2D point {k} of image {iid}, which has "
                    f"{len(claimed[i])} 2D points"
                )
            if claimed[i][k] != -1 or imgs.point3d_ids[i][k] != pid:
                raise ValueError(
                    f"{pts.where[j]}: point {pid}'s track names 2D point {k} of image {iid}, which "
                    f"{files['images']} gives to point {int(imgs.point3d_ids[i][k])}"
                )
            claimed[i][k] = j
            obs_img.append(i)
            obs_pt.append(j)
            obs_k.append(k)
    for i in range(C):
        bad = np.flatnonzero((imgs.point3d_ids[i] != -1) & (claimed[i] == -1))
        if len(bad):
            k = int(bad[0])
            raise ValueError(
                f"{imgs.where[i]}: 2D point {k} of image {int(imgs.ids[i])} names point "
                f"{int(imgs.point3d_ids[i][k])}, whose track in {files['points3D']} does not include it"
            )
    obs_img_a, obs_pt_a, obs_k_a = (np.array(a, np.int64) for a in (obs_img, obs_pt, obs_k))
    order = np.lexsort((obs_k_a, obs_img_a))
    obs_img_a, obs_pt_a, obs_k_a = obs_img_a[order], obs_pt_a[order], obs_k_a[order]
    xy = np.array([imgs.xy[i][k] for i, k in zip(obs_img_a.tolist(), obs_k_a.tolist(), strict=True)]).reshape(
        -1, 2
    )
    un_img = np.concatenate([np.full(int(np.sum(c == -1)), i, np.int64) for i, c in enumerate(claimed)])
    un_k = np.concatenate([np.flatnonzero(c == -1) for c in claimed]).astype(np.int64)
    un_xy = np.array([imgs.xy[i][k] for i, k in zip(un_img.tolist(), un_k.tolist(), strict=True)]).reshape(
        -1, 2
    )
    # intrinsics in the package's pixel convention
    from ..intrinsics import get_model

    names = get_model(model_name).names
    shift = np.array([0.5 if n in ("cx", "cy") else 0.0 for n in names])
    rows = np.array([cam_row[int(c)] for c in imgs.camera_ids], np.int64)
    K = np.stack([cams.params[r] for r in rows]) - shift[None]
    shared = len(set(imgs.camera_ids.tolist())) == 1
    warn_float32_once(f"load_colmap({str(path)!r})")
    import jax.numpy as jnp

    problem = BundleProblem(
        observations=jnp.asarray(xy - 0.5),
        camera_index=jnp.asarray(obs_img_a, jnp.int32),
        point_index=jnp.asarray(obs_pt_a, jnp.int32),
        rotations=jnp.asarray(rotation_from_quaternion(imgs.poses[:, :4])),
        translations=jnp.asarray(imgs.poses[:, 4:7]),
        intrinsics=jnp.asarray(K[0] if shared else K),
        points=jnp.asarray(pts.xyz),
        camera_model=model_name,
    )
    return ColmapModel(
        problem=problem,
        image_names=tuple(imgs.names),
        image_ids=imgs.ids,
        camera_ids=imgs.camera_ids,
        image_sizes=cams.sizes[rows] if len(rows) else np.zeros((0, 2), np.int64),
        point_ids=pts.ids,
        point_colors=pts.rgb,
        point_errors=pts.errors,
        observation_index2d=obs_k_a,
        untriangulated=un_xy - 0.5,
        untriangulated_image=un_img,
        untriangulated_index2d=un_k,
    )


# --------------------------------------------------------------------------------------------------
# Writing


def mean_reprojection_error(problem: BundleProblem) -> float:
    """COLMAP's mean reprojection error: the mean over points of each point's mean error norm (pixels).

    Points without observations are left out (COLMAP's ``Point3D.error`` and
    ``Reconstruction::ComputeMeanReprojectionError``); 0 when no point is observed, as in COLMAP.
    """
    from ..bundle._problem import reprojection_errors

    observed = _point_errors(problem, reprojection_errors)[1]
    return float(np.mean(observed)) if len(observed) else 0.0  # COLMAP's value without observations


def _point_errors(problem, reprojection_errors):
    e, _ = reprojection_errors(problem)
    norm = np.linalg.norm(np.asarray(e, float), axis=1)
    pt = np.asarray(problem.point_index, np.int64)
    P = problem.num_points
    count = np.bincount(pt, minlength=P)
    total = np.bincount(pt, weights=norm, minlength=P)
    per_point = np.where(count > 0, total / np.maximum(count, 1), -1.0)
    return per_point, per_point[count > 0]


def save_colmap(
    path: str | os.PathLike[str], model: ColmapModel | BundleProblem, *, binary: bool = True
) -> Path:
    """Write a COLMAP sparse model: ``cameras``, ``images``, ``points3D`` (``.bin`` or ``.txt``) in ``path``.

    The three files are written together: everything is encoded in memory first, then written to
    temporary files that replace the targets only once all are written (a failure leaves no partial
    output). Conventions: the module docstring (and docs/colmap.md). Each point's ERROR is its mean
    reprojection error in ``model``'s geometry.

    Args:
        path: the output directory (created if needed).
        model: a :class:`ColmapModel` (e.g. ``load_colmap`` output with an adjusted ``problem``:
            ``eqx.tree_at(lambda m: m.problem, model, result.problem)``) or a ``BundleProblem``
            (:meth:`ColmapModel.from_problem` defaults).
        binary: binary (default) or text files.

    Returns:
        ``path``.
    """
    from ..bundle._problem import BundleProblem, check_problem, reprojection_errors

    if isinstance(model, BundleProblem):
        model = ColmapModel.from_problem(model)
    if not isinstance(model, ColmapModel):
        raise ValueError(
            f"`save_colmap(model=...)` must be a ColmapModel or a BundleProblem; got {type(model).__name__}"
        )
    problem = check_problem(model.problem, "save_colmap")
    name = _colmap_model_name(problem.camera_model)
    from ..intrinsics import get_model

    names = get_model(problem.camera_model).names
    C, P, N = problem.num_cameras, problem.num_points, problem.num_observations
    if len(model.image_names) != C:
        raise ValueError(
            f"`save_colmap(model.image_names=...)` must have {C} entries; got {len(model.image_names)}"
        )
    if any(("\n" in s or "\0" in s or s != s.strip() or not s) for s in model.image_names):
        raise ValueError(
            "`save_colmap(model.image_names=...)` must be non-empty names without newlines, NULs or "
            "surrounding spaces"
        )
    cam = np.asarray(problem.camera_index, np.int64)
    pt = np.asarray(problem.point_index, np.int64)
    obs = np.asarray(problem.observations, float) + 0.5
    # cameras: group the images by camera id and intrinsics
    shift = np.array([0.5 if n in ("cx", "cy") else 0.0 for n in names])
    K = np.asarray(problem.per_camera_intrinsics(), float) + shift[None]
    ids_in = np.asarray(model.camera_ids, np.int64)
    if len(ids_in) != C:  # a problem with other cameras than the model's: one camera per image
        ids_in = np.arange(1, C + 1, dtype=np.int64)
    sizes = np.asarray(model.image_sizes, np.int64).reshape(-1, 2)
    if len(sizes) != C:
        raise ValueError(f"`save_colmap(model.image_sizes=...)` must have shape ({C}, 2); got {sizes.shape}")
    if problem.shared_intrinsics:
        ids_in = np.full(C, ids_in[0] if len(ids_in) else 1, np.int64)
    next_id = int(ids_in.max()) + 1 if C else 1
    cam_ids = np.empty(C, np.int64)
    cam_params: dict[int, np.ndarray] = {}
    cam_size: dict[int, np.ndarray] = {}
    by_id: dict[int, list[int]] = {}  # an input camera id -> the ids written for its images
    for i in range(C):
        written = by_id.setdefault(int(ids_in[i]), [])
        match = next((c for c in written if np.array_equal(cam_params[c], K[i])), None)
        if match is None:  # the first intrinsics of an id keep it; drifted ones get new ids
            match = int(ids_in[i]) if not written else next_id
            next_id += bool(written)
            written.append(match)
            cam_params[match] = K[i]
            cam_size[match] = sizes[i]
        cam_ids[i] = match
    cams = fmt.RawCameras(
        np.array(list(cam_params), np.int64),
        [name] * len(cam_params),
        np.array([cam_size[c] for c in cam_params], np.int64).reshape(-1, 2),
        list(cam_params.values()),
        [],
    )
    # 2D points per image: observations and untriangulated points, in their stored order when they fit
    idx2d = np.asarray(model.observation_index2d, np.int64)
    point_ids = np.asarray(model.point_ids, np.int64)
    if len(idx2d) != N:
        idx2d = np.arange(N, dtype=np.int64)
    if len(point_ids) != P:
        point_ids = np.arange(1, P + 1, dtype=np.int64)
    colors = np.asarray(model.point_colors, np.uint8)
    if colors.shape != (P, 3):
        colors = np.zeros((P, 3), np.uint8)
    un_img = np.asarray(model.untriangulated_image, np.int64)
    un_k = np.asarray(model.untriangulated_index2d, np.int64)
    un_xy = np.asarray(model.untriangulated, float).reshape(-1, 2) + 0.5
    all_img = np.concatenate([cam, un_img])
    all_key = np.concatenate([idx2d, un_k])
    k_new = _rank_within(all_img, all_key)  # consecutive 0..n-1 per image (the stored indices if valid)
    all_xy = np.concatenate([obs, un_xy])
    all_p3 = np.concatenate([point_ids[pt], np.full(len(un_img), -1, np.int64)])
    counts = np.bincount(all_img, minlength=C)
    xy_lists = [np.zeros((n, 2)) for n in counts]
    p3_lists = [np.zeros(n, np.int64) for n in counts]
    for i, k, xy, p3 in zip(all_img.tolist(), k_new.tolist(), all_xy, all_p3.tolist(), strict=True):
        xy_lists[i][k] = xy
        p3_lists[i][k] = p3
    R = np.asarray(problem.rotations, float)
    poses = np.concatenate([quaternion_from_rotation(R), np.asarray(problem.translations, float)], axis=1)
    image_ids = np.asarray(model.image_ids, np.int64)
    if len(image_ids) != C:
        image_ids = np.arange(1, C + 1, dtype=np.int64)
    imgs = fmt.RawImages(image_ids, poses, cam_ids, list(model.image_names), xy_lists, p3_lists, [])
    # points: tracks in observation order
    per_point, _ = _point_errors(problem, reprojection_errors)
    order = np.argsort(pt, kind="stable")
    bounds = np.r_[0, np.cumsum(np.bincount(pt, minlength=P))]
    ti = [image_ids[cam[order[bounds[j] : bounds[j + 1]]]] for j in range(P)]
    tk = [k_new[:N][order[bounds[j] : bounds[j + 1]]] for j in range(P)]
    pts = fmt.RawPoints(point_ids, np.asarray(problem.points, float), colors, per_point, ti, tk, [])
    path = Path(path)
    if binary:
        data = {
            path / "cameras.bin": fmt.cameras_binary(cams),
            path / "images.bin": fmt.images_binary(imgs),
            path / "points3D.bin": fmt.points_binary(pts),
        }
    else:
        data = {
            path / "cameras.txt": fmt.cameras_text(cams),
            path / "images.txt": fmt.images_text(imgs),
            path / "points3D.txt": fmt.points_text(pts),
        }
    atomic_write_files(data)
    ext = "bin" if binary else "txt"
    for stale in ("rigs", "frames"):
        p = path / f"{stale}.{ext}"
        if p.is_file():
            p.unlink()
    return path
