"""sj.studies under jax.distributed: two processes on localhost give the table of one process.

Each process has one CPU device (``local_device_ids=[0]``), so the study's mesh has two devices and every
chunk is split between the processes; both get the gathered result. A third process runs the same study
without jax.distributed as the reference. Only one CPU device per process: forcing several host devices per
process can deadlock jaxlib 0.10.2's LAPACK kernels (see ``sfm_jax.studies`` and benchmarks/README.md).
"""

import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from sfm_jax import studies

ROOT = Path(__file__).resolve().parents[1]

WORKER = textwrap.dedent(
    """
    import json, sys
    import jax

    pid, port, out = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
    if pid >= 0:
        jax.distributed.initialize(coordinator_address=f"localhost:{port}", num_processes=2, process_id=pid,
                                   local_device_ids=[0], initialization_timeout=120)
    jax.config.update("jax_enable_x64", True)
    import sfm_jax as sj

    table = sj.studies.fig5(trials=2, depths=(4.0, 30.0), objects=("cube",), num_frames=8, num_points=10,
                            progress=False)
    table.to_json(out)  # each process its own file here, to check that every process has the whole table
    info = {"process_index": jax.process_index(), "process_count": jax.process_count(),
            "device_count": jax.device_count(), "chunk_size": table.meta["chunk_size"]}
    with open(out + ".info", "w") as fh:
        json.dump(info, fh)
    if pid >= 0:
        jax.distributed.shutdown()
    """
)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_give_the_single_process_table(tmp_path):
    port = _free_port()
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)  # one CPU device per process
    env.update(JAX_PLATFORMS="cpu", OPENBLAS_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    outs = {pid: str(tmp_path / f"table{pid}.json") for pid in (0, 1, -1)}
    procs = {
        pid: subprocess.Popen(
            [sys.executable, "-c", WORKER, str(pid), str(port), out],
            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )
        for pid, out in outs.items()
    }
    logs = {}
    try:
        for pid, proc in procs.items():
            logs[pid] = proc.communicate(timeout=900)[0]
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
    for pid, proc in procs.items():
        assert proc.returncode == 0, f"process {pid} failed:\n{logs[pid][-3000:]}"

    infos = {pid: json.loads(Path(out + ".info").read_text()) for pid, out in outs.items()}
    assert [infos[p]["process_index"] for p in (0, 1)] == [0, 1]
    assert infos[0]["process_count"] == 2 and infos[0]["device_count"] == 2
    assert infos[-1]["process_count"] == 1 and infos[-1]["device_count"] == 1
    assert infos[0]["chunk_size"] % 2 == 0  # a chunk is split over the two processes' devices

    single = studies.Table.from_json(outs[-1])
    assert len(single) == 4 * len(studies.METHODS)
    assert set(single["result"]) == {"successful"}
    for pid in (0, 1):
        multi = studies.Table.from_json(outs[pid])
        assert multi.columns == single.columns and len(multi) == len(single)
        for name in single.columns:
            a, b = multi[name], single[name]
            if a.dtype.kind in "fc":
                np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12, err_msg=name)
            else:
                np.testing.assert_array_equal(a, b, err_msg=name)
