"""Evaluating a csm table: torques, model terms, payloads and gravity vectors, in process.

The file format (layout, writing, reading, checksum, validation) is ``tablefile.py``; :func:`open_table` reads
a file with it, checks the stored plan against the samples, and gives a :class:`Table` that evaluates on the
compiled kernel (``kernel/``), the table's generated kernel, or the numpy reference.
"""

from __future__ import annotations

import copy
import math
import os
import threading
from collections import OrderedDict, defaultdict
from dataclasses import replace
from pathlib import Path
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from . import _compiled, _lagrange
from ._rigid import (
    MOTIONS,
    Stage,
    kinematic_width,
    payload_inertia,
    payload_terms,
    payload_torque,
    regressor,
)
from ._states import as_batch, as_states, stacked_states
from .drives import Drives
from .errors import (
    InputError,
    RangeError,
    ResultError,
    TableFormatError,
)
from .interpolation import _RANGE_SLACK, evaluate_group
from .payload import Payload, PayloadEstimate, as_gravity, identify, inertial_parameters
from .tablefile import (
    FORMAT,
    FORMAT_VERSION,
    KINEMATICS,
    PLAN_TENSOR,
    QUANTITIES,
    Joint,
    TermGroup,
    check_robot_name,
    packed_size,
    read_table,
    term_groups,
    write_table,
)

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "PLAN_TENSOR",
    "QUANTITIES",
    "Joint",
    "PayloadEstimate",
    "Table",
    "TermGroup",
    "Terms",
    "check_robot_name",
    "open_table",
    "packed_size",
    "write_table",
]

# Combinations of payload and gravity kept per table.
_VARIANTS = 8
_F64 = np.dtype(np.float64)
# Largest grid that groups are merged onto (3^7: the kinematic terms of a 7-joint arm on G's axes).
_UNION_POINTS = 2187


class Terms(NamedTuple):
    """The CSM coefficients at one configuration or a batch (leading axis ``B``).

    Attributes:
        G: gravity torque [N m], shape ``([B,] n)``.
        J: joint-space mass matrix, rotor inertia included [kg m^2], shape ``([B,] n, n)``.
        C: velocity-product matrices [kg m^2], shape ``([B,] n, n, n)``; the velocity torque of joint
            ``i`` is ``qd @ C[i] @ qd``. A table of the lagrangian representation forms them from J, as its
            Christoffel symbols ``C_ijk = 1/2 (d_k J_ij + d_j J_ik - d_i J_jk)``.
        drives: rotor inertia and friction parameters; friction adds ``drives.friction(qd)`` to tau.
    """

    G: np.ndarray
    J: np.ndarray
    C: np.ndarray
    drives: Drives


class Table:
    """A read-only, memory-mapped csm table. Build one with :func:`open_table`.

    Attributes:
        path: the file.
        meta: the csm metadata (robot, joints, terms, provenance, checksum).
        robot: robot name.
        joints: the model's joints, in table order.
        dof: number of joints ``n``.
        checksum: ``sha256:<hex>`` identity of the table.
        groups: the sampled term groups.
    """

    def __init__(
        self,
        path: Path,
        meta: dict,
        groups: tuple[TermGroup, ...],
        compiled: bool | None = None,
        domain_of: Table | None = None,
    ):
        self.path = path
        self.meta = meta
        self.robot: str = meta["robot"]
        self.joints = tuple(Joint(**j) for j in meta["joints"])
        self.dof = len(self.joints)
        self.checksum: str = meta["checksum"]
        #: Every group in the file, the unit terms of gravity and payload included.
        self.all_groups = groups
        #: The robot's own terms: what is evaluated without a payload or gravity vector.
        self.groups = tuple(g for g in groups if g.factor == (None, None) and g.quantity != KINEMATICS)
        #: The kinematic terms of the payload joint's frame (format version 4 with a payload link), or ``()``.
        self.kinematics = tuple(g for g in groups if g.quantity == KINEMATICS)
        #: How the table holds its velocity terms: ``"stored"`` (C_i sampled) or ``"lagrangian"`` (from J's
        #: coefficients, ``c = Jdot qd - 1/2 grad(qd^T J qd)``, C_i as J's Christoffel symbols; see
        #: ``client/_lagrange.py``).
        self.representation: str = meta.get("representation", "stored")
        self._lagrange_groups: list | None = None  # J's groups in coefficient form, for the numpy reference
        #: The gravity vector the table was built for [m/s^2], in the base frame.
        self.gravity_vector = np.array(meta.get("gravity", (0.0, 0.0, -9.81)), dtype=np.float64)
        #: Whether any gravity vector can be given (the table holds G per unit gravity vector).
        self.gravity_basis = any(g.factor[0] is None and g.factor[1] is not None for g in groups)
        #: Where a payload can be fixed, ``{"link", "joint", "joint_name", "placement"}``, or ``None``.
        self.payload_link: dict | None = meta.get("payload") or None
        self._variants: OrderedDict = OrderedDict()
        self._quantity_tables: dict[str, Table] = {}
        self._last_variant: tuple = (None, None, self)
        #: The payload and gravity this table adds to the robot's terms (:meth:`variant`), or ``None``.
        self._stage: Stage | None = None
        self._base: Table | None = None  # the table this is a variant of
        self._robot: Table | None = None  # with a payload: the table it is added to
        self._merged: dict = {}  # plans of the own and kinematic terms, made for the first payload
        self._kin_plan = None
        # G's unit terms in a form for each set of nonzero gravity components (_GravityForm), and, for a
        # gravity variant, its form and the values that vector gives it
        self._forms: dict = {}
        self._gravity: tuple | None = None
        self._cache_lock = threading.Lock()  # the caches are shared by a server's query threads
        groups = self.groups
        n = self.dof
        self.drives = Drives.from_json(meta["drives"]) if meta.get("drives") else Drives.zeros(n)
        self._names = [j.name for j in self.joints]
        self._triu = np.triu_indices(n)
        self._tri = n * (n + 1) // 2
        # Off-diagonal pairs appear twice in qd^T C_i qd.
        self._pair_weight = np.where(self._triu[0] == self._triu[1], 1.0, 2.0)
        if domain_of is not None:  # a part or variant of a table has the whole table's domain
            self.domain, self._domain_bounds = domain_of.domain, domain_of._domain_bounds
        else:
            self.domain = _domains(meta, self.joints, groups)
            lo = np.array([d[0] if d else -np.inf for d in self.domain])
            hi = np.array([d[1] if d else np.inf for d in self.domain])
            slack = _RANGE_SLACK * np.maximum(1.0, np.where(np.isfinite(hi - lo), hi - lo, 1.0))
            self._domain_bounds = np.ascontiguousarray(np.stack([lo - slack, hi + slack], axis=1))
        self._plan = None
        #: Size of the compiled plan the file stores and this table evaluates [bytes]; 0 if none.
        self.plan_nbytes = 0
        self._compiled = compiled
        #: Why the numpy reference evaluates this table, when it does.
        self.evaluator_reason = ""
        if compiled is False:
            self.evaluator_reason = "numpy requested"
        elif not _compiled.available():
            if compiled:
                raise RuntimeError("the compiled evaluator is not built (or CSM_KERNEL=numpy is set)")
            self.evaluator_reason = "compiled evaluator not built, or CSM_KERNEL=numpy"
        else:
            try:
                self._plan = _compiled.Plan(self)
                if self.kinematics:
                    self._kin_plan = _compiled.Plan(self, self.kinematics, kinematic_width(self.dof))
            except (_compiled.Unsupported, np.linalg.LinAlgError) as e:
                if compiled:
                    raise RuntimeError(f"the compiled evaluator cannot evaluate this table: {e}") from e
                self._plan = self._kin_plan = None
                self.evaluator_reason = str(e)

    @property
    def joint_names(self) -> list[str]:
        """The joints' names, in table order (as :attr:`client.Client.joint_names`)."""
        return list(self._names)

    @property
    def evaluator(self) -> str:
        """``generated`` (the table's own C), ``compiled`` (the C interpreter) or ``numpy`` (reference)."""
        return "numpy" if self._plan is None else getattr(self._plan, "kind", "compiled")

    def __repr__(self) -> str:
        return (
            f"Table({str(self.path)!r}, robot={self.robot!r}, dof={self.dof}, checksum={self.checksum[:19]}…)"
        )

    @property
    def nbytes(self) -> int:
        """Size of the sampled data [bytes], unit terms included."""
        return sum(g.values.nbytes for g in self.all_groups)

    def identify_payload(
        self,
        q: npt.ArrayLike,
        qd: npt.ArrayLike,
        qdd: npt.ArrayLike,
        tau: npt.ArrayLike,
        *,
        gravity: npt.ArrayLike | None = None,
    ) -> PayloadEstimate:
        """The payload that explains measured torques best, by least squares.

        The torques are linear in the payload's 10 inertial parameters: ``tau - tau_robot = Y pi``, where
        the columns of ``Y`` are the payload's torques per unit parameter at each state, from the table's
        kinematic terms.

        Args:
            q: joint positions [rad or m], shape ``(B, n)``.
            qd: joint velocities [rad/s or m/s], shape ``(B, n)``.
            qdd: joint accelerations [rad/s^2 or m/s^2], shape ``(B, n)``.
            tau: measured joint torques [N m or N], shape ``(B, n)``, friction included as the table has it.
            gravity: gravity vector in the base frame [m/s^2] during the measurement, or ``None`` for the
                table's.

        Returns:
            :class:`PayloadEstimate`.

        Raises:
            InputError: the table has no payload link, or the arrays are malformed.
        """
        self._check_payload_support()
        qa, qda, qdda, _ = as_batch(q, qd, qdd, self.dof, self._names)
        measured, _ = as_states("tau", tau, self.dof, self._names)
        if measured.shape != qa.shape:
            raise InputError(f"tau has shape {measured.shape}, expected {qa.shape} like q")
        g = self.gravity_vector if gravity is None else as_gravity(gravity)
        residual = measured - self.torque(qa, qda, qdda, gravity=None if gravity is None else g)
        stage = self._stage_of(np.zeros(10), g)
        y = regressor(stage, self._kin_values(qa), qa, qda, qdda)
        place = self.payload_link["placement"]
        return identify(y, residual, np.array(place["rotation"]), np.array(place["translation"]))

    def _check_payload_support(self) -> None:
        """Raise :class:`InputError` unless this table can take a payload."""
        if self.payload_link is None:
            raise InputError(
                f"table {self.checksum[:19]}… of {self.robot!r} was built without payload support; "
                "rebuild it with tablegen build --payload-link"
            )
        if not self.kinematics:
            raise InputError(
                f"table {self.checksum[:19]}… of {self.robot!r} holds payload terms of format version "
                f"{self.meta.get('version')} (one per unit inertial parameter), which this reader does not "
                f"combine; rebuild it with tablegen build --payload-link to give a payload"
            )

    def _stage_of(self, pi: np.ndarray, g: np.ndarray) -> Stage:
        link = self.payload_link
        return Stage(
            int(link["joint"]), MOTIONS.index(link["motion"]), np.array(link["axis"], dtype=np.float64), pi, g
        )

    def _kin_values(self, q: np.ndarray) -> np.ndarray:
        """The kinematic terms ``(B, 6n + 9)`` at validated positions ``(B, n)``."""
        if self._kin_plan is not None:
            return self._kin_plan.packed(q)
        self._check_domain(q)
        out = np.zeros((q.shape[0], kinematic_width(self.dof)))
        cache: dict = {}
        for g in self.kinematics:
            out[:, g.entries] = evaluate_group(g.axes, g.values, q, cache)
        _check_finite("a kinematic term", out)
        return out

    def variant(self, payload: Payload | None = None, gravity: npt.ArrayLike | None = None) -> Table:
        """This table with a payload and a gravity vector, exactly.

        G is linear in the gravity vector, so a new vector only weighs G's unit terms: their coefficients
        are summed with its three components (:class:`_GravityForm`, a few microseconds), and nothing is
        compiled, whatever the vector. A payload adds its one body's Newton-Euler torques per state, from
        the kinematic terms of the payload joint's frame. The last few combinations are kept, so a
        controller that holds one payload and gravity pays for them once.

        Args:
            payload: a rigid body fixed to the payload link (see :attr:`payload_link`), or ``None``.
            gravity: gravity vector in the base frame [m/s^2], or ``None`` for the table's own.

        Returns:
            A :class:`Table` (this one when both are ``None``).

        Raises:
            InputError: the table was built without payload support or without a gravity basis, or the
                gravity vector is not 3 finite numbers.
        """
        if payload is None and gravity is None:
            return self
        if self._base is not None:  # a variant of a variant is a variant of the table
            return self._base.variant(payload, gravity)
        # Payloads are immutable, so the same object is the same payload; a gravity vector is compared by
        # value, since a controller may update its array in place (an IMU's reading, say).
        g = None if gravity is None else as_gravity(gravity)
        g_bytes = None if g is None else g.tobytes()
        last_payload, last_gravity, last = self._last_variant
        if payload is last_payload and g_bytes == last_gravity:  # a controller's steady state
            return last
        if g is not None:
            if not self.gravity_basis:
                how = "format version 1" if self.meta.get("version") == 1 else "built without --gravity-basis"
                raise InputError(
                    f"table {self.checksum[:19]}… of {self.robot!r} has no gravity basis ({how}); rebuild it "
                    "to give a gravity vector"
                )
        pi = None
        if payload is not None:
            if not isinstance(payload, Payload):
                raise InputError(f"payload must be a client.Payload, got {type(payload).__name__}")
            self._check_payload_support()
            place = self.payload_link["placement"]
            with np.errstate(over="ignore", invalid="ignore"):
                pi = inertial_parameters(payload, np.array(place["rotation"]), np.array(place["translation"]))
            if not np.isfinite(pi).all():
                raise InputError(
                    f"payload mass {payload.mass:.6g} kg, com {payload.com.tolist()}: its inertial "
                    "parameters overflow float64; expected a payload of a physical size"
                )
        key = (None if pi is None else pi.tobytes(), g_bytes)
        with self._cache_lock:
            variant = self._variants.get(key)
            if variant is not None:
                self._variants.move_to_end(key)
        if variant is None:
            if pi is None:
                variant = self._weighed(g)
            else:
                robot = self if g is None else self.variant(None, g)
                variant = self._loaded(robot, pi, self.gravity_vector if g is None else g)
            with self._cache_lock:
                self._variants[key] = variant
                while len(self._variants) > _VARIANTS:
                    self._variants.popitem(last=False)
        self._last_variant = (payload, g_bytes, variant)
        return variant

    def _weighed(self, g: np.ndarray) -> Table:
        """This table under gravity ``g`` [m/s^2]: G from its unit terms weighed by ``g``, J and C its own.

        Compiles nothing: the plans are those of the form for ``g``'s nonzero components, with G's
        coefficients replaced (:meth:`client._compiled.Plan.with_values`).
        """
        rows = tuple(bool(x != 0.0) for x in g)
        form = self._forms.get(rows)
        if form is None:  # at most 8 per table, one per set of nonzero components
            form = _GravityForm(self, rows)
            with self._cache_lock:
                form = self._forms.setdefault(rows, form)
        weights = g[list(form.active)]
        with np.errstate(over="ignore", invalid="ignore"):
            g_groups, values = form.weighed(weights)
        if not all(np.isfinite(grp.values).all() for grp in g_groups) or not all(
            np.isfinite(v).all() for v in values
        ):
            raise InputError(
                f"gravity {g.tolist()} m/s^2: G overflows float64 with it; expected a gravity vector "
                "of a physical size"
            )
        groups = form.own + g_groups
        if form.plan is None:  # the numpy reference evaluates this table
            out = Table(self.path, self.meta, groups, False, domain_of=self)
            out.evaluator_reason = self.evaluator_reason
            out._base = self
            return out
        out = copy.copy(self)
        out._variants, out._last_variant = OrderedDict(), (None, None, out)
        # J and C alone do not depend on gravity: those of this table serve
        out._quantity_tables = {k: v for k, v in self._quantity_tables.items() if k != "G"}
        out._merged, out._forms, out._base = {}, {}, self
        out.groups, out.all_groups = groups, groups + self.kinematics
        out._gravity = (form, values)
        out._plan = form.plan.with_values(form.slots(values))
        return out

    def _loaded(self, robot: Table, pi: np.ndarray, g: np.ndarray) -> Table:
        """``robot`` (this table, or its gravity variant) with a payload of parameters ``pi`` added."""
        stage = self._stage_of(pi, g)
        out = copy.copy(robot)
        out._variants, out._last_variant = OrderedDict(), (None, None, out)
        out._stage, out._base, out._robot = stage, self, robot
        out.kinematics, out._kin_plan = self.kinematics, self._kin_plan
        merged = robot._merged_plan(self.kinematics, g) if self._kin_plan is not None else None
        out._plan = None if merged is None else merged.loaded(stage.vector())
        return out

    def _merged_plan(self, kinematics: tuple[TermGroup, ...], g: np.ndarray):
        """One plan of this table's own terms and the kinematic terms after them, or ``None``.

        Only the orientation rows that gravity ``g`` reaches are evaluated (``K_R^T g`` needs row ``i`` only
        if ``g[i] != 0``): under the usual vertical gravity, 3 of the 9. Compiled once per such set of rows.
        """
        if self._plan is None:
            return None
        rows = tuple(bool(x != 0.0) for x in g)
        merged = self._merged.get(rows)
        if merged is None:
            if self._gravity is not None:  # the form's merged plan, weighed: nothing compiled
                form, values = self._gravity
                merged = form.merged_plan(kinematics).with_values(form.slots(values))
            else:
                n, own = self.dof, self._plan.width
                merged = _compiled.Plan(
                    self,
                    self.groups + _kinematic_rows(kinematics, rows, n),
                    own + kinematic_width(n),
                    kin_offset=own,
                )
            self._merged[rows] = merged
        return merged

    def _packed(self, q: np.ndarray) -> dict[str, np.ndarray]:
        n = self.dof
        if self._plan is not None:
            flat = self._plan.packed(q)
            tri = self._tri
            return {"G": flat[:, :n], "J": flat[:, n : n + tri], "C": flat[:, n + tri :]}
        self._check_domain(q)
        out = {k: np.zeros((q.shape[0], packed_size(k, n))) for k in QUANTITIES}
        cache: dict = {}
        with np.errstate(over="ignore", invalid="ignore"):
            for g in self.groups:
                out[g.quantity][:, g.entries] = evaluate_group(g.axes, g.values, q, cache)
            if self.representation == "lagrangian":  # C_i: the Christoffel symbols of J
                _, dm = _lagrange.mass_and_derivatives(self._j_coefficients(), n, q)
                out["C"] = _lagrange.christoffel(dm, n).reshape(q.shape[0], -1)
        for k in QUANTITIES:
            _check_finite(k, out[k])
        return out

    def _j_coefficients(self) -> list:
        """J's groups as ``(entries, axes, Coefficients)``, for the lagrangian representation's C."""
        if self._lagrange_groups is None:
            self._lagrange_groups = [
                (
                    g.entries,
                    g.axes,
                    g.coefficients if g.coefficients is not None else _compiled.coefficients(g),
                )
                for g in self.groups
                if g.quantity == "J"
            ]
        return self._lagrange_groups

    def _check_domain(self, q: np.ndarray) -> None:
        bad = (q < self._domain_bounds[:, 0]) | (q > self._domain_bounds[:, 1])
        if bad.any():
            s, j = map(int, np.argwhere(bad)[0])
            lo, hi = self.domain[j]
            raise RangeError(
                f"joint {self._names[j]!r} q={q[s, j]:.6g} outside table range [{lo:.6g}, {hi:.6g}]"
                + (f" (state {s})" if q.shape[0] > 1 else "")
            )

    def _unpack_j(self, jp: np.ndarray) -> np.ndarray:
        n = self.dof
        j = np.empty((jp.shape[0], n, n))
        j[:, self._triu[0], self._triu[1]] = jp
        j[:, self._triu[1], self._triu[0]] = jp
        return j

    def terms(
        self, q: npt.ArrayLike, *, payload: Payload | None = None, gravity: npt.ArrayLike | None = None
    ) -> Terms:
        """Interpolate G, J and C.

        Args:
            q: joint positions [rad or m], shape ``(n,)`` or ``(B, n)``.
            payload: a rigid body fixed to the payload link, or ``None``.
            gravity: gravity vector in the base frame [m/s^2], or ``None`` for the table's.

        Returns:
            :class:`Terms`, with a leading batch axis when ``q`` is a batch.
        """
        if payload is not None or gravity is not None:
            return self.variant(payload, gravity).terms(q)
        qa, single = as_states("q", q, self.dof, self._names)
        n, b = self.dof, qa.shape[0]
        if self._stage is not None:
            g, j, c, _ = self._robot.terms(qa)
        elif self._plan is not None:
            g, j, c = self._plan.terms(qa)
        else:
            p = self._packed(qa)
            cp = p["C"].reshape(b, n, self._tri)
            c = np.empty((b, n, n, n))
            c[:, :, self._triu[0], self._triu[1]] = cp
            c[:, :, self._triu[1], self._triu[0]] = cp
            g, j = p["G"], self._unpack_j(p["J"])
        if self._stage is not None:
            with np.errstate(over="ignore", invalid="ignore"):
                gp, jp, cp = payload_terms(self._stage, self._kin_values(qa), qa)
                g, j, c = g + gp, j + jp, c + cp
            for name, a in (("G", g), ("J", j), ("C", c)):
                _check_finite(name, a)
        if single:
            return Terms(g[0], j[0], c[0], self.drives)
        return Terms(g, j, c, self.drives)

    def torque(
        self,
        q: npt.ArrayLike,
        qd: npt.ArrayLike,
        qdd: npt.ArrayLike,
        *,
        rigid: bool = False,
        payload: Payload | None = None,
        gravity: npt.ArrayLike | None = None,
    ) -> np.ndarray:
        """Inverse dynamics ``tau = G(q) + J(q) qdd + [qd^T C_i(q) qd]_i + friction(qd)``.

        J includes the rotor inertia (armature) of the drives.

        Args:
            q: joint positions [rad or m], shape ``(n,)`` or ``(B, n)``.
            qd: joint velocities [rad/s or m/s], same shape.
            qdd: joint accelerations [rad/s^2 or m/s^2], same shape.
            rigid: rigid-body torque only, without rotor inertia and friction.
            payload: a rigid body fixed to the payload link, or ``None``.
            gravity: gravity vector in the base frame [m/s^2], or ``None`` for the table's.

        Returns:
            tau: joint torques [N m] (forces [N] for prismatic joints), the shape of ``q``.
        """
        if payload is None and gravity is None:
            t = self
        else:  # the last payload and gravity (a controller's steady state), checked inline: no frame more
            last_payload, last_gravity, t = self._last_variant
            if payload is not last_payload or not (
                last_gravity is None
                if gravity is None
                else gravity.__class__ is np.ndarray
                and gravity.dtype is _F64
                and gravity.shape == (3,)
                and gravity.tobytes() == last_gravity
            ):
                t = self.variant(payload, gravity)
        plan = t._plan
        if plan is not None:
            tau = plan.torque_one(q, qd, qdd, rigid)  # one finite float64 state, all in C
            if tau is not None:
                return tau
            s = stacked_states(q, qd, qdd, self.dof)
            if s is not None:
                return plan.torque(s[0], s[1], s[2], rigid)
        qa, qda, qdda, single = as_batch(q, qd, qdd, self.dof, self._names)
        if plan is not None:
            tau = plan.torque(qa, qda, qdda, rigid)
            return tau[0] if single else tau
        p = t._packed(qa)
        b, n = qa.shape
        with np.errstate(over="ignore", invalid="ignore"):
            tau = p["G"] + np.einsum("bij,bj->bi", self._unpack_j(p["J"]), qdda)
            pairs = qda[:, self._triu[0]] * qda[:, self._triu[1]] * self._pair_weight
            tau += np.einsum("bip,bp->bi", p["C"].reshape(b, n, self._tri), pairs)
            if rigid:
                tau -= self.drives.armature * qdda
            else:
                tau += self.drives.friction(qda)
            if t._stage is not None:
                tau += payload_torque(t._stage, t._kin_values(qa), qa, qda, qdda)
        _check_finite("tau", tau)
        return tau[0] if single else tau

    def _only(self, quantity: str) -> Table:
        """This table with the groups of one quantity alone: evaluating it costs only what they do.

        ``"M"`` is J's groups for the mass matrix alone: of a lagrangian table, without the derivatives of J
        that its velocity terms take (``"J"``, for :meth:`coriolis`).
        """
        sub = self._quantity_tables.get(quantity)
        if sub is None:
            groups = tuple(g for g in self.groups if g.quantity == ("J" if quantity == "M" else quantity))
            if self._gravity is not None and quantity == "G":  # G's form, weighed: nothing compiled
                form, values = self._gravity
                sub = copy.copy(self)  # of the robot's terms alone: a payload's are added by the caller
                sub._quantity_tables, sub._merged, sub._gravity = {}, {}, None
                sub._stage = sub._robot = None
                sub._variants, sub._last_variant = OrderedDict(), (None, None, sub)
                sub.groups = sub.all_groups = groups
                sub._plan = form.g_plan().with_values(dict(enumerate(values)))
            elif self._gravity is not None:
                sub = self._base._only(quantity)
            else:
                meta = {**self.meta, "representation": "stored"} if quantity == "M" else self.meta
                sub = Table(self.path, meta, groups, self._compiled, domain_of=self)
            self._quantity_tables[quantity] = sub
        return sub

    def inertia(
        self, q: npt.ArrayLike, *, payload: Payload | None = None, gravity: npt.ArrayLike | None = None
    ) -> np.ndarray:
        """The joint-space mass matrix J, rotor inertia included [kg m^2], ``(n, n)`` or ``(B, n, n)``.

        Args:
            q: joint positions [rad or m], shape ``(n,)`` or ``(B, n)``.
            payload: a rigid body fixed to the payload link, or ``None``.
            gravity: accepted for symmetry with the other quantities; J does not depend on it.
        """
        qa, single = as_states("q", q, self.dof, self._names)
        t = self.variant(payload, None)
        generated = getattr(t._plan, "quantity", None)
        j = generated("inertia", qa) if generated else t._only("M")._inertia(qa)
        if t._stage is not None:
            j = j + t._payload_part("J", qa)
        return j[0] if single else j

    def _payload_part(self, quantity: str, q: np.ndarray, qd: np.ndarray | None = None) -> np.ndarray:
        """The payload's share of G ``(B, n)``, J ``(B, n, n)`` or h ``(B, n)`` (at ``qd``), finite."""
        kin, zero = self._kin_values(q), np.zeros_like(q)
        with np.errstate(over="ignore", invalid="ignore"):
            if quantity == "G":
                out = payload_torque(self._stage, kin, q, zero, zero)
            elif quantity == "h":
                out = payload_torque(self._stage, kin, q, qd, zero, gravity=False)
            else:
                out = payload_inertia(self._stage, kin, q)
        _check_finite(quantity, out)
        return out

    def _inertia(self, q: np.ndarray) -> np.ndarray:
        """J ``(B, n, n)`` at validated positions ``(B, n)``; in C only J is unpacked, not G or C's n^3."""
        if self._plan is None:
            return self.terms(q).J
        return self._unpack_j(self._plan.packed(q)[:, self.dof : self.dof + self._tri])

    def gravity(
        self, q: npt.ArrayLike, *, payload: Payload | None = None, gravity: npt.ArrayLike | None = None
    ) -> np.ndarray:
        """The gravity torque G [N m or N], ``(n,)`` or ``(B, n)``; only G's terms are evaluated.

        Args:
            q: joint positions [rad or m], shape ``(n,)`` or ``(B, n)``.
            payload: a rigid body fixed to the payload link, or ``None``.
            gravity: gravity vector in the base frame [m/s^2], or ``None`` for the table's.
        """
        t = self.variant(payload, gravity)
        generated = getattr(t._plan, "quantity", None)
        if generated is not None:
            qa, single = as_states("q", q, self.dof, self._names)
            g = generated("gravity", qa)
            return g[0] if single else g
        if t._stage is None:
            return t._only("G").terms(q).G
        qa, single = as_states("q", q, self.dof, self._names)
        g = t._only("G").terms(qa).G + t._payload_part("G", qa)
        return g[0] if single else g

    def coriolis(
        self,
        q: npt.ArrayLike,
        qd: npt.ArrayLike,
        *,
        payload: Payload | None = None,
        gravity: npt.ArrayLike | None = None,
    ) -> np.ndarray:
        """The velocity torque ``h = [qd^T C_i(q) qd]_i`` [N m or N], the shape of ``q``.

        Args:
            q: joint positions [rad or m], shape ``(n,)`` or ``(B, n)``.
            qd: joint velocities [rad/s or m/s], same shape.
            payload: a rigid body fixed to the payload link, or ``None``.
            gravity: accepted for symmetry; h does not depend on it.
        """
        qa, single = as_states("q", q, self.dof, self._names)
        qda, _ = as_states("qd", qd, self.dof, self._names)
        if qa.shape != qda.shape:
            raise InputError(f"q and qd shapes differ: {np.shape(q)}, {np.shape(qd)}")
        t = self.variant(payload, None)
        # the lagrangian representation's velocity terms come from J: its torque at qdd = 0 is h all the same
        only_c = t._only("J" if self.representation == "lagrangian" else "C")
        generated = getattr(t._plan, "quantity", None)
        if generated is not None:
            h = generated("coriolis", qa, qda)
        elif only_c._plan is not None:  # C's groups alone, in C: the rigid torque at qdd = 0 is h
            h = only_c._plan.torque(qa, qda, np.zeros_like(qa), True)
        else:
            c = only_c.terms(qa).C
            with np.errstate(over="ignore", invalid="ignore"):
                h = _velocity_torque(qda, c)
            _check_finite("h", h)
        if t._stage is not None:
            h = h + t._payload_part("h", qa, qda)
            _check_finite("h", h)
        return h[0] if single else h

    def friction(self, qd: npt.ArrayLike) -> np.ndarray:
        """The drives' friction torque at velocities ``qd`` [rad/s or m/s]: [N m or N], shaped as ``qd``."""
        qda, single = as_states("qd", qd, self.dof, self._names)
        f = self.drives.friction(qda)
        return f[0] if single else f

    def accel(
        self,
        q: npt.ArrayLike,
        qd: npt.ArrayLike,
        tau: npt.ArrayLike,
        *,
        rigid: bool = False,
        payload: Payload | None = None,
        gravity: npt.ArrayLike | None = None,
    ) -> np.ndarray:
        """Forward dynamics ``qdd = J^-1 (tau - G - h - friction)``, J factored by Cholesky.

        Args:
            q: joint positions [rad or m], shape ``(n,)`` or ``(B, n)``.
            qd: joint velocities [rad/s or m/s], same shape.
            tau: joint torques [N m or N], same shape.
            rigid: the rigid body alone: no rotor inertia in J, no friction.
            payload: a rigid body fixed to the payload link, or ``None``.
            gravity: gravity vector in the base frame [m/s^2], or ``None`` for the table's.

        Returns:
            qdd: joint accelerations [rad/s^2 or m/s^2], the shape of ``q``.

        Raises:
            InputError: a state whose mass matrix is not positive definite (no acceleration exists there),
                or a malformed state.
        """
        qa, qda, taua, single = as_batch(q, qd, tau, self.dof, self._names)
        t = self.variant(payload, gravity)
        if t._stage is not None:  # the robot's terms, and the payload's from its one body
            qdd = t._accel_payload(qa, qda, taua, rigid)
            return qdd[0] if single else qdd
        if t._plan is not None and _compiled.spd_solve is not None:
            qdd = t._accel_compiled(qa, qda, taua, rigid)
            return qdd[0] if single else qdd
        g, j, c, _ = t.terms(qa)
        with np.errstate(over="ignore", invalid="ignore"):
            rest = taua - g - _velocity_torque(qda, c)
            if rigid:
                j = j - np.diag(self.drives.armature)
            else:
                rest -= self.drives.friction(qda)
        _check_finite("tau - G - h - friction", rest)
        try:
            chol = np.linalg.cholesky(j)
        except np.linalg.LinAlgError:
            _not_positive_definite(j, None)
        y = np.linalg.solve(chol, rest[..., None])
        qdd = np.linalg.solve(np.swapaxes(chol, 1, 2), y)[..., 0]
        _check_finite("qdd", qdd)
        return qdd[0] if single else qdd

    def _accel_payload(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray, rigid: bool) -> np.ndarray:
        """:meth:`accel` of validated batches with this table's payload."""
        robot = self._robot
        zero = np.zeros_like(q)
        with np.errstate(over="ignore", invalid="ignore"):
            rest = tau - robot.torque(q, qd, zero, rigid=rigid) - self._payload_part("h", q, qd)
            rest -= self._payload_part("G", q)
        _check_finite("tau - G - h - friction", rest)
        j = robot._only("M")._inertia(q) + self._payload_part("J", q)
        if rigid:
            j = j - np.diag(self.drives.armature)
        j = np.ascontiguousarray(j)
        if _compiled.spd_solve is not None:
            bad = _compiled.spd_solve(j.copy(), rest)
            if bad is not None:
                _not_positive_definite(j[bad : bad + 1], 0, bad)
            qdd = rest
        else:
            try:
                qdd = np.linalg.solve(j, rest[..., None])[..., 0]
                np.linalg.cholesky(j)
            except np.linalg.LinAlgError:
                _not_positive_definite(j, None)
        _check_finite("qdd", qdd)
        return qdd

    def _accel_compiled(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray, rigid: bool) -> np.ndarray:
        """:meth:`accel` of validated batches, in one kernel call: every group once, then a Cholesky solve."""
        qdd, err = self._plan.accel(q, qd, tau, rigid)
        if err is None:
            return qdd
        code, state, stage = err
        if code == 6:
            j = self._only("M")._inertia(q[state : state + 1])
            if rigid:
                j = j - np.diag(self.drives.armature)
            _not_positive_definite(j, 0, state)
        what = ("G + h + friction", "tau - G - h - friction", "qdd")[stage]
        raise ResultError(
            f"state {state}: {what} is not finite (float64 overflow); its velocities or accelerations are "
            "too large for this robot"
        )

    def torque_rows(self, states: np.ndarray, *, rigid: bool = False) -> np.ndarray:
        """Inverse dynamics of states laid out as on the wire.

        Args:
            states: validated (finite) float64 array, shape ``(B, 3, n)``, rows ``[q, qd, qdd]``.
            rigid: rigid-body torque only, without rotor inertia and friction.

        Returns:
            tau: joint torques [N m or N], shape ``(B, n)``.
        """
        if self._plan is not None:
            return self._plan.torque_rows(states, rigid)
        return self.torque(states[:, 0], states[:, 1], states[:, 2], rigid=rigid)

    def torque_wire(self, payload: bytes) -> bytes | None:
        """Joint torques of a one-state binary torque query, from its payload (compiled evaluator only).

        Args:
            payload: the query as it arrives: a LEB128 count ``3 n``, then ``q, qd, qdd`` as little-endian
                float64.

        Returns:
            tau as ``n`` little-endian float64 [N m or N], or ``None`` for anything else (malformed, not
            finite, outside the table's range, or no compiled evaluator): the general path then says why.
        """
        return self._plan.torque_wire(payload) if self._plan is not None else None

    def terms_wire(self, q: np.ndarray, head: bytes) -> bytes | None:
        """A binary terms reply for validated float64 positions ``(B, n)``, written in one compiled call.

        Args:
            q: joint positions [rad or m], finite, shape ``(B, n)``.
            head: the reply's first bytes (the encoded checksum).

        Returns:
            The reply (see the wire format), or ``None`` without the compiled evaluator.

        Raises:
            RangeError: a position outside the table's domain.
            ResultError: a model term is not finite.
        """
        return self._plan.terms_reply(head, q) if self._plan is not None and self._stage is None else None

    def wire_evaluator(self, head: bytes = b""):
        """:meth:`torque_wire` as one compiled call, with no Python frame in between.

        Args:
            head: bytes the result starts with, before tau (a reply's encoded checksum and count).

        Returns:
            A callable from payload to ``head`` plus tau bytes (or ``None``, as :meth:`torque_wire`), or
            ``None`` without the compiled evaluator.
        """
        return self._plan.torque_wire_fn(head) if self._plan is not None else None

    def compiled_plan(self) -> np.ndarray | None:
        """The robot's own terms in the kernel's coefficient form, as a table file stores them.

        This is the ``plan`` tensor of format version 3 and later, laid out as ``kernel/csm_plan.h`` says:
        the robot's own terms, and, for native payloads and gravity vectors, the kinematic terms of the
        payload joint's frame and G per unit gravity vector, with the payload section.

        Returns:
            The plan's bytes (uint8), or ``None`` for a table with multilinear (grid) terms, which have no
            coefficient form.
        """
        try:
            plan = _compiled.Plan(self, self._stored_groups())
            return np.frombuffer(_compiled.encode_plan(plan, self._payload_section()), dtype=np.uint8)
        except (_compiled.Unsupported, np.linalg.LinAlgError):
            return None

    def _stored_groups(self) -> tuple[TermGroup, ...]:
        """The groups a stored plan holds: the robot's own, the kinematic terms, G per unit gravity vector."""
        unit_g = tuple(
            g
            for g in self.all_groups
            if g.quantity == "G" and g.factor[0] is None and g.factor[1] is not None
        )
        return self.groups + _one_group(list(self.kinematics)) + unit_g

    def _payload_section(self) -> np.ndarray | None:
        """A stored plan's payload section (``kernel/csm_plan.h``), or ``None`` without payload support."""
        if not self.kinematics:
            return None
        link = self.payload_link
        place = link["placement"]
        return np.array(
            [
                link["joint"],
                MOTIONS.index(link["motion"]),
                *link["axis"],
                *np.ravel(place["rotation"]),
                *place["translation"],
                *self.gravity_vector,
            ],
            dtype=np.float64,
        )

    @classmethod
    def from_arrays(cls, meta: dict, tensors: dict[str, np.ndarray], compiled: bool | None = None) -> Table:
        """An in-memory table, before it is written (used to verify a build)."""
        meta = {**meta, "checksum": meta.get("checksum", "sha256:unwritten")}
        return cls(Path("<memory>"), meta, term_groups(Path("<memory>"), meta, tensors), compiled)

    def info(self) -> dict:
        """The metadata as a JSON-ready dict, with the data size, each joint's domain and the evaluator."""
        return {
            **self.meta,
            "nbytes": self.nbytes,
            "domain": [list(d) if d else None for d in self.domain],
            "evaluator": {"kind": self.evaluator, "reason": self.evaluator_reason},
            "representation": self.representation,
        }


def open_table(
    path: str | os.PathLike,
    *,
    verify_checksum: bool = True,
    compiled: bool | None = None,
    mmap: bool = False,
) -> Table:
    """Open a table file read-only, after checking it can be trusted.

    The header is checked field by field against everything the evaluators rely on (types, ranges,
    entries, axes, shapes, offsets, drives, joints, the robot name), and every sample must be finite. With
    ``verify_checksum`` the checksum is recomputed over the whole file.

    By default the file is read once into private memory, so that the table served is exactly the one
    checked here: a file truncated or rewritten in place afterwards cannot change or crash it. With
    ``mmap`` the samples stay memory-mapped instead (shared between processes, read lazily); the file must
    then not be modified while it is open.

    Args:
        path: the table file.
        verify_checksum: recompute and compare the checksum.
        compiled: use the compiled evaluator (``None``: when it is built and the table fits it; ``False``:
            the numpy reference).
        mmap: memory-map the samples rather than reading them into private memory.

    Returns:
        The open :class:`Table`; its arrays are read-only.

    Raises:
        TableFormatError: not a csm table, or a header field is invalid or disagrees with the file; the
            message names the field.
        TableVersionError: unsupported format version.
        TableChecksumError: contents do not match the checksum.
    """
    f = read_table(path, verify_checksum=verify_checksum, mmap=mmap)
    table = Table(f.path, f.meta, f.groups, compiled)
    if f.plan is not None and table._plan is not None:
        table = _with_plan(table, f.plan, compiled)
    from ._generated import attach

    attach(table)  # the table's own straight-line C where it pays (CSM_KERNEL), else the interpreter
    return table


def _with_plan(table: Table, plan: np.ndarray, compiled: bool | None) -> Table:
    """The table evaluated from its stored plan, after checking that the plan is its samples' own.

    The plan is what native programs evaluate, so Python evaluates it too (the same bits). It is validated
    structurally in C, then compared with the plan computed from the samples here: the same groups, axes,
    domain, drives and names, and coefficients within round-off.
    """
    path = table.path
    blob = np.empty(len(plan) // 8 + 1, dtype=np.uint64).view(np.uint8)[: len(plan)]  # 8-byte aligned
    blob[:] = plan
    blob.flags.writeable = False
    try:
        stored = _compiled.decode_plan(blob)
    except ValueError as e:
        raise TableFormatError(f"{path}: {e}") from None
    # A plan with kinematic or unit gravity terms is compared with the one this reader makes of them too.
    extras = stored["payload"] is not None or any(q not in QUANTITIES for q, *_ in stored["groups"])
    try:
        own = _compiled.Plan(table, table._stored_groups()) if extras else table._plan
    except (_compiled.Unsupported, np.linalg.LinAlgError) as e:
        raise TableFormatError(f"{path}: table plan: its terms have no coefficient form ({e})") from None
    section = table._payload_section() if extras else None

    def differ(what: str, got, expected) -> TableFormatError:
        return TableFormatError(f"{path}: table plan {what} {got!r} disagrees with the samples' {expected!r}")

    if stored["robot"] != table.robot:
        raise differ("robot", stored["robot"], table.robot)
    if stored["lagrangian"] != (table.representation == "lagrangian"):
        got = "lagrangian" if stored["lagrangian"] else "stored"
        raise differ("representation", got, table.representation)
    if stored["joints"] != own.names:
        raise differ("joints", stored["joints"], own.names)
    for key, expected in (
        ("domain", own.domain),
        ("drives", own.drives),
        ("axd", own.axd),
        ("axi", own.axi),
        ("bounds", np.array([d if d else (-np.inf, np.inf) for d in own.bounds], dtype=np.float64)),
    ):
        if stored[key].shape != expected.shape or not np.array_equal(stored[key], expected):
            raise differ(key, stored[key].tolist(), np.asarray(expected).tolist())
    if (stored["payload"] is None) != (section is None) or (
        section is not None and not np.array_equal(stored["payload"], section)
    ):
        got, expected = (None if a is None else np.asarray(a).tolist() for a in (stored["payload"], section))
        raise differ("payload section", got, expected)
    if len(stored["groups"]) != len(own.records) or len(own.records) != len(own._keep):
        raise differ("group count", len(stored["groups"]), len(own.records))
    coefficients = {}
    for k, ((quantity, entries, ids, coef), (g, own_ids, _, own_coef)) in enumerate(
        zip(stored["groups"], own.records, strict=True)
    ):
        code = _compiled.QUANTITY_CODES[_compiled.quantity_code(g)]
        if quantity != code or not np.array_equal(entries, g.entries) or list(ids) != list(own_ids):
            raise differ(f"group {k}", (quantity, entries.tolist(), ids.tolist()), (code, g.entries.tolist()))
        worst = _coefficient_difference(coef, own_coef, [a.points for a in g.axes], len(g.entries))
        if worst > 1e-11:
            raise TableFormatError(
                f"{path}: table plan group {k} ({g.tensor!r}) coefficients differ from its samples' by "
                f"{worst:.3g} of the largest, expected round-off (1e-11 at most)"
            )
        coefficients[id(g)] = coef
    groups = tuple(
        replace(g, coefficients=coefficients[id(g)]) if id(g) in coefficients else g for g in table.all_groups
    )
    out = Table(path, table.meta, groups, compiled)
    out.plan_nbytes = len(plan)
    return out


def _coefficient_difference(a, b, points: list[int], e: int) -> float:
    """Largest difference between two groups' sparse coefficients, relative to the largest coefficient.

    Each (basis product, entry) is compared by the sum of its coefficients, which is what the kernel
    evaluates: a coefficient given twice counts twice, never once.
    """

    def keyed(c):
        rows = (
            np.ravel_multi_index(tuple(c.digits.T), points) if points else np.zeros(len(c.digits), np.int64)
        )
        col = np.repeat(np.arange(e), np.diff(c.colptr))
        return rows[c.rowidx].astype(np.int64) * e + col, np.asarray(c.vals)

    (ka, va), (kb, vb) = keyed(a), keyed(b)
    keys = np.union1d(ka, kb)
    da, db = np.zeros(len(keys)), np.zeros(len(keys))
    np.add.at(da, np.searchsorted(keys, ka), va)
    np.add.at(db, np.searchsorted(keys, kb), vb)
    scale = max(float(np.abs(db).max(initial=0.0)), 1e-300)
    return float(np.abs(da - db).max(initial=0.0)) / scale


def _domains(meta: dict, joints: tuple[Joint, ...], groups) -> tuple[tuple[float, float] | None, ...]:
    """Each joint's validity domain ``(lower, upper)`` [rad or m], or ``None`` where every position is valid.

    A joint on an open axis whose policy is ``error`` is valid over that axis's range. A joint that no
    term depends on, or that is on periodic axes only, is valid everywhere if it is revolute in an exact
    table (the table is periodic in it), else over its limits, the range the table was built and verified
    on, unless the table's open axes extend or clamp.
    """
    policies = {a.extrapolate for g in groups for a in g.axes if not a.periodic}
    loose = bool(policies) and "error" not in policies
    out = []
    for i, j in enumerate(joints):
        axes = [a for g in groups for a in g.axes if a.joint == i]
        strict = [a for a in axes if not a.periodic and a.extrapolate == "error"]
        if strict:
            out.append((max(a.lower for a in strict), min(a.upper for a in strict)))
        elif any(not a.periodic for a in axes) or loose or j.type == "continuous":
            out.append(None)  # extended or clamped
        elif j.type == "revolute" and (axes or meta.get("mode", "exact") == "exact"):
            out.append(None)
        else:
            out.append((j.lower, j.upper))
    return tuple(out)


def _not_positive_definite(j: np.ndarray, bad: int | None, state: int | None = None):
    """Raise the error of a state whose mass matrix has no Cholesky factor (the first such, if not given).

    ``state`` is the state's index in the caller's batch, when ``j`` holds only some of its states.
    """
    with np.errstate(invalid="ignore"):
        smallest = np.linalg.eigvalsh(j)[:, 0] if np.isfinite(j).all() else np.full(len(j), np.nan)
    if bad is None:
        bad = int(np.flatnonzero(~(smallest > 0))[0])
    where = bad if state is None else state
    raise InputError(
        f"state {where}: the mass matrix is not positive definite (smallest eigenvalue "
        f"{smallest[bad]:.3g}); no acceleration exists there (a massless link?)"
    )


def _velocity_torque(qd: np.ndarray, c: np.ndarray) -> np.ndarray:
    """``h = [qd^T C_i qd]_i`` per state: ``qd`` ``(B, n)``, ``c`` ``(B, n, n, n)``."""
    return np.einsum("bj,bijk,bk->bi", qd, c, qd)


def _check_finite(name: str, a: np.ndarray) -> None:
    """Raise :class:`ResultError` naming the first state whose result overflowed."""
    if not np.isfinite(a).all():
        s = int(np.argwhere(~np.isfinite(a.reshape(a.shape[0], -1)))[0][0])
        raise ResultError(
            f"state {s}: {name} is not finite (float64 overflow); its velocities or accelerations are "
            "too large for this robot"
        )


def _one_group(groups: list[TermGroup]) -> tuple[TermGroup, ...]:
    """Groups of one quantity as one group on the union of their axes, each constant along the axes it lacks.

    Exact (a constant's coefficients on another axis's harmonics are zero), and a kernel evaluates one
    group's basis products once where it would evaluate each group's with its own overhead.
    """
    axes = {a.joint: a for grp in groups for a in grp.axes}
    union = tuple(axes[j] for j in sorted(axes))
    joints = [a.joint for a in union]
    shape = tuple(a.points for a in union)
    if (
        len(groups) <= 1
        or any(a.rule == "linear" for a in union)  # multilinear groups pay per corner, and grids are large
        or math.prod(shape) > _UNION_POINTS
    ):
        return tuple(groups)
    columns = []
    for grp in groups:
        own = [a.joint for a in grp.axes]
        v = np.transpose(np.asarray(grp.values, dtype=np.float64), [*np.argsort(own), len(own)])
        v = v.reshape([shape[i] if j in own else 1 for i, j in enumerate(joints)] + [len(grp.entries)])
        columns.append(np.broadcast_to(v, (*shape, len(grp.entries))))
    entries = np.concatenate([grp.entries for grp in groups])
    order = np.argsort(entries, kind="stable")
    values = np.ascontiguousarray(np.concatenate(columns, axis=-1)[..., order])
    values.flags.writeable = False
    name = f"{groups[0].quantity}." + ("-".join(map(str, joints)) or "const")
    return (TermGroup(groups[0].quantity, entries[order], union, name, values),)


def _kinematic_rows(
    kinematics: tuple[TermGroup, ...], rows: tuple[bool, ...], n: int
) -> tuple[TermGroup, ...]:
    """The kinematic groups with only the orientation rows that gravity reaches, as one group if small.

    ``K_R^T g`` needs row ``i`` of ``K_R`` only if ``g[i] != 0`` (``rows[i]``): under the usual vertical
    gravity, 3 of the 9.
    """
    dropped = {6 * n + 3 * i + j for i in range(3) if not rows[i] for j in range(3)}
    kept = []
    for grp in kinematics:
        keep = np.array([int(e) not in dropped for e in grp.entries])
        if keep.all():
            kept.append(grp)
        elif keep.any():
            values = np.ascontiguousarray(grp.values[..., keep])
            kept.append(replace(grp, entries=grp.entries[keep], values=values, coefficients=None))
    return _one_group(kept)


class _GravityForm:
    """G under every gravity vector whose nonzero components are the same, compiled once.

    G is linear in the gravity vector: ``G = sum_k g_k G_k`` over the table's unit terms ``G_k``, and so are
    the samples and the coefficients of each entry, on the union of the axes of its unit terms (a term that
    does not depend on an axis is constant along it). A form holds, for each group of entries on the same
    union of axes, the samples and the coefficients of each unit term on one sparsity pattern; a vector's G
    is then their weighted sum, one matrix-vector product per group, and its plans are this form's plans
    with those coefficients in place (:meth:`client._compiled.Plan.with_values`). So a stream of new
    gravity vectors costs no compile and no more memory than the variants kept.

    Attributes:
        active: the components of the gravity vector that are nonzero, in order.
        own: the table's J and C groups, which every vector shares.
        plan: the plan of ``own`` and G's groups (their coefficients those of the first unit term), or
            ``None`` when the numpy reference evaluates the table.
    """

    def __init__(self, table: Table, rows: tuple[bool, ...]):
        self.table = table
        self.active = tuple(k for k in range(3) if rows[k])
        units = [
            grp
            for grp in table.all_groups
            if grp.quantity == "G" and grp.factor[0] is None and grp.factor[1] in self.active
        ]
        by_entry = defaultdict(list)
        for grp in units:
            for col, e in enumerate(grp.entries):
                by_entry[int(e)].append((grp, col))
        buckets = defaultdict(list)
        for e, parts in by_entry.items():
            axes = {a.joint: a for grp, _ in parts for a in grp.axes}
            buckets[tuple(axes[j] for j in sorted(axes))].append(e)
        m = len(self.active)
        self._groups: list[TermGroup] = []
        # per group: samples (*points, entries, m) per unit term; or, for a multilinear group (a grid, whose
        # unit terms can be most of a table), None, and it is summed from the unit terms for each vector
        self._samples: list[np.ndarray | None] = []
        self._recipes: list[list] = []  # per group: (entry column, component, unit term, its column, how)
        for axes, entries in sorted(buckets.items(), key=lambda kv: (len(kv[0]), min(kv[1]))):
            entries = sorted(entries)
            joints = [a.joint for a in axes]
            shape = tuple(a.points for a in axes)
            recipe = []
            for c, e in enumerate(entries):
                for grp, col in by_entry[e]:
                    own = [a.joint for a in grp.axes]
                    how = (np.argsort(own), [shape[i] if j in own else 1 for i, j in enumerate(joints)])
                    recipe.append((c, self.active.index(grp.factor[1]), grp, col, how))
            grid = any(a.rule == "linear" for a in axes)
            samples = None if grid else self._sum(recipe, (*shape, len(entries)), np.eye(m))
            name = "G." + ("-".join(map(str, joints)) or "const")
            entries = np.array(entries, dtype=np.int64)
            template = np.zeros((*shape, len(entries))) if grid else samples[..., 0]  # never evaluated
            self._groups.append(TermGroup("G", entries, axes, name, template))
            self._samples.append(samples)
            self._recipes.append(recipe)
        self.own = tuple(grp for grp in table.groups if grp.quantity != "G")
        self._coefficients: list | None = None  # per group: (structure, (nnz, m) per unit term) or None
        self.plan = None
        self._g_plan = self._merged = None
        if table._plan is None:
            return
        try:
            self._coefficients = [
                self._coefficient_form(grp, s) for grp, s in zip(self._groups, self._samples, strict=True)
            ]
            # J and C with the coefficients the table already has: nothing of theirs is inverted again
            known = {id(g): coef for g, _, _, coef in table._plan.records}
            self.own = tuple(
                replace(g, coefficients=known[id(g)]) if g.coefficients is None and id(g) in known else g
                for g in self.own
            )
            self.plan = _compiled.Plan(table, self.own + self._template())
        except (_compiled.Unsupported, np.linalg.LinAlgError):
            self._coefficients = self.plan = None

    @staticmethod
    def _sum(recipe: list, shape: tuple[int, ...], weights: np.ndarray) -> np.ndarray:
        """The unit terms of one group summed with ``weights`` ``(m,)``, or ``(m, k)`` for ``k`` sums at once.

        Returns:
            Samples of ``shape`` (then ``k`` if ``weights`` has two axes).
        """
        out = np.zeros((*shape, *weights.shape[1:]))
        for c, k, grp, col, (order, to) in recipe:
            v = np.transpose(np.asarray(grp.values[..., col], dtype=np.float64), order).reshape(to)
            if weights.ndim == 1:
                out[..., c] += weights[k] * v
            else:
                out[..., c, :] += v[..., None] * weights[k]
        return out

    @staticmethod
    def _coefficient_form(grp: TermGroup, samples: np.ndarray | None):
        """The coefficients of each unit term of a harmonic or polynomial group on one sparsity pattern."""
        if samples is None:
            return None  # multilinear: the samples are what the kernel reads
        shape, e, m = samples.shape[:-2], samples.shape[-2], samples.shape[-1]
        keyed = []
        for k in range(m):
            c = _compiled.coefficients(replace(grp, values=samples[..., k]))
            rows = (
                np.ravel_multi_index(tuple(c.digits.T), shape) if shape else np.zeros(len(c.digits), np.int64)
            )
            col = np.repeat(np.arange(e), np.diff(c.colptr))
            keyed.append((rows[c.rowidx].astype(np.int64) * e + col, c.vals))
        keys = np.unique(np.concatenate([k for k, _ in keyed] or [np.zeros(0, np.int64)]))
        row, col = keys // e, keys % e
        order = np.lexsort((row, col))  # entry by entry, rows ascending within each, as the kernel reads
        keys, row, col = keys[order], row[order], col[order]
        parts = np.zeros((len(keys), m))
        for k, (kk, vals) in enumerate(keyed):
            parts[_positions(keys, kk), k] = vals
        used = np.unique(row)
        digits = (
            np.stack(np.unravel_index(used, shape), axis=1) if shape else np.zeros((len(used), 0), np.int64)
        )
        colptr = np.zeros(e + 1, dtype=np.int32)
        colptr[1:] = np.cumsum(np.bincount(col, minlength=e))
        structure = _compiled.Coefficients(
            parts[:, 0].copy(),
            np.ascontiguousarray(digits, dtype=np.int32).reshape(len(used), len(shape)),
            colptr,
            np.ascontiguousarray(np.searchsorted(used, row), dtype=np.int32),
        )
        return structure, parts

    def _template(self) -> tuple[TermGroup, ...]:
        """G's groups with the coefficients of the first unit term, as the plans are compiled."""
        return tuple(
            grp if c is None else replace(grp, coefficients=c[0])
            for grp, c in zip(self._groups, self._coefficients or [None] * len(self._groups), strict=True)
        )

    def weighed(self, weights: np.ndarray) -> tuple[tuple[TermGroup, ...], list[np.ndarray]]:
        """G's groups under the gravity components ``weights`` (those of :attr:`active`) [m/s^2].

        Returns:
            The groups, and each one's values as its plans read them: coefficients, or multilinear samples.
        """
        groups, values = [], []
        for i, (grp, samples) in enumerate(zip(self._groups, self._samples, strict=True)):
            if samples is None:  # a grid: summed from the unit terms themselves
                s = self._sum(self._recipes[i], grp.values.shape, weights)
            else:  # as a matrix: a product over the sample axes would loop over them one by one
                s = (samples.reshape(-1, samples.shape[-1]) @ weights).reshape(samples.shape[:-1])
            s.flags.writeable = False
            c = self._coefficients[i] if self._coefficients is not None else None
            if c is None:
                groups.append(replace(grp, values=s))
                values.append(s)
            else:
                v = c[1] @ weights
                groups.append(replace(grp, values=s, coefficients=c[0]._replace(vals=v)))
                values.append(v)
        return tuple(groups), values

    def slots(self, values: list[np.ndarray]) -> dict[int, np.ndarray]:
        """``values`` keyed by their groups' places in :attr:`plan` and :meth:`merged_plan` (after J, C)."""
        return {len(self.own) + i: v for i, v in enumerate(values)}

    def g_plan(self):
        """The plan of G's groups alone (``Table.gravity``), compiled once."""
        if self._g_plan is None:
            self._g_plan = _compiled.Plan(self.table, self._template())
        return self._g_plan

    def merged_plan(self, kinematics: tuple[TermGroup, ...]):
        """The plan of J, C, G and the kinematic terms this form's gravity reaches, compiled once."""
        if self._merged is None:
            n = self.table.dof
            own = self.table._plan.width
            rows = tuple(k in self.active for k in range(3))
            self._merged = _compiled.Plan(
                self.table,
                self.own + self._template() + _kinematic_rows(kinematics, rows, n),
                own + kinematic_width(n),
                kin_offset=own,
            )
        return self._merged


def _positions(keys: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """Where each of ``wanted`` is in ``keys``, which hold each once (in any order)."""
    order = np.argsort(keys, kind="stable")
    return order[np.searchsorted(keys[order], wanted)]
