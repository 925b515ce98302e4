"""The seed's figures from the tables of a sweep (PNG, with matplotlib: ``pip install asm-rs[plot]``).

Each function takes polars DataFrames (or the per-pressure table of
:func:`asm_rs.reproduce.per_pressure`) and a path, and writes one figure.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl


def _plt() -> Any:
    try:
        import matplotlib
    except ImportError:
        from .errors import MissingDependencyError

        raise MissingDependencyError("matplotlib", "figures", "plot") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


#: Axis labels of the per-pressure columns (math text); other names are shown as they are.
LABELS = {
    "p": "pressure $p$",
    "delta_z": r"$\delta z = 2D - z$",
    "omega_c": r"$\Omega_c$",
    "omega_v": r"$\Omega_v$",
    "f_coll": r"$f_\mathrm{coll}$",
    "f_open": r"$f_\mathrm{open}$",
    "f_coll_opening": r"$f_\mathrm{coll}$ (collisions that open contacts)",
    "rms_vna": r"$\langle V_\mathrm{na}^2 \rangle^{1/2}$",
    "v_coll": r"$|v_\mathrm{coll}|$",
    "omega_v*v_coll": r"$\Omega_v\,|v_\mathrm{coll}|$",
    "f_coll/p": r"$f_\mathrm{coll} / p$",
    "mu": r"$\mu = \sigma / p$",
    "phi": r"$\phi$",
}


def _log_ticks(axis: Any) -> None:
    """Log ticks at 1, 2 and 5 per decade, labelled, and unlabelled minor ticks: short
    ranges get labels without the minor labels running into each other."""
    from matplotlib.ticker import LogFormatterSciNotation, LogLocator, NullFormatter

    axis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
    axis.set_major_formatter(LogFormatterSciNotation(labelOnlyBase=False))
    axis.set_minor_formatter(NullFormatter())


def _caption(fig: Any, caption: str) -> None:
    if caption:
        fig.text(0.5, 0.005, caption, ha="center", va="bottom", fontsize=8, color="0.3")
    fig.tight_layout(rect=(0, 0.03 if caption else 0, 1, 1))


def _min_image(d: np.ndarray, L: float, offset: float) -> np.ndarray:
    """Lees–Edwards minimum image of separations d (M, 2) (the engine's convention)."""
    d = d.copy()
    ny = np.round(d[:, 1] / L)
    d[:, 1] -= ny * L
    d[:, 0] -= ny * offset
    d[:, 0] -= np.round(d[:, 0] / L) * L
    return d


def collision_snapshot(forces: pl.DataFrame, velocities: pl.DataFrame, path: str | Path, *, event: int | None = None,
                       caption: str = "") -> int:
    """Fig. 1: the 2D state at one collision. Left, the contact network just before it, line
    widths ∝ f, the new contact in blue. Right, the response Δf = −N_a⁻¹ e_α v_coll (red
    where forces grow, black where they drop, widths ∝ |Δf|) and the velocity jump ΔV =
    Sᵀ Δf as arrows. ``forces``/``velocities``: the ``response_forces`` and
    ``response_velocities`` tables (one event is drawn: ``event``, or the first).
    Returns the event id drawn."""
    plt = _plt()
    if event is None:
        event = int(forces["id"].min())  # type: ignore[arg-type]
    f = forces.filter(pl.col("id") == event)
    v = velocities.filter(pl.col("id") == event).sort("particle")
    if len(f) == 0 or len(v) == 0:
        from .errors import InputError

        raise InputError(f"invalid event = {event!r}: allowed is an id of the response tables")
    if "z" in v.columns:
        from .errors import InputError

        raise InputError("invalid velocities: a 3D state; allowed is a 2D run's response_velocities")
    R = v.select("x", "y").to_numpy()
    a = v["radius"].to_numpy()
    L, off = float(v["box_length"][0]), float(v["lees_edwards_offset"][0])
    i, k = f["i"].to_numpy(), f["k"].to_numpy()
    d = _min_image(R[k] - R[i], L, off)
    force, df = f["force"].to_numpy(), f["delta_f"].to_numpy()
    new = force == 0.0  # the colliding pair carries no force before the collision
    fig, axes = plt.subplots(1, 2, figsize=(12, 6.2))
    for ax in axes:
        for x, y, r in zip(R[:, 0], R[:, 1], a):
            ax.add_patch(plt.Circle((x, y), r, fill=False, lw=0.3, color="0.6"))
        ax.set_xlim(0, L)
        ax.set_ylim(0, L)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
    segs = np.stack([R[i], R[i] + d], axis=1)
    fmax = max(float(np.abs(force).max()), 1e-300)
    dmax = max(float(np.abs(df).max()), 1e-300)
    ax = axes[0]
    for s, w in zip(segs[~new], force[~new]):
        ax.plot(s[:, 0], s[:, 1], color="k", lw=0.2 + 4.0 * w / fmax, solid_capstyle="round")
    for s in segs[new]:
        ax.plot(s[:, 0], s[:, 1], color="tab:blue", lw=3.0)
    ax.set_title(f"contact forces before the collision (event {event}; width ∝ f)")
    ax = axes[1]
    for s, w in zip(segs, df):
        ax.plot(s[:, 0], s[:, 1], color="tab:red" if w > 0 else "k", lw=0.2 + 4.0 * abs(w) / dmax, solid_capstyle="round")
    dv = v.select("dv_x", "dv_y").to_numpy()
    # arrows scaled so that the 90th percentile of |ΔV| is 4 % of the box
    ref = float(np.percentile(np.hypot(dv[:, 0], dv[:, 1]), 90))
    ax.quiver(R[:, 0], R[:, 1], dv[:, 0], dv[:, 1], color="tab:green", angles="xy", scale_units="xy",
              scale=ref / (0.04 * L) if ref > 0 else 1.0, width=0.002)
    ax.set_title("Δf (red > 0, black < 0, width ∝ |Δf|) and ΔV (arrows)")
    _caption(fig, caption)
    fig.savefig(path, dpi=130, bbox_inches="tight")
    plt.close(fig)
    return event


def loglog(table: pl.DataFrame, panels: Sequence[tuple[str, str, str] | tuple[str, str, str, bool]], path: str | Path, *,
           fits: pl.DataFrame | None = None, ncols: int = 2, caption: str = "") -> None:
    """Log–log panels of per-pressure means with error bars: each panel is (x, y, title), or
    (x, y, title, False) for a linear y axis; a column ``<name>_sem`` is drawn as the error
    bar where present. With ``fits`` (columns
    x, y, exponent, prefactor, predicted), the fitted power law and the seed's slope through
    the data's centre are drawn too. Axes are labelled from :data:`LABELS`; ``caption`` (the
    system, the seeds, quick mode) goes under the panels."""
    plt = _plt()
    n = len(panels)
    nrows = (n + ncols - 1) // ncols
    fig, axes = plt.subplots(nrows, ncols, figsize=(5.2 * ncols, 4.2 * nrows), squeeze=False)
    for ax, (x, y, title, *logy) in zip(axes.flat, panels):
        t = table.drop_nulls([x, y]).filter((pl.col(x) > 0) & (pl.col(y) > 0))
        xs, ys = t[x].to_numpy(), t[y].to_numpy()
        yerr = t[f"{y}_sem"].to_numpy() if f"{y}_sem" in t.columns else None
        xerr = t[f"{x}_sem"].to_numpy() if f"{x}_sem" in t.columns else None
        ax.errorbar(xs, ys, yerr=yerr, xerr=xerr, fmt="o", ms=5, capsize=2, color="k")
        if fits is not None and len(xs) > 1:
            row = fits.filter((pl.col("x") == x) & (pl.col("y") == y))
            if len(row):
                grid = np.geomspace(xs.min(), xs.max(), 50)
                b, A, pred = float(row["exponent"][0]), float(row["prefactor"][0]), row["predicted"][0]
                ax.plot(grid, A * grid**b, color="tab:blue", label=f"fit: slope {b:.2f}")
                if pred is not None and np.isfinite(pred):
                    gx, gy = np.exp(np.mean(np.log(xs))), np.exp(np.mean(np.log(ys)))
                    ax.plot(grid, gy * (grid / gx) ** float(pred), "--", color="tab:red", label=f"seed: slope {float(pred):.2f}")
                ax.legend(fontsize=8)
        ax.set_xscale("log")
        _log_ticks(ax.xaxis)
        if (logy or [True])[0]:
            ax.set_yscale("log")
            _log_ticks(ax.yaxis)
        ax.set_xlabel(LABELS.get(x, x))
        ax.set_ylabel(LABELS.get(y, y))
        ax.set_title(title, fontsize=10)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    _caption(fig, caption)
    fig.savefig(path, dpi=130, bbox_inches="tight")
    plt.close(fig)


def curves(groups: dict[str, tuple[np.ndarray, np.ndarray]], path: str | Path, *, xlabel: str, ylabel: str, title: str, logx: bool = True, logy: bool = True, caption: str = "") -> None:
    """One curve per group (e.g. P(f/p) or D(ω) per pressure): label -> (x, y)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for label, (x, y) in groups.items():
        m = np.isfinite(x) & np.isfinite(y) & ((y > 0) if logy else True) & ((x > 0) if logx else True)
        ax.plot(x[m], y[m], "o-", ms=3, lw=1, label=label)
    if logx:
        ax.set_xscale("log")
        _log_ticks(ax.xaxis)
    if logy:
        ax.set_yscale("log")
        _log_ticks(ax.yaxis)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    _caption(fig, caption)
    fig.savefig(path, dpi=130, bbox_inches="tight")
    plt.close(fig)


def equilibration(runs: dict[float, dict[str, tuple[pl.DataFrame, float | None]]], path: str | Path, *,
                  columns: Sequence[str] = ("phi", "z_rattler_free", "mu", "vna2"), caption: str = "") -> None:
    """The stationary equilibrations of a sweep: each column (rows) against the strain of the
    stage, one panel per pressure (columns) and one line per run, with a dashed line where
    its test passed. ``runs``: p -> {label: (its samples, the strain it passed at or None)}."""
    plt = _plt()
    ps = sorted(runs)
    fig, axes = plt.subplots(len(columns), len(ps), figsize=(2.6 * len(ps), 1.9 * len(columns)), squeeze=False, sharex="col")
    names = {"z_rattler_free": "rattler-free $z$", "vna2": r"$\sum V_\mathrm{na}^2$"}
    for j, p in enumerate(ps):
        for label, (df, passed) in runs[p].items():
            for i, c in enumerate(columns):
                ax = axes[i][j]
                line = ax.plot(df["strain"].to_numpy(), df[c].to_numpy(), lw=0.8, label=label)[0]
                if passed is not None:
                    ax.axvline(passed, color=line.get_color(), ls="--", lw=0.8)
        axes[0][j].set_title(f"p = {p:g}", fontsize=9)
        axes[-1][j].set_xlabel("strain of the stage", fontsize=8)
    for i, c in enumerate(columns):
        axes[i][0].set_ylabel(LABELS.get(c, names.get(c, c)), fontsize=8)
    for ax in np.ravel(axes):
        ax.tick_params(labelsize=7)
    axes[0][0].legend(fontsize=7)
    _caption(fig, caption)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
