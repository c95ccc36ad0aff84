"""A one-page picture of a table: its error against Pinocchio per joint, and which joints each term uses."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from csm.client.table import QUANTITIES, Table, packed_size

from .model import RobotModel
from .verify import DEFAULT_QDD_MAX, declared_tolerance, torque_errors

__all__ = ["dependency_map", "write_report"]


def dependency_map(table: Table) -> np.ndarray:
    """Which joints each packed entry (G, then J, then C) is sampled on: bool, shape ``(entries, n)``."""
    n = table.dof
    offsets = dict(
        zip(QUANTITIES, np.cumsum([0] + [packed_size(k, n) for k in QUANTITIES])[:-1], strict=True)
    )
    out = np.zeros((sum(packed_size(k, n) for k in QUANTITIES), n), dtype=bool)
    for g in table.groups:
        rows = offsets[g.quantity] + g.entries
        for a in g.axes:
            out[rows, a.joint] = True
    return out


def write_report(
    table: Table,
    robot: RobotModel,
    out: str | Path,
    samples: int = 2000,
    seed: int = 1,
    qdd_max: float = DEFAULT_QDD_MAX,
) -> Path:
    """Draw the error distribution per joint and the dependency map of the terms to a PNG (or PDF, SVG).

    Returns:
        The file written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    err = torque_errors(table, robot, samples, seed, qdd_max)
    tol = declared_tolerance(table)
    names = [j.name for j in table.joints]
    fig, (ax_err, ax_dep) = plt.subplots(1, 2, figsize=(12, 5.5), gridspec_kw={"width_ratios": [3, 2]})
    floor = 1e-18
    ax_err.boxplot(np.maximum(err, floor), whis=(0, 100), showfliers=False)
    ax_err.set_yscale("log")
    ax_err.scatter(
        np.arange(1, len(names) + 1), tol, marker="_", s=400, color="tab:red", label="declared tolerance"
    )
    ax_err.set_xticks(np.arange(1, len(names) + 1), names, rotation=30, ha="right")
    ax_err.set_ylabel("|tau_table - tau_pinocchio| [N m]  (exact zeros at 1e-18)")
    ax_err.set_title(f"{table.robot}, {table.meta['mode']} mode: error at {samples} random states")
    ax_err.legend(loc="upper right")
    ax_err.grid(True, which="major", axis="y", alpha=0.3)

    dep = dependency_map(table)
    n = table.dof
    ax_dep.imshow(dep, aspect="auto", interpolation="nearest", cmap="Greys")
    edges = np.cumsum([packed_size(k, n) for k in QUANTITIES])
    for e in edges[:-1]:
        ax_dep.axhline(e - 0.5, color="tab:blue", lw=1)
    starts = np.concatenate([[0], edges[:-1]])
    ax_dep.set_yticks((starts + edges) / 2 - 0.5, [f"{k} ({packed_size(k, n)})" for k in QUANTITIES])
    ax_dep.set_xticks(np.arange(n), names, rotation=30, ha="right")
    ax_dep.set_title("joints each entry is sampled on (black)")
    fig.suptitle(f"{table.path.name}  {table.checksum[:23]}…  {table.nbytes / 1e6:.3g} MB", fontsize=9)
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
