"""Per-axis rules: nodes are reproduced, and each rule is exact on the functions it is built for."""

import itertools
import math

import numpy as np
import pytest
from csm.client import Axis, RangeError
from csm.client.interpolation import evaluate_group
from hypothesis import given, settings
from hypothesis import strategies as st

finite = st.floats(-20, 20, allow_nan=False)


def trig_poly(coeffs, x, degree):
    out = coeffs[0] * np.ones_like(x)
    for k in range(1, degree + 1):
        out = out + coeffs[2 * k - 1] * np.cos(k * x) + coeffs[2 * k] * np.sin(k * x)
    return out


@settings(max_examples=60, deadline=None)
@given(
    points=st.integers(2, 12),
    lower=st.floats(-4, 1),
    span=st.floats(0.1, 6),
    periodic=st.booleans(),
    seed=st.integers(0, 2**32 - 1),
)
def test_linear_reproduces_nodes(points, lower, span, periodic, seed):
    axis = Axis(0, "linear", points, lower, lower + (2 * math.pi if periodic else span), periodic, "j")
    values = np.random.default_rng(seed).normal(size=(points, 3))
    got = evaluate_group((axis,), values, axis.nodes[:, None])
    np.testing.assert_allclose(got, values, rtol=0, atol=1e-12 * np.abs(values).max())


@settings(max_examples=60, deadline=None)
@given(points=st.sampled_from([3, 5, 7]), lower=st.floats(-7, 7), seed=st.integers(0, 2**32 - 1))
def test_harmonic_reproduces_nodes_exactly(points, lower, seed):
    axis = Axis(0, "harmonic", points, lower, lower + 2 * math.pi, True, "j")
    values = np.random.default_rng(seed).normal(size=(points, 2))
    got = evaluate_group((axis,), values, axis.nodes[:, None])
    np.testing.assert_array_equal(got, values)


@settings(max_examples=60, deadline=None)
@given(
    points=st.sampled_from([3, 5, 7]),
    lower=st.floats(-7, 7),
    coeffs=st.lists(st.floats(-5, 5), min_size=7, max_size=7),
    x=st.lists(st.floats(-50, 50), min_size=1, max_size=20),
)
def test_harmonic_is_exact_for_trig_polynomials_of_its_degree(points, lower, coeffs, x):
    degree = (points - 1) // 2
    axis = Axis(0, "harmonic", points, lower, lower + 2 * math.pi, True, "j")
    values = trig_poly(coeffs, axis.nodes, degree)[:, None]
    xs = np.array(x)
    got = evaluate_group((axis,), values, xs[:, None])[:, 0]
    np.testing.assert_allclose(got, trig_poly(coeffs, xs, degree), atol=1e-11 * (1 + np.abs(coeffs).sum()))


@settings(max_examples=60, deadline=None)
@given(
    points=st.integers(2, 5),
    lower=st.floats(-2, 1),
    span=st.floats(0.05, 3),
    coeffs=st.lists(st.floats(-5, 5), min_size=5, max_size=5),
    t=st.lists(st.floats(0, 1), min_size=1, max_size=20),
)
def test_polynomial_is_exact_for_its_degree(points, lower, span, coeffs, t):
    axis = Axis(0, "polynomial", points, lower, lower + span, False, "j")
    c = np.array(coeffs[:points])
    values = np.polyval(c, axis.nodes)[:, None]
    xs = lower + span * np.array(t)
    got = evaluate_group((axis,), values, xs[:, None])[:, 0]
    scale = 1 + np.abs(c).sum() * max(1, abs(lower) + span) ** (points - 1)
    np.testing.assert_allclose(got, np.polyval(c, xs), atol=1e-10 * scale)


def test_linear_is_exact_for_multilinear_functions():
    axes = (Axis(0, "linear", 4, -1, 2, False, "a"), Axis(2, "linear", 3, 0, 2 * math.pi, True, "b"))
    rng = np.random.default_rng(0)
    c = rng.normal(size=4)

    def f(x, y):
        return c[0] + c[1] * x + c[2] * y + c[3] * x * y

    grid = np.array([[f(x, y) for y in axes[1].nodes] for x in axes[0].nodes])[..., None]
    # Inside one periodic cell the function is bilinear in (x, y) only away from the wrap-around cell.
    q = np.zeros((50, 3))
    q[:, 0] = rng.uniform(-1, 2, 50)
    q[:, 2] = rng.uniform(0, axes[1].nodes[-1], 50)
    np.testing.assert_allclose(evaluate_group(axes, grid, q)[:, 0], f(q[:, 0], q[:, 2]), atol=1e-12)


def test_periodic_axes_wrap():
    axis = Axis(0, "harmonic", 5, 0.3, 0.3 + 2 * math.pi, True, "j")
    values = np.random.default_rng(1).normal(size=(5, 4))
    x = np.array([0.1, 1.7, -2.5])
    a = evaluate_group((axis,), values, x[:, None])
    b = evaluate_group((axis,), values, (x + 6 * math.pi)[:, None])
    np.testing.assert_allclose(a, b, atol=1e-12)


def test_tensor_product_of_rules_is_exact():
    axes = (
        Axis(0, "harmonic", 5, 0.0, 2 * math.pi, True, "r"),
        Axis(1, "polynomial", 3, -0.5, 0.5, False, "p"),
        Axis(2, "harmonic", 3, 1.0, 1.0 + 2 * math.pi, True, "g"),
    )

    def f(q):
        return (
            (np.cos(2 * q[..., 0]) + 0.3 * np.sin(q[..., 0]))
            * (1 + q[..., 1] - 2 * q[..., 1] ** 2)
            * (0.5 + np.cos(q[..., 2] - 0.2))
        )

    nodes = np.array(list(itertools.product(*(a.nodes for a in axes))))
    values = f(nodes).reshape(5, 3, 3, 1)
    q = np.random.default_rng(2).uniform([-9, -0.5, -9], [9, 0.5, 9], size=(200, 3))
    np.testing.assert_allclose(evaluate_group(axes, values, q)[:, 0], f(q), atol=1e-12)


def test_open_axis_refuses_positions_outside_its_range():
    axis = Axis(3, "linear", 5, -1.0, 1.0, False, "wrist_3")
    with pytest.raises(RangeError, match=r"joint 'wrist_3' q=1\.5 outside table range \[-1, 1\]"):
        axis.weights(np.array([0.0, 1.5]))
    # Round-off past the end is clamped, not refused.
    axis.weights(np.array([1.0 + 1e-12]))


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(rule="cubic", points=4, periodic=False),
        dict(rule="harmonic", points=4, periodic=True),
        dict(rule="harmonic", points=5, periodic=False),
        dict(rule="polynomial", points=3, periodic=True),
        dict(rule="linear", points=1, periodic=False),
    ],
)
def test_invalid_axes_are_refused(kwargs):
    with pytest.raises(ValueError):
        Axis(0, lower=0.0, upper=1.0, name="j", **kwargs)


def test_constant_group_broadcasts():
    values = np.array([1.0, 2.0])
    got = evaluate_group((), values, np.zeros((3, 2)))
    np.testing.assert_array_equal(got, [[1, 2]] * 3)


def test_large_batches_are_chunked_consistently():
    axes = tuple(Axis(j, "harmonic", 5, 0.0, 2 * math.pi, True, str(j)) for j in range(4))
    values = np.random.default_rng(4).normal(size=(5, 5, 5, 5, 30))
    q = np.random.default_rng(5).uniform(-4, 4, size=(300, 4))
    whole = evaluate_group(axes, values, q)
    one_by_one = np.concatenate([evaluate_group(axes, values, q[i : i + 1]) for i in range(0, 300, 37)])
    np.testing.assert_allclose(whole[::37], one_by_one, atol=1e-12)
