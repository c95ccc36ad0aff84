"""Building tables with Pinocchio: exactness, dependency detection, grids, and the tablegen CLI."""

import itertools
import json

import numpy as np
import pytest
from csm.client import open_table
from csm.tablegen import (
    BuildError,
    ModelError,
    Sampler,
    VerificationError,
    build_table,
    detect_dependencies,
    load_urdf,
    verify_table,
)
from hypothesis import HealthCheck, given, settings

from .chains import chain_urdf, chains
from .conftest import PUMA_URDF, exact_bound, run_cli


def test_exact_puma_reproduces_rnea(puma_table, puma_robot):
    table = open_table(puma_table)
    res = verify_table(table, puma_robot, samples=2000, seed=11)
    assert res.ok
    assert np.all(res.max_abs <= exact_bound(table))
    assert table.nbytes < 1_000_000


def test_exact_sample_manipulator_reproduces_rnea(sample_robot, tmp_path):
    build_table(sample_robot, tmp_path / "s.csm", workers=1, verify_samples=100)
    table = open_table(tmp_path / "s.csm")
    assert table.robot == "sample_manipulator"
    res = verify_table(table, sample_robot, samples=10_000, seed=5)
    assert np.all(res.max_abs <= exact_bound(table)), res.max_abs


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(urdf=chains())
def test_exact_random_chains_reproduce_rnea(urdf, tmp_path_factory):
    d = tmp_path_factory.mktemp("chain")
    (d / "c.urdf").write_text(urdf)
    robot = load_urdf(d / "c.urdf")
    build_table(robot, d / "c.csm", workers=1, verify_samples=50)
    table = open_table(d / "c.csm")
    res = verify_table(table, robot, samples=10_000, seed=2)
    assert np.all(res.max_abs <= exact_bound(table)), (res.max_abs, urdf)


def test_terms_match_pinocchio_at_random_configurations(puma_table, puma_robot):
    import pinocchio as pin

    table = open_table(puma_table)
    q = np.random.default_rng(8).uniform(-3, 3, size=(20, 6))
    terms = table.terms(q)
    s = Sampler(puma_robot)
    data = puma_robot.model.createData()
    for i in range(len(q)):
        np.testing.assert_allclose(
            terms.G[i], pin.computeGeneralizedGravity(puma_robot.model, data, q[i]), atol=1e-12
        )
        m = pin.crba(puma_robot.model, data, q[i])
        np.testing.assert_allclose(terms.J[i], np.triu(m) + np.triu(m, 1).T, atol=1e-12)
        qd = np.random.default_rng(i).normal(size=6)
        vel = pin.rnea(puma_robot.model, data, q[i], qd, np.zeros(6)) - terms.G[i]
        np.testing.assert_allclose(np.einsum("ijk,j,k->i", terms.C[i], qd, qd), vel, atol=1e-11)
        np.testing.assert_allclose(terms.C[i], terms.C[i].transpose(0, 2, 1))
    assert s.width == 153


def test_a_sampling_pool_gives_this_process_s_samples_and_starts_its_workers_once(puma_robot):
    """Workers give the same bits as this process; one pool serves every pass of a build, models and all."""
    import dataclasses

    import pinocchio as pin
    from csm.tablegen.sampler import SamplingPool

    other = puma_robot.model.copy()
    other.gravity = pin.Motion(np.array([1.0, 0.0, 0.0]), np.zeros(3))
    unit = dataclasses.replace(puma_robot, model=other)
    qs = np.random.default_rng(3).uniform(-3, 3, size=(300, 6))
    with SamplingPool([puma_robot, unit], workers=1) as local:
        want = local.sample(puma_robot, qs, chunk=64)
        want_unit = local.sample(unit, qs, chunk=64, velocity=False, mass=False)
    assert local._executor is None
    n, tri = 6, 21
    assert np.any(want[:, n + tri :]) and not np.any(want_unit[:, n:])  # G alone: no crba, no Coriolis
    assert not np.array_equal(want[:, :n], want_unit[:, :n])
    with SamplingPool([puma_robot, unit], workers=2) as pool:
        got = pool.sample(puma_robot, qs, chunk=64)
        started = pool._executor
        assert started is not None
        got_unit = pool.sample(unit, qs, chunk=64, velocity=False, mass=False)
        assert pool._executor is started
    assert pool._executor is None
    assert np.array_equal(got, want) and np.array_equal(got_unit, want_unit)
    # told nothing, a pass this small is sampled here: starting workers would cost more than it saves
    with SamplingPool([puma_robot], workers=None) as auto:
        assert np.array_equal(auto.sample(puma_robot, qs, chunk=64), want)
        assert auto._executor is None
    with pytest.raises(BuildError, match="not one of the sampling pool's"):
        SamplingPool([puma_robot]).sample(unit, qs)
    with pytest.raises(BuildError, match="workers -1"):
        SamplingPool([puma_robot], workers=-1)


def test_dependencies_of_the_puma(puma_robot):
    deps = detect_dependencies(Sampler(puma_robot), puma_robot.joints)
    n = 6
    g, jc = deps[:n], deps[n:]
    # J and C never depend on q1; G drops q1 (axis 1 parallel to gravity) and q6 (wrist symmetric).
    assert not jc[:, 0].any()
    assert not g[:, 0].any() and not g[:, 5].any()
    assert g[1, 1] and g[1, 2]
    # Serial structure: J_ij depends only on q_k with k > min(i, j).
    tri = np.triu_indices(n)
    for e, (i, j) in enumerate(zip(*tri, strict=True)):
        assert not deps[n + e, : min(i, j) + 1].any()


def test_grid_mode_reproduces_pinocchio_at_grid_nodes(puma_robot, tmp_path):
    build_table(puma_robot, tmp_path / "g.csm", mode="grid", points=4, tolerance=1.0, workers=1)
    table = open_table(tmp_path / "g.csm")
    assert {a.rule for g in table.groups for a in g.axes} == {"linear"}
    s = Sampler(puma_robot)
    big = max(table.groups, key=lambda g: len(g.axes))
    ref = np.array([min(max(0.0, j.lower), j.upper) for j in table.joints])
    for node in itertools.islice(itertools.product(*(a.nodes for a in big.axes)), 0, None, 7):
        q = ref.copy()
        for a, x in zip(big.axes, node, strict=True):
            q[a.joint] = x
        t = table.terms(q)
        direct = s(q)
        tri = np.triu_indices(6)
        np.testing.assert_allclose(t.G, direct[:6], atol=1e-12)
        np.testing.assert_allclose(t.J[tri], direct[6:27], atol=1e-12)


def test_grid_mode_error_shrinks_with_points(puma_robot, tmp_path):
    errs = []
    for pts in (5, 9):
        rep = build_table(
            puma_robot,
            tmp_path / f"g{pts}.csm",
            mode="grid",
            points=pts,
            tolerance=1.0,
            workers=1,
            verify_samples=300,
        )
        errs.append(rep.verification.max_abs.max())
    assert errs[1] < errs[0] / 2


def test_grid_table_refuses_positions_outside_its_range(puma_robot, tmp_path):
    from csm.client import RangeError

    build_table(puma_robot, tmp_path / "g.csm", mode="grid", points=3, tolerance=1.0, workers=1)
    table = open_table(tmp_path / "g.csm")
    q = np.zeros(6)
    q[1] = -1.5  # joint_2 range is [-45, 225] deg
    with pytest.raises(RangeError, match=r"joint 'joint_2' q=-1\.5 outside table range"):
        table.torque(q, np.zeros(6), np.zeros(6))


def test_build_refuses_a_table_over_its_tolerance_and_writes_nothing(puma_robot, tmp_path):
    out = tmp_path / "g.csm"
    out.write_bytes(b"previous")
    with pytest.raises(VerificationError, match=r"misses its tolerance at joint 'joint_\d'.*not written"):
        build_table(puma_robot, out, mode="grid", points=3, workers=1)
    assert out.read_bytes() == b"previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g.csm"]


@pytest.mark.parametrize("representation", ["stored", "lagrangian"])
def test_an_exact_build_verifies_the_coefficient_forms_it_writes(
    puma_robot, tmp_path, monkeypatch, representation
):
    """The build inverts each group once, and verifies and writes that form: a wrong one is refused."""
    from csm.tablegen import build as build_module

    right = build_module._coefficient_form

    def wrong(axes, entries, values):
        form = right(axes, entries, values)
        if form is not None and len(axes) >= 2 and len(form.vals):
            form = form._replace(vals=form.vals * (1 + 1e-6))  # one part in a million of every coefficient
        return form

    monkeypatch.setattr(build_module, "_coefficient_form", wrong)
    out = tmp_path / "x.csm"
    with pytest.raises(VerificationError, match="misses its tolerance"):
        build_table(puma_robot, out, workers=1, verify_samples=50, representation=representation)
    assert not out.exists()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(mode="spline"), "mode 'spline' not one of"),
        (dict(mode="grid", points=1), "--points 1 too few"),
        (dict(tolerance=0), "tolerance 0 must be positive"),
    ],
)
def test_build_rejects_bad_options(puma_robot, tmp_path, kwargs, match):
    with pytest.raises(BuildError, match=match):
        build_table(puma_robot, tmp_path / "x.csm", workers=1, **kwargs)


FLOATING = """<?xml version="1.0"?><robot name="drone"><link name="a"/><link name="b">
<inertial><mass value="1"/><inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial></link>
<joint name="free" type="floating"><parent link="a"/><child link="b"/></joint></robot>"""


def test_unsupported_models_fail_clearly(tmp_path):
    (tmp_path / "f.urdf").write_text(FLOATING)
    with pytest.raises(
        ModelError, match=r"joint 'free' is JointModel\w+ with 6 DOF; tables support fixed-base"
    ):
        load_urdf(tmp_path / "f.urdf")
    (tmp_path / "bad.urdf").write_text("<robot")
    with pytest.raises(ModelError, match="cannot parse URDF"):
        load_urdf(tmp_path / "bad.urdf")
    with pytest.raises(ModelError, match="cannot read URDF"):
        load_urdf(tmp_path / "missing.urdf")


def test_continuous_joints_take_angles(tmp_path):
    (tmp_path / "c.urdf").write_text(chain_urdf(4, 3, ["continuous", "revolute", "continuous"], [False] * 3))
    robot = load_urdf(tmp_path / "c.urdf")
    assert robot.model.nq == 5 and robot.dof == 3
    build_table(robot, tmp_path / "c.csm", workers=1, verify_samples=50)
    table = open_table(tmp_path / "c.csm")
    assert [j.type for j in table.joints] == ["continuous", "revolute", "continuous"]
    q = np.array([7.0, 0.3, -9.0])  # beyond one turn: continuous joints wrap
    tau = table.torque(q, [0.1, 0.2, 0.3], [1, 2, 3])
    np.testing.assert_allclose(tau, robot.reference_torque(q, [0.1, 0.2, 0.3], [1, 2, 3]), atol=1e-10)


# -- command line ----------------------------------------------------------------------------------------


def test_cli_build_info_verify(tmp_path):
    out = tmp_path / "p.csm"
    r = run_cli(
        "tablegen",
        "build",
        PUMA_URDF,
        "--allow-nonphysical",
        "-o",
        out,
        "--workers",
        "2",
        "--verify-samples",
        "200",
    )
    assert r.returncode == 0, r.stderr
    for text in (
        "axes: joint_1, joint_2, joint_3, joint_4, joint_5",  # joint_1: G for any gravity vector
        "points sampled:",
        "size:",
        "build time:",
        "max error",
        "within tolerance",
    ):
        assert text in r.stdout
    info = run_cli("tablegen", "info", out)
    assert info.returncode == 0, info.stderr
    assert "robot: puma560" in info.stdout and "(verified)" in info.stdout
    assert "J   6 entries  joint_2[harmonic 5 periodic]" in info.stdout
    assert "csm-tablegen build" in info.stdout
    meta = json.loads(run_cli("tablegen", "info", out, "--json").stdout)
    assert meta["robot"] == "puma560" and meta["source"]["urdf_sha256"] and meta["source"]["pin_version"]
    v = run_cli("tablegen", "verify", out, "--urdf", PUMA_URDF, "--samples", "500", "--json")
    assert v.returncode == 0, v.stderr
    res = json.loads(v.stdout)
    assert res["ok"] and res["samples"] == 500 and max(res["max_abs"]) < 1e-9


def test_cli_builds_a_float32_grid_table(tmp_path):
    out = tmp_path / "g.csm"
    args = ("--mode", "grid", "--points", "4", "--tolerance", "1", "--workers", "1", "--verify-samples", "50")
    r = run_cli(
        "tablegen",
        "build",
        PUMA_URDF,
        "--allow-nonphysical",
        "-o",
        out,
        *args,
        "--dtype",
        "float32",
        "--no-progress",
    )
    assert r.returncode == 0, r.stderr
    meta = json.loads(run_cli("tablegen", "info", out, "--json").stdout)
    assert meta["dtype"] == "float32" and meta["mode"] == "grid"
    r = run_cli(
        "tablegen", "build", PUMA_URDF, "--allow-nonphysical", "-o", tmp_path / "e.csm", "--dtype", "float32"
    )
    assert r.returncode == 2 and "float32 is for grid tables" in r.stderr


def test_cli_verify_fails_against_another_model(tmp_path, puma_table):
    heavier = PUMA_URDF.read_text().replace('<mass value="4.8"/>', '<mass value="4.9"/>')
    (tmp_path / "heavy.urdf").write_text(heavier)
    v = run_cli("tablegen", "verify", puma_table, "--urdf", tmp_path / "heavy.urdf", "--samples", "100")
    assert v.returncode == 2 and "built with the drive file 'puma560.drives.json'" in v.stderr
    drives = PUMA_URDF.with_name("puma560.drives.json")
    (tmp_path / drives.name).write_text(drives.read_text())
    v = run_cli("tablegen", "verify", puma_table, "--urdf", tmp_path / "heavy.urdf", "--samples", "100")
    assert v.returncode == 1
    assert "OVER tolerance" in v.stdout
    assert "not the URDF the table was built from" in v.stderr


def test_cli_errors_are_clear(tmp_path):
    r = run_cli("tablegen", "build", tmp_path / "none.urdf", "-o", tmp_path / "x.csm")
    assert r.returncode == 2 and "error: cannot read URDF" in r.stderr
    (tmp_path / "junk.csm").write_bytes(b"\x00" * 64)
    r = run_cli("tablegen", "info", tmp_path / "junk.csm")
    assert r.returncode == 2 and "error:" in r.stderr and "junk.csm" in r.stderr
    r = run_cli(
        "tablegen",
        "build",
        PUMA_URDF,
        "--allow-nonphysical",
        "-o",
        tmp_path / "g.csm",
        "--mode",
        "grid",
        "--points",
        "3",
        "--workers",
        "1",
    )
    assert r.returncode == 2 and "misses its tolerance" in r.stderr
    assert not (tmp_path / "g.csm").exists()


def test_verify_uses_the_drive_source_the_table_records(tmp_path):
    out = tmp_path / "bare.csm"
    args = ("--allow-nonphysical", "--no-drives", "--workers", "1", "--verify-samples", "50", "--no-progress")
    assert run_cli("tablegen", "build", PUMA_URDF, "-o", out, *args).returncode == 0
    v = run_cli("tablegen", "verify", out, "--urdf", PUMA_URDF, "--samples", "200")
    assert v.returncode == 0, v.stdout + v.stderr
    # positive control: forcing the drive file beside the URDF makes the same table fail
    v = run_cli(
        "tablegen", "verify", out, "--urdf", PUMA_URDF, "--drives", drives_of(PUMA_URDF), "--samples", "200"
    )
    assert v.returncode == 1 and "OVER tolerance" in v.stdout


def drives_of(urdf):
    return urdf.with_name(urdf.stem + ".drives.json")


def _build_in(directory, urdf, *extra, env=None):
    import os
    import subprocess
    import sys

    directory.mkdir(parents=True, exist_ok=True)
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "csm.tablegen",
            "build",
            str(urdf),
            "-o",
            "sub/t.csm",
            "--no-progress",
            *extra,
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=directory,
        env={k: v for k, v in (env or os.environ).items()},
    )
    assert res.returncode == 0, res.stderr
    return (directory / "sub" / "t.csm").read_bytes()


def test_two_builds_of_one_robot_give_the_same_bytes(tmp_path):
    """Identical dynamics, identical file: no time, host, path or core count in what the checksum covers."""
    import os
    import shutil
    import time

    from .conftest import ROOT

    env = {k: v for k, v in os.environ.items() if k != "SOURCE_DATE_EPOCH"}
    elsewhere = tmp_path / "copy" / "tiny.urdf"
    elsewhere.parent.mkdir()
    shutil.copy(ROOT / "tests" / "data" / "tiny.urdf", elsewhere)
    first = _build_in(tmp_path / "a", ROOT / "tests" / "data" / "tiny.urdf", "--workers", "2", env=env)
    time.sleep(1.1)  # the header used to hold the build time in whole seconds
    second = _build_in(
        tmp_path / "b" / "deeper",
        os.path.relpath(elsewhere, tmp_path / "b" / "deeper"),
        "--workers",
        "1",
        env=env,
    )
    assert first == second
    meta = open_table(tmp_path / "a" / "sub" / "t.csm").meta
    assert "time" not in meta["build"] and "workers" not in meta["build"]
    assert meta["build"]["command"] == "csm-tablegen build tiny.urdf"
    assert str(tmp_path) not in first.decode("latin-1")


def test_source_date_epoch_is_the_recorded_build_time(tmp_path):
    import os

    from .conftest import ROOT

    urdf = ROOT / "tests" / "data" / "tiny.urdf"
    env = {**os.environ, "SOURCE_DATE_EPOCH": "1700000000"}
    first = _build_in(tmp_path / "a", urdf, "--seed", "3", "--lock", "slide=0.1", env=env)
    meta = open_table(tmp_path / "a" / "sub" / "t.csm").meta
    assert meta["build"]["time"] == "2023-11-14T22:13:20+00:00"
    assert meta["build"]["command"] == "csm-tablegen build tiny.urdf --seed 3 --lock slide=0.1"
    assert _build_in(tmp_path / "b", urdf, "--seed", "3", "--lock", "slide=0.1", env=env) == first
    bad = run_cli(
        "tablegen", "build", urdf, "-o", tmp_path / "c.csm", env={**env, "SOURCE_DATE_EPOCH": "soon"}
    )
    assert bad.returncode != 0 and "SOURCE_DATE_EPOCH='soon'" in bad.stderr


def test_every_build_option_is_recorded_or_deliberately_left_out():
    from csm.tablegen.cli import RECORDED_OPTIONS, UNRECORDED_OPTIONS, parser

    args = parser().parse_args(["build", "robot.urdf", "-o", "t.csm"])
    dests = set(vars(args)) - {"func", "command"}
    assert dests == set(RECORDED_OPTIONS) | set(UNRECORDED_OPTIONS)
