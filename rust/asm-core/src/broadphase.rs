//! Broad phase: candidate neighbour pairs of disks (2D) / spheres (3D) in a periodic
//! Lees–Edwards box.
//!
//! Two interchangeable implementations are provided through [`BroadPhase`]:
//!
//! * [`BroadPhase::candidate_pairs_bvh`]: a parry [`Bvh`](parry2d_f64::partitioning::Bvh)
//!   built over the particle AABBs plus Lees–Edwards ghost images of the particles lying
//!   close to a face of the box, queried with a self-traversal of the tree;
//! * [`BroadPhase::candidate_pairs_cells`]: a classic cell list whose rows adjacent to the
//!   y boundary look up the x-cells covering the sheared (offset) interval.
//!
//! Both return exactly the same list as an O(N²) minimum-image brute force: all pairs
//! `(i, k)`, `i < k`, sorted ascending, with minimum-image centre distance
//! `< radii[i] + radii[k] + margin`. The final distance test of every code path performs the
//! very same floating-point operations as [`min_image`] followed by `|d|² < cut²`, so for
//! wrapped input the results agree bit for bit, even for pairs exactly at the cut-off.
//!
//! Both need `L > 2 (2 max radius + margin)` (the interaction range must be below `L/2` so
//! that at most one image of a particle can interact); otherwise they fall back to the
//! O(N²) brute force.

use std::borrow::Cow;

/// Marker for the spatial dimension.
pub struct Dim<const D: usize>;

/// Periodic Lees–Edwards box: cube of side `length`; the image of a particle one box up in y
/// sits at x + `offset`.
#[derive(Clone, Copy, Debug)]
pub struct LeBox {
    /// Side length `L` of the (square / cubic) periodic box.
    pub length: f64,
    /// Lees–Edwards offset: the image of a particle at `(x, y, ..)` one box up in y sits at
    /// `(x + offset, y + L, ..)`. Any real value is accepted (it need not be wrapped).
    pub offset: f64,
}

/// Neighbour-pair search in a Lees–Edwards periodic box (implemented for [`Dim<2>`] and
/// [`Dim<3>`]).
pub trait BroadPhase {
    /// All unordered pairs (i, k), i < k, sorted ascending, whose minimum-image (Lees–Edwards)
    /// centre distance is < `radii[i] + radii[k] + margin`. `positions` is flat, N*D, row-major,
    /// every coordinate already wrapped into [0, L) (a coordinate equal to L is accepted; other
    /// out-of-box input is wrapped into a temporary copy first, then the result matches the
    /// brute force up to round-off at the exact cut-off).
    ///
    /// Uses a parry BVH over the particle AABBs (half-width `radii[i] + margin/2`) plus
    /// Lees–Edwards ghost images of the particles near the faces of the box.
    /// If `L <= 2 * (2 * max radius + margin)` the search falls back to an O(N²)
    /// minimum-image brute force (same result).
    fn candidate_pairs_bvh(
        positions: &[f64],
        radii: &[f64],
        margin: f64,
        bx: LeBox,
    ) -> Vec<(u32, u32)>;

    /// Same result through a cell list (for benchmarking against parry).
    ///
    /// Cells have side `>= 2 * max radius + margin`; rows adjacent to the y boundary scan the
    /// x-cells covering the interval shifted by the Lees–Edwards offset. Same O(N²) fallback
    /// as [`BroadPhase::candidate_pairs_bvh`] for too small boxes.
    fn candidate_pairs_cells(
        positions: &[f64],
        radii: &[f64],
        margin: f64,
        bx: LeBox,
    ) -> Vec<(u32, u32)>;
}

impl BroadPhase for Dim<2> {
    fn candidate_pairs_bvh(
        positions: &[f64],
        radii: &[f64],
        margin: f64,
        bx: LeBox,
    ) -> Vec<(u32, u32)> {
        bvh_pairs::<2>(positions, radii, margin, bx)
    }

    fn candidate_pairs_cells(
        positions: &[f64],
        radii: &[f64],
        margin: f64,
        bx: LeBox,
    ) -> Vec<(u32, u32)> {
        cell_pairs::<2>(positions, radii, margin, bx)
    }
}

impl BroadPhase for Dim<3> {
    fn candidate_pairs_bvh(
        positions: &[f64],
        radii: &[f64],
        margin: f64,
        bx: LeBox,
    ) -> Vec<(u32, u32)> {
        bvh_pairs::<3>(positions, radii, margin, bx)
    }

    fn candidate_pairs_cells(
        positions: &[f64],
        radii: &[f64],
        margin: f64,
        bx: LeBox,
    ) -> Vec<(u32, u32)> {
        cell_pairs::<3>(positions, radii, margin, bx)
    }
}

/// Minimum Lees–Edwards image of the separation r_k - r_i (flat D-vector): first wrap y
/// (index 1) by L, shifting x (index 0) by -n_y*offset, then wrap x and (3D) z by L.
///
/// Wrapping uses `round`, so every wrapped component ends up in `[-L/2, L/2]`
/// (x is wrapped after the offset shift). For `D == 1` only x is wrapped.
#[inline]
pub fn min_image<const D: usize>(d: &mut [f64; D], bx: LeBox) {
    let l = bx.length;
    if D >= 2 {
        let ny = round_half_away(d[1] / l);
        d[1] -= ny * l;
        d[0] -= ny * bx.offset;
    }
    for (j, c) in d.iter_mut().enumerate() {
        if j != 1 {
            *c -= round_half_away(*c / l) * l;
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Shared private helpers
// ---------------------------------------------------------------------------------------------

/// `q.round()` (half away from zero; equal up to the sign of a zero result) without the
/// out-of-line `round` call of targets lacking SSE4.1: truncation through `i64` is exact for
/// `|q| < 2^52`, and so is the fractional part `q - trunc(q)`. Odd: `f(-q) == -f(q)`.
#[inline(always)]
fn round_half_away(q: f64) -> f64 {
    if q.abs() < 4.0e15 {
        let t = q as i64 as f64;
        let f = q - t;
        if f >= 0.5 {
            t + 1.0
        } else if f <= -0.5 {
            t - 1.0
        } else {
            t
        }
    } else {
        q.round()
    }
}

/// Per-dimension adapter to parry's BVH (the only dimension-specific code of this module).
trait BvhBackend<const D: usize> {
    /// Builds a BVH over the boxes `[mins[l], maxs[l]]` (leaf data `l`) and calls `f(a, b)`
    /// once for every unordered pair of leaves whose boxes intersect.
    fn self_overlaps(mins: &[[f64; D]], maxs: &[[f64; D]], f: &mut impl FnMut(u32, u32));
}

impl BvhBackend<2> for Dim<2> {
    fn self_overlaps(mins: &[[f64; 2]], maxs: &[[f64; 2]], f: &mut impl FnMut(u32, u32)) {
        use parry2d_f64::bounding_volume::Aabb;
        use parry2d_f64::math::Vector;
        use parry2d_f64::partitioning::{Bvh, BvhBuildStrategy, BvhWorkspace};
        let leaves = mins
            .iter()
            .zip(maxs)
            .map(|(lo, hi)| Aabb::new(Vector::from_array(*lo), Vector::from_array(*hi)))
            .enumerate();
        let bvh = Bvh::from_iter(BvhBuildStrategy::Binned, leaves);
        let mut workspace = BvhWorkspace::default();
        bvh.traverse_bvtt_single_tree::<false>(&mut workspace, f);
    }
}

impl BvhBackend<3> for Dim<3> {
    fn self_overlaps(mins: &[[f64; 3]], maxs: &[[f64; 3]], f: &mut impl FnMut(u32, u32)) {
        use parry3d_f64::bounding_volume::Aabb;
        use parry3d_f64::math::Vector;
        use parry3d_f64::partitioning::{Bvh, BvhBuildStrategy, BvhWorkspace};
        let leaves = mins
            .iter()
            .zip(maxs)
            .map(|(lo, hi)| Aabb::new(Vector::from_array(*lo), Vector::from_array(*hi)))
            .enumerate();
        let bvh = Bvh::from_iter(BvhBuildStrategy::Binned, leaves);
        let mut workspace = BvhWorkspace::default();
        bvh.traverse_bvtt_single_tree::<false>(&mut workspace, f);
    }
}

/// Validated problem data shared by the three search strategies.
struct Setup<'a, const D: usize> {
    /// Positions, wrapped into `[0, L]^D` (borrowed when the input already is).
    pos: Cow<'a, [[f64; D]]>,
    radii: &'a [f64],
    margin: f64,
    bx: LeBox,
    /// Largest radius.
    rmax: f64,
    /// Small absolute slack absorbing round-off in ghost / cell bookkeeping (candidates are
    /// always filtered by the exact criterion afterwards, so slack only costs a few tests).
    eps: f64,
}

impl<'a, const D: usize> Setup<'a, D> {
    fn new(positions: &'a [f64], radii: &'a [f64], margin: f64, bx: LeBox) -> Self {
        assert!(D >= 2, "broadphase: dimension must be >= 2");
        let n = radii.len();
        assert_eq!(
            positions.len(),
            n * D,
            "broadphase: positions.len() must be radii.len() * D"
        );
        assert!(n <= u32::MAX as usize, "broadphase: too many particles");
        assert!(
            bx.length > 0.0 && bx.length.is_finite(),
            "broadphase: box length must be positive and finite"
        );
        let (pos, rest) = positions.as_chunks::<D>();
        debug_assert!(rest.is_empty());
        let l = bx.length;
        let pos = if positions.iter().all(|&x| (0.0..=l).contains(&x)) {
            Cow::Borrowed(pos)
        } else {
            // Not wrapped as documented: use a Lees–Edwards-equivalent wrapped copy (the
            // minimum-image distances, hence the result, are unchanged).
            Cow::Owned(pos.iter().map(|p| wrap_position(*p, bx)).collect())
        };
        let rmax = radii.iter().copied().fold(0.0f64, f64::max);
        let eps = 1e-10 * (bx.length + bx.offset.abs() + 2.0 * rmax + margin.abs());
        Setup {
            pos,
            radii,
            margin,
            bx,
            rmax,
            eps,
        }
    }

    fn n(&self) -> usize {
        self.radii.len()
    }

    /// Interaction range `2 * max radius + margin`.
    fn range(&self) -> f64 {
        2.0 * self.rmax + self.margin
    }

    /// Whether the box is large enough for the ghost / cell algorithms
    /// (`L > 2 * (2 * max radius + margin)`, with a tiny safety slack).
    fn box_large_enough(&self) -> bool {
        self.bx.length > 2.0 * (self.range() + self.eps)
    }

    /// The exact pair criterion, shared by every code path (`i < k` by convention).
    #[inline(always)]
    fn within(&self, i: usize, k: usize) -> bool {
        within_cut(
            &self.pos[i],
            &self.pos[k],
            self.radii[i] + self.radii[k] + self.margin,
            self.bx,
        )
    }

    fn brute_force(&self) -> Vec<(u32, u32)> {
        let n = self.n();
        let mut out = Vec::new();
        for i in 0..n {
            for k in i + 1..n {
                if self.within(i, k) {
                    out.push((i as u32, k as u32));
                }
            }
        }
        out
    }
}

/// `|min_image(pk - pi)| < cut`.
#[inline(always)]
fn within_cut<const D: usize>(pi: &[f64; D], pk: &[f64; D], cut: f64, bx: LeBox) -> bool {
    let mut d = [0.0; D];
    for j in 0..D {
        d[j] = pk[j] - pi[j];
    }
    min_image(&mut d, bx);
    let mut r2 = 0.0;
    for c in d {
        r2 += c * c;
    }
    r2 < cut * cut
}

/// Sorts pairs `(i, k)` (`i < k < n`) ascending and removes duplicates: counting sort on
/// `i`, then a (tiny) sort of each `i` bucket.
fn sort_pairs(n: usize, raw: Vec<(u32, u32)>) -> Vec<(u32, u32)> {
    let mut start = vec![0usize; n + 1];
    for &(i, _) in &raw {
        start[i as usize + 1] += 1;
    }
    for i in 0..n {
        start[i + 1] += start[i];
    }
    let mut fill = start.clone();
    let mut out = vec![(0u32, 0u32); raw.len()];
    for &(i, k) in &raw {
        let slot = &mut fill[i as usize];
        out[*slot] = (i, k);
        *slot += 1;
    }
    drop(raw);
    let mut has_dup = false;
    for i in 0..n {
        let bucket = &mut out[start[i]..start[i + 1]];
        if bucket.len() > 16 {
            bucket.sort_unstable_by_key(|&(_, k)| k);
        } else {
            // Buckets are tiny (a few neighbours): insertion sort.
            for a in 1..bucket.len() {
                let x = bucket[a];
                let mut b = a;
                while b > 0 && bucket[b - 1].1 > x.1 {
                    bucket[b] = bucket[b - 1];
                    b -= 1;
                }
                bucket[b] = x;
            }
        }
        has_dup |= bucket.windows(2).any(|w| w[0] == w[1]);
    }
    if has_dup {
        out.dedup();
    }
    out
}

/// `x.floor()` as an integer, without the out-of-line `floor` call (saturating for huge or
/// non-finite `x`, which only ever happens for absurd inputs and then merely widens spans).
#[inline(always)]
fn floor_i64(x: f64) -> i64 {
    let t = x as i64;
    if (t as f64) > x {
        t - 1
    } else {
        t
    }
}

/// `within_cut(p, q, cut, bx)` for the image of `q` shifted by `s` (integer multiples of L
/// per axis; the y shift `s[1]` also moves x by `s[1] * offset`), i.e. the image
/// `q + (s0 L + s1 offset, s1 L, s2 L)`.
///
/// When that image is the one `min_image(q - p)` selects, the floating-point operations
/// are exactly those of [`min_image`] with `n_y = -s1`, `n_x = -s0`, `n_z = -s2`
/// (`a - (-b) == a + b` bitwise), so the result is bit-identical to `within_cut`; for any
/// other image the distance exceeds L/2 and both tests fail. No division, no rounding.
#[inline(always)]
fn within_cut_shifted<const D: usize>(
    p: &[f64; D],
    q: &[f64; D],
    s: &[f64; D],
    cut: f64,
    bx: LeBox,
) -> bool {
    let l = bx.length;
    let mut r2 = 0.0;
    for j in 0..D {
        let mut d = q[j] - p[j];
        if j == 0 {
            d = (d + s[1] * bx.offset) + s[0] * l;
        } else {
            d += s[j] * l;
        }
        r2 += d * d;
    }
    r2 < cut * cut
}

/// The image of `p` inside the primary box: y wrapped first (moving x by `-n_y * offset`),
/// then x and z.
fn wrap_position<const D: usize>(mut p: [f64; D], bx: LeBox) -> [f64; D] {
    let l = bx.length;
    let ny = (p[1] / l).floor();
    p[1] = wrap(p[1] - ny * l, l);
    p[0] -= ny * bx.offset;
    for (j, c) in p.iter_mut().enumerate() {
        if j != 1 {
            *c = wrap(*c, l);
        }
    }
    p
}

/// Wraps `x` into `[0, l)` (up to a final round-off guard).
#[inline]
fn wrap(x: f64, l: f64) -> f64 {
    let w = x - (x / l).floor() * l;
    if w >= l {
        w - l
    } else if w < 0.0 {
        w + l
    } else {
        w
    }
}

// ---------------------------------------------------------------------------------------------
// BVH version
// ---------------------------------------------------------------------------------------------

fn bvh_pairs<const D: usize>(
    positions: &[f64],
    radii: &[f64],
    margin: f64,
    bx: LeBox,
) -> Vec<(u32, u32)>
where
    Dim<D>: BvhBackend<D>,
{
    let s = Setup::<D>::new(positions, radii, margin, bx);
    let n = s.n();
    if n < 2 {
        return Vec::new();
    }
    if !s.box_large_enough() {
        return s.brute_force();
    }
    let l = bx.length;

    // Leaves 0..n are the particles themselves, leaves n.. are ghost images; `owner` maps
    // every leaf back to its particle and `shift` gives the integer image multipliers
    // `s` of the leaf: centre = r + (s0 L + s1 offset, s1 L, s2 L).
    let cap = n + n / 4 + 16;
    let mut owner: Vec<u32> = Vec::with_capacity(cap);
    let mut shift: Vec<[f64; D]> = Vec::with_capacity(cap);
    owner.extend(0..n as u32);
    shift.resize(n, [0.0; D]);

    for (i, p) in s.pos.iter().enumerate() {
        // A ghost of particle i is useful only if its centre lies within
        // `a_i + rmax + margin` of the primary box [0, L)^D.
        let reach = radii[i] + s.rmax + margin + s.eps;
        let mut ny_opts = [0.0f64; 3];
        let mut ny_cnt = 1;
        if p[1] < reach {
            ny_opts[ny_cnt] = 1.0; // image one box up: (x + offset, y + L)
            ny_cnt += 1;
        }
        if p[1] > l - reach {
            ny_opts[ny_cnt] = -1.0; // image one box down: (x - offset, y - L)
            ny_cnt += 1;
        }
        for &ny in &ny_opts[..ny_cnt] {
            // Image coordinates wrapped back into the box: x by the number of boxes `m0`
            // that brings x + ny*offset into [0, L).
            let mut base = *p;
            let mut m0 = 0.0;
            if ny != 0.0 {
                let v = p[0] + ny * bx.offset;
                base[0] = wrap(v, l);
                m0 = ((base[0] - v) / l).round();
            }
            // Extra shift options (in boxes) per axis; axis 1 is fixed by ny.
            let mut opts = [[0.0f64; 3]; D];
            let mut cnt = [1usize; D];
            for j in 0..D {
                if j == 1 {
                    continue;
                }
                if base[j] < reach {
                    opts[j][cnt[j]] = 1.0;
                    cnt[j] += 1;
                }
                if base[j] > l - reach {
                    opts[j][cnt[j]] = -1.0;
                    cnt[j] += 1;
                }
            }
            // Odometer over the shift combinations (all but the identity).
            let mut t = [0usize; D];
            loop {
                if ny != 0.0 || t.iter().any(|&x| x != 0) {
                    let mut sh = [0.0f64; D];
                    for j in 0..D {
                        sh[j] = opts[j][t[j]];
                    }
                    sh[0] += m0;
                    sh[1] = ny;
                    shift.push(sh);
                    owner.push(i as u32);
                }
                let mut j = 0;
                while j < D {
                    t[j] += 1;
                    if t[j] < cnt[j] {
                        break;
                    }
                    t[j] = 0;
                    j += 1;
                }
                if j == D {
                    break;
                }
            }
        }
    }

    let mut mins = Vec::with_capacity(owner.len());
    let mut maxs = Vec::with_capacity(owner.len());
    for (&o, sh) in owner.iter().zip(&shift) {
        let o = o as usize;
        let mut c = s.pos[o];
        c[0] = (c[0] + sh[1] * bx.offset) + sh[0] * l;
        for j in 1..D {
            c[j] += sh[j] * l;
        }
        let h = radii[o] + 0.5 * margin + s.eps;
        mins.push(c.map(|x| x - h));
        maxs.push(c.map(|x| x + h));
    }

    let mut raw: Vec<(u32, u32)> = Vec::with_capacity(4 * n);
    <Dim<D> as BvhBackend<D>>::self_overlaps(&mins, &maxs, &mut |a, b| {
        let (a, b) = (a as usize, b as usize);
        let (oa, ob) = (owner[a], owner[b]);
        // Orient the hit as (leaf of the smaller particle index, leaf of the larger one).
        let (la, lb, i, k) = if oa < ob {
            (a, b, oa, ob)
        } else {
            (b, a, ob, oa)
        };
        // Every pair within range is seen from the primary copy of its smaller particle:
        // other hits (ghost/ghost, mirror hits, self images) are redundant.
        if la >= n || i == k {
            return;
        }
        // Exact criterion for the image reached by leaf `lb` (bit-identical to the
        // min-image test, see `within_cut_shifted`).
        let (i, k) = (i as usize, k as usize);
        let cut = radii[i] + radii[k] + margin;
        if within_cut_shifted(&s.pos[i], &s.pos[k], &shift[lb], cut, bx) {
            raw.push((i as u32, k as u32));
        }
    });
    sort_pairs(n, raw)
}

// ---------------------------------------------------------------------------------------------
// Cell-list version
// ---------------------------------------------------------------------------------------------

/// Contiguous run of `len` cell coordinates starting at `start` (taken modulo `nc`).
#[derive(Clone, Copy)]
struct Span {
    start: i64,
    len: usize,
    /// `false` when the run was widened to the whole axis (then `start` is not the
    /// unwrapped coordinate of an image and the image shift is unknown).
    exact: bool,
}

/// `(c.rem_euclid(nc), c.div_euclid(nc))`, avoiding the integer division in the usual
/// case `-nc <= c < 2 nc`.
#[inline(always)]
fn wrap_cell(c: i64, nc: i64) -> (i64, i64) {
    if c < 0 {
        if c >= -nc {
            (c + nc, -1)
        } else {
            (c.rem_euclid(nc), c.div_euclid(nc))
        }
    } else if c < nc {
        (c, 0)
    } else if c < 2 * nc {
        (c - nc, 1)
    } else {
        (c.rem_euclid(nc), c.div_euclid(nc))
    }
}

/// Cells (modulo `nc`) covering `[lo, hi]`, with cell width `1 / inv_w`.
#[inline]
fn span(lo: f64, hi: f64, inv_w: f64, nc: usize) -> Span {
    let a = floor_i64(lo * inv_w);
    let b = floor_i64(hi * inv_w);
    let len = (b - a + 1).max(1) as usize;
    if len >= nc {
        Span {
            start: 0,
            len: nc,
            exact: false,
        }
    } else {
        Span {
            start: a,
            len,
            exact: true,
        }
    }
}

fn cell_pairs<const D: usize>(
    positions: &[f64],
    radii: &[f64],
    margin: f64,
    bx: LeBox,
) -> Vec<(u32, u32)> {
    let s = Setup::<D>::new(positions, radii, margin, bx);
    let n = s.n();
    if n < 2 {
        return Vec::new();
    }
    if !s.box_large_enough() {
        return s.brute_force();
    }
    let l = bx.length;
    let reach = s.range() + s.eps;

    // Cells per axis: side >= reach, and no more than ~8 cells per particle overall.
    let max_cells = (8 * n + 64) as f64;
    let nc_cap = max_cells.powf(1.0 / D as f64).floor().max(1.0) as usize;
    let nc = ((l / reach).floor() as usize).clamp(1, nc_cap);
    let inv_w = nc as f64 / l;
    let n_cells = nc.pow(D as u32);

    let cell_coord = |x: f64| -> usize { ((x * inv_w).max(0.0) as usize).min(nc - 1) };
    let cell_of = |p: &[f64; D]| -> usize {
        let mut c = 0;
        for j in (0..D).rev() {
            c = c * nc + cell_coord(p[j]);
        }
        c
    };

    // Counting sort of the particles by cell (x-fastest layout).
    let cell_idx: Vec<usize> = s.pos.iter().map(cell_of).collect();
    let mut start = vec![0usize; n_cells + 1];
    for &c in &cell_idx {
        start[c + 1] += 1;
    }
    for c in 0..n_cells {
        start[c + 1] += start[c];
    }
    let mut fill = start.clone();
    let mut order = vec![0u32; n];
    for (i, &c) in cell_idx.iter().enumerate() {
        order[fill[c]] = i as u32;
        fill[c] += 1;
    }
    let sorted_pos: Vec<[f64; D]> = order.iter().map(|&k| s.pos[k as usize]).collect();
    let sorted_rad: Vec<f64> = order.iter().map(|&k| radii[k as usize]).collect();

    // Contiguous index ranges in the sorted arrays to scan for the current particle, each with
    // the integer image shift (multiples of L per axis; axis 1 also shifts x by the offset)
    // that brings the cell next to the particle.
    let mut ranges: Vec<(usize, usize, [f64; D])> = Vec::with_capacity(32);
    let mut out: Vec<(u32, u32)> = Vec::with_capacity(4 * n);

    // Particles are visited in cell order (cache friendly); a pair is taken from the particle
    // with the smaller *sorted* index, so that every pair is produced exactly once without
    // a data-dependent branch in the inner loop.
    for (si, p) in sorted_pos.iter().enumerate() {
        ranges.clear();
        let i = order[si];
        let ai = sorted_rad[si];
        // Spans of the axes >= 2 do not depend on the y image.
        let mut spans = [Span {
            start: 0,
            len: 1,
            exact: true,
        }; D];
        for j in 2..D {
            spans[j] = span(p[j] - reach, p[j] + reach, inv_w, nc);
        }
        // Axis 1 is enumerated unwrapped so that each y image gets its own x shift; if the
        // rows wrap around (tiny grids only), the same cell may be reached twice: dedup.
        let ya = floor_i64((p[1] - reach) * inv_w);
        let yb = floor_i64((p[1] + reach) * inv_w);
        let y_len = (yb - ya + 1).max(1) as usize;
        let need_dedup = y_len > nc;
        // Whether every cell is reached exactly once and through a known image.
        let mut exact = !need_dedup;
        for r in ya..ya + y_len as i64 {
            let (row, ny) = wrap_cell(r, nc as i64);
            // Partner k seen through image ny sits at x_k + ny*offset (mod L).
            let x0 = p[0] - ny as f64 * bx.offset;
            spans[0] = span(x0 - reach, x0 + reach, inv_w, nc);
            spans[1] = Span {
                start: row,
                len: 1,
                exact: true,
            };
            exact &= spans.iter().all(|sp| sp.exact);
            // Odometer over the axes >= 1; axis 0 is turned into contiguous index ranges.
            let mut t = [0usize; D];
            loop {
                let mut shift = [0.0f64; D];
                shift[1] = ny as f64;
                let mut base = 0usize;
                for j in (1..D).rev() {
                    let (c, m) = wrap_cell(spans[j].start + t[j] as i64, nc as i64);
                    if j >= 2 {
                        shift[j] = m as f64;
                    }
                    base = base * nc + c as usize;
                }
                base *= nc;
                let sx = spans[0];
                let (c0, m0) = wrap_cell(sx.start, nc as i64);
                let c0 = c0 as usize;
                let first = (nc - c0).min(sx.len);
                shift[0] = m0 as f64;
                ranges.push((start[base + c0], start[base + c0 + first], shift));
                if first < sx.len {
                    shift[0] = (m0 + 1) as f64;
                    ranges.push((start[base], start[base + sx.len - first], shift));
                }
                let mut j = 1;
                while j < D {
                    t[j] += 1;
                    if t[j] < spans[j].len {
                        break;
                    }
                    t[j] = 0;
                    j += 1;
                }
                if j == D {
                    break;
                }
            }
        }

        if exact {
            for &(a, b, ref shift) in &ranges {
                for idx in a.max(si + 1)..b {
                    if within_cut_shifted(
                        p,
                        &sorted_pos[idx],
                        shift,
                        ai + sorted_rad[idx] + margin,
                        bx,
                    ) {
                        let k = order[idx];
                        out.push((k.min(i), k.max(i)));
                    }
                }
            }
        } else {
            // Tiny grids only: scan every distinct candidate once with the generic test.
            let mut idxs: Vec<usize> = Vec::new();
            for &(a, b, _) in &ranges {
                idxs.extend(a.max(si + 1)..b);
            }
            idxs.sort_unstable();
            idxs.dedup();
            for idx in idxs {
                // `within_cut` is exactly antisymmetric in its operands (IEEE negation is
                // exact and `round_half_away` is odd), so the operand order is irrelevant.
                if within_cut(p, &sorted_pos[idx], ai + sorted_rad[idx] + margin, bx) {
                    let k = order[idx];
                    out.push((k.min(i), k.max(i)));
                }
            }
        }
    }
    sort_pairs(n, out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// splitmix64: tiny seeded RNG for reproducible tests.
    struct Rng(u64);

    impl Rng {
        fn next_u64(&mut self) -> u64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^ (z >> 31)
        }
        /// Uniform in [0, 1).
        fn uniform(&mut self) -> f64 {
            (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
        }
        fn range(&mut self, a: f64, b: f64) -> f64 {
            a + (b - a) * self.uniform()
        }
        fn below(&mut self, n: usize) -> usize {
            (self.next_u64() % n as u64) as usize
        }
    }

    fn brute<const D: usize>(
        pos: &[f64],
        radii: &[f64],
        margin: f64,
        bx: LeBox,
    ) -> Vec<(u32, u32)> {
        let n = radii.len();
        let mut out = Vec::new();
        for i in 0..n {
            for k in i + 1..n {
                let mut d = [0.0; D];
                for j in 0..D {
                    d[j] = pos[k * D + j] - pos[i * D + j];
                }
                min_image(&mut d, bx);
                let r2: f64 = d.iter().map(|c| c * c).sum();
                let cut = radii[i] + radii[k] + margin;
                if r2 < cut * cut {
                    out.push((i as u32, k as u32));
                }
            }
        }
        out
    }

    fn check<const D: usize>(pos: &[f64], radii: &[f64], margin: f64, bx: LeBox, label: &str)
    where
        Dim<D>: BroadPhase,
    {
        let expected = brute::<D>(pos, radii, margin, bx);
        let bvh = Dim::<D>::candidate_pairs_bvh(pos, radii, margin, bx);
        let cells = Dim::<D>::candidate_pairs_cells(pos, radii, margin, bx);
        assert_eq!(bvh, expected, "bvh mismatch ({label}, D={D}, {bx:?})");
        assert_eq!(cells, expected, "cells mismatch ({label}, D={D}, {bx:?})");
    }

    fn random_case<const D: usize>(rng: &mut Rng, n: usize, l: f64, offset: f64, label: &str)
    where
        Dim<D>: BroadPhase,
    {
        let bx = LeBox { length: l, offset };
        let mut pos: Vec<f64> = (0..n * D).map(|_| rng.uniform() * l).collect();
        // A few particles pinned to the faces / corners of the box.
        for i in 0..n.min(8) {
            for j in 0..D {
                match rng.below(4) {
                    0 => pos[i * D + j] = 0.0,
                    1 => pos[i * D + j] = l * (1.0 - 1e-16),
                    _ => {}
                }
            }
        }
        let monodisperse = rng.below(3) == 0;
        let radii: Vec<f64> = (0..n)
            .map(|_| {
                if monodisperse {
                    0.5
                } else {
                    rng.range(0.2, 0.7)
                }
            })
            .collect();
        let margin = if rng.below(4) == 0 {
            0.0
        } else {
            rng.range(0.0, 0.6)
        };
        check::<D>(&pos, &radii, margin, bx, label);
    }

    fn random_suite<const D: usize>(seed: u64)
    where
        Dim<D>: BroadPhase,
    {
        let mut rng = Rng(seed);
        let sizes = [2usize, 3, 5, 17, 64, 150, 500];
        let lengths = [3.0, 4.5, 5.9, 8.0, 13.7, 25.0];
        for &n in &sizes {
            for &l in &lengths {
                let offsets = [
                    0.0,
                    0.3 * l,
                    0.999 * l,
                    -0.3 * l,
                    -0.999 * l,
                    0.5 * l,
                    1.7 * l,
                    rng.range(-l, l),
                ];
                for &off in &offsets {
                    random_case::<D>(&mut rng, n, l, off, &format!("n={n} l={l}"));
                }
            }
        }
    }

    #[test]
    fn broadphase_random_2d() {
        random_suite::<2>(12345);
        random_suite::<2>(777);
    }

    #[test]
    fn broadphase_random_3d() {
        random_suite::<3>(54321);
        random_suite::<3>(999);
    }

    #[test]
    fn broadphase_dense_2d_and_3d() {
        // Dense bidisperse packings (many pairs) in reasonably large boxes.
        let mut rng = Rng(2024);
        for &(n, phi) in &[(400usize, 0.84f64), (500, 0.5)] {
            let radii: Vec<f64> = (0..n).map(|i| if i % 2 == 0 { 0.5 } else { 0.7 }).collect();
            let area: f64 = radii.iter().map(|a| std::f64::consts::PI * a * a).sum();
            let l = (area / phi).sqrt();
            for &off in &[0.0, 0.3 * l, 0.999 * l, -0.42 * l] {
                let bx = LeBox {
                    length: l,
                    offset: off,
                };
                let pos: Vec<f64> = (0..2 * n).map(|_| rng.uniform() * l).collect();
                check::<2>(&pos, &radii, 0.15, bx, "dense 2d");
            }
        }
        for &(n, phi) in &[(500usize, 0.64f64), (300, 0.3)] {
            let radii: Vec<f64> = (0..n).map(|i| if i % 2 == 0 { 0.5 } else { 0.7 }).collect();
            let vol: f64 = radii
                .iter()
                .map(|a| 4.0 / 3.0 * std::f64::consts::PI * a * a * a)
                .sum();
            let l = (vol / phi).cbrt();
            for &off in &[0.0, 0.3 * l, 0.999 * l, -0.42 * l] {
                let bx = LeBox {
                    length: l,
                    offset: off,
                };
                let pos: Vec<f64> = (0..3 * n).map(|_| rng.uniform() * l).collect();
                check::<3>(&pos, &radii, 0.15, bx, "dense 3d");
            }
        }
    }

    #[test]
    fn broadphase_y_boundary_and_corners_2d() {
        let l = 10.0;
        let r = [0.5; 2];
        for &off in &[0.0, 3.0, 9.99, -3.0, -9.99, 4.99, 27.5] {
            let bx = LeBox {
                length: l,
                offset: off,
            };
            // Particle 0 near the top; particle 1 near the bottom placed right under the image
            // of particle 0 one box down, i.e. at x0 - offset (mod L): separation (0.05, 0.8).
            let x0 = 0.3;
            let x1 = wrap(x0 - off + 0.05, l);
            let pos = [x0, l - 0.4, x1, 0.4];
            check::<2>(&pos, &r, 0.0, bx, "straddle y");
            assert_eq!(
                Dim::<2>::candidate_pairs_bvh(&pos, &r, 0.0, bx),
                vec![(0, 1)]
            );
            // Same x (no offset compensation): only a pair when the offset is ~0 mod L.
            let pos_naive = [x0, l - 0.4, x0, 0.4];
            let naive = Dim::<2>::candidate_pairs_cells(&pos_naive, &r, 0.0, bx);
            let off_wrapped = off - (off / l).round() * l;
            assert_eq!(
                naive.is_empty(),
                off_wrapped * off_wrapped + 0.64 >= 1.0,
                "off={off}"
            );
            check::<2>(&pos_naive, &r, 0.0, bx, "naive y");

            // Four particles at the four corners, then bottom corners plus top particles whose
            // image one box down, (x - offset, y - L), sits next to the bottom-left corner.
            let e = 0.1;
            let corners = [e, e, l - e, e, e, l - e, l - e, l - e];
            check::<2>(&corners, &[0.5; 4], 0.1, bx, "corners");
            let sheared = [
                e,
                e,
                l - e,
                e,
                wrap(e + off, l),
                l - e,
                wrap(-e + off, l),
                l - e,
                wrap(l - e + off, l),
                l - e,
            ];
            check::<2>(&sheared, &[0.5; 5], 0.1, bx, "sheared corners");
            // All five are within ~0.3 of the corner point once sheared images are taken.
            let got = Dim::<2>::candidate_pairs_bvh(&sheared, &[0.5; 5], 0.1, bx);
            let all: Vec<(u32, u32)> = (0..5)
                .flat_map(|i| (i + 1..5).map(move |k| (i, k)))
                .collect();
            assert_eq!(got, all, "off={off}");
        }
    }

    #[test]
    fn broadphase_y_boundary_and_corners_3d() {
        let l = 7.0;
        let mut rng = Rng(31337);
        for &off in &[0.0, 2.1, 6.993, -2.1, -6.993, 3.5] {
            let bx = LeBox {
                length: l,
                offset: off,
            };
            let e = 0.05;
            // All 8 corners of the cube, plus top-face particles whose image one box down
            // (x - offset) sits at a bottom-face corner.
            let mut pos = Vec::new();
            for c in 0..8 {
                for j in 0..3 {
                    pos.push(if (c >> j) & 1 == 1 { l - e } else { e });
                }
            }
            for &x in &[e, l - e] {
                for &z in &[e, l - e] {
                    pos.extend_from_slice(&[wrap(x + off, l), l - e, z]);
                }
            }
            let n = pos.len() / 3;
            check::<3>(&pos, &vec![0.4; n], 0.05, bx, "corners 3d");
            // The 4 bottom-face corners (y = e) and the 4 extra top particles are all within
            // ~0.17 of the periodic cube corner: every pair among them must be reported.
            let got = Dim::<3>::candidate_pairs_cells(&pos, &vec![0.4; n], 0.05, bx);
            let group = [0u32, 1, 4, 5, 8, 9, 10, 11];
            for (a, &i) in group.iter().enumerate() {
                for &k in &group[a + 1..] {
                    assert!(got.contains(&(i, k)), "off={off}: missing ({i}, {k})");
                }
            }
            // Clusters straddling the y boundary at random x, z.
            let mut pos = Vec::new();
            for _ in 0..40 {
                let x = rng.uniform() * l;
                let z = rng.uniform() * l;
                pos.extend_from_slice(&[x, rng.uniform() * 0.5, z]);
                pos.extend_from_slice(&[
                    // top particle whose image one box down, (x - offset, y - L), is close
                    wrap(x + off + rng.range(-0.6, 0.6), l),
                    l - rng.uniform() * 0.5,
                    wrap(z + rng.range(-0.6, 0.6), l),
                ]);
            }
            let n = pos.len() / 3;
            check::<3>(&pos, &vec![0.3; n], 0.1, bx, "straddle 3d");
        }
    }

    #[test]
    fn broadphase_exact_threshold_and_fallback() {
        // Square lattice with spacing exactly equal to the cut-off: no pair (strict `<`),
        // then spacing slightly smaller: all lattice neighbours.
        let m = 8;
        for &(spacing, margin) in &[(1.0, 0.0), (1.0, 0.25), (1.0 - 1e-9, 0.0)] {
            let l = spacing * m as f64;
            let mut pos = Vec::new();
            for a in 0..m {
                for b in 0..m {
                    pos.extend_from_slice(&[a as f64 * spacing, b as f64 * spacing]);
                }
            }
            let radii = vec![0.5; m * m];
            for &off in &[0.0, spacing, 0.5 * spacing, -3.0 * spacing] {
                check::<2>(
                    &pos,
                    &radii,
                    margin,
                    LeBox {
                        length: l,
                        offset: off,
                    },
                    "lattice",
                );
            }
        }
        // Boxes too small for the ghost / cell algorithms: brute-force fallback.
        let mut rng = Rng(4);
        for &l in &[1.0, 2.0, 2.9] {
            for &off in &[0.0, 0.37, -1.3] {
                random_case::<2>(&mut rng, 20, l, off * l, "small box 2d");
                random_case::<3>(&mut rng, 20, l, off * l, "small box 3d");
            }
        }
        // Degenerate sizes.
        let bx = LeBox {
            length: 5.0,
            offset: 1.0,
        };
        assert!(Dim::<2>::candidate_pairs_bvh(&[], &[], 0.1, bx).is_empty());
        assert!(Dim::<3>::candidate_pairs_cells(&[1.0, 1.0, 1.0], &[0.5], 0.1, bx).is_empty());
    }

    #[test]
    fn broadphase_unwrapped_input_is_tolerated() {
        // Not the documented contract, but must still give the min-image answer.
        let mut rng = Rng(99);
        for &off in &[0.0, 2.5, -7.3] {
            let l = 9.0;
            let bx = LeBox {
                length: l,
                offset: off,
            };
            let n = 200;
            let pos: Vec<f64> = (0..2 * n).map(|_| rng.range(-2.0 * l, 3.0 * l)).collect();
            let radii: Vec<f64> = (0..n).map(|_| rng.range(0.2, 0.6)).collect();
            check::<2>(&pos, &radii, 0.1, bx, "unwrapped 2d");
            let pos: Vec<f64> = (0..3 * n).map(|_| rng.range(-2.0 * l, 3.0 * l)).collect();
            check::<3>(&pos, &radii, 0.1, bx, "unwrapped 3d");
            // Coordinates exactly at L are accepted as is.
            let pos = [l, l, 0.0, 0.0, 0.5 * l, l];
            check::<2>(&pos, &[0.4; 3], 0.0, bx, "at L");
        }
    }

    #[test]
    fn broadphase_min_image_hand_cases() {
        let bx = LeBox {
            length: 10.0,
            offset: 3.0,
        };
        let close = |a: &[f64], b: &[f64]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-12);
        // No wrapping needed.
        let mut d = [1.0, 2.0];
        min_image(&mut d, bx);
        assert!(close(&d, &[1.0, 2.0]));
        // Pure x wrap.
        let mut d = [9.0, 0.0];
        min_image(&mut d, bx);
        assert!(close(&d, &[-1.0, 0.0]));
        // y wrap: k near the top, i near the bottom -> k seen one box down, x shifted by
        // -offset: (1, 9) -> (1 - 3, 9 - 10) = (-2, -1).
        let mut d = [1.0, 9.0];
        min_image(&mut d, bx);
        assert!(close(&d, &[-2.0, -1.0]));
        // y wrap downwards: (1, -9) -> (1 + 3, 1) = (4, 1).
        let mut d = [1.0, -9.0];
        min_image(&mut d, bx);
        assert!(close(&d, &[4.0, 1.0]));
        // y wrap followed by x wrap: (-8, 9) -> (-11, -1) -> (-1, -1).
        let mut d = [-8.0, 9.0];
        min_image(&mut d, bx);
        assert!(close(&d, &[-1.0, -1.0]));
        // 3D: z wrapped independently, x shifted by offset.
        let bx3 = LeBox {
            length: 4.0,
            offset: -1.5,
        };
        let mut d = [0.5, 3.0, -3.5];
        min_image(&mut d, bx3);
        // ny = 1: y = -1, x = 0.5 + 1.5 = 2.0 -> round(0.5) = 1 -> -2.0 ; z = 0.5.
        assert!(close(&d, &[-2.0, -1.0, 0.5]));
        // Large offset (several boxes): x = 0.2 - 23.0 = -22.8 -> -22.8 + 24 = 1.2.
        let bx = LeBox {
            length: 6.0,
            offset: 23.0,
        };
        let mut d = [0.2, 5.0, 0.0];
        min_image(&mut d, bx);
        assert!(close(&d, &[1.2, -1.0, 0.0]));
        // Image consistency: a particle at (x, y) and its own image one box up
        // (x + offset, y + L) are at zero distance.
        let bx = LeBox {
            length: 10.0,
            offset: 3.7,
        };
        let mut d = [3.7, 10.0];
        min_image(&mut d, bx);
        assert!(close(&d, &[0.0, 0.0]));
    }
}
