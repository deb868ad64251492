"""``pe-agent router``: a Zenoh router from the Python API, since ``zenohd`` is not on PyPI.

    pe-agent router                                    listen on tcp/0.0.0.0:7447
    pe-agent router --zenoh-config deploy/zenoh/router.json5
    pe-agent router -l tls/0.0.0.0:7447 --zenoh-config router-tls.json5

A session opened in ``router`` mode routes between peers and clients as ``zenohd`` does (no
plugins: no REST, no storage). It is optional: robots are peers and find each other; a router
on the base station bridges robots to a remote viewer or laptop, or joins Wi-Fi segments that
drop multicast. It prints its id and the endpoints it listens on and runs until Ctrl-C or
SIGTERM. The read-only admin space is switched on (as ``zenohd`` has it) so the router can
report the ports it really bound (``--cfg adminspace/enabled:false`` switches it off).
Exit codes: 0 stopped by a signal, 2 a config or listen error.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from collections.abc import Sequence
from typing import Any

import zenoh

from agent.tools import zenoh_error
from agent.transport.session import make_zenoh_config

DEFAULT_LISTEN = "tcp/0.0.0.0:7447"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="pe-agent router",
        description="Run a Zenoh router (the Python API in router mode; zenohd is not on PyPI).",
        epilog="Robots reach it with -e tcp/HOST:7447 (or [zenoh] \"connect/endpoints\").",
    )
    p.add_argument(
        "-l",
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help=f"endpoint to listen on (repeatable; default {DEFAULT_LISTEN} unless the config file has some)",
    )
    p.add_argument("-e", "--connect", action="append", default=[], metavar="ENDPOINT",
                   help="another router to connect to (repeatable)")
    p.add_argument("--no-multicast-scouting", action="store_true", help="disable multicast discovery")
    p.add_argument("--cfg", action="append", default=[], metavar="KEY:VALUE",
                   help="any Zenoh config path with a JSON5 value")
    p.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh JSON5 config file to start from")
    return p


def router_config(args: argparse.Namespace) -> zenoh.Config:
    """The router's Zenoh config: the file, then the flags, mode forced to ``router``."""
    conf = make_zenoh_config(
        {"adminspace/enabled": True},
        mode="router",
        connect=args.connect,
        listen=args.listen,
        no_multicast_scouting=args.no_multicast_scouting,
        cfg=args.cfg,
        config_file=args.zenoh_config,
    )
    if not args.listen and not _json(conf, "listen/endpoints"):
        conf.insert_json5("listen/endpoints", json.dumps([DEFAULT_LISTEN]))
    return conf


def _json(conf: zenoh.Config, key: str) -> Any:
    try:
        return json.loads(conf.get_json(key))
    except (ValueError, zenoh.ZError):
        return None


def bound_locators(session: zenoh.Session, timeout_s: float = 2.0) -> list[str]:
    """The locators the router listens on, from its own admin space (empty if switched off)."""
    zid = str(session.info.zid())
    for reply in session.get(f"@/{zid}/router", timeout=timeout_s):
        if reply.ok is None:
            continue
        try:
            info = json.loads(reply.ok.payload.to_string())
        except ValueError:
            continue
        return [str(x) for x in info.get("locators", [])]
    return []


def _stop_on_signals() -> threading.Event:
    ev = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda _s, _f: ev.set())
    return ev


def main(argv: Sequence[str] | None = None, stop: threading.Event | None = None) -> int:
    """Run until ``stop`` is set (by SIGINT/SIGTERM when run from the command line)."""
    args = build_parser().parse_args(argv)
    try:
        conf = router_config(args)
        session = zenoh.open(conf)
    except (zenoh.ZError, ValueError) as e:
        where = "check -l, -e, --cfg, --zenoh-config"
        print(f"pe-agent router: error ({where}): {zenoh_error(e)}", file=sys.stderr)
        return 2
    if stop is None:
        stop = _stop_on_signals()
    try:
        configured = _json(conf, "listen/endpoints") or []
        print(f"zenoh router {session.info.zid()}", flush=True)
        print(f"  configured: {', '.join(map(str, configured)) or '(none)'}", flush=True)
        bound = bound_locators(session)
        if bound:
            print(f"  listening:  {', '.join(bound)}", flush=True)
        print("serving until Ctrl-C", flush=True)
        while not stop.wait(1.0):
            pass
        print("router stopped", flush=True)
        return 0
    finally:
        session.close()  # type: ignore[no-untyped-call]


if __name__ == "__main__":
    sys.exit(main())
