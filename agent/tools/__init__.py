"""Field-kit subcommands of ``pe-agent``: ``certs``, ``router``, ``stop``, ``teleop``, ``emulate``.

Each lives in its own module with its own argparse and ``--help``; ``agent.cli.main`` hands
the rest of the command line to :func:`run` when the first argument names one. Modules are
imported only when their subcommand runs, so the agent never loads the field kit's
dependencies (``cryptography``, ``curses``) or the simulator (``emulate`` lives in
``sim_agent``, above ``agent`` in the import order).
"""

from __future__ import annotations

import importlib
import re

SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "certs": ("agent.tools.certs", "make the team's TLS CA and one certificate per robot"),
    "router": ("agent.tools.router", "run a Zenoh router (the Python API in router mode)"),
    "stop": ("agent.tools.stop", "stop every robot of a game at once (GameOver abort)"),
    "teleop": ("agent.tools.teleop", "drive one robot from the keyboard, through the safety gate"),
    "emulate": ("sim_agent.emulate", "serve a simulated P2OS robot and SICK LMS on TCP ports"),
    "team": ("agent.tools.team", "play a whole game on one MobileSim world, one agent per robot"),
}
"""Subcommand -> (module with ``main(argv) -> int``, one-line summary)."""


def summary() -> str:
    """One line per subcommand, for the top-level help."""
    return "\n".join(f"  pe-agent {name:<8} {text}" for name, (_, text) in SUBCOMMANDS.items())


def run(name: str, argv: list[str]) -> int:
    """Run subcommand ``name`` with the arguments after it; returns its exit code."""
    module = importlib.import_module(SUBCOMMANDS[name][0])
    code: int = module.main(argv)
    return code


def zenoh_error(e: BaseException) -> str:
    """A Zenoh error as one line, without the Rust source locations it carries."""
    text = " ".join(str(e).split())
    return re.sub(r" at [^ ]+\.rs:\d+\.?", "", text).strip() or type(e).__name__
