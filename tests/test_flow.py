"""Tests of sfm_jax.flow (Kanatani 1987, planar structure and motion from optical flow)."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

import sfm_jax as sj
from sfm_jax import RESULTS

fl = sj.flow

# Example 1/2/3 flow (Fig. 3), f = 2
EX2 = dict(u0=-0.04, v0=0.04, A=-0.068, B=-0.196, C=0.142, D=-0.079, E=0.059, F=-0.054)
EX2_I = dict(p=0.300, q=-0.200, omega_deg=(5.00, 5.00, 10.00))
EX2_II = dict(p=1.073, q=-1.073, omega_deg=(0.00, 0.57, 9.39))
EX2_RATIO = (-0.02, 0.02, 0.10)


def _fp(d):
    return fl.FlowParameters(*(d[k] for k in ("u0", "v0", "A", "B", "C", "D", "E", "F")))


def _stack(*fps):
    return jax.tree.map(lambda *a: jnp.stack([jnp.asarray(x) for x in a]), *fps)


def _truth(p, q, r, a, b, c, omega, f):
    return np.array([p, q, *omega, a / (f + r), b / (f + r), c / (f + r)])


def _codes(result):
    return np.asarray(result._value).tolist()


def _code(member):
    return int(member._value)


# ---------------------------------------------------------------- Example 2


def test_example2_from_quoted_flow_parameters():
    sols = fl.recover(_fp(EX2), 2.0)
    assert _codes(sols.result) == [_code(RESULTS.successful)] * 2
    ratio = np.asarray(sols.translation_ratio)
    np.testing.assert_allclose(ratio[:, :2], [[-0.02, 0.02]] * 2, atol=1e-15)
    assert np.all(np.round(ratio[:, 2], 2) == 0.10)
    i = int(sols.pseudo_orthographic_index[0])
    assert i == 0
    # The quoted flow parameters are rounded to 3 decimals; what that rounding propagates to:
    for k, sol in ((i, EX2_I), (1 - i, EX2_II)):
        assert abs(float(sols.p[k]) - sol["p"]) < 5e-3
        assert abs(float(sols.q[k]) - sol["q"]) < 5e-3
        np.testing.assert_allclose(np.degrees(sols.omega[k]), sol["omega_deg"], atol=0.1)


def test_example2_exact_numbers():
    f = 2.0
    r = 0.0  # r is free; the ratios fix (a, b, c) = ratio * (f + r)
    a, b, c = (x * (f + r) for x in EX2_RATIO)
    omega = np.radians(EX2_I["omega_deg"])
    fp = fl.flow_parameters(EX2_I["p"], EX2_I["q"], r, a, b, c, omega, f)
    # the quoted flow parameters are these, rounded to 3 decimals
    np.testing.assert_allclose(np.asarray(fp.as_array()), np.asarray(_fp(EX2).as_array()), atol=5e-4 + 1e-12)
    sols = fl.recover(fp, f)
    i = int(sols.pseudo_orthographic_index[0])
    np.testing.assert_allclose(sols.translation_ratio, [EX2_RATIO] * 2, atol=1e-12)
    # (i) is the pseudo-orthographic one, exactly the generating motion
    np.testing.assert_allclose(sols.as_array()[i], _truth(0.3, -0.2, r, a, b, c, omega, f), atol=1e-12)
    # (ii) as Kanatani prints it
    j = 1 - i
    assert round(float(sols.p[j]), 3) == 1.073
    assert round(float(sols.q[j]), 3) == -1.073
    assert np.round(np.degrees(np.asarray(sols.omega[j])), 2).tolist() == [0.0, 0.57, 9.39]
    assert round(float(sols.p[i]), 3) == 0.300 and round(float(sols.q[i]), 3) == -0.200
    assert np.round(np.degrees(np.asarray(sols.omega[i])), 2).tolist() == [5.0, 5.0, 10.0]


def test_example2_pseudo_orthographic_picks_solution_i():
    po = fl.pseudo_orthographic(_fp(EX2), 2.0)
    sols = fl.recover(_fp(EX2), 2.0)
    d = np.abs(np.asarray(sols.p + 1j * sols.q) - complex(po.p + 1j * po.q))
    assert int(np.argmin(d)) == int(sols.pseudo_orthographic_index[0]) == 0
    assert po.result == RESULTS.successful
    np.testing.assert_allclose(po.translation_ratio[:2], [-0.02, 0.02], atol=1e-15)


def test_example3_four_points():
    # errata.md: the quoted u0, v0 are half of the exact fit and the quoted ratios are inconsistent; the
    # quoted p, q, omega of both solutions and the vertex depths agree up to the velocities' rounding.
    xy = np.array([[0.4, 0.2], [-0.4, 0.4], [-0.2, -0.4], [0.6, -0.2]])
    uv = np.array([[-0.105, -0.015], [0.036, 0.067], [-0.085, 0.112], [-0.196, -0.011]])
    f = 2.0
    res = fl.fit(xy, uv)
    assert res.result == RESULTS.successful and float(res.residual) < 1e-25  # 4 points: exact
    np.testing.assert_allclose(
        res.params.as_array()[2:], [-0.162, 0.124, -0.120, -0.080, 0.019, 0.059], atol=2.5e-3
    )
    np.testing.assert_allclose(res.params.as_array()[:2], [2 * -0.037, 2 * 0.023], atol=2e-3)
    sols = fl.recover(res.params, f)
    quoted = {
        (1.24, 0.65): ((-3, -5, -9), [(0.91, 1.46), (-0.21, 0.89), (-0.41, 0.80), (0.89, 1.44)]),
        (-0.50, 0.30): ((-5, 5, -5), [(-0.13, 0.93), (0.38, 1.19), (-0.02, 0.99), (-0.31, 0.85)]),
    }
    for (p, q), (omega_deg, zs) in quoted.items():
        k = int(np.argmin(np.abs(np.asarray(sols.p) - p)))
        assert abs(float(sols.p[k]) - p) < 0.03 and abs(float(sols.q[k]) - q) < 0.03
        np.testing.assert_allclose(np.degrees(sols.omega[k]), omega_deg, atol=0.25)
        # z = f (p x + q y + r) / (f - p x - q y) (eq. A.2) = z0 + z1 r
        den = f - float(sols.p[k]) * xy[:, 0] - float(sols.q[k]) * xy[:, 1]
        z0 = f * (float(sols.p[k]) * xy[:, 0] + float(sols.q[k]) * xy[:, 1]) / den
        np.testing.assert_allclose(np.stack([z0, f / den], -1), zs, atol=0.025)


# ---------------------------------------------------------------- forward model


def test_flow_field_matches_appendix_a():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.8, 0.8, (50, 2))
    for _ in range(5):
        p, q = rng.uniform(-0.8, 0.8, 2)
        r, f = rng.uniform(0, 3), rng.uniform(1, 4)
        a, b, c = rng.uniform(-1, 1, 3)
        w = rng.uniform(-1, 1, 3)
        fp = fl.flow_parameters(p, q, r, a, b, c, w, f)
        np.testing.assert_allclose(
            fl.flow_field(fp, xy), fl.image_velocity(xy, p, q, r, a, b, c, w, f), atol=1e-12
        )
        # the PlanarMotion route gives the same parameters
        m = fl.PlanarMotion(
            jnp.asarray(p),
            jnp.asarray(q),
            jnp.asarray(w),
            jnp.array([a, b, c]) / (f + r),
            0,
            RESULTS.successful,
        )
        np.testing.assert_allclose(fl.flow_parameters_from_motion(m, f).as_array(), fp.as_array(), atol=1e-14)


def test_orthographic_and_pseudo_orthographic_limits():
    p, q, r, a, b, c, w = 0.3, -0.2, 0.5, 0.1, -0.2, 0.3, np.array([0.1, 0.2, 0.3])
    ortho = fl.flow_parameters(p, q, r, a, b, c, w, None, projection="orthographic").as_array()
    far = fl.flow_parameters(p, q, r, a, b, c, w, 1e9).as_array()
    # u0 -> a etc. as f -> oo (eq. 2.4); E, F -> 0
    np.testing.assert_allclose(far, ortho, atol=1e-8)
    f = 3.0
    pso = fl.flow_parameters(p, q, r, a, b, c, w, f, projection="pseudo_orthographic")
    per = fl.flow_parameters(p, q, r, a, b, c, w, f)
    np.testing.assert_allclose(pso.as_array()[:6], per.as_array()[:6])
    np.testing.assert_allclose([pso.E, pso.F], [w[1] / f, -w[0] / f])


def test_forward_bad_input():
    with pytest.raises(ValueError, match="projection"):
        fl.flow_parameters(0, 0, 0, 0, 0, 0, np.zeros(3), 1.0, projection="weak")
    with pytest.raises(ValueError, match="omega"):
        fl.flow_parameters(0, 0, 0, 0, 0, 0, np.zeros(2), 1.0)
    with pytest.raises(ValueError, match="xy"):
        fl.flow_field(_fp(EX2), np.zeros(3))
    with pytest.raises(ValueError, match=r"\(\.\.\., 8\)"):
        fl.FlowParameters.from_array(np.zeros(7))


# ---------------------------------------------------------------- invariants


@given(st.floats(-np.pi, np.pi), st.integers(0, 2**31 - 1))
def test_invariants_transform_under_image_rotation(theta, seed):
    rng = np.random.default_rng(seed)
    fp = fl.FlowParameters.from_array(rng.normal(size=8))
    rot = fl.rotate(fp, theta)
    # eq. (3.7) from eq. (3.4)-(3.5)
    a = fl.invariants(rot)
    b = fl.rotate_invariants(fl.invariants(fp), theta)
    for name in ("U0", "T", "R", "S", "K"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=1e-12)
    # the rotated parameters describe the same flow in the rotated axes (eqs. 3.1-3.3)
    Rm = np.array([[np.cos(theta), np.sin(theta)], [-np.sin(theta), np.cos(theta)]])
    xy = rng.uniform(-1, 1, (10, 2))
    np.testing.assert_allclose(fl.flow_field(rot, xy @ Rm.T), fl.flow_field(fp, xy) @ Rm.T, atol=1e-12)
    # round trip eq. (3.6)
    np.testing.assert_allclose(
        fl.flow_parameters_from_invariants(fl.invariants(fp)).as_array(), fp.as_array(), atol=1e-15
    )


def test_structure_transforms_as_vectors():
    # eq. (3.8): p, q, a, b, omega_1, omega_2 rotate as vectors; r, c, omega_3 are scalars
    theta = 0.7
    Rm = np.array([[np.cos(theta), np.sin(theta)], [-np.sin(theta), np.cos(theta)]])
    p, q, r, a, b, c, f = 0.4, -0.3, 1.0, 0.2, -0.1, 0.5, 2.0
    w = np.array([0.1, -0.3, 0.2])
    fp = fl.flow_parameters(p, q, r, a, b, c, w, f)
    pq, ab, w12 = Rm @ [p, q], Rm @ [a, b], Rm @ w[:2]
    fp2 = fl.flow_parameters(*pq, r, *ab, c, np.array([*w12, w[2]]), f)
    np.testing.assert_allclose(fl.rotate(fp, theta).as_array(), fp2.as_array(), atol=1e-14)


def test_complex_flow_equation_6_1():
    rng = np.random.default_rng(3)
    fp = fl.FlowParameters.from_array(rng.normal(size=8))
    inv = fl.invariants(fp)
    xy = rng.uniform(-1, 1, (20, 2))
    Z = xy[:, 0] + 1j * xy[:, 1]
    U = inv.U0 + 0.5 * (
        (inv.T + 1j * inv.R) * Z + inv.S * np.conj(Z) + inv.K * Z * np.conj(Z) + np.conj(inv.K) * Z**2
    )
    uv = fl.flow_field(fp, xy)
    np.testing.assert_allclose(U, uv[:, 0] + 1j * uv[:, 1], atol=1e-12)


# ---------------------------------------------------------------- fit


def test_fit_exact_and_dense():
    fp = _fp(EX2)
    rng = np.random.default_rng(1)
    xy = rng.uniform(-1, 1, (30, 2))
    res = fl.fit(xy, fl.flow_field(fp, xy))
    assert res.result == RESULTS.successful
    np.testing.assert_allclose(res.params.as_array(), fp.as_array(), atol=1e-12)
    assert float(res.residual) < 1e-25 and int(res.num_points) == 30
    g = np.linspace(-1, 1, 7)
    grid = np.stack(np.meshgrid(g, g), -1)
    res = fl.fit(grid, fl.flow_field(fp, grid))
    np.testing.assert_allclose(res.params.as_array(), fp.as_array(), atol=1e-12)
    # four points, no three collinear, determine the flow (section 5)
    four = np.array([[0.4, 0.2], [-0.4, 0.4], [-0.2, -0.4], [0.6, -0.2]])
    res = fl.fit(four, fl.flow_field(fp, four))
    assert res.result == RESULTS.successful
    np.testing.assert_allclose(res.params.as_array(), fp.as_array(), atol=1e-10)


def test_fit_residual_is_planarity_criterion_and_weights():
    rng = np.random.default_rng(2)
    xy = rng.uniform(-1, 1, (40, 2))
    fp1 = _fp(EX2)
    fp2 = fl.flow_parameters(-0.3, -0.4, 0.5, 0.1, 0.2, -0.1, np.array([0.2, 0.1, -0.1]), 2.0)
    left = xy[:, 0] < 0
    uv = np.where(left[:, None], fl.flow_field(fp1, xy), fl.flow_field(fp2, xy))
    both = fl.fit(xy, uv)
    assert float(both.residual) > 1e-4  # not one plane
    one = fl.fit(xy, uv, weights=left.astype(float))
    assert float(one.residual) < 1e-25
    np.testing.assert_allclose(one.params.as_array(), fp1.as_array(), atol=1e-12)
    M = np.sum((fl.flow_field(both.params, xy) - uv) ** 2)
    np.testing.assert_allclose(both.residual, M, rtol=1e-10)
    np.testing.assert_allclose(both.rms, np.sqrt(M / 80), rtol=1e-10)


def test_fit_degenerate_and_bad_input():
    fp = _fp(EX2)
    line = np.stack([np.linspace(-1, 1, 10), 0.5 * np.linspace(-1, 1, 10)], -1)
    res = fl.fit(line, fl.flow_field(fp, line), throw=False)
    assert res.result == RESULTS.degenerate
    assert np.all(np.isfinite(res.params.as_array()))
    xy = np.random.default_rng(0).uniform(-1, 1, (10, 2))
    uv = np.asarray(fl.flow_field(fp, xy)).copy()
    uv[3, 0] = np.nan
    res = fl.fit(xy, uv, throw=False)
    assert res.result == RESULTS.nonfinite and np.all(np.isfinite(res.params.as_array()))
    res = fl.fit(xy, fl.flow_field(fp, xy), weights=np.r_[np.ones(3), np.zeros(7)], throw=False)
    assert res.result == RESULTS.insufficient_data
    with pytest.raises(ValueError, match="at least 4"):
        fl.fit(xy[:3], uv[:3])
    with pytest.raises(ValueError, match="shape"):
        fl.fit(xy, uv[:5])
    with pytest.raises(ValueError, match="weights"):
        fl.fit(xy, uv, weights=np.ones(4))
    # gradients of the fit are finite even for a degenerate configuration
    g = jax.grad(lambda v: jnp.sum(fl.fit(line, v, throw=False).params.as_array()))(fl.flow_field(fp, line))
    assert np.all(np.isfinite(g))


# ---------------------------------------------------------------- recovery round trips

_coef = st.floats(-1.0, 1.0)
# p, q, r, a, b, c, omega_1..3, f of a random planar patch
_PATCH = (st.floats(-1.2, 1.2), st.floats(-1.2, 1.2), st.floats(-0.5, 4.0), *[_coef] * 6, st.floats(0.5, 5.0))


@given(*_PATCH)
def test_recover_round_trip(p, q, r, a, b, c, w1, w2, w3, f):
    w = np.array([w1, w2, w3])
    assume(abs(c) > 1e-3 and np.linalg.norm(w) > 1e-2)
    fp = fl.flow_parameters(p, q, r, a, b, c, w, f)
    sols = fl.recover(fp, f)
    vals = np.asarray(sols.as_array())
    assert np.all(np.isfinite(vals))
    # well separated solutions only: near-coincident ones are ill-conditioned (sqrt of eq. 5.7)
    assume(np.max(np.abs(vals[0] - vals[1])) > 1e-4)
    assert _codes(sols.result) == [_code(RESULTS.successful)] * 2
    truth = _truth(p, q, r, a, b, c, w, f)
    err = np.min(np.max(np.abs(vals - truth), axis=1))
    assert err < 1e-9
    # both solutions give the same flow (the ambiguity of Theorem 2)
    np.testing.assert_allclose(
        fl.flow_parameters_from_motion(sols, f).as_array(), np.broadcast_to(fp.as_array(), (2, 8)), atol=1e-10
    )
    # eq. (5.13) and (5.14)
    bd = fl.bounds(fp)
    cp = vals[:, 7]
    assert np.all(cp >= bd.c_min - 1e-12) and np.all(cp <= bd.c_max + 1e-12)
    w3s = vals[:, 4]
    assert np.all(w3s >= bd.omega3_min - 1e-12) and np.all(w3s <= bd.omega3_max + 1e-12)
    inv = fl.invariants(fp)
    np.testing.assert_allclose((2 * w3s - inv.R) ** 2 + (2 * cp + inv.T) ** 2, abs(inv.S) ** 2, atol=1e-10)


@given(*_PATCH)
def test_pseudo_orthographic_round_trip(p, q, r, a, b, c, w1, w2, w3, f):
    w = np.array([w1, w2, w3])
    fp = fl.flow_parameters(p, q, r, a, b, c, w, f, projection="pseudo_orthographic")
    inv = fl.invariants(fp)
    assume(abs(f * inv.K - inv.U0 / f) > 1e-3)
    po = fl.pseudo_orthographic(fp, f)
    assert po.result == RESULTS.successful
    np.testing.assert_allclose(po.as_array(), _truth(p, q, r, a, b, c, w, f), atol=1e-9)


def test_pseudo_orthographic_solution_is_near_the_true_one_far_away():
    # far plane, small projective distortion: the pseudo-orthographic index points at the truth
    f, r = 10.0, 0.5
    p, q, a, b, c = 0.3, -0.2, 0.1, 0.05, 0.2
    w = np.array([0.05, 0.08, 0.1])
    sols = fl.recover(fl.flow_parameters(p, q, r, a, b, c, w, f), f)
    i = int(sols.pseudo_orthographic_index[0])
    np.testing.assert_allclose(sols.as_array()[i], _truth(p, q, r, a, b, c, w, f), atol=1e-10)


def test_recover_batched_and_jitted():
    rng = np.random.default_rng(5)
    fps = fl.FlowParameters.from_array(rng.normal(scale=0.1, size=(6, 8)))
    sols = jax.jit(jax.vmap(lambda fp: fl.recover(fp, 2.0)))(fps)
    assert sols.p.shape == (6, 2) and sols.omega.shape == (6, 2, 3)
    assert sols.result._value.shape == (6, 2)
    one = fl.recover(jax.tree.map(lambda x: x[2], fps), 2.0)
    np.testing.assert_allclose(sols.as_array()[2], one.as_array(), atol=1e-12)
    po = jax.vmap(lambda fp: fl.pseudo_orthographic(fp, 2.0))(fps)
    assert po.omega.shape == (6, 3)


def test_float32_dtype_is_honoured():
    fp = fl.FlowParameters.from_array(jnp.asarray(_fp(EX2).as_array(), jnp.float32))
    sols = fl.recover(fp, 2.0)
    assert sols.p.dtype == jnp.float32 and sols.omega.dtype == jnp.float32
    np.testing.assert_allclose(sols.as_array(), fl.recover(_fp(EX2), 2.0).as_array(), atol=1e-4)


def test_cubic_middle_root_and_gradient():
    rng = np.random.default_rng(7)
    for _ in range(20):
        roots = np.sort(rng.normal(size=3))
        b = -np.sum(roots), roots[0] * roots[1] + roots[0] * roots[2] + roots[1] * roots[2], -np.prod(roots)
        np.testing.assert_allclose(fl.cubic_middle_root(*map(jnp.asarray, b)), roots[1], atol=1e-11)
    # d(root)/d(b0) = -1 / g'(root) (implicit function)
    roots = np.array([-1.0, 0.3, 2.0])
    b2, b1, b0 = -roots.sum(), roots[0] * roots[1] + roots[0] * roots[2] + roots[1] * roots[2], -roots.prod()
    g = jax.grad(fl.cubic_middle_root, argnums=2)(b2, b1, b0)
    x = roots[1]
    np.testing.assert_allclose(g, -1 / (3 * x * x + 2 * b2 * x + b1), rtol=1e-10)
    # triple and double roots: finite value and gradient
    for bb in ((0.0, 0.0, 0.0), (-1.0, 0.25, 0.0)):
        val, grads = jax.value_and_grad(lambda *a: fl.cubic_middle_root(*a), argnums=(0, 1, 2))(*bb)
        assert np.isfinite(val) and np.all(np.isfinite(grads))


def test_recover_gradient_matches_finite_differences():
    x0 = jnp.asarray(_fp(EX2).as_array())

    def fun(x):
        return fl.recover(fl.FlowParameters.from_array(x), 2.0).as_array().reshape(-1)

    J = jax.jacfwd(fun)(x0)
    Jr = jax.jacrev(fun)(x0)
    np.testing.assert_allclose(J, Jr, atol=1e-9)
    h = 1e-6
    for k in range(8):
        e = jnp.zeros(8).at[k].set(h)
        fd = (fun(x0 + e) - fun(x0 - e)) / (2 * h)
        np.testing.assert_allclose(J[:, k], fd, atol=1e-4, rtol=1e-4)


# ---------------------------------------------------------------- degenerate inputs


def _grad_finite(fn, x):
    def loss(v):
        return jnp.sum(fn(fl.FlowParameters.from_array(v), 2.0, throw=False).as_array() ** 2)

    g = jax.grad(loss)(jnp.asarray(x))
    return bool(np.all(np.isfinite(g)))


@pytest.mark.parametrize(
    "x, code0, code1",
    [
        (np.zeros(8), "uninformative", "uninformative"),  # no motion
        ([0, 0, 0, -0.1, 0.1, 0, 0, 0], "uninformative", "uninformative"),  # spin about the optical axis
        ([0.2, 0, 0.05, 0.02, 0.03, -0.04, 0.05, 0], "degenerate", "degenerate"),  # L = 0 and c' = 0
        ([0.2, 0, 0.05, -0.1, 0.1, 0.05, 0.05, 0], "successful", "successful"),  # S = 0, L = 0, T != 0: P = 0
    ],
)
def test_recover_degenerate_cases(x, code0, code1):
    fp = fl.FlowParameters.from_array(jnp.asarray(x, float))
    sols = fl.recover(fp, 2.0, throw=False)
    assert _codes(sols.result) == [_code(getattr(RESULTS, code0)), _code(getattr(RESULTS, code1))]
    assert np.all(np.isfinite(sols.as_array()))
    assert _grad_finite(fl.recover, x)
    assert _grad_finite(fl.pseudo_orthographic, x)


def test_lemma1_c_zero_unique_solution():
    f, p, q, r, a, b = 2.0, 0.3, -0.2, 0.7, -0.1, 0.2
    w = np.array([0.1, 0.2, 0.3])
    fp = fl.flow_parameters(p, q, r, a, b, 0.0, w, f)
    sols = fl.recover(fp, f)
    assert _codes(sols.result) == [_code(RESULTS.successful), _code(RESULTS.no_second_solution)]
    truth = _truth(p, q, r, a, b, 0.0, w, f)
    np.testing.assert_allclose(sols.as_array(), np.stack([truth, truth]), atol=1e-12)
    assert _grad_finite(fl.recover, fp.as_array())
    # just above the tolerance: two solutions, the twin's gradient is large but finite
    fp = fl.flow_parameters(p, q, r, a, b, 1e-5, w, f)
    sols = fl.recover(fp, f)
    assert _codes(sols.result) == [_code(RESULTS.successful)] * 2
    assert abs(float(sols.p[1])) > 100 and np.all(np.isfinite(sols.as_array()))


def test_default_throw_raises_on_an_eager_failure():
    line = np.stack([np.linspace(-1, 1, 10), np.zeros(10)], axis=-1)  # collinear: degenerate
    fp = _fp(EX2)
    with pytest.raises(sj.ResultError):
        fl.fit(line, fl.flow_field(fp, line))
    assert fl.fit(line, fl.flow_field(fp, line), throw=False).result == RESULTS.degenerate


def test_nonfinite_input_and_throw():
    x = np.asarray(_fp(EX2).as_array()).copy()
    x[2] = np.nan
    sols = fl.recover(fl.FlowParameters.from_array(x), 2.0, throw=False)
    assert _codes(sols.result) == [_code(RESULTS.nonfinite)] * 2
    po = fl.pseudo_orthographic(fl.FlowParameters.from_array(x), 2.0, throw=False)
    assert po.result == RESULTS.nonfinite
    with pytest.raises(Exception, match="uninformative"):
        fl.recover(fl.FlowParameters(*([0.0] * 8)), 2.0, throw=True)
    with pytest.raises(Exception, match="uninformative"):
        fl.pseudo_orthographic(fl.FlowParameters(*([0.0] * 8)), 2.0, throw=True)
    fl.recover(_fp(EX2), 2.0, throw=True)  # successful: no error


# ---------------------------------------------------------------- several patches


def _rigid_pair(f=2.0, c=0.3):
    """Two faces of one rigid polyhedron: planes z = p x + q y + r, common motion."""
    w = np.radians([10.0, 10.0, 10.0])
    p1, q1, r1 = 0.5, 0.2, 1.0
    p2, q2, r2 = -0.3, -0.4, 0.92 * 1.0 - 0.16
    t1 = np.array([0.1, -0.2, c])
    t2 = t1 + np.cross(w, [0.0, 0.0, r2 - r1])  # translation at (0, 0, r2) of the same motion (eq. C.1)
    return w, (p1, q1, r1, t1), (p2, q2, r2, t2)


def _true_line(f, pl1, pl2):
    (p1, q1, r1), (p2, q2, r2) = pl1, pl2
    dp, dq, dr = p2 - p1, q2 - q1, r2 - r1
    ln = np.array([(f + r1) * dp - p1 * dr, (f + r1) * dq - q1 * dr, f * dr])  # eq. (6.15)
    return ln / np.linalg.norm(ln[:2])


def _same_line(a, b, atol):
    a = np.asarray(a)
    assert min(np.max(np.abs(a - b)), np.max(np.abs(a + b))) < atol


def test_two_faces_of_one_rigid_object():
    f = 2.0
    w, (p1, q1, r1, t1), (p2, q2, r2, t2) = _rigid_pair(f)
    line = _true_line(f, (p1, q1, r1), (p2, q2, r2))
    rng = np.random.default_rng(11)
    xy = rng.uniform(-0.9, 0.9, (400, 2))
    side = xy @ line[:2] + line[2]
    # which side of the image line shows which face: the nearer plane hides the other
    z1 = p1 * xy[:, 0] + q1 * xy[:, 1] + r1
    z2 = p2 * xy[:, 0] + q2 * xy[:, 1] + r2
    on1 = z1 < z2
    assert np.all(np.sign(side[on1]) == np.sign(side[on1][0]))  # the faces meet on the line
    uv1 = fl.image_velocity(xy[on1], p1, q1, r1, *t1, w, f)
    uv2 = fl.image_velocity(xy[~on1], p2, q2, r2, *t2, w, f)
    fit1, fit2 = fl.fit(xy[on1], uv1), fl.fit(xy[~on1], uv2)
    assert float(fit1.residual) < 1e-25 and float(fit2.residual) < 1e-25
    adj = fl.adjacency(fit1.params, fit2.params)
    assert bool(adj.adjacent) and int(adj.lemma) == 2 and adj.result == RESULTS.successful
    _same_line(adj.line, line, 1e-9)
    kappa = fl.relative_depth(adj.line, p1, q1, p2, q2, f)
    np.testing.assert_allclose(kappa, (r2 - r1) / (f + r1), atol=1e-10)
    # eq. (6.14) for the line y = m x + n
    m, n = -adj.line[0] / adj.line[1], -adj.line[2] / adj.line[1]
    np.testing.assert_allclose(kappa, n * (p2 - p1) / (f * m + p1 * n), atol=1e-10)
    np.testing.assert_allclose(kappa, n * (q2 - q1) / (n * q1 - f), atol=1e-10)

    ri = fl.rigid_interpretation(_stack(fit1.params, fit2.params), f)
    assert ri.result == RESULTS.successful
    np.testing.assert_allclose(ri.omega, w, atol=1e-10)
    np.testing.assert_allclose(ri.p, [p1, p2], atol=1e-10)
    np.testing.assert_allclose(ri.q, [q1, q2], atol=1e-10)
    for r in (0.0, 1.0, 3.0):  # Theorem 3: everything up to the one free depth r
        planes = np.asarray(ri.planes(r))
        np.testing.assert_allclose(planes[:, 2] - r, [0.0, (r2 - r1) / (f + r1) * (f + r)], atol=1e-10)
    np.testing.assert_allclose(ri.planes(r1), [[p1, q1, r1], [p2, q2, r2]], atol=1e-10)
    np.testing.assert_allclose(ri.translations(r1), [t1, t2], atol=1e-10)


def test_lemma3_when_fanning_difference_vanishes():
    f = 2.0
    w, (p1, q1, r1, t1), (p2, q2, r2, t2) = _rigid_pair(f, c=0.0)  # c = 0: [K] = 0
    fp1 = fl.flow_parameters(p1, q1, r1, *t1, w, f)
    fp2 = fl.flow_parameters(p2, q2, r2, *t2, w, f)
    adj = fl.adjacency(fp1, fp2)
    assert int(adj.lemma) == 3 and bool(adj.adjacent)
    _same_line(adj.line, _true_line(f, (p1, q1, r1), (p2, q2, r2)), 1e-9)


def test_independent_objects_are_not_adjacent_nor_rigid():
    f = 2.0
    w, (p1, q1, r1, t1), (p2, q2, r2, t2) = _rigid_pair(f)
    fp1 = fl.flow_parameters(p1, q1, r1, *t1, w, f)
    fp2 = fl.flow_parameters(p2, q2, r2, *(t2 + [0.05, -0.02, 0.03]), w + [0.05, 0.0, -0.03], f)
    adj = fl.adjacency(fp1, fp2)
    assert not bool(adj.adjacent) and float(adj.residual) > 1e-2
    ri = fl.rigid_interpretation(_stack(fp1, fp2), f, throw=False)
    assert ri.result == RESULTS.not_rigid


def test_hinged_but_not_rigid():
    # plane 2 swings about the common edge: adjacent (Lemma 2) but no common rotation
    f = 2.0
    w, (p1, q1, r1, t1), (p2, q2, r2, t2) = _rigid_pair(f)
    n1, n2 = np.array([p1, q1, -1.0]), np.array([p2, q2, -1.0])
    d = np.cross(n1, n2)
    X0 = np.linalg.lstsq(np.stack([n1, n2]), [-r1, -r2], rcond=None)[0]  # a point on the edge
    extra = 0.2 * d / np.linalg.norm(d)
    t2b = t2 + np.cross(extra, np.array([0.0, 0.0, r2]) - X0)
    fp1 = fl.flow_parameters(p1, q1, r1, *t1, w, f)
    fp2 = fl.flow_parameters(p2, q2, r2, *t2b, w + extra, f)
    adj = fl.adjacency(fp1, fp2)
    assert bool(adj.adjacent)
    _same_line(adj.line, _true_line(f, (p1, q1, r1), (p2, q2, r2)), 1e-9)
    assert fl.rigid_interpretation(_stack(fp1, fp2), f, throw=False).result == RESULTS.not_rigid


def test_example4_numbers():
    e1 = fl.FlowParameters(-0.061, 0.126, 0.003, -0.134, 0.056, -0.148, 0.112, -0.077)
    e2 = fl.FlowParameters(-0.097, 0.167, -0.176, -0.264, 0.252, -0.006, 0.071, -0.109)
    adj = fl.adjacency(e1, e2)
    assert float(adj.residual) < 0.05  # "satisfied within rounding error"
    m, n = -adj.line[0] / adj.line[1], -adj.line[2] / adj.line[1]
    assert abs(m - (-1.30)) < 0.03 and abs(n - (-0.27)) < 0.01  # y = -1.30 x - 0.27
    ri = fl.rigid_interpretation(_stack(e1, e2), 2.0, rtol=0.05)
    assert ri.result == RESULTS.successful
    np.testing.assert_allclose(np.degrees(ri.omega), [10.0, 10.0, 10.0], atol=0.1)
    np.testing.assert_allclose(ri.p, [0.5, -0.3], atol=0.01)
    np.testing.assert_allclose(ri.q, [0.2, -0.4], atol=0.01)
    # z = -0.3 x - 0.4 y + (0.92 r - 0.16)
    r_of = np.array([float(ri.planes(r)[1, 2]) for r in (0.0, 1.0)])
    np.testing.assert_allclose([r_of[1] - r_of[0], r_of[0]], [0.92, -0.16], atol=0.01)


def test_adjacency_degenerate_and_gradients():
    fp = _fp(EX2)
    adj = fl.adjacency(fp, fp)
    assert adj.result == RESULTS.degenerate and not bool(adj.adjacent)
    assert np.all(np.isfinite(adj.line)) and np.isfinite(adj.residual)
    x = fp.as_array()
    g = jax.grad(
        lambda v: (
            jnp.sum(fl.adjacency(fp, fl.FlowParameters.from_array(v)).line)
            + fl.adjacency(fp, fl.FlowParameters.from_array(v)).residual
        )
    )(x)
    assert np.all(np.isfinite(g))
    with pytest.raises(ValueError, match="n >= 2"):
        fl.rigid_interpretation(fp, 2.0)


# ---------------------------------------------------------------- segmentation


def test_segment_two_planes():
    f = 2.0
    w, (p1, q1, r1, t1), (p2, q2, r2, t2) = _rigid_pair(f)
    fp1 = fl.flow_parameters(p1, q1, r1, *t1, w, f)
    fp2 = fl.flow_parameters(p2, q2, r2, *t2, w, f)
    g = np.linspace(-0.9, 0.9, 16)
    xy = np.stack(np.meshgrid(g, g), -1)
    z1 = p1 * xy[..., 0] + q1 * xy[..., 1] + r1
    z2 = p2 * xy[..., 0] + q2 * xy[..., 1] + r2
    on1 = z1 < z2
    uv = np.where(on1[..., None], fl.flow_field(fp1, xy), fl.flow_field(fp2, xy))
    seg = jax.jit(lambda a, b: fl.segment(a, b, 1e-6, max_regions=3))(xy, uv)
    labels = np.asarray(seg.labels)
    assert np.all(labels >= 0)  # every point in a patch
    assert int(seg.size[2]) == 0 and _codes(seg.result)[2] == _code(RESULTS.insufficient_data)
    for k in range(2):
        params = np.asarray(seg.params.as_array()[k])
        truth = fp1 if np.mean(on1[labels == k]) > 0.5 else fp2
        np.testing.assert_allclose(params, truth.as_array(), atol=1e-9)
        assert _codes(seg.result)[k] == _code(RESULTS.successful)
    # the patches agree with the faces except possibly on the edge itself
    purity = max(np.mean((labels == 0) == on1), np.mean((labels == 0) == ~on1))
    assert purity > 0.97
    # growing from a seed inside face 1 stops at the edge
    i, j = np.argwhere(on1)[len(np.argwhere(on1)) // 2]
    seed = np.zeros(on1.shape, bool)
    seed[max(i - 1, 0) : i + 2, max(j - 1, 0) : j + 2] = True
    seed &= on1
    mask = np.asarray(fl.grow_region(xy, uv, seed, 1e-6))
    assert np.mean(mask[on1]) > 0.9 and np.mean(mask[~on1]) < 0.05


def test_segment_bad_input():
    with pytest.raises(ValueError, match="window"):
        fl.segment(np.zeros((5, 5, 2)), np.zeros((5, 5, 2)), 1e-3, window=2)
    with pytest.raises(ValueError, match=r"\(H, W, 2\)"):
        fl.segment(np.zeros((5, 2)), np.zeros((5, 2)), 1e-3)


# ---------------------------------------------------------------- sensitivity


def test_covariance_matches_monte_carlo():
    f = 2.0
    fp = fl.flow_parameters(0.4, -0.3, 1.0, 0.2, -0.1, 0.5, np.radians([10.0, -5.0, 8.0]), f)
    xy = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (30, 2)))
    uv = fl.flow_field(fp, xy)
    sigma = 1e-4
    cov = fl.covariance(xy, uv, sigma, f)
    assert cov.covariance.shape == (2, 8, 8) and cov.values.shape == (2, 8)
    np.testing.assert_allclose(cov.values, fl.recover(fp, f).as_array(), atol=1e-10)

    def trial(key):
        noisy = uv + sigma * jax.random.normal(key, uv.shape)
        return fl.recover(fl.fit(xy, noisy).params, f).as_array()

    vals = np.asarray(jax.jit(jax.vmap(trial))(jax.random.split(jax.random.PRNGKey(0), 10_000)))
    for s in range(2):
        C = np.cov(vals[:, s].T)
        np.testing.assert_allclose(np.sqrt(np.diag(C)), cov.std[s], rtol=0.1)
        assert np.linalg.norm(C - cov.covariance[s]) < 0.1 * np.linalg.norm(cov.covariance[s])
    # the flow parameters' covariance is sigma^2 (J^T J)^-1 of the linear model
    Ju, Jv = fl._fit.design_rows(xy)
    J = np.concatenate([Ju, Jv])
    np.testing.assert_allclose(cov.params_covariance, sigma**2 * np.linalg.inv(J.T @ J), rtol=1e-8)
    po = fl.covariance(xy, uv, np.full((30, 2), sigma), f, projection="pseudo_orthographic")
    assert po.covariance.shape == (8, 8) and np.all(np.isfinite(po.covariance))
    with pytest.raises(ValueError, match="noise"):
        fl.covariance(xy, uv, np.ones(7), f)


def test_throw_outside_jit_is_one_plain_exception():
    """Eager throw=True raises a ResultError whose message is the result's text (not JAX's CpuCallback)."""
    import jax

    ResultError = sj.ResultError

    xy = np.array([[0.1, 0.2], [0.3, -0.1], [-0.2, 0.05], [0.4, 0.4]])
    w = np.array([1.0, 1.0, 1.0, 0.0])  # 3 weighted points: fewer than the 4 needed
    with pytest.raises(ResultError) as info:
        fl.fit(xy, np.zeros_like(xy), w, throw=True)
    assert str(info.value).startswith("Too few observations")
    assert "RESULTS.insufficient_data, from fit" in str(info.value)
    with pytest.raises(ResultError, match="uninformative"):
        fl.recover(fl.FlowParameters(*([0.0] * 8)), 2.0, throw=True)
    with pytest.raises(Exception, match="Too few observations"):  # under a user's jit: at run time
        jax.block_until_ready(jax.jit(lambda a: fl.fit(a, jnp.zeros_like(a), w, throw=True).rms)(xy))
