"""Tests for sfm_jax.io: tracks files (CSV, NPZ, measurement matrix), sidecars, reconstructions, PLY."""

import json
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import sfm_jax as sj
from sfm_jax import io as sio
from sfm_jax._results import RESULTS


def _tracks(F=5, P=7, missing=True, weights=False, seed=0):
    rng = np.random.default_rng(seed)
    px = rng.uniform(0, 500, size=(F, P, 2))
    mask = np.ones((F, P), dtype=bool)
    if missing:
        mask[0, 1] = mask[3, 4] = mask[4, 6] = False
    w = rng.uniform(0.1, 2.0, size=(F, P)) if weights else None
    return sio.Tracks(
        pixels=np.where(mask[..., None], px, np.nan),
        mask=mask,
        weights=None if w is None else np.where(mask, w, 0.0),
        frame_ids=np.arange(F) * 2 + 10,
        point_ids=np.arange(P) + 100,
        focal=800.0,
        principal_point=(250.0, 240.0),
        aspect=1.0,
    )


def _same_tracks(a, b):
    np.testing.assert_array_equal(a.mask, b.mask)
    np.testing.assert_array_equal(np.isnan(a.pixels), np.isnan(b.pixels))
    np.testing.assert_array_equal(a.pixels[a.mask], b.pixels[b.mask])
    if a.weights is None:
        assert b.weights is None
    else:
        np.testing.assert_array_equal(a.weights, b.weights)
    assert a.focal == b.focal and a.principal_point == b.principal_point and a.aspect == b.aspect


# ---------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("suffix", [".csv", ".npz", ".txt"])
def test_round_trip_each_format(tmp_path, suffix):
    t = _tracks()
    path = sio.save_tracks(tmp_path / f"tracks{suffix}", t)
    assert (tmp_path / "tracks.json").exists()  # sidecar written
    back = sio.load_tracks(path)
    _same_tracks(t, back)
    if suffix != ".txt":  # the matrix layout has no labels
        np.testing.assert_array_equal(back.frame_ids, t.frame_ids)
        np.testing.assert_array_equal(back.point_ids, t.point_ids)
    assert back.source == str(path)


@pytest.mark.parametrize("suffix", [".csv", ".npz"])
def test_round_trip_weights(tmp_path, suffix):
    t = _tracks(weights=True)
    back = sio.load_tracks(sio.save_tracks(tmp_path / f"w{suffix}", t))
    _same_tracks(t, back)


def test_matrix_cannot_store_weights(tmp_path):
    with pytest.raises(ValueError, match="weights"):
        sio.save_tracks(tmp_path / "w.txt", _tracks(weights=True))


def test_matrix_sentinel(tmp_path):
    t = _tracks()
    path = sio.save_tracks(tmp_path / "m.txt", t, missing=-1.0)
    assert "nan" not in path.read_text()
    back = sio.load_tracks(path, missing=-1.0)
    _same_tracks(t, back)
    # without the sentinel the -1 entries are taken as data: the mask is full
    assert sio.load_tracks(path).mask.all()


@settings(max_examples=10, deadline=None)
@given(
    F=st.integers(2, 6),
    P=st.integers(2, 6),
    seed=st.integers(0, 1000),
    fmt=st.sampled_from([".csv", ".npz", ".txt"]),
)
def test_round_trip_property(tmp_path_factory, F, P, seed, fmt):
    rng = np.random.default_rng(seed)
    px = rng.normal(scale=rng.choice([1e-3, 1.0, 1e4]), size=(F, P, 2))
    mask = rng.uniform(size=(F, P)) < 0.8
    mask[:2] = True  # every point seen at least twice
    mask[:, 0] = True  # every frame has an observation (an empty frame has no line in a CSV)
    t = sio.Tracks(
        pixels=np.where(mask[..., None], px, np.nan),
        mask=mask,
        weights=None,
        frame_ids=np.arange(F),
        point_ids=np.arange(P),
        focal=None,
    )
    path = tmp_path_factory.mktemp("rt") / f"t{fmt}"
    back = sio.load_tracks(sio.save_tracks(path, t))
    _same_tracks(t, back)


# ---------------------------------------------------------------------------- intrinsics


def test_sidecar_and_overrides(tmp_path):
    t = _tracks()
    path = sio.save_tracks(tmp_path / "a.csv", t)
    back = sio.load_tracks(path)
    assert back.focal == 800.0 and back.principal_point == (250.0, 240.0)
    over = sio.load_tracks(path, focal=1000, principal_point=(1, 2), aspect=1.1)
    assert over.focal == 1000.0 and over.principal_point == (1.0, 2.0) and over.aspect == 1.1
    # <file>.json takes precedence over <stem>.json
    (tmp_path / "a.csv.json").write_text(json.dumps({"focal": 321.0}))
    assert sio.load_tracks(path).focal == 321.0
    assert sio.load_tracks(path, sidecar=False).focal is None


def test_normalized_matches_camera(tmp_path):
    t = _tracks()
    n = t.normalized()
    assert n.shape == t.pixels.shape and n.dtype == jnp.float64
    expected = sj.normalize_tracks(jnp.asarray(np.nan_to_num(t.pixels)), 800.0, (250.0, 240.0))
    np.testing.assert_allclose(np.asarray(n)[t.mask], np.asarray(expected)[t.mask], rtol=1e-15)
    assert np.all(np.isnan(np.asarray(n)[~t.mask]))
    assert np.all(np.asarray(t.normalized(fill=0.0))[~t.mask] == 0.0)
    np.testing.assert_allclose(np.asarray(t.to_pixels(n))[t.mask], t.pixels[t.mask], rtol=1e-12)


def test_normalized_without_focal_refuses():
    t = sio.tracks_from_normalized(np.zeros((3, 4, 2)), 1.0)
    t = sio.Tracks(t.pixels, t.mask, None, t.frame_ids, t.point_ids, focal=None, source="x.csv")
    with pytest.raises(ValueError, match="focal length of x.csv is not known"):
        t.normalized()


def test_tracks_from_normalized_inverse():
    rng = np.random.default_rng(1)
    n = rng.normal(size=(4, 5, 2)) * 0.1
    t = sio.tracks_from_normalized(n, 700.0, (320, 240), 1.0)
    np.testing.assert_allclose(np.asarray(t.normalized()), n, atol=1e-15)
    assert t.select(frames=[0, 2], points=np.arange(5) > 1).pixels.shape == (2, 3, 2)


@pytest.mark.parametrize(
    "content, match",
    [
        ("[1, 2]", "JSON object"),
        ('{"focal": -1}', "positive"),
        ('{"focal": "abc"}', "positive"),
        ('{"principal_point": [1]}', "two numbers"),
        ('{"focal_length": 1}', "unknown keys"),
        ("{not json", "line 1: not valid JSON"),
    ],
)
def test_bad_sidecar(tmp_path, content, match):
    sio.save_tracks(tmp_path / "a.csv", _tracks(), sidecar=False)
    (tmp_path / "a.json").write_text(content)
    with pytest.raises(ValueError, match=match) as err:
        sio.load_tracks(tmp_path / "a.csv")
    assert "a.json" in str(err.value)


# ---------------------------------------------------------------------------- malformed files

HEADER = "frame,point,u,v\n"
GOOD = "".join(f"{f},{p},{10.0 * f + p},{5.0 + p}\n" for f in range(3) for p in range(4))


@pytest.mark.parametrize(
    "text, match",
    [
        (HEADER + GOOD + "3,0,1.0\n", "line 14: expected 4 comma-separated values"),
        (HEADER + GOOD + "3,0,1.0,abc\n", "line 14: v must be a number; got 'abc'"),
        (HEADER + GOOD + "3,0,1.0,nan\n", "line 14: v must be finite"),
        (HEADER + GOOD + "x,0,1.0,2.0\n", "line 14: frame must be an integer"),
        (
            HEADER + GOOD + "1,2,1.0,2.0\n",
            r"line 14: duplicated observation of \(frame 1, point 2\), first "
            "given on line 8",
        ),
        (HEADER + GOOD + "0,9,1.0,2.0\n", "line 14: point 9 is seen in only 1 frame"),
        ("frame,pt,u,v\n" + GOOD, "line 1: header must be"),
        ("", "empty file"),
        (HEADER, "no observations"),
        ("frame,point,u,v,weight\n0,0,1,1,-1\n", "line 2: weight must be >= 0"),
    ],
)
def test_malformed_csv(tmp_path, text, match):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ValueError, match=match) as err:
        sio.load_tracks(path)
    assert str(path) in str(err.value)


@pytest.mark.parametrize(
    "text, match",
    [
        ("1 2 3\n4 5\n", "line 2: ragged row: 2 values where the first row"),
        ("1 2 3\n4 x 6\n", "line 2: bad number 'x'"),
        ("1 2 3\n4 5 6\n7 8 9\n", "even number of rows"),
        ("1 2 3\n4 5 6\n7 nan 9\n1 2 3\n", "line 3: column 2: missing entry whose partner"),
        ("1 2 inf\n4 5 6\n", "line 1: column 3: infinite"),
        ("1 nan 3\n4 5 6\n1 nan 3\n4 5 6\n", "point 1 is seen in only 1 frame"),
        ("# comment only\n", "empty file"),
    ],
)
def test_malformed_matrix(tmp_path, text, match):
    path = tmp_path / "bad.txt"
    path.write_text(text)
    with pytest.raises(ValueError, match=match) as err:
        sio.load_tracks(path)
    assert str(path) in str(err.value)


def test_malformed_npz(tmp_path):
    path = tmp_path / "bad.npz"
    np.savez(path, tracks=np.zeros((3, 4, 2)))
    with pytest.raises(ValueError, match="must contain 'pixels'"):
        sio.load_tracks(path)
    px = np.ones((3, 4, 2))
    px[1, 2, 0] = np.nan
    np.savez(path, pixels=px)
    with pytest.raises(ValueError, match=r"u without v .* \(frame 1, point 2\)"):
        sio.load_tracks(path)
    path.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a readable NPZ"):
        sio.load_tracks(path)


def test_format_and_missing_file(tmp_path):
    with pytest.raises(ValueError, match="cannot tell the layout"):
        sio.load_tracks(tmp_path / "a.xyz")
    with pytest.raises(ValueError, match="format=...\\)` must be one of"):
        sio.load_tracks(tmp_path / "a.csv", format="tsv")
    with pytest.raises(FileNotFoundError, match="no such file"):
        sio.load_tracks(tmp_path / "a.csv")
    path = tmp_path / "tracks.dat"
    path.write_text(HEADER + GOOD)
    assert sio.load_tracks(path, format="csv").pixels.shape == (3, 4, 2)


def test_failed_save_leaves_nothing(tmp_path):
    with pytest.raises(ValueError):
        sio.save_tracks(tmp_path / "w.txt", _tracks(weights=True))
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------- reconstructions


def _recon(F=4, P=6, with_mirror=True, stats=None, result=RESULTS.successful, model="paraperspective"):
    rng = np.random.default_rng(3)
    mirror = _recon(F, P, False, None, RESULTS.not_positive_definite, model) if with_mirror else None
    return sj.Reconstruction(
        rotations=jnp.asarray(rng.normal(size=(F, 3, 3))),
        positions=jnp.asarray(rng.normal(size=(F, 3))),
        points=jnp.asarray(rng.normal(size=(P, 3))),
        depths=jnp.asarray(rng.uniform(1, 2, size=F)),
        M=jnp.asarray(rng.normal(size=(2 * F, 3))),
        T=jnp.asarray(rng.normal(size=(2 * F,))),
        singular_values=jnp.asarray(np.sort(rng.uniform(size=min(2 * F, P)))[::-1]),
        Q=jnp.asarray(np.eye(3) + 0.1),
        result=result,
        model=model,
        mirror=mirror,
        stats=stats,
    )


class _Stats(eqx.Module):
    cost: jnp.ndarray
    steps: jnp.ndarray
    result: RESULTS
    label: str = eqx.field(static=True, default="lm")
    extra: object = None


def _same_recon(a, b):
    for name in ("rotations", "positions", "points", "depths", "M", "T", "singular_values", "Q"):
        np.testing.assert_array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)))
    assert bool(a.result == b.result) and a.model == b.model
    assert (a.mirror is None) == (b.mirror is None)
    if a.mirror is not None:
        _same_recon(a.mirror, b.mirror)


@pytest.mark.parametrize("suffix", [".npz", ".json"])
def test_reconstruction_round_trip(tmp_path, suffix):
    stats = _Stats(cost=jnp.asarray([3.0, 1.5]), steps=jnp.asarray(7), result=RESULTS.not_converged)
    r = _recon(stats=stats, result=RESULTS.behind_camera, model="perspective")
    back = sio.load_reconstruction(sio.save_reconstruction(tmp_path / f"r{suffix}", r))
    _same_recon(r, back)
    assert isinstance(back.stats, _Stats)
    np.testing.assert_array_equal(np.asarray(back.stats.cost), [3.0, 1.5])
    assert int(back.stats.steps) == 7 and bool(back.stats.result == RESULTS.not_converged)
    assert back.stats.label == "lm" and back.stats.extra is None
    assert bool(back.mirror.result == RESULTS.not_positive_definite)


def test_reconstruction_round_trip_batched(tmp_path):
    r = _recon(with_mirror=False)
    pick = jax.vmap(lambda b: RESULTS.where(b, RESULTS.successful, RESULTS.not_converged))
    codes = pick(jnp.array([True, False]))
    batched = eqx.tree_at(lambda x: x.result, r, codes)
    for suffix in (".npz", ".json"):
        back = sio.load_reconstruction(sio.save_reconstruction(tmp_path / f"b{suffix}", batched))
        np.testing.assert_array_equal(np.asarray(back.result == RESULTS.not_converged), [False, True])


def test_reconstruction_bad_files(tmp_path):
    r = _recon()
    with pytest.raises(ValueError, match="must end in .npz or .json"):
        sio.save_reconstruction(tmp_path / "r.txt", r)
    with pytest.raises(ValueError, match="must be a sfm_jax.Reconstruction"):
        sio.save_reconstruction(tmp_path / "r.npz", {"points": 1})
    (tmp_path / "x.json").write_text('{"meta": {"format": "other"}, "arrays": {}}')
    with pytest.raises(ValueError, match="not a saved sfm_jax reconstruction"):
        sio.load_reconstruction(tmp_path / "x.json")
    (tmp_path / "y.json").write_text("{")
    with pytest.raises(ValueError, match="y.json"):
        sio.load_reconstruction(tmp_path / "y.json")


def test_ply(tmp_path):
    r = _recon()
    path = sio.save_ply(tmp_path / "cloud.ply", r)
    text = path.read_text()
    assert text.startswith("ply\nformat ascii 1.0\n") and "element edge 3" in text
    verts, colours = sio.load_ply(path)
    np.testing.assert_array_equal(verts[:6], np.asarray(r.points))
    np.testing.assert_array_equal(verts[6:], np.asarray(r.positions))
    assert (colours[:6] == sio.POINT_COLOR).all() and (colours[6:] == sio.CAMERA_COLOR).all()
    v2, _ = sio.load_ply(sio.save_ply(tmp_path / "p.ply", r, cameras=False))
    assert v2.shape == (6, 3)
    assert math.isfinite(float(v2.sum()))


def test_with_intrinsics_and_properties():
    t = _tracks()
    assert (t.num_frames, t.num_points) == (5, 7)
    assert t.missing_fraction == pytest.approx(3 / 35)
    u = t.with_intrinsics(focal=1000.0)
    assert u.focal == 1000.0 and u.principal_point == t.principal_point and t.focal == 800.0
    with pytest.raises(ValueError, match="`focal` must be a positive number of pixels; got 0"):
        t.with_intrinsics(focal=0)
    with pytest.raises(ValueError, match="`aspect` must be a positive number"):
        t.with_intrinsics(aspect=-1)


def test_load_tracks_labels_and_comments(tmp_path):
    path = tmp_path / "labels.csv"
    path.write_text("# a comment\nframe,point,u,v\n\n7,30,1,2\n3,30,3,4\n7,10,5,6\n3,10,7,8\n")
    t = sio.load_tracks(path, focal=1.0)
    np.testing.assert_array_equal(t.frame_ids, [3, 7])
    np.testing.assert_array_equal(t.point_ids, [10, 30])
    np.testing.assert_array_equal(t.pixels[0, 1], [3, 4])  # frame 3, point 30
    np.testing.assert_array_equal(t.pixels[1, 0], [5, 6])  # frame 7, point 10


# ------------------------------------------------------------------ issue 16: readable failures, modes


def test_float64_files_without_x64_warn_once(tmp_path):
    """Without x64, loading float64 data would silently round to float32: it warns, once per kind."""
    import subprocess
    import sys

    rec_path = tmp_path / "r.npz"
    tracks_path = tmp_path / "t.csv"
    code = f"""
import warnings
import numpy as np
import sfm_jax as sj
rec = sj.Reconstruction(rotations=np.zeros((2, 3, 3)), positions=np.zeros((2, 3)), points=np.zeros((4, 3)),
    depths=np.ones(2), M=np.zeros((4, 3)), T=np.zeros(4), singular_values=np.ones(4), Q=np.eye(3),
    result=sj.RESULTS.successful)  # float64 host arrays, as a file written with x64 holds
sj.io.save_reconstruction({str(rec_path)!r}, rec)
t = sj.io.tracks_from_normalized(np.random.default_rng(0).uniform(size=(3, 4, 2)), 500.0)
sj.io.save_tracks({str(tracks_path)!r}, t)
with warnings.catch_warnings(record=True) as w:
    warnings.simplefilter("always")
    sj.io.load_reconstruction({str(rec_path)!r}); sj.io.load_reconstruction({str(rec_path)!r})
    tr = sj.io.load_tracks({str(tracks_path)!r}); tr.normalized(); tr.normalized()
msgs = [str(x.message) for x in w if "x64" in str(x.message)]
assert len(msgs) == 2, msgs
assert msgs[0].startswith("load_reconstruction: the float64 values become float32"), msgs
assert msgs[1].startswith("Tracks.normalized()"), msgs
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_not_text_and_directories_are_named(tmp_path):
    png = tmp_path / "t.csv"
    png.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x01")
    with pytest.raises(ValueError, match=r"t\.csv: not a text file \(it looks like a PNG image\)"):
        sj.io.load_tracks(png, focal=1.0)
    binary = tmp_path / "w.txt"
    binary.write_bytes(b"1 2\n\xff\xfe")
    with pytest.raises(ValueError, match=r"w\.txt: not a text file \(byte 0xff at offset 4"):
        sj.io.load_tracks(binary)
    (tmp_path / "d.csv").mkdir()
    with pytest.raises(IsADirectoryError, match=r"d\.csv: is a directory"):
        sj.io.load_tracks(tmp_path / "d.csv")
    with pytest.raises(FileNotFoundError, match="no such file"):
        sj.io.load_reconstruction(tmp_path / "missing.npz")


def test_saved_files_follow_the_umask(tmp_path):
    import os
    import stat

    t = sj.io.tracks_from_normalized(np.zeros((3, 4, 2)) + np.arange(4)[None, :, None] * 0.1, 500.0)
    old = os.umask(0o002)
    try:
        paths = [sj.io.save_tracks(tmp_path / "t.csv", t), sj.io.save_tracks(tmp_path / "t.npz", t)]
    finally:
        os.umask(old)
    for p in [*paths, tmp_path / "t.json"]:
        assert stat.S_IMODE(p.stat().st_mode) == 0o664, p
