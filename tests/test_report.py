"""The report plot, the operation counts and the Table 1 benchmark."""

import json
import struct

import numpy as np

from client import open_table
from tablegen.cost import count_operations
from tablegen.report import dependency_map

from .conftest import PUMA_URDF, TEST_DATA, run_cli


def test_report_draws_a_png(tmp_path, puma_table):
    out = tmp_path / "report.png"
    r = run_cli("tablegen", "report", puma_table, "--urdf", PUMA_URDF, "-o", out, "--samples", "200")
    assert r.returncode == 0, r.stderr
    raw = out.read_bytes()
    assert raw[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = struct.unpack(">II", raw[16:24])
    assert width > 800 and height > 400


def test_dependency_map_of_the_puma(puma_table):
    dep = dependency_map(open_table(puma_table))
    assert dep.shape == (153, 6)
    assert not dep[:, 0].any() and not dep[:, 5].any()  # nothing depends on joints 1 and 6
    assert dep[1, 1:5].all()  # G_2 depends on joints 2 to 5


def test_operation_count_of_a_tiny_table_by_hand():
    table = open_table(TEST_DATA / "tiny.csm")
    n, tri = 2, 3
    mults = adds = 0
    ops = count_operations(table, include_assembly=False)
    # Each group contracts its axes in turn: N * R multiplications for R values left.
    for g in table.groups:
        shape = [a.points for a in g.axes] + [len(g.entries)]
        for i in range(len(g.axes)):
            rest = int(np.prod(shape[i + 1 :]))
            mults += shape[i] * rest
            adds += (shape[i] - 1) * rest
    weights_m = sum(
        a.points if a.rule == "harmonic" else a.points * (a.points - 1)
        for a in {(a.joint, a.rule, a.points): a for g in table.groups for a in g.axes}.values()
    )
    assert ops.multiplications == mults + weights_m
    full = count_operations(table)
    assert full.multiplications - ops.multiplications == n * n + tri + (tri - n) + n * tri + n
    assert full.additions - ops.additions == n * n + n * tri + 2 * n


def test_table1_benchmark_runs(tmp_path):
    out = tmp_path / "t1.json"
    r = run_cli("bench.table1", "--quick", "--workers", "1", "--json", out)
    assert r.returncode == 0, r.stderr
    assert (
        "| exact |" in r.stdout and "| grid, 3 points per axis |" in r.stdout and "| 852 | 738 |" in r.stdout
    )
    rows = json.loads(out.read_text())
    assert rows[0]["max_error"] < 1e-9 < rows[1]["max_error"]
