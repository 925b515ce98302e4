"""asm_rs.analysis against synthetic data with known answers (no simulations)."""

import math

import numpy as np
import polars as pl
import pyarrow as pa
import pytest

from asm_rs import InputError
from asm_rs import analysis as A


def one(table, column):
    return table[column][0].as_py()


# ------------------------------------------------------------------------- power-law fits


@pytest.mark.parametrize("b", [0.8, -0.3])
def test_power_law_fit_recovers_exponent_and_prefactor(b):
    rng = np.random.default_rng(1)
    x = np.exp(rng.uniform(0, math.log(1000), 300))
    y = 2.5 * x**b * np.exp(0.2 * rng.standard_normal(x.size))
    fit = A.power_law_fit(x, y, n_boot=500, seed=2)
    assert fit.num_rows == 1 and one(fit, "n_points") == 300 and one(fit, "n_groups") == 300
    assert one(fit, "exponent_low") < b < one(fit, "exponent_high")
    assert abs(one(fit, "exponent") - b) < 0.03
    assert one(fit, "exponent_high") - one(fit, "exponent_low") < 0.1
    assert one(fit, "prefactor_low") < 2.5 < one(fit, "prefactor_high")
    # the point estimate is ordinary least squares in log-log
    slope, intercept = np.polyfit(np.log(x), np.log(y), 1)
    assert one(fit, "exponent") == pytest.approx(slope, rel=1e-12)
    assert one(fit, "prefactor") == pytest.approx(math.exp(intercept), rel=1e-12)


def test_power_law_interval_covers_truth_95_percent_of_draws():
    rng = np.random.default_rng(7)
    b, sigma, n = 0.8, 0.3, 40
    covered, widths, expected = 0, [], []
    for draw in range(100):
        lx = rng.uniform(0, math.log(100), n)
        y = np.exp(b * lx + sigma * rng.standard_normal(n))
        fit = A.power_law_fit(np.exp(lx), y, n_boot=200, seed=draw)
        covered += one(fit, "exponent_low") <= b <= one(fit, "exponent_high")
        widths.append(one(fit, "exponent_high") - one(fit, "exponent_low"))
        expected.append(2 * 1.96 * sigma / math.sqrt(np.sum((lx - lx.mean()) ** 2)))
    assert 0.85 <= covered / 100 <= 1.0
    # and the intervals are as wide as the normal theory says, not wider
    assert np.mean(widths) / np.mean(expected) == pytest.approx(1.0, abs=0.2)


def test_group_bootstrap_is_wider_when_noise_is_shared_within_groups():
    rng = np.random.default_rng(3)
    starts = np.geomspace(1, 1000, 20)
    x = np.concatenate([s * np.exp(rng.uniform(0, 0.2, 50)) for s in starts])
    groups = np.repeat(np.arange(20), 50)
    offset = 0.3 * rng.standard_normal(20)[groups]  # one shared offset per group
    y = x**-0.3 * np.exp(offset + 0.05 * rng.standard_normal(x.size))
    by_point = A.power_law_fit(x, y, n_boot=400, seed=1)
    by_group = A.power_law_fit(x, y, groups=groups, n_boot=400, seed=1)
    width = lambda t: one(t, "exponent_high") - one(t, "exponent_low")  # noqa: E731
    assert one(by_group, "n_groups") == 20
    assert width(by_group) > 3 * width(by_point)
    assert one(by_group, "exponent_low") < -0.3 < one(by_group, "exponent_high")


def test_power_law_fit_rejects_bad_input():
    with pytest.raises(InputError, match=r"invalid x = .*allowed is a non-empty array of finite values > 0"):
        A.power_law_fit([1.0, -2.0, 3.0], [1.0, 2.0, 3.0])
    with pytest.raises(InputError, match=r"invalid confidence = 1.5: allowed is a number in \(0, 1\)"):
        A.power_law_fit([1.0, 2.0], [1.0, 2.0], confidence=1.5)
    with pytest.raises(InputError, match="at least two distinct values"):
        A.power_law_fit([2.0, 2.0, 2.0], [1.0, 2.0, 3.0])
    with pytest.raises(InputError, match="at least 2 groups"):
        A.power_law_fit([1.0, 2.0, 3.0], [1.0, 2.0, 3.0], groups=["a", "a", "a"])


def test_strain_blocks_label_consecutive_windows():
    s = np.array([0.0, 0.1, 0.24, 0.25, 0.5, 0.74, 0.99, 1.0])
    assert A.strain_blocks(s, 4).tolist() == [0, 0, 0, 1, 2, 2, 3, 3]
    assert A.strain_blocks(s, length=0.5).tolist() == [0, 0, 0, 0, 1, 1, 1, 2]
    with pytest.raises(InputError, match="exactly one of n_blocks and length"):
        A.strain_blocks(s, 4, length=0.5)


def synthetic_collisions(rng, *, n_per_seed=200):
    """Collisions at five pressures and six seeds: δz = 2 p^-0.3, f_coll = 0.1 p^0.8, with
    lognormal noise, a shared offset per (p, seed) and 10 % singular rows (f_coll null) whose
    δz is huge (so that keeping them would bias the means)."""
    parts = []
    for p in [10.0, 30.0, 100.0, 300.0, 1000.0]:
        for seed in range(1, 7):
            run = 0.03 * rng.standard_normal()
            dz = 2 * p**-0.3 * np.exp(run + 0.1 * rng.standard_normal(n_per_seed))
            fc = 0.1 * p**0.8 * np.exp(run + 0.3 * rng.standard_normal(n_per_seed))
            singular = rng.random(n_per_seed) < 0.1
            parts.append(
                pl.DataFrame(
                    {
                        "p": np.full(n_per_seed, p),
                        "seed": np.full(n_per_seed, seed),
                        "delta_z": np.where(singular, 1e6, dz),
                        "f_coll": pl.Series(np.where(singular, np.nan, fc)).fill_nan(None),
                    }
                )
            )
    return pl.concat(parts)


def test_fit_vs_means_per_group_drop_nulls_and_fit_across_groups():
    df = synthetic_collisions(np.random.default_rng(5))
    result = A.fit_vs(df, "delta_z", "f_coll", by="p", blocks="seed", n_boot=300)
    means, fit = result
    assert isinstance(means, pa.Table) and result.fit is fit
    direct = df.drop_nulls("f_coll").group_by("p").agg(pl.col("delta_z", "f_coll").mean(), pl.len()).sort("p")
    np.testing.assert_allclose(means["x_mean"].to_numpy(), direct["delta_z"].to_numpy(), rtol=1e-12)
    np.testing.assert_allclose(means["y_mean"].to_numpy(), direct["f_coll"].to_numpy(), rtol=1e-12)
    assert means["count"].to_pylist() == direct["len"].to_list()
    assert means["n_units"].to_pylist() == [6] * 5
    assert one(fit, "n_points") == 5 and one(fit, "n_groups") == 30
    # f_coll ~ δz^(0.8 / -0.3)
    b = 0.8 / -0.3
    assert one(fit, "exponent_low") < b < one(fit, "exponent_high")
    assert abs(one(fit, "exponent") - b) < 0.15
    # the same from a LazyFrame or a pyarrow Table, and with an expression as y
    assert A.fit_vs(df.lazy(), "delta_z", "f_coll", blocks="seed", n_boot=300).fit.equals(fit)
    assert A.fit_vs(df.to_arrow(), "delta_z", "f_coll", blocks="seed", n_boot=300).fit.equals(fit)
    ratio = A.fit_vs(df, "p", pl.col("f_coll") / pl.col("p"), blocks="seed", n_boot=300).fit
    assert one(ratio, "exponent") == pytest.approx(0.8 - 1, abs=0.03)


def test_fit_vs_block_bootstrap_covers_truth_and_row_bootstrap_does_not():
    # each run has its own offset, so rows of one run are not independent
    covered = {"seed": 0, None: 0}
    for draw in range(60):
        df = synthetic_collisions(np.random.default_rng(100 + draw), n_per_seed=100)
        for blocks in covered:
            means, fit = A.fit_vs(df.drop_nulls("f_coll"), "p", "delta_z", blocks=blocks, n_boot=200)
            covered[blocks] += one(fit, "exponent_low") < -0.3 < one(fit, "exponent_high")
    assert means["x_mean"].to_pylist() == [10.0, 30.0, 100.0, 300.0, 1000.0]
    assert means["x_sem"].to_pylist() == [0.0] * 5
    assert covered["seed"] / 60 >= 0.85 and covered[None] / 60 < 0.7


def test_fit_vs_clusters_carry_the_scatter_of_seeds_that_blocks_of_one_run_miss():
    # a run's blocks share its offset (a fluctuation slower than the run): the standard error
    # of a pressure's mean is then that of the seed offsets, sigma_run / sqrt(seeds)
    seeds, blocks, sigma_run, sigma_block = 8, 10, 0.1, 0.01
    ratio: dict[bool, list[float]] = {True: [], False: []}
    for draw in range(40):
        rng = np.random.default_rng(300 + draw)
        rows = [(p, s, b, p**-0.3 * np.exp(off + sigma_block * rng.standard_normal()))
                for p in (10.0, 100.0) for s in range(seeds) for off in [sigma_run * rng.standard_normal()] for b in range(blocks)]
        df = pl.DataFrame(rows, schema=["p", "seed", "block", "delta_z"], orient="row")
        truth = df.group_by("p", "seed").agg(pl.col("delta_z").mean()).group_by("p").agg(
            pl.col("delta_z").std() / math.sqrt(seeds)).sort("p")["delta_z"].to_numpy()
        for nested in ratio:
            means = A.fit_vs(df, "p", "delta_z", blocks=["seed", "block"], clusters="seed" if nested else None, n_boot=400).means
            ratio[nested].extend(means["y_sem"].to_numpy() / truth)
    # the two-stage bootstrap: sqrt((seeds - 1) / seeds) of the truth, plus the blocks' share
    assert 0.8 < np.median(ratio[True]) < 1.05
    # the flat one over the 80 blocks: about sigma_run / sqrt(80), a third of it
    assert np.median(ratio[False]) < 0.45
    # one cluster per group: the flat bootstrap over its units
    one_seed = df.filter(pl.col("seed") == 0)
    flat = A.fit_vs(one_seed, "p", "delta_z", blocks=["seed", "block"], n_boot=4000, seed=1).means["y_sem"].to_numpy()
    nested_one = A.fit_vs(one_seed, "p", "delta_z", blocks=["seed", "block"], clusters="seed", n_boot=4000, seed=2).means["y_sem"].to_numpy()
    np.testing.assert_allclose(nested_one, flat, rtol=0.08)
    with pytest.raises(InputError, match=r"invalid clusters = 'run': allowed is columns among blocks = \['seed', 'block'\]"):
        A.fit_vs(df, "p", "delta_z", blocks=["seed", "block"], clusters="run")


def test_fit_vs_rejects_bad_input():
    df = synthetic_collisions(np.random.default_rng(6), n_per_seed=10)
    with pytest.raises(InputError, match=r"invalid y column = 'nope': allowed is one of \['p', 'seed'"):
        A.fit_vs(df, "p", "nope")
    with pytest.raises(InputError, match="invalid data = dict"):
        A.fit_vs({"p": [1.0]}, "p", "delta_z")
    with pytest.raises(InputError, match="at least 2 groups"):
        A.fit_vs(df.filter(pl.col("p") == 10.0), "p", "delta_z")


def test_log_binned_equals_direct_numpy():
    x = np.array([1.0, 1.5, 3.0, 4.0, 9.0, 11.0, 30.0, 80.0, 99.0, 100.0, -1.0, 5.0])
    y = np.array([2.0, 4.0, 1.0, 3.0, 5.0, 7.0, 9.0, 2.0, 4.0, 6.0, 1e9, np.nan])
    g = np.array(["a", "a", "a", "b", "a", "b", "a", "a", "b", "b", "a", "a"])
    df = pl.DataFrame({"x": x, "y": y, "g": g})
    out = A.log_binned(df, "x", "y", bins=2, by="g", min_count=1)
    edges = np.geomspace(1.0, 100.0, 3)  # the positive finite rows span 1 .. 100
    expected = []
    for grp in ["a", "b"]:
        for j in range(2):
            hi_ok = x <= edges[j + 1] if j == 1 else x < edges[j + 1]
            sel = (g == grp) & (x >= edges[j]) & hi_ok & np.isfinite(y) & (x > 0)
            if sel.any():
                ys = y[sel]
                sem = ys.std(ddof=1) / math.sqrt(ys.size) if ys.size > 1 else None
                expected.append((grp, math.exp(np.log(x[sel]).mean()), ys.mean(), sem, int(sel.sum())))
    got = list(zip(*(out[c].to_pylist() for c in ["g", "x_mean", "y_mean", "y_sem", "count"])))
    assert len(got) == len(expected) == 4
    for row, ref in zip(got, expected):
        assert row[0] == ref[0] and row[4] == ref[4]
        np.testing.assert_allclose([row[1], row[2]], [ref[1], ref[2]], rtol=1e-12)
        assert (row[3] is None and ref[3] is None) or row[3] == pytest.approx(ref[3], rel=1e-12)
    # min_count drops bins; explicit edges drop what lies outside them
    assert A.log_binned(df, "x", "y", bins=2, by="g", min_count=3)["count"].to_pylist() == [4, 3]
    edged = A.log_binned(df.to_arrow(), "x", "y", bins=[2.0, 10.0], min_count=1)
    assert edged["count"].to_pylist() == [3] and edged["y_mean"].to_pylist() == [3.0]


# -------------------------------------------------------------------------- distributions


@pytest.mark.parametrize("theta", [0.44, 1.0])
def test_small_force_exponent_recovers_theta(theta):
    # P(f) ∝ f^θ exp(−f) is the Gamma(1 + θ) law
    f = np.random.default_rng(11).gamma(1 + theta, size=200_000)
    fit = A.small_force_exponent(f, f_max_fraction=0.01, n_boot=300)
    assert one(fit, "n_points") == 2000
    assert one(fit, "exponent_low") < theta < one(fit, "exponent_high")
    assert abs(one(fit, "exponent") - theta) < 0.08
    assert one(fit, "f_max") == pytest.approx(np.quantile(f, 0.01), rel=1e-3)


def test_force_distribution_is_a_normalised_density_of_f_over_p():
    f = 50.0 * np.random.default_rng(2).gamma(1.44, size=100_000)
    t = A.force_distribution(f, 50.0, bins=40)
    width = t["high"].to_numpy() - t["low"].to_numpy()
    assert np.sum(t["density"].to_numpy() * width) == pytest.approx(1.0)
    assert t["low"][0].as_py() == 0.0 and t["high"][-1].as_py() == pytest.approx(f.max() / 50.0)
    # against the Gamma(1.44) density at the bin centres where it is well sampled
    c, d = t["center"].to_numpy(), t["density"].to_numpy()
    pdf = c**0.44 * np.exp(-c) / math.gamma(1.44)
    sel = (c > 0.3) & (c < 4)
    np.testing.assert_allclose(d[sel], pdf[sel], rtol=0.1)


def sample_gaps(rng, n, gamma=0.38, h0=0.05):
    """P(h) ∝ h^−γ below h0, continued by its value at h0 up to h = 1, plus contacts at
    h ≈ 1e-13."""
    small = h0 / (1 - gamma) / (h0 / (1 - gamma) + 1 - h0)  # the mass below h0
    u = rng.random(n)
    h = np.where(u < small, h0 * (u / small) ** (1 / (1 - gamma)), rng.uniform(h0, 1.0, n))
    return np.concatenate([h, np.full(n // 10, 1e-13)])


def test_small_gap_exponent_recovers_gamma():
    h = sample_gaps(np.random.default_rng(4), 100_000)
    fit = A.small_gap_exponent(h, h_max=0.02, n_boot=300)
    assert one(fit, "exponent_low") < 0.38 < one(fit, "exponent_high")
    assert abs(one(fit, "exponent") - 0.38) < 0.04
    assert one(fit, "n_points") == int(np.sum((h > 1e-9) & (h <= 0.02)))
    # a window reaching into the flat part is biased towards γ = 0 (its exponent)
    wide = A.small_gap_exponent(h, h_max=0.5, n_boot=300)
    assert one(wide, "exponent_high") < 0.3


def test_tail_index_recovers_a_pareto_tail_above_a_lognormal_body():
    rng = np.random.default_rng(12)
    # a lognormal body with 3 % of the values in a Pareto tail of index 1.6 above 20
    body = np.exp(0.3 * rng.standard_normal(97_000)) * 5.0
    tail = 20.0 * rng.random(3_000) ** (-1 / 1.6)
    x = np.concatenate([body, tail, [np.nan, -1.0, 0.0]])
    fit = A.tail_index(x, top_fraction=0.02, n_boot=300)
    assert one(fit, "exponent_low") < 1.6 < one(fit, "exponent_high")
    assert abs(one(fit, "exponent") - 1.6) < 0.1
    assert one(fit, "n_points") == 2000 and one(fit, "x_min") > 20.0
    # the lognormal alone has no power-law tail: its local index is large
    assert one(A.tail_index(body, top_fraction=0.01, n_boot=100), "exponent") > 5
    with pytest.raises(InputError, match=r"invalid top_fraction = 1.5: allowed is a number in \(0, 1\)"):
        A.tail_index(x, top_fraction=1.5)


def test_fit_vs_geometric_average_is_the_typical_value_and_ignores_a_tail():
    rng = np.random.default_rng(13)
    rows = []
    for p in (10.0, 100.0, 1000.0):
        typical = p**0.3 * np.exp(0.5 * rng.standard_normal(4000))
        # a tail whose weight grows with p moves the mean, not the typical value
        heavy = rng.random(4000) < 0.002 * math.log10(p) ** 2
        rows.append(pl.DataFrame({"p": p, "seed": rng.integers(0, 4, 4000), "y": np.where(heavy, typical * 200, typical)}))
    df = pl.concat(rows)
    geo = A.fit_vs(df, "p", "y", blocks="seed", average="geometric", n_boot=200)
    direct = df.group_by("p").agg(pl.col("y").log().mean().exp()).sort("p")["y"].to_numpy()
    np.testing.assert_allclose(geo.means["y_mean"].to_numpy(), direct, rtol=1e-12)
    assert one(geo.fit, "exponent") == pytest.approx(0.3, abs=0.03)
    assert one(A.fit_vs(df, "p", "y", blocks="seed", n_boot=200).fit, "exponent") > 0.5
    with pytest.raises(InputError, match=r"invalid average = 'median': allowed is 'arithmetic' or 'geometric'"):
        A.fit_vs(df, "p", "y", average="median")  # type: ignore[arg-type]
    with pytest.raises(InputError, match=r"invalid y = <Expr .*> 0 in every finite row"):
        A.fit_vs(df, "p", pl.col("y") - 2.0, average="geometric")


def test_gap_distribution_slope_is_minus_gamma():
    h = sample_gaps(np.random.default_rng(8), 100_000)
    t = A.gap_distribution(h, bins=15, h_max=0.05)
    assert sum(t["count"].to_pylist()) == int(np.sum((h > 1e-9) & (h <= 0.05)))
    keep = t["count"].to_numpy() >= 20
    fit = A.power_law_fit(t["center"].to_numpy()[keep], t["density"].to_numpy()[keep], n_boot=200)
    assert one(fit, "exponent") == pytest.approx(-0.38, abs=0.06)


# ------------------------------------------------------------------------------- rattlers


def reference_rattlers(n, contacts, dim):
    """Remove particles with fewer than D + 1 live contacts, one at a time, until none is left."""
    neighbours = [[] for _ in range(n)]
    for i, k in contacts:
        neighbours[i].append(k)
        neighbours[k].append(i)
    rattler = [False] * n
    changed = True
    while changed:
        changed = False
        for a in range(n):
            if not rattler[a] and sum(not rattler[b] for b in neighbours[a]) < dim + 1:
                rattler[a] = True
                changed = True
    return np.array(rattler)


def test_rattlers_are_removed_recursively_by_hand():
    # 2D: K4 (3 contacts each) is rigid; 5 has 2 = D contacts and goes, then 4 is left with 2
    contacts = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3), (4, 0), (4, 1), (4, 5), (5, 2)]
    assert A.rattlers(6, contacts, 2).tolist() == [False] * 4 + [True, True]
    # in 3D, K4 gives 3 < 4 contacts each: everything goes
    assert A.rattlers(6, contacts, 3).tolist() == [True] * 6
    coord = A.delta_z(6, contacts, 2)
    assert coord == A.Coordination(z=20 / 6, z_rattler_free=3.0, delta_z=1.0, n_rattlers=2)
    assert A.delta_z(6, contacts, 3).z_rattler_free == 0.0 and A.delta_z(6, contacts, 3).delta_z is None
    with pytest.raises(InputError, match="pairs of distinct particles in"):
        A.rattlers(3, [(0, 0)], 2)


@pytest.mark.parametrize("dim", [2, 3])
def test_rattlers_match_reference_on_random_graphs(dim):
    rng = np.random.default_rng(dim)
    cascades = mixed = 0
    for _ in range(20):
        n = 60
        pairs = np.array([(i, k) for i in range(n) for k in range(i + 1, n)])
        contacts = pairs[rng.random(len(pairs)) < 1.6 * (dim + 1) / n]
        got = A.rattlers(n, contacts, dim)
        np.testing.assert_array_equal(got, reference_rattlers(n, contacts.tolist(), dim))
        degree = np.bincount(contacts.ravel(), minlength=n)
        cascades += int(np.sum(got & (degree >= dim + 1)))
        mixed += 0 < got.sum() < n
    assert cascades > 0 and mixed >= 10  # removals that only the recursion makes


# ------------------------------------------------------------------------------ pair gaps


def round_half_away(q):
    return np.sign(q) * np.floor(np.abs(q) + 0.5)


def min_image(d, L, offset):
    """The project's Lees–Edwards minimum image of one separation, in plain arithmetic."""
    d = d.copy()
    ny = round_half_away(d[1] / L)
    d[1] -= ny * L
    d[0] -= ny * offset
    d[0] -= round_half_away(d[0] / L) * L
    if len(d) == 3:
        d[2] -= round_half_away(d[2] / L) * L
    return d


def brute_force_gaps(pos, radii, L, offset, cutoff):
    """All pairs, each with the project's minimum image, in plain loops."""
    out = {}
    n, dim = pos.shape
    for i in range(n):
        for k in range(i + 1, n):
            d = min_image(pos[k] - pos[i], L, offset)
            h = math.sqrt(float(d @ d)) - radii[i] - radii[k]
            if h < cutoff:
                out[(i, k)] = h
    return out


@pytest.mark.parametrize("dim, L, offset", [(2, 9.0, 2.7), (2, 9.0, -7.9), (3, 6.0, 1.3), (3, 6.0, 4.4)])
def test_pair_gaps_equal_brute_force_across_lees_edwards_faces(dim, L, offset):
    rng = np.random.default_rng(int(10 * L + offset))
    n = 90 if dim == 2 else 110
    pos = rng.uniform(0, L, (n, dim))
    eps = 0.02
    corners = np.array(list(np.ndindex(*(2,) * dim))) * (L - 2 * eps) + eps
    pos[: len(corners)] = corners  # one particle at each corner
    pos[len(corners) : len(corners) + 8, 1] = rng.choice([eps, L - eps], 8)  # near the y faces
    # unwrapped positions: whole Lees–Edwards images of the box
    shift = rng.integers(-1, 2, (n, dim)).astype(float)
    pos = pos + shift * L
    pos[:, 0] += shift[:, 1] * offset
    radii = rng.choice([0.5, 0.7], n)
    cutoff = 0.4
    t = A.pair_gaps(pos, radii, L, offset, cutoff)
    got = dict(zip(zip(t["i"].to_pylist(), t["k"].to_pylist()), t["gap"].to_pylist()))
    ref = brute_force_gaps(pos, radii, L, offset, cutoff)
    assert got.keys() == ref.keys()
    np.testing.assert_allclose([got[p] for p in ref], list(ref.values()), rtol=0, atol=1e-12)
    assert t["i"].to_pylist() == sorted(t["i"].to_pylist())
    # the brute force has pairs through the y faces (with the offset) and through corners
    ny = np.array([round_half_away((pos[k, 1] - pos[i, 1]) / L) for i, k in ref])
    assert np.sum(ny != 0) >= 5
    corner_pairs = [p for p in ref if p[0] < len(corners) and p[1] < len(corners)]
    assert len(corner_pairs) >= 1


def test_pair_gaps_rejects_a_cutoff_beyond_half_the_box():
    with pytest.raises(InputError, match=r"invalid cutoff = 2.0: allowed is a number > 0 with cutoff"):
        A.pair_gaps(np.zeros((2, 2)) + [[0, 0], [1, 1]], [0.5, 0.5], 5.0, 0.0, 2.0)


# ------------------------------------------------------------------------------- spectrum


def dense_s(pos, L, offset, contacts):
    n, dim = pos.shape
    S = np.zeros((len(contacts), n * dim))
    for c, (i, k) in enumerate(contacts):
        d = min_image(pos[k] - pos[i], L, offset)
        u = d / np.linalg.norm(d)
        S[c, i * dim : (i + 1) * dim] = -u
        S[c, k * dim : (k + 1) * dim] = u
    return S


def random_network(rng, n, L, offset, cutoff):
    pos = rng.uniform(0, L, (n, 2))
    t = A.pair_gaps(pos, np.full(n, 0.5), L, offset, cutoff)
    return pos, np.column_stack([t["i"].to_numpy(), t["k"].to_numpy()])


@pytest.mark.parametrize("cutoff", [0.1, 0.4])  # under- and over-constrained (states of self-stress)
def test_spectrum_dense_sparse_and_dense_s_agree(cutoff):
    L, offset = 10.0, 2.7
    pos, contacts = random_network(np.random.default_rng(3), 80, L, offset, cutoff)
    S = dense_s(pos, L, offset, contacts)
    np.testing.assert_allclose(A.constraint_matrix(pos, L, offset, contacts).toarray(), S, atol=1e-14)
    assert np.any(S[:, 0::2] * S[:, 1::2] != 0)  # not all axis-aligned
    reference = np.linalg.eigvalsh(S @ S.T)
    dense = A.spectrum(pos, L, offset, contacts)
    np.testing.assert_allclose(dense, reference, atol=1e-12)
    zero_modes = len(contacts) - np.linalg.matrix_rank(S)
    k = zero_modes + 10
    sparse = A.spectrum(pos, L, offset, contacts, k=k, method="sparse")
    np.testing.assert_allclose(sparse, reference[:k], atol=1e-9)
    assert sparse[-1] > 1e-3  # beyond the zero modes
    if cutoff > 0.2:  # more contacts than degrees of freedom: many states of self-stress
        assert len(contacts) > 2 * len(pos) and zero_modes > 20


@pytest.mark.parametrize("dim", [2, 3])
def test_spectrum_of_a_periodic_chain_is_the_circulant_one(dim):
    # n particles on a line along x, closed through the x face: N is circulant (2, −1, −1)
    n, a = 12, 1.0
    pos = np.zeros((n, dim))
    pos[:, 0] = a * np.arange(n) + 0.3
    pos[:, 1:] = 0.9
    contacts = [(j, (j + 1) % n) for j in range(n)]
    lam = A.spectrum(pos, n * a, 3.1, contacts)
    q = np.arange(n)
    np.testing.assert_allclose(lam, np.sort(4 * np.sin(np.pi * q / n) ** 2), atol=1e-12)


def test_density_of_states_normalisation_and_onset_frequency():
    modes = lambda w0: np.concatenate([np.linspace(w0, 2.0, 4000), np.geomspace(0.005, 0.6 * w0, 8)])  # noqa: E731
    lam = np.concatenate([np.zeros(5), modes(0.1) ** 2])
    t = A.density_of_states(lam, bins=30)
    assert sum(t["count"].to_pylist()) == 4008  # zero modes dropped
    width = t["high"].to_numpy() - t["low"].to_numpy()
    assert np.sum(t["density"].to_numpy() * width) == pytest.approx(1.0)
    onsets = [A.onset_frequency(modes(w0) ** 2) for w0 in (0.1, 0.3)]
    assert onsets[0] == pytest.approx(0.1, rel=0.15) and onsets[1] == pytest.approx(0.3, rel=0.15)


# --------------------------------------------------------------------------- correlations


def synthetic_vc(rng, gamma_d, *, p, origins=30, noise=0.05):
    rows = []
    for o in range(origins):
        origin = 0.1 * o
        strain = origin + 0.001 * np.arange(60)
        lag = strain - origin  # with the round-off of the tables
        c = np.exp(-lag / gamma_d) + noise * rng.standard_normal(lag.size)
        c[0] = 1.0
        rows.append(pl.DataFrame({"p": p, "origin": origin, "strain": strain, "lag": lag, "c": c}))
    return pl.concat(rows)


def test_decorrelation_strain_recovers_gamma_d():
    rng = np.random.default_rng(9)
    vc = pl.concat([synthetic_vc(rng, 0.02, p=10.0), synthetic_vc(rng, 0.005, p=100.0)])
    mean = A.decorrelation(vc, by="p")
    assert mean.num_rows == 120  # lags matched across origins despite the round-off
    assert set(mean["n_origins"].to_pylist()) == {30}
    t = A.decorrelation_strain(vc, by="p", n_boot=300)
    assert t["p"].to_pylist() == [10.0, 100.0]
    for j, gamma_d in enumerate([0.02, 0.005]):
        assert t["decorrelation_strain_low"][j].as_py() < gamma_d < t["decorrelation_strain_high"][j].as_py()
        assert t["decorrelation_strain"][j].as_py() == pytest.approx(gamma_d, rel=0.1)
    # the window ends where the mean C first drops below c_min: exp(−lag/γ_d) = 0.2
    assert t["n_lags"].to_pylist()[0] == pytest.approx(0.02 * math.log(5) / 0.001 + 1, abs=3)


def test_stationarity_counts_openings_per_collision():
    rng = np.random.default_rng(12)
    ids, kinds = np.arange(400), rng.random(400) < 0.8  # True: collision
    kinds[[0, 1, -1]] = [False, True, False]  # openings before the first and after the last
    n_opened = rng.integers(0, 3, kinds.sum())
    coll = pl.DataFrame({"id": ids[kinds], "collision": np.arange(kinds.sum()), "n_opened": n_opened, "p": 1.0})
    openings = pl.DataFrame({"id": ids[~kinds], "p": 1.0})
    t = A.stationarity(coll, openings)
    inside = np.sum(~kinds[1:-1])
    assert one(t, "n_collisions") == kinds.sum()
    assert one(t, "opened_at_collision") == pytest.approx(n_opened.mean())
    assert one(t, "opened_between") == inside
    assert one(t, "opened_between_per_collision") == pytest.approx(inside / (kinds.sum() - 1))
    assert one(t, "opened_per_collision") == pytest.approx(n_opened.mean() + inside / (kinds.sum() - 1))
    # every second collision logged: the counter still gives the number in between
    every_second = coll.gather_every(2)
    sampled = A.stationarity(every_second, openings, by="p")
    between = np.sum(~kinds[1:] & (ids[1:] < every_second["id"].max()))
    assert sampled["p"].to_pylist() == [1.0]
    assert one(sampled, "opened_between_per_collision") == pytest.approx(between / every_second["collision"].max())
    assert "opened_between" not in A.stationarity(coll).column_names


# ------------------------------------------------------------------------------ reporting


def test_exponent_table_puts_each_prediction_beside_its_measurement():
    rng = np.random.default_rng(0)
    p = np.geomspace(10, 1000, 40)
    fits = {
        "delta_z ~ p": A.power_law_fit(p, p**-0.3 * np.exp(0.05 * rng.standard_normal(40)), n_boot=200),
        "theta": A.small_force_exponent(rng.gamma(1.44, size=20_000), f_max_fraction=0.05, n_boot=200),
        "omega_c ~ delta_z": A.fit_vs(synthetic_collisions(rng), "delta_z", "f_coll", blocks="seed", n_boot=200),
    }
    t = A.exponent_table(fits)
    assert t["quantity"].to_pylist() == list(fits)
    assert t["predicted"].to_pylist() == pytest.approx([-1.44 / 4.88, 0.44, -1.0])
    assert t["relation"].to_pylist() == ["δz ~ p^b", "P(f/p) ~ (f/p)^θ", "Ω_c ~ δz^b"]
    row = t.slice(0, 1).to_pylist()[0]
    assert row["measured"] == one(fits["delta_z ~ p"], "exponent")
    half_width = (row["high"] - row["low"]) / 2
    assert row["deviation"] == pytest.approx((row["measured"] - row["predicted"]) / half_width)
    assert abs(row["deviation"]) < 5 and abs(t["deviation"][2].as_py()) > 5  # −2.67 is far from −1
    md = A.to_markdown(t)
    lines = md.splitlines()
    assert lines[0] == "| quantity | relation | predicted | measured | low | high | deviation |"
    assert lines[2].startswith("| delta_z ~ p | δz ~ p^b | -0.295 | ")
    assert len(lines) == 5
    # pressures read as written: 1000 and 12300 (3 digits), not 1e+03; large or small values keep the exponent
    md = A.to_markdown(pa.table({"p": [10.0, 1000.0, 12345.0, 2.5e7, 1.5e-5]}))
    assert md.splitlines()[2:] == ["| 10 |", "| 1000 |", "| 12300 |", "| 2.5e+07 |", "| 1.5e-05 |"]
    with pytest.raises(InputError, match=r"invalid fits key = 'z ~ p': allowed is one of"):
        A.exponent_table({"z ~ p": fits["theta"]})


def test_seed_predictions_hold_the_design_exponents():
    expected = {
        "delta_z ~ p": -0.30, "delta_z_raw ~ p": -0.30, "f_coll ~ p": 0.80, "omega_c ~ delta_z": -1, "omega_v ~ delta_z": -1,
        "omega_c_typical ~ delta_z": -1, "omega_v_typical ~ delta_z": -1,
        "omega_c ~ p": 0.30, "omega_v ~ p": 0.30, "f_coll/p ~ omega_c": -1 / 1.44, "f_coll ~ omega_v*v_coll": 1,
        "v_coll ~ rms_vna": 1, "rms_vna ~ p": 0.5, "f_open ~ f_coll": 1, "decorrelation_strain ~ p": -1,
        "collision_strain ~ p": -1,
        "theta": 0.44, "gap": 0.38, "omega_star ~ delta_z": 1,
    }  # fmt: skip
    assert set(A.SEED_PREDICTIONS) == set(expected)
    for name, value in expected.items():
        assert A.SEED_PREDICTIONS[name].exponent == pytest.approx(value, abs=0.006)


def test_correlation_volume_minima_on_a_hand_built_response():
    # particles 0-1-2 touching on a line, 3 above 2 at a gap of 0.05; the new contact (1, 3)
    R = np.array([[1.0, 1.0], [2.0, 1.0], [3.0, 1.0], [3.0, 2.05]])
    rv = pl.DataFrame({"id": [7] * 4, "particle": [0, 1, 2, 3], "radius": [0.5] * 4, "x": R[:, 0], "y": R[:, 1],
                       "box_length": [10.0] * 4, "lees_edwards_offset": [0.0] * 4})
    rf = pl.DataFrame({"id": [7, 7, 7], "i": [0, 1, 1], "k": [1, 2, 3], "force": [2.0, 3.0, 0.0], "delta_f": [0.1, -1.0, 2.0]})
    # Ω_c = 2: the two contacts of largest |Δf|, (1, 3) and (1, 2); a singular collision drops out
    coll = pl.DataFrame({"id": [7, 8], "omega_c": [2.0, None]})
    t = A.correlation_volume_minima(rf, rv, coll).to_pylist()
    assert len(t) == 1
    assert t[0]["n_inside"] == 2 and t[0]["f_min_inside"] == 3.0
    assert t[0]["h_min_inside"] == pytest.approx(0.05, abs=1e-12)
    # with Ω_c = 3 the weak contact (0, 1) is inside too
    t3 = A.correlation_volume_minima(rf, rv, coll.with_columns(pl.lit(3.0).alias("omega_c"))).to_pylist()
    assert t3[0]["f_min_inside"] == 2.0 and t3[0]["n_inside"] == 3 and len(t3) == 1  # id 8 has no fields


@pytest.mark.parametrize("dim", [2, 3])
def test_structure_functions_agree_with_the_engine(dim):
    """On a sheared packing: rattlers, S and the contact gaps as the engine has them."""
    import asm_rs

    sim = asm_rs.Simulation.prepare(dim=dim, n=64, pressure=100.0, seed=2, equilibration_strain=0.01)
    sim.run(0.005)
    R, c, L, off = sim.positions, sim.contacts, sim.box_length, sim.lees_edwards_offset
    assert np.array_equal(A.rattlers(sim.n, c, dim), sim.rattlers())
    S = A.constraint_matrix(R, L, off, c)
    assert abs(S - sim.constraint_matrix()).max() < 1e-12
    g = pl.from_arrow(A.pair_gaps(R, sim.radii, L, off, 0.05))
    touching = g.filter(pl.col("gap").abs() < 1e-8).select("i", "k").sort("i", "k").to_numpy()
    assert np.array_equal(touching, np.sort(c, axis=1)[np.lexsort((c[:, 1], c[:, 0]))])
    lam = A.spectrum(R, L, off, c)
    assert np.allclose(np.sort(lam), np.linalg.eigvalsh((S @ S.T).toarray()), atol=1e-10)
