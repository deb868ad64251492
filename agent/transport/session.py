"""Zenoh sessions from the command line: the one place its Zenoh flags become a config.

The flags follow the zenoh examples (``-m/--mode``, ``-e/--connect``, ``-l/--listen``,
``--no-multicast-scouting``, ``--cfg KEY:VALUE``, ``--zenoh-config FILE``); they are applied
over the ``[zenoh]`` table of the TOML config, which is applied over the config file. Robot
mode, the simulation's processes and the launcher all open their sessions here.

Every configuration or connection error is a :class:`ZenohSetupError`, one line that names the
flag, the ``[zenoh]`` key or the file it came from (the CLI prints it and exits 2).

Every session gets the team's link timing (:class:`LinkTiming`: a 3 s lease, 4 keep-alives per
lease) unless its file, table or flags set another lease: with Zenoh's 10 s default a frozen
robot or a cut link keeps its liveliness token for 10 s. (The agents' own heartbeat, a teammate
silent for ``TeamTiming.peer_stale_s``, notices a frozen loop sooner.)
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from agent.tools import zenoh_error

if TYPE_CHECKING:  # zenoh loads in about 0.2 s: the CLI's parser (add_arguments) must not wait for it
    import zenoh


class ZenohSetupError(ValueError):
    """A Zenoh configuration or session that cannot be made, as one line naming its source."""


@dataclass(frozen=True, slots=True)
class LinkTiming:
    """The lease every team session announces (ms) and its keep-alives per lease."""

    lease_ms: int = 3000  # a hung peer's token goes within 3 s; shorter drops peers on lossy radio
    keep_alive: int = 4  # keep-alives per lease (Zenoh's default): one late one loses no peer


ZENOH_DEFAULT_LEASE_MS = 10000  # what Zenoh announces when nothing sets transport/link/tx/lease


def _team_timing(conf: zenoh.Config, timing: LinkTiming) -> None:
    """The team's lease where the config left Zenoh's default."""
    try:
        lease = json.loads(conf.get_json("transport/link/tx/lease"))
    except Exception:  # an unreadable value: Zenoh says what is wrong when the session opens
        return
    if lease == ZENOH_DEFAULT_LEASE_MS:
        conf.insert_json5("transport/link/tx/lease", str(timing.lease_ms))
        conf.insert_json5("transport/link/tx/keep_alive", str(timing.keep_alive))


def _insert(conf: zenoh.Config, key: str, value: str, source: str) -> None:
    try:
        conf.insert_json5(key, value)
    except Exception as e:  # zenoh.ZError; Rust panics surface as other exceptions
        raise ZenohSetupError(f"{source}: Zenoh rejects {key} = {value}: {zenoh_error(e)}") from None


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

    try:
        conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    except Exception as e:
        raise ZenohSetupError(f"--zenoh-config {config_file}: {zenoh_error(e)}") from None
    for key, value in (table or {}).items():
        _insert(conf, key, json.dumps(value), f"[zenoh] {key}")
    if mode:
        _insert(conf, "mode", json.dumps(mode), "-m/--mode")
    if connect:
        _insert(conf, "connect/endpoints", json.dumps(list(connect)), "-e/--connect")
    if listen:
        _insert(conf, "listen/endpoints", json.dumps(list(listen)), "-l/--listen")
    if no_multicast_scouting:
        _insert(conf, "scouting/multicast/enabled", "false", "--no-multicast-scouting")
    for item in cfg:
        key, sep, value = item.partition(":")
        if not sep or not key:
            raise ZenohSetupError(f"--cfg expects KEY:VALUE (a JSON5 value), got {item!r}")
        _insert(conf, key, value, f"--cfg {item}")
    _team_timing(conf, LinkTiming())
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
    """Open a Zenoh session from the ``[zenoh]`` table and the command line's flags; a
    :class:`ZenohSetupError` naming what to check when the config or the session fails."""
    if isinstance(flags, argparse.Namespace):
        flags = ZenohFlags.from_args(flags)
    import zenoh

    conf = flags.config(table)
    try:
        return zenoh.open(conf)
    except Exception as e:
        where = "the endpoints (-e/--connect, -l/--listen), --zenoh-config"
        if flags.config_file:
            where += f" {flags.config_file} (its certificate and key files)"
        raise ZenohSetupError(f"cannot open the Zenoh session: {zenoh_error(e)}; check {where}, "
                              "--cfg and the [zenoh] table") from None
