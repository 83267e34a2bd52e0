"""sfm_jax.runtime: process-wide settings are opt-in (the CLI opts in; solving never does)."""

import sfm_jax as sj
from sfm_jax import cli, runtime


def test_limit_blas_threads_reads_the_environment(monkeypatch):
    seen = []
    monkeypatch.setattr(runtime.ctypes, "CDLL", lambda lib: seen.append(lib) or _FakeLib(seen))
    monkeypatch.setenv("SFM_JAX_BLAS_THREADS", "3")
    count = runtime.limit_blas_threads()
    assert count == len([s for s in seen if isinstance(s, str)])
    assert all(n == 3 for n in seen if isinstance(n, int))


class _FakeLib:
    def __init__(self, seen):
        self.seen = seen

    def scipy_openblas_set_num_threads(self, n):
        self.seen.append(n)


def test_the_command_line_opts_in(monkeypatch, capsys):
    calls = []
    monkeypatch.setenv("SFM_JAX_NO_CACHE", "1")
    monkeypatch.setattr(runtime, "limit_blas_threads", lambda n=None: calls.append(n) or 0)
    cli.main(["analyze", str(sj.data.example_path())])
    capsys.readouterr()
    assert calls == [None]


def test_cpu_compiler_options_are_accepted_here_and_change_no_result(monkeypatch):
    """The hot programs' compile options (no YNNPACK fusions) compile on this XLA and leave tracks unchanged.

    Independent check: the same track with the options switched off (the plain jit) agrees to float32
    rounding, and the options are really in use (the probe returns them on the CPU backend).
    """
    import jax
    import numpy as np

    from sfm_jax import tracking

    if jax.default_backend() == "cpu":
        assert runtime.cpu_compiler_options() == tuple(runtime.CPU_COMPILER_OPTIONS.items())
    seq = tracking.homography_sequence(6, (96, 72), noise=0.0, blur=0.7, seed=3)
    images = seq.images.astype(np.float32)
    tuned = tracking.track(images, max_features=40, window=7, levels=2)
    monkeypatch.setattr(runtime, "cpu_compiler_options", lambda: ())
    plain = tracking.track(images, max_features=40, window=7, levels=2)
    assert np.array_equal(tuned.mask, plain.mask)
    assert tuned.mask.sum() > 100
    np.testing.assert_allclose(tuned.pixels[tuned.mask], plain.pixels[plain.mask], atol=1e-3)
