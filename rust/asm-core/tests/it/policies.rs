//! Every solver policy follows the same trajectory: the same events in the same order, with
//! positions and collision observables that agree to tolerances set by the solves' round-off
//! (PCG stops at a residual of 1e-14 of the force scale, direct solves go to round-off)
//! amplified by the dynamics over the window. `refactor` and `reuse` factorise the same
//! matrices, so they agree bit for bit.
use asm_core::{prepare, EventKind, PrepareParams, Simulation, SolverPolicy, Sizes, Target};

fn run<const D: usize>(n: usize, p: f64, strain: f64) -> Vec<(SolverPolicy, Simulation<D>)>
where
    asm_core::Dim<D>: asm_core::BroadPhase,
{
    let params = PrepareParams {
        n,
        sizes: Sizes::Bidisperse { ratio: 1.4 },
        target: Target::Pressure(p),
        seed: 5,
        equilibration_strain: 0.05,
        ..PrepareParams::default()
    };
    let mut sim = prepare::<D>(&params).unwrap();
    sim.canonicalize().unwrap();
    let saved = sim.save();
    SolverPolicy::ALL
        .into_iter()
        .map(|policy| {
            let mut s = saved.clone();
            s.accuracy.solver = policy;
            let mut sim = Simulation::<D>::restore(s).unwrap();
            sim.run(strain).unwrap();
            (policy, sim)
        })
        .collect()
}

/// Largest differences from the baseline: (trajectory, observables). Trajectory: event
/// strains, positions [diameters] and forces / p, absolute. Observables: v_coll, f_coll, Ω_v,
/// Ω_c, relative, of the collisions whose response exists; both policies must flag the same
/// collisions as singular (closing a state of self-stress).
fn same_trajectory<const D: usize>(n: usize, p: f64, strain: f64, tol: [f64; 2])
where
    asm_core::Dim<D>: asm_core::BroadPhase,
{
    let runs = run::<D>(n, p, strain);
    let (_, base) = &runs[0];
    assert!(base.stats().collisions > 20, "too few collisions to compare: {}", base.stats().collisions);
    for (policy, sim) in &runs[1..] {
        let (ea, eb) = (base.events(), sim.events());
        assert_eq!(ea.len(), eb.len(), "{policy:?}: number of events");
        let mut worst = [0.0f64; 2];
        for (x, y) in ea.iter().zip(eb) {
            assert_eq!((x.kind, x.i, x.k), (y.kind, y.i, y.k), "{policy:?}: event {}", x.id);
            worst[0] = worst[0].max((x.strain - y.strain).abs());
            if x.kind == EventKind::Collision {
                assert_eq!(x.singular, y.singular, "{policy:?}: singular flag of event {}", x.id);
                let pairs = [(x.v_coll, y.v_coll), (x.f_coll, y.f_coll), (x.omega_v, y.omega_v), (x.omega_c, y.omega_c)];
                for (a, b) in if x.singular { &pairs[..1] } else { &pairs[..] } {
                    worst[1] = worst[1].max((a - b).abs() / a.abs());
                }
            }
        }
        for (a, b) in base.positions().iter().zip(&sim.positions()) {
            for x in 0..D {
                let d = (a[x] - b[x]).abs();
                worst[0] = worst[0].max(d.min(base.box_length() - d));
            }
        }
        assert_eq!(base.contacts(), sim.contacts(), "{policy:?}: final contacts");
        for (a, b) in base.forces().iter().zip(sim.forces()) {
            worst[0] = worst[0].max((a - b).abs() / p);
        }
        eprintln!(
            "D={D} {policy:?} vs refactor: trajectory {:.1e}, observables {:.1e}, singular responses {}",
            worst[0], worst[1], sim.stats().singular_responses
        );
        for x in 0..2 {
            assert!(worst[x] <= tol[x], "{policy:?}: differences {worst:?} exceed {tol:?}");
        }
    }
}

#[test]
fn policies_agree_2d() {
    same_trajectory::<2>(64, 100.0, 0.05, [1e-8, 1e-5]);
}

#[test]
fn policies_agree_3d() {
    same_trajectory::<3>(64, 100.0, 0.01, [1e-8, 1e-5]);
}
