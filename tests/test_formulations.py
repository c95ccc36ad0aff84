"""The review's Table 1 formulations: each reproduces Pinocchio's rnea, and the counter counts what runs."""

from __future__ import annotations

import numpy as np
import pytest

from bench.formulations import FORMULATIONS, dh
from bench.formulations.run import fit_exponent, measure, sweep
from bench.formulations.scalar import Counted, count, dot, matmul, value


def test_the_counter_counts_a_dot_product_and_a_matrix_product():
    a, b = [Counted(x) for x in (1.0, 2.0, 3.0, 4.0)], [Counted(x) for x in (5.0, 6.0, 7.0, 8.0)]
    with count() as ops:
        assert value(dot(a, b)) == 70.0
    assert (ops.multiplications, ops.additions, ops.trig) == (4, 3, 0)
    m = [[Counted(3.0 * r + c) for c in range(3)] for r in range(3)]
    with count() as ops:
        p = matmul(m, m)
    assert (ops.multiplications, ops.additions) == (27, 18)
    ref = np.arange(9.0).reshape(3, 3) @ np.arange(9.0).reshape(3, 3)
    np.testing.assert_array_equal([[value(x) for x in row] for row in p], ref)


def test_constants_are_folded_and_exact_zeros_and_ones_are_free():
    x = Counted(2.0)
    with count() as ops:
        y = (x * 0.0 + x * 1.0 - 0.0) * -1.0  # nothing to do but a sign
        z = 3.0 * 4.0 + x  # the constant product is folded; one addition
    assert value(y) == -2.0 and value(z) == 14.0
    assert (ops.multiplications, ops.additions) == (0, 1)
    from bench.formulations.scalar import cos, sin

    with count() as ops:
        sin(x), cos(x), sin(0.5)  # a constant angle is precomputed
    assert ops.trig == 2


def test_the_dh_model_is_the_puma_of_the_reference_table():
    qn = [0, np.pi / 4, np.pi, 0, np.pi / 4, 0]
    g = dh.puma560().rnea(qn, np.zeros(6), np.zeros(6))
    np.testing.assert_allclose(g, [0, 31.6399, 6.0351, 0, 0.0283, 0], atol=1e-4)


@pytest.mark.parametrize("name", list(FORMULATIONS))
def test_each_formulation_reproduces_rnea_on_the_puma_and_random_chains(name):
    rows = [measure(name, dh.puma560(), seed=s) for s in range(3)]
    for n in range(2, 13):
        for kind, prismatic in (("revolute", [False] * n), ("mixed", [i % 2 == 1 for i in range(n)])):
            rows.append(measure(name, dh.random_chain(n, 100 * n + len(kind), prismatic), seed=n))
    worst = max(r["max_rel_error_vs_rnea"] for r in rows)
    assert worst <= 1e-10, f"{name}: {worst:.2e}"
    assert all(r["multiplications"] > 0 and r["additions"] > 0 for r in rows)


def test_growth_follows_the_structure_of_each_formulation():
    rows = sweep(range(4, 13, 2))
    exps = {name: fit_exponent(rows, name) for name in FORMULATIONS}
    assert exps["Uicker/Kahn, Lagrangian with 4x4 matrices"] > 3.3
    assert 1.8 < exps["Waters, backward-recursive Lagrangian"] < 2.3
    for name in (
        "Hollerbach, forward-recursive Lagrangian, 4x4",
        "recursive Newton-Euler (Luh, Walker, Paul)",
    ):
        assert exps[name] < 1.5, (name, exps[name])
    assert 2.3 < exps["Raibert/Horn configuration space method"] < 3.1
    # at n = 6, as in the review: Uicker/Kahn costs the most and CSM the least
    six = {r["formulation"]: r["multiplications"] for r in rows if r["n"] == 6}
    assert min(six, key=six.get) == "Raibert/Horn configuration space method"
    assert max(six, key=six.get) == "Uicker/Kahn, Lagrangian with 4x4 matrices"


def test_the_bench_writes_the_json_and_the_plot(tmp_path):
    from bench.table1 import formulations

    rows = formulations(tmp_path / "t1.json", tmp_path / "t1.png", ns=range(2, 5))
    import json

    doc = json.loads((tmp_path / "t1.json").read_text())
    assert doc == rows and len(doc) == 3 * len(FORMULATIONS)
    assert set(doc[0]) == {
        "formulation",
        "n",
        "multiplications",
        "additions",
        "trig",
        "max_rel_error_vs_rnea",
    }
    assert (tmp_path / "t1.png").read_bytes()[:4] == b"\x89PNG"


def test_the_yang_tzeng_design_leaves_a_table_of_a_few_numbers(tmp_path):
    """Every axis through one point, every centre of mass there, isotropic inertias: tablegen finds G and most
    of C constant (zero) and drops their axes; what is left costs a fraction of the PUMA's table."""
    from csm.client import open_table
    from csm.tablegen import build_table, load_urdf

    from bench.formulations.csm import table_torque
    from bench.formulations.scalar import Counted, count, value

    root = dh.__file__.rsplit("/bench/", 1)[0]
    robot = load_urdf(f"{root}/data/yang_tzeng.urdf", drives=None)
    build_table(robot, tmp_path / "yt.csm", workers=1, verify_samples=200, representation="stored")
    table = open_table(tmp_path / "yt.csm")
    assert all(not g.axes and not np.abs(g.values).any() for g in table.groups if g.quantity == "G")
    joints = {a.joint for g in table.groups for a in g.axes}
    assert joints == {1, 2, 3, 4}  # neither the first joint nor the last moves any term
    assert table._plan.nnz < 150  # the PUMA's table has 808
    q, qd, qdd = np.random.default_rng(0).uniform(-2, 2, (3, 6))
    np.testing.assert_allclose(table.torque(q, qd, qdd), robot.rnea(q, qd, qdd), atol=1e-12)
    with count() as ops:
        tau = table_torque(table, *([Counted(x) for x in v] for v in (q, qd, qdd)))
    np.testing.assert_allclose([value(x) for x in tau], table.torque(q, qd, qdd), atol=1e-13)
    assert ops.multiplications < 400 and ops.trig == 8
