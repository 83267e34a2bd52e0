"""The command line on failures and bad outputs (issue 16): hard failures stop with exit code 1, soft ones
warn; --out is checked before any compute; stale outputs are removed; messages name what is wrong.

The solvers are replaced by stand-ins returning a chosen ``RESULTS`` code, so that every code goes
through the CLI cheaply; the two real cases of the issue (coincident points, a static camera) run end to
end in the slow tests.
"""

import dataclasses
import os
import stat

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import sfm_jax as sj
from sfm_jax import cli
from sfm_jax._results import RESULTS, SOFT_FAILURES

F, P, FOCAL = 6, 12, 500.0
CODES = [name for name in RESULTS._name_to_item if name != "successful"]
RECON_FILES = ("reconstruction.npz", "reconstruction.json", "points.ply", "kept_points.txt", "report.txt")


@pytest.fixture(autouse=True)
def _no_persistent_cache(monkeypatch):
    monkeypatch.setenv("SFM_JAX_NO_CACHE", "1")


def _truth():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.3, 0.3, (P, 3))
    ang = np.linspace(0.0, 0.4, F)
    R = np.stack([[[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]] for a in ang])
    pos = -3.0 * R[:, 2]
    cam = np.einsum("fij,fpj->fpi", R, pts[None] - pos[:, None])
    tracks = cam[..., :2] / cam[..., 2:]
    return R, pos, pts, tracks


def _recon(name="successful", model="paraperspective"):
    R, pos, pts, _ = _truth()
    return sj.Reconstruction(
        rotations=jnp.asarray(R), positions=jnp.asarray(pos), points=jnp.asarray(pts),
        depths=jnp.full(F, 3.0), M=jnp.zeros((2 * F, 3)), T=jnp.zeros(2 * F),
        singular_values=jnp.ones(min(2 * F, P)), Q=jnp.eye(3), result=getattr(RESULTS, name), model=model,
    )


@pytest.fixture
def tracks_csv(tmp_path):
    *_, tracks = _truth()
    path = tmp_path / "tracks.csv"
    sj.io.save_tracks(path, sj.io.tracks_from_normalized(tracks, FOCAL, (256.0, 240.0)))
    return path


def _stand_ins(monkeypatch, factorize_code="successful", refine_code=None, calls=None):
    from sfm_jax import factorization, refinement

    def factorize(*args, **kwargs):
        if calls is not None:
            calls.append("factorize")
        return _recon(factorize_code)

    def refine(tracks, init, **kwargs):
        if calls is not None:
            calls.append("refine")
        return _recon(refine_code or "successful", model="perspective")

    monkeypatch.setattr(factorization, "factorize", factorize)
    monkeypatch.setattr(refinement, "refine", refine)


def _run(capsys, *argv):
    rc = cli.main(list(map(str, argv)))
    out, err = capsys.readouterr()
    return rc, out, err


BASE = ("--no-uniqueness", "--no-plots", "--no-reject", "--quiet")


@pytest.mark.parametrize("code", CODES)
def test_every_factorize_result_code(code, tracks_csv, tmp_path, monkeypatch, capsys):
    calls = []
    _stand_ins(monkeypatch, factorize_code=code, calls=calls)
    out = tmp_path / "out"
    rc, stdout, err = _run(capsys, "reconstruct", tracks_csv, "--refine", "--out", out, *BASE)
    if code in SOFT_FAILURES:
        assert rc == 0, err
        assert f"warning: factorize: {code}:" in err
        assert f"(result: {code}, a warning)" in stdout
        assert "recovered from " + code in stdout  # refine went on, and the report says it recovered
        assert calls == ["factorize", "refine"]
        assert "report.txt" in stdout.splitlines()[-1]  # the "wrote" line lists report.txt too
    else:
        assert rc == 1
        lines = err.strip().splitlines()
        assert len(lines) == 1
        assert lines[0].startswith(f"sfm-jax reconstruct: error: factorize failed ({code})")
        assert calls == ["factorize"]  # refine never starts from a hard failure
        assert not out.exists() or not any(out.iterdir())  # no reconstruction files


@pytest.mark.parametrize("code", CODES)
def test_every_refine_result_code(code, tracks_csv, tmp_path, monkeypatch, capsys):
    _stand_ins(monkeypatch, refine_code=code)
    out = tmp_path / "out"
    rc, stdout, err = _run(capsys, "reconstruct", tracks_csv, "--refine", "--out", out, *BASE)
    if code in SOFT_FAILURES:
        assert rc == 0 and f"warning: refine: {code}:" in err
        assert (out / "reconstruction.npz").is_file()
    else:
        assert rc == 1 and err.count("\n") == 1
        assert err.startswith(f"sfm-jax reconstruct: error: refine failed ({code})")
        assert not out.exists() or not any(f.name in RECON_FILES for f in out.iterdir())


def test_out_is_checked_before_any_compute(tracks_csv, tmp_path, monkeypatch, capsys):
    calls = []
    _stand_ins(monkeypatch, calls=calls)
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    cases = {
        a_file / "sub": "goes through",
        a_file: "is a file, not a directory",
        tmp_path / ("n" * 300): "longer than",
    }
    for out, words in cases.items():
        rc, _, err = _run(capsys, "reconstruct", tracks_csv, "--out", out, *BASE)
        assert rc == 2 and err.count("\n") == 1, err
        assert err.startswith("sfm-jax reconstruct: error: --out ") and words in err
        assert "Traceback" not in err
    from sfm_jax.cli import _outputs

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(_outputs.tempfile, "mkstemp", refuse)
    rc, _, err = _run(capsys, "reconstruct", tracks_csv, "--out", tmp_path / "new" / "dir", *BASE)
    assert rc == 2 and "--out" in err and "cannot write there (Permission denied)" in err
    assert not (tmp_path / "new").exists()  # what the check created is removed again
    assert calls == []  # nothing was computed


def test_outputs_follow_the_umask_and_stale_ones_are_removed(tracks_csv, tmp_path, monkeypatch, capsys):
    _stand_ins(monkeypatch)
    out = tmp_path / "out"
    out.mkdir()
    for name in ("views.png", "rotations.png"):
        (out / name).write_bytes(b"old")
    old = os.umask(0o027)
    try:
        rc, stdout, err = _run(capsys, "reconstruct", tracks_csv, "--out", out, *BASE)
    finally:
        os.umask(old)
    assert rc == 0, err
    for name in ("reconstruction.npz", "reconstruction.json", "points.ply", "kept_points.txt"):
        assert stat.S_IMODE((out / name).stat().st_mode) == 0o640, name
    assert not (out / "views.png").exists() and not (out / "rotations.png").exists()
    report = (out / "report.txt").read_text()
    assert "removed     views.png, rotations.png: stale" in report and "report.txt" in report


def test_tracks_that_are_not_text_or_not_a_file(tmp_path, capsys):
    png = tmp_path / "image.csv"
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)))
    rc, _, err = _run(capsys, "reconstruct", png, "--focal", 500, "--out", tmp_path / "o", *BASE)
    assert rc == 2 and str(png) in err and "not a text file (it looks like a PNG image)" in err
    d = tmp_path / "dir.csv"
    d.mkdir()
    rc, _, err = _run(capsys, "analyze", d, "--focal", 500)
    assert rc == 2 and f"{d}: is a directory" in err
    rc, _, err = _run(capsys, "analyze", tmp_path / "tracks.foo", "--focal", 500)
    assert rc == 2 and "--format" in err and "format=" not in err


def test_too_little_data_is_worded_for_the_command_line(tmp_path, capsys):
    *_, tracks = _truth()
    path = tmp_path / "two.csv"
    sj.io.save_tracks(path, sj.io.tracks_from_normalized(tracks[:, :2], FOCAL))
    rc, _, err = _run(capsys, "analyze", path)
    assert rc == 2 and "cannot analyze" in err and "`" not in err
    rc, _, err = _run(capsys, "reconstruct", path, "--out", tmp_path / "o", *BASE)
    assert rc == 2 and "reconstruct needs at least 3 frames and 4 points" in err and "`" not in err


def test_small_wordings(capsys):
    cli.main(["reconstruct", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "required unless a JSON sidecar" in text

    @dataclasses.dataclass
    class Report:
        num_solutions: float

    assert cli._solutions(Report(float("inf"))) == "infinitely many solutions"
    assert cli._solutions(Report(2)) == "2 solutions" and cli._solutions(Report(1)) == "1 solution"


def test_analyze_says_given_only_when_given(capsys):
    rc, out, _ = _run(capsys, "analyze", sj.data.example_path())
    assert rc == 0 and "given" not in out and "default --noise-px 1" in out
    rc, out, _ = _run(capsys, "analyze", sj.data.example_path(), "--noise-px", 1)
    assert rc == 0 and "given" in out


def _coincident_and_static(tmp_path):
    *_, tracks = _truth()
    rng = np.random.default_rng(1)
    same = np.broadcast_to(np.array([0.1, -0.05]), (F, P, 2)) + 1e-12 * rng.normal(size=(F, P, 2))
    static = np.broadcast_to(tracks[:1], tracks.shape)
    paths = {}
    for name, t in (("coincident", same), ("static", static)):
        paths[name] = tmp_path / f"{name}.csv"
        sj.io.save_tracks(paths[name], sj.io.tracks_from_normalized(t, FOCAL, (256.0, 240.0)))
    return paths


@pytest.mark.slow
def test_the_two_cases_of_issue_16_end_to_end(tmp_path, capsys):
    """Every point at one pixel, and one frame repeated: both stop at factorize, exit 1, write nothing."""
    for name, path in _coincident_and_static(tmp_path).items():
        out = tmp_path / f"out_{name}"
        rc, stdout, err = _run(capsys, "reconstruct", path, "--refine", "--out", out, "--quiet")
        assert rc == 1, (name, err)
        last = err.strip().splitlines()[-1]
        code = "degenerate" if name == "coincident" else "rank_deficient"
        assert last.startswith(f"sfm-jax reconstruct: error: factorize failed ({code})"), last
        assert not out.exists()
        assert "successful" not in stdout


def test_report_for_a_soft_start_that_refine_repairs(tracks_csv, tmp_path, monkeypatch, capsys):
    _stand_ins(monkeypatch, factorize_code="not_positive_definite")
    rc, stdout, _ = _run(capsys, "reconstruct", tracks_csv, "--refine", "--out", tmp_path / "o", *BASE)
    assert rc == 0
    assert "(result: successful; recovered from not_positive_definite)" in stdout


def test_result_is_replaceable():  # the stand-ins above rely on this
    rec = eqx.tree_at(lambda r: r.result, _recon(), RESULTS.rank_deficient)
    assert rec.result == RESULTS.rank_deficient
