"""Zenoh session configuration shared by the client and the server."""

from __future__ import annotations

import json

import zenoh

from .errors import ConfigError

__all__ = ["zenoh_config"]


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
