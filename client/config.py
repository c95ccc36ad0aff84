"""Zenoh session configuration shared by the client and the server."""

from __future__ import annotations

import json
import os

import zenoh

from .errors import ConfigError

__all__ = ["COMPACT_RUNTIME", "use_compact_runtime", "zenoh_config"]

#: Zenoh's runtimes (acceptor, receive, transmit, network, application) on one worker thread, in the RON
#: syntax of the ``ZENOH_RUNTIME`` environment variable. A one-state query then costs no thread hand-off
#: inside Zenoh on either side; see the README's Performance section for what it changes.
COMPACT_RUNTIME = (
    "(app: (worker_threads: 1), acc: (handover: app), tx: (handover: app), rx: (handover: app), "
    "net: (handover: app))"
)


def use_compact_runtime() -> bool:
    """Run this process's Zenoh on one worker thread (:data:`COMPACT_RUNTIME`), unless already configured.

    Zenoh reads ``ZENOH_RUNTIME`` when the process opens its first session, so call this before that. An
    existing ``ZENOH_RUNTIME`` is left as it is.

    Returns:
        Whether the compact runtime is what this process's ``ZENOH_RUNTIME`` now says.
    """
    os.environ.setdefault("ZENOH_RUNTIME", COMPACT_RUNTIME)
    return os.environ["ZENOH_RUNTIME"] == COMPACT_RUNTIME


def zenoh_config(
    config_file: str | None = None,
    mode: str | None = None,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    multicast_scouting: bool | None = None,
) -> zenoh.Config:
    """A Zenoh configuration from an optional json5 file, with the usual command-line overrides.

    Args:
        config_file: Zenoh json5 configuration file.
        mode: ``peer``, ``client`` or ``router``.
        listen: endpoints to listen on, e.g. ``tcp/127.0.0.1:7447``.
        connect: endpoints to connect to.
        multicast_scouting: enable or disable multicast discovery; ``None`` keeps Zenoh's default.

    Raises:
        ConfigError: unreadable file or a value Zenoh rejects.
    """
    try:
        conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
        if mode:
            conf.insert_json5("mode", json.dumps(mode))
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
        if multicast_scouting is not None:
            conf.insert_json5("scouting/multicast/enabled", json.dumps(multicast_scouting))
    except (zenoh.ZError, OSError, ValueError) as e:
        raise ConfigError(f"invalid Zenoh configuration: {e}") from e
    return conf
