"""COLMAP sparse models in and out (sfm_jax.io.load_colmap / save_colmap), against pycolmap."""

from __future__ import annotations

import dataclasses
import os

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import sfm_jax as sj
from sfm_jax.io import _files as sio_files
from sfm_jax.io._colmap import quaternion_from_rotation, rotation_from_quaternion

pycolmap = pytest.importorskip("pycolmap")

#: COLMAP parameters of each model for pycolmap's synthetic scenes (1024 x 768 images)
PARAMS = {
    "SIMPLE_PINHOLE": [1280.0, 512.0, 384.0],
    "PINHOLE": [1280.0, 1300.0, 512.0, 384.0],
    "SIMPLE_RADIAL": [1280.0, 512.0, 384.0, 0.05],
    "RADIAL": [1280.0, 512.0, 384.0, 0.05, -0.02],
    "OPENCV": [1280.0, 1300.0, 512.0, 384.0, 0.05, -0.02, 0.001, -0.002],
    "OPENCV_FISHEYE": [1280.0, 1300.0, 512.0, 384.0, 0.05, -0.02, 0.01, 0.002],
}
MODELS = list(PARAMS)


def _synthetic(model, num_cameras=1, frames=4, points=30, seed=0):
    pycolmap.set_random_seed(seed)
    o = pycolmap.SyntheticDatasetOptions()
    o.num_rigs = 1
    o.num_cameras_per_rig = num_cameras
    o.num_frames_per_rig = frames
    o.num_points3D = points
    o.camera_model_id = getattr(pycolmap.CameraModelId, model)
    o.camera_params = PARAMS[model]
    rec = pycolmap.synthesize_dataset(o)
    noise = pycolmap.SyntheticNoiseOptions()
    noise.point2D_stddev = 0.7
    pycolmap.synthesize_noise(noise, rec)
    rec.update_point_3d_errors()
    return rec


def _colmap_mean_error(rec):
    rec.update_point_3d_errors()  # pycolmap's own projection of every observation
    return rec.compute_mean_reprojection_error()


def _write(rec, path, binary):
    path.mkdir(parents=True, exist_ok=True)
    (rec.write_binary if binary else rec.write_text)(str(path))
    return path


# ------------------------------------------------------------------------------- pycolmap -> sfm_jax


@pytest.mark.parametrize("binary", [True, False], ids=["bin", "txt"])
@pytest.mark.parametrize("model", MODELS)
def test_a_model_written_by_pycolmap_is_read(model, binary, tmp_path):
    rec = _synthetic(model)
    m = sj.io.load_colmap(_write(rec, tmp_path / "m", binary))
    p = m.problem
    assert isinstance(m, sj.io.ColmapModel) and p.camera_model == model
    images = sorted(rec.images.values(), key=lambda im: list(m.image_ids).index(im.image_id))
    assert list(m.image_ids) == [im.image_id for im in images]
    assert m.image_names == tuple(im.name for im in images)
    assert list(m.camera_ids) == [im.camera_id for im in images]
    cam = rec.cameras[images[0].camera_id]
    assert m.image_sizes.tolist() == [[cam.width, cam.height]] * len(images)
    # one camera for all images: shared intrinsics, the principal point shifted to 0-based centres
    names = sj.intrinsics.MODELS[model].names
    want = [v - 0.5 if n in ("cx", "cy") else v for n, v in zip(names, cam.params, strict=True)]
    np.testing.assert_allclose(p.intrinsics, want, rtol=1e-15)
    for i, im in enumerate(images):
        np.testing.assert_allclose(p.rotations[i], im.cam_from_world().rotation.matrix(), atol=1e-14)
        np.testing.assert_allclose(p.translations[i], im.cam_from_world().translation, atol=1e-14)
    pids = list(m.point_ids)
    assert sorted(pids) == sorted(rec.points3D)
    for j, pid in enumerate(pids):
        np.testing.assert_allclose(p.points[j], rec.points3D[pid].xyz, rtol=1e-15)
        assert tuple(m.point_colors[j]) == tuple(rec.points3D[pid].color)
    # observations: every track element, with its 2D point index; the rest are untriangulated
    obs = {
        (int(m.image_ids[c]), int(k)): (pids[q], xy)
        for c, q, k, xy in zip(
            np.asarray(p.camera_index),
            np.asarray(p.point_index),
            m.observation_index2d,
            np.asarray(p.observations),
            strict=True,
        )
    }
    n_obs = n_un = 0
    for im in images:
        for k, p2 in enumerate(im.points2D):
            if p2.has_point3D():
                pid, xy = obs[(im.image_id, k)]
                assert pid == p2.point3D_id
                np.testing.assert_allclose(xy + 0.5, p2.xy, rtol=1e-15)
                n_obs += 1
            else:
                n_un += 1
    assert n_obs == p.num_observations == rec.compute_num_observations()
    assert n_un == len(m.untriangulated) > 0
    # the mean reprojection error: sfm_jax's projection against COLMAP's, to 1e-9 relative
    np.testing.assert_allclose(m.mean_reprojection_error(), _colmap_mean_error(rec), rtol=1e-9)


# ------------------------------------------------------------------------------- sfm_jax -> pycolmap


def _compare(rec, back, m):
    """``back`` (pycolmap, read from save_colmap's output) against ``rec`` (the original)."""
    assert set(back.images) == set(rec.images) and set(back.points3D) == set(rec.points3D)
    assert set(back.cameras) == set(rec.cameras)
    for cid, cam in rec.cameras.items():
        assert back.cameras[cid].model == cam.model
        assert (back.cameras[cid].width, back.cameras[cid].height) == (cam.width, cam.height)
        np.testing.assert_allclose(back.cameras[cid].params, cam.params, rtol=1e-15, atol=1e-15)
    for iid, im in rec.images.items():
        b = back.images[iid]
        assert (b.name, b.camera_id, len(b.points2D)) == (im.name, im.camera_id, len(im.points2D))
        np.testing.assert_allclose(b.cam_from_world().matrix(), im.cam_from_world().matrix(), atol=1e-14)
        for p2, q2 in zip(im.points2D, b.points2D, strict=True):
            np.testing.assert_allclose(q2.xy, p2.xy, rtol=1e-15)
            assert q2.point3D_id == p2.point3D_id
    for pid, pt in rec.points3D.items():
        q = back.points3D[pid]
        np.testing.assert_allclose(q.xyz, pt.xyz, rtol=1e-15)
        assert tuple(q.color) == tuple(pt.color)
        assert sorted((e.image_id, e.point2D_idx) for e in q.track.elements) == sorted(
            (e.image_id, e.point2D_idx) for e in pt.track.elements
        )
    np.testing.assert_allclose(back.compute_mean_reprojection_error(), m.mean_reprojection_error(), rtol=1e-9)
    np.testing.assert_allclose(_colmap_mean_error(back), m.mean_reprojection_error(), rtol=1e-9)


@pytest.mark.parametrize("binary", [True, False], ids=["bin", "txt"])
@pytest.mark.parametrize("model", MODELS)
def test_a_model_written_by_save_colmap_is_read_by_pycolmap(model, binary, tmp_path):
    rec = _synthetic(model)
    m = sj.io.load_colmap(_write(rec, tmp_path / "in", not binary))  # read one format, write the other
    out = sj.io.save_colmap(tmp_path / "out", m, binary=binary)
    ext = "bin" if binary else "txt"
    assert sorted(q.name for q in out.iterdir()) == sorted(
        f"{n}.{ext}" for n in ("cameras", "images", "points3D")
    )
    _compare(rec, pycolmap.Reconstruction(str(out)), m)
    # and back into sfm_jax with the same ids and numbers
    m2 = sj.io.load_colmap(out)
    for f in (
        "image_ids",
        "camera_ids",
        "image_sizes",
        "point_ids",
        "point_colors",
        "observation_index2d",
        "untriangulated_image",
        "untriangulated_index2d",
    ):
        np.testing.assert_array_equal(getattr(m2, f), getattr(m, f), err_msg=f)
    assert m2.image_names == m.image_names
    np.testing.assert_allclose(m2.untriangulated, m.untriangulated, rtol=1e-15)
    for f in ("observations", "camera_index", "point_index", "points", "intrinsics", "translations"):
        np.testing.assert_allclose(getattr(m2.problem, f), getattr(m.problem, f), rtol=1e-15, err_msg=f)
    np.testing.assert_allclose(m2.problem.rotations, m.problem.rotations, atol=1e-15)


def test_several_cameras_give_per_image_intrinsics_and_drifted_ones_new_cameras(tmp_path):
    rec = _synthetic("PINHOLE", num_cameras=2, frames=3)
    m = sj.io.load_colmap(_write(rec, tmp_path / "in", True))
    p = m.problem
    assert p.intrinsics.shape == (6, 4) and len(set(m.camera_ids.tolist())) == 2
    # unchanged per-image intrinsics regroup into the same two cameras
    _compare(rec, pycolmap.Reconstruction(str(sj.io.save_colmap(tmp_path / "same", m))), m)
    # one image's focal length changed: it gets a camera of its own, the others keep theirs
    K = p.intrinsics.at[4, 0].multiply(1.01)
    m2 = eqx.tree_at(lambda x: x.problem.intrinsics, m, K)
    back = pycolmap.Reconstruction(str(sj.io.save_colmap(tmp_path / "drift", m2)))
    assert len(back.cameras) == 3
    new = back.images[int(m.image_ids[4])].camera_id
    assert new == max(m.camera_ids) + 1
    np.testing.assert_allclose(back.cameras[new].params[0], float(K[4, 0]))
    for i in (0, 1, 2, 3, 5):
        assert back.images[int(m.image_ids[i])].camera_id == m.camera_ids[i]


def test_a_bundle_problem_is_saved_with_fresh_ids(tmp_path):
    rec = _synthetic("SIMPLE_RADIAL")
    m = sj.io.load_colmap(_write(rec, tmp_path / "in", True))
    back = pycolmap.Reconstruction(str(sj.io.save_colmap(tmp_path / "out", m.problem, binary=False)))
    assert sorted(back.images) == list(range(1, m.num_images + 1))
    assert len(back.cameras) == 1 and back.compute_num_observations() == m.problem.num_observations
    cam = back.cameras[1]
    assert (cam.width, cam.height) == (1024, 768)  # twice COLMAP's principal point
    np.testing.assert_allclose(back.compute_mean_reprojection_error(), m.mean_reprojection_error(), rtol=1e-9)


def test_the_package_models_are_written_as_colmap_models(tmp_path):
    truth, _ = sj.bundle.synthetic_sequence(
        4, 20, camera_model="pinhole", intrinsics=[800.0, 319.5, 239.5], noise_px=0.3
    )
    back = pycolmap.Reconstruction(str(sj.io.save_colmap(tmp_path / "out", truth)))
    assert back.cameras[1].model == pycolmap.CameraModelId.SIMPLE_PINHOLE
    np.testing.assert_allclose(back.cameras[1].params, [800.0, 320.0, 240.0])
    np.testing.assert_allclose(
        _colmap_mean_error(back), sj.io.load_colmap(tmp_path / "out").mean_reprojection_error(), rtol=1e-9
    )
    with pytest.raises(ValueError, match="camera model"):
        sj.io.save_colmap(
            tmp_path / "bal",
            dataclasses.replace(truth, camera_model="normalized", intrinsics=jnp.zeros((0,))),
        )


def test_quaternions_round_trip_near_the_hard_cases():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(200, 4))
    q[:4] = np.eye(4)  # identity and the three half turns
    q[4] = [1e-9, 1, 1e-9, 0]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    R = rotation_from_quaternion(q)
    q2 = quaternion_from_rotation(R)
    np.testing.assert_allclose(rotation_from_quaternion(q2), R, atol=1e-15)
    np.testing.assert_allclose(np.abs(np.sum(q * q2, axis=1)), 1.0, atol=1e-15)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-15)


# ------------------------------------------------------------------------------------------ bad input


def _valid_dir(tmp_path, binary, name="m"):
    return _write(_synthetic("OPENCV", frames=2, points=4), tmp_path / name, binary)


@pytest.mark.parametrize(
    ("file", "edit", "message"),
    [
        (
            "cameras.txt",
            lambda s: s.replace("OPENCV", "FULL_OPENCV"),
            r"cameras.txt:4: expected one of the camera "
            r"models .* got FULL_OPENCV \(a COLMAP model sfm_jax does not implement\)",
        ),
        (
            "cameras.txt",
            lambda s: s.rstrip("\n") + " 7\n",
            r"cameras.txt:4: expected 8 parameters for OPENCV; got 9",
        ),
        (
            "images.txt",
            lambda s: s.replace(" 1 camera", " 9 camera", 1),
            r"images.txt:5: expected a camera of",
        ),
        ("points3D.txt", lambda s: s.replace("\n1 ", "\n1 nan ", 1), r"points3D.txt:4: expected"),
        (
            "images.txt",
            lambda s: "\n".join(s.splitlines()[:4]) + "\n1 2 3\n",
            r"images.txt:5: expected 'IMAGE_ID",
        ),
    ],
)
def test_a_bad_text_file_gives_one_line_naming_the_file_and_line(tmp_path, file, edit, message):
    d = _valid_dir(tmp_path, False)
    (d / file).write_text(edit((d / file).read_text()))
    with pytest.raises(ValueError, match=message) as err:
        sj.io.load_colmap(d)
    assert str(err.value).startswith(str(d / file)) and "\n" not in str(err.value)


def test_a_truncated_binary_file_names_the_record(tmp_path):
    d = _valid_dir(tmp_path, True)
    data = (d / "images.bin").read_bytes()
    (d / "images.bin").write_bytes(data[: len(data) - 30])
    with pytest.raises(
        ValueError,
        match=r"images.bin: image record 1: expected the 14 2D points announced \(336 bytes or more\)",
    ):
        sj.io.load_colmap(d)


def test_missing_pieces(tmp_path):
    with pytest.raises(FileNotFoundError):
        sj.io.load_colmap(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="expected a COLMAP sparse model"):
        sj.io.load_colmap(tmp_path / "empty")
    d = _valid_dir(tmp_path, True)
    (d / "points3D.bin").unlink()
    with pytest.raises(
        ValueError, match=r"points3D.bin: expected this file of the COLMAP model; it is missing"
    ):
        sj.io.load_colmap(d)


@pytest.mark.parametrize("where", ["write", "replace"])
def test_a_failed_save_leaves_no_partial_output(tmp_path, monkeypatch, where):
    d = _valid_dir(tmp_path, True)
    m = sj.io.load_colmap(d)
    out = tmp_path / "out"
    out.mkdir()
    (out / "cameras.bin").write_bytes(b"previous")

    class Boom(Exception):
        pass

    calls = []

    def fail_second_replace(src, dst):  # the first file is in place, the second fails: no temp files left
        calls.append(dst)
        raise Boom()

    if where == "replace":
        monkeypatch.setattr(sio_files.os, "replace", fail_second_replace)
    else:
        real = os.fdopen
        count = []

        def fdopen(fd, mode):
            count.append(fd)
            fh = real(fd, mode)
            if len(count) == 2:
                fh.close()
                raise Boom()
            return fh

        monkeypatch.setattr(sio_files.os, "fdopen", fdopen)
    with pytest.raises(Boom):
        sj.io.save_colmap(out, m)
    assert sorted(q.name for q in out.iterdir()) == ["cameras.bin"]
    assert (out / "cameras.bin").read_bytes() == b"previous"


def test_stale_rig_and_frame_files_are_removed(tmp_path):
    d = _valid_dir(tmp_path, True)
    assert (d / "rigs.bin").exists()
    sj.io.save_colmap(d, sj.io.load_colmap(d))
    assert not (d / "rigs.bin").exists() and not (d / "frames.bin").exists()
    assert pycolmap.Reconstruction(str(d)).num_images() == 2


# -------------------------------------------------------------------------------------------- fuzzing

from test_io_fuzz import EXAMPLES, mutations, text_lines  # noqa: E402  (the shared strategies)

FILES = ["cameras.txt", "images.txt", "points3D.txt", "cameras.bin", "images.bin", "points3D.bin"]


@pytest.mark.parametrize("file", FILES)
def test_fuzzed_files_give_a_model_or_one_valueerror_naming_the_file(tmp_path, file):
    d = _valid_dir(tmp_path, file.endswith(".bin"))
    seed = (d / file).read_bytes()
    strategy = (
        st.one_of(mutations(seed), st.binary(max_size=200))
        if file.endswith(".bin")
        else st.one_of(mutations(seed), text_lines(), st.binary(max_size=64))
    )

    @settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck), database=None)
    @given(data=strategy)
    def check(data):
        (d / file).write_bytes(data)
        try:
            out = sj.io.load_colmap(d)
        except ValueError as err:
            assert str(err).startswith(str(d)), err
            assert "\n" not in str(err)
            return
        assert isinstance(out, sj.io.ColmapModel)
        assert out.problem.observations.shape[0] == len(out.observation_index2d)

    check()


def test_cameras_of_different_models_are_refused_naming_both(tmp_path):
    d = _valid_dir(tmp_path, False)
    text = (d / "cameras.txt").read_text()
    (d / "cameras.txt").write_text(text + "7 PINHOLE 640 480 500 500 320 240\n")
    message = r"cameras.txt:5: expected one camera model .* camera 7 is PINHOLE, camera 1 is OPENCV"
    with pytest.raises(ValueError, match=message):
        sj.io.load_colmap(d)


#: characters that str.split() treats as whitespace (COLMAP's names are whitespace-free tokens in text)
_SPACES = "".join(chr(c) for c in range(0x3001) if chr(c).isspace()) + "\x00"


@settings(max_examples=15, deadline=None, suppress_health_check=list(HealthCheck), database=None)
@given(
    ids=st.lists(st.integers(1, 2**32 - 1), min_size=3, max_size=3, unique=True),
    point_ids=st.lists(st.integers(1, 2**63 - 1), min_size=20, max_size=20, unique=True),
    names=st.lists(st.text(st.characters(codec="utf-8", exclude_characters=_SPACES), min_size=1, max_size=8),
                   min_size=3, max_size=3),
    binary=st.booleans(),
)
def test_ids_names_and_colours_survive_a_round_trip(tmp_path_factory, ids, point_ids, names, binary):
    K = [800.0, 810.0, 319.5, 239.5, -0.1, 0.01, 1e-3, -1e-3]
    truth, _ = sj.bundle.synthetic_sequence(3, 20, camera_model="OPENCV", intrinsics=K, noise_px=0.3,
                                            shared=False)
    m = sj.io.ColmapModel.from_problem(truth, image_names=names, image_sizes=(640, 480))
    rng = np.random.default_rng(0)
    m = dataclasses.replace(m, image_ids=np.array(ids, np.int64), camera_ids=np.array(ids[::-1], np.int64),
                            point_ids=np.array(point_ids, np.int64),
                            point_colors=rng.integers(0, 256, (20, 3)).astype(np.uint8))
    d = tmp_path_factory.mktemp("rt")
    m2 = sj.io.load_colmap(sj.io.save_colmap(d, m, binary=binary))
    assert m2.image_names == tuple(names)
    for f in ("image_ids", "camera_ids", "point_ids", "point_colors", "image_sizes"):
        np.testing.assert_array_equal(getattr(m2, f), getattr(m, f), err_msg=f)
    np.testing.assert_allclose(m2.problem.intrinsics, m.problem.intrinsics, rtol=1e-15)

    def table(x):  # the observations as (image, 2D point index) -> (point, u, v), in image-major order
        p = x.problem
        key = np.lexsort((x.observation_index2d, np.asarray(p.camera_index)))
        return np.c_[np.asarray(p.camera_index), x.observation_index2d, np.asarray(p.point_index),
                     np.asarray(p.observations)][key]

    np.testing.assert_allclose(table(m2), table(m), rtol=1e-15, atol=1e-12)
    np.testing.assert_allclose(m2.mean_reprojection_error(), m.mean_reprojection_error(), rtol=1e-9)
