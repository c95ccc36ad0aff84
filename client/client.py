"""The Zenoh client: torques and model terms from a csm server."""

from __future__ import annotations

import functools
import json
import logging
import os
import queue
import threading
import time
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
import zenoh

from . import wire
from ._compiled import pack_state, reply_tau
from ._states import as_batch, as_states, stacked_states
from ._validate import ROBOT_NAME
from .config import zenoh_config
from .discovery import (
    LIVE_PREFIX,
    ServerToken,
    ServerWatch,
    allow_discovery_time,
    check_checksum,
    check_seconds,
    describe_tables,
    printable,
)
from .drives import Drives
from .errors import (
    AmbiguousTableError,
    ChecksumMismatchError,
    InputError,
    QueryTimeoutError,
    RemoteError,
    ServiceError,
)
from .payload import Payload, as_gravity
from .table import Table, Terms, open_table

__all__ = ["Client"]

log = logging.getLogger("csm.client")

_BINARY = zenoh.Encoding.ZENOH_SERIALIZED
_F8_FROM = functools.partial(np.frombuffer, dtype=np.dtype("<f8"))  # a writable array over a bytearray


def _from_table(body: bytes, checksum_wire: bytes, checksum: str) -> bool:
    """Whether a reply body (binary, or JSON for info) comes from the table of ``checksum``."""
    if body.startswith(checksum_wire):
        return True
    if body[:1] == b"{":
        try:
            return json.loads(body).get("checksum") == checksum
        except (ValueError, AttributeError):
            return False
    return False


def _error_text(reply) -> str:
    """An error reply's text, fit to show: any bytes, with control and formatting characters escaped."""
    return printable(reply.err.payload.to_bytes().decode("utf-8", "replace"), 4000)


def _replier(reply) -> str | None:
    try:
        rid = reply.replier_id
        return None if rid is None else str(rid.zid)
    except AttributeError:  # pragma: no cover - older zenoh
        return None


def _as_list(v: str | Sequence[str] | None) -> list[str] | None:
    return [v] if isinstance(v, str) else list(v) if v else None


class Client:
    """Queries one robot's csm server.

    Example:
        >>> with Client("puma560", connect="tcp/127.0.0.1:7447") as c:  # doctest: +SKIP
        ...     tau = c.torque(q, qd, qdd)

    Args:
        robot: robot name the server serves.
        connect: endpoint(s) to connect to, e.g. ``tcp/127.0.0.1:7447``.
        mode: Zenoh session mode, ``peer`` or ``client`` (default: the configuration file's, else ``peer``).
        config: Zenoh json5 configuration file.
        listen: endpoint(s) to listen on.
        multicast_scouting: enable or disable multicast discovery (``None``: Zenoh's default).
        timeout: per-query timeout, and how long to wait for a server at start [s]: for the routes of its
            torque and info keys (a server that has just connected declares them one at a time). A query
            that no queryable takes goes again once it has a route, within its timeout; that is no retry.
        checksum: pin the table, by its full ``sha256:<64 hex>`` (a prefix raises :class:`InputError`); a
            reply from any other table raises :class:`ChecksumMismatchError`.
        retries: how many times a query that got no reply is sent again (queries are idempotent). Before
            each retry the client waits, up to ``timeout``, for a server to be reachable again, so a
            failover behind a router costs one timeout at most. Error replies are never retried.
        session: an open Zenoh session to use instead of opening one (it is not closed by :meth:`close`).
        deadline: the longest a one-state :meth:`torque` waits for the server [s], e.g. ``0.8e-3`` for a
            1 kHz controller. A reply that is later, or missing, is answered from ``local`` in process: the
            same table, so the same bits. :attr:`stats` counts which answered, :attr:`last_answer` says it
            for the last call. Needs ``local``; at most ``timeout``.
        local: the table the deadline falls back to: a path, or an open :class:`Table`. It must be the
            server's table (the same checksum), else :class:`ChecksumMismatchError` naming both.

    Raises:
        QueryTimeoutError: no server for ``robot`` answered within ``timeout``.
        ChecksumMismatchError: the server's table is not the pinned one.
        ServiceError: the session could not be opened.
    """

    def __init__(
        self,
        robot: str,
        connect: str | Sequence[str] | None = None,
        *,
        mode: str | None = None,
        config: str | None = None,
        listen: str | Sequence[str] | None = None,
        multicast_scouting: bool | None = None,
        timeout: float = 1.0,
        checksum: str | None = None,
        retries: int = 0,
        session: zenoh.Session | None = None,
        deadline: float | None = None,
        local: str | os.PathLike | Table | None = None,
    ):
        self.timeout = check_seconds(timeout)
        self._local = self._local_table(deadline, local)
        self._deadline = None if deadline is None else float(deadline)
        if self._deadline is not None and self._deadline > self.timeout:
            raise InputError(
                f"deadline {self._deadline:g} s is longer than the timeout {self.timeout:g} s: expected at "
                "most the timeout (a deadline is the wait before the local table answers)"
            )
        #: Who answered the last one-state torque call with a deadline: ``"server"`` or ``"local"``.
        self.last_answer: str | None = None
        self._answers = {"server": 0, "local": 0, "late": 0, "missing": 0}
        if not isinstance(robot, str) or not ROBOT_NAME.fullmatch(robot):
            # a wildcard here would reach every robot's servers
            raise InputError(
                f"robot {printable(robot)!r} is not a robot name: expected 1 to 128 of A-Z a-z 0-9 _ . -, "
                "not starting with . or -"
            )
        self.robot = robot
        if isinstance(retries, bool) or not isinstance(retries, (int, np.integer)) or retries < 0:
            raise InputError(f"retries {retries!r}: expected a whole number, 0 or more")
        self.retries = int(retries)
        self.retried = 0
        self.pinned = None if checksum is None else check_checksum(checksum)
        self._own_session = session is None
        if session is None:
            conf = zenoh_config(config, mode, _as_list(listen), _as_list(connect), multicast_scouting)
            try:
                allow_discovery_time(conf, self.timeout)
                session = zenoh.open(conf)
            except zenoh.ZError as e:
                raise ServiceError(
                    f"cannot open Zenoh session ({connect or 'default endpoints'}): {e}"
                ) from e
        self.session = session
        #: Whether live servers serve this robot with more than one table (see :attr:`tables`).
        self._tables_differ = False
        self._all_queriers: dict = {}
        #: The session id of the server whose reply the general query path took last.
        self.last_server: str | None = None
        try:
            self._queriers = {
                k: session.declare_querier(f"csm/{robot}/{k}", timeout=self.timeout)
                for k in (*wire.FIELDS, "info")
            }
            self._torque_querier = self._queriers["torque"]
            self._watch = ServerWatch(session, robot, self._servers_changed)
            self._wait_for_server()
            self._seed_servers()
            self.meta = self.info()
        except BaseException:
            self.close()
            raise
        try:
            self.dof = int(self.meta["dof"])
            self.joint_names = [str(j["name"]) for j in self.meta["joints"]]
            self.checksum: str = str(self.meta["checksum"])
            if not 1 <= self.dof == len(self.joint_names):
                raise ValueError(f"dof {self.dof} but {len(self.joint_names)} joints")
        except (KeyError, TypeError, ValueError) as e:
            self.close()
            raise ServiceError(f"malformed info reply from csm/{robot}: {e!r}") from None
        try:
            self._check(self.checksum)
        except ChecksumMismatchError:
            self.close()  # a client that is refused leaves no session behind
            raise
        self._set_checksum(self.checksum)
        if self._local is not None:
            try:
                self._check_local()
            except (ChecksumMismatchError, InputError):
                self.close()
                raise
        self._one_state = wire.encode_floats(np.zeros(3 * self.dof))[: -24 * self.dof]  # the count, 3 n
        self._last_options: tuple = (None, None, b"")

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def tables(self) -> dict[str, tuple[ServerToken, ...]]:
        """The tables live servers serve for this robot: checksum -> servers, from their liveliness tokens.

        Empty for servers that declare no token. More than one entry means answers could come from either
        table: without a pinned checksum every query then raises :class:`AmbiguousTableError`; with one,
        queries go to every server and the pinned table's reply is taken.
        """
        return self._watch.tables

    def _seed_servers(self) -> None:
        # The subscriber's history arrives in its own time; one liveliness query makes the start certain.
        # Its replies go to the watch on Zenoh's Python thread for the query (see list_robots), which ends
        # with it.
        done = threading.Event()
        errors: list[str] = []

        def on_reply(reply: zenoh.Reply) -> None:
            if reply.ok is not None:
                self._watch.update(reply.ok)
            else:
                errors.append(reply.err.payload.to_bytes().decode("utf-8", "replace"))

        key = f"{LIVE_PREFIX}/{self.robot}/**"
        try:
            self.session.liveliness().get(
                key, zenoh.handlers.Callback(on_reply, done.set), timeout=self.timeout
            )
        except zenoh.ZError as e:
            errors.append(str(e))
        if not done.wait(self.timeout + 10) or errors:
            # The watch goes on following the tokens; every reply is still checked against one table.
            log.warning(
                "robot %r: the query for the servers' tokens (%s) did not complete within %g s (%s); "
                "%d server token(s) so far, the rest are taken as they arrive",
                self.robot,
                key,
                self.timeout,
                printable(errors[0]) if errors else "no answer",
                len(self._watch.servers),
            )

    def _servers_changed(self, watch: ServerWatch) -> None:
        self._tables_differ = watch.table_count > 1

    def _refuse_ambiguity(self) -> None:
        if self.pinned is not None:
            return
        tables = self._watch.tables  # not cheap with many tokens: only when the client is about to refuse
        if len(tables) > 1:
            listed = describe_tables(tables)
            raise AmbiguousTableError(
                f"robot {self.robot!r} is served with {len(tables)} tables: {listed}. Answers could come "
                "from either; pin one with checksum=... (--checksum), or stop the server of the other"
            )

    def close(self) -> None:
        """Undeclare the queriers and close the session, if this client opened it."""
        watch = getattr(self, "_watch", None)
        if watch is not None:
            watch.close()
        for q in (*getattr(self, "_queriers", {}).values(), *getattr(self, "_all_queriers", {}).values()):
            try:
                q.undeclare()
            except zenoh.ZError:
                pass
        self._queriers = {}
        self._all_queriers = {}
        session = getattr(self, "session", None)
        if self._own_session and session is not None and not session.is_closed():
            session.close()

    def _wait_for_server(self) -> None:
        # A server that connects after this client declares its queryables one at a time (info last, then its
        # token): the first query, info, waits for its own key's route too, or it would go nowhere and end at
        # once. One deadline for both.
        deadline = time.monotonic() + self.timeout
        for kind in ("torque", "info"):
            q = self._queriers[kind]
            while not q.matching_status.matching:
                if time.monotonic() > deadline:
                    if kind == "torque":
                        raise QueryTimeoutError(
                            f"no csm server for robot {self.robot!r} (key csm/{self.robot}/torque) reachable "
                            f"within {self.timeout:g} s"
                        )
                    raise QueryTimeoutError(
                        f"csm/{self.robot}/torque is served, but nothing serves csm/{self.robot}/info within "
                        f"{self.timeout:g} s: expected a csm server, which serves both"
                    )
                time.sleep(0.005)

    def _check(self, checksum: str) -> None:
        if self.pinned is not None and checksum != self.pinned:
            raise ChecksumMismatchError(
                f"reply from table {checksum} but the client pinned {self.pinned} for robot {self.robot!r}"
            )

    def _get(
        self,
        kind: str,
        payload: bytes | None,
        encoding=None,
        parameters: str | None = None,
        *,
        tried: int = 0,
        t0: float | None = None,
    ) -> bytes:
        """The reply body of a query, after ``tried`` attempts already made since ``t0`` (monotonic [s])."""
        t0 = time.monotonic() if t0 is None else t0
        querier = self._queriers[kind]
        pinned = None
        if self._tables_differ:
            self._refuse_ambiguity()
            querier, pinned = self._all_querier(kind), wire.encode_string(self.pinned)
        if self._watch.seen and not self._watch.alive:
            self._await_server(kind)
        if 0 < tried <= self.retries:
            self._await_route(querier)
        attempt, sent, taken, resent = tried, time.monotonic(), True, 0
        while attempt <= self.retries:
            # A retry asks every server and takes the first answer: the one that did not answer may be cut
            # off, and the router keeps routing to it until its session's lease runs out.
            ask = querier if attempt == 0 else self._all_querier(kind)
            taken = False
            try:
                other = None
                for reply in ask.get(payload=payload, encoding=encoding, parameters=parameters):
                    taken = True
                    ok = reply.ok
                    if ok is not None:
                        body = ok.payload.to_bytes()
                        if pinned is not None and not _from_table(body, pinned, self.pinned):
                            other = body  # another table's answer: the pinned one's may follow
                            continue
                        self.last_server = _replier(reply)
                        return body
                    message = _error_text(reply)
                    if message.startswith("csm "):  # the server's answer: never retried
                        raise RemoteError(message)
                    break  # Zenoh's own error (a router whose route timed out): as no reply, retried
                if other is not None:
                    return other  # no server of the pinned table answered: the caller names the mismatch
            except zenoh.ZError as e:
                raise ServiceError(f"query csm/{self.robot}/{kind} failed: {e}") from e
            # Not even Zenoh's timeout: no queryable took the query, which ended at once. A server that has
            # just connected declares its queryables one at a time, so the route may be a moment away: the
            # same attempt goes again once there is one, within its timeout.
            if not taken and self._route_back(ask, sent + self.timeout, resent):
                resent += 1
                continue
            if attempt < self.retries:
                if taken:
                    self._await_route(querier)
                else:  # the route was waited for just now, a whole timeout: the retry goes at once
                    self.retried += 1
            attempt, sent = attempt + 1, time.monotonic()
        waited = time.monotonic() - t0
        why = ""
        if not taken:
            why = (
                "; every query ended without a reply"
                if querier.matching_status.matching
                else f"; nothing serves csm/{self.robot}/{kind}"
            )
        raise QueryTimeoutError(
            f"no reply from csm/{self.robot}/{kind} after {waited:.3f} s "
            f"({self.retries + 1} attempt(s), timeout {self.timeout:g} s each){why}"
        )

    @staticmethod
    def _route_back(querier, until: float, resent: int) -> bool:
        """After a query that no queryable took: whether ``querier`` has a route before ``until``.

        ``until`` is monotonic [s]; the query has gone again ``resent`` times already.

        It pauses first, longer each time (1 ms, doubling up to 50 ms): a queryable that ends queries
        without replying (they end at once too) is then asked some twenty times a second, not in a spin.
        """
        time.sleep(max(0.0, min(0.001 * 2 ** min(resent, 6), 0.05, until - time.monotonic())))
        while time.monotonic() < until:
            if querier.matching_status.matching:
                return True
            time.sleep(0.001)
        return False

    def _all_querier(self, kind: str):
        """A querier that asks every server, for when servers of this robot serve different tables."""
        q = self._all_queriers.get(kind)
        if q is None:
            q = self._all_queriers[kind] = self.session.declare_querier(
                f"csm/{self.robot}/{kind}",
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,  # every server's reply, not the latest one
                timeout=self.timeout,
            )
        return q

    def _await_server(self, kind: str) -> None:
        """Every server that declared a token went away: wait up to the timeout for one, or say which left."""
        if self._watch.wait_for_server(self.timeout):
            return
        when, last = self._watch.lost or (time.monotonic(), None)
        who = (
            f"; the last, {last.server[:8]} on {last.host}, went away {time.monotonic() - when:.2f} s ago"
            if last
            else ""
        )
        raise QueryTimeoutError(f"no csm server for csm/{self.robot}/{kind} within {self.timeout:g} s{who}")

    def _await_route(self, querier) -> None:
        """Before a retry: the server went away, or its route is being replaced. Wait for a route."""
        self.retried += 1
        deadline = time.monotonic() + self.timeout
        while not querier.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.001)

    def info(self) -> dict:
        """The server's metadata for this robot: table header, checksum, server and recorder health."""
        try:
            doc = json.loads(self._get("info", None))
        except ValueError as e:
            raise ServiceError(f"malformed info reply from csm/{self.robot}: {e}") from None
        if not isinstance(doc, dict):
            raise ServiceError(f"malformed info reply from csm/{self.robot}: a JSON {type(doc).__name__}")
        return doc

    def torque(
        self,
        q: npt.ArrayLike,
        qd: npt.ArrayLike,
        qdd: npt.ArrayLike,
        *,
        rigid: bool = False,
        payload: Payload | None = None,
        gravity: npt.ArrayLike | None = None,
        spread: bool = False,
    ) -> np.ndarray:
        """Inverse dynamics from the server, rotor inertia and friction included.

        Args:
            q: joint positions [rad or m], shape ``(n,)`` or ``(B, n)``.
            qd: joint velocities [rad/s or m/s], same shape.
            qdd: joint accelerations [rad/s^2 or m/s^2], same shape.
            rigid: rigid-body torque only, without rotor inertia and friction.
            payload: a rigid body fixed to the table's payload link, for every state; ``None`` for none.
            gravity: gravity vector in the base frame [m/s^2], for every state; ``None`` for the table's.
            spread: send a batch in one share per live server of this table (their liveliness tokens), all
                at once, and merge the replies in order; it pays off from about 10,000 states. A share
                whose server does not answer is sent again the usual way.

        Returns:
            tau: joint torques [N m] (forces [N] for prismatic joints), the shape of ``q``.

        Raises:
            InputError: malformed state (checked before sending).
            RemoteError: the server refused the query.
            QueryTimeoutError: no reply in time.
            ChecksumMismatchError: the reply came from another table than the pinned one.
        """
        # no call on the controller's common path, which has neither
        options = b"" if payload is None and gravity is None else self._options(payload, gravity)
        if spread:
            tau = self._spread_torque(q, qd, qdd, rigid, options)
            if tau is not None:
                return tau
        message = pack_state(self.dof, q, qd, qdd)  # one finite state, packed in C
        if message is not None and self._local is not None and not self._tables_differ:
            return self._torque_in_time(message, options, rigid, payload, gravity)
        if message is not None and options:  # a payload or gravity vector, for the server's cached C path
            message += options
        if message is not None and not self._tables_differ:
            if rigid:
                return self._torque_reply(self._get("torque", message, _BINARY, "rigid=true"), 1)
            # The control-loop case, in as few Python steps as possible: one query, and the reply's tau
            # taken in C when it comes from the known table. Anything else goes the general way.
            t0 = time.monotonic()
            try:
                for reply in self._torque_querier.get(payload=message, encoding=_BINARY):
                    ok = reply.ok
                    if ok is None:
                        text = _error_text(reply)
                        if text.startswith("csm "):
                            raise RemoteError(text)
                        break  # Zenoh's own error, as no reply: the general path retries
                    body = ok.payload.to_bytes()
                    tau = reply_tau(body, self._reply_head, self.dof)
                    return _F8_FROM(tau) if tau is not None else self._torque_reply(body, 1)
            except zenoh.ZError as e:
                raise ServiceError(f"query csm/{self.robot}/torque failed: {e}") from e
            return self._torque_reply(self._get("torque", message, _BINARY, tried=1, t0=t0), 1)
        s = stacked_states(q, qd, qdd, self.dof)
        if s is not None:
            single = s.ndim == 2
            states = 1 if single else s.shape[1]
            # On the wire each state is [q, qd, qdd]: (3, n) is that already; (3, B, n) becomes (B, 3, n).
            message = self._one_state + s.tobytes() if single else wire.encode_floats(s.transpose(1, 0, 2))
        else:
            qa, qda, qdda, single = as_batch(q, qd, qdd, self.dof, self.joint_names)
            message = wire.encode_torque_request(qa, qda, qdda)
            states = qa.shape[0]
        body = self._get("torque", message + options, _BINARY, "rigid=true" if rigid else None)
        tau = self._torque_reply(body, states)
        return tau if single else tau.reshape(-1, self.dof)

    @staticmethod
    def _local_table(deadline, local) -> Table | None:
        """The table ``deadline`` falls back to, opened (checksum verified) from a path; ``None`` if none."""
        if deadline is None and local is None:
            return None
        if deadline is None or local is None:
            given, missing = ("deadline", "local") if local is None else ("local", "deadline")
            raise InputError(
                f"{given} given without {missing}: a deadline falls back to a local copy of the server's "
                "table, so the two go together (deadline=0.8e-3, local=TABLE_PATH)"
            )
        check_seconds(deadline, "deadline")
        if isinstance(local, Table):
            return local
        if isinstance(local, (str, os.PathLike)):
            return open_table(local)
        raise InputError(f"local must be a table path or a Table, got {type(local).__name__}")

    def _check_local(self) -> None:
        """Refuse a local table that is not the server's: its answers would not be the server's."""
        t = self._local
        if t.checksum != self.checksum:
            raise ChecksumMismatchError(
                f"local table {t.path} is {t.checksum}, but the server of {self.robot!r} serves "
                f"{self.checksum}: a deadline answers from the same table as the server, or not at all"
            )
        self._local_fns: dict[bytes, tuple] = {}

    @property
    def stats(self) -> dict[str, int]:
        """Which answered the one-state torque calls of a client with a deadline: ``server``, ``local``.

        ``late`` and ``missing`` split the local answers: no reply within the deadline, or the query ended
        (or could not be sent) without one before it.
        """
        return dict(self._answers)

    def _local_for(self, options: bytes, payload, gravity) -> tuple:
        """The local table's evaluator for queries that end in ``options``: ``(table, wire function)``."""
        got = self._local_fns.get(options)
        if got is None:
            t = self._local.variant(payload, gravity) if options else self._local
            got = (t, t.wire_evaluator(b""))
            if len(self._local_fns) >= 64:  # a controller holds one payload and gravity at a time
                self._local_fns.pop(next(iter(self._local_fns)))
            self._local_fns[options] = got
        return got

    def _answer_locally(self, state: bytes, options: bytes, rigid: bool, payload, gravity) -> np.ndarray:
        """The torque of one packed state from the local table, as the server computes it (the same calls)."""
        t, fn = self._local_for(options, payload, gravity)
        if not rigid and fn is not None:
            tau = fn(state)  # the server's one-state path, in C
            if tau is not None:
                return _F8_FROM(bytearray(tau))
        states, _ = wire.decode_floats(memoryview(state))
        return t.torque_rows(states.reshape(1, 3, self.dof), rigid=rigid)[0]  # or says why it cannot

    def _torque_in_time(self, state: bytes, options: bytes, rigid: bool, payload, gravity) -> np.ndarray:
        """One state's torque from the server if it answers within the deadline, else from the local table."""
        if self.checksum != self._local.checksum:  # the server's table changed: local answers would differ
            self.last_answer = "server"
            self._answers["server"] += 1
            message = state + options
            return self._torque_reply(
                self._get("torque", message, _BINARY, "rigid=true" if rigid else None), 1
            )
        t0 = time.perf_counter()
        box: queue.SimpleQueue = queue.SimpleQueue()
        why = "missing"
        try:
            # Replies come on Zenoh's thread: a reply after the deadline goes to a queue no one reads.
            self._torque_querier.get(
                zenoh.handlers.Callback(box.put, functools.partial(box.put, None), indirect=False),
                payload=state + options,
                encoding=_BINARY,
                parameters="rigid=true" if rigid else None,
            )
            reply = box.get(timeout=max(0.0, t0 + self._deadline - time.perf_counter()))
        except queue.Empty:
            why, reply = "late", None
        except zenoh.ZError:
            reply = None
        if reply is not None:
            ok = reply.ok
            if ok is not None:
                body = ok.payload.to_bytes()
                tau = reply_tau(body, self._reply_head, self.dof)
                tau = _F8_FROM(tau) if tau is not None else self._torque_reply(body, 1)
                self.last_answer = "server"
                self._answers["server"] += 1
                if options not in self._local_fns:  # a new payload or gravity: ready before a fault needs it
                    self._local_for(options, payload, gravity)
                return tau
            text = _error_text(reply)
            if text.startswith("csm "):  # the server's refusal: the local table would refuse it too
                raise RemoteError(text)
        tau = self._answer_locally(state, options, rigid, payload, gravity)
        self.last_answer = "local"
        self._answers["local"] += 1
        self._answers[why] += 1
        return tau

    def _spread_torque(self, q, qd, qdd, rigid: bool, options: bytes) -> np.ndarray | None:
        """A batch in one share per live server of the known table, sent at once; ``None`` if it cannot be."""
        qa, qda, qdda, single = as_batch(q, qd, qdd, self.dof, self.joint_names)
        self._refuse_ambiguity()
        table = self.pinned or self.checksum
        servers = sorted(t.server for t in self._watch.servers.values() if t.checksum == table)
        if single or len(servers) < 2 or qa.shape[0] < 2:
            return None
        shares = np.array_split(np.arange(qa.shape[0]), min(len(servers), qa.shape[0]))
        params = "?rigid=true" if rigid else ""
        sent = []
        for server, idx in zip(servers, shares, strict=False):
            message = wire.encode_torque_request(qa[idx], qda[idx], qdda[idx]) + options
            try:
                replies = self.session.get(
                    f"csm/{self.robot}/server/{server}/torque{params}",
                    payload=message,
                    encoding=_BINARY,
                    timeout=self.timeout,
                )
            except zenoh.ZError as e:
                raise ServiceError(f"query csm/{self.robot}/server/{server}/torque failed: {e}") from e
            sent.append((idx, message, replies))
        parts = []
        for idx, message, replies in sent:  # every share is on its way: collect them in order
            body = None
            for reply in replies:
                if reply.ok is not None:
                    body = reply.ok.payload.to_bytes()
                else:
                    text = _error_text(reply)
                    if text.startswith("csm "):
                        raise RemoteError(text)
                break
            if body is None:  # that server did not answer in time: its share goes the usual way
                body = self._get("torque", message, _BINARY, "rigid=true" if rigid else None)
            parts.append(self._torque_reply(body, len(idx)).reshape(len(idx), self.dof))
        return np.concatenate(parts)

    def _torque_reply(self, body: bytes, states: int) -> np.ndarray:
        """The torques of a reply for ``states`` states, after checking its size and values."""
        # The checksum rarely changes: compare its bytes before decoding anything.
        head = self._reply_head
        tau = None
        if len(body) == len(head) + 8 * self.dof and body.startswith(head):  # one state, the known table
            tau = np.frombuffer(body, dtype="<f8", offset=len(head)).copy()
        else:
            size = body[0] if body else 0
            if size < 0x80 and body[1 : 1 + size] == self._checksum_bytes and len(body) > 2 + size:
                pos = 1 + size
                count, pos = wire.read_length(body, pos)
                if len(body) == pos + 8 * count:
                    tau = np.frombuffer(body, dtype="<f8", count=count, offset=pos).copy()
        if tau is None:
            checksum, (tau,) = self._decode("torque", body)
            self._check(checksum)
            self._set_checksum(checksum)
            tau = tau.copy()
        self._check_values("torque", tau, states * self.dof)
        return tau

    def _decode(self, kind: str, body: bytes):
        try:
            return wire.decode_reply(kind, body)
        except InputError as e:
            raise ServiceError(f"malformed {kind} reply from csm/{self.robot}: {e}") from None

    def _check_values(self, kind: str, values: np.ndarray, expected: int, what: str = "values") -> None:
        """A reply is never used unless it has the values asked for, all finite."""
        if values.size != expected:
            raise ServiceError(
                f"malformed {kind} reply from csm/{self.robot}: {values.size} {what}, expected {expected}"
            )
        if not np.isfinite(values).all():
            raise ServiceError(f"{kind} reply from csm/{self.robot} has non-finite {what}")

    def _set_checksum(self, checksum: str) -> None:
        if checksum == getattr(self, "checksum", None) and hasattr(self, "_reply_head"):
            return
        self.checksum = checksum
        self._checksum_bytes = checksum.encode()
        self._checksum_wire = wire.encode_string(checksum)
        # A one-state reply from this table starts with exactly these bytes.
        self._reply_head = self._checksum_wire + wire.encode_floats(np.zeros(self.dof))[: -8 * self.dof]
        self._quantity_heads: dict[int, bytes] = {}  # the same for each reply size of the named quantities

    def _options(self, payload: Payload | None, gravity) -> bytes:
        """The bytes that follow the states in a query: payload and gravity, encoded once per value."""
        if payload is None and gravity is None:
            return b""
        last = self._last_options
        if (
            last[0] is payload
            and gravity.__class__ is np.ndarray
            and gravity.dtype == np.float64
            and gravity.shape == (3,)
            and gravity.tobytes() == last[1]
        ):  # a controller's steady state, checked without a copy; by value: arrays may change in place
            return last[2]
        g = None if gravity is None else as_gravity(gravity)
        g_bytes = None if g is None else g.tobytes()
        if last[0] is payload and last[1] == g_bytes:
            return last[2]
        if payload is not None and not isinstance(payload, Payload):
            raise InputError(f"payload must be a client.Payload, got {type(payload).__name__}")
        out = wire.encode_options(payload, g)
        self._last_options = (payload, g_bytes, out)
        return out

    def _quantity(
        self, kind: str, names: dict, shape: tuple, options: bytes, rigid: bool = False
    ) -> np.ndarray:
        """One named quantity from the server: the states of ``names`` in wire order, then ``options``."""
        if not options and not rigid:
            message = pack_state(self.dof, *names.values())  # one finite state, packed in C
            if message is not None:
                size = int(np.prod(shape))
                body = self._get(kind, message, _BINARY)
                head = self._quantity_heads.get(size)
                if head is None:  # the known table's checksum, then the count
                    head = self._checksum_wire + wire.encode_floats(np.zeros(size))[: -8 * size]
                    self._quantity_heads[size] = head
                values = reply_tau(body, head, size)  # taken in C when it comes from the known table
                if values is not None:
                    return _F8_FROM(values).reshape(shape)
                return self._quantity_reply(kind, body, 1, shape)[0]
        checked = {name: as_states(name, value, self.dof, self.joint_names) for name, value in names.items()}
        single = next(iter(checked.values()))[1]
        states = {name: a for name, (a, _) in checked.items()}
        shapes = {a.shape for a in states.values()}
        if len(shapes) > 1:
            raise InputError(f"{', '.join(names)} shapes differ: {[np.shape(v) for v in names.values()]}")
        stacked = np.stack(list(states.values()), axis=1)  # (B, fields, n)
        body = self._get(
            kind, wire.encode_floats(stacked) + options, _BINARY, "rigid=true" if rigid else None
        )
        out = self._quantity_reply(kind, body, stacked.shape[0], shape)
        return out[0] if single else out

    def _quantity_reply(self, kind: str, body: bytes, b: int, shape: tuple) -> np.ndarray:
        """A named quantity's reply for ``b`` states, checked, shape ``(b, *shape)``."""
        checksum, (values,) = self._decode("torque", body)  # the same layout: checksum, then the values
        self._check(checksum)
        self._set_checksum(checksum)
        self._check_values(kind, values, b * int(np.prod(shape)))
        return values.reshape(b, *shape).copy()

    def inertia(self, q: npt.ArrayLike, *, payload: Payload | None = None) -> np.ndarray:
        """The joint-space mass matrix J [kg m^2], rotor inertia included: ``(n, n)`` or ``(B, n, n)``."""
        return self._quantity("inertia", {"q": q}, (self.dof, self.dof), self._options(payload, None))

    def gravity(
        self, q: npt.ArrayLike, *, payload: Payload | None = None, gravity: npt.ArrayLike | None = None
    ) -> np.ndarray:
        """The gravity torque G [N m or N], shaped as ``q``; the server evaluates only G's terms."""
        return self._quantity("gravity", {"q": q}, (self.dof,), self._options(payload, gravity))

    def coriolis(self, q: npt.ArrayLike, qd: npt.ArrayLike, *, payload: Payload | None = None) -> np.ndarray:
        """The velocity torque ``h = [qd^T C_i(q) qd]_i`` [N m or N], shaped as ``q``."""
        return self._quantity("coriolis", {"q": q, "qd": qd}, (self.dof,), self._options(payload, None))

    def friction(self, qd: npt.ArrayLike) -> np.ndarray:
        """The drives' friction torque at ``qd`` [rad/s or m/s]: [N m or N], shaped as ``qd``."""
        return self._quantity("friction", {"qd": qd}, (self.dof,), b"")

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
        """Forward dynamics ``qdd = J^-1 (tau - G - h - friction)`` [rad/s^2 or m/s^2], shaped as ``q``.

        Raises:
            RemoteError: a state whose mass matrix is not positive definite (the server names it).
        """
        options = self._options(payload, gravity)
        return self._quantity("accel", {"q": q, "qd": qd, "tau": tau}, (self.dof,), options, rigid)

    def terms(
        self, q: npt.ArrayLike, *, payload: Payload | None = None, gravity: npt.ArrayLike | None = None
    ) -> Terms:
        """G, J and C from the server.

        Args:
            q: joint positions [rad or m], shape ``(n,)`` or ``(B, n)``.
            payload: a rigid body fixed to the table's payload link; ``None`` for none.
            gravity: gravity vector in the base frame [m/s^2]; ``None`` for the table's.

        Returns:
            :class:`Terms` (G [N m], J and C [kg m^2], drives), with a leading batch axis when ``q`` is
            a batch.
        """
        qa, single = as_states("q", q, self.dof, self.joint_names)
        body = self._get("terms", wire.encode_terms_request(qa) + self._options(payload, gravity), _BINARY)
        checksum, (g, j, c, d) = self._decode("terms", body)
        self._check(checksum)
        self._set_checksum(checksum)
        b, n = qa.shape
        for name, a, size in (("G", g, b * n), ("J", j, b * n * n), ("C", c, b * n**3), ("drives", d, 4 * n)):
            self._check_values("terms", a, size, name)
        drives = Drives(*d.reshape(4, n))
        if single:
            return Terms(g.reshape(n), j.reshape(n, n), c.reshape(n, n, n), drives)
        return Terms(g.reshape(b, n), j.reshape(b, n, n), c.reshape(b, n, n, n), drives)
