"""Exact tables for robots we did not write, drives and friction, and locked joints."""

from importlib import metadata
from pathlib import Path

import numpy as np
import pytest
from csm.client import open_table
from csm.tablegen import ModelError, build_table, load_urdf, verify_table

from .conftest import PUMA_URDF, exact_bound, run_cli


def shipped_urdf(name: str) -> Path:
    dist = metadata.distribution("example-robot-data")
    for f in dist.files:
        if str(f).endswith(f"/{name}"):
            return Path(dist.locate_file(f))
    raise LookupError(name)


LOCK_PANDA = {"panda_finger_joint1": 0.02, "panda_finger_joint2": 0.02}


@pytest.mark.parametrize(
    ("urdf", "lock"),
    [
        ("ur5_robot.urdf", None),
        ("panda.urdf", LOCK_PANDA),
        ("xarm7.urdf", None),
        ("kinova.urdf", None),  # continuous joints
        ("z1.urdf", None),
        ("so101.urdf", None),
        ("allegro_right_hand.urdf", None),  # a tree of four fingers, not a chain; non-physical links
        ("double_pendulum_continuous.urdf", None),
    ],
)
def test_exact_tables_for_published_robots(urdf, lock, tmp_path):
    if urdf.startswith("allegro"):
        with pytest.raises(ModelError, match=r"link '[\w.]+' has principal moments .* triangle inequality"):
            load_urdf(shipped_urdf(urdf), lock=lock)
    robot = load_urdf(shipped_urdf(urdf), lock=lock, allow_nonphysical=True)
    assert bool(robot.nonphysical) == urdf.startswith("allegro")
    rep = build_table(robot, tmp_path / "t.csm", workers=1, verify_samples=100)
    table = open_table(tmp_path / "t.csm")
    res = verify_table(table, robot, samples=10_000, seed=3)
    assert np.all(res.max_abs <= exact_bound(table)), res.max_abs
    limit = 16e6 if robot.dof <= 6 else 128e6
    assert rep.nbytes <= limit


def test_puma_drives_are_reflected_through_the_gears(puma_robot):
    d = puma_robot.drives
    g = np.array([-62.6111, 107.815, -53.7063, 76.0364, 71.923, 76.686])
    jm = np.array([200e-6] * 3 + [33e-6] * 3)
    np.testing.assert_allclose(d.armature, jm * g**2)
    np.testing.assert_allclose(d.viscous[0], 1.48e-3 * 62.6111**2)
    np.testing.assert_allclose(d.coulomb_pos[0], 0.395 * 62.6111)
    np.testing.assert_allclose(d.coulomb_neg[0], -0.435 * 62.6111)
    np.testing.assert_allclose(
        d.friction([1.0, -1.0, 0, 0, 0, 0])[:3],
        [d.viscous[0] + d.coulomb_pos[0], -d.viscous[1] + d.coulomb_neg[1], 0.0],
    )


def test_puma_with_drives_is_exact_on_10000_states(puma_table, puma_robot):
    table = open_table(puma_table)
    assert table.meta["source"]["drives"]["file"] == "puma560.drives.json"
    res = verify_table(table, puma_robot, samples=10_000, seed=9)
    assert np.all(res.max_abs <= exact_bound(table)), res.max_abs


def test_rigid_torque_leaves_out_rotor_inertia_and_friction(puma_table, tmp_path):
    import pinocchio as pin

    table = open_table(puma_table)
    bare = pin.buildModelFromUrdf(str(PUMA_URDF))  # no drives: URDF only, armature 0
    rng = np.random.default_rng(4)
    q, qd, qdd = (rng.uniform(-2, 2, 6) for _ in range(3))
    rigid = table.torque(q, qd, qdd, rigid=True)
    np.testing.assert_allclose(rigid, pin.rnea(bare, bare.createData(), q, qd, qdd), atol=1e-11)
    full = table.torque(q, qd, qdd)
    np.testing.assert_allclose(
        full - rigid, table.drives.armature * qdd + table.drives.friction(qd), atol=1e-11
    )
    # J carries the rotor inertia on its diagonal.
    m = pin.crba(bare, bare.createData(), q)
    np.testing.assert_allclose(np.diag(table.terms(q).J) - np.diag(m), table.drives.armature, atol=1e-12)


def test_urdf_dynamics_become_friction(tmp_path):
    from .chains import chain_urdf

    (tmp_path / "c.urdf").write_text(chain_urdf(6, 3, ["revolute", "prismatic", "continuous"], [False] * 3))
    robot = load_urdf(tmp_path / "c.urdf")
    assert np.all(robot.drives.viscous > 0) and np.all(robot.drives.coulomb_neg == -robot.drives.coulomb_pos)
    build_table(robot, tmp_path / "c.csm", workers=1, verify_samples=50)
    res = verify_table(open_table(tmp_path / "c.csm"), robot, samples=2000)
    assert res.ok and res.max_abs.max() < 1e-9


def test_drive_file_beside_the_urdf_and_its_errors(tmp_path):
    urdf = tmp_path / "arm.urdf"
    urdf.write_text(PUMA_URDF.read_text())
    assert load_urdf(urdf, allow_nonphysical=True).drive_source is None
    (tmp_path / "arm.drives.json").write_text('{"joints": {"joint_2": {"armature": 1.5, "coulomb_pos": 2}}}')
    robot = load_urdf(urdf, allow_nonphysical=True)
    assert (
        robot.drives.armature[1] == 1.5 and robot.drives.coulomb_pos[1] == 2 and robot.drives.viscous[1] == 0
    )
    assert load_urdf(urdf, drives=None, allow_nonphysical=True).drives.armature[1] == 0
    bad = {
        '{"joints": {"elbow": {"Jm": 1, "G": 2}}}': "names joint 'elbow', not one of",
        '{"joints": {"joint_1": {"Jm": 1}}}': "without 'G'",
        '{"joints": {"joint_1": {"Jm": 1, "G": 2, "viscous": 1}}}': "use either motor-side",
        '{"joints": {"joint_1": {"Jm": "x", "G": 2}}}': "non-numeric",
        '{"joints": []}': "needs an object 'joints'",
        "{": "not valid JSON",
    }
    for text, match in bad.items():
        (tmp_path / "arm.drives.json").write_text(text)
        with pytest.raises(ModelError, match=match):
            load_urdf(urdf, allow_nonphysical=True)


def test_locked_joints(tmp_path):
    panda = shipped_urdf("panda.urdf")
    with pytest.raises(
        ModelError, match=r"cannot lock joint 'finger' : not one of|cannot lock joint 'finger'"
    ):
        load_urdf(panda, lock={"finger": 0.0})
    with pytest.raises(ModelError, match=r"outside its limits \[0, 0.04\]"):
        load_urdf(panda, lock={"panda_finger_joint1": 0.5})
    robot = load_urdf(panda, lock=LOCK_PANDA)
    assert robot.dof == 7 and all("finger" not in j.name for j in robot.joints)
    build_table(robot, tmp_path / "p.csm", workers=1, verify_samples=20)
    meta = open_table(tmp_path / "p.csm").meta
    assert meta["locked"] == LOCK_PANDA
    # The CLI takes --lock, and verify rebuilds the same reduced model from the table's header.
    r = run_cli(
        "tablegen",
        "build",
        panda,
        "-o",
        tmp_path / "c.csm",
        "--workers",
        "1",
        "--verify-samples",
        "20",
        "--lock",
        "panda_finger_joint1=0.02",
        "--lock",
        "panda_finger_joint2=0.02",
    )
    assert r.returncode == 0, r.stderr
    assert "locked: panda_finger_joint1=0.02, panda_finger_joint2=0.02" in r.stdout
    v = run_cli("tablegen", "verify", tmp_path / "c.csm", "--urdf", panda, "--samples", "200")
    assert v.returncode == 0, v.stdout + v.stderr
    r = run_cli("tablegen", "build", panda, "-o", tmp_path / "x.csm", "--lock", "oops")
    assert r.returncode == 2 and "expected JOINT=VALUE" in r.stderr


def test_extrapolation_policies_of_prismatic_axes(tmp_path):
    from csm.client import RangeError

    from .conftest import TEST_DATA

    robot = load_urdf(TEST_DATA / "tiny.urdf")  # slide: prismatic on [-0.1, 0.3]
    q, qd, qdd = np.array([0.4, 0.6]), np.array([0.3, -0.2]), np.array([1.0, 2.0])
    tables = {}
    for policy in ("error", "clamp", "extend"):
        build_table(robot, tmp_path / f"{policy}.csm", workers=1, verify_samples=50, extrapolate=policy)
        tables[policy] = open_table(tmp_path / f"{policy}.csm")
    with pytest.raises(RangeError, match=r"joint 'slide' q=0\.6 outside table range \[-0\.1, 0\.3\]"):
        tables["error"].torque(q, qd, qdd)
    # extend stays exact beyond the range: the coefficients are polynomials in a prismatic position.
    np.testing.assert_allclose(
        tables["extend"].torque(q, qd, qdd), robot.reference_torque(q, qd, qdd), atol=1e-10
    )
    np.testing.assert_allclose(
        tables["clamp"].torque(q, qd, qdd), tables["clamp"].torque([0.4, 0.3], qd, qdd)
    )
    r = run_cli("tablegen", "info", tmp_path / "extend.csm")
    assert "slide[polynomial 3, extend outside]" in r.stdout
