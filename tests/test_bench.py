"""The benchmark runs end to end in its quick mode (figures are not checked: machines are noisy)."""

import json

from .conftest import run_cli


def test_quick_benchmark_runs(tmp_path):
    out = tmp_path / "bench.json"
    r = run_cli("bench", "--quick", "--count", "100", "--json", out, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    res = json.loads(out.read_text())
    rt = res["round_trip"]
    assert rt["csm"]["n"] >= 100 and rt["echo"]["n"] >= 100 and rt["p50_ratio"] > 0
    assert rt["request_bytes"] == 1 + 18 * 8
    assert set(rt["batches"]) == {"1", "10", "100", "1000"}
    assert len(rt["concurrent"]) == 4
    assert res["recording"]["sent"] > 0 and res["recording"]["lost"] >= 0
    # the interpreter and the generated kernel each measured (a generated kernel used to make the
    # interpreter's row vanish), and the numpy reference
    assert {"exact/compiled", "exact/generated", "exact/numpy"} <= set(res["in_process"]), res["in_process"]
    assert "round trip p50, one state" in r.stdout
