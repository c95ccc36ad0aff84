"""Structure-aware fuzzing of table files: mutants of valid tables, with the checksum recomputed.

An attacker can recompute the checksum (its algorithm is documented), so every mutant here carries a valid
one. Each mutant must either be refused at open with a table error, or evaluate, in the compiled evaluator
and in the numpy reference alike, to the same finite values, or to the same error.

``CSM_FUZZ_MUTANTS`` sets the number of mutants per source table (default 3400 for each of three sources, half
of that for a table with payload support: over 11,000 in all),
``CSM_FUZZ_SEED`` the seed (default 1000), to explore further.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import random
import struct

import numpy as np
import pytest
from csm.client import CsmError, InputError, Payload, TableError, _compiled, open_table, wire, write_table
from csm.tablegen import build_table, load_urdf

from .conftest import TEST_DATA, run_cli

MUTANTS = int(os.environ.get("CSM_FUZZ_MUTANTS", "3400"))
SEED = int(os.environ.get("CSM_FUZZ_SEED", "1000"))
INTERESTING = [
    -(2**63), -(2**31), -1, 0, 1, 2, 3, 7, 31, 32, 33, 40, 61, 64, 65, 2**31, 2**63, 10**400,
    -1.0, -0.0, 0.5, 1e-300, 1e300, -1e300, 1e308, True, False, None, "", "*", "a/b", "$*", "x#y",
    "F32", "F64", "I64", "linear", "harmonic", "polynomial", "G", "J", "C", "stored", "lagrangian", [], {},
    [0], [[0]],
]  # fmt: skip


def _canonical(obj) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()


def split(raw: bytes):
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    meta = json.loads(header.pop("__metadata__")["csm"])
    return header, meta, bytearray(raw[8 + n :])


def assemble(index: dict, meta: dict, data: bytes, pad: int = 0) -> bytes:
    """A table file as the README documents it, with a freshly computed checksum."""
    meta = {k: v for k, v in meta.items() if k != "checksum"}
    h = hashlib.sha256(_canonical(meta) + _canonical(index) + bytes(data))
    meta["checksum"] = "sha256:" + h.hexdigest()
    header = dict(index)
    header["__metadata__"] = {"csm": json.dumps(meta, sort_keys=True)}
    text = json.dumps(header, sort_keys=True).encode()
    text += b" " * ((-(len(text) + 8) % 8) + pad)
    return struct.pack("<Q", len(text)) + text + bytes(data)


def _paths(doc, prefix=()):
    yield prefix
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from _paths(v, (*prefix, i))


def _get(doc, path):
    for p in path:
        doc = doc[p]
    return doc


def _set(doc, path, value):
    _get(doc, path[:-1])[path[-1]] = value


def mutate_json(rng: random.Random, doc) -> None:
    path = rng.choice([p for p in _paths(doc) if p])
    parent, key = _get(doc, path[:-1]), path[-1]
    value = parent[key]
    op = rng.randrange(8)
    if op == 0 and isinstance(value, (int, float)) and not isinstance(value, bool):
        _set(doc, path, rng.choice([value + 1, value - 1, -value, value * 2, value + 0.5, 2 * value + 1]))
    elif op == 1 and isinstance(value, list) and value:
        i = rng.randrange(len(value))
        rng.choice(
            [
                lambda: value.insert(i, copy.deepcopy(value[i])),  # duplicate
                lambda: value.pop(i),
                lambda: value.reverse(),
                lambda: value.extend(copy.deepcopy(value) * rng.choice([1, 40, 61])),
                lambda: value.__delitem__(slice(i, None)),
            ]
        )()
    elif op == 2 and isinstance(parent, dict):
        del parent[key]
    elif op == 3 and isinstance(parent, dict):
        parent[rng.choice(["extra", "dof", "drives", "mode", "name"])] = rng.choice(INTERESTING)
    elif op == 4 and isinstance(parent, list) and len(parent) > 1:
        parent[key] = copy.deepcopy(rng.choice(parent))
    else:
        _set(doc, path, copy.deepcopy(rng.choice(INTERESTING)))


def mutate(rng: random.Random, index: dict, meta: dict, data: bytearray) -> tuple[dict, dict, bytearray, int]:
    index, meta, data = copy.deepcopy(index), copy.deepcopy(meta), bytearray(data)
    pad = 0
    for _ in range(rng.choice([1, 1, 1, 2, 3])):
        target = rng.randrange(10)
        if target < 5:
            mutate_json(rng, {"m": meta})
        elif target < 7:
            mutate_json(rng, {"i": index})
        elif target < 9 and len(data) >= 8:
            at = rng.randrange(len(data) // 8) * 8
            value = rng.choice([np.nan, np.inf, -np.inf, 1e300, -1e300, 1e99, -1e99, 1e-310, -0.0, 1e20, 7.0])
            if rng.random() < 0.5:
                data[at : at + 8] = struct.pack("<d", value)
            else:
                data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
        else:
            pad = rng.randrange(1, 8)  # moves every tensor off 8-byte alignment
    return index, meta, data, pad


def states(table, rng: np.random.Generator, b: int):
    q = np.empty((b, table.dof))
    for j, d in enumerate(table.domain):
        lo, hi = d if d is not None else (-4.0, 4.0)
        q[:, j] = rng.uniform(lo, hi, b)
    return q, rng.uniform(-1, 1, (b, table.dof)), rng.uniform(-1, 1, (b, table.dof))


def outcome(fn):
    try:
        return fn()
    except InputError as e:  # a range or overflow error: a clear refusal, the same in both evaluators
        return type(e)


def wire_terms(t, q):
    """The binary terms reply's arrays: written in C by the compiled table, from ``terms`` by numpy."""
    body = t.terms_wire(q, wire.encode_string(t.checksum))
    if body is None:
        g, j, c, d = t.terms(q)
        body = wire.encode_terms_reply(t.checksum, g, j, c, np.stack(d))
    return np.concatenate(wire.decode_reply("terms", body)[1])


def evaluations(t, q, qd, qdd) -> list:
    return [
        outcome(lambda: wire_terms(t, q)),
        outcome(lambda: t.torque(q, qd, qdd)),
        outcome(lambda: t.torque(q[0], qd[0], qdd[0])),
        outcome(lambda: t.torque(q, qd, qdd, rigid=True)),
        outcome(lambda: t.terms(q).J),
        outcome(lambda: t.terms(q[:3]).C),
        outcome(lambda: t.torque(q, qd, qdd, gravity=[1.0, -2.0, -9.0])),  # the unit gravity terms combined
        outcome(lambda: t.torque(q, qd, qdd, payload=HELD)),  # and the kinematic terms of the payload joint
        outcome(lambda: t.torque(q[0], qd[0], qdd[0], payload=HELD)),
    ]


def agree(a, b, scale: float) -> bool:
    if isinstance(a, type) or isinstance(b, type):
        return a is b
    a, b = np.asarray(a), np.asarray(b)
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        return False
    with np.errstate(over="ignore"):  # samples near float64's limit: the bound itself may overflow
        return bool(np.all(np.abs(a - b) <= 1e-8 * (1.0 + np.abs(b).max() + scale)))


@pytest.fixture(scope="module")
def sources(tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzz")
    robot = load_urdf(TEST_DATA / "tiny.urdf")
    out = [(TEST_DATA / "tiny.csm").read_bytes()]
    for dtype in ("float64", "float32"):
        p = d / f"grid-{dtype}.csm"
        build_table(robot, p, mode="grid", points=4, dtype=dtype, workers=1, verify_samples=10, tolerance=1e3)
        out.append(p.read_bytes())
    p = d / "payload.csm"  # with the kinematic terms of a payload link
    build_table(robot, p, workers=1, verify_samples=10, payload_link="auto", verify_payloads=2)
    out.append(p.read_bytes())
    p = d / "lagrangian.csm"  # no C: the velocity terms from J's coefficients (plan flag 2)
    build_table(
        robot,
        p,
        workers=1,
        verify_samples=10,
        payload_link="auto",
        verify_payloads=2,
        representation="lagrangian",
    )
    out.append(p.read_bytes())
    return out


HELD = Payload(1.5, [0.01, 0.0, 0.02], [0.002, 0.0, 0.0, 0.003, 0.0, 0.002])


@pytest.mark.parametrize(
    "source", [0, 1, 2, 3, 4], ids=["exact", "grid-f64", "grid-f32", "exact-payload", "exact-lagrangian"]
)
def test_mutants_are_refused_or_evaluate_like_the_reference(sources, source, tmp_path):
    index, meta, data = split(sources[source])
    rng = random.Random(SEED + source)
    nrng = np.random.default_rng(source)
    path = tmp_path / "mutant.csm"
    refused = opened = 0
    reasons: dict[str, int] = {}
    mutants = MUTANTS if source < 3 else MUTANTS // 2  # each payload mutant compiles its plan once more
    for i in range(mutants):
        mi, mm, md, pad = mutate(rng, index, meta, data)
        try:
            raw = assemble(mi, mm, md, pad)
        except (TypeError, ValueError):  # the mutant cannot be written as JSON at all
            continue
        path.write_bytes(raw)
        try:
            table = open_table(path)
        except TableError as e:
            refused += 1
            field = str(e).split(": ", 1)[1].split(" ")[0].split("[")[0]
            reasons[field] = reasons.get(field, 0) + 1
            continue
        except Exception as e:  # anything else is a bug: an untyped error, or worse
            import traceback

            pytest.fail(f"mutant {i} raised {type(e).__name__}: {e}\n{traceback.format_exc()}")
        opened += 1
        ref = open_table(path, compiled=False)
        scale = max([float(np.abs(g.values).max(initial=0.0)) for g in ref.all_groups] or [0.0])
        s = states(ref, nrng, 9)
        for got, want in zip(evaluations(table, *s), evaluations(ref, *s), strict=True):
            assert agree(got, want, scale), f"mutant {i}: compiled {got} vs numpy {want}"
    top = sorted(reasons.items(), key=lambda kv: -kv[1])[:8]
    print(f"\nsource {source}: {mutants} mutants, {refused} refused, {opened} opened; refused by {top}")
    assert refused > mutants // 4 and opened > mutants // 20  # the mutator reaches both outcomes


def test_refusals_name_the_field(tmp_path):
    index, meta, data = split((TEST_DATA / "tiny.csm").read_bytes())

    def axis_joint_0(m, i):
        m["terms"][1]["axes"][1].update(
            joint=0, name="shoulder", rule="harmonic", periodic=True, points=3, upper=4.283185307179586
        )

    cases = {
        r"terms\[0\]\.entries\[0\] = -1, expected 0 <= entry < 2": lambda m, i: m["terms"][0].update(
            entries=[-1]
        ),
        r"terms\[5\]\.entries\[1\] = 1, expected an entry of C that no other group has": lambda m, i: m[
            "terms"
        ][5].update(entries=[1, 1]),
        r"terms\[1\]\.axes\[1\]\.joint = 0, expected each joint at most once": axis_joint_0,
        r"drives = .*, expected a list of 2": lambda m, i: m.update(drives=m["drives"][:1]),
        r"dof = 3, expected an integer in \[2, 2\]": lambda m, i: m.update(dof=3),
        r"robot name '\*' is not one key-expression chunk": lambda m, i: m.update(robot="*"),
        r"robot name 'a/b'": lambda m, i: m.update(robot="a/b"),
        r"robot name ''": lambda m, i: m.update(robot=""),
        r"tensor 'C.1'.dtype = 'I64', expected one of": lambda m, i: i["C.1"].update(dtype="I64"),
        r"joints\[1\]\.type = 'ball', expected one of": lambda m, i: m["joints"][1].update(type="ball"),
    }
    for pattern, change in cases.items():
        mi, mm = copy.deepcopy(index), copy.deepcopy(meta)
        change(mm, mi)
        path = tmp_path / "bad.csm"
        path.write_bytes(assemble(mi, mm, data))
        with pytest.raises(TableError, match=pattern):
            open_table(path)
    # positive control: the same assembly of the untouched header opens
    path.write_bytes(assemble(index, meta, data))
    assert open_table(path).robot == "tiny"


def test_misaligned_tensors_are_copied_never_read_misaligned(tmp_path):
    index, meta, data = split((TEST_DATA / "tiny.csm").read_bytes())
    good = open_table(TEST_DATA / "tiny.csm")
    for pad in range(1, 8):
        path = tmp_path / f"pad{pad}.csm"
        path.write_bytes(assemble(index, meta, data, pad))
        for mmap in (False, True):
            t = open_table(path, mmap=mmap)
            assert all(g.values.flags.aligned for g in t.all_groups)
            q = np.array([[0.3, 0.1], [-1.0, 0.2]])
            np.testing.assert_array_equal(t.torque(q, q, q), good.torque(q, q, q))


def test_non_finite_samples_are_refused(tmp_path):
    index, meta, data = split((TEST_DATA / "tiny.csm").read_bytes())
    data[0:8] = struct.pack("<d", np.nan)
    path = tmp_path / "nan.csm"
    path.write_bytes(assemble(index, meta, data))
    with pytest.raises(TableError, match=r"tensor 'C.1' sample \[0, 0\] is nan, expected a finite number"):
        open_table(path)
    data[0:8] = struct.pack("<d", 7e307)
    path.write_bytes(assemble(index, meta, data))
    with pytest.raises(
        TableError, match=r"sample \[0, 0\] is 7e\+307, expected .* magnitude at most 1e\+100"
    ):
        open_table(path)


def test_a_table_the_kernel_cannot_take_falls_back_to_numpy(tmp_path):
    robot = load_urdf(TEST_DATA / "tiny.urdf")
    out = tmp_path / "p65.csm"
    build_table(robot, out, mode="grid", points=65, workers=1, verify_samples=20)
    t = open_table(out)
    assert t.evaluator == "numpy" and "64 points" in t.evaluator_reason
    info = run_cli("tablegen", "info", out)
    assert info.returncode == 0 and "evaluator: numpy (" in info.stdout and "64 points at most" in info.stdout
    ref = open_table(out, compiled=False)
    q = np.array([0.3, 0.1])
    np.testing.assert_array_equal(t.torque(q, q, q), ref.torque(q, q, q))
    with pytest.raises(CsmError):
        t.torque([0.3, 5.0], q, q)


# -- the stored plan, crafted section by section and re-signed (its sha256 and the table's checksum) --------


def _pad8(b: bytes) -> bytes:
    return b + b"\0" * (-len(b) % 8)


def plan_groups(plan: bytes) -> list[dict]:
    """Each group of a stored plan, walked from the layout ``client/kernel/csm_plan.h`` documents: its header
    fields and the offsets of its sections [bytes]."""
    n, n_axes, n_groups, names, _maxp, flags = struct.unpack_from("<6q", plan, 48)
    at = 112 + names + 8 * (8 * n + 7 * n_axes) + (160 if flags & 1 else 0)  # bit 0: a payload section
    groups = []
    for _ in range(n_groups):
        quantity, e, d, nrows, nnz = struct.unpack_from("<5q", plan, at)
        g = {"header": at, "quantity": quantity, "e": e, "d": d, "nrows": nrows, "nnz": nnz}
        at += 64 + 8 * d
        g["entries"], at = at, at + 8 * e
        at += len(_pad8(bytes(4 * nrows * (d + 1))))
        g["colptr"], at = at, at + len(_pad8(bytes(4 * (e + 1))))
        g["rowidx"], at = at, at + len(_pad8(bytes(4 * nnz)))
        g["vals"], at = at, at + 8 * nnz
        g["end"] = at
        g["entry_ids"] = np.frombuffer(plan, "<i8", e, g["entries"])
        g["colptr_values"] = np.frombuffer(plan, "<i4", e + 1, g["colptr"])
        groups.append(g)
    assert at == len(plan)
    return groups


def resign(plan: bytes | bytearray) -> bytes:
    out = bytearray(plan)
    struct.pack_into("<Q", out, 8, len(out))
    out[16:48] = hashlib.sha256(bytes(out[48:])).digest()
    return bytes(out)


def with_duplicate(plan: bytes, k: int, i: int, value: float) -> bytes:
    """Group ``k``'s entry ``i`` with a second coefficient of ``value`` on the row of its first, before it."""
    g = plan_groups(plan)[k]
    colptr = g["colptr_values"].copy()
    rowidx = np.frombuffer(plan, "<i4", g["nnz"], g["rowidx"])
    vals = np.frombuffer(plan, "<f8", g["nnz"], g["vals"])
    at = int(colptr[i])
    colptr[i + 1 :] += 1
    out = bytearray(plan[: g["colptr"]])
    struct.pack_into("<q", out, g["header"] + 32, g["nnz"] + 1)
    out += _pad8(colptr.tobytes()) + _pad8(np.insert(rowidx, at, rowidx[at]).tobytes())
    out += np.insert(vals, at, value).tobytes() + plan[g["end"] :]
    return resign(out)


def table_with_plan(raw: bytes, path, plan: bytes) -> None:
    """The table file ``raw`` with its plan replaced, written with a fresh checksum, as an attacker can."""
    index, meta, data = split(raw)
    codes = {"F64": "<f8", "F32": "<f4", "U8": "u1"}
    tensors = {
        name: np.frombuffer(data[v["data_offsets"][0] : v["data_offsets"][1]], codes[v["dtype"]]).reshape(
            v["shape"]
        )
        for name, v in index.items()
    }
    tensors["plan"] = np.frombuffer(plan, np.uint8)
    write_table(path, {k: v for k, v in meta.items() if k != "checksum"}, tensors)


QN = np.array([0.0, np.pi / 4, np.pi, 0.0, np.pi / 4, 0.0])  # the toolbox's nominal pose of the PUMA


def test_a_duplicated_coefficient_is_refused_though_both_checksums_are_re_signed(puma_table, tmp_path):
    """One column of the PUMA's stored plan gets a second coefficient on a row it already has. It used to
    open, and serve joint 2's gravity torque at QN as 738.75 N m (754.17 in libcsm), where the samples give
    31.64: the kernel adds both coefficients, the comparison with the samples kept one."""
    raw = puma_table.read_bytes()
    plan = bytes(open_table(puma_table).compiled_plan())
    groups = plan_groups(plan)
    k, i = next(
        (k, i)
        for k, g in enumerate(groups)
        for i, e in enumerate(g["entry_ids"])
        if g["quantity"] == 0 and e == 1 and g["colptr_values"][i + 1] > g["colptr_values"][i]
    )  # G of joint 2
    path = tmp_path / "crafted.csm"
    table_with_plan(raw, path, with_duplicate(plan, k, i, 707.0))
    with pytest.raises(
        TableError,
        match=rf"table plan: group {k} entry {i} \(G entry 1\) repeats row \d+ at rowidx\[\d+\] after row "
        r"\d+, expected increasing rows, each at most once",
    ):
        open_table(path)
    r = run_cli("server", path, "--listen", "tcp/127.0.0.1:0", "--no-multicast-scouting")
    assert r.returncode == 2 and "refusing to serve" in r.stderr and "repeats row" in r.stderr, r.stderr
    # the same duplicate anywhere else, in every quantity's first group that has a coefficient to repeat
    for quantity in sorted({g["quantity"] for g in groups}):
        k, i = next(
            (k, i)
            for k, g in enumerate(groups)
            if g["quantity"] == quantity
            for i in range(g["e"])
            if g["colptr_values"][i + 1] > g["colptr_values"][i]
        )
        table_with_plan(raw, path, with_duplicate(plan, k, i, 1e-9))
        with pytest.raises(TableError, match="repeats row"):
            open_table(path)
    # positive control: the same walk, rewrite and re-signing of the untouched plan opens, with the samples' G
    table_with_plan(raw, path, resign(plan))
    assert abs(open_table(path).gravity(QN)[1] - 31.6399) < 1e-3


def test_the_plan_comparison_counts_a_coefficient_given_twice(puma_table):
    """Python compares a stored plan with its samples by what the kernel evaluates: every coefficient of an
    entry summed. Keyed by (row, entry) with the last one kept, a duplicate before the original compared
    equal."""
    from csm.client import _compiled
    from csm.client.table import _coefficient_difference

    t = open_table(puma_table)
    g, _, _, coef = next(r for r in t._plan.records if r[0].quantity == "G" and len(r[3].vals))
    points, e = [a.points for a in g.axes], len(g.entries)
    assert _coefficient_difference(coef, coef, points, e) == 0.0
    at = int(coef.colptr[0])
    dup = _compiled.Coefficients(
        np.insert(coef.vals, at, 5.0),
        coef.digits,
        np.concatenate([coef.colptr[:1], coef.colptr[1:] + 1]).astype(np.int32),
        np.insert(coef.rowidx, at, coef.rowidx[at]).astype(np.int32),
    )
    scale = float(np.abs(coef.vals).max())
    assert _coefficient_difference(dup, coef, points, e) == pytest.approx(5.0 / scale)
    assert _coefficient_difference(coef, dup, points, e) > 0


def wide_plan(n: int) -> bytes:
    """A plan of n joints, no axes and no groups: 20 KB for 300 joints, which once made libcsm's open allocate
    and zero 6.8 GB of workspaces."""
    names = b"".join(s.encode() + b"\0" for s in ["wide", *(f"j{j}" for j in range(n))])
    names = _pad8(names)
    limits = np.tile([-1.0, 1.0], (2 * n, 1)).tobytes()
    body = struct.pack("<8q", n, 0, 0, len(names), 1, 0, 0, 0) + names + limits + bytes(32 * n)
    return resign(b"CSMPLAN1" + bytes(40) + body)


@pytest.mark.skipif(not _compiled.available(), reason="needs the compiled extension")
def test_a_plan_needing_more_than_the_workspace_cap_is_refused():
    def decode(plan: bytes):
        blob = np.empty(len(plan) // 8 + 1, dtype=np.uint64).view(np.uint8)[: len(plan)]
        blob[:] = np.frombuffer(plan, np.uint8)
        return _compiled.decode_plan(blob)

    assert len(decode(wide_plan(127))["joints"]) == 127
    for n in (128, 300, 1024):
        with pytest.raises(
            ValueError,
            match=rf"n = {n} joints: a block of 8 states of their packed terms takes \d+ MiB, expected at "
            r"most the kernel's workspace of 64 MiB per call \(127 joints\)",
        ):
            decode(wide_plan(n))
    # Python sizes the workspace as the kernel does, so that it never compiles (or stores) a plan C refuses
    from csm.client import _kernel

    assert _compiled.MAX_WORK_BYTES == _kernel.MAX_WORK_BYTES
    for case in [(1, 0, 1, 1, 1), (6, 9, 5, 132, 42), (34, 0, 1, 1, 595), (127, 32, 64, 10**6, 10**5)]:
        assert _compiled.workspace_bytes(*case) == _kernel.work_bytes(*case), case


@pytest.mark.skipif(not _compiled.available(), reason="needs the compiled extension")
def test_a_table_too_wide_for_the_kernel_is_left_to_numpy_and_stores_no_plan(tmp_path):
    """Python sizes the kernel's workspace as C does: a table it would need more than 64 MiB for gets no
    compiled plan (one tablegen would store and every reader refuse), and numpy evaluates it."""
    from csm.client import Table

    from .test_trust import prismatic_chain

    (tmp_path / "rail.urdf").write_text(prismatic_chain(3))
    build_table(load_urdf(tmp_path / "rail.urdf"), tmp_path / "rail.csm", workers=1, verify_samples=5)
    template = open_table(tmp_path / "rail.csm").meta

    def rail(n: int) -> Table:  # constant G and J, as a chain of prismatic joints along one axis has
        meta = {k: copy.deepcopy(v) for k, v in template.items() if k != "checksum"}
        meta.update(
            dof=n,
            joints=[dict(template["joints"][0], name=f"s{i}") for i in range(n)],
            drives=[dict(template["drives"][0], joint=f"s{i}") for i in range(n)],
        )
        tri = n * (n + 1) // 2
        meta["terms"] = [
            {"axes": [], "entries": list(range(n)), "quantity": "G", "tensor": "G.const"},
            {"axes": [], "entries": list(range(tri)), "quantity": "J", "tensor": "J.const"},
        ]
        j = np.where(np.concatenate([np.arange(n - i) == 0 for i in range(n)]), 1.0, 0.1)
        return Table.from_arrays(meta, {"G.const": np.ones(n), "J.const": j})

    fits, wide = rail(120), rail(128)
    assert fits.evaluator != "numpy" and len(_compiled.decode_plan(fits.compiled_plan())["joints"]) == 120
    assert wide.evaluator == "numpy" and wide.compiled_plan() is None
    assert "need a workspace of 65.9 MiB per call; the compiled evaluator takes 64 MiB at most" in (
        wide.evaluator_reason
    )
    q = np.full(128, 0.1)
    np.testing.assert_allclose(wide.torque(q, q, q, rigid=True)[:2], wide.terms(q).J[:2] @ q + 1.0)


#: Mutants per exact source whose generated kernel is compared with the interpreter's results: each distinct
#: plan that opens compiles once, about a second of CPU for these tables (``CSM_FUZZ_GENERATED_MUTANTS``).
GENERATED_MUTANTS = int(os.environ.get("CSM_FUZZ_GENERATED_MUTANTS", "150"))


def _alike(a, b, scale: float) -> bool:
    """The same error type, or finite values equal to 1e-12 of the torques' scale (sums in other orders)."""
    if isinstance(a, type) or isinstance(b, type):
        return a is b
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape or not (np.isfinite(a).all() and np.isfinite(b).all()):
        return False
    with np.errstate(over="ignore", invalid="ignore"):
        return bool(np.all(np.abs(a - b) <= 1e-12 * max(scale, np.abs(b).max(initial=0.0), 1e-300)))


@pytest.mark.timeout(900)  # a compile per distinct plan: 1 to 3 s each on a loaded 2-core machine
@pytest.mark.parametrize("source", [0, 3], ids=["exact", "exact-payload"])
def test_mutants_that_open_evaluate_alike_in_both_kernels(sources, source, tmp_path, monkeypatch):
    """Every mutant that opens gives, from its own generated kernel (client/codegen.py, compiled into a
    private cache), the interpreter's values to round-off, or its error; one that the generator does not take
    says why and is served by the interpreter. The payload mutants differ in their payload terms, which the
    interpreter evaluates beside the generated torque."""
    import time

    index, meta, data = split(sources[source])
    rng = random.Random(SEED + 10 + source)
    nrng = np.random.default_rng(10 + source)
    path = tmp_path / "mutant.csm"
    monkeypatch.setenv("CSM_CACHE_DIR", str(tmp_path / "kernels"))
    opened = generated = 0
    plans: set[str] = set()
    start = time.monotonic()
    for i in range(GENERATED_MUTANTS):
        mi, mm, md, pad = mutate(rng, index, meta, data)
        try:
            raw = assemble(mi, mm, md, pad)
        except (TypeError, ValueError):
            continue
        path.write_bytes(raw)
        monkeypatch.setenv("CSM_KERNEL", "interpreted")
        try:
            interp = open_table(path)
        except TableError:
            continue
        monkeypatch.setenv("CSM_KERNEL", "generated")  # compiled before the open returns
        gen = open_table(path)
        opened += 1
        if gen.evaluator != "generated":
            assert gen.evaluator_reason.startswith("interpreter: no generated kernel"), gen.evaluator_reason
            continue
        generated += 1
        plans.add(gen._plan.loaded_kernel.digest)
        s = states(interp, nrng, 9)
        want = evaluations(interp, *s)
        taus = [float(np.abs(w).max(initial=0.0)) for w in want[1:4] if not isinstance(w, type)]
        scale = max(taus or [0.0])
        for k, (got, ref) in enumerate(zip(evaluations(gen, *s), want, strict=True)):
            assert _alike(got, ref, scale), f"mutant {i}, evaluation {k}: generated {got}, interpreter {ref}"
    took = time.monotonic() - start
    print(
        f"\nsource {source}: {GENERATED_MUTANTS} mutants, {opened} opened, {generated} on a generated kernel "
        f"({len(plans)} distinct plans compiled), {took:.0f} s"
    )
    assert generated > GENERATED_MUTANTS // 20 and plans  # the mutants reach the generated code
    if source == 0:
        assert len(plans) > 5  # and plans the generator had not seen
