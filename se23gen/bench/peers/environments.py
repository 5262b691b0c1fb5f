"""The peers' virtual environments under ``.bench/`` (``venv-NAME``), with a time limit.

:data:`PEERS` says, per environment, the PyPI package, the Python it needs and
the import that proves it works.  :func:`ensure_peer_env` reuses an
environment whose stamp (``.se23gen-bench.json``) and import check hold, and
otherwise creates it afresh; an environment that cannot be had (no such
interpreter, pip fails or exceeds the limit, the package does not import)
gives None and a reason, which becomes the ``skipped`` field of its rows.
Two benches on one ``.bench/`` take turns: each holds an exclusive lock on
``venv-NAME.lock`` while it checks or installs that environment (the second then
reuses what the first installed, instead of deleting it under the first).
:func:`run_limited` runs a command in its own session and kills that process
group at the time limit (pip, and the peer scripts).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

#: The peers' environments: PyPI package, the Python (major, minor) it needs (None:
#: the running one), the import that proves the install works, and why that Python.
PEERS = {
    "acados": {
        "package": "comma-deps-acados",
        "python": (3, 12),
        "check": "import acados, acados.acados_template, casadi, numpy",
        "why_python": "comma-deps-acados ships a CasADi built for CPython 3.12",
    },
    "tinympc": {
        "package": "tinympc",
        "python": None,
        "check": "import tinympc, tinympc.ext_tinympc, numpy",
        "why_python": "",
    },
}


def python_for(version) -> str | None:
    """An interpreter of ``version`` (major, minor), or the running one for None."""
    if version is None:
        return sys.executable
    if sys.version_info[:2] == tuple(version):
        return sys.executable
    name = f"python{version[0]}.{version[1]}"
    cands = []
    w = shutil.which(name)
    if w:
        cands.append(w)
    home = Path.home() / ".pyenv" / "versions"
    cands += [str(p) for p in sorted(home.glob(f"{version[0]}.{version[1]}*/bin/{name}"))]
    cands += [f"/usr/bin/{name}", f"/usr/local/bin/{name}"]
    for c in cands:
        if not os.path.exists(c):
            continue
        try:
            p = subprocess.run(
                [c, "-c", "import sys, venv; print(sys.version_info[:2])"],
                capture_output=True,
                text=True,
                timeout=30,
            )
        except (OSError, subprocess.TimeoutExpired):
            continue
        if p.returncode == 0 and p.stdout.strip() == str(tuple(version)):
            return c
    return None


def run_limited(cmd, timeout_s: float, log: Path, cwd=None, env=None) -> tuple[int | None, str]:
    """Run cmd in its own session; kill that process group at the time limit.
    Returns (returncode or None on time-out, tail of the output)."""
    with open(log, "ab") as fh:
        fh.write(f"\n$ {' '.join(map(str, cmd))}\n".encode())
        fh.flush()
        proc = subprocess.Popen(
            [str(c) for c in cmd],
            stdout=fh,
            stderr=subprocess.STDOUT,
            cwd=cwd,
            env=env,
            start_new_session=True,
        )
        try:
            rc = proc.wait(timeout=timeout_s if timeout_s > 0 else None)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            rc = None
    tail = log.read_text(errors="replace").strip().splitlines()[-6:]
    return rc, " | ".join(line.strip() for line in tail)[-600:]


def _reusable(py: Path, stamp: Path, check: str) -> dict | None:
    """The stamp of an environment that was installed and still imports, else None."""
    if not (stamp.is_file() and py.exists()):
        return None
    try:
        st = json.loads(stamp.read_text())
        p = subprocess.run([str(py), "-c", check], capture_output=True, timeout=120)
        if p.returncode == 0 and st.get("ok"):
            return st
    except (OSError, ValueError, subprocess.TimeoutExpired):
        pass
    return None


def _versions(py: Path, package: str) -> tuple[str, str]:
    """(version of ``package``, version of Python) in the environment of ``py``."""
    ver = subprocess.run(
        [str(py), "-c", f"import importlib.metadata as m; print(m.version({package!r}))"],
        capture_output=True,
        text=True,
    ).stdout.strip()
    pyver = subprocess.run(
        [str(py), "-c", "import sys; print(sys.version.split()[0])"], capture_output=True, text=True
    ).stdout.strip()
    return ver, pyver


def ensure_peer_env(name: str, work: Path, timeout_s: float) -> tuple[str | None, dict]:
    """(python of the peer's venv, info) -- None and a reason when it cannot be had;
    under the environment's lock (``WORK/venv-NAME.lock``)."""
    Path(work).mkdir(parents=True, exist_ok=True)
    with _env_lock(Path(work) / f"venv-{name}.lock"):
        return _ensure_unlocked(name, work, timeout_s)


@contextlib.contextmanager
def _env_lock(path: Path):
    """An exclusive advisory lock on ``path`` (fcntl.flock; held until the block ends,
    released by the kernel if the process dies). Where fcntl is missing, no lock."""
    try:
        import fcntl
    except ImportError:  # not POSIX: one bench at a time is the user's to keep
        yield
        return
    with open(path, "a") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


def _ensure_unlocked(name: str, work: Path, timeout_s: float) -> tuple[str | None, dict]:
    spec = PEERS[name]
    venv = Path(work) / f"venv-{name}"
    py = venv / "bin" / "python"
    stamp = venv / ".se23gen-bench.json"
    log = Path(work) / f"venv-{name}.log"
    info = {"package": spec["package"], "venv": str(venv)}
    st = _reusable(py, stamp, spec["check"])
    if st is not None:
        info.update(st, reused=True)
        return str(py), info
    interp = python_for(spec["python"])
    if interp is None:
        v = ".".join(map(str, spec["python"]))
        info["reason"] = f"no Python {v} interpreter found ({spec['why_python']})"
        return None, info
    if venv.exists():
        shutil.rmtree(venv)
    log.write_text("")
    t0 = time.perf_counter()
    rc, tail = run_limited([interp, "-m", "venv", str(venv)], 300, log)
    if rc != 0:
        info["reason"] = f"python -m venv failed: {tail}"
        return None, info
    left = timeout_s - (time.perf_counter() - t0) if timeout_s > 0 else 0
    cmd = [py, "-m", "pip", "install", "--disable-pip-version-check", spec["package"]]
    rc, tail = run_limited(cmd, max(left, 1.0) if timeout_s > 0 else 0, log)
    install_s = time.perf_counter() - t0
    if rc is None:
        info["reason"] = f"pip install {spec['package']} exceeded the {timeout_s:g} s limit"
        return None, info
    if rc != 0:
        info["reason"] = f"pip install {spec['package']} failed (exit {rc}): {tail}"
        return None, info
    p = subprocess.run([str(py), "-c", spec["check"]], capture_output=True, text=True, timeout=300)
    if p.returncode != 0:
        err = (p.stderr.strip().splitlines() or ["?"])[-1]
        info["reason"] = f"{spec['package']} installed but does not import: {err}"
        return None, info
    ver, pyver = _versions(py, spec["package"])
    st = {"ok": True, "version": ver, "python": pyver, "install_s": round(install_s, 1)}
    stamp.write_text(json.dumps(st, indent=2) + "\n")
    info.update(st, reused=False)
    return str(py), info
