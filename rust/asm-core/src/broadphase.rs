//! TEMPORARY brute-force stand-in (replaced by the parry broad phase).
#![allow(missing_docs)]
pub struct Dim<const D: usize>;
#[derive(Clone, Copy, Debug)]
pub struct LeBox {
    pub length: f64,
    pub offset: f64,
}
pub trait BroadPhase {
    fn candidate_pairs_bvh(
        positions: &[f64],
        radii: &[f64],
        margin: f64,
        bx: LeBox,
    ) -> Vec<(u32, u32)>;
    fn candidate_pairs_cells(
        positions: &[f64],
        radii: &[f64],
        margin: f64,
        bx: LeBox,
    ) -> Vec<(u32, u32)>;
}
fn brute<const D: usize>(p: &[f64], radii: &[f64], margin: f64, bx: LeBox) -> Vec<(u32, u32)> {
    let n = radii.len();
    let mut out = Vec::new();
    for i in 0..n {
        for k in i + 1..n {
            let mut d = [0.0; D];
            for x in 0..D {
                d[x] = p[k * D + x] - p[i * D + x];
            }
            min_image(&mut d, bx);
            let r: f64 = d.iter().map(|v| v * v).sum::<f64>().sqrt();
            if r < radii[i] + radii[k] + margin {
                out.push((i as u32, k as u32));
            }
        }
    }
    out
}
impl BroadPhase for Dim<2> {
    fn candidate_pairs_bvh(p: &[f64], r: &[f64], m: f64, bx: LeBox) -> Vec<(u32, u32)> {
        brute::<2>(p, r, m, bx)
    }
    fn candidate_pairs_cells(p: &[f64], r: &[f64], m: f64, bx: LeBox) -> Vec<(u32, u32)> {
        brute::<2>(p, r, m, bx)
    }
}
impl BroadPhase for Dim<3> {
    fn candidate_pairs_bvh(p: &[f64], r: &[f64], m: f64, bx: LeBox) -> Vec<(u32, u32)> {
        brute::<3>(p, r, m, bx)
    }
    fn candidate_pairs_cells(p: &[f64], r: &[f64], m: f64, bx: LeBox) -> Vec<(u32, u32)> {
        brute::<3>(p, r, m, bx)
    }
}
pub fn min_image<const D: usize>(d: &mut [f64; D], bx: LeBox) {
    let l = bx.length;
    let ny = (d[1] / l).round();
    d[1] -= ny * l;
    d[0] -= ny * bx.offset;
    for x in 0..D {
        if x != 1 {
            d[x] -= l * (d[x] / l).round();
        }
    }
}
