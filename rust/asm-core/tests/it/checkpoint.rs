//! Checkpoints continue bit for bit; unrequested observables are not computed.
use asm_core::{prepare, Observe, PrepareParams, Simulation, Sizes, Target};

fn state(n: usize, p: f64, seed: u64) -> Simulation<2> {
    let params = PrepareParams {
        n,
        sizes: Sizes::Bidisperse { ratio: 1.4 },
        target: Target::Pressure(p),
        seed,
        equilibration_strain: 0.1,
        ..PrepareParams::default()
    };
    prepare::<2>(&params).unwrap()
}

fn bits(v: &[f64]) -> Vec<u64> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn restored_checkpoint_continues_bit_for_bit() {
    let mut a = state(64, 10.0, 3);
    a.run_to(0.05).unwrap();
    a.canonicalize().unwrap();
    let saved = a.save();
    let n_before = a.events().len();
    a.run_to(0.15).unwrap();
    let mut b = Simulation::<2>::restore(saved.clone()).unwrap();
    assert_eq!(b.save(), saved, "restore then save is the identity");
    b.run_to(0.15).unwrap();
    let (ea, eb) = (&a.events()[n_before..], b.events());
    assert!(ea.len() > 10, "too few events to test anything: {}", ea.len());
    assert_eq!(ea.len(), eb.len());
    for (x, y) in ea.iter().zip(eb) {
        assert_eq!(x.id, y.id);
        assert_eq!((x.i, x.k, x.kind), (y.i, y.k, y.kind));
        assert_eq!(bits(&[x.strain, x.v_coll, x.f_coll, x.omega_v, x.omega_c]), bits(&[y.strain, y.v_coll, y.f_coll, y.omega_v, y.omega_c]));
    }
    let (sa, sb) = (a.save(), b.save());
    assert_eq!(bits(&sa.positions), bits(&sb.positions));
    assert_eq!(bits(&sa.forces), bits(&sb.forces));
    assert_eq!(sa.net, sb.net);
    assert_eq!(sa.box_length.to_bits(), sb.box_length.to_bits());
}

#[test]
fn unrequested_observables_are_not_computed() {
    let mut a = state(64, 10.0, 4);
    let mut twin = state(64, 10.0, 4);
    a.set_observe(Observe::NONE).unwrap();
    twin.set_observe(Observe { response_every: 1, pre_state_every: 1, fields_every: 1 }).unwrap();
    let s0 = a.stats();
    a.run(0.05).unwrap();
    twin.run(0.05).unwrap();
    let s1 = a.stats();
    // measuring does not perturb the trajectory
    assert_eq!(bits(&a.save().positions), bits(&twin.save().positions));
    assert!(s1.collisions > s0.collisions);
    assert_eq!((s1.responses, s1.pre_states, s1.fields), (s0.responses, s0.pre_states, s0.fields));
    assert!(a.events().iter().all(|e| e.f_coll.is_nan() && e.pre.is_none() && e.fields.is_none()));
    // every 3rd collision: response and fields; pre-state at every collision
    a.set_observe(Observe { response_every: 3, pre_state_every: 1, fields_every: 3 }).unwrap();
    a.reset_log();
    a.run(0.05).unwrap();
    let s2 = a.stats();
    let coll: Vec<_> = a.events().iter().filter(|e| e.kind == asm_core::EventKind::Collision).collect();
    let n = coll.len() as u64;
    assert!(n >= 3);
    // (a grazing pair that ends without force is tried, and measured, without being logged)
    assert!(s2.pre_states - s1.pre_states >= n);
    assert!(coll.iter().all(|e| e.pre.is_some()));
    for (x, e) in coll.iter().enumerate() {
        assert_eq!(e.f_coll.is_finite(), x % 3 == 0, "collision {x}");
        assert_eq!(e.fields.is_some(), x % 3 == 0, "collision {x}");
    }
    assert!(s2.fields - s1.fields >= n.div_ceil(3));
    assert!(s2.responses - s1.responses < n, "responses at every collision");
}
