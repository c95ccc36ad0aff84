"""The lagrangian representation: velocity terms from the mass matrix's coefficients, against Pinocchio."""

from __future__ import annotations

import numpy as np
import pytest
from csm.client import _lagrange
from csm.client.table import open_table

from tests.chains import chain_table, chain_urdf


def _j_groups(table):
    return [(g.entries, g.axes, coef) for g, _, _, coef in table._plan.records if g.quantity == "J"]


def _states(robot, count, seed=0):
    rng = np.random.default_rng(seed)
    lo = np.array([j.lower for j in robot.joints])
    hi = np.array([j.upper for j in robot.joints])
    n = robot.dof
    return rng.uniform(lo, hi, (count, n)), rng.uniform(-3, 3, (count, n)), rng.uniform(-10, 10, (count, n))


def _check(table, robot, count=50):
    n = table.dof
    q, qd, qdd = _states(robot, count)
    m, c = _lagrange.velocity_torque(_j_groups(table), n, q, qd)
    iu = np.triu_indices(n)
    full = np.zeros((count, n, n))
    full[:, iu[0], iu[1]] = m
    full[:, iu[1], iu[0]] = m
    tau = table.gravity(q) + np.einsum("bij,bj->bi", full, qdd) + c
    ref = np.stack([robot.rnea(q[s], qd[s], qdd[s]) for s in range(count)])
    scale = max(1.0, float(np.abs(ref).max()))
    assert np.max(np.abs(tau - ref)) < 1e-12 * scale
    # the Christoffel symbols are the stored C_i
    _, dm = _lagrange.mass_and_derivatives(_j_groups(table), n, q[:10])
    stored = table.terms(q[:10]).C[:, :, iu[0], iu[1]]
    assert np.max(np.abs(_lagrange.christoffel(dm, n) - stored)) < 1e-12 * max(
        1.0, float(np.abs(stored).max())
    )


def test_velocity_torque_from_the_puma_mass_matrix_is_rnea(puma_table, puma_robot):
    _check(open_table(puma_table), puma_robot)


def test_velocity_torque_of_a_chain_with_prismatic_joints_is_rnea(tmp_path_factory):
    # polynomial axes: the derivative of t^m in node coordinates carries the axis's scale
    urdf = chain_urdf(
        11, 4, ["prismatic", "revolute", "prismatic", "continuous"], [False, True, False, False]
    )
    robot, path = chain_table(tmp_path_factory, urdf)
    table = open_table(path)
    assert any(a.rule == "polynomial" for g in _j_groups(table) for a in g[1])
    _check(table, robot)


def test_a_wrong_derivative_is_seen(puma_table, puma_robot, monkeypatch):
    # the control: the check above sees a basis derivative off by a sign
    real = _lagrange.basis

    def flipped(axis, x):
        b, db = real(axis, x)
        return b, -db

    monkeypatch.setattr(_lagrange, "basis", flipped)
    with pytest.raises(AssertionError):
        _check(open_table(puma_table), puma_robot)


def test_cost_counts_the_torque_of_each_representation():
    # one J group of 2 rows (3 edges) and 4 coefficients on 2 joints; one C group, left out when lagrangian
    groups = [("J", 2, 2, 3, 4), ("C", 2, 3, 4, 9), ("G", 1, 2, 2, 2)]
    stored = _lagrange.cost(groups, 2, False)
    lag = _lagrange.cost(groups, 2, True)
    assert stored.coefficients == 15 and lag.coefficients == 6
    assert stored.flops == (3 + 8) + (4 + 18) + (2 + 4) + 4 * 3 + 2 * 2 * 3
    assert lag.flops == (30 + 24) + (2 + 4) + 8 * 3
