//! Costs of the parts of one event on every recorded state (`benches/states/`): contact detection,
//! assembly of N, symbolic and numeric factorisation, one solve pair (the floor of a
//! collision's cost), one PCG solve with a stale factor, the LCP from scratch, and one whole
//! collision with each solver policy. `cargo bench -p asm-core` (add a filter, e.g.
//! `-- 2d_n1024`, to run one state). States are recorded by the throughput example.
use asm_core::solver::NMatrix;
use asm_core::{BroadPhase, Configuration, Dim, Ensemble, Accuracy, Simulation, SolverPolicy};
use criterion::{criterion_group, criterion_main, BatchSize, Criterion, SamplingMode};
use std::hint::black_box;
use std::path::PathBuf;
use std::time::Duration;

/// The recorded states, `{D}d_n{N}_p{P}_seed{S}.txt`: (name, dimension, pressure).
fn states() -> Vec<(String, usize, f64)> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("benches/states");
    let mut out: Vec<(String, usize, f64)> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .filter_map(|e| {
            let name = e.ok()?.path().file_stem()?.to_str()?.to_string();
            let parts: Vec<&str> = name.split('_').collect();
            let d = parts.first()?.strip_suffix('d')?.parse().ok()?;
            let p = parts.get(2)?.strip_prefix('p')?.parse().ok()?;
            Some((name, d, p))
        })
        .collect();
    out.sort_by(|a, b| a.partial_cmp(b).unwrap());
    out
}

fn load<const D: usize>(name: &str, p: f64, solver: SolverPolicy) -> Option<Simulation<D>>
where
    Dim<D>: BroadPhase,
{
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(format!("benches/states/{name}.txt"));
    let text = std::fs::read_to_string(&path).ok()?;
    let c = Configuration::<D>::from_text(&text).expect("recorded state");
    let ens = Ensemble::Pressure { target: p, max_compression_rate: 10.0 };
    let acc = Accuracy { solver, ..Accuracy::default() };
    Some(Simulation::from_state(c.positions, c.radii, c.box_length, c.offset, ens, acc).expect("from_state"))
}

fn bench_state<const D: usize>(c: &mut Criterion, name: &str, p: f64)
where
    Dim<D>: BroadPhase,
{
    let Some(sim) = load::<D>(name, p, SolverPolicy::Pcg) else {
        eprintln!("no recorded state {name}: skipped (record it with the throughput example)");
        return;
    };
    let mut g = c.benchmark_group(name);
    // flat sampling: the large states take up to seconds per iteration
    g.sample_size(10).sampling_mode(SamplingMode::Flat).measurement_time(Duration::from_secs(3)).warm_up_time(Duration::from_secs(1));
    let flat: Vec<f64> = sim.positions().iter().flatten().cloned().collect();
    let bx = asm_core::LeBox { length: sim.box_length(), offset: sim.lees_edwards_offset() };
    g.bench_function("contact_detection_cells", |b| {
        b.iter(|| Dim::<D>::candidate_pairs_cells(black_box(&flat), sim.radii(), 0.3, bx))
    });
    g.bench_function("contact_detection_parry_bvh", |b| {
        b.iter(|| Dim::<D>::candidate_pairs_bvh(black_box(&flat), sim.radii(), 0.3, bx))
    });
    let pairs = sim.contacts().to_vec();
    let normals = sim.normals().to_vec();
    let mask = vec![true; pairs.len()];
    g.bench_function("assembly", |b| {
        b.iter(|| {
            let mut m = NMatrix::new(black_box(&pairs), sim.n());
            m.assemble(&normals, D, &mask, 1e-12);
            m
        })
    });
    g.bench_function("symbolic_and_numeric_factorisation", |b| {
        b.iter(|| {
            let mut m = NMatrix::new(&pairs, sim.n());
            m.factor(&normals, D, &mask, 1e-12);
            m
        })
    });
    let mut m = NMatrix::new(&pairs, sim.n());
    m.factor(&normals, D, &mask, 1e-12);
    eprintln!("{name}: N_c = {}, nnz(N) = {}, nnz(L) = {}", pairs.len(), m.nnz(), m.nnz_factor());
    g.bench_function("numeric_factorisation", |b| b.iter(|| m.factorize()));
    let rhs: Vec<f64> = (0..pairs.len()).map(|c| 1.0 + (c % 7) as f64).collect();
    g.bench_function("solve_pair", |b| {
        b.iter(|| {
            let mut x = rhs.clone();
            m.solve_in_place(black_box(&mut x));
            x
        })
    });
    let mut y = vec![0.0; pairs.len()];
    g.bench_function("product_with_N", |b| b.iter(|| m.mul(black_box(&rhs), &mut y)));
    let saved = sim.save();
    g.bench_function("lcp_from_scratch", |b| {
        b.iter_batched(
            || saved.clone(),
            |s| Simulation::<D>::from_state(s.positions.chunks(D).map(|x| std::array::from_fn(|a| x[a])).collect(), s.radii, s.box_length, s.offset, s.ensemble, s.accuracy),
            BatchSize::LargeInput,
        )
    });
    for policy in SolverPolicy::ALL {
        let mut s = saved.clone();
        s.accuracy.solver = policy;
        // warm: the copy resolves one collision first (its first factorisations), then the
        // next collision is timed
        g.bench_function(format!("one_collision_{}", policy.name()), |b| {
            b.iter_batched(
                || {
                    let mut sim = Simulation::<D>::restore(s.clone()).unwrap();
                    sim.next_collision(1.0).unwrap();
                    sim
                },
                |mut sim| {
                    sim.next_collision(1.0).unwrap();
                    sim
                },
                BatchSize::LargeInput,
            )
        });
    }
    g.finish();
}

fn benches(c: &mut Criterion) {
    for (name, d, p) in states() {
        match d {
            2 => bench_state::<2>(c, &name, p),
            _ => bench_state::<3>(c, &name, p),
        }
    }
}

criterion_group!(engine, benches);
criterion_main!(engine);
