"""Synthetic bundle-adjustment problems: a camera moving along a path, points seen by runs of frames."""

from __future__ import annotations

import numpy as np
from jaxtyping import ArrayLike, Float

from ..intrinsics import get_model
from ._problem import BundleProblem, make_problem

__all__ = ["synthetic_sequence"]


def _rot(w):
    th = np.linalg.norm(w, axis=-1, keepdims=True)
    th = np.where(th == 0, 1e-300, th)
    k = w / th
    K = np.zeros(w.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    K = K - np.swapaxes(K, -1, -2)
    s, c = np.sin(th)[..., None], np.cos(th)[..., None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def synthetic_sequence(
    num_cameras: int,
    num_points: int,
    *,
    track_length: tuple[int, int] | None = None,
    camera_model: str = "radial",
    intrinsics: Float[ArrayLike, " K"] | None = None,
    shared: bool = True,
    noise_px: float = 0.5,
    perturb: float = 0.0,
    seed: int = 0,
) -> tuple[BundleProblem, BundleProblem]:
    """A camera translating sideways past a scene at depth 4 to 8 (units), panning and tilting.

    Args:
        num_cameras: C frames, spaced 0.05 apart along x.
        num_points: P points.
        track_length: ``(lo, hi)``: each point is seen by a run of ``lo..hi`` consecutive frames (random
            start); default every point in every frame.
        camera_model: the camera model of the observations.
        intrinsics: the true intrinsics ``(K,)``; default ``f = 800`` px, principal point 0, ``k1 = -0.1``.
        shared: one set of intrinsics (True) or per camera (False: ``f`` varied by +/- 5 %).
        noise_px: standard deviation of the Gaussian noise added to the observations.
        perturb: relative size of the perturbation of the returned initial problem (cameras, points,
            intrinsics); 0 starts at the truth.
        seed: random seed.

    Returns:
        ``(truth, init)``: the true problem (noisy observations) and the perturbed starting problem.
    """
    m = get_model(camera_model)
    rng = np.random.default_rng(seed)
    C, P = num_cameras, num_points
    if intrinsics is None:
        vals = {"f": 800.0, "fx": 800.0, "fy": 800.0, "cx": 0.0, "cy": 0.0, "k1": -0.1, "k2": 0.0}
        intrinsics = np.array([vals[n] for n in m.names], float)
    intrinsics = np.asarray(intrinsics, float)
    if not shared:
        intrinsics = np.broadcast_to(intrinsics, (C, len(m.names))).copy()
        for j, n in enumerate(m.names):
            if n in ("f", "fx", "fy"):
                intrinsics[:, j] *= 1.0 + 0.05 * rng.uniform(-1, 1, C)
    spacing = 0.05
    centres = np.stack([spacing * np.arange(C), 0.1 * np.sin(np.arange(C) / 7.0), np.zeros(C)], axis=1)
    yaw = 0.25 * np.sin(np.arange(C) / 5.0)  # rotation about y: pure translation is critical for f
    R = _rot(rng.normal(0, 0.03, (C, 3)) + np.stack([0.1 * np.cos(np.arange(C) / 4.0), yaw, 0 * yaw], 1))
    if track_length is None:
        starts = np.zeros(P, np.int64)
        lengths = np.full(P, C)
    else:
        lo, hi = track_length
        lengths = rng.integers(lo, hi + 1, P)
        lengths = np.minimum(lengths, C)
        starts = rng.integers(0, np.maximum(C - lengths, 0) + 1)
    mid = centres[np.minimum(starts + lengths // 2, C - 1), 0]
    span = spacing * lengths / 2 + 0.5
    X = np.stack([mid + rng.uniform(-1, 1, P) * span, rng.uniform(-1, 1, P), rng.uniform(4, 8, P)], axis=1)
    if track_length is None:
        X[:, 0] = rng.uniform(-1, 1, P) + centres[:, 0].mean()
    cam = (
        np.concatenate([np.arange(s, s + n) for s, n in zip(starts, lengths, strict=True)])
        if P
        else np.zeros(0, np.int64)
    )
    pt = np.repeat(np.arange(P), lengths)
    T = -np.einsum("cij,cj->ci", R, centres)
    Xc = np.einsum("nij,nj->ni", R[cam], X[pt]) + T[cam]
    K = intrinsics if intrinsics.ndim == 1 else intrinsics[cam]
    import jax.numpy as jnp

    Kobs = np.broadcast_to(K, (len(cam), len(m.names)))
    u, v = m.project(Xc[:, 0], Xc[:, 1], Xc[:, 2], tuple(Kobs[:, j] for j in range(len(m.names))))
    obs = np.stack([np.asarray(u), np.asarray(v)], axis=1) + rng.normal(0, noise_px, (len(cam), 2))
    truth = make_problem(obs, cam, pt, R, centres, X, intrinsics, camera_model)
    if perturb == 0:
        return truth, truth
    R0 = np.einsum("cij,cjk->cik", _rot(rng.normal(0, perturb * 0.1, (C, 3))), R)
    c0 = centres + rng.normal(0, perturb * 0.1, (C, 3))
    X0 = X + rng.normal(0, perturb, (P, 3))
    K0 = intrinsics.copy()
    for j, n in enumerate(m.names):
        if n in ("f", "fx", "fy"):
            K0[..., j] *= 1.0 + perturb * 0.5
        elif n in ("k1", "k2"):
            K0[..., j] = 0.0
    init = make_problem(obs, cam, pt, R0, c0, X0, K0, camera_model)
    del jnp
    return truth, init
