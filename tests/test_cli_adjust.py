"""``sfm-jax adjust MODEL_DIR --out DIR``: COLMAP model -> refined model, report, uncertainty plot."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

import sfm_jax as sj
from sfm_jax.bundle import synthetic_sequence
from sfm_jax.cli import main

K = [800.0, 319.5, 239.5, -0.05]  # SIMPLE_RADIAL, package pixel convention


def _model_dir(tmp_path, binary=True):
    truth, _ = synthetic_sequence(6, 40, camera_model="SIMPLE_RADIAL", intrinsics=K, noise_px=0.3, seed=2)
    rng = np.random.default_rng(0)
    start = dataclasses.replace(truth, points=truth.points + 0.01 * rng.normal(size=truth.points.shape))
    names = [f"view_{i}.png" for i in range(6)]
    model = sj.io.ColmapModel.from_problem(start, image_names=names)
    return sj.io.save_colmap(tmp_path / "sparse", model, binary=binary), start


def test_adjust_writes_the_refined_model_report_and_plot(tmp_path, capsys):
    src, start = _model_dir(tmp_path)
    out = tmp_path / "out"
    code = main(["adjust", str(src), "--out", str(out), "--transforms", "--no-cache"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["cameras.bin", "images.bin", "points3D.bin", "report.json", "report.txt", "cameras.png",
         "transforms.json", "sparse_pc.ply"]
    )
    report = json.loads((out / "report.json").read_text())
    assert report["camera_model"] == "SIMPLE_RADIAL" and report["fixed"] == ["cx", "cy"]
    # the cost before is the start's; after, the refined model's (0.5 sum of squares)
    np.testing.assert_allclose(report["cost_before"], float(sj.bundle.cost(start)), rtol=1e-9)
    refined = sj.io.load_colmap(out)
    np.testing.assert_allclose(report["cost_after"], float(sj.bundle.cost(refined.problem)), rtol=1e-6)
    assert report["cost_after"] < 0.5 * report["cost_before"]
    # 2N residuals of 0.3 px noise: the fit's cost is about 0.5 * 2N * 0.09 (less the parameters)
    assert report["cost_after"] < 0.5 * 2 * start.num_observations * 0.09
    np.testing.assert_allclose(refined.problem.intrinsics[1:3], K[1:3])  # the principal point held
    assert refined.image_names == tuple(f"view_{i}.png" for i in range(6))
    # per camera: a centre, its sigmas (from the covariance, gauge 'cameras') and orientation sigmas
    cov = sj.bundle.camera_covariance(refined.problem)
    cams = report["cameras"]
    assert [c["name"] for c in cams] == list(refined.image_names)
    np.testing.assert_allclose([c["center_sigma"] for c in cams], cov.center_std, rtol=1e-6)
    orientation = [c["orientation_sigma_deg"] for c in cams]
    np.testing.assert_allclose(orientation, np.degrees(cov.rotation_std), rtol=1e-6)
    assert report["covariance"]["gauge"] == "cameras" and report["covariance"]["rank_deficiency"] == 7
    assert "view_0.png" in captured.out and "cost (0.5 sum rho" in captured.out
    assert (out / "cameras.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.slow
def test_adjust_with_a_robust_loss_text_output_and_all_intrinsics_free(tmp_path):
    src, _ = _model_dir(tmp_path, binary=False)
    out = tmp_path / "out"
    code = main(["adjust", str(src), "--out", str(out), "--loss", "huber", "--fixed", "none", "--text",
                 "--gauge", "first_camera", "--no-plots", "--no-cache"])
    assert code == 0
    assert {"cameras.txt", "images.txt", "points3D.txt", "report.json"} <= {p.name for p in out.iterdir()}
    report = json.loads((out / "report.json").read_text())
    assert report["loss"] == "huber" and report["fixed"] == []
    np.testing.assert_allclose(report["cameras"][0]["center_sigma"], 0.0, atol=1e-9)  # the gauge's camera


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--fixed", "f,zz"], "--fixed: zz not among the model's intrinsics f, cx, cy, k"),
        (["--loss", "nope"], "invalid choice"),
    ],
)
def test_adjust_bad_options_give_one_line_and_exit_code_2(tmp_path, capsys, args, message):
    src, _ = _model_dir(tmp_path)
    out = tmp_path / "out"
    assert main(["adjust", str(src), "--out", str(out), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err
    assert not out.exists()


def test_adjust_bad_model_gives_one_line_naming_the_file(tmp_path, capsys):
    src, _ = _model_dir(tmp_path, binary=False)
    (src / "cameras.txt").write_text("1 SIMPLE_RADIAL 640 480 800 320\n")
    assert main(["adjust", str(src), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("sfm-jax adjust: error: ")
    assert f"{src / 'cameras.txt'}:1: expected 4 parameters" in err
    assert not (tmp_path / "out").exists()
