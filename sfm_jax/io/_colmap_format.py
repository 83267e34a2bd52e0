"""COLMAP's sparse-model files, text and binary, as raw tables (no conversion of conventions).

The format is COLMAP's (``doc/format.rst``; ``src/colmap/scene/reconstruction_io_text.cc`` and
``reconstruction_io_binary.cc``), little-endian for the binary files:

``cameras``
    text: ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS...``; binary: ``uint64`` count, then per camera ``uint32``
    id, ``int32`` model id, ``uint64`` width, ``uint64`` height, ``float64`` params.
``images``
    text: two lines per image, ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`` and ``X Y POINT3D_ID ...``
    (``-1``: no 3D point); binary: ``uint64`` count, then per image ``uint32`` id, ``float64`` qw, qx, qy,
    qz, tx, ty, tz, ``uint32`` camera id, the name (NUL-terminated), ``uint64`` number of 2D points, and
    per 2D point ``float64`` x, y and ``uint64`` point3D id (``2^64 - 1``: none).
``points3D``
    text: ``POINT3D_ID X Y Z R G B ERROR (IMAGE_ID POINT2D_IDX)...``; binary: ``uint64`` count, then per
    point ``uint64`` id, ``float64`` x, y, z, ``uint8`` r, g, b, ``float64`` error, ``uint64`` track
    length and per track element ``uint32`` image id, ``uint32`` point2D index.

The pose ``(q, t)`` is ``cam_from_world``: ``X_cam = R(q) X_world + t``. COLMAP 3.12 and later also write
``rigs`` and ``frames`` files; the poses in ``images`` are the composed camera poses, so these readers do
not need them.

Every reader raises one ``ValueError`` naming the file and the line (text) or record (binary) and what was
expected.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ._files import read_text

__all__ = ["COLMAP_MODEL_IDS", "COLMAP_NUM_PARAMS", "RawCameras", "RawImages", "RawPoints"]

#: COLMAP's model ids (``CameraModelId``) of the models sfm_jax implements.
COLMAP_MODEL_IDS = {
    "SIMPLE_PINHOLE": 0,
    "PINHOLE": 1,
    "SIMPLE_RADIAL": 2,
    "RADIAL": 3,
    "OPENCV": 4,
    "OPENCV_FISHEYE": 5,
}
COLMAP_NUM_PARAMS = {
    "SIMPLE_PINHOLE": 3,
    "PINHOLE": 4,
    "SIMPLE_RADIAL": 4,
    "RADIAL": 5,
    "OPENCV": 8,
    "OPENCV_FISHEYE": 8,
}
#: COLMAP's other models, by id (named in the error for a file that uses one).
_OTHER_MODELS = {
    6: "FULL_OPENCV",
    7: "FOV",
    8: "SIMPLE_RADIAL_FISHEYE",
    9: "RADIAL_FISHEYE",
    10: "THIN_PRISM_FISHEYE",
    11: "RAD_TAN_THIN_PRISM_FISHEYE",
    12: "SIMPLE_DIVISION",
    13: "DIVISION",
    14: "SIMPLE_FISHEYE",
    15: "FISHEYE",
    16: "EUCM",
    17: "EQUIRECTANGULAR",
}
_NAMES_BY_ID = {v: k for k, v in COLMAP_MODEL_IDS.items()}
_INVALID_3D = -1  # the text files' "no 3D point"; the binary's 2^64 - 1 read as int64


@dataclass
class RawCameras:
    """``cameras``: ids ``(K,)``, model names, sizes ``(K, 2)`` (width, height), params (one array each)."""

    ids: np.ndarray
    models: list[str]
    sizes: np.ndarray
    params: list[np.ndarray]
    where: list[str]  # the line / record of each camera, for messages


@dataclass
class RawImages:
    """``images``: ids, poses ``(C, 7)`` (qw qx qy qz tx ty tz), camera ids, names, 2D points per image."""

    ids: np.ndarray
    poses: np.ndarray
    camera_ids: np.ndarray
    names: list[str]
    xy: list[np.ndarray]  # (n_i, 2) each, COLMAP pixels
    point3d_ids: list[np.ndarray]  # (n_i,) int64 each, -1 for none
    where: list[str]


@dataclass
class RawPoints:
    """``points3D``: ids ``(P,)``, xyz ``(P, 3)``, colours ``(P, 3)`` uint8, errors, tracks."""

    ids: np.ndarray
    xyz: np.ndarray
    rgb: np.ndarray
    errors: np.ndarray
    track_images: list[np.ndarray]  # (m_j,) image ids
    track_index2d: list[np.ndarray]  # (m_j,) point2D indices
    where: list[str]


def _model_name(model_id: int, where: str) -> str:
    if model_id in _NAMES_BY_ID:
        return _NAMES_BY_ID[model_id]
    other = _OTHER_MODELS.get(model_id)
    what = (
        f"COLMAP's {other}, which sfm_jax does not implement" if other else f"an unknown model id {model_id}"
    )
    raise ValueError(f"{where}: expected one of the camera models {sorted(COLMAP_MODEL_IDS)}; got {what}")


def _check_model(name: str, where: str) -> str:
    if name not in COLMAP_MODEL_IDS:
        known = name in _OTHER_MODELS.values()
        what = f"{name} (a COLMAP model sfm_jax does not implement)" if known else repr(name)
        raise ValueError(f"{where}: expected one of the camera models {sorted(COLMAP_MODEL_IDS)}; got {what}")
    return name


def _finite(values, where, what):
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{where}: expected finite {what}; got {values}")


# --------------------------------------------------------------------------------------------------
# Text


def _data_lines(path: Path):
    """``(line number, tokens)`` of the lines that are not blank or comments."""
    for n, line in enumerate(read_text(path).splitlines(), 1):
        s = line.strip()
        if s and not s.startswith("#"):
            yield n, s.split()


def _int(tok: str, where: str, what: str) -> int:
    try:
        return int(tok)
    except ValueError:
        raise ValueError(f"{where}: expected an integer {what}; got {tok!r}") from None


def _floats(toks, where: str, what: str) -> list[float]:
    try:
        vals = [float(t) for t in toks]
    except ValueError:
        raise ValueError(f"{where}: expected numbers for {what}; got {' '.join(toks)!r}") from None
    _finite(vals, where, what)
    return vals


def read_cameras_text(path: Path) -> RawCameras:
    """Parse ``cameras.txt``."""
    ids, models, sizes, params, where = [], [], [], [], []
    for n, t in _data_lines(path):
        w = f"{path}:{n}"
        if len(t) < 4:
            raise ValueError(f"{w}: expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...'; got {' '.join(t)!r}")
        model = _check_model(t[1], w)
        k = COLMAP_NUM_PARAMS[model]
        if len(t) != 4 + k:
            raise ValueError(f"{w}: expected {k} parameters for {model}; got {len(t) - 4}")
        ids.append(_int(t[0], w, "CAMERA_ID"))
        sizes.append((_int(t[2], w, "WIDTH"), _int(t[3], w, "HEIGHT")))
        models.append(model)
        params.append(np.array(_floats(t[4:], w, f"the {model} parameters")))
        where.append(w)
    return RawCameras(
        np.array(ids, np.int64), models, np.array(sizes, np.int64).reshape(-1, 2), params, where
    )


def read_images_text(path: Path) -> RawImages:
    """Parse ``images.txt`` (two lines per image; the second may be empty)."""
    lines = read_text(path).splitlines()
    ids, poses, cams, names, xys, p3s, where = [], [], [], [], [], [], []
    n = 0
    while n < len(lines):
        s = lines[n].strip()
        n += 1
        if not s or s.startswith("#"):
            continue
        w = f"{path}:{n}"
        t = s.split(maxsplit=9)
        if len(t) != 10:
            raise ValueError(f"{w}: expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME'; got {s!r}")
        ids.append(_int(t[0], w, "IMAGE_ID"))
        poses.append(_floats(t[1:8], w, "the pose QW QX QY QZ TX TY TZ"))
        cams.append(_int(t[8], w, "CAMERA_ID"))
        names.append(t[9])
        where.append(w)
        # the 2D points: the next line (possibly empty; COLMAP writes it even for no points)
        pts = lines[n].split() if n < len(lines) else []
        w2 = f"{path}:{n + 1}"
        n += 1
        if len(pts) % 3:
            raise ValueError(
                f"{w2}: expected triples 'X Y POINT3D_ID' of image {ids[-1]}; got {len(pts)} values"
            )
        xy = np.array(_floats([v for i, v in enumerate(pts) if i % 3 != 2], w2, "the 2D points X Y"))
        p3 = np.array([_int(v, w2, "POINT3D_ID") for v in pts[2::3]], np.int64)
        xys.append(xy.reshape(-1, 2))
        p3s.append(p3)
    return RawImages(
        np.array(ids, np.int64),
        np.array(poses, float).reshape(-1, 7),
        np.array(cams, np.int64),
        names,
        xys,
        p3s,
        where,
    )


def read_points_text(path: Path) -> RawPoints:
    """Parse ``points3D.txt``."""
    ids, xyz, rgb, err, ti, tk, where = [], [], [], [], [], [], []
    for n, t in _data_lines(path):
        w = f"{path}:{n}"
        if len(t) < 8 or (len(t) - 8) % 2:
            raise ValueError(
                f"{w}: expected 'POINT3D_ID X Y Z R G B ERROR' and pairs 'IMAGE_ID POINT2D_IDX'; "
                f"got {len(t)} values"
            )
        ids.append(_int(t[0], w, "POINT3D_ID"))
        xyz.append(_floats(t[1:4], w, "X Y Z"))
        c = [_int(v, w, "colour R G B") for v in t[4:7]]
        if not all(0 <= v <= 255 for v in c):
            raise ValueError(f"{w}: expected colours R G B in [0, 255]; got {c}")
        rgb.append(c)
        err.append(_floats(t[7:8], w, "ERROR")[0])
        track = [_int(v, w, "track IMAGE_ID POINT2D_IDX") for v in t[8:]]
        ti.append(np.array(track[0::2], np.int64))
        tk.append(np.array(track[1::2], np.int64))
        where.append(w)
    return RawPoints(
        np.array(ids, np.int64),
        np.array(xyz, float).reshape(-1, 3),
        np.array(rgb, np.uint8).reshape(-1, 3),
        np.array(err, float),
        ti,
        tk,
        where,
    )


# --------------------------------------------------------------------------------------------------
# Binary


class _Cursor:
    """Little-endian reads from a byte string, each checked against the bytes left."""

    def __init__(self, path: Path):
        self.path = path
        self.data = path.read_bytes()
        self.pos = 0

    def take(self, n: int, where: str, what: str) -> memoryview:
        if n < 0 or self.pos + n > len(self.data):
            raise ValueError(
                f"{self.path}: {where}: expected {what} ({n} bytes at offset {self.pos}); the file ends at "
                f"byte {len(self.data)}"
            )
        out = memoryview(self.data)[self.pos : self.pos + n]
        self.pos += n
        return out

    def unpack(self, fmt: str, where: str, what: str):
        return struct.unpack("<" + fmt, self.take(struct.calcsize("<" + fmt), where, what))

    def count(self, size: int, where: str, what: str) -> int:
        """A ``uint64`` count of records of at least ``size`` bytes, checked against the bytes left."""
        (n,) = self.unpack("Q", where, f"the number of {what}")
        if n * size > len(self.data) - self.pos:
            raise ValueError(
                f"{self.path}: {where}: expected the {n} {what} announced ({n * size} bytes or more); only "
                f"{len(self.data) - self.pos} bytes follow"
            )
        return n

    def end(self):
        if self.pos != len(self.data):
            raise ValueError(
                f"{self.path}: expected the end of the file after the last record at byte {self.pos}; "
                f"{len(self.data) - self.pos} more bytes follow"
            )


def read_cameras_binary(path: Path) -> RawCameras:
    """Parse ``cameras.bin``."""
    cur = _Cursor(path)
    n = cur.count(24, "header", "cameras")
    ids, models, sizes, params, where = [], [], [], [], []
    for i in range(n):
        w = f"camera record {i}"
        cid, mid, width, height = cur.unpack("IiQQ", w, "CAMERA_ID, MODEL, WIDTH, HEIGHT")
        model = _model_name(mid, f"{path}: {w}")
        k = COLMAP_NUM_PARAMS[model]
        vals = list(cur.unpack(f"{k}d", w, f"{k} {model} parameters"))
        _finite(vals, f"{path}: {w}", f"the {model} parameters")
        ids.append(cid)
        models.append(model)
        sizes.append((width, height))
        params.append(np.array(vals))
        where.append(f"{path}: {w}")
    cur.end()
    return RawCameras(
        np.array(ids, np.int64), models, np.array(sizes, np.int64).reshape(-1, 2), params, where
    )


_P2D = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")])
_TRACK = np.dtype([("image", "<u4"), ("idx", "<u4")])


def read_images_binary(path: Path) -> RawImages:
    """Parse ``images.bin``."""
    cur = _Cursor(path)
    n = cur.count(73, "header", "images")
    ids, poses, cams, names, xys, p3s, where = [], [], [], [], [], [], []
    for i in range(n):
        w = f"image record {i}"
        vals = cur.unpack("I7dI", w, "IMAGE_ID, QW QX QY QZ TX TY TZ, CAMERA_ID")
        _finite(vals[1:8], f"{path}: {w}", "the pose QW QX QY QZ TX TY TZ")
        end = cur.data.find(b"\0", cur.pos)
        if end < 0:
            raise ValueError(f"{path}: {w}: expected a NUL-terminated image name; the file ends first")
        try:
            name = bytes(cur.take(end - cur.pos, w, "the name")).decode("utf-8")
        except UnicodeDecodeError:
            raise ValueError(f"{path}: {w}: expected a UTF-8 image name") from None
        cur.take(1, w, "the name's NUL")
        m = cur.count(24, w, "2D points")
        pts = np.frombuffer(cur.take(24 * m, w, f"{m} 2D points"), _P2D)
        xy = np.stack([pts["x"], pts["y"]], axis=-1).astype(float)
        if not np.all(np.isfinite(xy)):
            raise ValueError(f"{path}: {w}: expected finite 2D points")
        ids.append(vals[0])
        poses.append(vals[1:8])
        cams.append(vals[8])
        names.append(name)
        xys.append(xy.reshape(-1, 2))
        p3s.append(pts["id"].astype(np.int64))  # 2^64 - 1 reads as -1
        where.append(f"{path}: {w}")
    cur.end()
    return RawImages(
        np.array(ids, np.int64),
        np.array(poses, float).reshape(-1, 7),
        np.array(cams, np.int64),
        names,
        xys,
        p3s,
        where,
    )


def read_points_binary(path: Path) -> RawPoints:
    """Parse ``points3D.bin``."""
    cur = _Cursor(path)
    n = cur.count(43, "header", "points")
    ids, xyz, rgb, err, ti, tk, where = [], [], [], [], [], [], []
    for i in range(n):
        w = f"point record {i}"
        vals = cur.unpack("q3d3Bd", w, "POINT3D_ID, X Y Z, R G B, ERROR")
        _finite(vals[1:4], f"{path}: {w}", "X Y Z")
        m = cur.count(8, w, "track elements")
        tr = np.frombuffer(cur.take(8 * m, w, f"{m} track elements"), _TRACK)
        ids.append(vals[0])
        xyz.append(vals[1:4])
        rgb.append(vals[4:7])
        err.append(vals[7])
        ti.append(tr["image"].astype(np.int64))
        tk.append(tr["idx"].astype(np.int64))
        where.append(f"{path}: {w}")
    cur.end()
    return RawPoints(
        np.array(ids, np.int64),
        np.array(xyz, float).reshape(-1, 3),
        np.array(rgb, np.uint8).reshape(-1, 3),
        np.array(err, float),
        ti,
        tk,
        where,
    )


# --------------------------------------------------------------------------------------------------
# Writers (to bytes; the caller writes all files atomically)


def _g(x: float) -> str:
    return repr(float(x))


def cameras_text(cams: RawCameras) -> bytes:
    """``cameras.txt`` of ``cams``."""
    out = [
        "# Camera list with one line of data per camera:",
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
        f"# Number of cameras: {len(cams.ids)}",
    ]
    for cid, model, (w, h), p in zip(cams.ids, cams.models, cams.sizes, cams.params, strict=True):
        out.append(" ".join([str(int(cid)), model, str(int(w)), str(int(h)), *map(_g, p)]))
    return ("\n".join(out) + "\n").encode()


def images_text(imgs: RawImages) -> bytes:
    """``images.txt`` of ``imgs``."""
    out = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
        f"# Number of images: {len(imgs.ids)}",
    ]
    for i in range(len(imgs.ids)):
        out.append(
            " ".join(
                [str(int(imgs.ids[i])), *map(_g, imgs.poses[i]), str(int(imgs.camera_ids[i])), imgs.names[i]]
            )
        )
        xy, p3 = imgs.xy[i], imgs.point3d_ids[i]
        out.append(
            " ".join(
                f"{_g(x)} {_g(y)} {int(p)}" for x, y, p in zip(xy[:, 0], xy[:, 1], p3.tolist(), strict=True)
            )
        )
    return ("\n".join(out) + "\n").encode()


def points_text(pts: RawPoints) -> bytes:
    """``points3D.txt`` of ``pts``."""
    out = [
        "# 3D point list with one line of data per point:",
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
        f"# Number of points: {len(pts.ids)}",
    ]
    for j in range(len(pts.ids)):
        track = " ".join(
            f"{a} {b}"
            for a, b in zip(pts.track_images[j].tolist(), pts.track_index2d[j].tolist(), strict=True)
        )
        head = [
            str(int(pts.ids[j])),
            *map(_g, pts.xyz[j]),
            *(str(int(c)) for c in pts.rgb[j]),
            _g(pts.errors[j]),
        ]
        out.append(" ".join(head) + (" " + track if track else ""))
    return ("\n".join(out) + "\n").encode()


def cameras_binary(cams: RawCameras) -> bytes:
    """``cameras.bin`` of ``cams``."""
    parts = [struct.pack("<Q", len(cams.ids))]
    for cid, model, (w, h), p in zip(cams.ids, cams.models, cams.sizes, cams.params, strict=True):
        parts.append(struct.pack("<IiQQ", int(cid), COLMAP_MODEL_IDS[model], int(w), int(h)))
        parts.append(np.asarray(p, "<f8").tobytes())
    return b"".join(parts)


def images_binary(imgs: RawImages) -> bytes:
    """``images.bin`` of ``imgs``."""
    parts = [struct.pack("<Q", len(imgs.ids))]
    for i in range(len(imgs.ids)):
        parts.append(
            struct.pack("<I7dI", int(imgs.ids[i]), *map(float, imgs.poses[i]), int(imgs.camera_ids[i]))
        )
        parts.append(imgs.names[i].encode("utf-8") + b"\0")
        xy, p3 = imgs.xy[i], imgs.point3d_ids[i]
        rec = np.empty(len(xy), _P2D)
        rec["x"], rec["y"], rec["id"] = xy[:, 0], xy[:, 1], p3
        parts.append(struct.pack("<Q", len(xy)) + rec.tobytes())
    return b"".join(parts)


def points_binary(pts: RawPoints) -> bytes:
    """``points3D.bin`` of ``pts``."""
    parts = [struct.pack("<Q", len(pts.ids))]
    for j in range(len(pts.ids)):
        parts.append(
            struct.pack(
                "<q3d3Bd",
                int(pts.ids[j]),
                *map(float, pts.xyz[j]),
                *map(int, pts.rgb[j]),
                float(pts.errors[j]),
            )
        )
        tr = np.empty(len(pts.track_images[j]), _TRACK)
        tr["image"], tr["idx"] = pts.track_images[j], pts.track_index2d[j]
        parts.append(struct.pack("<Q", len(tr)) + tr.tobytes())
    return b"".join(parts)
