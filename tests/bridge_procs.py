"""Helpers of the bridge's real-process tests (``test_bridge_udp``, ``_links``, ``_gcs``):
free loopback ports, ``se23gen`` subprocesses, and stopping them, every wait bounded.

Not a test module (no ``test_`` prefix).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A loopback port the OS has just handed out (UDP by default, or SOCK_STREAM)."""
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def spawn_se23gen(args, log) -> subprocess.Popen:
    """``python -m se23gen ARGS`` from the repository root, output (unbuffered) to ``log``."""
    return subprocess.Popen(
        [sys.executable, "-m", "se23gen", *args],
        cwd=ROOT,
        stdout=log,
        stderr=subprocess.STDOUT,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )


def stop(proc: subprocess.Popen, timeout: float = 10.0) -> None:
    """SIGTERM, then SIGKILL after ``timeout`` s; returns once the process is gone."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
