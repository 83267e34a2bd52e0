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
