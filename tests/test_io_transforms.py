"""sj.io.save_transforms_json: nerfstudio / instant-ngp transforms.json, its camera-axis convention."""

from __future__ import annotations

import json

import numpy as np
import pytest

import sfm_jax as sj
from sfm_jax.bundle import synthetic_sequence
from sfm_jax.intrinsics import project_points


def _problem(model="OPENCV", shared=True):
    K = {
        "OPENCV": [800.0, 810.0, 319.5, 239.5, -0.1, 0.02, 0.001, -0.001],
        "OPENCV_FISHEYE": [800.0, 810.0, 319.5, 239.5, 0.05, -0.01, 0.002, 0.0],
        "SIMPLE_RADIAL": [800.0, 319.5, 239.5, -0.1],
    }[model]
    return synthetic_sequence(5, 30, camera_model=model, intrinsics=K, shared=shared, noise_px=0.0)[0]


def _opencv_project(frame_or_doc, X_gl):
    """Project OpenGL camera coordinates with the file's OPENCV intrinsics (COLMAP pixel convention)."""
    d = frame_or_doc
    x, y = X_gl[:, 0] / -X_gl[:, 2], -X_gl[:, 1] / -X_gl[:, 2]  # OpenGL: y up, looking down -z
    r2 = x * x + y * y
    rad = 1 + d["k1"] * r2 + d["k2"] * r2 * r2
    xd = rad * x + 2 * d["p1"] * x * y + d["p2"] * (r2 + 2 * x * x)
    yd = rad * y + 2 * d["p2"] * x * y + d["p1"] * (r2 + 2 * y * y)
    return np.stack([d["fl_x"] * xd + d["cx"], d["fl_y"] * yd + d["cy"]], axis=1)


@pytest.mark.parametrize("shared", [True, False])
def test_the_transform_matrices_are_opengl_camera_to_world(tmp_path, shared):
    prob = _problem(shared=shared)
    path = sj.io.save_transforms_json(tmp_path / "transforms.json", prob)
    doc = json.loads(path.read_text())
    assert doc["camera_model"] == "OPENCV" and len(doc["frames"]) == prob.num_cameras
    R, t, S = np.asarray(prob.rotations), np.asarray(prob.positions), np.asarray(prob.points)
    for i, frame in enumerate(doc["frames"]):
        M = np.array(frame["transform_matrix"])
        np.testing.assert_allclose(M[3], [0, 0, 0, 1])
        np.testing.assert_allclose(M[:3, 3], t[i], atol=1e-15)  # the camera centre
        np.testing.assert_allclose(-M[:3, 2], R[i, 2], atol=1e-15)  # it looks down its -z column
        np.testing.assert_allclose(-M[:3, 1], R[i, 1], atol=1e-15)  # image rows go down: y is up
        assert np.linalg.det(M[:3, :3]) == pytest.approx(1.0)
        # a point through the file's camera (world -> OpenGL camera -> OPENCV pixels) lands where the
        # package projects it, shifted by COLMAP's half pixel
        X_gl = (np.linalg.inv(M) @ np.c_[S, np.ones(len(S))].T).T[:, :3]
        intr = frame if not shared else doc
        Kc = np.asarray(prob.per_camera_intrinsics())[i]
        ours = np.asarray(project_points("OPENCV", (R[i] @ S.T).T + np.asarray(prob.translations)[i], Kc))
        np.testing.assert_allclose(_opencv_project(intr, X_gl), ours + 0.5, rtol=0, atol=1e-9)
        assert frame["file_path"] == f"images/image_{i + 1:06d}.png"
    assert ("fl_x" in doc) == shared and ("fl_x" in doc["frames"][0]) == (not shared)
    if shared:
        assert (doc["w"], doc["h"]) == (640, 480)
        assert doc["camera_angle_x"] == pytest.approx(2 * np.arctan(640 / (2 * 800.0)))
    ply = (tmp_path / doc["ply_file_path"]).read_text().splitlines()
    assert ply[2] == f"element vertex {prob.num_points}"
    np.testing.assert_allclose(np.loadtxt(ply[10:])[:, :3], S, rtol=1e-15)


def test_radial_models_are_written_as_opencv_and_fisheye_as_opencv_fisheye(tmp_path):
    doc = json.loads(
        sj.io.save_transforms_json(tmp_path / "a.json", _problem("SIMPLE_RADIAL"), ply_file=None).read_text()
    )
    assert doc["camera_model"] == "OPENCV" and doc["k1"] == -0.1 and doc["k2"] == doc["p1"] == 0.0
    assert "ply_file_path" not in doc and not (tmp_path / "sparse_pc.ply").exists()
    doc = json.loads(sj.io.save_transforms_json(tmp_path / "b.json", _problem("OPENCV_FISHEYE")).read_text())
    assert doc["camera_model"] == "OPENCV_FISHEYE"
    assert [doc[k] for k in ("k1", "k2", "k3", "k4")] == [0.05, -0.01, 0.002, 0.0]
    assert (doc["cx"], doc["cy"]) == (320.0, 240.0)


def test_a_colmap_model_keeps_its_names_and_ids(tmp_path):
    prob = _problem()
    m = sj.io.ColmapModel.from_problem(prob, image_names=[f"v{i}.jpg" for i in range(5)])
    doc = json.loads(sj.io.save_transforms_json(tmp_path / "t.json", m, image_dir="rgb").read_text())
    assert [f["file_path"] for f in doc["frames"]] == [f"rgb/v{i}.jpg" for i in range(5)]
    assert [f["colmap_im_id"] for f in doc["frames"]] == [1, 2, 3, 4, 5]
