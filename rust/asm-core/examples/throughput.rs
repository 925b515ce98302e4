//! Prepares a state, then shears copies of it with every solver policy, side by side, printing
//! the preparation time and collisions per second of each.
//! `cargo run --release -p asm-core --example throughput -- DIM N P STRAIN [SEED] [MAX_COMPRESSION_RATE] [POLICIES] [START]`
//! (POLICIES: comma-separated, default `refactor,reuse,pcg`; START: the preparation's
//! `compression`, the default, or `near_jamming`).
//!
//! A prepared state is recorded in `rust/asm-core/benches/states/` and read from there when
//! it exists (its contacts and forces are then solved afresh from the positions).
use asm_core::{prepare, Configuration, Ensemble, PrepareParams, Simulation, SolverPolicy, Sizes, Start, Target};
use std::path::PathBuf;
use std::time::Instant;

/// Where the state prepared for these parameters is recorded.
fn state_path(d: usize, n: usize, p: f64, seed: u64, start: Start) -> PathBuf {
    let tag = if start == Start::Compression { String::new() } else { format!("_{}", start.name()) };
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(format!("benches/states/{d}d_n{n}_p{p}_seed{seed}{tag}.txt"))
}

fn go<const D: usize>(n: usize, p: f64, strain: f64, seed: u64, rate: f64, policies: &[SolverPolicy], start: Start)
where
    asm_core::Dim<D>: asm_core::BroadPhase,
{
    let params = PrepareParams {
        n,
        sizes: Sizes::Bidisperse { ratio: 1.4 },
        target: Target::Pressure(p),
        seed,
        // as examples/bench.py: 2D states sheared a little after the compression
        equilibration_strain: if D == 2 { 0.05 } else { 0.0 },
        max_compression_rate: rate,
        start,
        ..PrepareParams::default()
    };
    let path = state_path(D, n, p, seed, start);
    let t0 = Instant::now();
    let mut sim: Simulation<D> = if let Ok(text) = std::fs::read_to_string(&path) {
        let c = Configuration::<D>::from_text(&text).expect("recorded state");
        let ens = Ensemble::Pressure { target: p, max_compression_rate: asm_core::prepare::RUN_COMPRESSION_CAP };
        let sim = Simulation::from_state(c.positions, c.radii, c.box_length, c.offset, ens, params.accuracy).expect("from_state");
        println!("read {}", path.display());
        sim
    } else {
        let sim = prepare(&params).expect("prepare");
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, sim.configuration().to_text()).unwrap();
        println!("recorded {}", path.display());
        sim
    };
    let t_prep = t0.elapsed().as_secs_f64();
    sim.canonicalize().expect("canonicalize");
    println!("D={D} N={n} p={p}: ready in {t_prep:.2} s (phi {:.4}, z {:.3})", sim.packing_fraction(), 2.0 * sim.contacts().len() as f64 / n as f64);
    let saved = sim.save();
    for &policy in policies {
        let mut s = saved.clone();
        s.accuracy.solver = policy;
        let mut sim = Simulation::<D>::restore(s).expect("restore");
        let s0 = sim.stats();
        let t1 = Instant::now();
        sim.run(strain).expect("run");
        let t_run = t1.elapsed().as_secs_f64();
        let s1 = sim.stats();
        let coll = (s1.collisions - s0.collisions) as f64;
        println!(
            "  {:>8}: {coll} collisions in {t_run:.2} s = {:.0} collisions/s; per collision: numeric {:.2} symbolic {:.2} solves {:.1} pcg iterations {:.1} prox steps {:.1} lcp iterations {:.1} trial steps {:.2} ({:.2} rejected)",
            policy.name(),
            coll / t_run,
            (s1.numeric - s0.numeric) as f64 / coll,
            (s1.symbolic - s0.symbolic) as f64 / coll,
            (s1.solves - s0.solves) as f64 / coll,
            (s1.pcg_iterations - s0.pcg_iterations) as f64 / coll,
            (s1.prox_steps - s0.prox_steps) as f64 / coll,
            (s1.lcp_iterations - s0.lcp_iterations) as f64 / coll,
            (s1.steps - s0.steps + s1.rejected_steps - s0.rejected_steps) as f64 / coll,
            (s1.rejected_steps - s0.rejected_steps) as f64 / coll,
        );
    }
}

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let dim: usize = a.get(1).map_or(2, |s| s.parse().unwrap());
    let n: usize = a.get(2).map_or(256, |s| s.parse().unwrap());
    let p: f64 = a.get(3).map_or(100.0, |s| s.parse().unwrap());
    let strain: f64 = a.get(4).map_or(0.1, |s| s.parse().unwrap());
    let seed: u64 = a.get(5).map_or(1, |s| s.parse().unwrap());
    let rate: f64 = a.get(6).map_or(PrepareParams::default().max_compression_rate, |s| s.parse().unwrap());
    let policies: Vec<SolverPolicy> = a
        .get(7)
        .map_or("refactor,reuse,pcg", |s| s.as_str())
        .split(',')
        .map(|s| SolverPolicy::from_name(s).expect("policy: refactor, reuse or pcg"))
        .collect();
    let start = a.get(8).map_or(Start::Compression, |s| Start::from_name(s).expect("START: compression or near_jamming"));
    match dim {
        2 => go::<2>(n, p, strain, seed, rate, &policies, start),
        3 => go::<3>(n, p, strain, seed, rate, &policies, start),
        _ => panic!("DIM must be 2 or 3"),
    }
}
