"""The report plot, the operation counts and the Table 1 benchmark."""

import json
import struct

from csm.client import open_table
from csm.tablegen.cost import count_operations
from csm.tablegen.report import dependency_map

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
    """Counted on paper from the tiny table's groups, not from cost.py's formulas.

    Groups (quantity, axes, entries): G [harmonic 3] 1; G [harmonic 3, polynomial 2] 1; J [] 2;
    J [polynomial 3] 1; C [] 4; C [polynomial 3] 2.
    Contractions, N R multiplications and (N - 1) R additions per axis of N points over R values left:
      G.0: 3x1 = 3 / 2; G.0-1: 3x2 = 6 / 4, then 2x1 = 2 / 1; J.1: 3 / 2; C.1: 3x2 = 6 / 4.
      Sum 20 multiplications, 13 additions.
    Axis weights, once per distinct axis: harmonic 3: 3 divisions, 9 additions, 6 sines; polynomial 2:
      2x1 = 2 / 2; polynomial 3: 3x2 = 6 / 6. Sum 11 multiplications, 17 additions.
    Assembly for n = 2 (3 upper-triangle pairs): J qdd 4 / 4; pair products 3, one doubled: 4; C_i times
      the pairs 2x3 = 6 / 6; friction 2 / 4. Sum 16 multiplications, 14 additions.
    """
    table = open_table(TEST_DATA / "tiny.csm")
    assert count_operations(table, include_assembly=False) == (31, 30, 6)
    assert count_operations(table) == (31 + 16, 30 + 14, 6)


def test_table1_benchmark_runs(tmp_path):
    out = tmp_path / "t1.json"
    r = run_cli("bench.table1", "--quick", "--workers", "1", "--json", out)
    assert r.returncode == 0, r.stderr
    assert (
        "| exact |" in r.stdout and "| grid, 3 points per axis |" in r.stdout and "| 852 | 738 |" in r.stdout
    )
    rows = json.loads(out.read_text())
    assert rows[0]["max_error"] < 1e-9 < rows[1]["max_error"]
