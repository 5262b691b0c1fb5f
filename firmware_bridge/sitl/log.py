"""The SITL's ground-truth log: one CSV row per plant step and an events file.

``log=FILE`` (``se23gen sitl --log FILE``): ``FILE`` is CSV with the columns of
:data:`TruthLog.COLS` (``t_mono, t_sim, armed, custom_mode, landed, failsafe,
p(3), v(3), R(9), w(3), f, w_cmd(3), f_ext(3), setpoint_age``: the true state
after the step, the input the plant received, the external force (gust) on it,
the age of the latest setpoint or -1) and ``FILE.events.jsonl`` one JSON
object per event (mode changes, arming, failsafes, first / last setpoints).
Buffered: rows are written 256 at a time (about twice a second); a write
error loses rows, never stops the vehicle.
"""

from __future__ import annotations

import json
from pathlib import Path

__all__ = ["TruthLog"]


class TruthLog:
    """Ground truth CSV + events JSONL (module docstring); ``path=None`` logs nothing."""

    COLS = (
        ["t_mono", "t_sim", "armed", "custom_mode", "landed", "failsafe"]
        + ["px", "py", "pz", "vx", "vy", "vz"]
        + [f"R{i}{j}" for i in range(3) for j in range(3)]
        + ["wx", "wy", "wz", "f", "wcx", "wcy", "wcz", "fex", "fey", "fez", "sp_age"]
    )

    def __init__(self, path: str | None) -> None:
        self.path = path
        self.rows: list[str] = []
        self.fh = None
        self.efh = None
        if path:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            self.fh = open(path, "w", buffering=1 << 16)  # noqa: SIM115
            self.fh.write(",".join(self.COLS) + "\n")
            self.efh = open(str(path) + ".events.jsonl", "w", buffering=1)  # noqa: SIM115

    def row(self, values) -> None:
        if self.fh is not None:
            self.rows.append(",".join(f"{v:.9g}" for v in values))
            if len(self.rows) >= 256:
                self.flush()

    def event(self, ev: dict) -> None:
        if self.efh is not None:
            try:
                self.efh.write(json.dumps(ev) + "\n")
            except (OSError, TypeError, ValueError):
                pass

    def flush(self) -> None:
        if self.fh is not None and self.rows:
            try:
                self.fh.write("\n".join(self.rows) + "\n")
                self.fh.flush()
            except OSError:
                pass
            self.rows.clear()

    def close(self) -> None:
        self.flush()
        for f in (self.fh, self.efh):
            if f is not None:
                try:
                    f.close()
                except OSError:
                    pass
        self.fh = self.efh = None
