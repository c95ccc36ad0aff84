"""Segmented tables against Pinocchio's rnea: real models, sampled and fitted, evaluated by the pass over
segments."""

import json
import shutil

import numpy as np
import pinocchio as pin
import pytest
from csm.client import _segments
from csm.client.errors import InputError
from csm.tablegen import BuildError, ModelError, load_urdf
from csm.tablegen.segments import build_segmented, cuts

from .chains import chain_urdf
from .conftest import exact_bound, run_cli
from .test_models import LOCK_PANDA, shipped_urdf


@pytest.fixture(scope="module")
def xarm7():
    return load_urdf(shipped_urdf("xarm7.urdf"), allow_nonphysical=True)


@pytest.fixture(scope="module")
def panda():
    return load_urdf(shipped_urdf("panda.urdf"), lock=LOCK_PANDA, allow_nonphysical=True)


@pytest.fixture(scope="module")
def chain12(tmp_path_factory):
    # revolute, continuous and prismatic joints, fixed spacers between some
    types = ["revolute", "continuous", "revolute", "prismatic"] * 3
    d = tmp_path_factory.mktemp("chain12")
    (d / "c.urdf").write_text(chain_urdf(12, 12, types, [i % 3 == 1 for i in range(12)], name="chain12"))
    return load_urdf(d / "c.urdf", allow_nonphysical=True)


def _states(robot, count, seed):
    rng = np.random.default_rng(seed)
    lo = np.array([j.lower for j in robot.joints])
    hi = np.array([j.upper for j in robot.joints])
    n = robot.dof
    return rng.uniform(lo, hi, (count, n)), rng.uniform(-3, 3, (count, n)), rng.uniform(-10, 10, (count, n))


def _rnea(robot, q, qd, qdd, gravity=None):
    model = robot.model.copy()
    if gravity is not None:
        model.gravity = pin.Motion(np.asarray(gravity, float), np.zeros(3))
    data = model.createData()
    return np.stack([pin.rnea(model, data, robot.pin_q(q[s]), qd[s], qdd[s]) for s in range(len(q))])


def _check(robot, table, count=40, seed=1, gravity=None):
    q, qd, qdd = _states(robot, count, seed)
    ref = _rnea(robot, q, qd, qdd, gravity)
    got = _segments.torque(table, q, qd, qdd, gravity=gravity)
    err = np.abs(got - ref).max(axis=0)
    assert np.all(err <= exact_bound(robot)), (err, np.abs(ref).max())
    return err


@pytest.mark.parametrize("length", [1, 2, 3])
@pytest.mark.parametrize("terms", _segments.VELOCITY_TERMS)
def test_xarm7_is_exact_for_every_segment_length(xarm7, length, terms):
    table, stats = build_segmented(xarm7, length, terms)
    assert [len(s.joints) for s in table.segments] == [min(length, 7 - i) for i in range(0, 7, length)]
    assert stats.points == sum(5 ** len(s.joints) for s in table.segments)
    _check(xarm7, table)


def test_panda_fingers_locked_is_exact_with_its_own_and_another_gravity(panda):
    assert panda.dof == 7
    table, _ = build_segmented(panda, 2)
    _check(panda, table)
    _check(panda, table, gravity=[1.5, -3.0, -9.0], seed=2)
    # no gravity at rest: nothing
    z = np.zeros((1, 7))
    q = _states(panda, 1, 3)[0]
    np.testing.assert_array_equal(_segments.torque(table, q, z, z, gravity=np.zeros(3)), 0.0)


@pytest.mark.parametrize(("length", "terms"), [(1, "derived"), (3, "derived"), (4, "derived"), (2, "stored")])
def test_random_12_joint_chain_is_exact(chain12, length, terms):
    table, stats = build_segmented(chain12, length, terms)
    assert stats.seconds < 60
    _check(chain12, table, count=30)


def test_a_floating_first_segment_is_exact_too_and_costs_more(xarm7):
    fixed, _ = build_segmented(xarm7, 3)
    floating, _ = build_segmented(xarm7, 3, fixed_base=False)
    assert fixed.segments[0].coupling is not None and floating.segments[0].coupling is None
    assert fixed.segments[0].mass.stored < floating.segments[0].mass.stored
    assert _segments.count(fixed).uses < _segments.count(floating).uses
    _check(xarm7, floating)
    # one joint turning about a fixed axis: no velocity terms at all
    stored, _ = build_segmented(xarm7, 1, "stored")
    assert stored.segments[0].bias.stored == 0
    _check(xarm7, stored, seed=6)


def test_uneven_cuts(xarm7):
    table, _ = build_segmented(xarm7, [3, 1, 2, 1])
    assert [s.joints for s in table.segments] == [(0, 1, 2), (3,), (4, 5), (6,)]
    assert table.segments[-1].tip is None
    _check(xarm7, table, seed=5)


def test_the_base_twist_is_a_quasi_velocity(xarm7, monkeypatch):
    """Without the Euler-Poincare term ``v x* (M nu)_base`` the derived velocity terms are wrong."""
    table, _ = build_segmented(xarm7, 2)
    q, qd, qdd = _states(xarm7, 10, 4)
    ref = _rnea(xarm7, q, qd, qdd)
    np.testing.assert_allclose(_segments.torque(table, q, qd, qdd), ref, rtol=0, atol=1e-9)
    monkeypatch.setattr(_segments, "force_cross", lambda v, f: np.zeros_like(f))
    assert np.abs(_segments.torque(table, q, qd, qdd) - ref).max() > 1e-3


def test_equal_entries_are_stored_once(xarm7):
    table, _ = build_segmented(xarm7, 2)
    mass = table.segments[1].mass
    # packed triu of 8 x 8: (0, 0), (1, 1), (2, 2) are the segment's mass; (0, 1) is zero
    diag = [0, 8, 15]
    assert len(set(mass.source[diag])) == 1 and np.all(mass.sign[diag] == 1)
    assert mass.sign[1] == 0
    assert mass.stored < mass.width
    m = mass.evaluate(np.zeros((1, 7)), 7)
    total = sum(xarm7.model.inertias[j + 1].mass for j in table.segments[1].joints)
    np.testing.assert_allclose(m[0, diag], total, rtol=1e-13)


def test_counts_grow_with_segment_length(xarm7):
    counts = [_segments.count(build_segmented(xarm7, k)[0]) for k in (1, 2, 3)]
    assert counts[0].coefficients < counts[1].coefficients < counts[2].coefficients
    assert counts[0].link_flops > counts[1].link_flops > counts[2].link_flops
    assert all(c.uses > c.coefficients for c in counts)  # the derived mass matrix is used three times


def test_bad_input_is_refused(xarm7, tmp_path):
    with pytest.raises(BuildError, match="segment length 0"):
        cuts(7, 0)
    with pytest.raises(BuildError, match=r"sum to the 7 joints"):
        cuts(7, [3, 3])
    with pytest.raises(BuildError, match="velocity terms 'christoffel'"):
        build_segmented(xarm7, 2, "christoffel")
    table, _ = build_segmented(xarm7, 3)
    with pytest.raises(InputError, match=r"qd has shape \(1, 6\); expected \(7,\)"):
        _segments.torque(table, np.zeros(7), np.zeros(6), np.zeros(7))
    with pytest.raises(InputError, match="qdd is not finite"):
        _segments.torque(table, np.zeros(7), np.zeros(7), np.full(7, np.nan))
    with pytest.raises(InputError, match="gravity"):
        _segments.torque(table, np.zeros(7), np.zeros(7), np.zeros(7), gravity=[0, 0])
    hand = load_urdf(shipped_urdf("allegro_right_hand.urdf"), allow_nonphysical=True)
    with pytest.raises(ModelError, match="serial chain"):
        build_segmented(hand, 2)


def test_the_bench_runs(tmp_path):
    out = tmp_path / "rows.json"
    args = [
        "--robots",
        "xarm7",
        "--lengths",
        "1",
        "2",
        "--states",
        "20",
        "--rounds",
        "2",
        "--no-whole",
        "--no-c",
    ]
    r = run_cli("bench.segments", *args, "--json", out)
    assert r.returncode == 0, r.stdout + r.stderr
    rows = json.loads(out.read_text())
    assert [x["representation"] for x in rows] == [
        f"segments of {k}, {t}" for k in (1, 2) for t in ("derived", "stored")
    ]
    assert all(x["err_of_effort"] < 1e-9 and x["coefficients"] > 0 for x in rows)
    assert "| xarm7 | segments of 2, derived |" in r.stdout
    if shutil.which("gcc") is not None:  # the C interpreter, measured, on the derived rows only
        derived = [x for x in rows if x["representation"].endswith("derived")]
        assert all(x["interp_ns"] > 0 and x["interp_batch_ns"] > 0 for x in derived)
        assert all(x["interp_rel_err"] < 1e-12 and x["interp_err_of_effort"] < 1e-9 for x in derived)
        assert not any("interp_ns" in x for x in rows if x not in derived)


@pytest.mark.skipif(shutil.which("gcc") is None, reason="no gcc")
@pytest.mark.parametrize(("length", "terms"), [(2, "derived"), (1, "stored")])
def test_the_generated_c_prototype_is_exact(xarm7, length, terms, tmp_path):
    from bench import _segments_c

    table, _ = build_segmented(xarm7, length, terms)
    c = _segments_c.Compiled(table, tmp_path)
    q, qd, qdd = _states(xarm7, 20, 8)
    g = np.array([0.5, 2.0, -9.0])
    ref = _rnea(xarm7, q, qd, qdd, gravity=g)
    got = np.stack([c.torque(q[s], qd[s], qdd[s], g) for s in range(len(q))])
    assert np.all(np.abs(got - ref).max(axis=0) <= exact_bound(xarm7))
    assert c.time_ns(q[0], qd[0], qdd[0], g, reps=100) > 0


# ---- the C interpreter (client/kernel/csm_segments.c) ----

needs_gcc = pytest.mark.skipif(shutil.which("gcc") is None, reason="no gcc")


@pytest.fixture(scope="module")
def interp(tmp_path_factory):
    from bench import _segments_interp

    return _segments_interp, _segments_interp.library(tmp_path_factory.mktemp("interp"))


@pytest.fixture(scope="module")
def puma():
    from .conftest import DATA

    return load_urdf(DATA / "puma560.urdf", allow_nonphysical=True)


@pytest.fixture(scope="module")
def ur5():
    return load_urdf(shipped_urdf("ur5_robot.urdf"), allow_nonphysical=True)


def _relative(got, ref):
    """The worst error per joint over the states, relative to the joint's largest torque."""
    return (np.abs(got - ref).max(axis=0) / np.maximum(np.abs(ref).max(axis=0), 1e-300)).max()


@needs_gcc
@pytest.mark.parametrize(
    ("name", "length", "fixed_base"),
    [
        ("xarm7", 1, True),
        ("xarm7", 2, True),
        ("xarm7", 3, False),
        ("xarm7", [3, 1, 2, 1], True),
        ("panda", 2, True),
        ("panda", 4, True),
        ("chain12", 1, True),
        ("chain12", 2, True),
        ("chain12", 3, False),
        ("puma", 2, True),
        ("ur5", 2, True),
        ("ur5", 3, True),
    ],
)
def test_the_c_interpreter_is_the_numpy_pass_and_rnea(request, interp, name, length, fixed_base):
    mod, lib = interp
    robot = request.getfixturevalue(name)
    table, _ = build_segmented(robot, length, fixed_base=fixed_base)
    c = mod.Interpreter(mod.pack(table), lib)
    q, qd, qdd = _states(robot, 40, 11)
    g = np.array([0.7, -1.2, -9.5])
    for gravity in (None, g):
        ref = _rnea(robot, q, qd, qdd, gravity)
        numpy_tau = _segments.torque(table, q, qd, qdd, gravity=gravity)
        batch = c.torque(q, qd, qdd, gravity)
        one = np.stack([c.torque(q[s], qd[s], qdd[s], gravity) for s in range(len(q))])
        np.testing.assert_array_equal(one, batch)  # a batch is one state after another
        assert _relative(batch, numpy_tau) <= 1e-12
        assert _relative(batch, ref) <= 1e-12
        assert np.all(np.abs(batch - ref).max(axis=0) <= exact_bound(robot))
    # the wrong gravity is wrong: the test can fail
    assert _relative(c.torque(q, qd, qdd, g), _rnea(robot, q, qd, qdd)) > 1e-6


@needs_gcc
def test_the_c_interpreter_refuses_a_non_finite_state_and_stored_velocity_terms(xarm7, interp):
    mod, lib = interp
    table, _ = build_segmented(xarm7, 2)
    c = mod.Interpreter(mod.pack(table), lib)
    z = np.zeros(7)
    bad = z.copy()
    bad[4] = np.nan
    with pytest.raises(InputError, match=r"qd\[4\] is not finite \(ESTATE\)"):
        c.torque(z, bad, z)
    states = np.zeros((3, 7))
    states[2, 1] = np.inf
    with pytest.raises(InputError, match=r"qdd\[1\] of state 2 is not finite"):
        c.torque(np.zeros((3, 7)), np.zeros((3, 7)), states)
    with pytest.raises(InputError, match=r"gravity\[2\] is not finite"):
        c.torque(z, z, z, [0.0, 0.0, np.nan])
    with pytest.raises(InputError, match=r"qd has shape \(6,\)"):
        c.torque(z, np.zeros(6), z)
    stored, _ = build_segmented(xarm7, 2, "stored")
    with pytest.raises(InputError, match="velocity terms 'stored'"):
        mod.pack(stored)


def _corrupt_cases():
    # (name, edit of the packed arrays, expected code, expected (segment, block))
    def seg(k):
        return lambda p: p.segments[k]

    def group(k, blk):  # the block's group on the most joints
        return lambda p: max(getattr(p.segments[k], blk).groups, key=lambda g: (len(g.joints), len(g.vals)))

    def put(getter, attr, index, value):
        def edit(p):
            getattr(getter(p), attr)[index] = value

        return edit

    def setattr_(getter, attr, value):
        return lambda p: setattr(getter(p), attr, value)

    return [
        ("rowidx out of range", put(group(1, "mass"), "rowidx", 3, 10_000), "EROWIDX", (1, 0)),
        ("negative rowidx", put(group(2, "tip"), "rowidx", 0, -1), "EROWIDX", (2, 1)),
        ("NaN coefficient", put(group(1, "mass"), "vals", 0, np.nan), "ENONFINITE", (1, 0)),
        ("infinite coupling", put(group(0, "coupling"), "vals", 0, np.inf), "ENONFINITE", (0, 2)),
        ("NaN base rotation", put(lambda p: p, "base_rotation", 4, np.nan), "ENONFINITE", (-1, -1)),
        ("NaN gravity", put(lambda p: p, "gravity", 2, np.nan), "ENONFINITE", (-1, -1)),
        ("entry out of range", put(group(1, "mass"), "entries", 0, 999), "EENTRY", (1, 0)),
        ("digit out of range", put(group(1, "mass"), "digits", (1, 0), 5), "EDIGIT", (1, 0)),
        ("source out of range", None, "ESOURCE", (1, 0)),
        ("sign not +-1 or 0", put(lambda p: p.segments[1].mass, "sign", 0, 2), "ESOURCE", (1, 0)),
        ("joint outside its segment", put(group(1, "mass"), "joints", 0, 0), "EJOINT", (1, 0)),
        ("colptr decreasing", put(group(1, "mass"), "colptr", 1, -5), "ECOLPTR", (1, 0)),
        ("colptr short of nnz", put(group(1, "tip"), "colptr", -1, 0), "ECOLPTR", (1, 1)),
        ("no rows", setattr_(group(1, "mass"), "n_rows", 0), "EGROUP", (1, 0)),
        ("too many rows", setattr_(group(1, "mass"), "n_rows", 100_000), "EGROUP", (1, 0)),
        ("segment of no joints", setattr_(seg(1), "m", 0), "ECOUNT", (1, -1)),
        ("segment too long", setattr_(seg(1), "m", 99), "ECOUNT", (1, -1)),
        ("segments overlap", setattr_(seg(2), "first", 1), "ECOVER", (2, -1)),
        ("segments short of n", None, "ECOVER", (3, -1)),
        ("joint count", setattr_(lambda p: p, "n", 0), "ECOUNT", (-1, -1)),
        ("mass width", setattr_(lambda p: p.segments[1].mass, "width", 10), "EWIDTH", (1, 0)),
        ("coupling off the first segment", None, "EWIDTH", (1, 2)),
        ("tip on the last segment", None, "EWIDTH", (3, 1)),
        ("axis kind", put(lambda p: p, "axis_kind", 3, 7), "EAXIS", (-1, -1)),
        ("even harmonic points", put(lambda p: p, "axis_points", 2, 4), "EAXIS", (-1, -1)),
    ]


@needs_gcc
@pytest.mark.parametrize(
    ("what", "edit", "code", "where"), _corrupt_cases(), ids=[c[0] for c in _corrupt_cases()]
)
def test_the_c_validator_names_each_corruption(xarm7, interp, what, edit, code, where):
    mod, lib = interp
    table, _ = build_segmented(xarm7, 2)  # segments (0, 1), (2, 3), (4, 5), (6,)
    packed = mod.pack(table)
    mod.Interpreter(packed, lib)  # the intact arrays pass
    if what == "source out of range":
        packed.segments[1].mass.source[int(np.flatnonzero(packed.segments[1].mass.sign)[0])] = 999
    elif what == "segments short of n":  # an eighth joint, its axis there, that no segment covers
        packed.n = 8
        for name, value in (("axis_kind", 0), ("axis_points", 1), ("axis_lower", 0.0), ("axis_scale", 1.0)):
            setattr(packed, name, np.append(getattr(packed, name), value).astype(getattr(packed, name).dtype))
    elif what == "coupling off the first segment":
        packed.segments[1].coupling = packed.segments[0].coupling
    elif what == "tip on the last segment":
        packed.segments[3].tip = packed.segments[2].tip
    else:
        edit(packed)
    with pytest.raises(mod.SegmentTableError, match=code) as info:
        mod.Interpreter(packed, lib)
    assert info.value.code == code
    assert info.value.where[:2] == where


@needs_gcc
def test_the_c_interpreter_clips_a_prismatic_axis_as_the_numpy_pass(chain12, interp):
    mod, lib = interp
    table, _ = build_segmented(chain12, 2)
    packed = mod.pack(table)
    prismatic = [j for j, joint in enumerate(chain12.joints) if joint.type == "prismatic"]
    assert prismatic and all(packed.axis_kind[j] == 1 for j in prismatic)  # clipped to the range
    c = mod.Interpreter(packed, lib)
    q, qd, qdd = _states(chain12, 10, 12)
    hi = np.array([j.upper for j in chain12.joints])
    q[:, prismatic] = hi[prismatic] + 0.3  # beyond the range: the polynomial holds at the bound
    ref = _segments.torque(table, q, qd, qdd)
    assert _relative(c.torque(q, qd, qdd), ref) <= 1e-12
    q2 = q.copy()
    q2[:, prismatic] = hi[prismatic]
    assert _relative(c.torque(q2, qd, qdd), ref) <= 1e-12
