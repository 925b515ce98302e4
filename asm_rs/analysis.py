"""From event tables to the scaling fits of the seed paper (docs/observables.md).

Tables go in as polars DataFrames or LazyFrames or pyarrow Tables; results come out as
pyarrow Tables (ready for Parquet or CSV). Rows whose columns in use are null or not finite
are dropped first: singular collisions (null ``f_coll``, ``omega_v``, ``omega_c``) leave the
response observables this way. Intervals are bootstrap percentile intervals over independent
units: points, or whole groups (runs, strain blocks of a run) when they are given, since the
collisions of one run are correlated.

    fits = {"delta_z ~ p": fit_vs(collisions, "p", "delta_z", by="p", blocks="seed")}
    print(to_markdown(exponent_table(fits)))
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from types import MappingProxyType
from typing import Literal, NamedTuple, Union

import numpy as np
import numpy.typing as npt
import polars as pl
import pyarrow as pa
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial import cKDTree

from .errors import InputError

__all__ = [
    "THETA", "SEED_PREDICTIONS", "Prediction", "FitVs", "Coordination",
    "log_binned", "power_law_fit", "strain_blocks", "fit_vs",
    "rattlers", "delta_z", "pair_gaps", "correlation_volume_minima", "constraint_matrix",
    "spectrum", "density_of_states", "onset_frequency",
    "force_distribution", "small_force_exponent", "gap_distribution", "small_gap_exponent", "tail_index",
    "decorrelation", "decorrelation_strain", "stationarity", "STATIONARY_COLUMNS", "stationarity_test",
    "drift_across_runs",
    "exponent_table", "to_markdown",
]  # fmt: skip

Data = Union[pl.DataFrame, pl.LazyFrame, pa.Table]
Column = Union[str, pl.Expr]
Names = Union[str, Sequence[str], None]
Seed = Union[int, np.random.Generator, None]
Bins = Union[int, npt.ArrayLike]
Array = npt.NDArray[np.float64]

#: Exponent of the small-force distribution P(f/p) ~ (f/p)^θ that the seed uses.
THETA = 0.44


class Prediction(NamedTuple):
    """A predicted exponent b: ``relation`` says of what, ``basis`` where it comes from."""

    relation: str
    exponent: float
    basis: str


_DZ = (1 + THETA) / (4 + 2 * THETA)

#: The seed's predicted exponents (docs/observables.md), under the keys :func:`exponent_table` takes.
SEED_PREDICTIONS: Mapping[str, Prediction] = MappingProxyType(
    {
        "delta_z ~ p": Prediction("δz ~ p^b", -_DZ, "−(1+θ)/(4+2θ) ≈ −0.30"),
        # the same prediction with rattlers kept: how much the exponent owes to their removal
        "delta_z_raw ~ p": Prediction("2D − z ~ p^b (rattlers kept)", -_DZ, "δz's, as a check of the rattler definition"),
        "omega_c ~ delta_z": Prediction("Ω_c ~ δz^b", -1.0, "Ω_c ~ 1/δz (Fig. 3a)"),
        "omega_v ~ delta_z": Prediction("Ω_v ~ δz^b", -1.0, "Ω_v ~ 1/δz (Fig. 3b)"),
        # the typical collision's volumes, exp⟨ln Ω⟩: near jamming Ω_c's mean is carried by a tail
        "omega_c_typical ~ delta_z": Prediction("exp⟨ln Ω_c⟩ ~ δz^b", -1.0, "Ω_c ~ 1/δz, of the typical collision"),
        "omega_v_typical ~ delta_z": Prediction("exp⟨ln Ω_v⟩ ~ δz^b", -1.0, "Ω_v ~ 1/δz, of the typical collision"),
        "omega_c ~ p": Prediction("Ω_c ~ p^b", _DZ, "(1+θ)/(4+2θ) ≈ 0.30"),
        "omega_v ~ p": Prediction("Ω_v ~ p^b", _DZ, "(1+θ)/(4+2θ) ≈ 0.30"),
        "f_coll ~ p": Prediction("f_coll ~ p^b", (3 + 2 * THETA) / (4 + 2 * THETA), "(3+2θ)/(4+2θ) ≈ 0.80"),
        "f_coll/p ~ omega_c": Prediction("f_coll/p ~ Ω_c^b", -1 / (1 + THETA), "−1/(1+θ) (Fig. 3d)"),
        "f_coll ~ omega_v*v_coll": Prediction("f_coll ~ (−Ω_v v_coll)^b", 1.0, "Fig. 3c"),
        "v_coll ~ rms_vna": Prediction("−v_coll ~ V_na^b", 1.0, "Fig. 2b"),
        "rms_vna ~ p": Prediction("V_na ~ p^b", 0.5, "V_na ~ √p"),
        "f_open ~ f_coll": Prediction("f_open ~ f_coll^b", 1.0, "Fig. 2a"),
        "decorrelation_strain ~ p": Prediction("γ_d ~ p^b", -1.0, "appendix C"),
        "collision_strain ~ p": Prediction("Δγ_c ~ p^b", -1.0, "strain between collisions inside Ω_c (Sect. 6)"),
        "theta": Prediction("P(f/p) ~ (f/p)^θ", THETA, "marginal stability"),
        "gap": Prediction("P(h) ~ h^−γ", 0.38, "marginal stability"),
        "omega_star ~ delta_z": Prediction("ω* ~ δz^b", 1.0, "onset of the plateau of D(ω)"),
    }
)

_CHUNK = 1 << 22  # entries of one bootstrap count matrix
_DENSE_MAX = 3000  # largest N_c for the dense eigensolver under method="auto"


# -------------------------------------------------------------------------------- helpers


def _check(ok: bool, field: str, value: object, allowed: str) -> None:
    if not ok:
        raise InputError(f"invalid {field} = {value!r}: allowed is {allowed}")


def _is_int(v: object) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


def _short(a: npt.NDArray[np.generic]) -> str:
    return f"array(shape={a.shape}, min={a.min():.3g}, max={a.max():.3g})" if a.size else "array([])"


def _frame(data: Data, field: str = "data") -> pl.DataFrame:
    if isinstance(data, pl.LazyFrame):
        return data.collect()
    if isinstance(data, pl.DataFrame):
        return data
    if isinstance(data, pa.Table):
        df = pl.from_arrow(data)
        assert isinstance(df, pl.DataFrame)
        return df
    allowed = "a polars DataFrame or LazyFrame or a pyarrow Table"
    raise InputError(f"invalid {field} = {type(data).__name__}: allowed is {allowed}")


def _names(by: Names) -> list[str]:
    return [] if by is None else [by] if isinstance(by, str) else list(by)


def _require(df: pl.DataFrame, columns: Sequence[str], field: str = "data") -> None:
    for c in columns:
        _check(c in df.columns, f"{field} column", c, f"one of {df.columns}")


def _expr(column: Column, df: pl.DataFrame, field: str) -> pl.Expr:
    if isinstance(column, pl.Expr):
        return column
    _check(isinstance(column, str), field, column, "a column name or a polars expression")
    _require(df, [column], field)
    return pl.col(column)


def _finite(*names: str) -> pl.Expr:
    """Rows where every named column is non-null and finite."""
    return pl.all_horizontal([pl.col(n).cast(pl.Float64).is_finite().fill_null(False) for n in names])


def _values(values: npt.ArrayLike, field: str) -> Array:
    try:
        return np.asarray(values, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise InputError(f"invalid {field} = {values!r}: allowed is an array of numbers") from None


def _positive(values: npt.ArrayLike, field: str) -> Array:
    a = _values(values, field)
    ok = a.size > 0 and bool(np.all(np.isfinite(a) & (a > 0)))
    _check(ok, field, _short(a), "a non-empty array of finite values > 0")
    return a


def _boot_options(n_boot: int, confidence: float) -> None:
    _check(_is_int(n_boot) and n_boot >= 2, "n_boot", n_boot, "an integer >= 2")
    _check(0 < confidence < 1, "confidence", confidence, "a number in (0, 1)")


def _resample_sums(stats: Array, n_boot: int, rng: np.random.Generator) -> Array:
    """(n_boot, k): the sums of the rows of ``stats`` (m, k) over bootstrap resamples of its rows."""
    m = stats.shape[0]
    out = np.empty((n_boot, stats.shape[1]))
    step = max(1, _CHUNK // m)
    for start in range(0, n_boot, step):
        b = min(step, n_boot - start)
        idx = rng.integers(0, m, size=(b, m)) + m * np.arange(b)[:, None]
        counts = np.bincount(idx.ravel(), minlength=b * m).reshape(b, m)
        out[start : start + b] = counts.astype(np.float64) @ stats
    return out


def _resample_nested(stats: Sequence[Array], n_boot: int, rng: np.random.Generator) -> Array:
    """(n_boot, k): the sums over a two-stage bootstrap of clusters (``stats[c]``, (m_c, k),
    the units of cluster c): the clusters are resampled, then the units of each drawn
    cluster. A cluster drawn n times contributes n * m_c units drawn from its own."""
    drawn = rng.multinomial(len(stats), np.full(len(stats), 1.0 / len(stats)), size=n_boot)  # (n_boot, K)
    out = np.zeros((n_boot, stats[0].shape[1]))
    for c, st in enumerate(stats):
        m = st.shape[0]
        counts = rng.multinomial(drawn[:, c] * m, np.full(m, 1.0 / m))  # (n_boot, m_c)
        out += counts.astype(np.float64) @ st
    return out


def _quantiles(values: Array, confidence: float) -> tuple[float, float]:
    """Percentile interval of the finite values (NaN if there is none)."""
    v = values[np.isfinite(values)]
    if v.size == 0:
        return math.nan, math.nan
    lo, hi = np.quantile(v, [(1 - confidence) / 2, (1 + confidence) / 2])
    return float(lo), float(hi)


def _line(n: Array, su: Array, sv: Array, suu: Array, suv: Array) -> tuple[Array, Array]:
    """Least-squares slope and intercept of v on u from sums; NaN where u does not vary."""
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        den = n * suu - su * su
        ok = den > 1e-12 * np.maximum(n * suu, 1e-300)
        b = np.where(ok, (n * suv - su * sv) / np.where(ok, den, 1.0), np.nan)
        return b, (sv - b * su) / n


def _fit_table(b: Array, loga: Array, confidence: float, n_points: int, n_groups: int) -> pa.Table:
    """The one-row fit table from the estimate (entry 0) and the bootstrap (the rest)."""
    b_lo, b_hi = _quantiles(b[1:], confidence)
    a_lo, a_hi = _quantiles(loga[1:], confidence)
    return pa.table(
        {
            "exponent": [float(b[0])],
            "exponent_low": [b_lo],
            "exponent_high": [b_hi],
            "prefactor": [math.exp(loga[0])],
            "prefactor_low": [math.exp(a_lo)],
            "prefactor_high": [math.exp(a_hi)],
            "n_points": pa.array([n_points], pa.int64()),
            "n_groups": pa.array([n_groups], pa.int64()),
        }
    )


def _edges(bins: Bins, lo: float, hi: float, *, log: bool) -> Array:
    if isinstance(bins, (int, np.integer)) and not isinstance(bins, bool):
        _check(bool(bins >= 1), "bins", bins, "an integer >= 1 or increasing edges")
        return np.geomspace(lo, hi, int(bins) + 1) if log else np.linspace(lo, hi, int(bins) + 1)
    e = _values(bins, "bins")
    ok = e.size >= 2 and bool(np.all(np.diff(e) > 0)) and (e[0] > 0 or not log)
    _check(ok, "bins", bins, "an integer >= 1 or increasing edges" + (" > 0" if log else ""))
    return e


def _histogram(values: Array, edges: Array, n_total: int, *, log: bool) -> pa.Table:
    counts = np.histogram(values, bins=edges)[0]
    center = np.sqrt(edges[:-1] * edges[1:]) if log else (edges[:-1] + edges[1:]) / 2
    return pa.table(
        {
            "low": edges[:-1],
            "high": edges[1:],
            "center": center,
            "density": counts / (max(n_total, 1) * np.diff(edges)),
            "count": counts.astype(np.int64),
        }
    )


def _round_half_away(q: Array) -> Array:
    t = np.trunc(q)
    f = q - t
    return t + (f >= 0.5) - (f <= -0.5)


def _min_image(d: Array, box_length: float, offset: float) -> Array:
    """The engine's minimum Lees–Edwards image of the rows d = R_k − R_i: y first (shifting x
    by the offset), then x and z."""
    d = np.array(d, dtype=np.float64)
    ny = _round_half_away(d[:, 1] / box_length)
    d[:, 1] -= ny * box_length
    d[:, 0] -= ny * offset
    for j in [0, *range(2, d.shape[1])]:
        d[:, j] -= _round_half_away(d[:, j] / box_length) * box_length
    return d


def _configuration(positions: npt.ArrayLike, box_length: float, offset: float) -> Array:
    pos = np.asarray(positions, dtype=np.float64)
    _check(pos.ndim == 2 and pos.shape[1] in (2, 3), "positions shape", pos.shape, "(N, D) with D = 2 or 3")
    _check(bool(np.all(np.isfinite(pos))), "positions", _short(pos), "finite values")
    _check(math.isfinite(box_length) and box_length > 0, "box_length", box_length, "a finite number > 0")
    _check(math.isfinite(offset), "lees_edwards_offset", offset, "a finite number")
    return pos


def _contacts(contacts: npt.ArrayLike, n: int) -> npt.NDArray[np.int64]:
    c = np.asarray(contacts)
    if c.size == 0:
        return np.zeros((0, 2), np.int64)
    shape_ok = c.ndim == 2 and c.shape[1] == 2 and c.dtype.kind in "iu"
    _check(shape_ok, "contacts", f"{c.dtype} {c.shape}", "an (N_c, 2) integer array")
    c = c.astype(np.int64)
    ok = bool(np.all((c >= 0) & (c < n)) and np.all(c[:, 0] != c[:, 1]))
    _check(ok, "contacts", _short(c), f"pairs of distinct particles in [0, {n})")
    return c


# ------------------------------------------------------------------------- binning and fits


def log_binned(
    data: Data, x: str, y: str, *, bins: Bins = 12, by: Names = None, min_count: int = 5
) -> pa.Table:
    """Means of ``y`` in logarithmic bins of ``x``, per group.

    Parameters
    ----------
    data : table with the columns ``x``, ``y`` and ``by``
    x, y : column names; rows with x ≤ 0, or x or y null or not finite, are dropped
    bins : number of bins, geometric between the smallest and largest x of the whole table
        (the same edges for every group), or the edges (x outside them is dropped)
    by : column(s) to group by, e.g. ``"p"``
    min_count : bins with fewer rows are dropped

    Returns
    -------
    pyarrow.Table
        ``by...``, ``x_mean`` (geometric mean of x in the bin), ``y_mean`` (arithmetic mean),
        ``y_sem`` (standard deviation / √count; null for one row) and ``count``, sorted by
        group and bin.
    """
    df = _frame(data)
    keys = _names(by)
    _require(df, [x, y, *keys])
    df = df.select(*keys, x, y).filter(_finite(x, y) & (pl.col(x) > 0))
    xs = df[x].cast(pl.Float64).to_numpy()
    edges = _edges(bins, float(xs.min()), float(xs.max()), log=True) if xs.size else _edges(bins, 1, 1, log=True)
    nb = edges.size - 1
    idx = np.searchsorted(edges, xs, side="right") - 1
    idx[xs == edges[-1]] = nb - 1  # the last edge belongs to the last bin
    out = (
        df.with_columns(_bin=pl.Series(idx))
        .filter((pl.col("_bin") >= 0) & (pl.col("_bin") < nb))
        .group_by([*keys, "_bin"])
        .agg(
            x_mean=pl.col(x).log().mean().exp(),
            y_mean=pl.col(y).mean(),
            y_sem=pl.col(y).std() / pl.len().sqrt(),
            count=pl.len().cast(pl.Int64),
        )
        .filter(pl.col("count") >= min_count)
        .sort([*keys, "_bin"])
        .drop("_bin")
    )
    return out.to_arrow()


def power_law_fit(
    x: npt.ArrayLike,
    y: npt.ArrayLike,
    *,
    groups: npt.ArrayLike | None = None,
    n_boot: int = 1000,
    confidence: float = 0.95,
    seed: Seed = 0,
) -> pa.Table:
    """Fit y = A x^b by least squares on (log x, log y), with bootstrap intervals.

    Parameters
    ----------
    x, y : positive finite values of the same length
    groups : labels of the independent units (run, strain block, ...); the bootstrap
        resamples whole groups with replacement, or points without it
    n_boot, confidence, seed : bootstrap resamples, interval level, random seed or generator

    Returns
    -------
    pyarrow.Table
        One row: ``exponent`` b and ``prefactor`` A, each with ``_low`` and ``_high`` (the
        percentile interval; resamples whose x do not vary are skipped), ``n_points`` and
        ``n_groups`` (the bootstrap units: groups, or points).
    """
    _boot_options(n_boot, confidence)
    lx, ly = np.log(_positive(x, "x")), np.log(_positive(y, "y"))
    _check(lx.size == ly.size, "y length", ly.size, f"the length of x, {lx.size}")
    if groups is None:
        codes = np.arange(lx.size)
    else:
        g = np.asarray(groups).ravel()
        _check(g.size == lx.size, "groups length", g.size, f"the length of x, {lx.size}")
        codes = np.unique(g, return_inverse=True)[1].ravel()
    m = int(codes.max()) + 1
    _check(m >= 2, "groups", "1 group", "at least 2 groups")
    cx, cy = lx.mean(), ly.mean()
    u, v = lx - cx, ly - cy
    terms = (np.ones_like(u), u, v, u * u, u * v)
    stats = np.stack([np.bincount(codes, weights=t, minlength=m) for t in terms], axis=1).astype(np.float64)
    sums = np.vstack([stats.sum(axis=0), _resample_sums(stats, n_boot, np.random.default_rng(seed))])
    b, a = _line(*sums.T)
    _check(bool(np.isfinite(b[0])), "x", _short(np.exp(lx)), "at least two distinct values")
    return _fit_table(b, a + cy - b * cx, confidence, lx.size, m)


def strain_blocks(
    strain: npt.ArrayLike, n_blocks: int | None = None, *, length: float | None = None
) -> npt.NDArray[np.int64]:
    """Labels 0, 1, ... of consecutive strain windows, for a bootstrap over blocks of one run.

    Give ``n_blocks`` (equal windows spanning the strain range, its end in the last) or the
    window ``length`` (windows from the smallest strain on).
    """
    s = _values(strain, "strain")
    _check(s.size > 0 and bool(np.all(np.isfinite(s))), "strain", _short(s), "a non-empty array of finite values")
    _check((n_blocks is None) != (length is None), "n_blocks", n_blocks, "exactly one of n_blocks and length")
    lo, span = float(s.min()), float(s.max() - s.min())
    if n_blocks is not None:
        _check(_is_int(n_blocks) and n_blocks >= 1, "n_blocks", n_blocks, "an integer >= 1")
        if span == 0:
            return np.zeros(s.size, np.int64)
        return np.minimum(np.floor((s - lo) / span * n_blocks), n_blocks - 1).astype(np.int64)
    assert length is not None
    _check(math.isfinite(length) and length > 0, "length", length, "a finite number > 0")
    return np.floor((s - lo) / length).astype(np.int64)


class FitVs(NamedTuple):
    """What :func:`fit_vs` returns: the means per group and the power-law fit across them."""

    means: pa.Table
    fit: pa.Table


def fit_vs(
    data: Data,
    x: Column,
    y: Column,
    *,
    by: Names = "p",
    blocks: Names = None,
    clusters: Names = None,
    average: Literal["arithmetic", "geometric"] = "arithmetic",
    n_boot: int = 1000,
    confidence: float = 0.95,
    seed: Seed = 0,
) -> FitVs:
    """Average x and y per group, then fit mean y = A (mean x)^b across the groups.

    The seed's exponents are measured so, e.g. ``fit_vs(c, "p", "delta_z")``,
    ``fit_vs(c, "delta_z", "omega_c")``, ``fit_vs(c, "omega_c", pl.col("f_coll") /
    pl.col("pressure"))`` or ``fit_vs(c, -pl.col("omega_v") * pl.col("v_coll"), "f_coll")``.

    Parameters
    ----------
    data : table with the columns used
    x, y : column names or polars expressions. A group's two means are over the same rows,
        those where both are non-null and finite (singular collisions drop out).
    by : column(s) of the groups, one point of the fit each
    blocks : column(s) naming the independent units within a group (``"seed"``, or strain
        blocks from :func:`strain_blocks`); the bootstrap resamples the units of each group
        (its rows if None) and pools their rows into the group's means
    clusters : column(s), among ``blocks``, of the clusters that hold the units (``"seed"``
        where the units are the strain blocks of each seed's run): the bootstrap then
        resamples the clusters of each group, then the units of each drawn cluster. Blocks
        of one run share its fluctuations slower than a block; the clusters carry that
        scatter into the intervals, which a flat bootstrap over the blocks misses
    average : y's average per group: ``"arithmetic"`` (the mean), or ``"geometric"``,
        exp⟨ln y⟩ (y > 0): the typical value, for a y whose mean is carried by a heavy tail
        (Ω_c near jamming, :func:`tail_index`)
    n_boot, confidence, seed : as in :func:`power_law_fit`

    Returns
    -------
    FitVs
        ``means``: ``by...``, ``x_mean``, ``x_sem``, ``y_mean``, ``y_sem`` (the bootstrap
        standard deviations of the means), ``count`` (rows) and ``n_units``; ``fit``: the
        table of :func:`power_law_fit`, with ``n_points`` groups and ``n_groups`` units.
    """
    _boot_options(n_boot, confidence)
    _check(average in ("arithmetic", "geometric"), "average", average, "'arithmetic' or 'geometric'")
    df = _frame(data)
    keys, units, nest = _names(by), _names(blocks), _names(clusters)
    _check(len(keys) > 0, "by", by, "one or more column names")
    _check(set(nest) <= set(units), "clusters", clusters, f"columns among blocks = {units}")
    _require(df, [*keys, *units])
    xe, ye = _expr(x, df, "x").cast(pl.Float64), _expr(y, df, "y").cast(pl.Float64)
    df = df.select(*keys, *units, xe.alias("_x"), ye.alias("_y")).filter(_finite("_x", "_y"))
    geometric = average == "geometric"
    if geometric:
        _check(bool((df["_y"] > 0).all()), "y", y, "a column > 0 in every finite row for average = 'geometric'")
        df = df.with_columns(pl.col("_y").log())
    if not units:
        df, units = df.with_row_index("_unit"), ["_unit"]
    per_unit = df.group_by([*keys, *units]).agg(
        sx=pl.col("_x").sum(), sy=pl.col("_y").sum(), n=pl.len().cast(pl.Float64)
    )
    groups = per_unit.sort([*keys, *units]).group_by(keys, maintain_order=True).agg(pl.col("sx", "sy", "n", *nest))
    groups = groups.sort(keys)
    _check(groups.height >= 2, "by", by, "columns with at least 2 groups of finite rows")
    rng = np.random.default_rng(seed)
    means = []  # per group: (1 + n_boot, 2), the means and their bootstrap
    for row in groups.iter_rows(named=True):
        stats = np.column_stack([row["sx"], row["sy"], row["n"]])
        if nest:
            label = np.unique(np.column_stack([np.asarray(row[c]).astype(str) for c in nest]), axis=0, return_inverse=True)[1].ravel()
            boot = _resample_nested([stats[label == c] for c in range(int(label.max()) + 1)], n_boot, rng)
        else:
            boot = _resample_sums(stats, n_boot, rng)
        sums = np.vstack([stats.sum(axis=0), boot])
        m = sums[:, :2] / sums[:, 2:]
        if geometric:
            m[:, 1] = np.exp(m[:, 1])
        means.append(m)
    mean = np.stack(means, axis=1)  # (1 + n_boot, G, 2)
    for j, column in enumerate((x, y)):
        _check(bool(np.all(mean[0, :, j] > 0)), "xy"[j], column, "a column with positive means in every group")
    with np.errstate(invalid="ignore", divide="ignore"):
        logs = np.log(mean)
    cx, cy = logs[0].mean(axis=0)
    u, v = logs[..., 0] - cx, logs[..., 1] - cy
    with np.errstate(invalid="ignore", over="ignore"):
        b, a = _line(np.full(len(u), float(groups.height)), u.sum(1), v.sum(1), (u * u).sum(1), (u * v).sum(1))
    _check(bool(np.isfinite(b[0])), "x", x, "a column whose group means take at least two values")
    sem = mean[1:].std(axis=0, ddof=1)
    table = groups.select(keys).with_columns(
        x_mean=pl.Series(mean[0, :, 0]),
        x_sem=pl.Series(sem[:, 0]),
        y_mean=pl.Series(mean[0, :, 1]),
        y_sem=pl.Series(sem[:, 1]),
        count=groups["n"].list.sum().cast(pl.Int64),
        n_units=groups["n"].list.len().cast(pl.Int64),
    )
    return FitVs(table.to_arrow(), _fit_table(b, a + cy - b * cx, confidence, groups.height, per_unit.height))


# ------------------------------------------------------------------------------ structure


def rattlers(n: int, contacts: npt.ArrayLike, dim: int) -> npt.NDArray[np.bool_]:
    """(n,) rattler flags: particles with fewer than ``dim + 1`` contacts among the
    non-rattlers, removed recursively (the engine's rule; ``contacts`` is (N_c, 2))."""
    _check(_is_int(n) and n >= 0, "n", n, "an integer >= 0")
    _check(dim in (2, 3), "dim", dim, "2 or 3")
    c = _contacts(contacts, int(n))
    rattler = np.zeros(int(n), dtype=bool)
    while True:
        live = c[~(rattler[c[:, 0]] | rattler[c[:, 1]])]
        new = (np.bincount(live.ravel(), minlength=int(n)) < dim + 1) & ~rattler
        if not new.any():
            return rattler
        rattler |= new


class Coordination(NamedTuple):
    """Coordination of a contact network: z = 2N_c/N, z over the rattler-free particles
    (0 if all are rattlers), δz = 2D − z_rattler_free (None if all are rattlers: there is
    no network to measure), and the number of rattlers."""

    z: float
    z_rattler_free: float
    delta_z: float | None
    n_rattlers: int


def delta_z(n: int, contacts: npt.ArrayLike, dim: int) -> Coordination:
    """δz = 2D − z of the rattler-free particles, with raw and rattler-free z (docs/observables.md)."""
    rat = rattlers(n, contacts, dim)
    c = _contacts(contacts, int(n))
    n_rf = int(n) - int(rat.sum())
    z_rf = 2.0 * float(np.sum(~(rat[c[:, 0]] | rat[c[:, 1]]))) / n_rf if n_rf else 0.0
    return Coordination(2.0 * len(c) / n if n else 0.0, z_rf, 2.0 * dim - z_rf if n_rf else None, int(rat.sum()))


def pair_gaps(
    positions: npt.ArrayLike, radii: npt.ArrayLike, box_length: float, lees_edwards_offset: float, cutoff: float
) -> pa.Table:
    """Gaps h = |r_ik| − a_i − a_k of the pairs with h < ``cutoff`` in a Lees–Edwards box.

    r_ik is the engine's minimum image of R_k − R_i (y wrapped first, shifting x by the
    offset, then x and z). Candidates come from a k-d tree over the 3^D periodic copies of
    the wrapped particles. This is exact when cutoff + 2 max(a) < L/2, which is required:
    then a pair has at most one image that close, the one the minimum image picks.

    Returns
    -------
    pyarrow.Table
        ``i`` < ``k`` and ``gap`` (contacts and overlaps, gap ≤ 0, included), sorted by (i, k).
    """
    L, off = float(box_length), float(lees_edwards_offset)
    pos = _configuration(positions, L, off)
    n, dim = pos.shape
    a = _values(radii, "radii")
    _check(a.size == n and bool(np.all(np.isfinite(a) & (a > 0))), "radii", _short(a), f"{n} finite values > 0")
    reach = cutoff + 2 * float(a.max(initial=0.0))
    allowed = f"a number > 0 with cutoff + 2 max(radius) < box_length / 2 = {L / 2}"
    _check(math.isfinite(cutoff) and cutoff > 0 and reach < L / 2, "cutoff", cutoff, allowed)
    w = pos.copy()  # wrapped into [0, L)^D, y first
    ny = np.floor(w[:, 1] / L)
    w[:, 1] -= ny * L
    w[:, 0] -= ny * off
    for j in [0, *range(2, dim)]:
        w[:, j] -= np.floor(w[:, j] / L) * L
    off_r = off - round(off / L) * L  # the same lattice of images, |offset| ≤ L/2
    cells = np.array(list(itertools.product((-1, 0, 1), repeat=dim)), dtype=np.float64)
    shifts = cells * L
    shifts[:, 0] += cells[:, 1] * off_r
    images = (w[None, :, :] + shifts[:, None, :]).reshape(-1, dim)
    found = cKDTree(w).sparse_distance_matrix(cKDTree(images), reach * (1 + 1e-9) + 1e-12, output_type="ndarray")
    i, k = found["i"].astype(np.int64), (found["j"] % n).astype(np.int64)
    key = np.unique((i * n + k)[i < k])
    i, k = key // n, key % n
    gap = np.linalg.norm(_min_image(pos[k] - pos[i], L, off), axis=1) - a[i] - a[k]
    keep = gap < cutoff
    return pa.table({"i": i[keep], "k": k[keep], "gap": gap[keep]})


def correlation_volume_minima(response_forces: Data, response_velocities: Data, collisions: Data, *, by: Names = None) -> pa.Table:
    """The smallest force and gap inside the correlation volume of each collision with
    response fields.

    The volume is the ⌈Ω_c⌉ contacts with the largest |Δf| (Ω_c = |Δf|²/f_coll² counts the
    contacts the response spreads over) and the particles they touch. ``f_min_inside`` is
    the smallest force before the collision among those contacts, the new one (force 0)
    excluded; ``h_min_inside`` is the smallest gap between two of those particles that are
    not in contact (pairs with gap ≤ 1e-9 are contacts). Singular collisions have no
    response and drop out.

    Returns
    -------
    pyarrow.Table
        ``by...``, ``id``, ``omega_c``, ``n_inside`` (contacts), ``f_min_inside``,
        ``h_min_inside`` (null without a non-contact pair inside the cut-off of 0.5 diameters).
    """
    keys = _names(by)
    rf, rv, c = _frame(response_forces, "response_forces"), _frame(response_velocities, "response_velocities"), _frame(collisions, "collisions")
    _require(rf, [*keys, "id", "i", "k", "force", "delta_f"], "response_forces")
    _require(c, [*keys, "id", "omega_c"], "collisions")
    oc = c.select(*keys, "id", "omega_c").filter(_finite("omega_c"))
    rows = []
    for key, part in rf.join(oc, on=[*keys, "id"]).group_by([*keys, "id"], maintain_order=True):
        omega = float(part["omega_c"][0])
        n_in = max(1, min(part.height, int(math.ceil(omega))))
        inside = part.sort(pl.col("delta_f").abs(), descending=True).head(n_in)
        old = inside.filter(pl.col("force") > 0)
        sel = [pl.col(name) == value for name, value in zip([*keys, "id"], key)]
        v = rv.filter(*sel).sort("particle")
        axes = [x for x in ("x", "y", "z") if x in v.columns]
        gaps = pair_gaps(v.select(axes).to_numpy(), v["radius"].to_numpy(), float(v["box_length"][0]),
                         float(v["lees_edwards_offset"][0]), 0.5 * 2 * float(v["radius"].mean()))  # type: ignore[arg-type]
        members = np.unique(inside.select("i", "k").to_numpy())
        g = pl.from_arrow(gaps)
        assert isinstance(g, pl.DataFrame)
        g = g.filter(pl.col("i").is_in(members) & pl.col("k").is_in(members) & (pl.col("gap") > 1e-9))
        rows.append({
            **dict(zip([*keys, "id"], key)),
            "omega_c": omega,
            "n_inside": n_in,
            "f_min_inside": float(old["force"].min()) if old.height else None,  # type: ignore[arg-type]
            "h_min_inside": float(g["gap"].min()) if g.height else None,  # type: ignore[arg-type]
        })
    _check(len(rows) > 0, "response_forces", "no collision with a response", "the response fields of at least one regular collision")
    return pl.DataFrame(rows).to_arrow()


def constraint_matrix(
    positions: npt.ArrayLike, box_length: float, lees_edwards_offset: float, contacts: npt.ArrayLike
) -> sp.csr_matrix:
    """S (N_c × ND, CSR), as ``Simulation.constraint_matrix``: row c holds −n_c in i's block
    and +n_c in k's, n_c the unit vector from i to the minimum image of k."""
    L, off = float(box_length), float(lees_edwards_offset)
    pos = _configuration(positions, L, off)
    n, dim = pos.shape
    c = _contacts(contacts, n)
    d = _min_image(pos[c[:, 1]] - pos[c[:, 0]], L, off)
    norm = np.linalg.norm(d, axis=1)
    _check(bool(np.all(norm > 0)), "contacts", "a pair at zero distance", "pairs at distinct positions")
    unit = d / norm[:, None]
    rows = np.repeat(np.arange(len(c)), 2 * dim)
    cols = np.concatenate([c[:, :1] * dim + np.arange(dim), c[:, 1:] * dim + np.arange(dim)], axis=1).ravel()
    vals = np.concatenate([-unit, unit], axis=1).ravel()
    return sp.csr_matrix((vals, (rows, cols)), shape=(len(c), n * dim))


def spectrum(
    positions: npt.ArrayLike,
    box_length: float,
    lees_edwards_offset: float,
    contacts: npt.ArrayLike,
    *,
    k: int | None = None,
    method: Literal["auto", "dense", "sparse"] = "auto",
) -> Array:
    """Eigenvalues λ of N = S Sᵀ (S of :func:`constraint_matrix`), ascending.

    ``"dense"``: ``numpy.linalg.eigvalsh``, all of them or the ``k`` smallest. ``"sparse"``:
    the ``k`` smallest by shift-invert Lanczos (``scipy.sparse.linalg.eigsh`` about
    σ = −1e−6, so that a singular N, with states of self-stress, still factorises).
    ``"auto"``: dense when N_c ≤ 3000, else sparse (which needs ``k``).
    """
    S = constraint_matrix(positions, box_length, lees_edwards_offset, contacts)
    nc = S.shape[0]
    _check(method in ("auto", "dense", "sparse"), "method", method, '"auto", "dense" or "sparse"')
    _check(k is None or (_is_int(k) and 1 <= k <= nc), "k", k, f"None or an integer in [1, N_c = {nc}]")
    if method == "sparse" or (method == "auto" and nc > _DENSE_MAX):
        _check(k is not None and k < nc, "k", k, f"an integer in [1, N_c = {nc}) for the sparse method")
        v0 = np.random.default_rng(0).standard_normal(nc)  # ARPACK's start, fixed
        lam = spla.eigsh((S @ S.T).tocsc(), k=k, sigma=-1e-6, which="LM", v0=v0, return_eigenvectors=False)
        return np.sort(lam)
    lam = np.linalg.eigvalsh((S @ S.T).toarray()) if nc else np.zeros(0)
    return lam if k is None else lam[:k]


def _frequencies(eigenvalues: npt.ArrayLike, tol: float) -> Array:
    lam = _values(eigenvalues, "eigenvalues")
    ok = lam.size > 0 and bool(np.all(np.isfinite(lam)))
    _check(ok, "eigenvalues", _short(lam), "a non-empty array of finite values")
    omega = np.sqrt(lam[lam > tol * lam.max()])
    _check(omega.size > 0, "eigenvalues", _short(lam), f"some above tol × max λ = {tol * lam.max():.3g}")
    return omega


def density_of_states(eigenvalues: npt.ArrayLike, *, bins: Bins = 30, tol: float = 1e-10) -> pa.Table:
    """D(ω) of ω = √λ: density per unit ω, normalised over the non-zero modes.

    Eigenvalues ≤ ``tol`` × max λ are zero modes (states of self-stress) and are dropped.
    ``bins``: a number of geometric bins between the smallest and largest ω, or the edges.
    Returns ``low``, ``high``, ``center`` (geometric), ``density`` and ``count``.
    """
    omega = _frequencies(eigenvalues, tol)
    edges = _edges(bins, float(omega.min()), float(omega.max()), log=True)
    return _histogram(omega, edges, omega.size, log=True)


def onset_frequency(
    eigenvalues: npt.ArrayLike,
    *,
    fraction: float = 0.5,
    plateau: tuple[float, float] = (0.5, 1.5),
    bins: int = 40,
    tol: float = 1e-10,
) -> float:
    """ω*, where D(ω) rises to ``fraction`` of its plateau value.

    D(ω) is :func:`density_of_states` with ``bins`` geometric bins, and the plateau value
    the median of D over the bins whose centres lie in ``plateau``. ω* is the lower end of
    the run of bins with D ≥ ``fraction`` × plateau that leads up to the plateau window
    (isolated soft modes further down do not count), interpolated linearly in log ω between
    the last bin under that level and the next (the first centre if no bin is under it).
    """
    _check(0 < fraction <= 1, "fraction", fraction, "a number in (0, 1]")
    t = density_of_states(eigenvalues, bins=bins, tol=tol)
    w, dens = t["center"].to_numpy(), t["density"].to_numpy()
    inside = (w >= plateau[0]) & (w <= plateau[1])
    _check(bool(inside.any()), "plateau", plateau, f"a range of ω holding bin centres ({w[0]:.3g}..{w[-1]:.3g})")
    level = fraction * float(np.median(dens[inside]))
    under = np.flatnonzero((dens < level) & (np.arange(w.size) < np.argmax(inside)))
    if under.size == 0:
        return float(w[0])
    j = int(under[-1])
    s = (level - dens[j]) / (dens[j + 1] - dens[j]) if dens[j + 1] >= level else 1.0
    return float(np.exp(np.log(w[j]) + s * (np.log(w[j + 1]) - np.log(w[j]))))


# --------------------------------------------------------------------------- distributions


def force_distribution(forces: npt.ArrayLike, pressure: npt.ArrayLike, *, bins: Bins = 50) -> pa.Table:
    """P(f/p), a histogram density.

    ``pressure``: a number, or one per force (each snapshot's). ``bins``: a number of linear
    bins from 0 to the largest f/p, or the edges. The density is normalised by the number of
    forces given, so it integrates to the fraction inside the edges. Give the rattler-free
    contacts (:func:`rattlers`) for the seed's P(f). Returns ``low``, ``high``, ``center``
    (arithmetic), ``density`` and ``count``.
    """
    f = _values(forces, "forces")
    _check(f.size > 0 and bool(np.all(np.isfinite(f))), "forces", _short(f), "a non-empty array of finite values")
    p = _values(pressure, "pressure")
    _check(p.size in (1, f.size) and bool(np.all(np.isfinite(p) & (p > 0))), "pressure", _short(p),
           f"finite values > 0, one or {f.size}")
    r = f / p
    return _histogram(r, _edges(bins, 0.0, float(r.max()) if r.max() > 0 else 1.0, log=False), r.size, log=False)


def _cumulative_exponent(
    window: Array, edge: float, n_boot: int, confidence: float, seed: Seed
) -> tuple[float, float, float]:
    """α of C(v)/C(edge) = (v/edge)^α by maximum likelihood from the values below ``edge``,
    α = n / Σ log(edge/v), with a bootstrap interval over these values (the edge held)."""
    logs = np.log(edge / window)[:, None]
    alpha = window.size / float(logs.sum())
    boot = window.size / _resample_sums(logs, n_boot, np.random.default_rng(seed))[:, 0]
    return (alpha, *_quantiles(boot, confidence))


def _exponent_row(value: float, low: float, high: float, n: int, edge_name: str, edge: float) -> pa.Table:
    return pa.table(
        {
            "exponent": [value],
            "exponent_low": [low],
            "exponent_high": [high],
            "n_points": pa.array([n], pa.int64()),
            edge_name: [edge],
        }
    )


def small_force_exponent(
    forces: npt.ArrayLike,
    *,
    f_max_fraction: float = 0.05,
    n_boot: int = 1000,
    confidence: float = 0.95,
    seed: Seed = 0,
) -> pa.Table:
    """θ of P(f) ~ f^θ at small f, from the cumulative distribution C(f) ~ f^(1+θ).

    The window is the ``f_max_fraction`` smallest positive forces (forces ≤ 0 are dropped),
    below f_max, the next force; on it C(f)/C(f_max) = (f/f_max)^(1+θ) is fitted by maximum
    likelihood, 1 + θ = n / Σ log(f_max/f). Scale-free: f and f/p give the same θ.

    Returns
    -------
    pyarrow.Table
        One row: ``exponent`` θ, ``exponent_low``, ``exponent_high`` (bootstrap over the
        window), ``n_points`` (in the window) and ``f_max``.
    """
    _boot_options(n_boot, confidence)
    _check(0 < f_max_fraction < 1, "f_max_fraction", f_max_fraction, "a number in (0, 1)")
    f = _values(forces, "forces")
    f = np.sort(f[np.isfinite(f) & (f > 0)])
    m = math.ceil(f_max_fraction * f.size)
    allowed = f"a fraction of the {f.size} positive forces that holds >= 2 of them and not all"
    _check(2 <= m < f.size, "f_max_fraction", f_max_fraction, allowed)
    alpha, lo, hi = _cumulative_exponent(f[:m], float(f[m]), n_boot, confidence, seed)
    return _exponent_row(alpha - 1, lo - 1, hi - 1, m, "f_max", float(f[m]))


def gap_distribution(
    gaps: npt.ArrayLike, *, bins: Bins = 20, h_min: float = 1e-9, h_max: float = 0.1
) -> pa.Table:
    """P(h) at small positive gaps h, on logarithmic bins.

    Gaps ≤ ``h_min`` are contacts and are dropped. ``bins``: a number of geometric bins from
    the smallest gap left to ``h_max``, or the edges. The density is normalised by the number
    of gaps > h_min given. Returns ``low``, ``high``, ``center`` (geometric), ``density``
    and ``count``.
    """
    h = _values(gaps, "gaps")
    h = h[np.isfinite(h) & (h > h_min)]
    _check(h.size > 0 and float(h.min()) < h_max, "h_max", h_max, "a number above the smallest gap > h_min")
    return _histogram(h, _edges(bins, float(h.min()), h_max, log=True), h.size, log=True)


def small_gap_exponent(
    gaps: npt.ArrayLike,
    *,
    h_min: float = 1e-9,
    h_max: float = 0.01,
    n_boot: int = 1000,
    confidence: float = 0.95,
    seed: Seed = 0,
) -> pa.Table:
    """γ of P(h) ~ h^−γ at small h, from the cumulative distribution C(h) ~ h^(1−γ).

    The window is h_min < h ≤ ``h_max`` (gaps ≤ h_min are contacts); on it C(h)/C(h_max) =
    (h/h_max)^(1−γ) is fitted by maximum likelihood, neglecting the mass below h_min.

    Returns
    -------
    pyarrow.Table
        One row: ``exponent`` γ, ``exponent_low``, ``exponent_high`` (bootstrap over the
        window), ``n_points`` (in the window) and ``h_max``.
    """
    _boot_options(n_boot, confidence)
    _check(0 <= h_min < h_max, "h_max", h_max, f"a number > h_min = {h_min} >= 0")
    h = _values(gaps, "gaps")
    h = h[np.isfinite(h) & (h > h_min) & (h <= h_max)]
    _check(h.size >= 2, "h_max", h_max, "a window (h_min, h_max] holding >= 2 gaps")
    alpha, lo, hi = _cumulative_exponent(h, h_max, n_boot, confidence, seed)
    return _exponent_row(1 - alpha, 1 - hi, 1 - lo, h.size, "h_max", h_max)


def tail_index(
    values: npt.ArrayLike,
    *,
    top_fraction: float = 0.01,
    n_boot: int = 1000,
    confidence: float = 0.95,
    seed: Seed = 0,
) -> pa.Table:
    """α of a heavy upper tail, P(X > x) ~ x^−α, by the Hill estimator.

    The window is the ``top_fraction`` largest positive values, above x_min, the next value;
    on it P(X > x)/P(X > x_min) = (x/x_min)^−α is fitted by maximum likelihood, α = n / Σ
    log(x/x_min). The mean of X exists for α > 1 and its variance for α > 2: below 2 a
    sample's mean is carried by its few largest values and converges slowly (Ω_c near
    jamming: use ``fit_vs(..., average="geometric")`` for the typical value).

    Returns
    -------
    pyarrow.Table
        One row: ``exponent`` α, ``exponent_low``, ``exponent_high`` (bootstrap over the
        window, which treats its values as independent), ``n_points`` (in the window) and
        ``x_min``.
    """
    _boot_options(n_boot, confidence)
    _check(0 < top_fraction < 1, "top_fraction", top_fraction, "a number in (0, 1)")
    x = _values(values, "values")
    x = np.sort(x[np.isfinite(x) & (x > 0)])[::-1]
    m = math.ceil(top_fraction * x.size)
    allowed = f"a fraction of the {x.size} positive values that holds >= 2 of them and not all"
    _check(2 <= m < x.size, "top_fraction", top_fraction, allowed)
    # the upper tail of x is the lower one of 1/x: C(1/x)/C(1/x_min) = (x_min/x)^α
    alpha, lo, hi = _cumulative_exponent(1.0 / x[:m], 1.0 / float(x[m]), n_boot, confidence, seed)
    return _exponent_row(alpha, lo, hi, m, "x_min", float(x[m]))


# ---------------------------------------------------------------------------- correlations


def _matched_lags(df: pl.DataFrame, lag: str) -> pl.DataFrame:
    """Lags rounded to 9 significant digits of the largest, so that origins share them
    despite the round-off of strain − origin."""
    top = df[lag].abs().max()
    top = float(top) if isinstance(top, (int, float)) and top > 0 else 1.0
    return df.with_columns(pl.col(lag).round(max(0, 9 - math.floor(math.log10(top)))))


def decorrelation(vc: Data, *, by: Names = None, lag: str = "lag", c: str = "c") -> pa.Table:
    """Mean velocity correlation C(lag) over origins, per group.

    Returns ``by...``, ``lag``, ``c_mean``, ``c_sem`` and ``n_origins`` (rows at that lag),
    sorted by group and lag.
    """
    df = _frame(vc, "vc")
    keys = _names(by)
    _require(df, [*keys, lag, c], "vc")
    df = _matched_lags(df.select(*keys, lag, c).filter(_finite(lag, c)), lag)
    out = df.group_by([*keys, lag]).agg(
        c_mean=pl.col(c).mean(), c_sem=pl.col(c).std() / pl.len().sqrt(), n_origins=pl.len().cast(pl.Int64)
    )
    return out.sort([*keys, lag]).to_arrow()


def _decay_rate(lags: Array, curves: Array, c_min: float) -> tuple[Array, Array]:
    """1/γ_d of C = exp(−lag/γ_d) per row of ``curves``, by least squares on log C over the
    lags from the first up to the first where C ≤ c_min; and the number of lags used."""
    window = np.cumprod(np.isfinite(curves) & (curves > c_min), axis=-1).astype(bool)
    logc = np.log(np.where(window, curves, 1.0))
    q = np.sum(window * lags**2, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        rate = np.where(q > 0, -np.sum(window * lags * logc, axis=-1) / q, np.nan)
    return rate, window.sum(axis=-1)


def decorrelation_strain(
    vc: Data,
    *,
    by: Names = None,
    c_min: float = 0.2,
    n_boot: int = 1000,
    confidence: float = 0.95,
    seed: Seed = 0,
    origin: str = "origin",
    lag: str = "lag",
    c: str = "c",
) -> pa.Table:
    """Decorrelation strain γ_d of C(lag) = exp(−lag/γ_d), per group.

    The fit is least squares on log C̄ (C̄ the mean over origins) through C(0) = 1, over the
    lags from the smallest up to the first where C̄ ≤ ``c_min``; its interval comes from a
    bootstrap over origins.

    Returns
    -------
    pyarrow.Table
        ``by...``, ``decorrelation_strain`` (NaN if C̄ does not decay), ``_low``, ``_high``
        (inf where resampled C̄ do not decay), ``n_origins`` and ``n_lags`` (in the window).
    """
    _boot_options(n_boot, confidence)
    _check(0 < c_min < 1, "c_min", c_min, "a number in (0, 1)")
    df = _frame(vc, "vc")
    keys = _names(by)
    _require(df, [*keys, origin, lag, c], "vc")
    df = _matched_lags(df.select(*keys, origin, lag, c).filter(_finite(lag, c)), lag)
    _check(df.height > 0, "vc", "a table without finite rows", "a table with finite lag and c")
    rng = np.random.default_rng(seed)
    rows = []
    parts = df.sort([*keys, origin, lag]).group_by(keys, maintain_order=True) if keys else [((), df)]
    for key, part in parts:
        lags, at_lag = np.unique(part[lag].to_numpy(), return_inverse=True)
        origins, at_origin = np.unique(part[origin].to_numpy(), return_inverse=True)
        stats = np.zeros((origins.size, 2 * lags.size))  # per origin: C at each lag, and 1 where given
        stats[at_origin, at_lag] = part[c].to_numpy()
        stats[at_origin, lags.size + at_lag] = 1.0
        sums = np.vstack([stats.sum(axis=0), _resample_sums(stats, n_boot, rng)])
        with np.errstate(invalid="ignore", divide="ignore"):
            rate, used = _decay_rate(lags, sums[:, : lags.size] / sums[:, lags.size :], c_min)
        r_lo, r_hi = _quantiles(rate[1:], confidence)
        rows.append(
            {
                **dict(zip(keys, key)),
                "decorrelation_strain": 1 / rate[0] if rate[0] > 0 else math.nan,
                "decorrelation_strain_low": 1 / r_hi if r_hi > 0 else math.inf,
                "decorrelation_strain_high": 1 / r_lo if r_lo > 0 else math.inf,
                "n_origins": origins.size,
                "n_lags": int(used[0]),
            }
        )
    return pl.DataFrame(rows).with_columns(pl.col("n_origins", "n_lags").cast(pl.Int64)).to_arrow()


def stationarity(
    collisions: Data,
    openings: Data | None = None,
    *,
    by: Names = None,
    id: str = "id",
    collision: str = "collision",
    n_opened: str = "n_opened",
) -> pa.Table:
    """Contacts opened per collision: ≈ 1 in a steady state, where each new contact makes
    another one open (the seed).

    Returns
    -------
    pyarrow.Table
        Per group: ``by...``, ``n_collisions`` (rows), ``opened_at_collision`` (mean
        ``n_opened``) and ``opened_at_collision_sem``; with ``openings``, also
        ``opened_between`` (openings between the first and the last collision logged, by
        event ``id``), ``opened_between_per_collision`` (over the collisions in between, by
        the ``collision`` counter, so that a table of every k-th collision will do) and
        ``opened_per_collision``, the sum of the two rates.
    """
    df = _frame(collisions, "collisions")
    keys = _names(by)
    _require(df, [*keys, id, collision, n_opened], "collisions")
    group = keys or ["_all"]
    opened = pl.col(n_opened).cast(pl.Float64)
    out = df.with_columns(_all=pl.lit(0)).group_by(group).agg(
        n_collisions=pl.len().cast(pl.Int64),
        opened_at_collision=opened.mean(),
        opened_at_collision_sem=opened.std() / pl.len().sqrt(),
        _id0=pl.col(id).min(),
        _id1=pl.col(id).max(),
        _span=(pl.col(collision).max() - pl.col(collision).min()).cast(pl.Float64),
    )
    if openings is not None:
        op = _frame(openings, "openings")
        _require(op, [*keys, id], "openings")
        op = op.with_columns(_all=pl.lit(0)).select(*group, pl.col(id).alias("_op"))
        inside = (pl.col("_op") > pl.col("_id0")) & (pl.col("_op") < pl.col("_id1"))
        between = out.join(op, on=group).group_by(group).agg(opened_between=inside.sum().cast(pl.Int64))
        per = pl.when(pl.col("_span") > 0).then(pl.col("opened_between") / pl.col("_span"))
        out = (
            out.join(between, on=group, how="left")
            .with_columns(pl.col("opened_between").fill_null(0))
            .with_columns(opened_between_per_collision=per)
            .with_columns(opened_per_collision=pl.col("opened_at_collision") + per)
        )
    return out.sort(group).drop("_id0", "_id1", "_span", *([] if keys else ["_all"])).to_arrow()


#: What :func:`stationarity_test` tests by default: the timeseries columns of φ, the
#: rattler-free z, μ and Σ V_na² (the run's ``timeseries`` table).
STATIONARY_COLUMNS = ("phi", "z_rattler_free", "mu", "vna2")


def _integrated_autocorrelation(x: Array) -> float:
    """τ_int = 1/2 + Σ_t ρ(t) in samples, summed up to the first lag M ≥ 5 τ_int(M) (Sokal's
    window), or over every lag if there is none (a drift: then τ_int is of the series' length).
    Exponential decay over τ samples gives τ_int ≈ τ; a constant series gives 1/2."""
    n = x.size
    d = x - x.mean()
    var = float(d @ d)
    if var == 0.0:
        return 0.5
    f = np.fft.rfft(d, 2 * n)
    rho = np.fft.irfft(f * np.conj(f))[:n] / var
    tau = 0.5 + np.cumsum(rho[1:])
    lags = np.arange(1, n)
    ok = lags >= 5.0 * tau
    return float(tau[np.argmax(ok)] if ok.any() else tau[-1])


def _line_fit(x: Array, y: Array) -> tuple[float, float, float]:
    """Least-squares slope, intercept and sum of squared residuals."""
    slope, icpt = np.polyfit(x, y, 1)
    r = y - (slope * x + icpt)
    return float(slope), float(icpt), float(r @ r)


def _z(num: float, se: float) -> float:
    """|num| in units of se; 0 for 0/0 (a constant), inf for a non-zero over 0."""
    return abs(num) / se if se > 0 else (0.0 if num == 0 else math.inf)


def stationarity_test(
    timeseries: Data,
    *,
    by: Names = None,
    columns: Sequence[str] = STATIONARY_COLUMNS,
    tolerance: float = 2.5,
    factor: float = 10.0,
    blocks: int = 5,
    strain: str = "strain",
) -> pa.Table:
    """Whether each group's series is stationary over its strain window.

    The window is split into two halves A and B of equal strain, each into ``blocks`` strain
    blocks; a mean's standard error is that of its block means. It passes when, for every
    column,

    - the means of A and B differ by at most ``tolerance`` times sqrt(SE_A² + SE_B²);
    - the trend over B (the least-squares slope of its block means) is at most ``tolerance``
      times its standard error, from the scatter of both halves' block means about their own
      lines;

    and the window is at least ``factor`` times the decorrelation strain (the largest
    integrated autocorrelation strain of the columns over the window; a drift makes it as long
    as the window). With the defaults a block is then longer than the decorrelation strain, so
    that the block means are nearly independent.

    Returns
    -------
    pyarrow.Table
        Per group: ``by...``, ``passed``, ``window`` (the strain spanned), ``n_samples``,
        ``decorrelation_strain``, ``decorrelated`` and, per column c, ``c_difference`` (|B − A|
        in its standard error), ``c_trend`` (B's slope in its standard error) and
        ``c_decorrelation_strain`` (its integrated autocorrelation strain over the window).
    """
    _check(math.isfinite(tolerance) and tolerance > 0, "tolerance", tolerance, "a finite number > 0")
    _check(math.isfinite(factor) and factor > 0, "factor", factor, "a finite number > 0")
    _check(_is_int(blocks) and blocks >= 3, "blocks", blocks, "an integer >= 3 (a trend needs a residual)")
    _check(len(columns) > 0, "columns", columns, "at least one column name")
    df = _frame(timeseries, "timeseries")
    keys = _names(by)
    _require(df, [*keys, strain, *columns], "timeseries")
    df = df.select(*keys, strain, *columns).filter(_finite(strain, *columns))
    rows = []
    parts = df.sort([*keys, strain]).group_by(keys, maintain_order=True) if keys else [((), df.sort(strain))]
    for key, part in parts:
        s = part[strain].to_numpy()
        where = f"the group {dict(zip(keys, key))}" if keys else "the series"
        _check(s.size >= 2 * blocks and s[-1] > s[0], "timeseries", f"{s.size} finite samples in {where}",
               f"at least 2 * blocks = {2 * blocks} samples over a strain window")
        span = float(s[-1] - s[0])
        label = np.minimum(np.floor((s - s[0]) / span * 2 * blocks), 2 * blocks - 1).astype(np.int64)
        counts = np.bincount(label, minlength=2 * blocks)
        _check(bool(np.all(counts > 0)), "timeseries", f"a block without samples in {where}",
               f"samples spread over the window (each of its {2 * blocks} blocks holds one)")
        centres = s[0] + (np.arange(blocks) + 0.5) * span / (2 * blocks)
        row: dict[str, object] = {**dict(zip(keys, key)), "window": span, "n_samples": int(s.size)}
        ok, tau = True, 0.0
        for c in columns:
            x = part[c].cast(pl.Float64).to_numpy()
            x = x - x[0]  # exactly 0 for a constant column (fixed φ at constant volume)
            means = np.bincount(label, weights=x, minlength=2 * blocks) / counts
            a, b = means[:blocks], means[blocks:]
            se = math.sqrt((a.var(ddof=1) + b.var(ddof=1)) / blocks)
            # the slope over B; its error from the scatter of both windows' block means about
            # their own lines (2 (blocks - 2) degrees of freedom)
            slope, _, ssr_b = _line_fit(centres, b)
            ssr_a = _line_fit(centres, a)[2]
            sxx = float(((centres - centres.mean()) ** 2).sum())
            se_slope = math.sqrt((ssr_a + ssr_b) / (2 * (blocks - 2)) / sxx)
            diff, trend = _z(float(b.mean() - a.mean()), se), _z(slope, se_slope)
            row[f"{c}_difference"], row[f"{c}_trend"] = diff, trend
            ok = ok and diff <= tolerance and trend <= tolerance
            tau_c = _integrated_autocorrelation(x) * span / (s.size - 1)
            row[f"{c}_decorrelation_strain"] = tau_c
            tau = max(tau, tau_c)
        row["decorrelation_strain"] = tau
        row["decorrelated"] = span >= factor * tau
        row["passed"] = bool(ok and row["decorrelated"])
        rows.append(row)
    order = [*keys, "passed", "window", "n_samples", "decorrelation_strain", "decorrelated",
             *(f"{c}_{t}" for c in columns for t in ("difference", "trend", "decorrelation_strain"))]
    return pl.DataFrame(rows).select(order).with_columns(pl.col("n_samples").cast(pl.Int64)).to_arrow()


def drift_across_runs(
    timeseries: Data,
    *,
    runs: Names,
    by: Names = "p",
    columns: Sequence[str] = STATIONARY_COLUMNS,
    strain: str = "strain",
) -> pa.Table:
    """Whether the runs of each group share a drift: a t-test across the runs of the second
    half's mean minus the first's (halves of equal strain of each run's window).

    A run whose window is short for its slowest fluctuation fails :func:`stationarity_test`
    without a drift; over independent runs (seeds) those differences scatter about 0, while a
    transient they share (a compaction after a step in pressure, ageing) moves them together.
    The t-test uses only the scatter between the runs, so it holds however slow the runs'
    own fluctuations are.

    Returns
    -------
    pyarrow.Table
        Per group: ``by...``, ``runs`` and, per column c, ``c_drift`` (the mean over the runs
        of B − A), ``c_drift_t`` (its t statistic, ``runs`` − 1 degrees of freedom; null for
        one run) and ``c_drift_p`` (two-sided p-value), and ``drift_p``: the smallest p-value
        times the number of columns (Bonferroni), at most 1.
    """
    from scipy import stats

    df = _frame(timeseries, "timeseries")
    keys, units = _names(by), _names(runs)
    _check(len(units) > 0, "runs", runs, "one or more column names (of the runs: seed, ...)")
    _require(df, [*keys, *units, strain, *columns], "timeseries")
    df = df.select(*keys, *units, strain, *columns).filter(_finite(strain, *columns))
    half = (pl.col(strain) >= (pl.col(strain).min() + pl.col(strain).max()) / 2).over([*keys, *units])
    d = df.with_columns(second=half).group_by([*keys, *units]).agg(
        *[(pl.col(c).filter(pl.col("second")).mean() - pl.col(c).filter(~pl.col("second")).mean()).alias(c) for c in columns])
    rows = []
    for key, g in d.sort(keys).group_by(keys, maintain_order=True):
        row: dict[str, object] = {**dict(zip(keys, key)), "runs": g.height}
        ps = []
        for c in columns:
            x = g[c].drop_nulls().to_numpy()
            row[f"{c}_drift"] = float(x.mean()) if x.size else None
            t = pv = None
            if x.size >= 2:
                sd = float(x.std(ddof=1))
                t = float(x.mean() / (sd / math.sqrt(x.size))) if sd > 0 else (0.0 if x.mean() == 0 else math.inf)
                pv = float(2 * stats.t.sf(abs(t), x.size - 1))
                ps.append(pv)
            row[f"{c}_drift_t"], row[f"{c}_drift_p"] = t, pv
        row["drift_p"] = min(1.0, len(columns) * min(ps)) if ps else None
        rows.append(row)
    return pl.DataFrame(rows, schema_overrides={**{f"{c}_{k}": pl.Float64 for c in columns for k in ("drift", "drift_t", "drift_p")},
                                                "drift_p": pl.Float64}).to_arrow()


# ------------------------------------------------------------------------------ reporting


def exponent_table(fits: Mapping[str, pa.Table | FitVs]) -> pa.Table:
    """Measured exponents beside the seed's predictions.

    ``fits`` maps keys of :data:`SEED_PREDICTIONS` to one-row tables with ``exponent``,
    ``exponent_low`` and ``exponent_high`` (those of :func:`power_law_fit`, :func:`fit_vs`,
    :func:`small_force_exponent`, :func:`small_gap_exponent`). Returns a row per fit, in
    order: ``quantity`` (the key), ``relation``, ``predicted``, ``measured``, ``low``,
    ``high`` and ``deviation`` = (measured − predicted) / half-width of the interval (null
    when that is not > 0).
    """
    needed = ("exponent", "exponent_low", "exponent_high")
    rows = []
    for name, fit in fits.items():
        _check(name in SEED_PREDICTIONS, "fits key", name, f"one of {list(SEED_PREDICTIONS)}")
        t = fit.fit if isinstance(fit, FitVs) else fit
        ok = isinstance(t, pa.Table) and set(needed) <= set(t.column_names) and t.num_rows == 1
        _check(ok, f"fits[{name!r}]", type(t).__name__, "a one-row table with " + ", ".join(needed))
        b, lo, hi = (float(t[col][0].as_py()) for col in needed)
        pred = SEED_PREDICTIONS[name]
        half = (hi - lo) / 2
        deviation = (b - pred.exponent) / half if half > 0 else None
        rows.append(
            {"quantity": name, "relation": pred.relation, "predicted": pred.exponent, "measured": b,
             "low": lo, "high": hi, "deviation": deviation}
        )
    floats = [(col, pa.float64()) for col in ("predicted", "measured", "low", "high", "deviation")]
    schema = pa.schema([("quantity", pa.string()), ("relation", pa.string()), *floats])
    return pa.Table.from_pylist(rows, schema=schema)


def to_markdown(table: pa.Table, *, digits: int = 3) -> str:
    """A small table as Markdown: floats to ``digits`` significant digits (whole numbers below
    1e6 as such: a pressure of 1000 is "1000", not "1e+03"), nulls blank."""

    def number(v: float) -> str:
        text = f"{v:.{digits}g}"
        if "e+" in text and abs(v) < 1e6:
            text = f"{float(text):.0f}"
        return text

    def cell(v: object) -> str:
        if v is None:
            return ""
        return (number(v) if isinstance(v, float) else str(v)).replace("|", r"\|")

    lines = ["| " + " | ".join(table.column_names) + " |", "|" + "---|" * table.num_columns]
    lines += ["| " + " | ".join(cell(v) for v in row.values()) + " |" for row in table.to_pylist()]
    return "\n".join(lines) + "\n"
