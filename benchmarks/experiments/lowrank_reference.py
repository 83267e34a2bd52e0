"""An independent plain-NumPy reference of damped RW2 variable projection on the dinosaur.

Written from Hong & Fitzgibbon, "Secrets of matrix factorization" (ICCV 2015, DRW2P), not from
sfm_jax.lowrank, to check the package's engine against: iterate U (m x r), eliminate V column by
column (per-column least squares), Gauss-Newton matrix RW2
``blockdiag_i(V^T D_i V) - sum_j P_j (x) v_j v_j^T`` with the projection constraint
``+ projw U U^T (x) I_r`` (the gauge directions ``U X``), Levenberg damping ``+ lam I``, trials until the
cost decreases (x ``up`` after a rejection, / ``down`` after an acceptance, floor ``lam_min``), at most
``max_trials`` per iteration, QR retraction, stop on ``|d RMS| < tol RMS``. Optionally a ridge
continuation: ``mu |V|^2`` added to the cost, ``mu = mu0 decay^k`` at iteration k, 0 below 1e-6.

Usage::

    python benchmarks/experiments/lowrank_reference.py N "side=cams,lam=1e-4,down=10" "side=points" ...

Options: ``side`` (``cams``: U is the 72 x 4 image-row factor, as in Hong & Fitzgibbon's code where
``m = 72``; ``points``: the transpose, U is the 319 x 4 point factor), ``lam`` (initial damping), ``rel``
(1: lam times the mean diagonal of the RW2 matrix at the start; 0: absolute, default), ``down``, ``up``,
``proj`` (projection constraint, default 1), ``steps`` (300), ``trials`` (50), ``seed0`` (first seed),
``qr0`` (1: orthonormalise U0 first, default), ``mu`` / ``mudecay`` (the continuation; default off),
``projw`` (weight of the projection constraint, default 1, absolute). Prints successes (RMS within 1e-4
of 1.084673), the RMS of the failures, iterations. Not part of run_all.
"""

import os
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
import numpy as np

DINO_RMS = 1.084673


def load():
    here = os.path.dirname(os.path.abspath(__file__))
    W = np.loadtxt(os.path.join(here, "..", "..", "sfm_jax", "data", "dino.txt"))
    return W, W != 0


class Problem:
    """Column patterns of the mask: ``Dg`` (G, m) the distinct observed-row sets, ``group`` (n,)."""

    def __init__(self, W, mask):
        self.W = np.where(mask, W, 0.0)
        self.D = mask.astype(float)
        self.nnz = int(mask.sum())
        pats, inv = np.unique(mask.T, axis=0, return_inverse=True)
        self.Dg = pats.astype(float)
        self.group = inv.reshape(-1)


def eliminate(pb: Problem, U, mu=0.0):
    """V (n, r) minimising the cost (+ mu |V|^2) for this U, column by column; R = mask * (U V^T - W).

    Returns V, R, the RMS of ``[R, sqrt(mu) V]`` over the observed entries and the ``C_g + mu I``.
    """
    C = np.einsum("gi,ik,il->gkl", pb.Dg, U, U) + mu * np.eye(U.shape[1])  # (G, r, r)
    rhs = (pb.D * pb.W).T @ U  # (n, r)
    V = np.linalg.solve(C[pb.group], rhs[..., None])[..., 0]
    R = pb.D * (U @ V.T - pb.W)
    return V, R, np.sqrt((np.sum(R * R) + mu * np.sum(V * V)) / pb.nnz), C


def rw2_matrix(pb: Problem, U, V, C, proj=True, projw=1.0):
    """The RW2 Gauss-Newton matrix in vec(U) (row-major: index i * r + k), projection constraint added.

    ``blockdiag_i(sum_j d_ij v_j v_j^T) - sum_j P_j (x) v_j v_j^T``, ``P_j = D_j U (U^T D_j U)^-1 U^T D_j``.
    """
    m, r = U.shape
    G = pb.Dg.shape[0]
    A = np.einsum("ij,jk,jl->ikl", pb.D, V, V, optimize=True)
    DU = pb.Dg[:, :, None] * U[None]  # (G, m, r)
    P = np.einsum("gik,gkl,gjl->gij", DU, np.linalg.inv(C), DU, optimize=True)  # (G, m, m)
    V2 = np.zeros((G, r, r))
    np.add.at(V2, pb.group, V[:, :, None] * V[:, None, :])
    K = -(P.reshape(G, m * m).T @ V2.reshape(G, r * r)).reshape(m, m, r, r).transpose(0, 2, 1, 3).copy()
    idx = np.arange(m)
    K[idx, :, idx, :] += A
    K = K.reshape(m * r, m * r)
    if proj:
        K += projw * np.kron(U @ U.T, np.eye(r))
    return 0.5 * (K + K.T)


def solve(
    pb: Problem,
    U0,
    lam=1e-4,
    rel=False,
    down=10.0,
    up=10.0,
    lam_min=1e-14,
    steps=300,
    trials=50,
    tol=1e-10,
    proj=True,
    qr0=True,
    mu0=0.0,
    mudecay=0.8,
    mumin=1e-6,
    projw=1.0,
):
    U = np.linalg.qr(U0)[0] if qr0 else U0

    def mu_at(k):  # regularisation continuation: mu0 decay^k, then 0
        mu = mu0 * mudecay**k
        return mu if mu >= mumin else 0.0

    V, R, rms, C = eliminate(pb, U, mu_at(0))
    scale = 1.0
    it = ev = 0
    lam_t = None
    stop = "steps"
    for it in range(1, steps + 1):
        mu = mu_at(it - 1)
        if mu0 and mu != mu_at(it - 2):
            V, R, rms, C = eliminate(pb, U, mu)
        g = (R @ V).reshape(-1)  # gradient of 1/2 ||R||^2 in vec(U)
        K = rw2_matrix(pb, U, V, C, proj, projw)
        if lam_t is None:
            scale = np.trace(K) / K.shape[0] if rel else 1.0
            lam_t = lam * scale
        for _trial in range(trials):
            ev += 1
            dU = np.linalg.solve(K + lam_t * np.eye(K.shape[0]), -g).reshape(U.shape)
            Un = np.linalg.qr(U + dU)[0]
            Vn, Rn, rms_n, Cn = eliminate(pb, Un, mu)
            if rms_n < rms:
                break
            lam_t *= up
        else:
            stop = "trials"
            break
        drms = abs(rms - rms_n)
        U, V, R, rms, C = Un, Vn, Rn, rms_n, Cn
        lam_t = max(lam_t / down, lam_min * scale)
        if drms < tol * rms and mu == 0:
            stop = "tol"
            break
    if mu0:
        rms = eliminate(pb, U)[2]
    return rms, it, ev, stop, (lam if lam_t is None else lam_t / scale)


def main():
    n_starts = int(sys.argv[1])
    W, mask = load()
    for cfg in sys.argv[2:]:
        kw = dict(x.split("=") for x in cfg.split(","))
        Wp, mp = (W, mask) if kw.get("side", "cams") == "cams" else (W.T, mask.T)
        pb = Problem(Wp, mp)
        seed0 = int(kw.get("seed0", 0))
        res = []
        t0 = time.process_time()
        for s in range(seed0, seed0 + n_starts):
            U0 = np.random.default_rng(s).standard_normal((Wp.shape[0], 4))
            res.append(
                solve(
                    pb,
                    U0,
                    lam=float(kw.get("lam", 1e-4)),
                    rel=kw.get("rel", "0") == "1",
                    down=float(kw.get("down", 10)),
                    up=float(kw.get("up", 10)),
                    steps=int(kw.get("steps", 300)),
                    trials=int(kw.get("trials", 50)),
                    proj=kw.get("proj", "1") == "1",
                    qr0=kw.get("qr0", "1") == "1",
                    mu0=float(kw.get("mu", 0)),
                    mudecay=float(kw.get("mudecay", 0.8)),
                    projw=float(kw.get("projw", 1)),
                )
            )
            print(s, *(f"{x:.6g}" if isinstance(x, float) else x for x in res[-1]), flush=True)
        cpu = (time.process_time() - t0) / n_starts
        rms = np.array([x[0] for x in res])
        its = np.array([x[1] for x in res])
        ok = np.abs(rms / DINO_RMS - 1) < 1e-4
        print(
            f"{cfg}: {ok.sum()}/{n_starts}; {cpu:.2f} cpu s/start; median it {np.median(its):.0f}; "
            f"failures {np.round(np.sort(rms[~ok]), 3)}; stops "
            f"{dict(zip(*np.unique([x[3] for x in res], return_counts=True), strict=True))}",
            flush=True,
        )


if __name__ == "__main__":
    main()
