"""Host-side preparation of a low-rank problem: validation, the observed pattern and its row groups."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .._checks import check_mask, check_weights, is_concrete


def _prepare(fn: str, W, mask, weights, min_rows: int, min_cols: int):
    """Validate W, mask, weights; return (W, D, Wc, obs) as arrays of W's floating dtype.

    With concrete input the pattern (``D``, ``Wc``, ``obs``) is computed on the host in NumPy (W stays a
    JAX array): no small programs are compiled before the solve; traced input stays traced.
    """
    W = W if isinstance(W, jax.Array) else jnp.asarray(W)
    if W.ndim != 2:
        raise ValueError(f"`{fn}(W=...)` must be a matrix of shape (m, n); got shape {tuple(W.shape)}")
    if W.shape[0] < min_rows or W.shape[1] < min_cols:
        raise ValueError(
            f"`{fn}(W=...)` must have shape (m, n) with m >= {min_rows} and n >= {min_cols}; "
            f"got {tuple(W.shape)}"
        )
    if not jnp.issubdtype(W.dtype, jnp.floating):
        W = jnp.asarray(W, jnp.result_type(float))
    dtype = W.dtype
    host = is_concrete(W) and is_concrete(mask) and is_concrete(weights)
    xp = np if host else jnp
    Wv = np.asarray(W) if host else W
    obs = xp.isfinite(Wv)
    if mask is not None:
        if host:
            m = np.asarray(mask)
            if m.shape != W.shape:
                raise ValueError(f"`{fn}(mask=...)` must have shape {tuple(W.shape)}; got {tuple(m.shape)}")
            obs = obs & m.astype(bool)
        else:
            obs = obs & check_mask(fn, mask, W.shape)
    if weights is None:
        D = obs.astype(dtype)
    else:
        weights = check_weights(fn, weights, W.shape, dtype, where=obs)
        wv = np.asarray(weights) if host else weights
        with np.errstate(invalid="ignore"):
            good = xp.isfinite(wv) & (wv > 0)
        obs = obs & good
        D = xp.where(obs, wv, 0).astype(dtype)
    Wc = xp.where(obs, Wv, 0).astype(dtype)
    return W, D, Wc, obs


PAD_ALL_BELOW = 256
"""Problems with at most this many columns get one pattern slot per column (:func:`_groups`)."""

_PATTERN_BUCKETS: dict = {}
"""Per problem shape ``(m, n, dtype)``, the largest padded number of column patterns used so far."""


def _groups(D):
    """Distinct column patterns of D: (Dg (G, m), group (n,)); identity grouping when D is traced.

    The number of patterns G is padded (with unused all-ones patterns, which no column refers to and
    which therefore contribute nothing) to n when n is at most :data:`PAD_ALL_BELOW` (so that every
    pattern of a problem of that shape uses one compiled solver: at that size the shared solves save
    nothing), else to a multiple of 8 above G (room for the all-zero pattern), at most n, and never below
    the padding used before for a problem of the same shape. A reject-and-re-solve loop, which masks
    entries out and so only merges patterns or adds the all-zero one, therefore reuses one compiled
    solver.
    """
    n = D.shape[1]
    if is_concrete(D):
        Dn = np.asarray(D)
        patterns, inverse = np.unique(Dn.T, axis=0, return_inverse=True)
        G = patterns.shape[0]
        key = (Dn.shape[0], n, str(Dn.dtype))
        G_pad = n if n <= PAD_ALL_BELOW else min(n, -(-(G + 1) // 8) * 8)
        G_pad = max(G, G_pad, _PATTERN_BUCKETS.get(key, 0))
        G_pad = min(G_pad, max(n, G))
        _PATTERN_BUCKETS[key] = G_pad
        patterns = np.concatenate([patterns, np.ones((G_pad - G, Dn.shape[0]), Dn.dtype)], axis=0)
        return patterns.astype(Dn.dtype), inverse.reshape(-1).astype(np.int32)
    return D.T, jnp.arange(n, dtype=jnp.int32)


def _check_int(fn: str, name: str, value, low: int, high: int | None = None):
    if (
        isinstance(value, bool)
        or not isinstance(value, int | np.integer)
        or value < low
        or (high is not None and value > high)
    ):
        bound = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ValueError(f"`{fn}({name}=...)` must be an integer {bound}; got {value!r}")


def _check_options(fn, num_starts, max_steps, max_trials, damping, side=None):
    _check_int(fn, "num_starts", num_starts, 1)
    _check_int(fn, "max_steps", max_steps, 1)
    _check_int(fn, "max_trials", max_trials, 1)
    if isinstance(damping, bool) or not isinstance(damping, int | float) or not damping > 0:
        raise ValueError(f"`{fn}(damping=...)` must be a number > 0; got {damping!r}")
    if side is not None and side not in ("auto", "columns", "rows"):
        raise ValueError(f"`{fn}(side=...)` must be 'auto', 'rows' or 'columns'; got {side!r}")


_PAIR_BUCKETS: dict = {}
"""Per problem shape ``(m, n, dtype)``, the largest padded number of row pairs used so far."""


def _pairs(Dg, group):
    """Row pairs ``i <= j`` that share an observed column, and where each ``(i, j)`` block of K comes from.

    The cross term of the RW2 matrix, ``Σ_g P_g ⊗ V2_g``, has a nonzero ``(i, j)`` block only where rows i
    and j are both observed in some column (``_rowvp._cross``); on real tracks most row pairs are not
    (templeRing's SIFT tracks, 94 rows: 2,957 of the 4,465 pairs ``i <= j``). Returns ``pairs`` ``(2, Np)``
    int32 (the rows ``i``, ``j`` of each pair) and ``inv`` ``(m * m,)`` int32: for a block ``(i, j)`` its
    pair's index when ``i <= j``, ``Np`` plus it when ``i > j`` (the transposed block), ``2 Np`` when no
    column observes both rows (a zero block). Np is padded (pairs ``(0, 0)`` that no block refers to) to a
    multiple of 64, at most ``m (m + 1) / 2`` and never below the padding used before for a problem of
    the same shape, so that re-solves with fewer observations reuse one compiled solver. Traced patterns
    give every pair.
    """
    G, m = Dg.shape
    if is_concrete(Dg) and is_concrete(group):
        Dn = np.asarray(Dg)
        used = np.zeros(G, bool)
        used[np.asarray(group)] = True
        nz = ((Dn != 0) & used[:, None]).astype(np.float64)
        iu, ju = np.nonzero(np.triu(nz.T @ nz) > 0)
        key = (m, int(np.asarray(group).shape[0]), str(Dn.dtype))
        total = m * (m + 1) // 2
        size = max(min(total, -(-iu.size // 64) * 64), _PAIR_BUCKETS.get(key, 0))
        _PAIR_BUCKETS[key] = size
        pad = size - iu.size
        iu = np.concatenate([iu, np.zeros(pad, iu.dtype)])
        ju = np.concatenate([ju, np.zeros(pad, ju.dtype)])
        count = iu.size - pad
    else:
        iu, ju = np.triu_indices(m)
        count = size = iu.size
    inv = np.full((m, m), 2 * size, np.int64)
    idx = np.arange(count)
    inv[ju[:count], iu[:count]] = size + idx
    inv[iu[:count], ju[:count]] = idx  # after the transposed ones: the diagonal blocks are i <= j
    return np.stack([iu, ju]).astype(np.int32), inv.reshape(-1).astype(np.int32)
