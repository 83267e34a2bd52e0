"""Shared test helpers: compare reconstructions with ground truth up to the gauge and the mirror.

The gauge of an affine / perspective reconstruction is a similarity of the world (rotation, translation
and scale); on top of it the mirror pair (Hu & Ahuja 1994) is an exact ambiguity for affine data.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

import sfm_jax as sj


def similarity_align(src, dst):
    """Umeyama: ``(c, R, t)`` minimising ``sum |dst_p - (c R src_p + t)|^2`` (R a rotation).

    ``src``, ``dst``: ``(P, 3)``. Returns ``(c, R (3, 3), t (3,))``.
    """
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    U, s, Vt = np.linalg.svd(b.T @ a)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.diag([1.0, 1.0, d])
    R = U @ D @ Vt
    var = np.sum(a * a)
    c = np.sum(s * np.diag(D)) / var if var > 0 else 1.0
    t = md - c * R @ ms
    return c, R, t


def gauge_errors(rec, rotations, positions, points, *, check_positions=True):
    """Max abs errors of a reconstruction against the truth after the best similarity of the world.

    The similarity is fitted on the points (Umeyama) and then applied to the cameras. Returns a dict
    with ``points`` (relative to the object's size), ``rotations`` and ``positions`` (relative to the
    largest camera distance), all after alignment.
    """
    pts_r = np.asarray(rec.points, float)
    pts_t = np.asarray(points, float)
    c, R, t = similarity_align(pts_r, pts_t)
    size = np.max(np.linalg.norm(pts_t - pts_t.mean(0), axis=1))
    e_pts = np.max(np.abs(c * pts_r @ R.T + t - pts_t)) / size
    # Camera: X_c = R_f (s - t_f); with s_true = c R s_rec + t: R_f_true = R_f_rec R^T,
    # t_f_true = c R t_f_rec + t.
    Rr = np.asarray(rec.rotations, float)
    e_rot = np.max(np.abs(Rr @ R.T - np.asarray(rotations, float)))
    out = {"points": e_pts, "rotations": e_rot, "scale": c}
    # X-Y offsets in the camera frame, (t_f - centroid) . i_f and . j_f: determined under every model.
    Rt = np.asarray(rotations, float)
    tt = np.asarray(positions, float)
    off_t = np.einsum("fij,fj->fi", Rt, tt - pts_t.mean(0))[:, :2]
    off_r = c * np.einsum("fij,fj->fi", Rr, np.asarray(rec.positions, float))[:, :2]
    scale_off = max(np.max(np.abs(off_t)), size)
    out["offsets_xy"] = np.max(np.abs(off_r - off_t)) / scale_off
    if check_positions:
        tr = np.asarray(rec.positions, float)
        tt = np.asarray(positions, float)
        dist = np.max(np.linalg.norm(tt - pts_t.mean(0), axis=1))
        out["positions"] = np.max(np.abs(c * tr @ R.T + t - tt)) / dist
    return out


def best_of_mirror(rec, rotations, positions, points, *, check_positions=True):
    """:func:`gauge_errors` of ``rec`` and of ``rec.mirror``: the better (by max error) and its name."""
    cands = [("rec", rec)]
    if getattr(rec, "mirror", None) is not None:
        cands.append(("mirror", rec.mirror))
    scored = []
    for name, r in cands:
        e = gauge_errors(r, rotations, positions, points, check_positions=check_positions)
        scored.append((max(v for k, v in e.items() if k != "scale"), name, e))
    scored.sort(key=lambda x: x[0])
    return scored[0][2], scored[0][1]


def assert_recovered(rec, scene, tol=1e-8, *, check_positions=True):
    """Assert that ``rec`` (or its mirror) equals the scene's truth up to a similarity within ``tol``."""
    assert_finite(rec)
    e, _ = best_of_mirror(
        rec, scene.rotations, scene.positions, scene.points, check_positions=check_positions
    )
    bad = {k: v for k, v in e.items() if k != "scale" and not v <= tol}
    assert not bad, f"not recovered within {tol}: {e}"
    return e


def assert_finite(tree):
    """Assert every array leaf of a pytree is finite."""
    import jax

    for leaf in jax.tree_util.tree_leaves(tree):
        if hasattr(leaf, "dtype") and jnp.issubdtype(leaf.dtype, jnp.inexact):
            assert np.all(np.isfinite(np.asarray(leaf))), "non-finite values"


def is_success(result) -> bool:
    """True when a (scalar) RESULTS value is successful."""
    return bool(result == sj.RESULTS.successful)


def load_temple_ring(frames=None):
    """The Middlebury templeRing views of ``tests/data/temple_ring`` (README there) and their cameras.

    Args:
        frames: an index or slice into the 46 views (None: all).

    Returns:
        ``(images (F, H, W) uint8, cameras)``, where ``cameras`` holds numpy arrays ``R (F, 3, 3)`` (rows: the
        camera axes in world coordinates), ``t (F, 3)`` (x_cam = R X + t), ``positions (F, 3)`` (the centres
        -R^T t), ``K (F, 4)`` (fx, fy, cx, cy in pixels) and the float ``scene_size`` (the diagonal of the
        object's bounding box, metres).
    """
    import json
    from pathlib import Path

    root = Path(__file__).parent / "data" / "temple_ring"
    meta = json.loads((root / "cameras.json").read_text())
    cams = meta["cameras"]
    sel = np.arange(len(cams))[slice(None) if frames is None else frames]
    images = sj.io.load_images([root / cams[k]["file"] for k in sel])
    R = np.array([cams[k]["R"] for k in sel])
    t = np.array([cams[k]["t"] for k in sel])
    K = np.array([[cams[k][n] for n in ("fx", "fy", "cx", "cy")] for k in sel])
    lo, hi = np.array(meta["bounding_box"])
    return np.asarray(images), {
        "R": R,
        "t": t,
        "positions": -np.einsum("fji,fj->fi", R, t),
        "K": K,
        "scene_size": float(np.linalg.norm(hi - lo)),
    }


def normalize_per_view(pixels, mask, K):
    """Pixels ``(F, P, 2)`` to normalized coordinates, per-view intrinsics ``K (F, 4)``; 0 where missing."""
    x = (pixels[..., 0] - K[:, None, 2]) / K[:, None, 0]
    y = (pixels[..., 1] - K[:, None, 3]) / K[:, None, 1]
    return np.where(mask[..., None], np.stack([x, y], -1), 0.0)


def sampson_distances(p0, p1, R0, t0, R1, t1, K0, K1):
    """Sampson distances (px) of point pairs ``(N, 2)`` to the epipolar geometry of two calibrated views."""
    R = R1 @ R0.T
    t = t1 - R @ t0
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])

    def kinv(k):
        return np.linalg.inv(np.array([[k[0], 0.0, k[2]], [0.0, k[1], k[3]], [0.0, 0.0, 1.0]]))

    F = kinv(K1).T @ tx @ R @ kinv(K0)
    x0 = np.c_[p0, np.ones(len(p0))]
    x1 = np.c_[p1, np.ones(len(p1))]
    Fx0, Ftx1 = x0 @ F.T, x1 @ F
    norm = np.sqrt(Fx0[:, 0] ** 2 + Fx0[:, 1] ** 2 + Ftx1[:, 0] ** 2 + Ftx1[:, 1] ** 2)
    return np.abs(np.sum(x1 * Fx0, 1)) / norm


class count_compilations:
    """Context manager counting the XLA compilations of its block (``jax.log_compiles``): ``.names``."""

    def __enter__(self):
        import logging

        import jax

        self.names: list[str] = []
        outer = self

        class _Handler(logging.Handler):
            def emit(self, record):
                message = record.getMessage()
                if message.startswith("Finished XLA compilation of "):
                    outer.names.append(message.split(" of ", 1)[1].split(" in ")[0])

        self._logger = logging.getLogger("jax")
        self._handler = _Handler(logging.DEBUG)
        self._level = self._logger.level
        self._logger.addHandler(self._handler)
        self._logger.setLevel(logging.DEBUG)
        self._context = jax.log_compiles(True)
        self._context.__enter__()
        return self

    def __exit__(self, *exc):
        self._context.__exit__(*exc)
        self._logger.removeHandler(self._handler)
        self._logger.setLevel(self._level)
        return False

    @property
    def count(self) -> int:
        """Number of programs compiled in the block."""
        return len(self.names)
