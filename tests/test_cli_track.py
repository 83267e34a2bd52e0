"""``sfm-jax track``: images -> tracks.csv + sidecar + tracks.png, accepted by ``sfm-jax reconstruct``."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from sfm_jax import io as sio
from sfm_jax import tracking
from sfm_jax.cli import main


def _write_frames(folder, n=6):
    seq = tracking.homography_sequence(n, (160, 128), noise=0.003, blur=0.7, seed=5)
    folder.mkdir()
    for i, img in enumerate(seq.images):
        Image.fromarray(np.round(img * 255).astype(np.uint8)).save(folder / f"f{i}.png")
    return seq


def test_track_writes_tracks_sidecar_and_plot(tmp_path, capsys):
    _write_frames(tmp_path / "img")
    out = tmp_path / "out"
    code = main(
        [
            "track",
            str(tmp_path / "img"),
            "--out",
            str(out),
            "--max-features",
            "60",
            "--window",
            "9",
            "--levels",
            "1",
            "--focal",
            "800",
            "--quiet",
            "--no-cache",
        ]
    )
    assert code == 0, capsys.readouterr().err
    for name in ("tracks.csv", "tracks.json", "track_info.json", "tracks.png"):
        assert (out / name).is_file()
    info = json.loads((out / "track_info.json").read_text())
    assert info["image_size"] == [160, 128] and info["frames"] == 6
    tracks = sio.load_tracks(out / "tracks.csv")
    assert tracks.focal == 800.0 and tracks.principal_point == (79.5, 63.5)
    assert tracks.num_frames == 6 and tracks.num_points >= 50


@pytest.mark.slow
def test_track_then_reconstruct(tmp_path, capsys):
    _write_frames(tmp_path / "img")
    out = tmp_path / "out"
    code = main(
        [
            "track",
            str(tmp_path / "img"),
            "--out",
            str(out),
            "--max-features",
            "60",
            "--window",
            "9",
            "--levels",
            "1",
            "--focal",
            "800",
            "--quiet",
            "--no-cache",
        ]
    )
    assert code == 0, capsys.readouterr().err
    code = main(
        [
            "reconstruct",
            str(out / "tracks.csv"),
            "--out",
            str(out / "rec"),
            "--no-plots",
            "--quiet",
            "--no-uniqueness",
            "--no-cache",
        ]
    )
    assert code == 0, capsys.readouterr().err
    assert (out / "rec" / "reconstruction.npz").is_file()


def test_track_bad_inputs_are_one_line_errors(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["track", str(tmp_path / "empty"), "--out", str(tmp_path / "o")]) == 2
    assert "no images" in capsys.readouterr().err
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    ok = tmp_path / "ok.png"
    Image.fromarray(np.zeros((20, 20), np.uint8)).save(ok)
    assert main(["track", str(ok), str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "bad.png" in err and err.count("\n") == 1
    assert main(["track", str(ok), "--out", str(tmp_path / "o")]) == 2
    assert "at least 2 frames" in capsys.readouterr().err
