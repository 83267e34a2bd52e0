"""``sfm-jax reconstruct IMAGES...`` on real views: the command line with its defaults."""

from __future__ import annotations

import numpy as np
import pytest

from sfm_jax import tracking


@pytest.mark.slow
def test_cli_reconstructs_a_temple_ring_subset_with_its_defaults(tmp_path, capsys):
    """``sfm-jax reconstruct FILES... --focal --aspect --cx --cy --out DIR``: 8 real views sharing one K.

    Views 10 to 17 of tests/data/temple_ring have the same calibration (fx 1525.9, fy 1520.4, principal
    point (208.13, 282.32)); their cameras are scored against it as the benchmark scores the full ring.
    Measured: centres 0.17% of the box diagonal, rotations 1.08 deg; on an arc of 60 degrees the
    similarity that aligns the centres leaves its rotation about the chord weakly determined, which is
    most of the rotation figure. The bounds leave room for the tracker's float32 differences across CPUs.
    """
    import json
    import shutil
    from pathlib import Path

    from helpers import load_temple_ring

    from sfm_jax.cli import main

    root = Path(__file__).parent / "data" / "temple_ring"
    names = [f"temple_{k:02d}.png" for k in range(10, 18)]
    (tmp_path / "frames").mkdir()
    for n in names:
        shutil.copy(root / n, tmp_path / "frames" / n)
    out = tmp_path / "rec"
    args = ["reconstruct", *(str(tmp_path / "frames" / n) for n in names), "--out", str(out), "--quiet"]
    args += ["--focal", "1525.9", "--aspect", f"{1520.4 / 1525.9}", "--cx", "208.13", "--cy", "282.32"]
    assert main(args) == 0
    assert "8 of 8 frames registered" in capsys.readouterr().out
    _, cams = load_temple_ring(slice(10, 18))
    meta = json.loads((out / "cameras.json").read_text())["cameras"]
    R = np.array([c["R"] for c in meta])
    pos = np.array([c["position"] for c in meta])
    err = tracking.camera_errors(R, pos, cams["R"], cams["positions"], cams["scene_size"])
    assert err["position"] < 0.01 and err["rotation_deg"] < 3.0
