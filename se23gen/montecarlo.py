"""Cohen-style Monte-Carlo robustness campaigns over seeded simulator runs.

Each run draws, from its own seed, a perturbed ``paper`` scenario
(``se23gen.sim.scenarios.montecarlo_sample``: initial errors up to 1 m and 90
degrees with yaw, mass +-10 %, drag +-50 %, estimation noise) and flies the
controller under test on the circle for 15 s by default.  A run *converged*
when it did not diverge and its steady-state (last third) position error is
below 5 cm and attitude error below 2 degrees.

``scenario`` names another base.  One with constraints (``aggressive``, flown on
``circle-fast`` by the CLI's default) draws only starts inside its geofence (the
run's, derived from the reference: ``montecarlo_sample(fence=, start=)``), and the
summary adds the diverged runs, the runs that left the geofence (at all, and by
more than ``FENCE_EXIT_M`` = 5 cm), the worst geofence excess and the runs past the
tilt limit and their worst excess over the campaign (:data:`CONSTRAINT_SUMMARY`).

Runs are independent tasks: by default they go to a process pool using every
core, with a progress bar on stderr; ``scheduler=ADDRESS`` sends the same
tasks to a Dask distributed cluster (``"local"`` starts a local one).  Results
are identical either way, since each task depends only on its seed.
"""

from __future__ import annotations

import concurrent.futures as cf
import os
import sys
import time
from dataclasses import dataclass

import numpy as np

from se23gen.exceptions import ConfigError

CONVERGED_POS_M = 0.05
CONVERGED_ATT_DEG = 2.0
#: A geofence exit past this (m) is counted apart (the issue's target: none past 5 cm).
FENCE_EXIT_M = 0.05
#: Summary keys of a campaign whose scenario has constraints.
CONSTRAINT_SUMMARY = (
    "diverged_runs",
    "fence_exit_runs",
    "fence_exit_past_5cm_runs",
    "fence_violation_worst_m_max",
    "tilt_exit_runs",
    "tilt_violation_worst_deg_max",
)


@dataclass(frozen=True)
class RunSpec:
    controller: str
    seed: int
    duration: float = 15.0
    trajectory: str = "circle"
    backend: str = "python"
    scenario: str = "paper"


def _draw(spec: RunSpec, rng: np.random.Generator):
    """The run's scenario: a draw around the named base (starts inside its geofence)."""
    from se23gen import reference
    from se23gen.sim import scenarios

    base = scenarios.make(spec.scenario)
    if base.constraints is None:
        return scenarios.montecarlo_sample(rng, base=base)
    ref = reference.named(spec.trajectory, base.controller_params, spec.duration)
    n = max(1, int(round(spec.duration / base.dt)))
    fence = base.constraints.derive(ref, n * base.dt, base.dt)
    return scenarios.montecarlo_sample(rng, base=base, fence=fence, start=ref.sample(0.0).p)


def run_one(spec: RunSpec) -> dict:
    """One seeded Monte-Carlo run; a top-level function so that it pickles."""
    from se23gen.runs import run_named

    rng = np.random.default_rng(spec.seed)
    scenario = _draw(spec, rng)
    metrics = run_named(
        controller=spec.controller,
        trajectory=spec.trajectory,
        scenario=scenario,
        duration=spec.duration,
        seed=spec.seed,
        backend=spec.backend,
    ).metrics()
    metrics["seed"] = spec.seed
    metrics["converged"] = bool(
        not metrics["diverged"]
        and metrics["pos_err_ss_m"] < CONVERGED_POS_M
        and metrics["att_err_ss_deg"] < CONVERGED_ATT_DEG
    )
    return metrics


class _Progress:
    """A plain progress bar on stderr (no dependency); silent when not a TTY unless forced."""

    def __init__(self, total: int, label: str, stream=sys.stderr, enabled: bool | None = None):
        self.total, self.done, self.label, self.stream = total, 0, label, stream
        self.enabled = stream.isatty() if enabled is None else enabled
        self.t0 = time.monotonic()

    def update(self, n: int = 1) -> None:
        self.done += n
        if not self.enabled:
            return
        frac = self.done / max(1, self.total)
        bar = "#" * int(30 * frac)
        elapsed = time.monotonic() - self.t0
        eta = elapsed / max(frac, 1e-9) - elapsed
        self.stream.write(
            f"\r{self.label} [{bar:<30}] {self.done}/{self.total} "
            f"{elapsed:6.1f}s elapsed, ~{eta:5.0f}s left"
        )
        if self.done >= self.total:
            self.stream.write("\n")
        self.stream.flush()


def summarise(records: list[dict]) -> dict:
    """Campaign summary: runs, converged, success_rate, ss position error p50 / p95."""
    ss = np.array([r["pos_err_ss_m"] for r in records], dtype=float)
    finite = ss[np.isfinite(ss)]
    conv = sum(1 for r in records if r["converged"])
    return {
        "runs": len(records),
        "converged": conv,
        "success_rate": conv / len(records) if records else float("nan"),
        "pos_err_ss_m_p50": float(np.percentile(finite, 50)) if finite.size else float("nan"),
        "pos_err_ss_m_p95": float(np.percentile(finite, 95)) if finite.size else float("nan"),
    } | _constraint_summary(records)


def _constraint_summary(records: list[dict]) -> dict:
    """CONSTRAINT_SUMMARY of records with violation metrics ({} without)."""
    if not records or "fence_violation_worst_m" not in records[0]:
        return {}
    fence = np.array([r["fence_violation_worst_m"] for r in records], dtype=float)
    tilt = np.array([r["tilt_violation_worst_deg"] for r in records], dtype=float)
    return {
        "diverged_runs": sum(1 for r in records if r["diverged"]),
        "fence_exit_runs": int(np.count_nonzero(fence > 0.0)),
        "fence_exit_past_5cm_runs": int(np.count_nonzero(fence > FENCE_EXIT_M)),
        "fence_violation_worst_m_max": float(np.max(fence)),
        "tilt_exit_runs": int(np.count_nonzero(tilt > 0.0)),
        "tilt_violation_worst_deg_max": float(np.max(tilt)),
    }


#: Length of one Monte-Carlo run (s): ``campaign`` and the CLI's montecarlo default.
DEFAULT_DURATION = 15.0


def campaign(
    controller: str,
    runs: int,
    *,
    seed: int = 0,
    duration: float = DEFAULT_DURATION,
    trajectory: str = "circle",
    backend: str = "python",
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool | None = None,
    scenario: str = "paper",
) -> dict:
    """Run ``runs`` seeded runs (seeds seed .. seed + runs - 1) and summarise them."""
    from se23gen import validate
    from se23gen.sim import scenarios

    validate.integer("montecarlo.runs", runs, 1)
    validate.positive("montecarlo.duration", duration, unit="s")
    validate.one_of("montecarlo.scenario", scenario, scenarios.SCENARIOS)
    specs = [
        RunSpec(controller, seed + i, duration, trajectory, backend, scenario) for i in range(runs)
    ]
    bar = _Progress(runs, f"montecarlo {controller}", enabled=progress)
    records: list[dict] = []
    if scheduler is not None:
        records = _run_dask(specs, scheduler, bar)
    else:
        n = workers or os.cpu_count() or 1
        if n == 1:
            for s in specs:
                records.append(run_one(s))
                bar.update()
        else:
            with cf.ProcessPoolExecutor(max_workers=n) as pool:
                futures = [pool.submit(run_one, s) for s in specs]
                for fut in cf.as_completed(futures):
                    records.append(fut.result())
                    bar.update()
    records.sort(key=lambda r: r["seed"])
    return summarise(records) | {"controller": controller, "records": records}


def _run_dask(specs: list[RunSpec], scheduler: str, bar: _Progress) -> list[dict]:
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ConfigError(
            "montecarlo.scheduler",
            "a Dask scheduler address; needs the 'cluster' extra (pip install 'se23gen[cluster]')",
            scheduler,
        ) from exc
    cluster = None
    if scheduler == "local":
        cluster = LocalCluster(
            n_workers=os.cpu_count() or 1,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
        )
        client = Client(cluster)
    else:
        client = Client(scheduler, timeout=30)
    try:
        futures = client.map(run_one, specs, pure=False)
        out = []
        for fut in as_completed(futures):
            out.append(fut.result())
            bar.update()
        return out
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
