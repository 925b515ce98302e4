//! Preparation: near contacts closed by projection, and the prepared state at its target.
use asm_core::{prepare, Accuracy, Ensemble, PrepareParams, Simulation, Sizes, Start, Target};

/// A pair within `close` of touching starts in contact, touching to the projection's
/// tolerance; a pair beyond it stays free.
#[test]
fn near_contacts_within_close_start_touching() {
    let l = 10.0;
    // 2D, compressed by the shear: k above-left of i
    let pair = |gap: f64| {
        let th: f64 = 2.3;
        let r = 1.0 + gap;
        vec![[5.0, 5.0], [5.0 + r * th.cos(), 5.0 + r * th.sin()]]
    };
    let sim = Simulation::<2>::from_near_contacts(pair(0.005), vec![0.5, 0.5], l, Ensemble::Volume, Accuracy::default(), 0.01).unwrap();
    assert_eq!(sim.contacts(), &[(0, 1)]);
    assert!(sim.contact_gaps()[0].abs() <= 1e-13, "gap {}", sim.contact_gaps()[0]);
    assert!(sim.forces()[0] > 0.0);
    let sim = Simulation::<2>::from_near_contacts(pair(0.02), vec![0.5, 0.5], l, Ensemble::Volume, Accuracy::default(), 0.01).unwrap();
    assert!(sim.contacts().is_empty());
}

/// A 3D state prepared from random at p = 100 with the near-jamming start: at the target
/// pressure at once (the jammed soft start with its near contacts closed carries it),
/// without overlaps, forces ≥ 0, and not the compression's state.
#[test]
fn near_jamming_start_is_at_its_pressure_without_overlaps() {
    let params = PrepareParams {
        n: 256,
        sizes: Sizes::Bidisperse { ratio: 1.4 },
        target: Target::Pressure(100.0),
        seed: 2,
        max_compression_rate: 1.0,
        equilibration_strain: 0.0,
        start: Start::NearJamming,
        ..PrepareParams::default()
    };
    let sim = prepare::<3>(&params).unwrap();
    let compressed = prepare::<3>(&PrepareParams { start: Start::Compression, ..params }).unwrap();
    // the start is kept (here it is not the compression's state)
    assert_ne!(compressed.packing_fraction(), sim.packing_fraction());
    assert!((sim.pressure() - 100.0).abs() <= 1e-9 * 100.0, "p = {}", sim.pressure());
    assert!(sim.dilation_rate() > -1.0);
    assert!(2.0 * sim.contacts().len() as f64 / 256.0 > 4.0);
    assert!(sim.forces().iter().all(|&f| f >= 0.0));
    assert!(sim.contact_gaps().iter().all(|&h| h.abs() <= 1e-12));
    let c = sim.configuration();
    for i in 0..c.positions.len() {
        for k in i + 1..c.positions.len() {
            // Lees–Edwards minimum image: an image one box up sits at x + offset
            let l = c.box_length;
            let mut d: Vec<f64> = (0..3).map(|a| c.positions[k][a] - c.positions[i][a]).collect();
            let ny = (d[1] / l).round();
            d[1] -= ny * l;
            d[0] -= ny * c.offset;
            d[0] -= l * (d[0] / l).round();
            d[2] -= l * (d[2] / l).round();
            let gap = d.iter().map(|x| x * x).sum::<f64>().sqrt() - c.radii[i] - c.radii[k];
            assert!(gap >= -1e-12, "pair ({i}, {k}) overlaps");
        }
    }
}

/// An interrupt stops `run` between two steps with `Interrupted`, at a valid state that runs
/// on; a preparation advanced chunk by chunk, one of them interrupted and resumed from its
/// last state, ends at its target.
#[test]
fn interrupt_stops_between_steps_and_the_state_runs_on() {
    use asm_core::{start, AsmError, Interrupt, Stage};
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::sync::Arc;
    let params = PrepareParams { n: 64, target: Target::Pressure(10.0), seed: 3, equilibration_strain: 0.03, ..PrepareParams::default() };
    let polls = Arc::new(AtomicUsize::new(0));
    let counter = polls.clone();
    // asks to stop at the 40th poll
    let stop: Interrupt = Arc::new(move || counter.fetch_add(1, Ordering::SeqCst) >= 40);
    let (mut sim, mut prep) = start::<2>(&params, None).unwrap();
    assert_eq!(prep.stage(), Stage::Compression);
    sim.set_interrupt(Some(stop));
    let stopped = loop {
        match prep.advance(&mut sim) {
            Ok(Stage::Done) => panic!("finished before the interrupt"),
            Ok(_) => {}
            Err(e) => break e,
        }
    };
    let AsmError::Interrupted { strain } = stopped else { panic!("{stopped}") };
    assert_eq!(strain, sim.strain());
    assert_eq!(polls.load(Ordering::SeqCst), 41);
    sim.set_interrupt(None);
    prep.finish(&mut sim).unwrap();
    assert!((sim.pressure() / 10.0 - 1.0).abs() < 1e-9, "p = {}", sim.pressure());
    assert!(sim.contact_gaps().iter().all(|&h| h > -1e-9), "overlap");
    assert_eq!(sim.strain(), 0.0);
}
