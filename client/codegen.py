"""A table's own straight-line C: the kernel's arithmetic for one table, with its coefficients as constants.

:func:`generate` takes a validated plan (:class:`client._compiled.Plan`, the arrays the interpreter in
``csm_kernel.c`` evaluates) and writes C that computes the same quantities without interpreting anything:

- each coefficient is a literal; each basis product is formed once, keyed by the axis weights it multiplies
  ((joint, harmonic) for a harmonic axis), so that groups on the same joints share it;
- one sine and cosine per joint, by one polynomial (:data:`SINCOS_LIMIT`); libm's only for a state with
  a position beyond it;
- each entry one sum from +0.0 of its terms in one fixed order (shorter products first), each term fused
  (``fma``: a + c x rounded once); the entries are grouped in blocks of 8 that use the same products, and
  each product is read once per block; the torque then sums the entries in the order of those blocks
  (``tau_i = g_i + h_i``: ``g_i`` G_i and the J qdd terms, ``h_i`` the C qd qd terms, :class:`_Chains`), so
  that the batch adds each entry in as its block makes it and stores none. Results agree with the
  interpreter's to round-off (the summation order differs);
- the same domain, axis range and finiteness checks as the interpreter, with its return codes.

With ``vector=True`` (the cache's build on a CPU with AVX2 and FMA, GCC or Clang on x86-64: ``PFX_usable``)
one state's entries are evaluated 8 at a time with AVX-512 (a block's entries in the lanes of one vector,
each product broadcast once), and the batch torque across blocks of 8 states in GCC vector types (the
products that few blocks use made where they are used, :data:`INLINE_USES`), built for AVX-512 and for AVX2
and chosen when the library loads, together with one state's sines and cosines: AVX-512 where the CPU has
it, else AVX2 and FMA (batches of 4 states, one state's entries one at a time, its sines 4 at a time). The
environment variable ``CSM_GEN_ISA`` chooses a lower one, never one the CPU lacks:

- ``avx512``: the default;
- ``avx2``: no AVX-512 instruction in the kernel's code;
- ``scalar``: one state at a time, its entries and its sines one at a time (no vector of states, entries or
  joints, and no AVX-512); its code is still compiled for AVX2 and FMA, as all of the vector build but the
  loader's (which is why the vector build requires them), so it has VEX-encoded scalar instructions and
  such AVX pairs of neighbouring stores or products as the compiler makes. The build with no AVX
  instruction at all is the portable C (``vector=False``).

Any other value (``AVX2``, ``"avx2 "``) gives the best, with one line on stderr; the Python client refuses
it before it loads a kernel (``client/_generated.py``). The C library's own functions (``memset``, libm's
``sin``) choose their code whatever the value. ``PFX_isa()`` names the one that serves. A CPU without AVX2
and FMA gets the portable C from the cache instead (``client/_generated.py``). Every path does the same IEEE
operations for each entry, so all give the same bits (``tests/test_codegen.py``; the
padding of a block adds 0 x to a sum from +0.0, which changes no bit) and the code is compiled with
``-ffp-contract=off``, so that a state gives the same bits alone and in any batch. With ``vector=False``
the output is C99 with no dependency but libm (``csm-tablegen codegen``; ``fma`` is libm's unless the
compiler may use the CPU's, e.g. ``-mfma`` or ``-march=native``).

Functions, with ``PFX`` the prefix; states are C-contiguous rows of ``n`` doubles; ``bad`` receives the
failing state and the joint or axis (2 int64); the return code is the interpreter's: 0, 1 a position outside
an axis whose policy is "error", 4 outside a joint's domain, 5 a result that is not finite, 6 a mass matrix
that is not positive definite.

- ``int PFX_torque(int64_t b, int64_t stride, q, qd, qdd, int rigid, double *tau, int64_t *bad)``: tau
  ``(b, n)`` [N m or N]; state ``s`` reads ``q + s * stride`` (and the same for qd, qdd); ``rigid`` leaves
  out the rotor inertia and friction.
- ``int PFX_packed(int64_t b, q, double *out, int64_t *bad)``: ``[G, triu(J), triu(C_1) ...]``,
  ``(b, width)``.
- ``int PFX_inertia(b, q, double *out, bad)``: J ``(b, n, n)`` [kg m^2], rotor inertia included.
- ``int PFX_gravity(b, q, out, bad)``: G ``(b, n)``; ``int PFX_coriolis(b, q, qd, out, bad)``: h ``(b, n)``.
- ``void PFX_friction(b, qd, out)``: viscous and Coulomb friction ``(b, n)``.
- ``int PFX_accel(b, q, qd, tau, int rigid, double *qdd, bad)``: forward dynamics by Cholesky on the
  generated J; code 5 sets ``bad[1]`` to the stage that overflowed (0 G + h + friction, 1 tau - G - h -
  friction, 2 qdd).
- ``const char *PFX_isa(void)``: ``"avx512"``, ``"avx2"`` or ``"scalar"``, the code that serves.
"""

from __future__ import annotations

import hashlib
import math
import re
from pathlib import Path

import numpy as np

__all__ = [
    "GENERATOR_VERSION",
    "SINCOS_LIMIT",
    "Unsupported",
    "c_identifier",
    "check_supported",
    "estimate",
    "generate",
    "header",
    "plan_digest",
]

#: Changes whenever the generated code would: part of every cache key.
GENERATOR_VERSION = 6
#: Positions [rad] up to this magnitude take the polynomial sine and cosine; a state with one beyond takes
#: libm's (Cody-Waite reduction by pi/2 in three parts is exact to here).
SINCOS_LIMIT = 1e6
#: States per block of the vector batch function, as the interpreter's CSM_BLOCK.
BLOCK = 8
#: A product that at most this many blocks of the batch use (counting the longer products made from it) is
#: made at each use there, not stored.
INLINE_USES = 8
#: Blocks of entries the batch evaluates together (:func:`_grouped`).
GROUP = 3
#: Independent sums per entry (a term's place in its block, modulo this): their additions overlap.
SPLIT = 1

_HARMONIC, _POLYNOMIAL = 1, 2
# The generator's own text: a cached kernel from any other version of it is never taken for this one's.
_SELF = hashlib.sha256(Path(__file__).read_bytes()).hexdigest()
_ERROR, _EXTEND = 0, 2


class Unsupported(ValueError):
    """A plan the generator does not handle (multilinear groups, or no groups); the interpreter serves it."""


def _lit(x: float) -> str:
    """A C double literal that parses to exactly x."""
    x = float(x)
    if math.isinf(x):
        return "HUGE_VAL" if x > 0 else "(-HUGE_VAL)"
    r = repr(x)
    if "e" not in r and "." not in r:
        r += ".0"
    return f"({r})" if r.startswith("-") else r


def plan_digest(plan) -> str:
    """sha256 of everything a plan's generated code depends on, and of the generator's version (hex)."""
    h = hashlib.sha256(f"csm-codegen {GENERATOR_VERSION} {_SELF}\n".encode())
    for a in (plan.axd, plan.axi, plan.domain, plan.drives):
        h.update(np.ascontiguousarray(a).tobytes())
    h.update(repr((plan.n, plan.width, plan.robot, plan.names)).encode())
    for g, ids, factors, coef in plan.records:
        h.update(repr((g.quantity, len(g.entries), list(ids))).encode())
        for a in (np.asarray(g.entries, dtype=np.int64), factors, coef.vals, coef.colptr, coef.rowidx):
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def estimate(plan) -> int:
    """The coefficients the generated code holds as literals: what its size and compile time go with."""
    return int(sum(len(coef.vals) for *_, coef in plan.records))


def check_supported(plan) -> None:
    """Raise :class:`Unsupported` unless the plan has a straight-line form (cheap: no code is written)."""
    _Model(plan)


class _Model:
    """The plan as the generator sees it: axis weights, basis products and entries, by key."""

    def __init__(self, plan):
        if len(plan.records) != len(plan._keep):
            raise Unsupported("a multilinear group (a grid table) has no straight-line form")
        if getattr(plan, "lagrangian", False):  # its C comes from J's derivatives, which this does not write
            raise Unsupported("the lagrangian representation (C from J) has no straight-line form")
        self.n = n = int(plan.n)
        self.tri = n * (n + 1) // 2
        self.width = n + self.tri + n * self.tri
        if int(plan.width) != self.width:
            raise Unsupported("a plan of other than the robot's own terms")
        self.axd = np.asarray(plan.axd, dtype=np.float64)
        self.axi = np.asarray(plan.axi, dtype=np.int64)
        self.domain = np.asarray(plan.domain, dtype=np.float64)
        self.drives = np.asarray(plan.drives, dtype=np.float64)
        self.maxp = max([int(p) for p in self.axi[:, 2]] or [1])
        n_axes = len(self.axi)
        # the interpreter's harmonic sources: an axis that copies an earlier one's weights (and skips its
        # range check)
        self.src = [-1] * n_axes
        for a in range(n_axes):
            if self.axi[a, 1] != _HARMONIC:
                continue
            for b in range(a):
                if (
                    self.axi[b, 0] == self.axi[a, 0]
                    and self.axi[b, 1] == _HARMONIC
                    and self.axd[b, 0] == self.axd[a, 0]
                    and (self.axi[b, 2] >= self.axi[a, 2] or self.axi[b, 2] >= 3)
                ):
                    self.src[a] = b
                    break
        for a in range(n_axes):
            rule, points = int(self.axi[a, 1]), int(self.axi[a, 2])
            if rule not in (_HARMONIC, _POLYNOMIAL):
                raise Unsupported(
                    f"axis {a} has rule {rule}; only harmonic and polynomial axes are generated"
                )
            if rule == _HARMONIC and points % 2 == 0:
                raise Unsupported(f"harmonic axis {a} has an even number of points ({points})")
            if rule == _POLYNOMIAL and self.axi[a, 3]:
                raise Unsupported(f"polynomial axis {a} is periodic")
        self.trig: dict = {}  # trig base key -> (index, joint, lower, upper, clamp)
        self.harm: dict = {}  # trig base index -> highest harmonic used
        self.poly: dict = {}  # polynomial base key -> (index, joint, lower, upper, clamp, scale)
        self.powers: dict = {}
        # entries: slot -> list of (coefficient, product key) in the interpreter's order
        self.slots: dict[int, list] = {}
        offsets = {"G": 0, "J": n, "C": n + self.tri}
        for g, ids, factors, coef in plan.records:
            if g.quantity not in offsets:
                raise Unsupported(
                    f"a group of quantity {g.quantity!r}: only the robot's own terms are generated"
                )
            d = len(ids)
            digits = np.asarray(factors)[:, 1:] - np.asarray(ids, dtype=np.int64) * self.maxp
            row_keys = [
                tuple(k for k in (self._weight(int(ids[c]), int(row[c])) for c in range(d)) if k is not None)
                for row in digits
            ]
            vals, colptr, rowidx = coef.vals, coef.colptr, coef.rowidx
            for i, e in enumerate(np.asarray(g.entries, dtype=np.int64)):
                k0, k1 = int(colptr[i]), int(colptr[i + 1])
                terms = [(float(vals[k]), row_keys[int(rowidx[k])]) for k in range(k0, k1)]
                self.slots[offsets[g.quantity] + int(e)] = (
                    terms  # a later group's entry wins, as in the kernel
                )

    def _weight(self, a: int, digit: int):
        """The key of axis a's basis value `digit`, or None for the constant 1 (exact in any product)."""
        if digit == 0:
            return None
        root = a
        while self.src[root] >= 0:
            root = self.src[root]
        joint, rule, points, periodic, extrap = (int(v) for v in self.axi[root])
        lower, upper = float(self.axd[root, 0]), float(self.axd[root, 1])
        if rule == _HARMONIC:
            key = ("P", joint) if periodic else ("H", joint, lower, upper, extrap != _EXTEND)
            if key not in self.trig:
                self.trig[key] = (len(self.trig), joint, lower, upper, not periodic and extrap != _EXTEND)
            t = self.trig[key][0]
            m = (digit + 1) // 2
            self.harm[t] = max(self.harm.get(t, 0), m)
            return ("c" if digit % 2 else "s", t, m)
        key = ("T", joint, lower, upper, extrap != _EXTEND, points)
        if key not in self.poly:
            scale = (points - 1) / (upper - lower)
            self.poly[key] = (len(self.poly), joint, lower, upper, extrap != _EXTEND, scale)
        t = self.poly[key][0]
        self.powers[t] = max(self.powers.get(t, 0), digit)
        return ("p", t, digit)

    def key_order(self) -> dict:
        """Every product key (and () for a constant) in the order entries sum their terms: shorter first."""
        if not hasattr(self, "_order"):
            keys = {key for terms in self.slots.values() for _, key in terms}
            self._order = {k: i for i, k in enumerate(sorted(keys, key=lambda k: (len(k), k)))}
        return self._order

    def ordered(self, terms: list) -> list:
        """A slot's terms in :meth:`key_order` (a key given twice: in the plan's order)."""
        order = self.key_order()
        return sorted(terms, key=lambda t: order[t[1]])

    def layout(self):
        """The one-state blocks: (blocks of :data:`BLOCK` entries, each block's columns).

        Entries that use the same products are put together; a block's columns are the (key, occurrence)
        pairs any of its entries uses, in key order, each a (key, coefficients by lane, sum) with the sum
        the column's place modulo :data:`SPLIT` (independent sums: their additions overlap).
        """
        if hasattr(self, "_layout"):
            return self._layout
        order = self.key_order()
        sets = {s: sorted({order[k] for _, k in terms}) for s, terms in self.slots.items()}
        slots = sorted((s for s in self.slots if self.slots[s]), key=lambda s: (sets[s], s))
        blocks = [slots[i : i + BLOCK] for i in range(0, len(slots), BLOCK)]
        columns, self._split = [], {}
        keys = sorted(order, key=order.get)
        for block in blocks:
            cols: dict = {}
            for lane, s in enumerate(block):
                seen: dict = {}
                for c, key in self.ordered(self.slots[s]):
                    occ = seen[key] = seen.get(key, -1) + 1
                    cols.setdefault((order[key], occ), [0.0] * BLOCK)[lane] = c
            place = {col: i % SPLIT for i, col in enumerate(sorted(cols))}
            columns.append([(keys[col[0]], vec, place[col]) for col, vec in sorted(cols.items())])
            for s in block:
                seen = {}
                out = []
                for c, key in self.ordered(self.slots[s]):
                    occ = seen[key] = seen.get(key, -1) + 1
                    out.append((c, key, place[(order[key], occ)]))
                self._split[s] = out
        self._layout = (blocks, columns)
        return self._layout

    def order(self) -> list[int]:
        """Every slot in the order the torque sums them: :meth:`layout`'s blocks, then entries of no terms."""
        blocks, _ = self.layout()
        return [s for block in blocks for s in block] + sorted(s for s in self.slots if not self.slots[s])

    def split(self, slot: int) -> list:
        """A slot's terms in key order, each with the sum (of :data:`SPLIT`) it goes to: (c, key, sum)."""
        self.layout()
        return self._split.get(slot, [])

    def checks(self) -> list[tuple[int, int, float, float]]:
        """The axes whose range the interpreter checks: (axis, joint, lower - slack, upper + slack)."""
        out = []
        for a in range(len(self.axi)):
            joint, _, _, periodic, extrap = (int(v) for v in self.axi[a])
            if self.src[a] >= 0 or periodic or extrap != _ERROR:
                continue
            lower, upper = float(self.axd[a, 0]), float(self.axd[a, 1])
            span = upper - lower
            slack = 1e-9 * (span if span > 1.0 else 1.0)
            out.append((a, joint, lower - slack, upper + slack))
        return out


def _combine(chains: dict) -> str:
    """The sums by place combined as ((0 + 1) + (2 + 3)); an absent sum is +0.0, which adds nothing."""
    left = [chains[r] for r in (0, 1) if r in chains]
    right = [chains[r] for r in (2, 3) if r in chains]
    parts = [f"({' + '.join(x)})" if len(x) > 1 else x[0] for x in (left, right) if x]
    return " + ".join(parts) if len(parts) > 1 else parts[0]


def _wname(key) -> str:
    kind, t, m = key
    if kind == "p":
        return f"p{t}_{m}" if m > 1 else f"t{t}"
    return f"{kind}{t}_{m}"


class _Body:
    """Straight-line statements for a set of slots, over the type macro T_ (double, or a vector of states)."""

    def __init__(self, model: _Model, slots):
        self.m = model
        self.lines: list[str] = []
        self.slots = {s: model.slots[s] for s in sorted(slots) if s in model.slots}
        weights, prods = set(), {}
        for terms in self.slots.values():
            for _, key in terms:
                for i in range(len(key)):
                    weights.add(key[i])
                    if i >= 1:
                        prods.setdefault(key[: i + 1], None)
        self.trig = sorted({k[1] for k in weights if k[0] in "cs"})
        self.polys = sorted({k[1] for k in weights if k[0] == "p"})
        self.weights = weights
        self.prods = prods
        self.joints = sorted({model.poly_by_index[t][1] for t in self.polys})  # trig1_ reads the others

    def inline_products(self) -> set:
        """The products the batch makes where it uses them, not stored (the same multiply: the same bits).

        Those that, with the longer products made from them, at most :data:`INLINE_USES` blocks use: a
        multiply at each use costs less than a store and its loads.
        """
        _, columns = _grouped(self.m, *self.m.layout())
        uses: dict = {}
        for cols in columns:
            for key in {key for key, _, _ in cols}:
                uses[key] = uses.get(key, 0) + 1
        children: dict = {}
        for key in self.prods:
            children[key[:-1]] = children.get(key[:-1], 0) + 1
        return {key for key in self.prods if uses.get(key, 0) + children.get(key, 0) <= INLINE_USES}

    def names(self) -> dict:
        """Where :meth:`emit` leaves each slot's value."""
        return {slot: f"E_[{slot}]" for slot in self.slots}

    def emit_blocks(self) -> tuple[list[str], list[str], dict]:
        """One state's entries in vectors of :data:`BLOCK` entries: (coefficient table, statements, names).

        In :meth:`_Model.layout`'s blocks: each product is broadcast once and fused, times a vector of its
        coefficients in the block (0 where an entry does not use it), into the block's sum that the column
        belongs to, in :meth:`_Model.key_order`. Each lane so makes its entry's sums as :meth:`emit`'s
        chains do, from +0.0; the padding adds +-0 * b, which never changes a sum that starts from +0.0 (a
        non-finite b makes the entry's own term, and so the result, non-finite too). The statements store
        the blocks to ``A``; the names say where each entry is (``A_[...]``).
        """
        m = self.m
        blocks, columns = m.layout()
        keys = sorted(m.key_order(), key=m.key_order().get)
        table, updates = [], {k: [] for k in keys}
        for b, cols in enumerate(columns):
            for key, vec, r in cols:
                updates[key].append((b, r, len(table)))
                table.append(
                    "{" + ", ".join("0" if v == 0 and math.copysign(1, v) > 0 else _lit(v) for v in vec) + "}"
                )
        lines = self.emit(into=None, entries=False)
        names = self._names
        used = [sorted({r for _, _, r in cols}) for cols in columns]
        lines += [f"V8_ a{b}_{r} = ZV8_;" for b in range(len(blocks)) for r in used[b]]
        for key in keys:
            if not updates[key]:
                continue
            if key:
                value = names[key] if len(key) > 1 else _wname(key[0])
                lines.append(f"{{ V8_ x = BC8_({value}); REG_(x);")
                lines += [f"  a{b}_{r} = FMA8_(KB_[{k}], x, a{b}_{r});" for b, r, k in updates[key]]
                lines.append("}")
            else:
                lines += [f"a{b}_{r} = a{b}_{r} + KB_[{k}];" for b, r, k in updates[key]]
        for b in range(len(blocks)):
            total = _combine({r: f"a{b}_{r}" for r in used[b]})
            lines.append(f"{{ const V8_ t = {total}; memcpy(A + {BLOCK * b}, &t, sizeof t); }}")
        where = {
            s: f"A_[{BLOCK * b + lane}]" for b, block in enumerate(blocks) for lane, s in enumerate(block)
        }
        self.blocks_size = max(BLOCK * len(blocks), 1)
        return table, lines, where

    def emit(self, into: str | None = None, entries: bool = True, fold: _Chains | None = None) -> list[str]:
        """The statements; the entries go to a local array, or to the array ``into`` points to.

        With ``entries`` False: only the axis weights and the products (``self._names``), for
        :meth:`emit_blocks`. With ``fold``: no entry is stored; each is added into the torque's sums
        (:class:`_Chains`) as its block makes it.
        """
        m, out = self.m, []
        for t in self.trig:
            top = max(k[2] for k in self.weights if k[0] in "cs" and k[1] == t)
            out.append(f"const T_ c{t}_1 = c_{t}, s{t}_1 = s_{t};")
            for h in range(2, top + 1):
                out.append(
                    f"const T_ c{t}_{h} = c{t}_{h - 1} * c_{t} - s{t}_{h - 1} * s_{t}, "
                    f"s{t}_{h} = s{t}_{h - 1} * c_{t} + c{t}_{h - 1} * s_{t};"
                )
        for t in self.polys:
            _, joint, lower, upper, clamp, scale = m.poly_by_index[t]
            x = f"CLAMP_(q_{joint}, {_lit(lower)}, {_lit(upper)})" if clamp else f"q_{joint}"
            out.append(f"const T_ t{t} = ({x} - {_lit(lower)}) * {_lit(scale)};")
            top = max(k[2] for k in self.weights if k[0] == "p" and k[1] == t)
            for h in range(2, top + 1):
                prev = f"p{t}_{h - 1}" if h > 2 else f"t{t}"
                out.append(f"const T_ p{t}_{h} = {prev} * t{t};")
        names, stored = {}, 0
        inline = self.inline_products() if fold is not None else set()
        for key in sorted(self.prods, key=len):
            head = key[:-1]
            a = names[head] if len(head) > 1 else _wname(head[0])
            if key in inline:  # made where it is used: one multiply there, not a store and loads
                names[key] = f"({a} * {_wname(key[-1])})"
                continue
            # in a local array, not in names: the values stay in memory (L1) and the compiler's register
            # allocation stays linear in the code's size
            name = f"B_[{stored}]"
            stored += 1
            names[key] = name
            out.append(f"{name} = {a} * {_wname(key[-1])};")
        self.vars = {}
        self._names = names
        if not entries:
            out.insert(0, f"T_ Bs_[{max(len(self.prods), 1)}], *B_ = Bs_;")
            out.insert(1, "LAUNDER_(B_);")
            return out
        if fold is not None:
            out.insert(0, f"T_ Bs_[{max(stored, 1)}], *B_ = Bs_;")
            out.insert(1, "LAUNDER_(B_);")
            out += fold.declare()
        elif into:
            out.insert(0, f"T_ Bs_[{max(len(self.prods), 1)}], *B_ = Bs_, *E_ = {into};")
        else:
            out.insert(0, f"T_ Bs_[{max(len(self.prods), 1)}], Es_[{self.m.width}], *B_ = Bs_, *E_ = Es_;")
        if fold is None:
            out.insert(1, "LAUNDER_(B_); LAUNDER_(E_);")
        # Block by block (_Model.layout), column by column: each product is read once per block and fused
        # into the sum of every entry of the block that has the term. Each entry so makes the SPLIT chains
        # emit_blocks' lanes make, from +0.0, in key order, each term fused (a + c x rounded once), combined
        # alike: the same bits, where emit_blocks' padding (0 x) never changes one.
        blocks, columns = m.layout()
        if fold is not None:  # the batch: GROUP blocks at a time, each product read once for all of them
            blocks, columns = _grouped(m, blocks, columns)
        for block, cols in zip(blocks, columns, strict=True):
            mine = [s for s in block if s in self.slots]
            if not mine:
                continue
            out.append("{")
            acc = {}
            for s in mine:
                for r in sorted({r for _, _, r in m.split(s)}):
                    acc[(s, r)] = f"e{s}_{r}"
            out.append(" ".join(f"T_ {v} = ZERO_;" for v in acc.values()))
            todo = {s: list(m.split(s)) for s in mine}
            pending = [(key, r) for key, _, r in cols]
            while pending:  # a column again while an entry's next term is its (a key given twice)
                key, r = pending[0]
                users = []
                for s in mine:
                    if todo[s] and todo[s][0][1] == key and todo[s][0][2] == r:
                        users.append((s, todo[s].pop(0)[0]))
                if not users:
                    pending.pop(0)
                    continue
                if key:
                    x = names[key] if len(key) > 1 else _wname(key[0])
                    out.append(f"{{ T_ x = {x}; REG_(x);")
                    out += [f"  e{s}_{r} = FMA_({_lit(c)}, x, e{s}_{r});" for s, c in users]
                    out.append("}")
                else:
                    out += [f"e{s}_{r} = e{s}_{r} + {_lit(c)};" for s, c in users]
            for s in mine:
                assert not todo[s], (s, todo[s])
                total = _combine({r: v for (t, r), v in acc.items() if t == s})
                if fold is not None:
                    out.append(f"const T_ E{s} = {total};")
                    out += fold.add(s, f"E{s}")
                    continue
                out.append(f"E_[{s}] = {total};")
                self.vars[s] = f"E_[{s}]"
            out.append("}")
        for slot, terms in self.slots.items():  # entries of no terms
            if not terms:
                if fold is not None:
                    out += fold.add(slot, "ZERO_")
                    continue
                out.append(f"E_[{slot}] = K_(0.0);")
                self.vars[slot] = f"E_[{slot}]"
        return out


def _grouped(m: _Model, blocks: list, columns: list) -> tuple[list, list]:
    """:meth:`_Model.layout`'s blocks, :data:`GROUP` at a time: their entries, their columns merged.

    The columns in key order: each entry still sums its terms in key order (the same bits); a product used by
    several of the blocks is read once for them all, and more sums are in flight at once.
    """
    order = m.key_order()
    out_blocks, out_columns = [], []
    for i in range(0, len(blocks), GROUP):
        out_blocks.append([s for block in blocks[i : i + GROUP] for s in block])
        seen: dict = {}
        for cols in columns[i : i + GROUP]:
            for key, vec, r in cols:
                seen.setdefault((order[key], r), (key, vec, r))
        out_columns.append([seen[k] for k in sorted(seen)])
    return out_blocks, out_columns


def _slot_j(n: int, i: int, j: int) -> int:
    """The packed slot of J_ij (i <= j)."""
    return n + i * n - i * (i - 1) // 2 + (j - i)


def _slot_c(n: int, i: int, k: int) -> int:
    tri = n * (n + 1) // 2
    return n + tri + i * tri + k


def _pairs(n: int):
    out = []
    for i in range(n):
        for j in range(i, n):
            out.append((i, j))
    return out


def _fused(terms: list) -> str:
    """A sum of (a, x) products (x None: a alone) in order, each product after the first fused into it."""
    out = None
    for a, x in terms:
        if out is None:
            out = a if x is None else f"{a} * {x}"
        else:
            out = f"({out} + {a})" if x is None else f"FMA_({a}, {x}, {out})"
    return out


def _velocity_sums(m: _Model, vars_: dict, lines: list[str], name: str = "h") -> None:
    """h_i = sum over the pairs k of C_ik (qd_i qd_j, doubled off the diagonal), in the kernel's order."""
    n = m.n
    used = set()
    sums = []
    for i in range(n):
        terms = []
        for k in range(len(_pairs(n))):
            slot = _slot_c(n, i, k)
            if slot in vars_:
                terms.append((vars_[slot], f"w{k}"))
                used.add(k)
        sums.append(_fused(terms) if terms else None)
    for k, (a, b) in enumerate(_pairs(n)):
        if k in used:
            lines.append(f"const T_ w{k} = qd_{a} * qd_{b}" + (";" if a == b else " * 2.0;"))
    for i in range(n):
        if sums[i] is not None:
            lines.append(f"const T_ {name}{i} = {sums[i]};")
    return sums


class _Chains:
    """The torque's sums, fed entry by entry in :meth:`_Model.order`: the same order on every path.

    tau_i = g_i + h_i: g_i sums G_i and J_ij qdd_j (J_ji qdd_j below the diagonal), h_i the C_ik w_k (w_k =
    qd_a qd_b, doubled off the diagonal), each in the order its entries come; the first term of a sum is
    its value (a product, unfused), each later one fused into it.
    """

    def __init__(self, m: _Model, slots):
        self.m, n = m, m.n
        self.tri = m.tri
        self.slots = set(slots)
        self.started: set = set()
        self.names = {}
        for i in range(n):
            self.names[i] = [(f"g{i}", i, None)]
        for i, j in _pairs(n):
            t = [(f"g{i}", _slot_j(n, i, j), f"qdd_{j}")]
            if j != i:
                t.append((f"g{j}", _slot_j(n, i, j), f"qdd_{i}"))
            self.names[_slot_j(n, i, j)] = t
        for i in range(n):
            for k in range(self.tri):
                self.names[_slot_c(n, i, k)] = [(f"h{i}", _slot_c(n, i, k), f"w{k}")]
        self.sums = {x for s in self.slots for x, _, _ in self.names.get(s, [])}

    def declare(self) -> list[str]:
        """The velocity products and the sums, before the first :meth:`add`."""
        out = []
        for k, (a, b) in enumerate(_pairs(self.m.n)):
            if f"w{k}" in {w for s in self.slots for _, _, w in self.names.get(s, [])}:
                out.append(f"const T_ w{k} = qd_{a} * qd_{b}" + (";" if a == b else " * 2.0;"))
        if self.sums:
            out.append("T_ " + ", ".join(sorted(self.sums)) + ";")
        return out

    def add(self, slot: int, value: str) -> list[str]:
        """Entry ``slot`` (its value in ``value``) added into the sums that it is a term of."""
        out = []
        for name, _, x in self.names.get(slot, []):
            if name not in self.started:
                self.started.add(name)
                out.append(f"{name} = {value};" if x is None else f"{name} = {value} * {x};")
            else:
                out.append(
                    f"{name} = {name} + {value};" if x is None else f"{name} = FMA_({value}, {x}, {name});"
                )
        return out

    def total(self, i: int) -> str:
        g, h = f"g{i}" in self.started, f"h{i}" in self.started
        if g and h:
            return f"g{i} + h{i}"
        return f"g{i}" if g else (f"h{i}" if h else "ZERO_")


def _torque_lines(m: _Model, body: _Body, names: dict | None = None) -> list[str]:
    """tau_i by :class:`_Chains` in :meth:`_Model.order`; then the rotor inertia or the friction.

    With ``names`` the entries are already computed, entry s at ``names[s]``; without, each entry is added
    into the sums as it is made (the batch: no entry is stored).
    """
    n = m.n
    if names is None:
        chains = _Chains(m, body.slots)
        lines = body.emit(fold=chains)
    else:
        chains = _Chains(m, names)
        lines = chains.declare()
        for s in m.order():
            if s in names:
                lines += chains.add(s, names[s])
    arm, visc, cpos, cneg = (m.drives[k] for k in range(4))
    for i in range(n):
        lines.append(f"T_ tau{i} = {chains.total(i)};")
    rigid, soft = [], []
    for i in range(n):
        if arm[i] != 0.0:
            rigid.append(f"tau{i} = tau{i} - {_lit(arm[i])} * qdd_{i};")
        if visc[i] != 0.0 or cpos[i] != 0.0 or cneg[i] != 0.0:
            coulomb = f"COUL_(qd_{i}, {_lit(cpos[i])}, {_lit(cneg[i])})"
            soft.append(f"tau{i} = tau{i} + ({_lit(visc[i])} * qd_{i} + {coulomb});")
    lines.append("if (rigid) {")
    lines += ["    " + s for s in rigid]
    lines.append("} else {")
    lines += ["    " + s for s in soft]
    lines.append("}")
    return lines


_TYPES_SCALAR = """\
#define T_ double
#define ZERO_ 0.0
#define K_(x) (x)
#define FMA_(a, x, b) fma((a), (x), (b))
#define CLAMP_(x, lo, hi) ((x) < (lo) ? (lo) : ((x) > (hi) ? (hi) : (x)))
#define COUL_(v, cp, cn) ((v) > 0 ? (cp) : ((v) < 0 ? (cn) : 0.0))
"""

_TYPES_VECTOR = """\
#define T_ VT_
#define ZERO_ ZV_
#define K_(x) BC_(x)
#define FMA_(a, x, b) FMAV_(BC_(a), (x), (b))
#define CLAMP_(x, lo, hi) vclamp_((x), (lo), (hi))
#define COUL_(v, cp, cn) SEL_((v) > 0, BC_(cp), SEL_((v) < 0, BC_(cn), ZV_))
"""

_UNDEF = "#undef T_\n#undef ZERO_\n#undef K_\n#undef FMA_\n#undef CLAMP_\n#undef COUL_\n"

# The sine and cosine of x, |x| <= SINCOS_LIMIT, by one arithmetic for a double and for a vector (the same
# bits): k = x 2/pi rounded to an integer (by the 1.5 * 2^52 shift), r = x - k pi/2 in three parts (Cephes'
# DP1..DP3 doubled, so k * P1 and k * P2 are exact), Cephes' minimax polynomials on [-pi/4, pi/4], and the
# quadrant from k's last two bits.
_SINCOS = """\
static inline void NAME_(T_ x, T_ *s, T_ *c) {
    const double mg = 6755399441055744.0;
    T_ k = (x * 0.63661977236758134308 + mg) - mg;
    T_ r = ((x - k * 1.57079625129699707031) - k * 7.54978941586159635335e-8) -
        k * 5.39030285815811905290e-15;
    T_ h = k * 0.5;
    M_ odd = h != ((h + mg) - mg);
    T_ k2 = (k - ONE01_(odd)) * 0.5;
    T_ h2 = k2 * 0.5;
    M_ odd2 = h2 != ((h2 + mg) - mg);
    T_ z = r * r;
    T_ sr = r + r * z * (((((1.58962301576546568060e-10 * z + -2.50507477628578072866e-8) * z +
        2.75573136213857245213e-6) * z + -1.98412698295895385996e-4) * z + 8.33333333332211858878e-3) * z +
        -1.66666666666666307295e-1);
    T_ cr = (1.0 - 0.5 * z) + z * z * (((((-1.13585365213876817300e-11 * z + 2.08757008419747316778e-9) * z +
        -2.75573141792967388112e-7) * z + 2.48015872888517045348e-5) * z + -1.38888888888730564116e-3) * z +
        4.16666666666665929218e-2);
    T_ sv = SEL_(odd, cr, sr), cv = SEL_(odd, sr, cr);
    *s = SEL_(odd2, -sv, sv);
    *c = SEL_(odd ^ odd2, -cv, cv);
}
"""

_VECTOR_TYPES = """\
typedef double V{L}_ __attribute__((vector_size({B})));
typedef long long V{L}L_ __attribute__((vector_size({B})));
static const V{L}_ ZV{L}_ = {{{Z}}};
#define BC{L}_(x) ((x) - ZV{L}_)
#define SEL{L}_(m, a, b) ((V{L}_)((((V{L}L_)(a)) & (m)) | (((V{L}L_)(b)) & ~(m))))
#define SEL_(m, a, b) SEL{L}_(m, a, b)
#define ONE01_(m) ((V{L}_)((V{L}L_)BC{L}_(1.0) & (m)))
#define T_ V{L}_
#define M_ V{L}L_
#define NAME_ sincos{L}_
static inline __attribute__((always_inline)) V{L}_ vclamp{L}_(V{L}_ x, double lo, double hi) {{
    V{L}_ l = BC{L}_(lo), h = BC{L}_(hi);
    x = SEL{L}_(x < l, l, x);
    return SEL{L}_(x > h, h, x);
}}
"""

_VECTOR_PRELUDE = (
    "#if defined(__GNUC__) && defined(__x86_64__) && defined(__linux__)\n#define CSM_GEN_VECTOR 1\n"
    # fused multiply-adds of vectors: GCC's builtins (immintrin.h alone costs 0.7 s of every compile)
    "#if defined(__clang__)\n#include <immintrin.h>\n"
    "#define FMA8_ _mm512_fmadd_pd\n#define FMA4_ _mm256_fmadd_pd\n"
    "#else\n#define FMA8_(a, b, c) __builtin_ia32_vfmaddpd512_mask((a), (b), (c), (unsigned char)-1, 4)\n"
    "#define FMA4_(a, b, c) __builtin_ia32_vfmaddpd256((a), (b), (c))\n#endif\n"
    + "".join(
        _VECTOR_TYPES.format(L=lanes, B=8 * lanes, Z=", ".join(["0.0"] * lanes))
        + _SINCOS.replace("static inline void", "static inline __attribute__((always_inline)) void")
        + "#undef T_\n#undef M_\n#undef NAME_\n#undef ONE01_\n#undef SEL_\n"
        for lanes in (8, 4)
    )
    + "#endif\n"
)

# The generic names the vector torque body is written in, for vectors of L states.
_VECTOR_NAMES = (
    "#define VT_ V{L}_\n#define VM_ V{L}L_\n#define VL_ {L}\n#define ZV_ ZV{L}_\n#define BC_(x) BC{L}_(x)\n"
    "#define FMAV_ {F}\n#define LANES_(a, j) {LANES}\n"
    "#define SEL_(m, a, b) SEL{L}_(m, a, b)\n#define vclamp_ vclamp{L}_\n#define sincosv_ sincos{L}_"
)
_VECTOR_UNDEF = (
    "#undef VT_\n#undef VM_\n#undef VL_\n#undef ZV_\n#undef BC_\n#undef FMAV_\n"
    "#undef SEL_\n#undef vclamp_\n#undef sincosv_\n#undef LANES_\n"
)

# The scratch arrays' pointers, hidden from the optimizer: it then cannot forward every stored value into a
# register over the whole function, whose register allocation would grow with the square of its size
# (58 s instead of seconds for the PUMA).
_LAUNDER = """\
#if defined(__GNUC__)
#define LAUNDER_(p) __asm__("" : "+r"(p))
#define NOINLINE_ __attribute__((noinline))
#else
#define LAUNDER_(p) (void)(p)
#define NOINLINE_
#endif
/* A product read once into a register for all the terms of a block: otherwise the compiler folds the load
 * into each term and broadcasts each coefficient apart (two instructions a term instead of one). */
#if defined(__GNUC__) && defined(__x86_64__)
#define REG_(x) __asm__("" : "+v"(x))
#else
#define REG_(x) (void)(x)
#endif
"""

_SCALAR_SINCOS = (
    "#define T_ double\n#define M_ int\n#define NAME_ sincos1_\n#define SEL_(m, a, b) ((m) ? (a) : (b))\n"
    "#define ONE01_(m) ((double)(m))\n"
    + _SINCOS
    + "#undef T_\n#undef M_\n#undef NAME_\n#undef SEL_\n#undef ONE01_\n"
)


def c_identifier(s: str) -> str:
    """``s`` as a C identifier: other characters as ``_``, and not starting with a digit."""
    s = re.sub(r"[^0-9A-Za-z_]", "_", s)
    return s if s and not s[0].isdigit() else "t_" + s


def header(plan, prefix: str) -> str:
    """The standalone header of :func:`generate`'s C for ``prefix``."""
    n = int(plan.n)
    guard = prefix.upper() + "_H"
    return f"""\
/* {plan.robot}: csm table kernel, generated by `csm-tablegen codegen` (client/codegen.py).
 * {n} joints: {", ".join(plan.names)}.
 * States are rows of {n} doubles [rad or m, /s, /s^2]; torques [N m or N].
 * Returns 0; 1 a position outside an axis whose policy is "error" (bad[0] the state, bad[1] the axis); 4 a
 * position outside a joint's domain (bad[1] the joint); 5 a result that is not finite (bad[0] the state;
 * accel: bad[1] the stage, 0 G + h + friction, 1 tau - G - h - friction, 2 qdd); 6 a mass matrix that is
 * not positive definite. Thread-safe, no allocation, no global state. */
#ifndef {guard}
#define {guard}

#include <stdint.h>

#define {prefix.upper()}_DOF {n}
#define {prefix.upper()}_WIDTH {n + n * (n + 1) // 2 * (n + 1)}

/* tau (b, n); state s reads q, qd, qdd at s * stride (n for separate arrays).
 * rigid: no rotor inertia or friction. */
int {prefix}_torque(int64_t b, int64_t stride, const double *q, const double *qd, const double *qdd,
    int rigid, double *tau, int64_t *bad);
/* packed [G, triu(J), triu(C_1), ..., triu(C_n)], (b, WIDTH) */
int {prefix}_packed(int64_t b, const double *q, double *out, int64_t *bad);
/* J (b, n, n) [kg m^2], rotor inertia included */
int {prefix}_inertia(int64_t b, const double *q, double *out, int64_t *bad);
/* G (b, n) */
int {prefix}_gravity(int64_t b, const double *q, double *out, int64_t *bad);
/* h = [qd^T C_i qd]_i (b, n) */
int {prefix}_coriolis(int64_t b, const double *q, const double *qd, double *out, int64_t *bad);
/* viscous and Coulomb friction (b, n) */
void {prefix}_friction(int64_t b, const double *qd, double *out);
/* qdd (b, n) = J^-1 (tau - G - h [- friction]), J without rotor inertia when rigid */
int {prefix}_accel(int64_t b, const double *q, const double *qd, const double *tau, int rigid, double *qdd,
    int64_t *bad);
/* the sha256 of the plan this was generated from (hex) */
const char *{prefix}_digest(void);
/* the joints n of every state and result row */
int64_t {prefix}_joints(void);
/* the sha256 its table's stored plan states (hex; empty for none): a loader checks it against its table */
const char *{prefix}_plan_sha256(void);
/* 1: this CPU runs this code (always, for this portable C) */
int {prefix}_usable(void);
/* the code that serves: "scalar" for this portable C */
const char *{prefix}_isa(void);

#endif
"""


def generate(
    plan,
    prefix: str = "csm_gen",
    *,
    vector: bool = False,
    include: str | None = None,
    plan_sha256: str = "",
) -> str:
    """C source for a table's plan.

    Args:
        plan: a validated :class:`client._compiled.Plan` of the robot's own terms, in coefficient form.
        prefix: the functions' prefix (a C identifier).
        vector: add the vector batch torque and the vector sines and cosines (GCC on x86-64 Linux).
        include: a header to include instead of declaring the functions static-free in place.
        plan_sha256: the sha256 (64 hex digits) the table's stored plan states, which ``PFX_plan_sha256``
            returns for a loader to compare with its table's; empty for none.

    Raises:
        Unsupported: the plan has multilinear groups, or terms other than the robot's own.
    """
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", prefix):
        raise ValueError(f"prefix {prefix!r} is not a C identifier")
    if not re.fullmatch(r"(?:[0-9a-f]{64})?", plan_sha256):
        raise ValueError(f"plan_sha256 {plan_sha256!r} is not 64 lowercase hex digits")
    m = _Model(plan)
    m.trig_by_index = {v[0]: v for v in m.trig.values()}
    m.poly_by_index = {v[0]: v for v in m.poly.values()}
    n, tri, width = m.n, m.tri, m.width
    digest = plan_digest(plan)
    out = [
        f"/* {plan.robot}: csm table kernel generated from plan sha256 {digest} (client/codegen.py). */",
        "#include <math.h>",
        "#include <stdint.h>",
        "#include <stdio.h>",
        "#include <stdlib.h>",
        "#include <string.h>",
    ]
    if include:
        out.append(f'#include "{include}"')
    out.append("")
    out.append(f"#define NJ_ {n}")
    arm = ", ".join(_lit(x) for x in m.drives[0])
    out.append(f"static const double ARM_[NJ_] = {{{arm}}};")
    out.append(_LAUNDER)
    out.append(_SCALAR_SINCOS)
    if vector:
        out.append(_VECTOR_PRELUDE)
    trig = [m.trig_by_index[t] for t in range(len(m.trig))]
    nt = len(trig)
    trig_joints = sorted({t[1] for t in trig})

    # checks: the domain of every joint, then the range of every "error" axis, as the interpreter orders them
    out.append("static inline int check_(const double *q, int64_t *axis) {")
    for j in range(n):  # straight-line, literal bounds: an unbounded joint only refuses NaN
        lo, hi = float(m.domain[j, 0]), float(m.domain[j, 1])
        conds = [f"q[{j}] >= {_lit(lo)}" for _ in [0] if lo != -math.inf]
        conds += [f"q[{j}] <= {_lit(hi)}" for _ in [0] if hi != math.inf]
        cond = " && ".join(conds) if conds else f"q[{j}] == q[{j}]"
        out.append(f"    if (!({cond})) {{ *axis = {j}; return 4; }}")
    for a, joint, lo, hi in m.checks():
        out.append(
            f"    if (q[{joint}] < {_lit(lo)} || q[{joint}] > {_lit(hi)}) {{ *axis = {a}; return 1; }}"
        )
    out.append("    return 0;")
    out.append("}")
    out.append(
        "/* whether a position is beyond the polynomial sine's reach: then libm's, for the whole state */"
    )
    out.append("static int big_(const double *q) {")
    cond = " || ".join(f"!(fabs(q[{j}]) <= {_lit(SINCOS_LIMIT)})" for j in trig_joints) or "0"
    out.append(f"    (void)q;\n    return {cond};")
    out.append("}")
    # one state's sines and cosines
    xs = []
    for _, joint, lower, upper, clamp in trig:
        if clamp:
            lo, hi = _lit(lower), _lit(upper)
            xs.append(f"q[{joint}] < {lo} ? {lo} : (q[{joint}] > {hi} ? {hi} : q[{joint}])")
        else:
            xs.append(f"q[{joint}]")
    if vector:
        # one state's sines across joints in vectors of 8 (AVX-512) or 4 (AVX2), the one the library chose
        # when it loaded (isa_, as the rest of the code): the same bits as one at a time
        out.append("#ifdef CSM_GEN_VECTOR")
        out.append("static int isa_; /* 2 AVX-512, 1 AVX2 and FMA, 0 scalar: set when the library loads */")
        for lanes, target in ((8, "avx512f"), (4, "avx2,fma")):
            if not nt:
                break
            out.append(
                f'__attribute__((target("{target}"))) static NOINLINE_ void '
                f"trig{lanes}_(const double *q, double *S, double *C) {{"
            )
            for c0 in range(0, nt, lanes):
                chunk = xs[c0 : c0 + lanes]
                out.append("    {")
                parts = ", ".join(f"({x})" for x in chunk) + ", 0.0" * (lanes - len(chunk))
                out.append(f"        V{lanes}_ x = {{{parts}}}, s, c;")
                out.append(f"        sincos{lanes}_(x, &s, &c);")
                for i in range(len(chunk)):
                    out.append(f"        S[{c0 + i}] = s[{i}]; C[{c0 + i}] = c[{i}];")
                out.append("    }")
            out.append("}")
        out.append("#endif")
    out.append("static void trig1_(const double *q, double *S, double *C) {")
    if nt == 0:
        out.append("    (void)q; (void)S; (void)C;")
    else:
        out.append("    if (big_(q)) { /* as the interpreter: the reduced angle, libm */")
        for k, (_, joint, lower, upper, clamp) in enumerate(trig):
            if clamp:
                out.append(
                    f"        {{ double x = q[{joint}]; if (x < {_lit(lower)}) x = {_lit(lower)}; "
                    f"if (x > {_lit(upper)}) x = {_lit(upper)}; S[{k}] = sin(x); C[{k}] = cos(x); }}"
                )
            elif _is_periodic(m, k):
                lo = _lit(lower)
                out.append(
                    f"        {{ double u = fmod(q[{joint}] - {lo}, 6.283185307179586476925286766559); "
                    f"if (u < 0) u += 6.283185307179586476925286766559; double x = {lo} + u; "
                    f"S[{k}] = sin(x); C[{k}] = cos(x); }}"
                )
            else:
                out.append(f"        S[{k}] = sin(q[{joint}]); C[{k}] = cos(q[{joint}]);")
        out.append("        return;")
        out.append("    }")
        if vector:
            out.append("#ifdef CSM_GEN_VECTOR")
            out.append("    if (isa_ == 2) { trig8_(q, S, C); return; }")
            out.append("    if (isa_ == 1) { trig4_(q, S, C); return; }")
            out.append("#endif")
        for k, x in enumerate(xs):  # for any x86-64: no AVX
            out.append(f"    sincos1_({x}, &S[{k}], &C[{k}]);")
    out.append("}")

    def scalar_prologue(joints, vel: bool, acc: bool, trig_used) -> list[str]:
        lines = [f"const double q_{j} = q[{j}];" for j in joints]
        if vel:
            lines += [f"const double qd_{j} = qd[{j}];" for j in range(n)]
        if acc:
            lines += [f"const double qdd_{j} = qdd[{j}];" for j in range(n)]
        if trig_used:
            lines.append(f"double S[{max(nt, 1)}], C[{max(nt, 1)}];")
            lines.append("trig1_(q, S, C);")
            lines += [f"const double s_{t} = S[{t}], c_{t} = C[{t}];" for t in trig_used]
        return lines

    def fn(signature: str, lines: list[str], attrs: str = "static") -> None:
        lines = _used(lines)
        out.append(f"{attrs} {signature} {{")
        out.extend("    " + x for x in lines)
        out.append("}")

    all_slots = set(range(width))
    if vector:  # the rest for AVX2 and FMA (fma inline), which the loader requires (PFX_usable)
        out.append('#ifdef CSM_GEN_VECTOR\n#pragma GCC push_options\n#pragma GCC target("avx2,fma")\n#endif')
    # ---- every entry of one state, once in the code: for torque, packed and accel
    out.append(_TYPES_SCALAR)
    body = _Body(m, all_slots)
    prologue = scalar_prologue(body.joints, False, False, body.trig)
    velocities = [f"const double qd_{j} = qd[{j}], qdd_{j} = qdd[{j}];" for j in range(n)]

    def one_state(names: dict, call: str) -> tuple[list[str], list[str]]:
        """torque1_'s and packed1_'s statements from an entries call that leaves entry s at names[s]."""
        torque = call + velocities + _torque_lines(m, body, names=names)
        torque += [f"tau[{i}] = tau{i};" for i in range(n)]
        packed = [*call, f"memset(out, 0, sizeof(double) * {width});"]
        packed += [f"out[{slot}] = {v};" for slot, v in names.items() if v != "0.0"]
        return _used(torque), _used(packed)

    scalar = one_state(body.names(), [f"double E_[{width}];", "entries1_(q, E_);"])
    if vector:
        # the entries in vectors of 8 with AVX-512; else one at a time (AVX2 and FMA: the cache refuses a
        # CPU without them). The same operations, so the same bits, either way
        table, lines, where = body.emit_blocks()
        for slot, terms in body.slots.items():
            if not terms:
                where[slot] = "0.0"  # as the batch's constant 0.0 entry: the same products with it
        out.append("#ifdef CSM_GEN_VECTOR")
        out.append(f"static const V8_ KB_[{max(len(table), 1)}] = {{")
        out.extend(f"    {row}," for row in table or ["{0}"])
        out.append("};")
        fn(
            '__attribute__((target("avx512f"))) static NOINLINE_ void entries_(const double *q, double *A)',
            prologue + lines,
            attrs="",
        )
        out.append('__attribute__((target("avx2,fma")))')
        fn("NOINLINE_ void entries1_(const double *q, double *E)", prologue + body.emit("E"))
        out.append("static int one512_; /* set with torque8_best_ */")
        vec = one_state(where, [f"double A_[{body.blocks_size}];", "entries_(q, A_);"])
        for name, sig, k in (
            ("torque1_", "const double *q, const double *qd, const double *qdd, int rigid, double *tau", 0),
            ("packed1_", "const double *q, double *out", 1),
        ):
            out.append(f"static void {name}({sig}) {{")
            out.append("    if (one512_) {")
            out.extend("        " + x for x in vec[k])
            out.append("        return;")
            out.append("    }")
            out.extend("    " + x for x in scalar[k])
            out.append("}")
        out.append("#else")
    fn("NOINLINE_ void entries1_(const double *q, double *E)", prologue + body.emit("E"))
    fn(
        "void torque1_(const double *q, const double *qd, const double *qdd, int rigid, double *tau)",
        scalar[0],
    )
    fn("void packed1_(const double *q, double *out)", scalar[1])
    if vector:
        out.append("#endif")
    # ---- inertia, gravity, coriolis: one state, from the packed entries (not the hot path: no more code)
    pk = {slot: f"pk[{slot}]" for slot in body.slots}
    head = [f"double pk[{width}];", "packed1_(q, pk);"]
    lines = list(head)
    for i in range(n):
        for j in range(i, n):
            v = pk.get(_slot_j(n, i, j), "0.0")
            lines.append(f"out[{i * n + j}] = {v};" + (f" out[{j * n + i}] = {v};" if i != j else ""))
    fn("void inertia1_(const double *q, double *out)", lines)
    fn(
        "void gravity1_(const double *q, double *out)",
        head + [f"out[{i}] = {pk.get(i, '0.0')};" for i in range(n)],
    )
    lines = head + [f"const double qd_{j} = qd[{j}];" for j in range(n)]
    cor = {s: v for s, v in pk.items() if s >= n + tri}
    sums = _velocity_sums(m, cor, lines)
    lines += [f"out[{i}] = {f'h{i}' if sums[i] is not None else '0.0'};" for i in range(n)]
    fn("void coriolis1_(const double *q, const double *qd, double *out)", lines)
    out.append(_UNDEF)

    # ---- accel, one state: the packed terms, then the kernel's known torques, Cholesky and its solve
    acc = [f"double pk[{width}];", "packed1_(q, pk);"]
    visc, cpos, cneg = m.drives[1], m.drives[2], m.drives[3]
    for k, (a, b) in enumerate(_pairs(n)):
        acc.append(f"const double w{k} = qd[{a}] * qd[{b}]" + (";" if a == b else " * 2.0;"))
    for i in range(n):
        cs = [f"pk[{_slot_c(n, i, k)}] * w{k}" for k in range(tri) if _slot_c(n, i, k) in m.slots]
        acc.append(f"double known{i} = pk[{i}] + ({' + '.join(cs) if cs else '0.0'});")
        acc.append(
            f"if (!rigid) known{i} += {_lit(visc[i])} * qd[{i}] + "
            f"(qd[{i}] > 0 ? {_lit(cpos[i])} : (qd[{i}] < 0 ? {_lit(cneg[i])} : 0.0));"
        )
        acc.append(f"x[{i}] = tau[{i}] - known{i};")
        acc.append(f"if (!isfinite(known{i}) || !isfinite(x[{i}])) return isfinite(known{i}) ? 51 : 50;")
    # the lower triangle A[i][j] = J_ji (j <= i), minus the rotor inertia on the diagonal when rigid
    for i in range(n):
        for j in range(i + 1):
            a = f"pk[{_slot_j(n, j, i)}]"
            if i == j:
                a = f"(rigid ? {a} - ARM_[{i}] : {a})"
            subs = "".join(f" - l{i}_{k} * l{j}_{k}" for k in range(j))
            acc.append(f"double a{i}_{j} = {a}{subs};")
            if i == j:
                acc.append(f"if (!(a{i}_{i} > 0.0) || !isfinite(a{i}_{i})) return 6;")
                acc.append(f"const double l{i}_{i} = sqrt(a{i}_{i});")
            else:
                acc.append(f"const double l{i}_{j} = a{i}_{j} / l{j}_{j};")
    for i in range(n):
        subs = "".join(f" - l{i}_{k} * x[{k}]" for k in range(i))
        acc.append(f"x[{i}] = (x[{i}]{subs}) / l{i}_{i};")
    for i in reversed(range(n)):
        subs = "".join(f" - l{k}_{i} * x[{k}]" for k in range(i + 1, n))
        acc.append(f"x[{i}] = (x[{i}]{subs}) / l{i}_{i};")
    acc.append("for (int i = 0; i < NJ_; i++) if (!isfinite(x[i])) return 52;")
    acc.append("return 0;")
    fn("int accel1_(const double *q, const double *qd, const double *tau, int rigid, double *x)", acc)

    # ---- vector block torque: one body, built for AVX-512 in vectors of 8 states and for AVX2 in vectors
    # of 4 (a vector of 8 in AVX2 is lowered in halves, at twice the compile time); one chosen when the
    # library loads; neither: one state at a time
    if vector:
        body = _Body(m, all_slots)
        need_q = set(body.joints) | {m.trig_by_index[t][1] for t in body.trig}
        need_q = set(range(n))  # every position, for the checks
        # each lane's row: lanes past m repeat the first state (finite, never stored); each vector made from
        # its lanes' doubles (not stored lane by lane and read back whole, which stalls on the store buffer)
        lines = ["int64_t o_[VL_];", "for (int l = 0; l < VL_; l++) o_[l] = (l < m ? l : 0) * stride;"]
        for j in range(n):
            lines.append(f"const VT_ qd_{j} = LANES_(qd, {j}), qdd_{j} = LANES_(qdd, {j});")
        lines += [f"const VT_ q_{j} = LANES_(q, {j});" for j in sorted(need_q)]
        # the block's checks, as check_ and big_ make them, lane by lane: any failure, and the block is
        # evaluated one state at a time (which finds the first failing state, or takes libm's sines)
        lines.append("VM_ no_ = (VM_)ZV_;")
        for j in range(n):
            lo, hi = float(m.domain[j, 0]), float(m.domain[j, 1])
            conds = [f"(q_{j} >= BC_({_lit(lo)}))" for _ in [0] if lo != -math.inf]
            conds += [f"(q_{j} <= BC_({_lit(hi)}))" for _ in [0] if hi != math.inf]
            lines.append(f"no_ |= ~({' & '.join(conds)});" if conds else f"no_ |= q_{j} != q_{j};")
        for _, joint, lo, hi in m.checks():
            lines.append(f"no_ |= (q_{joint} < BC_({_lit(lo)})) | (q_{joint} > BC_({_lit(hi)}));")
        for j in sorted({t[1] for t in m.trig.values()}):
            lim = _lit(SINCOS_LIMIT)
            lines.append(f"no_ |= (q_{j} > BC_({lim})) | (q_{j} < BC_(-{lim}));")
        lines.append("long long any_ = 0;")
        lines.append("for (int l = 0; l < VL_; l++) any_ |= no_[l];")
        lines.append("if (any_) return 1;")
        for t in body.trig:
            _, joint, lower, upper, clamp = m.trig_by_index[t]
            x = f"vclamp_(q_{joint}, {_lit(lower)}, {_lit(upper)})" if clamp else f"q_{joint}"
            lines.append(f"VT_ s_{t}, c_{t};")
            lines.append(f"sincosv_({x}, &s_{t}, &c_{t});")
        lines += _torque_lines(m, body)
        lines.append("VM_ nf_ = (VM_)ZV_;")  # a result that is not finite: x - x is NaN, not 0
        lines += [f"nf_ |= (tau{i} - tau{i}) != ZV_;" for i in range(n)]
        lines.append("long long bad_ = 0;")
        lines.append("for (int l = 0; l < m; l++) {")
        lines += [f"    tau[l * NJ_ + {i}] = tau{i}[l];" for i in range(n)]
        lines.append("    bad_ |= nf_[l];")
        lines.append("}")
        lines.append("return bad_ ? 2 : 0;")
        sig = (
            "(int64_t m, int64_t stride, const double *q, const double *qd, const double *qdd, int rigid, "
            "double *tau)"
        )
        lines = _used(lines)
        out.append("#ifdef CSM_GEN_VECTOR")
        for lanes, isa, fma in ((8, "avx512f", "FMA8_"), (4, "avx2", "FMA4_")):
            each = ", ".join(f"(a)[o_[{lane}] + (j)]" for lane in range(lanes))
            out.append(_VECTOR_NAMES.format(L=lanes, F=fma, LANES=f"((VT_){{{each}}})"))
            out.append(_TYPES_VECTOR)
            target = "avx512f" if lanes == 8 else "avx2,fma"
            out.append(f'__attribute__((target("{target}"))) static int torque{lanes}_{isa}_{sig} {{')
            out.extend("    " + x for x in lines)
            out.append("}")
            out.append(_UNDEF + _VECTOR_UNDEF)
        out.append(
            f"static int torque8_avx2_{sig} {{\n"
            "    int a = torque4_avx2_(m < 4 ? m : 4, stride, q, qd, qdd, rigid, tau), b = 0;\n"
            "    if (a == 1) return 1;\n"
            "    if (m > 4)\n"
            "        b = torque4_avx2_(m - 4, stride, q + 4 * stride, qd + 4 * stride, qdd + 4 * stride,\n"
            "                          rigid, tau + 4 * NJ_);\n"
            "    return b == 1 ? 1 : (a | b) ? 2 : 0;\n"
            "}"
        )
        out.append("#pragma GCC pop_options")  # the loader's code and the picks: for any x86-64
        out.append(f"typedef int (*torque8_fn_){sig};")
        out.append("static torque8_fn_ torque8_best_;")
        out.append(_PICK)
        out.append("#endif")

    # ---- entry points
    entry = _ENTRY.replace("PFX", prefix).replace("WIDTH_", str(width)).replace("DIGEST_", digest)
    entry = entry.replace("PLANSHA_", plan_sha256)
    for name, row in (("VISC_", m.drives[1]), ("CPOS_", m.drives[2]), ("CNEG_", m.drives[3])):
        entry = entry.replace(name, "{" + ", ".join(_lit(x) for x in row) + "}")
    out.append(entry)
    return "\n".join(out) + "\n"


# The ISA, chosen when the library loads: the best the CPU has, or a lower one that CSM_GEN_ISA names.
_PICK = r"""/* isa_ (declared before trig1_): 2 AVX-512, 1 AVX2 and FMA, 0 scalar. A CSM_GEN_ISA that names
 * none of them gives the best, with one line on stderr (the Python client refuses it before it loads). */
__attribute__((constructor)) static void torque8_pick_(void) {
    __builtin_cpu_init();
    int best = __builtin_cpu_supports("avx512f") ? 2
               : (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")) ? 1 : 0;
    const char *want = getenv("CSM_GEN_ISA");
    if (want && *want) {
        int w = !strcmp(want, "avx512") ? 2 : !strcmp(want, "avx2") ? 1 : !strcmp(want, "scalar") ? 0 : -1;
        if (w < 0)
            fprintf(stderr, "csm: CSM_GEN_ISA=\"%.40s\" is not avx512, avx2 or scalar: the generated kernel "
                    "uses the best this CPU has\n", want);
        else if (w < best)
            best = w;
    }
    isa_ = best;
    one512_ = best == 2;
    torque8_best_ = best == 2 ? torque8_avx512f_ : best == 1 ? torque8_avx2_ : 0;
}"""

_DECL = re.compile(r"^const double ((?:[a-z]+_\d+ = [^,;]+(?:, )?)+);$")


def _used(lines: list[str]) -> list[str]:
    """The lines without the `const double x_j = ...;` declarations of names no other line reads."""
    text = "\n".join(x for x in lines if not _DECL.match(x))
    words = set(re.findall(r"[A-Za-z_][A-Za-z0-9_]*", text))
    out = []
    for x in lines:
        d = _DECL.match(x)
        if not d:
            out.append(x)
            continue
        keep = [p for p in d.group(1).split(", ") if p.split(" = ")[0] in words]
        if keep:
            out.append("const double " + ", ".join(keep) + ";")
    return out


def _is_periodic(m: _Model, k: int) -> bool:
    return any(key[0] == "P" and v[0] == k for key, v in m.trig.items())


_ENTRY = r"""
/* Check a block of states (the interpreter's order: a block's positions before any of its results). */
static int check_block_(int64_t s0, int64_t m, int64_t stride, const double *q, int64_t *bad) {
    for (int64_t r = 0; r < m; r++) {
        int rc = check_(q + (s0 + r) * stride, &bad[1]);
        if (rc) { bad[0] = s0 + r; return rc; }
    }
    return 0;
}

static int finite_(const double *x, int64_t count) {
    for (int64_t i = 0; i < count; i++) if (!isfinite(x[i])) return 0;
    return 1;
}

int PFX_torque(int64_t b, int64_t stride, const double *q, const double *qd, const double *qdd, int rigid,
               double *tau, int64_t *bad) {
    for (int64_t s0 = 0; s0 < b; s0 += 8) {
        int64_t m = b - s0 < 8 ? b - s0 : 8;
#ifdef CSM_GEN_VECTOR
        if (m > 1 && torque8_best_) { /* 1: a check fails or a sine needs libm: one state at a time */
            int v = torque8_best_(m, stride, q + s0 * stride, qd + s0 * stride, qdd + s0 * stride, rigid,
                                  tau + s0 * NJ_);
            if (v == 0) continue;
            if (v == 2) {
                for (int64_t r = 0; r < m; r++)
                    if (!finite_(tau + (s0 + r) * NJ_, NJ_)) { bad[0] = s0 + r; bad[1] = 0; return 5; }
                continue;
            }
        }
#endif
        int rc = check_block_(s0, m, stride, q, bad);
        if (rc) return rc;
        for (int64_t r = 0; r < m; r++) {
            int64_t o = (s0 + r) * stride;
            torque1_(q + o, qd + o, qdd + o, rigid, tau + (s0 + r) * NJ_);
        }
        for (int64_t r = 0; r < m; r++)
            if (!finite_(tau + (s0 + r) * NJ_, NJ_)) { bad[0] = s0 + r; bad[1] = 0; return 5; }
    }
    return 0;
}

int PFX_packed(int64_t b, const double *q, double *out, int64_t *bad) {
    for (int64_t s0 = 0; s0 < b; s0 += 8) {
        int64_t m = b - s0 < 8 ? b - s0 : 8;
        int rc = check_block_(s0, m, NJ_, q, bad);
        if (rc) return rc;
        for (int64_t r = 0; r < m; r++) packed1_(q + (s0 + r) * NJ_, out + (s0 + r) * WIDTH_);
        for (int64_t r = 0; r < m; r++)
            if (!finite_(out + (s0 + r) * WIDTH_, WIDTH_)) { bad[0] = s0 + r; bad[1] = 0; return 5; }
    }
    return 0;
}

#define ONE_TERM_(NAME, CALL, SIZE)                                                                   \
    int PFX_##NAME(int64_t b, const double *q, double *out, int64_t *bad) {                          \
        for (int64_t s0 = 0; s0 < b; s0 += 8) {                                                      \
            int64_t m = b - s0 < 8 ? b - s0 : 8;                                                     \
            int rc = check_block_(s0, m, NJ_, q, bad);                                               \
            if (rc) return rc;                                                                        \
            for (int64_t r = 0; r < m; r++) CALL(q + (s0 + r) * NJ_, out + (s0 + r) * (SIZE));       \
            for (int64_t r = 0; r < m; r++)                                                           \
                if (!finite_(out + (s0 + r) * (SIZE), SIZE)) { bad[0] = s0 + r; bad[1] = 0; return 5; } \
        }                                                                                             \
        return 0;                                                                                     \
    }
ONE_TERM_(inertia, inertia1_, NJ_ * NJ_)
ONE_TERM_(gravity, gravity1_, NJ_)

int PFX_coriolis(int64_t b, const double *q, const double *qd, double *out, int64_t *bad) {
    for (int64_t s0 = 0; s0 < b; s0 += 8) {
        int64_t m = b - s0 < 8 ? b - s0 : 8;
        int rc = check_block_(s0, m, NJ_, q, bad);
        if (rc) return rc;
        for (int64_t r = 0; r < m; r++)
            coriolis1_(q + (s0 + r) * NJ_, qd + (s0 + r) * NJ_, out + (s0 + r) * NJ_);
        for (int64_t r = 0; r < m; r++)
            if (!finite_(out + (s0 + r) * NJ_, NJ_)) { bad[0] = s0 + r; bad[1] = 0; return 5; }
    }
    return 0;
}

void PFX_friction(int64_t b, const double *qd, double *out) {
    static const double vis[NJ_] = VISC_, cp[NJ_] = CPOS_, cn[NJ_] = CNEG_;
    for (int64_t s = 0; s < b; s++)
        for (int j = 0; j < NJ_; j++) {
            double v = qd[s * NJ_ + j];
            out[s * NJ_ + j] = vis[j] * v + (v > 0 ? cp[j] : (v < 0 ? cn[j] : 0.0));
        }
}

int PFX_accel(int64_t b, const double *q, const double *qd, const double *tau, int rigid, double *qdd,
              int64_t *bad) {
    for (int64_t s0 = 0; s0 < b; s0 += 8) {
        int64_t m = b - s0 < 8 ? b - s0 : 8;
        int rc = check_block_(s0, m, NJ_, q, bad);
        if (rc) return rc;
        for (int64_t r = 0; r < m; r++) {
            int64_t o = (s0 + r) * NJ_;
            rc = accel1_(q + o, qd + o, tau + o, rigid, qdd + o);
            if (rc) {
                bad[0] = s0 + r;
                if (rc >= 50) { bad[1] = rc - 50; return 5; }
                return rc;
            }
        }
    }
    return 0;
}

const char *PFX_digest(void) { return "DIGEST_"; }

int64_t PFX_joints(void) { return NJ_; }

/* The code that serves: "avx512", "avx2" (batches of 4 states, one state's entries one at a time) or "scalar"
 * (one state at a time; always, for the portable C). */
const char *PFX_isa(void) {
#ifdef CSM_GEN_VECTOR
    return isa_ == 2 ? "avx512" : isa_ == 1 ? "avx2" : "scalar";
#else
    return "scalar";
#endif
}

const char *PFX_plan_sha256(void) { return "PLANSHA_"; }

/* Whether this CPU runs this code: the vector build takes AVX2 and FMA (1 for the portable C). */
int PFX_usable(void) {
#ifdef CSM_GEN_VECTOR
    __builtin_cpu_init();
    return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
#else
    return 1;
#endif
}
"""
