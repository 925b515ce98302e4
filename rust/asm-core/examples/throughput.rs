//! Prepares a state and shears it, printing the preparation time and collisions per second.
//! `cargo run --release -p asm-core --example throughput -- DIM N P STRAIN [SEED] [MAX_COMPRESSION_RATE]`
use asm_core::{prepare, PrepareParams, Sizes, Simulation, Target};
use std::time::Instant;

fn go<const D: usize>(n: usize, p: f64, strain: f64, seed: u64, rate: f64)
where
    asm_core::Dim<D>: asm_core::BroadPhase,
{
    let params = PrepareParams {
        n,
        sizes: Sizes::Bidisperse { ratio: 1.4 },
        target: Target::Pressure(p),
        seed,
        equilibration_strain: 0.0,
        max_compression_rate: rate,
        ..PrepareParams::default()
    };
    let t0 = Instant::now();
    let mut sim: Simulation<D> = prepare(&params).expect("prepare");
    let t_prep = t0.elapsed().as_secs_f64();
    let s0 = sim.stats();
    let t1 = Instant::now();
    sim.run(strain).expect("run");
    let t_run = t1.elapsed().as_secs_f64();
    let s1 = sim.stats();
    let coll = s1.collisions - s0.collisions;
    println!(
        "D={D} N={n} p={p}: prepare {t_prep:.2} s (phi {:.4}); run strain {strain}: {coll} collisions in {t_run:.2} s = {:.0} collisions/s; \
         steps {} rejected {} numeric {} symbolic {} z={:.3} p={:.3}",
        sim.packing_fraction(),
        coll as f64 / t_run,
        s1.steps - s0.steps,
        s1.rejected_steps - s0.rejected_steps,
        s1.numeric - s0.numeric,
        s1.symbolic - s0.symbolic,
        2.0 * sim.contacts().len() as f64 / n as f64,
        sim.pressure()
    );
}

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let dim: usize = a.get(1).map_or(2, |s| s.parse().unwrap());
    let n: usize = a.get(2).map_or(256, |s| s.parse().unwrap());
    let p: f64 = a.get(3).map_or(100.0, |s| s.parse().unwrap());
    let strain: f64 = a.get(4).map_or(0.1, |s| s.parse().unwrap());
    let seed: u64 = a.get(5).map_or(1, |s| s.parse().unwrap());
    let rate: f64 = a.get(6).map_or(PrepareParams::default().max_compression_rate, |s| s.parse().unwrap());
    match dim {
        2 => go::<2>(n, p, strain, seed, rate),
        3 => go::<3>(n, p, strain, seed, rate),
        _ => panic!("DIM must be 2 or 3"),
    }
}
