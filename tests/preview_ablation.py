"""What the preview MPC's edge is made of (README, "Preview MPC": where it wins and why).

    .venv/bin/python tests/preview_ablation.py [--duration 30] [--seed 0]
                                               [--only aggressive|realistic|paper]

Not a test (no ``test_`` prefix).  Flies, 30 s each, seed 0, on ``aggressive``
(``circle-fast``, ``lemniscate-fast``), ``realistic`` and ``paper`` (``circle``), the variants
that take one ingredient of ``mpc-preview`` away or give one to ``mpc``:

* ``mpc-preview`` (generated/mpc-preview, C) and ``mpc`` (generated/mpc, C): as packaged;
* ``mpc-preview, model_drag = false``: the packaged config with the drag model off,
  generated into a temporary folder (C; drag-free reference);
* ``mpc, model_drag``: the 20 ms ``mpc`` with the drag model (Python twin, drag-aware
  reference), also with ``mpc-preview``'s faster integral (c1 = PREVIEW_C1: all it has
  but the horizon), and each half of the drag model alone: the drag-aware reference with the drag-free model,
  the drag model with the drag-free reference;
* ``mpc, rate_lag (tau = 30 ms)`` and ``lqr, rate_lag (tau = 30 ms)``: the body-rate
  loop in the model with the plant's 30 ms time constant (the controller's params get
  ``rate_time_constant = 0.030``; Python; the measured rates fed in; the rate errors
  weighted by ``lqr.RATE_LAG_Q``), beside ``lqr``.

Prints position RMS / steady state / max and steady attitude error per run.  Every
number is a tracking error, not a time: runs may share the machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

from se23gen import codegen, reference, runtime
from se23gen.controllers import make_controller
from se23gen.controllers.lqr import RATE_LAG_Q
from se23gen.controllers.mpc_config import DEFAULT_MPC_Q, PREVIEW_C1
from se23gen.sim import runner, scenarios

TRAJECTORIES = {
    "aggressive": ("circle-fast", "lemniscate-fast"),
    "realistic": ("circle",),
    "paper": ("circle",),
}
RATE_LOOP_S = 0.030  # the realistic / aggressive plant's rate_time_constant


def fly(ctrl, scenario: str, trajectory: str, duration: float, seed: int, drag_aware: bool):
    sc = scenarios.make(scenario)
    params = sc.controller_params
    ref = reference.named(trajectory, params, duration, drag_aware=drag_aware)
    constraints = None
    if sc.constraints is not None:  # derived from the drag-free reference, as runs.run_named
        n = max(1, int(round(duration / sc.dt)))
        free = reference.named(trajectory, params, duration)
        constraints = sc.constraints.derive(free, n * sc.dt, sc.dt)
    hover = None
    if sc.hover_start_s > 0:
        s0 = ref.sample(ref.start)
        href = reference.hover(position=tuple(s0.p), yaw=float(s0.psi), params=params)
        hover = make_controller("pid", href, params, dt=sc.dt)
    res = runner.simulate(
        ctrl, ref, sc, duration, seed, hover, trajectory=trajectory, constraints=constraints
    )
    return res.metrics()


def variants(scenario: str, trajectory: str, duration: float, nodrag_dir: Path):
    """(label, controller factory, drag-aware reference?)"""
    sc = scenarios.make(scenario)
    P, dt = sc.controller_params, sc.dt
    lagged = P.replace(rate_time_constant=RATE_LOOP_S)

    def py(name, params, drag, **kw):
        ref = reference.named(trajectory, params, duration, drag_aware=drag)
        return make_controller(name, ref, params, dt=dt, duration=duration, **kw)

    yield "mpc-preview (C)", lambda: runtime.CMPC("mpc-preview", params=P, dt=dt), True
    yield (
        "mpc-preview, model_drag = false (C)",
        (lambda: runtime.CMPC(directory=nodrag_dir, params=P, dt=dt)),
        False,
    )
    yield "mpc (C)", lambda: runtime.CMPC("mpc", params=P, dt=dt), False
    yield "mpc, model_drag (Python)", lambda: py("mpc", P, True, model_drag=True), True
    yield (  # everything mpc-preview has but the horizon
        f"mpc, model_drag, c1 = {PREVIEW_C1:g} (Python)",
        (lambda: py("mpc", P, True, model_drag=True, c1=PREVIEW_C1)),
        True,
    )
    # the two halves of "model_drag + drag-aware reference", each alone
    yield "mpc, drag-aware reference only (Python)", lambda: py("mpc", P, True), True
    yield (
        "mpc, model_drag, drag-free ref (Python)",
        (lambda: py("mpc", P, False, model_drag=True)),
        False,
    )
    q_lag = DEFAULT_MPC_Q + RATE_LAG_Q  # the rate errors weighted as the LQR weighs them
    yield (
        "mpc, rate_lag tau 30 ms (Python)",
        (lambda: py("mpc", lagged, False, rate_lag=True, Q=q_lag)),
        False,
    )
    yield "lqr (Python)", lambda: py("lqr", P, False), False
    yield "lqr, rate_lag tau 30 ms (Python)", lambda: py("lqr", lagged, False, rate_lag=True), False


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", choices=sorted(TRAJECTORIES), default=None)
    args = ap.parse_args()
    cfg = codegen.load_config(codegen.CONFIG_DIR / "mpc-preview.toml")
    cfg = dataclasses.replace(cfg, name="nodrag", mpc=cfg.mpc.replace(model_drag=False))
    print(f"{'scenario':<11} {'trajectory':<16} {'variant':<38} {'RMS mm':>8} {'ss mm':>7} "
          f"{'max mm':>7} {'att ss':>7} diverged")  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="se23-ablation-") as tmp:
        nodrag = Path(tmp) / "mpc-preview-nodrag"
        codegen.generate(cfg, nodrag)
        for scenario, trajectories in TRAJECTORIES.items():
            if args.only not in (None, scenario):
                continue
            for trajectory in trajectories:
                for label, make, drag_aware in variants(
                    scenario, trajectory, args.duration, nodrag
                ):
                    m = fly(make(), scenario, trajectory, args.duration, args.seed, drag_aware)
                    print(
                        f"{scenario:<11} {trajectory:<16} {label:<38} "
                        f"{m['pos_err_rms_m'] * 1e3:8.1f} {m['pos_err_ss_m'] * 1e3:7.1f} "
                        f"{m['pos_err_max_m'] * 1e3:7.1f} {m['att_err_ss_deg']:7.2f} "
                        f"{m['diverged']}",
                        flush=True,
                    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
