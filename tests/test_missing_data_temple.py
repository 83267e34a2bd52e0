"""The missing-data factorization with the defaults on real tracks (templeRing's COLMAP SIFT tracks).

Each case runs in a subprocess under a watchdog: a call that stops making progress fails the test with the
child's Python stacks (``faulthandler``) instead of blocking the suite. The default 5 starts once could wedge
XLA:CPU's thread pool on these tracks (every worker waiting, the process at 0% CPU), when each start was
dispatched as a separate program.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

DATA = Path(__file__).parent / "data" / "temple_sift_tracks.npz"
ROOT = Path(__file__).resolve().parents[1]

#: Seconds after which the child dumps its stacks and exits: a hang detector, far above any normal run.
WATCHDOG_S = 900

CHILD = r"""
import faulthandler, json, sys
faulthandler.dump_traceback_later(float(sys.argv[2]), exit=True)
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
import sfm_jax as sj
from sfm_jax.camera import measurement_matrix

d = np.load(sys.argv[1])
tracks, mask = d["tracks"], d["mask"]
longest = int(sys.argv[3])
if longest:
    keep = np.sort(np.argsort(-mask.sum(0), kind="stable")[:longest])
    tracks, mask = tracks[:, keep], mask[:, keep]
W = np.asarray(measurement_matrix(np.where(mask[..., None], tracks, 0.0)))
D = np.concatenate([mask, mask]).astype(float)
fit = sj.lowrank.affine_low_rank(W, D > 0)
M, S, T = (np.asarray(a, float) for a in (fit.Mhat, fit.Shat, fit.T))


def cost(M, S, T):
    return 0.5 * float(np.sum(D * (M @ S + T[:, None] - W) ** 2))


# independent check: alternating least squares from the returned fit (exact block solves, each never
# raising the cost) finds no first-order descent left
c0 = cost(M, S, T)
U = np.concatenate([M, T[:, None]], axis=1)
for _ in range(10):
    Wt = W - U[:, 3:]
    S = np.stack([np.linalg.lstsq(U[D[:, j] > 0, :3], Wt[D[:, j] > 0, j], rcond=None)[0]
                  for j in range(W.shape[1])], axis=1)
    Vt = np.concatenate([S, np.ones((1, S.shape[1]))])
    U = np.stack([np.linalg.lstsq(Vt[:, D[i] > 0].T, W[i, D[i] > 0], rcond=None)[0]
                  for i in range(W.shape[0])])
c1 = cost(U[:, :3], S, U[:, 3])
rec = sj.factorize(tracks, "paraperspective", mask=mask)  # the defaults, throw=True
print(json.dumps({
    "fit": [str(r) for r in np.atleast_1d(np.asarray(fit.result._value))],
    "best": int(fit.best), "agree": int(fit.agree), "cost": c0, "als_cost": c1,
    "result": int(np.asarray(rec.result._value)),
    "finite": bool(np.all(np.isfinite(np.asarray(rec.points)))),
}))
"""


def run_child(longest: int) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, str(DATA), str(WATCHDOG_S), str(longest)],
        capture_output=True,
        text=True,
        timeout=WATCHDOG_S + 60,
        env=env,
        cwd=ROOT,
    )
    assert proc.returncode == 0, f"child failed or hung (rc {proc.returncode}):\n{proc.stderr[-6000:]}"
    return json.loads(proc.stdout.strip().splitlines()[-1])


def check(out: dict):
    import sfm_jax as sj

    assert out["result"] == int(sj.RESULTS.successful._value)
    assert out["finite"]
    successful = str(int(sj.RESULTS.successful._value))
    assert out["fit"][out["best"]] == successful
    # ten exact block-coordinate sweeps from a stationary point lower the cost only at second order
    assert out["als_cost"] >= out["cost"] * (1 - 1e-6)


def test_longest_tracks_default_starts_return_under_a_watchdog():
    """The 600 longest tracks (47 frames): the same code path, the default 5 starts in one program."""
    check(run_child(600))


@pytest.mark.slow
def test_all_sift_tracks_default_starts_return_successful():
    """All 7,484 tracks, 46,906 observations, the defaults (5 starts): successful, not a hang."""
    check(run_child(0))
