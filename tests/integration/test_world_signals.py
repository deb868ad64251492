"""The simulated world honours SIGINT and SIGTERM while it waits for its robots (issue 17).

It used to wait in 5-s slices that no signal could cut short (the handler only sets an
event), and the whole 120-s start-up timeout before that. A world with no robots is started
on loopback, signalled once it says whom it waits for, and must be gone within a second.
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time

import pytest

CLI = [sys.executable, "-m", "agent.cli"]
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


def _read_until(proc: subprocess.Popen[str], text: str, timeout_s: float) -> str:
    assert proc.stderr is not None
    seen = ""
    deadline = time.monotonic() + timeout_s
    while text not in seen:
        assert time.monotonic() < deadline, f"no {text!r} in: {seen}"
        ready, _, _ = select.select([proc.stderr], [], [], 0.2)
        if ready:
            line = proc.stderr.readline()
            assert line, f"the world exited early: {seen}"
            seen += line
    return seen


@pytest.mark.slow
@pytest.mark.timeout(120)
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_the_world_stops_at_once_while_waiting_for_robots(signum: int) -> None:
    proc = subprocess.Popen(
        [*CLI, "--sim", "--world-only", "--game", f"nobody{int(signum)}", "--no-multicast-scouting",
         "--listen", "tcp/127.0.0.1:0"],
        stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=ENV,
    )
    try:
        _read_until(proc, "waiting for", 60.0)
        time.sleep(0.5)  # inside a wait slice, not before it
        t0 = time.monotonic()
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=10)
        took = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=10)
    assert proc.returncode == 2, err
    assert "interrupted while waiting for the robots" in err and "Traceback" not in err
    assert took < 1.5, f"the world took {took:.2f} s to stop"
