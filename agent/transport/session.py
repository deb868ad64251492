"""Zenoh sessions from the command line: the one place its Zenoh flags become a config.

The flags follow the zenoh examples (``-m/--mode``, ``-e/--connect``, ``-l/--listen``,
``--no-multicast-scouting``, ``--cfg KEY:VALUE``, ``--zenoh-config FILE``); they are applied
over the ``[zenoh]`` table of the TOML config, which is applied over the config file. Robot
mode, the simulation's processes and the launcher all open their sessions here.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # zenoh loads in about 0.2 s: the CLI's parser (add_arguments) must not wait for it
    import zenoh


def make_zenoh_config(
    table: dict[str, Any] | None = None,
    *,
    mode: str | None = None,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    no_multicast_scouting: bool = False,
    cfg: Sequence[str] = (),
    config_file: str | None = None,
) -> zenoh.Config:
    """Build a Zenoh config the way the zenoh examples do from their CLI flags.

    ``table`` is the ``[zenoh]`` TOML table (config path -> JSON value); ``cfg`` items are
    ``KEY:VALUE`` strings with a JSON5 value, applied last.
    """
    import zenoh

    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    for key, value in (table or {}).items():
        conf.insert_json5(key, json.dumps(value))
    if mode:
        conf.insert_json5("mode", json.dumps(mode))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if no_multicast_scouting:
        conf.insert_json5("scouting/multicast/enabled", "false")
    for item in cfg:
        key, sep, value = item.partition(":")
        if not sep:
            raise ValueError(f"--cfg expects KEY:VALUE, got {item!r}")
        conf.insert_json5(key, value)
    return conf


@dataclass(frozen=True, slots=True)
class ZenohFlags:
    """The command line's Zenoh flags (see the module docstring)."""

    mode: str | None = None
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    no_multicast_scouting: bool = False
    cfg: tuple[str, ...] = ()
    config_file: str | None = None

    @staticmethod
    def add_arguments(g: argparse._ActionsContainer) -> None:
        """The Zenoh flags (as in the zenoh examples) on a parser or argument group; read them
        back with :meth:`from_args`."""
        g.add_argument("-m", "--mode", choices=["peer", "client", "router"], help="Zenoh session mode")
        g.add_argument("-e", "--connect", action="append", default=[], metavar="ENDPOINT",
                       help="endpoint to connect to, e.g. tcp/10.0.0.11:7447 (repeatable)")
        g.add_argument("-l", "--listen", action="append", default=[], metavar="ENDPOINT",
                       help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
        g.add_argument("--no-multicast-scouting", action="store_true", help="disable multicast discovery")
        g.add_argument("--cfg", action="append", default=[], metavar="KEY:VALUE",
                       help="any Zenoh config path with a JSON5 value, e.g. transport/link/tx/lease:2000")
        g.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh JSON5 config file to start from")

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> ZenohFlags:
        """The flags as ``pe-agent``'s parser left them."""
        return cls(
            mode=args.mode,
            connect=tuple(args.connect),
            listen=tuple(args.listen),
            no_multicast_scouting=args.no_multicast_scouting,
            cfg=tuple(args.cfg),
            config_file=args.zenoh_config,
        )

    def config(self, table: dict[str, Any] | None = None) -> zenoh.Config:
        """The Zenoh config of these flags over the ``[zenoh]`` table ``table``."""
        return make_zenoh_config(
            table,
            mode=self.mode,
            connect=self.connect,
            listen=self.listen,
            no_multicast_scouting=self.no_multicast_scouting,
            cfg=self.cfg,
            config_file=self.config_file,
        )


def open_session(table: dict[str, Any] | None, flags: ZenohFlags | argparse.Namespace) -> zenoh.Session:
    """Open a Zenoh session from the ``[zenoh]`` table and the command line's flags."""
    if isinstance(flags, argparse.Namespace):
        flags = ZenohFlags.from_args(flags)
    import zenoh

    return zenoh.open(flags.config(table))
