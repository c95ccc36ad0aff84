"""Discovery: which robots are served on the network, with which tables, by which servers.

Each server declares one Zenoh liveliness token per robot it serves, under the key

    csm/live/<robot>/<dof>/<checksum hex>/<server zid>/<host>-<pid>

A token lives as long as the server's session does: Zenoh undeclares it when the server stops, is killed,
or its link is lost (after the session's lease). Anyone can list the tokens (:func:`list_robots`), or
follow them as they come and go (:class:`ServerWatch`), without querying a server.
"""

from __future__ import annotations

import os
import re
import socket
import threading
import time
from collections.abc import Callable, Sequence
from typing import NamedTuple

import zenoh

from .config import zenoh_config
from .errors import ServiceError

__all__ = ["LIVE_PREFIX", "RobotListing", "ServerToken", "ServerWatch", "list_robots", "server_token"]

#: Key prefix of the servers' liveliness tokens.
LIVE_PREFIX = "csm/live"

_HEX = re.compile(r"[0-9a-f]{64}")
_UNSAFE = re.compile(r"[^A-Za-z0-9_.-]")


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
    def parse(cls, key: str) -> ServerToken | None:
        """The token of a key, or ``None`` for a key that is not a well-formed csm token."""
        parts = str(key).split("/")
        if len(parts) != 7 or "/".join(parts[:2]) != LIVE_PREFIX:
            return None
        robot, dof, digest, server, host = parts[2:]
        if not dof.isdigit() or not _HEX.fullmatch(digest) or not server:
            return None
        return cls(robot, int(dof), f"sha256:{digest}", server, host)


def server_token(session: zenoh.Session, robot: str, dof: int, checksum: str) -> ServerToken:
    """The token a server on ``session`` declares for one table."""
    host = _UNSAFE.sub("_", socket.gethostname()) or "host"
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


def list_robots(
    connect: str | Sequence[str] | None = None,
    *,
    robot: str | None = None,
    mode: str = "peer",
    config: str | None = None,
    listen: str | Sequence[str] | None = None,
    multicast_scouting: bool | None = None,
    timeout: float = 1.0,
    session: zenoh.Session | None = None,
) -> list[RobotListing]:
    """Every robot served on the network, with its tables and servers, from the servers' tokens.

    Args:
        connect: endpoint(s) to connect to, e.g. a router's ``tcp/10.0.0.1:7447``.
        robot: only this robot (default: all).
        mode: Zenoh session mode, ``peer`` or ``client``.
        config: a Zenoh json5 configuration file.
        listen: endpoint(s) to listen on.
        multicast_scouting: multicast discovery on or off (default: Zenoh's, or the configuration file's).
        timeout: how long to collect tokens [s]. In peer mode with scouting, also the time to find peers.
        session: an open session to use instead of opening one.

    Returns:
        One :class:`RobotListing` per robot, sorted by name; a robot with ``conflict`` is served with more
        than one table.

    Raises:
        ServiceError: the session cannot be opened.
    """
    own = session is None
    if own:
        as_list = [connect] if isinstance(connect, str) else connect
        listen_list = [listen] if isinstance(listen, str) else listen
        try:
            session = zenoh.open(zenoh_config(config, mode, listen_list, as_list, multicast_scouting))
        except zenoh.ZError as e:
            raise ServiceError(f"cannot open Zenoh session ({connect or 'default endpoints'}): {e}") from e
    try:
        if own and connect:  # wait for the link, so that the query reaches the network
            deadline = time.monotonic() + timeout
            while not (list(session.info.routers_zid()) or list(session.info.peers_zid())):
                if time.monotonic() > deadline:
                    break
                time.sleep(0.01)
        key = f"{LIVE_PREFIX}/{robot}/**" if robot else f"{LIVE_PREFIX}/**"
        tokens = []
        for reply in session.liveliness().get(key, timeout=timeout):
            if reply.ok is not None:
                t = ServerToken.parse(reply.ok.key_expr)
                if t is not None:
                    tokens.append(t)
        return _listings(tokens)
    finally:
        if own:
            session.close()


class ServerWatch:
    """The servers of one robot, followed through their liveliness tokens as they come and go.

    Attributes:
        robot: the robot watched.
        seen: whether any server was ever seen (servers that predate discovery declare no token).
        lost: ``(when, token)`` of the last server that went away (monotonic [s]), or ``None``.
    """

    def __init__(
        self,
        session: zenoh.Session,
        robot: str,
        on_change: Callable[[ServerWatch], None] | None = None,
        exclude: str | None = None,
    ):
        self.robot = robot
        self._tokens: dict[
            str, ServerToken
        ] = {}  # by key: a server replaces its token when its table changes
        self.seen = False
        self.lost: tuple[float, ServerToken] | None = None
        self._exclude = exclude
        self._on_change = on_change
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        # Called on Zenoh's own thread (indirect=False): a Python thread of its own would keep the interpreter
        # from exiting while a Client that was never closed is alive.
        self._sub = session.liveliness().declare_subscriber(
            f"{LIVE_PREFIX}/{robot}/**", zenoh.handlers.Callback(self.update, indirect=False), history=True
        )

    def update(self, sample: zenoh.Sample) -> None:
        """Take one token event (a liveliness sample: put when declared, delete when undeclared)."""
        t = ServerToken.parse(sample.key_expr)
        if t is None or t.robot != self.robot or t.server == self._exclude:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                gone = self._tokens.pop(t.key, None)
                if gone is not None and not self.servers:
                    self.lost = (time.monotonic(), gone)
            else:
                self._tokens[t.key] = t
                self.seen = True
            self._changed.notify_all()
        if self._on_change is not None:
            self._on_change(self)

    @property
    def servers(self) -> dict[str, ServerToken]:
        """Server id -> its :class:`ServerToken`, for the servers alive now."""
        return {t.server: t for t in list(self._tokens.values())}

    @property
    def alive(self) -> bool:
        """Whether any server is alive now (cheap: for every query's path)."""
        return bool(self._tokens)

    @property
    def tables(self) -> dict[str, tuple[ServerToken, ...]]:
        """Checksum -> the live servers serving that table."""
        listed = _listings(list(self.servers.values()))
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
