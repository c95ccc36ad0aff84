"""Zenoh queryables of one robot: `csm/<robot>/torque`, `csm/<robot>/terms` and `csm/<robot>/info`."""

from __future__ import annotations

import base64
import json
import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import zenoh
from csm.client import wire
from csm.client.discovery import ServerToken, ServerWatch, server_token
from csm.client.errors import CsmError, InputError
from csm.client.recording import RECORD_VERSION, flatten, torque_record
from csm.client.table import Table

from .recorder import EncodedRecord, Recorder

__all__ = ["QUANTITY_NAMES", "Inflight", "Limits", "RobotService", "key_prefix"]

#: The named quantities served beside torque and terms, and the name of each reply's array.
QUANTITY_NAMES = {"inertia": "J", "gravity": "G", "coriolis": "h", "friction": "friction", "accel": "qdd"}

log = logging.getLogger("csm.server")
_JSON = zenoh.Encoding.APPLICATION_JSON
_BINARY = zenoh.Encoding.ZENOH_SERIALIZED
_TEXT = zenoh.Encoding.TEXT_PLAIN
# Queries with payloads larger than this [bytes] are answered on the service's bulk thread, so that the
# Zenoh thread goes on answering the small ones meanwhile.
BULK_BYTES = 64 * 1024
# Large queries waiting for the bulk thread; past that, they are refused as busy.
BULK_QUEUE = 8
# Payload and gravity combinations whose one-state queries are answered in C. A combination is admitted on
# its second query, so that a client sending a new one every time cannot push out a controller's.
_OPTION_CACHE = 8
# Combinations seen once, remembered for that second query.
_OPTION_SEEN = 64
# Bytes a large query holds in the server per byte of its payload while it is answered: Zenoh's copy and
# the server's for binary; for JSON also the parsed numbers (tracemalloc: 3.6-3.8 times the payload in the
# server's Python for JSON torque and terms queries of 1 to 22 MB, then Zenoh's copy).
_HELD_BINARY = 2
_HELD_JSON = 5


def key_prefix(robot: str) -> str:
    """Key expression prefix of a robot's queryables."""
    return f"csm/{robot}"


@dataclass(frozen=True)
class Limits:
    """Per-query limits.

    Attributes:
        max_batch: states per query.
        max_payload: query payload size [bytes].
        max_reply: reply size [bytes]; a terms reply takes ``n + n^2 + n^3`` values per state.
        max_inflight: what the large queries in hand (waiting for the bulk thread or being answered) may hold
            together [bytes], counted as their payloads times what answering one holds per payload byte (2
            for binary, 5 for JSON); past it they are refused as busy. One query is always admitted when none
            is in hand.
    """

    max_batch: int = wire.DEFAULT_MAX_BATCH
    max_payload: int = wire.DEFAULT_MAX_PAYLOAD
    max_reply: int = wire.DEFAULT_MAX_REPLY
    max_inflight: int = 256 * 1024 * 1024


class Inflight:
    """The bytes held by the large queries in hand, against a bound; shared by a server's services.

    Attributes:
        limit: the bound [bytes].
        held: bytes held now.
        peak: the most held at once.
        refused: queries refused because they would have passed the bound.
    """

    def __init__(self, limit: int):
        self.limit = limit
        self.held = self.peak = self.refused = 0
        self._lock = threading.Lock()

    def take(self, nbytes: int) -> bool:
        """Hold ``nbytes`` if the bound allows it (or nothing is held); ``False`` if refused."""
        with self._lock:
            if self.held and self.held + nbytes > self.limit:
                self.refused += 1
                return False
            self.held += nbytes
            self.peak = max(self.peak, self.held)
            return True

    def give(self, nbytes: int) -> None:
        """Release what :meth:`take` held."""
        with self._lock:
            self.held -= nbytes


class _Served(NamedTuple):
    """What the queryables answer from: one validated table and what is precomputed for it.

    Replaced as a whole on reload, so a query that started on one table finishes on it.
    """

    table: Table
    checksum_wire: bytes
    reply_head: bytes  # a one-state torque reply is these bytes, then tau
    wire: Callable[[bytes], bytes | None] | None  # one-state binary torque, all in C
    record_prefix: bytes  # a one-state torque record is these bytes, then the value of "request" and the rest
    state_len: int  # bytes of one binary state (count and q, qd, qdd)
    # the bytes that follow one state (payload, gravity) -> the one-state evaluator of that combination
    options: dict
    seen: dict  # such bytes seen once (the keys; in order of arrival)


class RobotService:
    """Serves one table on Zenoh and records each query.

    Evaluation runs on the Zenoh callback thread; recording only queues a dict for the recorder thread.
    """

    def __init__(
        self,
        session: zenoh.Session,
        table: Table,
        recorder: Recorder | None = None,
        limits: Limits | None = None,
        extra_info=None,
        provenance: bool = False,
        inflight: Inflight | None = None,
    ):
        self.recorder = recorder
        self.limits = limits or Limits()
        #: The large queries in hand, against ``limits.max_inflight`` (shared by a server's services).
        self.inflight = inflight or Inflight(self.limits.max_inflight)
        self._options_lock = threading.Lock()
        self.prefix = key_prefix(table.robot)
        self.served = 0
        self.failed = 0
        self._extra_info = extra_info
        self._provenance = provenance
        self._state = self._prepare(table)
        self._bulk: queue.Queue = queue.Queue(BULK_QUEUE)
        self._bulk_thread = threading.Thread(
            target=self._run_bulk, name=f"csm-bulk-{table.robot}", daemon=True
        )
        self._bulk_thread.start()
        self.token: ServerToken = server_token(session, table.robot, table.dof, table.checksum)
        # The other servers of this robot, followed, to warn of any that serves another table under the same
        # name. Before any queryable: info reports them, and a client may ask it the moment it is declared.
        self._session = session
        self._warned: set[tuple[str, str]] = set()
        self._watch = ServerWatch(session, table.robot, self._others_changed, exclude=self.token.server)
        # Each query kind on the robot's key, and again on this server's own key, so that a client can send
        # each server its share of a large batch (Client.torque(..., spread=True)). Info goes last: a client
        # that sees it routed (its first query) sees every other kind routed too.
        own = f"{self.prefix}/server/{self.token.server}"
        self._queryables = [
            session.declare_queryable(
                f"{prefix}/{kind}", self._handler(kind, f"{prefix}/{kind}"), complete=True
            )
            for kind in (*wire.FIELDS, "info")
            for prefix in (self.prefix, own)
        ]
        # Discovery: a liveliness token for this table, declared last, once every queryable is: a token says
        # the server answers every kind (close undeclares it first).
        self._token = session.liveliness().declare_token(self.token.key)

    @property
    def table(self) -> Table:
        """The table being served."""
        return self._state.table

    def _prepare(self, table: Table) -> _Served:
        checksum_wire = wire.encode_string(table.checksum)
        head = checksum_wire + wire.encode_floats(np.zeros(table.dof))[: -8 * table.dof]
        one_state_fits = self.limits.max_payload >= 1 + 24 * table.dof and self.limits.max_batch >= 1
        constant = {
            "version": RECORD_VERSION,
            "batch": 1,
            "robot": table.robot,
            "kind": "torque",
            "key": f"{self.prefix}/torque",
            "checksum": table.checksum,
            "encoding": "binary",
            "error": None,
        }
        return _Served(
            table,
            checksum_wire,
            head,
            table.wire_evaluator(head) if one_state_fits else None,
            (json.dumps(constant, separators=(",", ":"))[:-1] + ',"request":').encode(),
            1 + 24 * table.dof,
            {},
            {},
        )

    @property
    def conflicts(self) -> list[ServerToken]:
        """Live servers of this robot whose table differs from the one served here."""
        return [t for t in self._watch.servers.values() if t.checksum != self.table.checksum]

    def _others_changed(self, watch: ServerWatch, everyone: bool = False) -> None:
        # Only the token that came, unless told to look at every one (after a swap): on Zenoh's thread, a
        # flood of tokens that each cost a pass over all of them kept this server from its lease (5,000
        # tokens cut it off its router)
        change = watch.last_change
        if everyone or change is None:
            tokens = list(watch.servers.values())
        else:
            tokens = [change[1]] if change[0] == zenoh.SampleKind.PUT else []
        for t in tokens:
            if t.checksum != self.table.checksum and (t.server, t.checksum) not in self._warned:
                self._warned.add((t.server, t.checksum))
                log.warning(
                    "robot %r is also served by %s (%s) with another table, %s; this server's is %s. "
                    "Clients that do not pin a checksum will refuse to query it until one of them stops",
                    self.table.robot,
                    t.server,
                    t.host,
                    t.checksum,
                    self.table.checksum,
                )

    def swap(self, table: Table) -> Table:
        """Serve ``table`` from now on, atomically; queries in flight finish on the old one.

        Args:
            table: a validated table of the same robot.

        Returns:
            The table served before.
        """
        if table.robot != self.table.robot:
            raise ValueError(f"table is for robot {table.robot!r}, this service serves {self.table.robot!r}")
        old = self._state.table
        self._state = self._prepare(table)
        if table.checksum != old.checksum:  # the token names the table: replace it
            # The old token goes first: no client may see this server serve two tables at once.
            token = server_token(self._session, table.robot, table.dof, table.checksum)
            self._token.undeclare()
            self._token, self.token = self._session.liveliness().declare_token(token.key), token
            self._warned.clear()
            self._others_changed(self._watch, everyone=True)
        return old

    def close(self, timeout: float = 60.0) -> None:
        """Undeclare the token and the queryables, then answer the large queries still waiting.

        Those get ``timeout`` [s]. The token goes first, as it came last: a client never sees it while a
        queryable is missing.
        """
        for q in (self._token, *self._queryables):
            try:
                q.undeclare()
            except zenoh.ZError:  # the session is already closed
                pass
        self._queryables = []
        self._watch.close()
        if self._bulk_thread.is_alive():
            self._bulk.put(None)
            self._bulk_thread.join(timeout)

    def _run_bulk(self) -> None:
        while True:
            item = self._bulk.get()
            if item is None:
                return
            st, kind, key, query, received, held = item
            item = record = None
            try:
                with query:
                    record = self._answer(st, kind, key, query, received)
                query = None  # Zenoh's copy of the payload goes with the last reference to the query
                if record is not None:  # from here on, the recorder's byte bound counts what it holds
                    self.recorder.submit(record)
            except Exception:  # the bulk thread must outlive any one query (_answer reports its own errors)
                log.exception("bulk thread: finalizing a %s query failed", kind)
            finally:
                # nothing of the query is held while the thread waits for the next one
                query = record = None
                self.inflight.give(held)

    def _to_bulk(self, st: _Served, kind: str, key, query: zenoh.Query, received: int) -> bool:
        """Hand a large query to the bulk thread; ``False`` if it is small, so the caller answers it.

        A large query that cannot fit the limits, or would pass the bound on what large queries in hand
        hold, is refused here, before its payload is copied.
        """
        payload = query.payload
        if payload is None or len(payload) <= BULK_BYTES:
            return False
        size = len(payload)
        binary = query.encoding is not None and str(query.encoding).startswith(wire.SERIALIZED)
        refusal = self._too_large(st, kind, size, binary)
        held = size * (_HELD_BINARY if binary else _HELD_JSON)
        if refusal is None and not self.inflight.take(held):
            refusal = (
                f"server busy: large queries in hand hold {self.inflight.held / 1e6:.0f} MB, and this one "
                f"({held / 1e6:.0f} MB) would pass the bound of {self.inflight.limit / 1e6:.0f} MB "
                "(--max-inflight-mb); retry later"
            )
        if refusal is None:
            try:
                self._bulk.put_nowait((st, kind, key, query, received, held))
                return True
            except queue.Full:
                self.inflight.give(held)
                refusal = f"server busy: {BULK_QUEUE} large queries are waiting; retry later"
        with query:
            self._fail(query, kind, refusal)
        return True

    def _too_large(self, st: _Served, kind: str, size: int, binary: bool) -> str | None:
        """Why a query of ``size`` bytes cannot be answered within the limits, told from its size alone."""
        limits = self.limits
        if size > limits.max_payload:
            return f"payload is {size} bytes, more than the limit of {limits.max_payload}"
        if binary and kind in wire.FIELDS:  # 8 bytes a value, a count of at most 10 bytes, options 106
            per_state = 8 * len(wire.FIELDS[kind]) * st.table.dof
            fit = min(
                limits.max_batch, max(1, limits.max_reply // (8 * wire.reply_values(kind, st.table.dof)))
            )
            if size > 10 + 106 + per_state * fit:
                return (
                    f"payload of {size} bytes holds more than {fit} states of {per_state} bytes, the most a "
                    f"{kind} query may have under the limits (--max-batch {limits.max_batch}, --max-reply "
                    f"{limits.max_reply}); send at most {fit} states per query"
                )
        return None

    def info(self) -> dict:
        """Metadata and health served on ``info``."""
        doc = self.table.info()
        doc["server"] = {
            "served": self.served,
            "failed": self.failed,
            "limits": {
                "max_batch": self.limits.max_batch,
                "max_payload": self.limits.max_payload,
                "max_reply": self.limits.max_reply,
                "max_inflight": self.inflight.limit,
            },
            "inflight": {
                "held": self.inflight.held,
                "peak": self.inflight.peak,
                "refused": self.inflight.refused,
            },
            "evaluator": self.table.evaluator,
            "id": self.token.server,
            "host": self.token.host,
            "others": [
                {"id": t.server, "host": t.host, "checksum": t.checksum}
                for t in sorted(self._watch.servers.values())
            ],
            "conflicts": [{"id": t.server, "host": t.host, "checksum": t.checksum} for t in self.conflicts],
        }
        doc["recorder"] = self.recorder.status if self.recorder else None
        if not self._provenance:  # the operator's command line and paths stay on the server
            doc["build"] = {k: v for k, v in doc.get("build", {}).items() if k != "command"}
            if doc["recorder"]:
                rec = doc["recorder"] = dict(doc["recorder"])
                rec["directory"] = None
                rec["file"] = rec["file"] and rec["file"].rsplit("/", 1)[-1]
        if self._extra_info:
            doc["server"].update(self._extra_info())
        return doc

    def _handler(self, kind: str, key_text: str):
        key = zenoh.KeyExpr(key_text)  # parsed once, not on every reply

        # Records are handed to the recorder after the query is finalized, so that its final message is
        # not held back by the bookkeeping.
        def handle(query: zenoh.Query) -> None:
            received = time.time_ns()
            st = self._state
            if self._to_bulk(st, kind, key, query, received):
                return
            with query:
                record = self._answer(st, kind, key, query, received)
            if record is not None:
                self.recorder.submit(record)

        if kind in QUANTITY_NAMES:
            return self._quantity_handler(kind, key, handle)
        if kind != "torque":
            return handle
        submit = self.recorder.submit if self.recorder else None
        time_ns = time.time_ns
        robot_key = key_text == f"{self.prefix}/{kind}"

        # The common case, one binary state and no parameters, in as few Python steps as possible: each step
        # before the reply costs several times its warm cost when a query wakes the interpreter, and delays
        # the reply further still. Anything else goes to the general path, which names any problem.
        def handle_torque(query: zenoh.Query) -> None:
            received = time_ns()
            st = self._state
            payload = query.payload
            if (
                payload is not None
                and len(payload) > BULK_BYTES
                and self._to_bulk(st, kind, key, query, received)
            ):
                return
            with query:
                body = None
                if (
                    st.wire is not None
                    and payload is not None
                    and query.encoding == _BINARY
                    and query.parameters.is_empty()
                ):
                    raw = payload.to_bytes()
                    body = st.wire(raw)  # None unless one finite, in-range state with a finite result
                    if body is None and len(raw) > st.state_len:  # a payload or gravity seen before
                        fn = st.options.get(raw[st.state_len :])
                        if fn is not None and (body := fn(raw[: st.state_len])) is not None:
                            query.reply(key, body, encoding=_BINARY)
                            self.served += 1
                            if submit is not None:
                                submit((self._option_record, (st, key, raw, body, received, time_ns())))
                            return
                if body is None:
                    record = self._answer(st, kind, key, query, received)
                else:
                    query.reply(key, body, encoding=_BINARY)
                    self.served += 1
                    record = None
                    if submit is not None:
                        replied = time_ns()
            if body is not None:
                if submit is not None:  # the record is built on the recorder thread
                    if robot_key:
                        submit((self._fast_record, (st, raw, body, received, replied)))
                    else:  # the fast record's prefix names the robot's key, not this server's own
                        submit((self._option_record, (st, key, raw, body, received, replied)))
            elif record is not None:
                self.recorder.submit(record)

        return handle_torque

    def _quantity_handler(self, kind: str, key, general):
        """A named quantity's handler: one binary state and no parameters straight to the table.

        Anything else, and any state the table refuses, goes to ``general``, which names the problem.
        """
        fields = wire.FIELDS[kind]
        width = len(fields)
        name = QUANTITY_NAMES[kind]
        time_ns = time.time_ns

        def handle_quantity(query: zenoh.Query) -> None:
            received = time_ns()
            st = self._state
            payload = query.payload
            count = width * st.table.dof
            if (
                payload is not None
                and count < 128  # one LEB128 byte
                and len(payload) == 1 + 8 * count
                and query.encoding == _BINARY
                and query.parameters.is_empty()
            ):
                raw = payload.to_bytes()
                if raw[0] == count:
                    states = np.frombuffer(raw, "<f8", offset=1).reshape(1, width, st.table.dof)
                    try:
                        value = _quantity(st.table, kind, [states[:, i] for i in range(width)])
                    except CsmError:
                        value = None  # the general path answers with the error that names it
                    if value is not None:
                        with query:
                            query.reply(key, st.checksum_wire + wire.encode_floats(value), encoding=_BINARY)
                        self.served += 1
                        if self.recorder is not None:
                            args = (st, kind, key, states, name, value, received, time_ns())
                            self.recorder.submit((self._quantity_record, args))
                        return
            general(query)

        return handle_quantity

    def _quantity_record(self, st, kind, key, states, name, value, received, replied) -> dict:
        request = {f: states[:, i] for i, f in enumerate(wire.FIELDS[kind])}
        if kind == "accel":
            request["rigid"] = False
        record = {"request": request, "reply": {name: value}, "error": None, "encoding": "binary"}
        return self._stamp(st, record, kind, key, received, replied)

    def _option_record(self, st: _Served, key, raw: bytes, body: bytes, received: int, replied: int) -> dict:
        # A one-state query answered in C (with a payload or gravity, or on this server's own key): recorded
        # as any other, decoded here.
        req = wire.decode_request("torque", raw, wire.SERIALIZED, st.table.dof)
        tau = np.frombuffer(body, dtype="<f8", offset=len(st.reply_head))[None, :]
        record = {"request": _request_doc(req), "reply": {"tau": tau}, "error": None, "encoding": "binary"}
        return self._stamp(st, record, "torque", key, received, replied)

    def _fast_record(
        self, st: _Served, raw: bytes, body: bytes, received: int, replied: int
    ) -> EncodedRecord:
        # The fast path exists only with the compiled extension, which formats the record's JSON (the same
        # document _stamp and the recorder make of a dict) with the GIL released.
        head, n = len(st.reply_head), st.table.dof
        data = torque_record(st.record_prefix, raw, body, head, n, received, replied)
        return EncodedRecord(st.table.robot, "torque", received, replied, data)

    @staticmethod
    def _stamp(st: _Served, record: dict, kind: str, key, received: int, replied: int) -> dict:
        """Add what every record carries: layout, robot, kind, key, table and times (ns since the Unix epoch).

        Arrays become flat, with their shapes beside them (:func:`client.recording.flatten`).
        """
        arrays = [
            v
            for part in (record["request"], record["reply"])
            if part
            for v in part.values()
            if isinstance(v, np.ndarray) and v.ndim
        ]
        batch = arrays[0].shape[0] if arrays else None
        record["request"] = flatten(record["request"], batch)
        record["reply"] = flatten(record["reply"], batch)
        record.update(
            version=RECORD_VERSION,
            batch=batch,
            robot=st.table.robot,
            kind=kind,
            key=str(key),
            checksum=st.table.checksum,
            received_ns=received,
            replied_ns=replied,
            latency_us=(replied - received) / 1e3,
        )
        return record

    def _answer(self, st: _Served, kind: str, key, query: zenoh.Query, received: int) -> dict | None:
        """Answer any query; returns the record to submit, if recording."""
        record = None
        payload = query.payload
        raw = payload.to_bytes() if payload is not None else b""
        encoding = str(query.encoding) if query.encoding is not None else ""
        req = None
        try:
            if kind == "info":
                _parameters(query, kind)
                query.reply(key, json.dumps(self.info()).encode(), encoding=_JSON)
                record = {"request": None, "reply": None, "error": None, "encoding": "json"}
            else:
                params = _parameters(query, kind)
                req = wire.decode_request(
                    kind,
                    raw,
                    encoding,
                    st.table.dof,
                    self.limits.max_batch,
                    self.limits.max_payload,
                    rigid=_flag(params, "rigid"),
                    max_reply=self.limits.max_reply,
                )
                if kind == "friction":
                    _no_options(req, raw)
                body, reply_doc = self._evaluate(st, kind, req)
                if (
                    kind == "torque"
                    and not req.json
                    and not req.rigid
                    and req.q.shape[0] == 1
                    and (req.payload is not None or req.gravity is not None)
                    and st.table.dof <= 42  # one count byte
                ):  # the next query with these bytes after its state may be answered in C
                    self._admit(st, bytes(raw[st.state_len :]), req)
                # a reply goes at its query's priority: Zenoh 1.10 ignores (and deprecates) one given here
                query.reply(key, body, encoding=_JSON if req.json else _BINARY)
                record = {
                    "request": _request_doc(req),
                    "reply": reply_doc,
                    "error": None,
                    "encoding": "json" if req.json else "binary",
                }
            self.served += 1
        except CsmError as e:
            self._fail(query, kind, str(e))
            record = self._error_record(req, raw, str(e))
        except Exception as e:
            log.exception("internal error answering %s", key)
            msg = f"internal server error: {type(e).__name__}: {e}"
            self._fail(query, kind, msg)
            record = self._error_record(req, raw, msg)
        if self.recorder is not None and record is not None:
            return self._stamp(st, record, kind, key, received, time.time_ns())
        return None

    def _admit(self, st: _Served, tail: bytes, req: wire.Request) -> None:
        """Answer one-state queries ending in ``tail`` (a payload, a gravity vector) in C from now on.

        Only once ``tail`` comes a second time: a client that sends a new gravity vector on every query then
        never fills the cache, and a controller that holds its own keeps its place in it. Past
        :data:`_OPTION_CACHE` combinations, the oldest goes.
        """
        with self._options_lock:
            if tail in st.options:
                return
            if not st.seen.pop(tail, False):
                st.seen[tail] = True
                while len(st.seen) > _OPTION_SEEN:
                    del st.seen[next(iter(st.seen))]
                return
        fn = st.table.variant(req.payload, req.gravity).wire_evaluator(st.reply_head)
        if fn is None:
            return
        with self._options_lock:
            while len(st.options) >= _OPTION_CACHE:
                st.options.pop(next(iter(st.options)), None)
            st.options[tail] = fn

    def _fail(self, query: zenoh.Query, kind: str, message: str) -> None:
        self.failed += 1
        query.reply_err(f"csm {self.table.robot}/{kind}: {message}".encode(), encoding=_TEXT)

    @staticmethod
    def _error_record(req, raw: bytes, message: str) -> dict:
        rec = {
            "request": _request_doc(req) if req is not None else None,
            "reply": None,
            "error": message,
            "encoding": "json" if req is not None and req.json else "binary",
        }
        if req is None:
            rec["request_raw"] = base64.b64encode(raw[:4096]).decode()
        return rec

    @staticmethod
    def _evaluate(st: _Served, kind: str, req: wire.Request) -> tuple[bytes, dict]:
        t = st.table.variant(req.payload, req.gravity)  # combined once per distinct payload and gravity
        if kind in QUANTITY_NAMES:
            name = QUANTITY_NAMES[kind]
            value = _quantity(t, kind, [getattr(req, f) for f in wire.FIELDS[kind]], req.rigid)
            if req.json:
                return wire.json_reply(kind, t.checksum, req.single, **{name: value}), {name: value}
            return wire.encode_torque_reply(st.checksum_wire, value), {name: value}
        if kind == "torque":
            if req.states is not None:
                tau = t.torque_rows(req.states, rigid=req.rigid)
            else:
                tau = t.torque(req.q, req.qd, req.qdd, rigid=req.rigid)
            body = (
                wire.json_reply(kind, t.checksum, req.single, tau=tau)
                if req.json
                else wire.encode_torque_reply(st.checksum_wire, tau)
            )
            return body, {"tau": tau}
        if not req.json:
            body = t.terms_wire(req.q, st.checksum_wire)  # evaluated and written in C, GIL released
            if body is not None:
                _, (g, j, c, _drives) = wire.decode_reply("terms", body)  # views of the reply, for the record
                n = t.dof
                return body, {"G": g.reshape(-1, n), "J": j.reshape(-1, n, n), "C": c.reshape(-1, n, n, n)}
        terms = t.terms(req.q)
        if req.json:
            drives = {k: v.tolist() for k, v in terms.drives._asdict().items()}
            body = wire.json_reply(
                kind, t.checksum, req.single, {"drives": drives}, G=terms.G, J=terms.J, C=terms.C
            )
        else:
            body = wire.encode_terms_reply(t.checksum, terms.G, terms.J, terms.C, np.stack(terms.drives))
        return body, {"G": terms.G, "J": terms.J, "C": terms.C}


def _quantity(table: Table, kind: str, arrays: list[np.ndarray], rigid: bool = False) -> np.ndarray:
    """A named quantity of the table: the method of that name, on the arrays of the kind's wire fields."""
    if kind == "accel":
        return table.accel(*arrays, rigid=rigid)
    return getattr(table, kind)(*arrays)


def _no_options(req: wire.Request, raw: bytes) -> None:
    """Refuse a friction query that carries a payload or a gravity vector: friction is the drives' alone."""
    given = [w for w, v in (("a payload", req.payload), ("a gravity vector", req.gravity)) if v is not None]
    if not given and not req.json:  # an all-zero payload (no payload) after qd is still something after qd
        end = wire.decode_floats(memoryview(raw))[1]
        if end != len(raw):
            given = [f"{len(raw) - end} bytes after qd"]
    if given:
        raise InputError(
            f"friction takes qd alone, got {' and '.join(given)}: friction is the drives' torque, which "
            "neither a payload nor gravity changes; expected nothing after qd"
        )


def _request_doc(req: wire.Request) -> dict:
    doc = {
        k: v for k, v in (("q", req.q), ("qd", req.qd), ("qdd", req.qdd), ("tau", req.tau)) if v is not None
    }
    if req.qdd is not None or req.tau is not None:
        doc["rigid"] = req.rigid
    if req.payload is not None:
        doc["payload"] = req.payload.to_json()
    if req.gravity is not None:
        doc["gravity"] = req.gravity.tolist()
    return doc


def _parameters(query: zenoh.Query, kind: str) -> dict[str, str]:
    """The query's selector parameters, refusing any that ``kind`` does not take."""
    params = dict(query.parameters) if query.parameters is not None else {}
    allowed = wire.PARAMETERS[kind]
    unknown = sorted(set(params) - set(allowed))
    if unknown:
        raise InputError(
            f"unknown selector parameter {unknown[0]!r} for {kind}; expected "
            + (f"one of {list(allowed)}" if allowed else "none")
        )
    return params


def _flag(params: dict[str, str], name: str) -> bool:
    value = params.get(name)
    if value is None:
        return False
    if value.lower() in ("", "1", "true", "yes"):
        return True
    if value.lower() in ("0", "false", "no"):
        return False
    raise InputError(f"selector parameter {name}={value!r}, expected true or false")
