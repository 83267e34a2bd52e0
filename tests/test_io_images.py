"""sfm_jax.io.load_images: image sequences in (PNG, JPEG, PGM/PPM), grayscale, clear errors (issue 13)."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from sfm_jax import io as sio


def _gray(seed, shape=(24, 32)):
    return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


def test_png_pgm_folder_glob_and_natural_order(tmp_path):
    frames = [_gray(i) for i in range(11)]
    for i, f in enumerate(frames):
        Image.fromarray(f).save(tmp_path / f"img{i}.{'png' if i % 2 else 'pgm'}")
    out = sio.load_images(tmp_path)
    assert out.shape == (11, 24, 32) and out.dtype == np.uint8
    np.testing.assert_array_equal(out, np.stack(frames))  # img2 before img10, lossless formats
    out = sio.load_images(str(tmp_path / "img*.png"))
    np.testing.assert_array_equal(out, np.stack(frames[1::2]))
    out = sio.load_images([tmp_path / "img3.png", tmp_path / "img0.pgm"], dtype=np.float32)
    assert out.dtype == np.float32
    np.testing.assert_allclose(out[1], frames[0] / 255.0, atol=1e-7)


def test_colour_is_converted_with_a_warning(tmp_path):
    rgb = np.random.default_rng(0).integers(0, 256, (20, 30, 3), dtype=np.uint8)
    Image.fromarray(rgb).save(tmp_path / "c.ppm")
    Image.fromarray(rgb).save(tmp_path / "d.jpg", quality=95)
    with pytest.warns(UserWarning, match="colour"):
        out = sio.load_images([tmp_path / "c.ppm", tmp_path / "d.jpg"])
    expect = np.asarray(Image.fromarray(rgb).convert("L"))
    np.testing.assert_array_equal(out[0], expect)
    assert np.abs(out[1].astype(int) - expect).mean() < 8  # JPEG is lossy


def test_bad_inputs_name_the_file(tmp_path):
    with pytest.raises(ValueError, match="empty list"):
        sio.load_images([])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no images"):
        sio.load_images(tmp_path / "empty")
    with pytest.raises(ValueError, match="matches no files"):
        sio.load_images(str(tmp_path / "nothing*.png"))
    Image.fromarray(_gray(0)).save(tmp_path / "a.png")
    Image.fromarray(_gray(1, (24, 33))).save(tmp_path / "b.png")
    with pytest.raises(ValueError, match=r"b\.png.*differs"):
        sio.load_images([tmp_path / "a.png", tmp_path / "b.png"])
    (tmp_path / "bad.png").write_bytes(b"\x89PNG not really")
    with pytest.raises(ValueError, match=r"bad\.png: not a readable image"):
        sio.load_images([tmp_path / "a.png", tmp_path / "bad.png"])
    with pytest.raises(FileNotFoundError, match="missing.png"):
        sio.load_images([tmp_path / "missing.png"])


def test_sixteen_bit_images_become_floats(tmp_path):
    a = (np.arange(24 * 32, dtype=np.uint16).reshape(24, 32) * 80).astype(np.uint16)
    Image.fromarray(a).save(tmp_path / "x.png")
    out = sio.load_images([tmp_path / "x.png"])
    assert out.dtype == np.float64 and 0 <= out.min() and out.max() <= 1
