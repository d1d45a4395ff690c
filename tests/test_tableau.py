"""The Dormand–Prince tableau: invariants, order conditions, stability polynomial."""
from fractions import Fraction as Fr
from math import factorial

import numpy as np
import pytest

from dea_twin.tableau import DORMAND_PRINCE, ButcherTableau

T = DORMAND_PRINCE


def test_rows_sum_to_nodes_and_weights_sum_to_one():
    for i, row in enumerate(T.a):
        assert sum(row, Fr(0)) == T.c[i]
    assert sum(T.b, Fr(0)) == 1
    assert sum(T.b_hat, Fr(0)) == 1
    assert sum(T.e, Fr(0)) == 0


def test_fsal_and_shape():
    assert T.n_stages == 7
    assert T.fsal
    assert T.c[-1] == 1 and T.b[-1] == 0


def _phi(weights, nodes_power):
    return sum((w * c ** nodes_power for w, c in zip(weights, T.c)), Fr(0))


def _A_dot(vec):
    s = T.n_stages
    out = []
    for i in range(s):
        row = T.a[i]
        out.append(sum((row[j] * vec[j] for j in range(len(row))), Fr(0)))
    return out


@pytest.mark.parametrize("weights,order", [(T.b, 5), (T.b_hat, 4)])
def test_order_conditions(weights, order):
    # bushy trees: Σ b c^(k-1) = 1/k
    for k in range(1, order + 1):
        assert _phi(weights, k - 1) == Fr(1, k)
    c = list(T.c)
    Ac = _A_dot(c)
    Ac2 = _A_dot([x * x for x in c])
    AAc = _A_dot(Ac)
    dot = lambda u, v: sum((x * y for x, y in zip(u, v)), Fr(0))  # noqa: E731
    assert dot(weights, Ac) == Fr(1, 6)
    if order >= 4:
        assert dot(weights, [x * y for x, y in zip(c, Ac)]) == Fr(1, 8)
        assert dot(weights, Ac2) == Fr(1, 12)
        assert dot(weights, AAc) == Fr(1, 24)
    if order >= 5:
        assert dot(weights, [x * x * y for x, y in zip(c, Ac)]) == Fr(1, 10)
        assert dot(weights, [y * y for y in Ac]) == Fr(1, 20)
        assert dot(weights, [x * y for x, y in zip(c, Ac2)]) == Fr(1, 15)
        assert dot(weights, _A_dot([x ** 3 for x in c])) == Fr(1, 20)
        assert dot(weights, [x * y for x, y in zip(c, AAc)]) == Fr(1, 30)
        assert dot(weights, _A_dot([x * y for x, y in zip(c, Ac)])) == Fr(1, 40)
        assert dot(weights, _A_dot(Ac2)) == Fr(1, 60)
        assert dot(weights, _A_dot(AAc)) == Fr(1, 120)
    # the embedded solution really is one order lower: its 5th-order bushy condition fails
    if order == 4:
        assert _phi(weights, 4) != Fr(1, 5) or dot(weights, _A_dot(AAc)) != Fr(1, 120)


def test_stability_polynomial_is_exp_to_fifth_order_plus_1_over_600():
    g = T.stability_coefficients()
    assert g[:6] == [Fr(1, factorial(j)) for j in range(6)]
    assert g[6] == Fr(1, 600)
    assert len(g) == 7


def test_real_axis_stability_limit():
    # |R(-r)| = 1 at r ≈ 3.3066 for DP5
    r = T.stability_radius(-1.0)
    poly = np.polynomial.Polynomial([float(x) for x in T.stability_coefficients()])
    assert abs(abs(poly(-r)) - 1.0) < 1e-9
    assert 3.30 < r < 3.31


def test_arrays_match_fractions():
    A, b, c, e = T.arrays()
    s = T.n_stages
    assert A.shape == (s * s,)
    for i, row in enumerate(T.a):
        for j, v in enumerate(row):
            assert A[i * s + j] == float(v)
        for j in range(i, s):
            assert A[i * s + j] == 0.0
    assert b.tolist() == [float(x) for x in T.b]
    assert np.allclose(e, [float(x) for x in T.e], rtol=0, atol=1e-17)


def test_inconsistent_tableau_rejected():
    with pytest.raises(ValueError, match="does not sum"):
        ButcherTableau("bad", 1, 0, c=(Fr(0), Fr(1, 2)), a=((), (Fr(1, 3),)),
                       b=(Fr(0), Fr(1)), b_hat=(Fr(1), Fr(0)))
