"""COLMAP's camera models in sfm_jax.intrinsics, against pycolmap's own projection and undistortion."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sfm_jax as sj
from sfm_jax.bundle import synthetic_sequence
from sfm_jax.intrinsics import MODELS, project_points, undistort_points

pycolmap = pytest.importorskip("pycolmap")

#: COLMAP parameters (COLMAP's pixel convention) of each model: moderate, realistic distortion
PARAMS = {
    "SIMPLE_PINHOLE": [500.0, 320.0, 240.0],
    "PINHOLE": [500.0, 510.0, 320.0, 240.0],
    "SIMPLE_RADIAL": [500.0, 320.0, 240.0, -0.1],
    "RADIAL": [500.0, 320.0, 240.0, -0.1, 0.03],
    "OPENCV": [500.0, 510.0, 320.0, 240.0, -0.1, 0.03, 0.001, -0.002],
    "OPENCV_FISHEYE": [500.0, 510.0, 320.0, 240.0, 0.1, -0.05, 0.01, 0.002],
}
COLMAP = list(PARAMS)


def _package(model, params):
    """The package's intrinsics (0-based pixel centres) of COLMAP parameters."""
    names = MODELS[model].names
    return np.array([p - 0.5 if n in ("cx", "cy") else p for n, p in zip(names, params, strict=True)])


def _points(n=500, seed=0):
    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-0.6, 0.6, (n, 2)), np.ones(n)] * rng.uniform(0.5, 5.0, (n, 1))
    X[0] = [0.0, 0.0, 2.0]  # the principal point itself
    X[1] = [1e-9, -2e-9, 1.0]  # next to it
    return X


@pytest.mark.parametrize("model", COLMAP)
def test_projection_matches_pycolmap_to_1e_9_px(model):
    X = _points()
    cam = pycolmap.Camera(model=model, width=640, height=480, params=PARAMS[model])
    ref = cam.img_from_cam(X)  # COLMAP pixels
    ours = np.asarray(project_points(model, X, _package(model, PARAMS[model]))) + 0.5
    assert np.all(np.isfinite(ours))
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-9)
    assert MODELS[model].names == tuple(n.strip() for n in cam.params_info.split(","))


@pytest.mark.parametrize("model", COLMAP)
def test_undistortion_inverts_the_projection_and_matches_pycolmap(model):
    X = _points()
    K = _package(model, PARAMS[model])
    uv = np.asarray(project_points(model, X, K))
    xy = np.asarray(undistort_points(model, uv, K))
    np.testing.assert_allclose(xy, X[:, :2] / X[:, 2:], rtol=0, atol=1e-12)
    cam = pycolmap.Camera(model=model, width=640, height=480, params=PARAMS[model])
    # pycolmap's own undistortion of the same pixels (its iterations stop at about 1e-10)
    np.testing.assert_allclose(xy, cam.cam_from_img(uv + 0.5), rtol=0, atol=1e-9)


@pytest.mark.parametrize("model", COLMAP)
def test_jacobians_match_finite_differences_and_are_finite_at_the_centre(model):
    K = jnp.asarray(_package(model, PARAMS[model]))
    m = MODELS[model]

    def f(X, k):
        return jnp.stack(m.project(X[0], X[1], X[2], tuple(k[j] for j in range(len(m.names)))))

    for X in (jnp.array([0.2, -0.1, 1.5]), jnp.array([0.0, 0.0, 1.0])):
        JX, Jk = jax.jacfwd(f, argnums=(0, 1))(X, K)
        assert np.all(np.isfinite(JX)) and np.all(np.isfinite(Jk))
        for j, h in [(i, 1e-6) for i in range(3)]:
            e = jnp.zeros(3).at[j].set(h)
            fd = (f(X + e, K) - f(X - e, K)) / (2 * h)
            np.testing.assert_allclose(JX[:, j], fd, rtol=1e-6, atol=1e-4)
        for j in range(len(m.names)):
            h = 1e-6 * max(1.0, abs(float(K[j])))
            e = jnp.zeros(len(m.names)).at[j].set(h)
            fd = (f(X, K + e) - f(X, K - e)) / (2 * h)
            np.testing.assert_allclose(Jk[:, j], fd, rtol=1e-6, atol=1e-4)
    # the gradient of the undistortion at the principal point is finite too
    g = jax.grad(lambda u: jnp.sum(jnp.stack(m.undistort(u, u, tuple(K[j] for j in range(len(m.names)))))))
    assert np.isfinite(g(K[m.names.index("cx")]))


def test_colmap_models_hold_the_principal_point_fixed_by_default():
    for model in COLMAP:
        assert MODELS[model].fixed == ("cx", "cy")
    for model in ("pinhole", "radial", "bal"):
        assert MODELS[model].fixed == ()


def _truth(model, shared=True, seed=0):
    K = _package(model, PARAMS[model])
    K[MODELS[model].names.index("cx")] = 0.0  # the synthetic scene is centred on the principal point
    K[MODELS[model].names.index("cy")] = 0.0
    return synthetic_sequence(8, 60, camera_model=model, intrinsics=K, shared=shared, noise_px=0.0,
                              perturb=0.0, seed=seed)[0]


def _perturbed(truth, scale=1e-3, seed=1):
    rng = np.random.default_rng(seed)
    return dataclasses.replace(
        truth,
        points=truth.points + scale * rng.normal(size=truth.points.shape),
        intrinsics=truth.intrinsics * (1 + scale * rng.normal(size=truth.intrinsics.shape)),
    )


#: one bundle adjustment per case costs a compilation (~10 s): the default suite runs a subset
_SLOW = pytest.mark.slow


@pytest.mark.parametrize(
    "model", [pytest.param(m, marks=() if m == "OPENCV_FISHEYE" else _SLOW) for m in COLMAP]
)
def test_bundle_adjust_recovers_each_model_with_its_default_fixed_principal_point(model):
    truth = _truth(model)
    init = _perturbed(truth)
    res = sj.bundle_adjust(init, max_steps=50)
    m = MODELS[model]
    cx = m.names.index("cx")
    # the principal point did not move; the rest fits the noiseless observations
    np.testing.assert_array_equal(res.problem.intrinsics[cx : cx + 2], init.intrinsics[cx : cx + 2])
    assert float(res.stats.rms) < 1e-6


@pytest.mark.parametrize(
    "layout", ["per-camera", pytest.param("all-free", marks=_SLOW), pytest.param("fixed-k2", marks=_SLOW)]
)
def test_bundle_adjust_opencv_intrinsics_free_fixed_shared_or_per_camera(layout):
    truth = _truth("OPENCV", shared=layout != "per-camera")
    init = _perturbed(truth)
    fixed = {"per-camera": None, "all-free": (), "fixed-k2": ("k2", "cx", "cy")}[layout]
    res = sj.bundle_adjust(init, fixed=fixed, max_steps=60, throw=False)
    K0, K1 = np.asarray(init.intrinsics), np.asarray(res.problem.intrinsics)
    names = MODELS["OPENCV"].names
    assert K1.shape == K0.shape
    held = () if fixed == () else (fixed or ("cx", "cy"))
    for j, n in enumerate(names):
        if n in held:
            np.testing.assert_array_equal(K1[..., j], K0[..., j])
    assert float(res.stats.final_cost) < 1e-3 * float(res.stats.initial_cost)
