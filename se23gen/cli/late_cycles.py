"""The late-cycle table of ``se23gen plot-log``: which cycles of a flight ran past the
period, and where their time went.

For each late cycle: its receive / control / send sections (us), the messages it
decoded, its solve time and iterations, and whether the kernel preempted the loop's
thread, it blocked or it page-faulted, against the medians of all streaming cycles;
then in which section the excess over the median cycle fell.  A contiguous pause of the
process lands in one section; a code path that is sometimes slow shows up in the same
section with the same cause (many messages, many iterations) each time.  The columns
are the companion's log (``firmware_bridge.companion.LOG_COLUMNS``).
"""

from __future__ import annotations

_NEEDED = (
    "compute_us",
    "receive_us",
    "control_us",
    "send_us",
    "solve_us",
    "iterations",
    "rx_messages",
    "preemptions",
    "blocked",
    "page_faults",
)
_SECTIONS = ("receive_us", "control_us", "send_us")


def late_cycles(log, col: dict, meta: dict) -> str | None:
    """The table as text, or None for a log from before these columns."""
    import numpy as np

    if any(c not in col for c in _NEEDED) or "streaming_states" not in meta:
        return None  # a log from before these columns
    period_us = 1e6 / float(meta["summary"]["rate_hz"])
    L = log[np.isin(log[:, col["state"]], meta["streaming_states"])]
    if not L.size:
        return None
    med = {c: float(np.nanmedian(L[:, col[c]])) for c in _SECTIONS + ("solve_us", "rx_messages")}
    late = L[L[:, col["compute_us"]] > period_us]
    lines = [
        f"late cycles (compute past the {period_us:.0f} us period): {late.shape[0]} of "
        f"{L.shape[0]} streaming cycles",
        "medians over all streaming cycles: "
        + ", ".join(f"{c[:-3]} {med[c]:.0f} us" for c in _SECTIONS + ("solve_us",))
        + f", {med['rx_messages']:.0f} messages decoded",
    ]
    if late.shape[0]:
        lines += _late_rows(late, col, med)
    return "\n".join(lines) + "\n"


def _excess_section(r, col: dict, med: dict) -> str:
    """The section whose excess over its median is largest; "solver" when that is the
    control section and most of its excess is the controller's step."""
    import numpy as np

    excess = {c: r[col[c]] - med[c] for c in _SECTIONS}
    top = max(excess, key=excess.get)[:-3]
    solve = r[col["solve_us"]]
    if (
        top == "control"
        and np.isfinite(solve)
        and solve - med["solve_us"] > 0.5 * (excess["control_us"])
    ):
        top = "solver"
    return top


def _late_rows(late, col: dict, med: dict) -> list[str]:
    """One line per late cycle, then the counts of preemptions, blocks and page faults and
    of the sections the excess fell in."""
    lines = [
        "    t [s]  compute  receive (msgs)  control (solve, iter)     send   [us]"
        "  preempted blocked faults"
    ]
    where = dict.fromkeys(("receive", "control", "solver", "send"), 0)
    for r in late:
        top = _excess_section(r, col, med)
        where[top] += 1
        lines.append(
            f"{r[col['t']]:9.3f} {r[col['compute_us']]:8.0f} {r[col['receive_us']]:8.0f} "
            f"({r[col['rx_messages']]:3.0f})  {r[col['control_us']]:7.0f} "
            f"({r[col['solve_us']]:6.0f}, {r[col['iterations']]:2.0f})  {r[col['send_us']]:7.0f}"
            f"  {r[col['preemptions']]:9.0f} {r[col['blocked']]:7.0f} "
            f"{r[col['page_faults']]:6.0f}   -> {top}"
        )
    pre = int((late[:, col["preemptions"]] > 0).sum())
    blk = int((late[:, col["blocked"]] > 0).sum())
    flt = int((late[:, col["page_faults"]] > 0).sum())
    lines.append(
        f"late cycles preempted (involuntary context switch): {pre}; blocked (voluntary "
        f"switch: a lock, the GIL, a blocking call): {blk}; with a page fault: {flt}"
    )
    lines.append(
        "the excess fell in: "
        + ", ".join(
            f"{k} {v}" + (" (inside the controller's step)" if k == "solver" else "")
            for k, v in where.items()
        )
    )
    return lines
