"""The kernelized Stein discrepancy: the formula, and that it separates exact from collapsed sets.

Margins. Over seeds 0-19 (checked once, not in the test), the exact sets below had bootstrap
p-values >= 0.02 and ratios <= 1.6, and every collapsed set had the smallest possible
p-value 1/201 (no bootstrap draw reached its KSD) and a ratio >= 1.6 (Gaussian), 4.9
(half-line atom), 3.2 (one arc). The tests use seed 0 and assert p >= 0.01 (the test
level) for exact sets, p < 0.01 and ratio above the exact sets' worst for collapsed ones.
"""
import numpy as np
import pytest

from drake_svgd.stein.discrepancy import (
    IMQ_BETA,
    SIGNIFICANCE,
    face_weights,
    mean_curvature,
    move_trust,
    stein_discrepancy,
    tangent_normals,
)

KAPPA = 2.0   # von Mises concentration of the circle target


def _imq(x, y, length):
    return (1.0 + np.sum((x - y) ** 2) / length ** 2) ** IMQ_BETA


def _stein_kernel_by_finite_differences(x, y, sx, sy, length, eps=1e-5):
    """k_0 = s_x.s_y k + s_x.grad_y k + s_y.grad_x k + tr grad_x grad_y k, derivatives of
    the IMQ kernel by central differences (independent of the closed form in the module)."""
    d = x.size
    E = np.eye(d) * eps
    k = _imq(x, y, length)
    gx = np.array([(_imq(x + e, y, length) - _imq(x - e, y, length)) / (2 * eps) for e in E])
    gy = np.array([(_imq(x, y + e, length) - _imq(x, y - e, length)) / (2 * eps) for e in E])
    tr = sum((_imq(x + e, y + e, length) - _imq(x + e, y - e, length)
              - _imq(x - e, y + e, length) + _imq(x - e, y - e, length)) / (4 * eps ** 2)
             for e in E)
    return sx @ sy * k + sx @ gy + sy @ gx + tr


def test_ksd_matches_the_definition_term_by_term():
    rng = np.random.default_rng(0)
    X, S = rng.normal(size=(6, 3)), rng.normal(size=(6, 3))
    length = 1.7
    K0 = np.array([[_stein_kernel_by_finite_differences(X[i], X[j], S[i], S[j], length)
                    for j in range(6)] for i in range(6)])
    out = stein_discrepancy(X, S, bandwidth=length, num_bootstrap=0)
    # Finite differences of step 1e-5 on O(1) values: about 1e-9 relative.
    assert out.ksd == pytest.approx(np.sqrt(K0.sum()) / 6, rel=1e-6)
    assert out.reference == pytest.approx(np.sqrt(np.trace(K0)) / 6, rel=1e-6)
    # The diagonal by hand: u = 1, so k_0(x, x) = |s|^2 + (-2 beta) d / l^2 = |s|^2 + 3 / l^2.
    np.testing.assert_allclose(np.diag(K0), np.sum(S * S, axis=1) + 3 / length ** 2,
                               rtol=1e-6)


def test_projected_path_with_no_constraint_rows_equals_the_plain_one():
    # A zero Jacobian has rank 0: P = I, so the (b, n, d) path must give the matrix-product
    # path's value; tiles of 1 and 4 rows must agree with one tile.
    rng = np.random.default_rng(1)
    X, S = rng.normal(size=(9, 3)), rng.normal(size=(9, 3))
    plain = stein_discrepancy(X, S, num_bootstrap=0)
    projected = stein_discrepancy(X, S, equality_jacobian=np.zeros((9, 1, 3)),
                                  num_bootstrap=0, block_size=4)
    tiled = stein_discrepancy(X, S, num_bootstrap=0, block_size=1)
    assert projected.ksd == pytest.approx(plain.ksd, rel=1e-12)
    assert tiled.ksd == pytest.approx(plain.ksd, rel=1e-12)


def test_tangent_normals_span_the_jacobian_rows():
    J = np.array([[[1.0, 1.0, 0.0], [2.0, 2.0, 0.0]]])     # rank 1: one normal (1, 1, 0)/sqrt 2
    N = tangent_normals(J)
    P = np.eye(3) - N[0] @ N[0].T
    np.testing.assert_allclose(P, [[0.5, -0.5, 0], [-0.5, 0.5, 0], [0, 0, 1]], atol=1e-12)


def test_mean_curvature_of_a_circle_and_a_line():
    rng = np.random.default_rng(2)
    theta = rng.uniform(0, 2 * np.pi, 5)
    X = 3.0 * np.c_[np.cos(theta), np.sin(theta)]          # circle of radius 3: -x / 9
    kappa = mean_curvature(lambda Y: (2 * Y)[:, None, :], X)
    np.testing.assert_allclose(kappa, -X / 9.0, atol=1e-8)
    line = mean_curvature(lambda Y: np.tile([[[1.0, -1.0]]], (len(Y), 1, 1)), X)
    np.testing.assert_allclose(line, 0.0, atol=1e-12)


def test_face_weight_vanishes_on_the_face_with_an_inward_gradient():
    # One row g = -x (x >= 0), length 2: w = 1 - exp(-x / 2), dw/dx = exp(-x / 2) / 2.
    x = np.array([0.0, 1.0, -0.5])[:, None]
    w, grad = face_weights(-x, -np.ones((3, 1, 1)), 2.0)
    np.testing.assert_allclose(w, [0.0, 1 - np.exp(-0.5), 0.0], atol=1e-15)
    np.testing.assert_allclose(grad[:, 0], [0.5, 0.5 * np.exp(-0.5), 0.5])


def _gaussian_set(variance):
    return np.sqrt(variance) * np.random.default_rng(0).standard_normal((100, 10))


def test_separates_exact_gaussian_draws_from_a_collapsed_set():
    exact = _gaussian_set(1.0)
    collapsed = _gaussian_set(0.43)      # the variance the collapsed SVGD set had
    good = stein_discrepancy(exact, -exact)
    bad = stein_discrepancy(collapsed, -collapsed)
    assert good.trusted and good.p_value >= SIGNIFICANCE
    assert not bad.trusted and bad.p_value < SIGNIFICANCE
    assert bad.ratio > 1.6 > good.ratio


def _exponential_set(atom):
    x = np.random.default_rng(0).exponential(size=100)
    if atom:
        # 49 % of the particles on the face x = 0, the rest scaled so the mean is 0.54.
        x[:49] = 0.0
        x[49:] *= 0.54 * 100 / x[49:].sum()
    return x[:, None]


def test_separates_exact_exponential_draws_from_an_atom_on_the_face():
    exact, stacked = _exponential_set(False), _exponential_set(True)
    assert stacked.mean() == pytest.approx(0.54)
    score = -np.ones((100, 1))           # f = x, alpha = 1
    good = stein_discrepancy(exact, score, lower=np.zeros(1))
    bad = stein_discrepancy(stacked, score, lower=np.zeros(1))
    assert good.trusted and not bad.trusted
    assert bad.ratio > 4.0 > 1.6 > good.ratio


def test_the_box_face_and_an_inequality_row_are_the_same_face():
    x = _exponential_set(True)
    as_box = stein_discrepancy(x, -np.ones((100, 1)), lower=np.zeros(1), num_bootstrap=0)
    as_row = stein_discrepancy(x, -np.ones((100, 1)), inequalities=-x,
                               inequality_jacobian=-np.ones((100, 1, 1)), num_bootstrap=0)
    assert as_box.ksd == pytest.approx(as_row.ksd, rel=1e-12)


def _circle_set(collapsed):
    theta = np.random.default_rng(0).vonmises(0.0, KAPPA, 100)
    if collapsed:
        theta = 0.25 * theta             # the same particles squeezed onto one arc
    return np.c_[np.cos(theta), np.sin(theta)]


def _circle_discrepancy(X, curvature=True):
    jac = lambda Y: (2 * Y)[:, None, :]   # noqa: E731  h = x1^2 + x2^2 - 1
    return stein_discrepancy(
        X, np.tile([KAPPA, 0.0], (len(X), 1)), equality_jacobian=jac(X),
        curvature=mean_curvature(jac, X) if curvature else None)


def test_separates_exact_von_mises_draws_from_a_set_on_one_arc():
    good = _circle_discrepancy(_circle_set(False))
    bad = _circle_discrepancy(_circle_set(True))
    assert good.trusted and not bad.trusted
    assert bad.ratio > 3.0 > 1.6 > good.ratio


def test_without_the_curvature_term_exact_circle_draws_look_wrong():
    # The documented limit: on a curved set the Stein identity needs kappa. Over seeds 0-4
    # the exact sets' ratio without it was 3.7-4.6 (with it 0.6-1.6).
    assert not _circle_discrepancy(_circle_set(False), curvature=False).trusted


def test_exact_gaussian_on_an_affine_plane_is_trusted():
    # x1 + x2 + x3 = 1, target N(0, I) restricted: mean 1/3, covariance I - 1 1^T / 3.
    rng = np.random.default_rng(0)
    V = np.linalg.svd(np.ones((1, 3)))[2][1:].T              # orthonormal null space
    X = 1 / 3 + rng.standard_normal((100, 2)) @ V.T
    J = np.tile(np.ones((1, 1, 3)), (100, 1, 1))
    assert stein_discrepancy(X, -X, equality_jacobian=J).trusted
    assert not stein_discrepancy(0.5 * X, -0.5 * X, equality_jacobian=J).trusted


def test_bootstrap_is_deterministic_by_rng():
    X = _gaussian_set(1.0)
    a = stein_discrepancy(X, -X, rng=np.random.default_rng(4))
    b = stein_discrepancy(X, -X, rng=np.random.default_rng(4))
    assert a == b


@pytest.mark.parametrize("kwargs, match", [
    (dict(scores=np.zeros((4, 3))), r"`scores` must have the particles' shape \(4, 2\), got "
                                    r"\(4, 3\)"),
    (dict(scores=np.zeros((4, 2)), inequality_mode="clip"),
     r"`inequality_mode` must be 'weight' or 'project', got 'clip'"),
    (dict(scores=np.full((4, 2), np.nan)), r"`X` and `scores` must be finite"),
])
def test_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        stein_discrepancy(np.zeros((4, 2)), **kwargs)


def test_fraction_on_faces_counts_the_stack():
    bad = stein_discrepancy(_exponential_set(True), -np.ones((100, 1)), lower=np.zeros(1))
    good = stein_discrepancy(_exponential_set(False), -np.ones((100, 1)), lower=np.zeros(1))
    assert bad.fraction_on_faces == pytest.approx(0.49) and good.fraction_on_faces == 0.0


def test_bootstrap_p_value_is_calibrated_on_exact_draws():
    # 200 exact sets (n = 50, N(0, I_2)): under a calibrated test the count with p < 0.05
    # is Binomial(200, 0.05), mean 10, sd 3.1; accept 2..20 (about 3 sd each side). A
    # p-value that is always 1 or always tiny fails.
    rng = np.random.default_rng(0)
    p = []
    for k in range(200):
        X = rng.standard_normal((50, 2))
        p.append(stein_discrepancy(X, -X, rng=np.random.default_rng(k)).p_value)
    assert 2 <= int(np.sum(np.array(p) < 0.05)) <= 20


# ------------------------------------------------------------ the cheap verdict from moves
def test_move_trust_by_hand():
    # Two particles that swap places: the last set's variance is 1, each squared jump 4,
    # so the jump ratio is 4 / (2 * 1) = 2 (anti-correlated ends) and the effective size
    # saturates at n; the moments did not move.
    first, last = np.array([[0.0], [2.0]]), np.array([[2.0], [0.0]])
    trust = move_trust(first, last, np.ones(2), 1.0, 5)
    np.testing.assert_allclose(trust.jump_ratio, [2.0])
    assert trust.effective_size == 2.0 and trust.mean_drift == 0.0
    assert trust.spread_drift == 0.0 and trust.trusted
    # Nothing moved: no verdict but "not trusted", with the reasons.
    trust = move_trust(first, first, np.zeros(2), 0.0, 5)
    assert not trust.trusted and trust.never_moved == 1.0
    assert any("did not mix" in r for r in trust.reasons)
    assert any("never moved" in r for r in trust.reasons)


def _ar1_moves(X, rho, rng):
    """An exact N(0, I)-preserving move with start-end correlation rho."""
    return rho * X + np.sqrt(1 - rho ** 2) * rng.standard_normal(X.shape)


@pytest.mark.parametrize("d", [2, 10, 50])
def test_move_trust_passes_a_stationary_set_and_flags_a_collapsed_one(d):
    rng = np.random.default_rng(0)
    n = 100
    # A move that keeps N(0, I) (correlation 0.3 between start and end) leaves an exact set
    # trusted in 20 seeds: the drifts' limit, 4 i.i.d. standard errors, is well above the
    # largest of d coordinates for two sets that are even positively correlated.
    for _ in range(20):
        X = rng.standard_normal((n, d))
        trust = move_trust(X, _ar1_moves(X, 0.3, rng), np.ones(n), 0.5, 20)
        assert trust.trusted, trust.reasons
    # The same move from a set with variance 0.45 (SVGD's collapse at d = 10, n = 100)
    # brings its variance to 0.95: log 2.1 = 0.75 per coordinate, 3.7 standard errors in
    # one coordinate and 3.7 sqrt(d) in the total variance.
    X = np.sqrt(0.45) * rng.standard_normal((n, d))
    trust = move_trust(X, _ar1_moves(X, 0.3, rng), np.ones(n), 0.5, 20)
    assert not trust.trusted and trust.spread_drift > 4.0
    assert any("spread drifted" in r for r in trust.reasons)
