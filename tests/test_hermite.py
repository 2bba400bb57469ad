"""The 1-D bases and their tensor products: nodality, partition of unity, cubic reproduction, derivatives."""

import itertools

import numpy as np
import pytest
import torch

from facemorph.mesh import hermite


def _xi(n, d=1, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, d, generator=g, dtype=dtype)


def test_hermite_formulas_match_design():
    x = torch.linspace(-0.5, 1.5, 41, dtype=torch.float64)
    f = hermite.hermite_1d(x)
    torch.testing.assert_close(f[:, 0, 0], 1 - 3 * x**2 + 2 * x**3)
    torch.testing.assert_close(f[:, 0, 1], x * (x - 1) ** 2)
    torch.testing.assert_close(f[:, 1, 0], x**2 * (3 - 2 * x))
    torch.testing.assert_close(f[:, 1, 1], x**2 * (x - 1))


def test_nodality_1d():
    x = torch.tensor([0.0, 1.0], dtype=torch.float64)
    f, df = hermite.hermite_1d(x), hermite.hermite_1d(x, 1)
    # value functions: 1 at own node, 0 at the other; zero slope at both ends
    torch.testing.assert_close(f[:, :, 0], torch.eye(2, dtype=torch.float64))
    torch.testing.assert_close(df[:, :, 0], torch.zeros(2, 2, dtype=torch.float64))
    # derivative functions: zero value, unit slope at own node
    torch.testing.assert_close(f[:, :, 1], torch.zeros(2, 2, dtype=torch.float64))
    torch.testing.assert_close(df[:, :, 1], torch.eye(2, dtype=torch.float64))


@pytest.mark.parametrize("basis", [("hermite",) * 3, ("hermite",) * 2, ("linear",) * 3, ("hermite", "hermite", "linear")])
def test_tensor_nodality(basis):
    """At local node n, DOF (n, k) has ξ-derivative multi-index k equal to 1 and all others 0."""
    d = len(basis)
    multis = hermite.label_multi_indices(basis)
    nl = len(multis)
    for n in range(2**d):
        xi = torch.tensor([[float((n >> i) & 1) for i in range(d)]], dtype=torch.float64)
        B = hermite.tensor_basis(basis, xi, multis)[0]  # (M, L)
        expect = torch.zeros(nl, 2**d * nl, dtype=torch.float64)
        for k in range(nl):
            expect[k, n * nl + k] = 1
        torch.testing.assert_close(B, expect, atol=1e-14, rtol=0)


@pytest.mark.parametrize("basis", [("hermite",) * 3, ("hermite",) * 2, ("linear",) * 3])
def test_partition_of_unity(basis):
    xi = _xi(200, len(basis))
    B = hermite.tensor_basis(basis, xi)[:, 0]
    nl = len(hermite.label_multi_indices(basis))
    values = B.reshape(200, 2 ** len(basis), nl)[..., 0]
    torch.testing.assert_close(values.sum(-1), torch.ones(200, dtype=torch.float64))


def test_label_multi_indices_zinc_order():
    m = hermite.label_multi_indices(("hermite",) * 3)
    assert [hermite.LABEL_NAMES[hermite.label_index(a)] for a in m] == list(hermite.LABEL_NAMES)
    assert m[3] == (1, 1, 0) and m[7] == (1, 1, 1)
    assert hermite.label_multi_indices(("hermite", "hermite", "linear")) == ((0, 0, 0), (1, 0, 0), (0, 1, 0), (1, 1, 0))


def test_reproduces_tricubic_polynomials_exactly():
    """Nodal values/derivatives of a polynomial of degree <= 3 per direction interpolate it exactly."""
    rng = np.random.default_rng(1)
    coef = torch.as_tensor(rng.normal(size=(4, 4, 4)), dtype=torch.float64)

    def p(x, a=(0, 0, 0)):
        # ∂^a of Σ c_ijk x^i y^j z^k
        out = torch.zeros(x.shape[0], dtype=torch.float64)
        for i, j, k in itertools.product(range(4), repeat=3):
            powers = (i, j, k)
            term = coef[i, j, k] * torch.ones_like(out)
            for dd, (pw, ad) in enumerate(zip(powers, a)):
                if ad > pw:
                    term = term * 0
                    break
                fac = float(np.prod(range(pw - ad + 1, pw + 1))) if ad else 1.0
                term = term * fac * x[:, dd] ** (pw - ad)
            out = out + term
        return out

    basis = ("hermite",) * 3
    multis = hermite.label_multi_indices(basis)
    corners = torch.tensor([[float((n >> i) & 1) for i in range(3)] for n in range(8)], dtype=torch.float64)
    X = torch.stack([p(corners, m) for m in multis], 1).reshape(-1)  # node-major (8, 8)
    xi = _xi(300, 3)
    for a in [(0, 0, 0), (1, 0, 0), (0, 2, 1), (3, 0, 0), (1, 1, 1), (3, 3, 3), (2, 2, 2)]:
        B = hermite.tensor_basis(basis, xi, [a])[:, 0]
        torch.testing.assert_close(B @ X, p(xi, a), atol=1e-10, rtol=1e-10)


@pytest.mark.parametrize("order", [0, 1, 2])
def test_derivatives_match_finite_differences_1d(order):
    x = torch.linspace(0.05, 0.95, 19, dtype=torch.float64)
    h = 1e-6
    fd = (hermite.hermite_1d(x + h, order) - hermite.hermite_1d(x - h, order)) / (2 * h)
    torch.testing.assert_close(hermite.hermite_1d(x, order + 1), fd, atol=1e-8, rtol=1e-7)
    fdl = (hermite.lagrange_1d(x + h, order) - hermite.lagrange_1d(x - h, order)) / (2 * h)
    torch.testing.assert_close(hermite.lagrange_1d(x, order + 1), fdl, atol=1e-8, rtol=1e-7)
    assert torch.all(hermite.hermite_1d(x, 4) == 0)


def test_mixed_derivatives_to_third_order_match_finite_differences():
    basis = ("hermite",) * 3
    xi = _xi(20, 3, seed=3)
    h = 1e-5
    for a in itertools.product(range(3), repeat=3):
        for d in range(3):
            up = list(a)
            up[d] += 1
            e = torch.zeros(3, dtype=torch.float64)
            e[d] = h
            fd = (hermite.tensor_basis(basis, xi + e, [a]) - hermite.tensor_basis(basis, xi - e, [a])) / (2 * h)
            torch.testing.assert_close(hermite.tensor_basis(basis, xi, [tuple(up)]), fd, atol=1e-6, rtol=1e-6)


def test_gradcheck_wrt_xi():
    xi = _xi(6, 3).requires_grad_(True)
    for a in [(0, 0, 0), (1, 0, 0), (1, 1, 1), (2, 0, 1)]:
        assert torch.autograd.gradcheck(lambda x: hermite.tensor_basis(("hermite",) * 3, x, [a]), (xi,))


def test_batched_equals_loop():
    basis = ("hermite",) * 3
    xi = _xi(24, 3).reshape(2, 3, 4, 3)
    derivs = [(0, 0, 0), (0, 1, 0), (1, 0, 1)]
    B = hermite.tensor_basis(basis, xi, derivs)
    assert B.shape == (2, 3, 4, 3, 64)
    for idx in itertools.product(range(2), range(3), range(4)):
        torch.testing.assert_close(B[idx], hermite.tensor_basis(basis, xi[idx][None], derivs)[0])


def test_shape_errors():
    with pytest.raises(ValueError, match="last dimension"):
        hermite.tensor_basis(("hermite",) * 3, torch.zeros(4, 2))
    with pytest.raises(ValueError, match="unknown basis"):
        hermite.basis_1d("q.Lagrange", torch.zeros(3))
    with pytest.raises(ValueError, match="length"):
        hermite.tensor_basis(("hermite",) * 3, torch.zeros(4, 3), [(1, 0)])


@pytest.mark.parametrize("n", [1, 3, 5])
def test_gauss_rule_exactness(n):
    pts, w = hermite.gauss_rule(3, n)
    assert pts.shape == (n**3, 3) and torch.isclose(w.sum(), torch.tensor(1.0, dtype=torch.float64))
    deg = 2 * n - 1
    # ∫_0^1 x^a y^b z^c = 1/((a+1)(b+1)(c+1)) for degrees up to 2n-1 per direction
    for a, b, c in [(deg, 0, 0), (0, deg, 1), (deg, deg, deg)]:
        val = (w * pts[:, 0] ** a * pts[:, 1] ** b * pts[:, 2] ** c).sum()
        torch.testing.assert_close(val, torch.tensor(1 / ((a + 1) * (b + 1) * (c + 1)), dtype=torch.float64))
    # ξ1 fastest
    if n > 1:
        assert pts[0, 0] < pts[1, 0] and pts[0, 1] == pts[1, 1]
