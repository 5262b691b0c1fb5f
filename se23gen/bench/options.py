"""What ``se23gen bench`` runs (:class:`BenchOptions`), its tolerances, paths and progress log.

The tolerances are the definition of a wrong answer used by every row (see
:mod:`se23gen.bench.scoring`); the budgets and counts are the CLI's flags
(``se23gen bench --help``).
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from se23gen.exceptions import Se23genError

#: max |U - U*| / (ub - lb) above this is a wrong answer.
ERR_TOL = 1e-6
#: a bound exceeded by more than this fraction of its range is a wrong answer.
BOUND_TOL = 1e-9
#: rows that stop at the budget still do at least this many steps.
MIN_STEPS = 100
#: the condensed QPs of one (config, N) are kept in memory (K (4N)^2 doubles of H):
#: a horizon records at most this many bytes' worth of steps (N = 50: 5033 steps,
#: N = 100: 1258), and at least MIN_STEPS.
QP_MEMORY_BYTES = int(1.5 * 2**30)


def steps_at(steps: int, N: int) -> int:
    """The closed-loop steps recorded at horizon N: ``steps``, capped by QP_MEMORY_BYTES."""
    n = 4 * N
    return max(min(int(steps), QP_MEMORY_BYTES // (8 * n * n)), MIN_STEPS)


#: the repository checkout (``.bench/`` lives there; ``se23gen sim`` runs there).
ROOT = Path(__file__).resolve().parents[2]
DEFAULT_WORK = ROOT / ".bench"


_T0 = time.perf_counter()


def log(msg: str) -> None:
    """One progress line on stderr, stamped with the seconds since the bench started."""
    print(f"bench [{time.perf_counter() - _T0:6.0f} s]: {msg}", file=sys.stderr, flush=True)


@dataclass
class BenchOptions:
    """What ``se23gen bench`` runs (the CLI's flags; see :mod:`se23gen.bench`)."""

    steps: int = 10000
    horizons: tuple = (10, 20, 50, 100)
    configs: tuple = ("mpc",)
    skip_peers: bool = False
    row_budget_s: float = 10.0
    reference_budget_s: float = 30.0
    active_qps: int = 2000
    #: closed-loop steps of the state-row problem (se23gen.bench.state_rows; 0 = skip it)
    state_steps: int = 1000
    #: closed-loop steps of the rate-lag problem (se23gen.bench.rate_lag; 0 = skip it)
    lag_steps: int = 2000
    #: interleaved block pairs of the paired growth of ocp_riccati and of its paired
    #: ratio against acados_best (se23gen.bench.paired; 0 = skip them and the whole
    #: step's paired runs against acados_best)
    paired_rounds: int = 100
    #: replays of the whole step's recording per section (se23gen.bench.steps.StepReplays:
    #: a row's time of a step is its median over them)
    step_replays: int = 3
    peer_install_timeout_s: float = 600.0
    peer_run_timeout_s: float = 900.0
    realtime_duration_s: float = 30.0
    sim_duration_s: float = 10.0
    seed: int = 0
    workers: int = 2
    work: Path = DEFAULT_WORK

    def __post_init__(self) -> None:
        from se23gen import codegen

        if isinstance(self.steps, bool) or not isinstance(self.steps, int) or self.steps < 10:
            raise Se23genError(f"--steps = {self.steps!r} is invalid: allowed an integer >= 10")
        hs = tuple(self.horizons)
        if not hs or any(
            isinstance(h, bool) or not isinstance(h, int) or not 1 <= h <= 200 for h in hs
        ):
            raise Se23genError(f"--horizons = {hs!r} is invalid: allowed integers in [1, 200]")
        self.horizons = hs
        known = [p.stem for p in codegen.packaged_configs()]
        cs = tuple(self.configs)
        bad = [c for c in cs if c not in known]
        if not cs or bad:
            raise Se23genError(
                f"--configs = {','.join(cs)!r} is invalid: allowed packaged configs "
                f"({', '.join(known)})"
            )
        self.configs = cs
        for name in (
            "row_budget_s",
            "reference_budget_s",
            "peer_install_timeout_s",
            "peer_run_timeout_s",
        ):
            self._nonnegative_seconds(name, "0 = no limit")
        for name in ("realtime_duration_s", "sim_duration_s"):
            self._nonnegative_seconds(name, "0 = skip")
        aq = self.active_qps
        if isinstance(aq, bool) or not isinstance(aq, int) or aq < 0:
            raise Se23genError(f"--active-qps = {aq!r} is invalid: allowed an integer >= 0")
        ss = self.state_steps
        if isinstance(ss, bool) or not isinstance(ss, int) or (ss != 0 and ss < 10):
            raise Se23genError(
                f"--state-steps = {ss!r} is invalid: allowed 0 (skip) or an integer >= 10"
            )
        ls = self.lag_steps
        if isinstance(ls, bool) or not isinstance(ls, int) or (ls != 0 and ls < 10):
            raise Se23genError(
                f"--lag-steps = {ls!r} is invalid: allowed 0 (skip) or an integer >= 10"
            )
        pr = self.paired_rounds
        if isinstance(pr, bool) or not isinstance(pr, int) or not 0 <= pr <= 100000:
            raise Se23genError(
                f"--paired-rounds = {pr!r} is invalid: allowed 0 (skip) or an integer in "
                f"[1, 100000]"
            )
        sr = self.step_replays
        if isinstance(sr, bool) or not isinstance(sr, int) or not 1 <= sr <= 101:
            raise Se23genError(
                f"--step-replays = {sr!r} is invalid: allowed an integer in [1, 101]"
            )
        if not isinstance(self.workers, int) or self.workers < 1:
            raise Se23genError(f"workers = {self.workers!r} is invalid: allowed an integer >= 1")
        self.work = Path(self.work)

    def _nonnegative_seconds(self, name: str, zero_means: str) -> None:
        v = float(getattr(self, name))
        if not (math.isfinite(v) and v >= 0):
            raise Se23genError(f"{name} = {v!r} is invalid: allowed >= 0 s ({zero_means})")
        setattr(self, name, v)
