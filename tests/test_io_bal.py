"""BAL files: exact conversion, round trip, bad input (sfm_jax.io.load_bal / save_bal)."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

import sfm_jax as sj
from sfm_jax.bundle import cost, count_behind

BAL = Path(__file__).parent / "data" / "bal-ladybug-problem-49-7776-pre-shrink-1800.txt"


def _read_numbers(path):
    """The file's numbers by an independent parse (numpy only)."""
    lines = Path(path).read_text().split("\n")
    C, P, N = map(int, lines[0].split())
    obs = np.array([line.split() for line in lines[1 : 1 + N]], float)
    vals = np.array(" ".join(lines[1 + N :]).split(), float)
    return C, P, N, obs, vals[: 9 * C].reshape(C, 9), vals[9 * C :].reshape(P, 3)


def _rodrigues(r):
    th = np.linalg.norm(r)
    k = r / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def _direct_cost(path):
    """0.5 sum of squared residuals straight from BAL's formula; also with points behind left out."""
    C, P, N, obs, cams, X = _read_numbers(path)
    total = kept = 0.0
    for c, p, x, y in obs:
        cam = cams[int(c)]
        Pc = _rodrigues(cam[:3]) @ X[int(p)] + cam[3:6]
        q = -Pc[:2] / Pc[2]
        r2 = q @ q
        pix = cam[6] * (1 + cam[7] * r2 + cam[8] * r2 * r2) * q
        e = 0.5 * np.sum((pix - [x, y]) ** 2)
        total += e
        kept += e if Pc[2] < 0 else 0.0
    return total, kept


@pytest.fixture(scope="module")
def problem():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return sj.io.load_bal(BAL)


def test_load_shapes_and_behind_count(problem):
    assert problem.camera_model == "bal"
    assert problem.rotations.shape == (49, 3, 3)
    assert problem.points.shape == (1800, 3)
    assert problem.observations.shape == (10863, 2)
    assert problem.intrinsics.shape == (49, 3)
    assert count_behind(problem) == 31
    with pytest.warns(UserWarning, match="31 of 10863 observations have their point behind"):
        sj.io.load_bal(BAL)


def test_cost_equals_direct_computation(problem):
    total, kept = _direct_cost(BAL)
    np.testing.assert_allclose(float(cost(problem, behind="keep")), total, rtol=1e-12)
    np.testing.assert_allclose(float(cost(problem, behind="drop")), kept, rtol=1e-12)
    assert kept == pytest.approx(234409.43, abs=0.01)  # Ceres' initial cost through pycolmap


def test_conversion_is_exact(problem):
    C, P, N, obs, cams, X = _read_numbers(BAL)
    D = np.diag([1.0, -1.0, -1.0])
    for c in (0, 17, 48):
        np.testing.assert_allclose(np.asarray(problem.rotations[c]), D @ _rodrigues(cams[c, :3]), atol=1e-15)
        np.testing.assert_array_equal(np.asarray(problem.translations[c]), D @ cams[c, 3:6])
    np.testing.assert_array_equal(np.asarray(problem.observations), obs[:, 2:] * [1, -1])
    np.testing.assert_array_equal(np.asarray(problem.points), X)
    R = np.asarray(problem.rotations)
    np.testing.assert_allclose(
        np.einsum("cij,ckj->cik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-14
    )
    assert np.allclose(np.linalg.det(R), 1.0)


def test_round_trip_reproduces_the_numbers(problem, tmp_path):
    out = sj.io.save_bal(tmp_path / "copy.txt", problem)
    a = _read_numbers(BAL)
    b = _read_numbers(out)
    assert a[:3] == b[:3]
    np.testing.assert_array_equal(a[3], b[3])  # observations, exactly
    np.testing.assert_array_equal(a[4][:, 3:], b[4][:, 3:])  # t, f, k1, k2 exactly
    np.testing.assert_allclose(a[4][:, :3], b[4][:, :3], rtol=0, atol=1e-15)  # rotation vectors
    np.testing.assert_array_equal(a[5], b[5])  # points
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        again = sj.io.load_bal(out)
    c = _read_numbers(sj.io.save_bal(tmp_path / "again.txt", again))
    np.testing.assert_array_equal(b[3], c[3])
    np.testing.assert_allclose(b[4], c[4], rtol=0, atol=1e-15)


def _write(tmp_path, text):
    p = tmp_path / "bad.txt"
    p.write_text(text)
    return p


GOOD_CAM = "\n".join(["0.1", "0.2", "0.3", "0", "0", "-5", "500", "0", "0"])
GOOD = "1 2 2\n0 0 1.0 2.0\n0 1 -1.0 0.5\n" + GOOD_CAM + "\n0\n0\n0\n1\n1\n1\n"


@pytest.mark.parametrize(
    ("text", "line", "match"),
    [
        ("", 1, "empty file"),
        ("1 2\n", 1, "3 positive integers"),
        ("1 2 x\n", 1, "3 positive integers"),
        ("1 2 2\n0 0 1.0 2.0\n", 2, "the file ends after 1 lines"),
        ("1 2 2\n0 0 1.0 2.0\n0 1 -1.0\n" + GOOD_CAM, 3, "expected an observation"),
        ("1 2 2\n0 0 1.0 2.0\n0 one -1.0 0.5\n" + GOOD_CAM, 3, "expected integers"),
        ("1 2 2\n0 0 1.0 2.0\n1 1 -1.0 0.5\n" + GOOD_CAM, 3, r"camera index 1 out of range \[0, 1\)"),
        ("1 2 2\n0 0 1.0 2.0\n0 2 -1.0 0.5\n" + GOOD_CAM, 3, r"point index 2 out of range \[0, 2\)"),
        ("1 2 2\n0 0 nan 2.0\n0 1 -1.0 0.5\n" + GOOD_CAM, 2, "non-finite observation"),
        (GOOD.replace("500", "inf"), 10, "non-finite camera parameter"),
        (GOOD.rstrip("\n")[:-1] + "nan\n", 18, "non-finite point parameter"),
        (GOOD.replace("500", "5x0"), 10, "expected a number"),
        (GOOD.rstrip("\n").rsplit("\n", 1)[0] + "\n", 17, "the file ends after 14 of the 15"),
        (GOOD + "7\n", 19, "more values than the 15"),
    ],
)
def test_malformed_files_name_file_and_line(tmp_path, text, line, match):
    p = _write(tmp_path, text)
    with pytest.raises(ValueError, match=rf"bad\.txt:{line}: .*{match}"):
        sj.io.load_bal(p)


def test_good_small_file_loads(tmp_path):
    prob = sj.io.load_bal(_write(tmp_path, GOOD))
    assert prob.observations.shape == (2, 2)
    assert count_behind(prob) == 0


def test_save_requires_bal_model(problem, tmp_path):
    import dataclasses

    with pytest.raises(ValueError, match="camera_model='bal'"):
        sj.io.save_bal(tmp_path / "x.txt", dataclasses.replace(problem, camera_model="radial"))
