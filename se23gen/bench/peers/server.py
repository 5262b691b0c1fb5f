"""A peer kept running to be timed in turn with the generated code: acados_best, paired.

Why: the table's ratio ``acados_best / generated`` divides two rows timed minutes
apart, and this VM's speed drifts up to 4x with load and stalls between them: in
three full runs of the same code each missed one to three of the 3x ratio targets,
each time a different one (the slow stretch fell on the generated rows once, on the
peer's the next).  So, once a (config, N)'s rows are scored, the fastest right acados
configuration (``acados_best``: its QP solver and kept ``qp_solver_cond_N``) is built
again in ``acados_peer.py --serve`` and answers requests for blocks of solves of the
same QP sequences; :func:`se23gen.bench.paired.paired_speedup` then alternates those
blocks with blocks of the generated code, so a stall or a change of load falls inside
one pair and moves one ratio of many.

:class:`PeerServer` is the subprocess and its line protocol (see the docstring of
``acados_peer.py``); :class:`PeerBlocks` is one of its sequences as
:class:`~se23gen.bench.paired.Replay` is one of ours: ``block(n)`` gives the times (us)
of the next ``n`` solves, wrapping.  Every wait has a time limit: a server that does not
answer in time is killed and its pairing reported skipped, with the reason.
"""

from __future__ import annotations

import json
import os
import selectors
import signal
import subprocess
from pathlib import Path

import numpy as np

from se23gen.exceptions import Se23genError

#: The wait for the server's build and ``ready`` line, and for each answer (seconds).
READY_TIMEOUT_S = 600.0
ANSWER_TIMEOUT_S = 120.0
#: The wait for a server asked to quit before its session is killed (seconds).
QUIT_TIMEOUT_S = 10.0


class PeerServer:
    """``python acados_peer.py --input IN --serve ...`` in its own session, its stderr
    in ``log``; :meth:`block` sends one request, :meth:`close` ends it (a context
    manager).  Raises Se23genError, naming the reason, when it fails or times out."""

    def __init__(self, cmd: list, log: Path, cwd: Path, env: dict | None = None,
                 ready_timeout_s: float = READY_TIMEOUT_S,
                 answer_timeout_s: float = ANSWER_TIMEOUT_S) -> None:  # fmt: skip
        self.log = Path(log)
        self.answer_timeout_s = float(answer_timeout_s)
        self._buf = b""
        self._err = open(self.log, "ab")  # noqa: SIM115 - closed by close()
        self.proc = subprocess.Popen(
            [str(c) for c in cmd],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._err,
            cwd=cwd,
            env=env,
            start_new_session=True,
        )
        self._sel = selectors.DefaultSelector()
        self._sel.register(self.proc.stdout, selectors.EVENT_READ)
        try:
            line = self._readline(ready_timeout_s)
            if line != "ready":
                raise Se23genError(f"peer server: expected 'ready', got {line!r}")
        except Se23genError:
            self.close()
            raise

    def _readline(self, timeout_s: float) -> str:
        fd = self.proc.stdout.fileno()
        while b"\n" not in self._buf:
            if not self._sel.select(timeout_s):
                self._kill()  # it answers nothing: a quit would not be read either
                raise Se23genError(f"peer server: no answer in {timeout_s:g} s (log {self.log})")
            chunk = os.read(fd, 65536)
            if not chunk:
                rc = self.proc.wait()
                raise Se23genError(f"peer server exited ({rc}) early (log {self.log})")
            self._buf += chunk
        line, self._buf = self._buf.split(b"\n", 1)
        return line.decode().strip()

    def _kill(self) -> None:
        """SIGKILL to its whole session (the build's compilers too), then reap it."""
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.proc.wait()

    def block(self, sequence: str, start: int, count: int) -> tuple[np.ndarray, np.ndarray]:
        """(time_us, status) of ``count`` solves of ``sequence`` from ``start`` on."""
        try:
            self.proc.stdin.write(f"block {sequence} {int(start)} {int(count)}\n".encode())
            self.proc.stdin.flush()
        except OSError as exc:
            raise Se23genError(f"peer server: cannot send a request: {exc}") from exc
        ans = json.loads(self._readline(self.answer_timeout_s))
        if "error" in ans:
            raise Se23genError(f"peer server: {ans['error']}")
        return np.asarray(ans["time_us"], float), np.asarray(ans["status"], np.int64)

    def close(self) -> None:
        """Ask it to quit; kill its session if it does not within ``QUIT_TIMEOUT_S``."""
        if self.proc.poll() is None:
            try:
                self.proc.stdin.write(b"quit\n")
                self.proc.stdin.flush()
            except OSError:
                pass  # it closed its stdin: the wait below decides
            try:
                self.proc.wait(timeout=QUIT_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self._kill()
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        self._sel.close()
        self.proc.stdout.close()
        self._err.close()

    def __enter__(self) -> PeerServer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class PeerBlocks:
    """One sequence of a :class:`PeerServer` (``length`` QPs), replayed in order,
    wrapping, as :class:`~se23gen.bench.paired.Replay` replays ours."""

    def __init__(self, server: PeerServer, sequence: str, length: int) -> None:
        self.server, self.sequence, self.length = server, sequence, int(length)
        self.next = 0
        self.failures = 0  # solves whose status was not 0

    def block(self, n: int) -> np.ndarray:
        t, status = self.server.block(self.sequence, self.next, n)
        self.failures += int(np.count_nonzero(status))
        self.next = (self.next + n) % self.length
        return t
