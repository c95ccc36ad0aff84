"""Discovery: which robots are served on the network, with which tables, by which servers.

Each server declares one Zenoh liveliness token per robot it serves, under the key

    csm/live/<robot>/<dof>/<checksum hex>/<server zid>/<host>-<pid>

A token lives as long as the server's session does: Zenoh undeclares it when the server stops, is killed,
or its link is lost (after the session's lease). Anyone can list the tokens (:func:`list_robots`), or
follow them as they come and go (:class:`ServerWatch`), without querying a server.

Anyone allowed to declare a token can declare any key, so every field is checked (:meth:`ServerToken.parse`)
and a token that is not what a server writes is ignored and counted; what reaches a message is
:func:`printable`.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import socket
import threading
import time
from collections.abc import Callable, Sequence
from typing import NamedTuple

import zenoh

from ._validate import MAX_JOINTS, ROBOT_NAME
from .config import zenoh_config
from .errors import InputError, ServiceError

__all__ = [
    "LIVE_PREFIX",
    "MAX_TOKENS",
    "RobotListing",
    "RobotListings",
    "ServerToken",
    "ServerWatch",
    "allow_discovery_time",
    "check_checksum",
    "describe_tables",
    "list_robots",
    "printable",
    "server_token",
]

log = logging.getLogger("csm.discovery")

#: Key prefix of the servers' liveliness tokens.
LIVE_PREFIX = "csm/live"
#: Tokens a :class:`ServerWatch` follows, at most: past them, a flood of rogue tokens is counted, not stored.
#: The native client (libcsm) follows the same number.
MAX_TOKENS = 10_000

# What servers write (server_token), and nothing else: the native client parses tokens by the same rules.
_DIGEST = re.compile(r"[0-9a-f]{64}")
_DOF = re.compile(r"[0-9]{1,4}")  # ASCII digits only: str.isdigit() also takes "²" and other scripts' digits
_ZID = re.compile(r"[0-9a-fA-F]{1,32}")
_HOST = re.compile(r"[A-Za-z0-9_.-]{1,255}")
_UNSAFE = re.compile(r"[^A-Za-z0-9_.-]")


def printable(text: object, limit: int = 160) -> str:
    r"""``text`` fit to show in a message, a log or a listing: one line, nothing that can move the cursor.

    Backslashes, control characters, bidirectional and other formatting characters (such as U+202E, which
    reverses the text after it), line separators and unassigned code points are escaped as ``\xNN``,
    ``\uNNNN`` or ``\UNNNNNNNN``; past ``limit`` characters the rest is cut and its length said.
    """
    s = str(text)
    cut = len(s) - limit if len(s) > limit else 0
    out = []
    for c in s[:limit] if cut else s:
        if c == "\\":
            out.append("\\\\")
        elif c.isprintable():
            out.append(c)
        else:
            o = ord(c)
            out.append(f"\\x{o:02x}" if o < 0x100 else f"\\u{o:04x}" if o < 0x10000 else f"\\U{o:08x}")
    return "".join(out) + (f"... ({cut} more characters)" if cut else "")


class ServerToken(NamedTuple):
    """One server serving one robot, as its liveliness token says.

    Attributes:
        robot: robot name.
        dof: number of joints.
        checksum: ``sha256:<hex>`` of the table served.
        server: the server's Zenoh session id (hex).
        host: the server's host name and process id, ``<host>-<pid>``.
    """

    robot: str
    dof: int
    checksum: str
    server: str
    host: str

    @property
    def key(self) -> str:
        """The token's key expression."""
        digest = self.checksum.removeprefix("sha256:")
        return f"{LIVE_PREFIX}/{self.robot}/{self.dof}/{digest}/{self.server}/{self.host}"

    @classmethod
    def parse(cls, key: object) -> ServerToken | None:
        """The token of a key, or ``None`` for a key that is not a well-formed csm token.

        Well-formed is what servers write: a robot name (1 to 128 of ``A-Z a-z 0-9 _ . -``), a dof of 1 to
        1024 in ASCII digits, a digest of 64 lowercase hex digits, a server id of 1 to 32 hex digits (a
        Zenoh id), and a host of 1 to 255 of ``A-Z a-z 0-9 _ . -``. So every field of a token that parses is
        safe to show as it is.
        """
        parts = str(key).split("/")
        if len(parts) != 7 or parts[0] != "csm" or parts[1] != "live":
            return None
        robot, dof, digest, server, host = parts[2:]
        if not (
            ROBOT_NAME.fullmatch(robot)
            and _DOF.fullmatch(dof)
            and 1 <= int(dof) <= MAX_JOINTS
            and _DIGEST.fullmatch(digest)
            and _ZID.fullmatch(server)
            and _HOST.fullmatch(host)
        ):
            return None
        return cls(robot, int(dof), f"sha256:{digest}", server, host)


def server_token(session: zenoh.Session, robot: str, dof: int, checksum: str) -> ServerToken:
    """The token a server on ``session`` declares for one table."""
    host = _UNSAFE.sub("_", socket.gethostname())[:200] or "host"
    return ServerToken(robot, int(dof), checksum, str(session.info.zid()), f"{host}-{os.getpid()}")


class RobotListing(NamedTuple):
    """One robot as served on the network.

    Attributes:
        robot: robot name.
        dof: number of joints (the largest seen, when servers disagree).
        tables: checksum -> the servers (:class:`ServerToken`) serving that table.
    """

    robot: str
    dof: int
    tables: dict[str, tuple[ServerToken, ...]]

    @property
    def conflict(self) -> bool:
        """Whether the robot is served with more than one table: answers could come from either."""
        return len(self.tables) > 1

    def to_json(self) -> dict:
        """JSON-ready form."""
        return {
            "robot": self.robot,
            "dof": self.dof,
            "conflict": self.conflict,
            "tables": [
                {"checksum": c, "servers": [{"id": s.server, "host": s.host, "dof": s.dof} for s in servers]}
                for c, servers in self.tables.items()
            ],
        }


def _listings(tokens: Sequence[ServerToken]) -> list[RobotListing]:
    robots: dict[str, dict[str, list[ServerToken]]] = {}
    for t in sorted(set(tokens)):
        robots.setdefault(t.robot, {}).setdefault(t.checksum, []).append(t)
    return [
        RobotListing(
            robot, max(s.dof for ss in tables.values() for s in ss), {c: tuple(s) for c, s in tables.items()}
        )
        for robot, tables in sorted(robots.items())
    ]


def describe_tables(tables: dict[str, Sequence[ServerToken]], most: int = 4, servers: int = 3) -> str:
    """The tables and their servers, for a message: at most ``most`` tables of ``servers`` servers each."""
    parts = []
    for checksum, ts in list(tables.items())[:most]:
        names = [f"{t.server[:8]} on {t.host}" for t in ts[:servers]]
        if len(ts) > servers:
            names.append(f"{len(ts) - servers} more")
        parts.append(f"{checksum} (server {', '.join(names)})")
    if len(tables) > most:
        parts.append(f"{len(tables) - most} more tables")
    return "; ".join(parts)


class RobotListings(list):
    """What :func:`list_robots` found: a list of :class:`RobotListing`, one per robot, sorted by name.

    Attributes:
        tokens: how many well-formed tokens were read.
        ignored: how many keys under ``csm/live`` are not well-formed tokens.
        ignored_keys: the first 100 of them, as received (pass them through :func:`printable` to show them).
    """

    def __init__(
        self,
        listings: Sequence[RobotListing] = (),
        tokens: int = 0,
        ignored: int = 0,
        ignored_keys: Sequence[str] = (),
    ):
        super().__init__(listings)
        self.tokens = tokens
        self.ignored = ignored
        self.ignored_keys = list(ignored_keys)


def allow_discovery_time(conf: zenoh.Config, seconds: float) -> None:
    """Let a liveliness query on a session of ``conf`` run its full timeout of ``seconds``.

    Zenoh ends a query for tokens once ``routing/interests/timeout`` (10 s by default) has passed, as if
    every token had been sent, with no error: a session that takes in thousands of tokens (Zenoh 1.10 does
    so in time quadratic in the number under one key prefix) would then get a listing that is silently
    short. Past the query's own timeout, Zenoh instead replies with an error, which is reported.
    """
    try:
        current = json.loads(conf.get_json("routing/interests/timeout"))
    except (zenoh.ZError, ValueError, TypeError):
        current = None
    wanted = math.ceil(seconds * 1000) + 2000
    if not isinstance(current, (int, float)) or current < wanted:
        conf.insert_json5("routing/interests/timeout", str(max(wanted, 10_000)))


def check_seconds(value: object, what: str = "timeout") -> float:
    """``value`` as seconds, if it is a finite number > 0 (and at most a day), else :class:`InputError`."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or not 0 < value <= 86_400:
        raise InputError(f"{what} {value!r}: expected a finite number of seconds > 0, at most 86400")
    return float(value)


def check_checksum(value: object) -> str:
    """``value`` if it is a table checksum as servers send it, ``sha256:`` and 64 lowercase hex digits.

    A checksum pins a table: a prefix (``dbaf33bb``, as some listings shorten it) would pin nothing, since
    no reply's checksum is ever equal to it, so it is refused at once rather than matched. The native
    client refuses the same (``CSM_EINVAL``).

    Raises:
        InputError: ``value`` is not a full checksum.
    """
    if isinstance(value, str) and value.startswith("sha256:") and _DIGEST.fullmatch(value[7:]):
        return value
    raise InputError(
        f"checksum {printable(value, 80)!r} is not a table checksum: expected the full sha256: and 64 "
        "lowercase hexadecimal digits, as csm list and csm-tablegen info print it (a prefix is not accepted)"
    )


#: How long a listing goes on once it has found a server, for as long as tokens keep arriving [s]: the
#: tokens of servers reached through other peers come by the subscriber's history, a few ms after the first.
SETTLE = 0.3


def list_robots(
    connect: str | Sequence[str] | None = None,
    *,
    robot: str | None = None,
    mode: str | None = None,
    config: str | None = None,
    listen: str | Sequence[str] | None = None,
    multicast_scouting: bool | None = None,
    timeout: float = 1.0,
    session: zenoh.Session | None = None,
) -> RobotListings:
    """Every robot served on the network, with its tables and servers, from the servers' tokens.

    The tokens are followed as a :class:`Client` follows them (a liveliness subscriber with history), and
    asked for once (a liveliness query, which says when the servers reached have answered): in peer mode
    behind a router, the query alone sees only the router's own tokens. Until a first server is found the
    listing waits up to ``timeout``, as a query waits for a server (with multicast scouting, peers are found
    over time); after it, it goes on while tokens keep arriving, :data:`SETTLE` seconds from the last one,
    at most ``timeout`` past the query's end.

    Args:
        connect: endpoint(s) to connect to, e.g. a router's ``tcp/10.0.0.1:7447``.
        robot: only this robot (default: all).
        mode: Zenoh session mode, ``peer`` or ``client`` (default: the configuration file's, else ``peer``).
        config: a Zenoh json5 configuration file.
        listen: endpoint(s) to listen on.
        multicast_scouting: multicast discovery on or off (default: Zenoh's, or the configuration file's).
        timeout: how long to wait for a first server, and for the query for tokens to complete [s]. An
            empty listing took this long.
        session: an open session to use instead of opening one. Its ``routing/interests/timeout`` should be
            longer than ``timeout`` (see :func:`allow_discovery_time`).

    Returns:
        One :class:`RobotListing` per robot, sorted by name (a :class:`RobotListings`, which also counts the
        tokens read and keeps the keys ignored as malformed); a robot with ``conflict`` is served with more
        than one table.

    Raises:
        InputError: ``robot`` is not a robot name, or ``timeout`` is not a number of seconds.
        ServiceError: the session cannot be opened, or the listing is incomplete: Zenoh answered the query
            for tokens with an error (such as its ``Timeout``), so some tokens may be missing.
    """
    timeout = check_seconds(timeout)
    if robot is not None and not ROBOT_NAME.fullmatch(str(robot)):
        raise InputError(
            f"robot {printable(robot)!r} is not a robot name: expected 1 to 128 of A-Z a-z 0-9 _ . -, "
            "not starting with . or -"
        )
    started = time.monotonic()
    deadline = started + timeout
    own = session is None
    if own:
        as_list = [connect] if isinstance(connect, str) else connect
        listen_list = [listen] if isinstance(listen, str) else listen
        try:
            conf = zenoh_config(config, mode, listen_list, as_list, multicast_scouting)
            allow_discovery_time(conf, timeout)
            session = zenoh.open(conf)
        except zenoh.ZError as e:
            raise ServiceError(f"cannot open Zenoh session ({connect or 'default endpoints'}): {e}") from e
    key = f"{LIVE_PREFIX}/{robot}/**" if robot else f"{LIVE_PREFIX}/**"
    tokens: dict[str, ServerToken] = {}  # by key: the subscriber and the query both bring most tokens
    ignored: set[str] = set()
    first_ignored: list[str] = []  # the first 100 keys, in the order received
    errors: list[str] = []
    lock = threading.Lock()
    arrived = threading.Condition(lock)
    last = [0.0]  # when the last new key came (monotonic [s])

    def take(k: str, put: bool) -> None:
        t = ServerToken.parse(k)
        with lock:
            if t is not None and (not robot or t.robot == robot):
                if not put:
                    tokens.pop(k, None)
                    return
                if k in tokens:
                    return
                tokens[k] = t
            elif not put or k in ignored:
                return
            else:
                ignored.add(k)
                if len(first_ignored) < 100:
                    first_ignored.append(k)
            last[0] = time.monotonic()
            arrived.notify_all()

    def on_sample(sample: zenoh.Sample) -> None:
        take(str(sample.key_expr), sample.kind != zenoh.SampleKind.DELETE)

    def on_reply(reply: zenoh.Reply) -> None:
        if reply.ok is None:
            errors.append(reply.err.payload.to_bytes().decode("utf-8", "replace"))
        else:
            take(str(reply.ok.key_expr), True)

    sub = None
    try:
        # Indirect callbacks: on Python threads of Zenoh's. On Zenoh's own thread instead, 5,000 tokens took
        # four times as long with the compact runtime (22-24 s, not 5-6 s).
        try:
            sub = session.liveliness().declare_subscriber(
                key, zenoh.handlers.Callback(on_sample), history=True
            )
        except zenoh.ZError as e:
            raise ServiceError(f"cannot follow the tokens under {key}: {e}") from e
        if own:  # wait for a link, so that the query reaches the network (peers are found over time)
            while not (list(session.info.routers_zid()) or list(session.info.peers_zid())):
                if time.monotonic() > deadline:
                    break
                time.sleep(0.01)
        done = threading.Event()
        asked = time.monotonic()
        try:
            session.liveliness().get(key, zenoh.handlers.Callback(on_reply, done.set), timeout=timeout)
        except zenoh.ZError as e:
            raise ServiceError(f"the query for tokens under {key} failed: {e}") from e
        finished = done.wait(timeout + 10)
        if errors or not finished:
            took = time.monotonic() - asked
            why = f"Zenoh answered {printable(errors[0])!r}" if errors else "Zenoh never finished the query"
            raise ServiceError(
                f"the listing of {key} is incomplete: {why} after {len(tokens) + len(ignored)} token(s) "
                f"in {took:.2f} s, so "
                f"servers may be missing. Raise the timeout (now {timeout:g} s, --timeout); a session takes "
                "in thousands of tokens slowly (Zenoh 1.10: about 5 s for 5,000 under one robot)"
            )
        # tokens that never stop coming (a flood, declared and undeclared) end the listing a timeout on
        latest = max(deadline, time.monotonic()) + timeout
        with lock:
            while True:
                now = time.monotonic()
                if tokens:  # found: on while tokens keep coming
                    left = min(last[0] + SETTLE, latest) - now
                else:  # none yet: up to the timeout, as a query waits for a server
                    left = deadline - now
                if left <= 0:
                    break
                arrived.wait(left)
            found, count = list(tokens.values()), len(ignored)
            keys = list(first_ignored)
        if keys:  # the caller has them (RobotListings.ignored), and says so as it sees fit
            log.info(
                "ignored %d key(s) under %s that are not well-formed csm tokens, such as %s",
                count,
                key,
                printable(keys[0]),
            )
        return RobotListings(_listings(found), len(found), count, keys)
    finally:
        if sub is not None:
            try:
                sub.undeclare()
            except zenoh.ZError:
                pass
        if own:
            session.close()


class ServerWatch:
    """The servers of one robot, followed through their liveliness tokens as they come and go.

    Each token costs the same small, constant work however many there are, on Zenoh's thread. At most
    ``max_tokens`` (:data:`MAX_TOKENS`) are followed, and past them a token of a table not seen yet, up to
    ``max_tokens`` tables more: so a flood of tokens of one table never hides another table's server, and
    memory stays bounded.

    Attributes:
        robot: the robot watched.
        seen: whether any server was ever seen (servers that predate discovery declare no token).
        lost: ``(when, token)`` of the last server that went away (monotonic [s]), or ``None``.
        ignored: how many tokens were ignored: keys that are not well-formed csm tokens, and well-formed
            ones past ``max_tokens``.
        last_change: ``(kind, token)`` of the change (``zenoh.SampleKind.PUT`` when a token came, ``DELETE``
            when it went): inside an ``on_change`` callback the one it is called for (callbacks that need
            only what changed should look at it alone), elsewhere the latest.
    """

    def __init__(
        self,
        session: zenoh.Session,
        robot: str,
        on_change: Callable[[ServerWatch], None] | None = None,
        exclude: str | None = None,
        max_tokens: int = MAX_TOKENS,
    ):
        self.robot = robot
        self._max = int(max_tokens)
        self._dropped = False  # whether a live token went unfollowed for the bound
        self._tokens: dict[
            str, ServerToken
        ] = {}  # by key: a server replaces its token when its table changes
        self._tables: dict[str, int] = {}  # checksum -> how many live tokens name it
        self._ignored_keys: set[int] = set()  # hashes of the keys ignored, to count each once (bounded)
        self.seen = False
        self.lost: tuple[float, ServerToken] | None = None
        self.ignored = 0
        self._last_change: tuple[zenoh.SampleKind, ServerToken] | None = None
        self._reporting = threading.local()  # the change an on_change call on this thread is for
        self._exclude = exclude
        self._on_change = on_change
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        # Called on Zenoh's own thread (indirect=False): a Python thread of its own would keep the interpreter
        # from exiting while a Client that was never closed is alive.
        self._sub = session.liveliness().declare_subscriber(
            f"{LIVE_PREFIX}/{robot}/**", zenoh.handlers.Callback(self.update, indirect=False), history=True
        )

    def _ignore(self, key: str, why: str) -> None:
        with self._lock:
            h = hash(key)
            if h in self._ignored_keys:
                return
            if len(self._ignored_keys) < self._max:
                self._ignored_keys.add(h)
            self.ignored += 1
            first = self.ignored == 1
        (log.warning if first else log.debug)(
            "robot %r: ignoring token %s: %s%s",
            self.robot,
            printable(key),
            why,
            "; further ones are counted (ServerWatch.ignored) and logged at debug level" if first else "",
        )

    def update(self, sample: zenoh.Sample) -> None:
        """Take one token event (a liveliness sample: put when declared, delete when undeclared)."""
        key = str(sample.key_expr)
        put = sample.kind != zenoh.SampleKind.DELETE
        t = ServerToken.parse(key)
        if t is None or t.robot != self.robot:
            if put:
                self._ignore(key, "not a well-formed csm token")
            return
        if t.server == self._exclude:
            return
        with self._lock:
            if put:
                self.seen = True
                if key in self._tokens:
                    return  # the key names every field: the same token, from the history and a query
                # past the bound, only a table not seen yet: a conflict is never hidden
                if len(self._tokens) >= self._max and (
                    t.checksum in self._tables or len(self._tables) >= self._max
                ):
                    full = True
                else:
                    full = False
                    self._tokens[key] = t
                    self._tables[t.checksum] = self._tables.get(t.checksum, 0) + 1
            else:
                full = False
                gone = self._tokens.pop(key, None)
                if gone is None:
                    return
                left = self._tables[gone.checksum] - 1
                if left:
                    self._tables[gone.checksum] = left
                else:
                    del self._tables[gone.checksum]
                if not self._tokens:
                    self.lost = (time.monotonic(), gone)
            if not full:
                change = self._last_change = (sample.kind, t)
                self._changed.notify_all()
        if full:
            self._dropped = True
            self._ignore(key, f"{self._max} tokens are followed already, none of a new table")
        elif self._on_change is not None:
            self._reporting.change = change
            try:
                self._on_change(self)
            finally:
                self._reporting.change = None

    @property
    def last_change(self) -> tuple[zenoh.SampleKind, ServerToken] | None:
        """See the class's attributes."""
        return getattr(self._reporting, "change", None) or self._last_change

    @property
    def servers(self) -> dict[str, ServerToken]:
        """Server id -> its :class:`ServerToken`, for the servers alive now."""
        return {t.server: t for t in list(self._tokens.values())}

    @property
    def alive(self) -> bool:
        """Whether any server is alive now (cheap: for every query's path).

        Once a token went unfollowed for the bound, the tokens followed may all go while a server whose
        token was not followed lives on: then always ``True``, and queries find out.
        """
        return bool(self._tokens) or self._dropped

    @property
    def table_count(self) -> int:
        """How many different tables the live servers serve (cheap: for every token's path)."""
        return len(self._tables)

    @property
    def tables(self) -> dict[str, tuple[ServerToken, ...]]:
        """Checksum -> the live servers serving that table.

        From every token: a server id under two tables (a token that copies a real server's id) is listed
        under both, so it counts as two tables, as :attr:`table_count` does.
        """
        listed = _listings(list(self._tokens.values()))
        return listed[0].tables if listed else {}

    def wait_for_server(self, timeout: float) -> bool:
        """Wait until some server is alive, up to ``timeout`` [s]; whether one is."""
        deadline = time.monotonic() + timeout
        with self._lock:
            while not self._tokens:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._changed.wait(left)
            return True

    def close(self) -> None:
        """Stop following."""
        try:
            self._sub.undeclare()
        except zenoh.ZError:  # the session is already closed
            pass
