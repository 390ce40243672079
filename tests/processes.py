"""What every throwaway server of the tests shares: a free loopback port, and a bounded stop by PID."""

from __future__ import annotations

import signal
import socket
import subprocess

LOOPBACK = "127.0.0.1"


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now (nothing listens there until someone binds it)."""
    with socket.socket() as probe:
        probe.bind((LOOPBACK, 0))
        return probe.getsockname()[1]


def stop_process(process: subprocess.Popen, timeout_s: float, first_signal: int = signal.SIGTERM) -> None:
    """`first_signal`, then SIGKILL if the process has not exited within `timeout_s`; bounded either way."""
    if process.poll() is None:
        process.send_signal(first_signal)
        try:
            process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=timeout_s)
