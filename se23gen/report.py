"""Figures and the markdown report of a comparison, as in the paper's Section V.

Figures (PNG, matplotlib's non-interactive Agg backend):

* ``traj3d_<controller>.png``: 3-D trajectory against the reference (Figs. 3, 4);
* ``xyz_<controller>.png``: x, y, z against time with the reference (Figs. 5-7);
* ``errors_<controller>.png``: |dp|, |dv|, |dtheta| against time;
* ``errors_all.png``: every controller's error norms on one figure;
* with constraints: the geofence drawn into the 3-D figure, and
  ``constraints_<controller>.png``: the distance outside the geofence and the
  tilt against the tilt limit over time.

The report is a markdown table of the per-run metrics with the figures linked.
Every number in it comes from the JSON the same command writes.  Runs with
constraints (a scenario's geofence and tilt limit) add the trajectory and the
violation columns (:data:`CONSTRAINT_TABLE_FIELDS`); the table of runs without is
:data:`TABLE_FIELDS` exactly.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

TABLE_FIELDS = [
    ("controller", "controller", "{}"),
    ("diverged", "diverged", "{}"),
    ("pos_err_rms_m", "pos RMS [m]", "{:.4f}"),
    ("pos_err_ss_m", "pos ss [m]", "{:.4f}"),
    ("pos_err_max_m", "pos max [m]", "{:.4f}"),
    ("vel_err_ss_mps", "vel ss [m/s]", "{:.4f}"),
    ("att_err_ss_deg", "att ss [deg]", "{:.3f}"),
    ("solve_time_us_median", "solve med [us]", "{:.1f}"),
    ("solve_time_us_p99", "solve p99 [us]", "{:.1f}"),
    ("bound_violations", "bound viol.", "{}"),
]
#: The violation columns of runs with constraints (se23gen.sim.constraints.VIOLATION_FIELDS).
CONSTRAINT_TABLE_FIELDS = [
    ("fence_violation_samples", "fence n", "{}"),
    ("fence_violation_worst_m", "fence worst [m]", "{:.4f}"),
    ("fence_violation_time_s", "fence out [s]", "{:.3f}"),
    ("fence_violation_time_pct", "fence out [%]", "{:.2f}"),
    ("tilt_violation_samples", "tilt n", "{}"),
    ("tilt_violation_worst_deg", "tilt worst [deg]", "{:.2f}"),
    ("tilt_violation_time_s", "tilt out [s]", "{:.3f}"),
    ("tilt_violation_time_pct", "tilt out [%]", "{:.2f}"),
]


def table_fields(runs: list[dict]) -> list:
    """The columns of a table of ``runs``: TABLE_FIELDS, and with constraints the
    trajectory (after the controller) and CONSTRAINT_TABLE_FIELDS."""
    if not any("fence_violation_samples" in r for r in runs):
        return TABLE_FIELDS
    return [TABLE_FIELDS[0], ("trajectory", "trajectory", "{}"), *TABLE_FIELDS[1:]] + list(
        CONSTRAINT_TABLE_FIELDS
    )


@dataclass(frozen=True)
class Trace:
    """What the figures need of one run: ground truth against the reference."""

    controller: str
    t: np.ndarray  # (n,)
    p: np.ndarray  # (n, 3) true position
    p_ref: np.ndarray  # (n, 3)
    pos_err: np.ndarray  # (n,) |p - p_r|
    vel_err: np.ndarray  # (n,) |v - v_r|
    att_err_deg: np.ndarray  # (n,) angle of R^T R_r
    tilt_deg: np.ndarray | None = None  # (n,) tilt of the vehicle, with constraints
    constraints: object = None  # the run's se23gen.sim.constraints.Constraints, or None


def pyplot():
    """matplotlib.pyplot on the non-interactive Agg backend (imported on first use)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def format_cell(value, spec: str) -> str:
    """One table cell: ``spec.format(value)``, "n/a" for a non-finite float."""
    if isinstance(value, float) and not np.isfinite(value):
        return "n/a"
    return spec.format(value)


def markdown_table(runs: list[dict]) -> str:
    fields = table_fields(runs)
    head = "| " + " | ".join(label for _, label, _ in fields) + " |"
    sep = "|" + "|".join("---" for _ in fields) + "|"
    rows = [
        "| " + " | ".join(format_cell(r.get(k, float("nan")), spec) for k, _, spec in fields) + " |"
        for r in runs
    ]
    return "\n".join([head, sep, *rows])


def plot_run(trace: Trace, out_dir: Path) -> list[Path]:
    plt = pyplot()
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    name = trace.controller

    fig = plt.figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="3d")
    ax.plot(*trace.p_ref.T, "k--", lw=1, label="reference")
    ax.plot(*trace.p.T, lw=1.2, label=name)
    fence_z = []
    if trace.constraints is not None:
        fence_z = _draw_box(ax, trace.constraints)
    # At least 0.5 m of height on the axis: a planar circle otherwise autoscales to
    # micrometres and draws the reference far below the flown path.
    z = np.concatenate([trace.p[:, 2], trace.p_ref[:, 2], fence_z])
    z = z[np.isfinite(z)]
    if z.size:
        mid, half = 0.5 * (z.min() + z.max()), max(0.25, 0.5 * (z.max() - z.min()))
        ax.set_zlim(mid - half, mid + half)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title(f"{name}: 3-D trajectory")
    ax.legend(loc="upper left")
    paths.append(out_dir / f"traj3d_{name}.png")
    fig.savefig(paths[-1], dpi=110, bbox_inches="tight")
    plt.close(fig)

    fig, axes = plt.subplots(3, 1, figsize=(7, 6), sharex=True)
    for i, (ax, lab) in enumerate(zip(axes, "xyz")):
        ax.plot(trace.t, trace.p_ref[:, i], "k--", lw=1, label="reference")
        ax.plot(trace.t, trace.p[:, i], lw=1.2, label=name)
        ax.set_ylabel(f"{lab} [m]")
        ax.ticklabel_format(axis="y", useOffset=False)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right")
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(f"{name}: position vs time")
    paths.append(out_dir / f"xyz_{name}.png")
    fig.savefig(paths[-1], dpi=110, bbox_inches="tight")
    plt.close(fig)

    fig, axes = plt.subplots(3, 1, figsize=(7, 6), sharex=True)
    for ax, y, lab in zip(
        axes,
        (trace.pos_err, trace.vel_err, trace.att_err_deg),
        ("|dp| [m]", "|dv| [m/s]", "|dtheta| [deg]"),
    ):
        ax.plot(trace.t, y, lw=1)
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(f"{name}: tracking errors (ground truth)")
    paths.append(out_dir / f"errors_{name}.png")
    fig.savefig(paths[-1], dpi=110, bbox_inches="tight")
    plt.close(fig)
    if trace.constraints is not None and trace.tilt_deg is not None:
        paths.append(plot_constraints(trace, out_dir))
    return paths


def _draw_box(ax, c) -> list:
    """The geofence's twelve edges on a 3-D axis; returns its two z levels."""
    lo, hi = np.asarray(c.fence_min), np.asarray(c.fence_max)
    corners = [np.where([i & 1, i & 2, i & 4], hi, lo) for i in range(8)]
    label = "geofence"
    for i in range(8):
        for bit in (1, 2, 4):
            if not i & bit:
                a, b = corners[i], corners[i | bit]
                ax.plot(*np.stack([a, b]).T, color="tab:red", lw=0.6, alpha=0.6, label=label)
                label = None
    return [lo[2], hi[2]]


def plot_constraints(trace: Trace, out_dir: Path) -> Path:
    """``constraints_<controller>.png``: distance outside the geofence and tilt vs its limit."""
    plt = pyplot()
    c = trace.constraints
    fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    axes[0].plot(trace.t, c.fence_excess(trace.p), lw=1)
    axes[0].set_ylabel("outside fence [m]")
    axes[1].plot(trace.t, trace.tilt_deg, lw=1, label="tilt")
    axes[1].axhline(c.tilt_max_deg, color="tab:red", lw=1, ls="--", label="tilt limit")
    axes[1].set_ylabel("tilt [deg]")
    axes[1].legend(loc="lower right")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(f"{trace.controller}: constraints (ground truth)")
    path = out_dir / f"constraints_{trace.controller}.png"
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def plot_all_errors(traces: list[Trace], out_dir: Path) -> Path:
    plt = pyplot()
    out_dir.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for tr in traces:
        for ax, y in zip(axes, (tr.pos_err, tr.vel_err, tr.att_err_deg)):
            ax.semilogy(tr.t, np.maximum(y, 1e-6), lw=1, label=tr.controller)
    for ax, lab in zip(axes, ("|dp| [m]", "|dv| [m/s]", "|dtheta| [deg]")):
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3, which="both")
    axes[0].legend(loc="upper right", ncol=2)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle("tracking errors of every controller (ground truth)")
    path = out_dir / "errors_all.png"
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def write_report(
    runs: list[dict], traces: list[Trace], out_dir: Path, title: str, command: str
) -> Path:
    """Figures of every run and ``report.md`` with the table; returns the report path."""
    out_dir = Path(out_dir)
    figs = []
    for tr in traces:
        figs += plot_run(tr, out_dir)
    figs.append(plot_all_errors(traces, out_dir))
    lines = [
        f"# {title}",
        "",
        f"Produced by `{command}`; every number below is in the JSON it writes.",
        "",
        markdown_table(runs),
        "",
        "Errors are against ground truth; *ss* is the mean over the last third of the run.",
        "",
        "## Figures",
        "",
    ]
    lines += [f"![{p.stem}]({p.name})" for p in figs]
    path = out_dir / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
