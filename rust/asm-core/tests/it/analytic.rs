//! Closed-form cases: a touching pair rotating in shear, a free pair colliding.
use asm_core::{Accuracy, Ensemble, EventKind, Simulation};

fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs().max(1e-300)
}

/// Two unit-diameter disks touching at angle θ0 ∈ (π/2, π): cot θ = cot θ0 + γ and
/// f = −cos θ sin θ / 2 until θ = π/2, where the contact opens.
#[test]
fn touching_pair_rotates_in_shear_2d() {
    let th0: f64 = 2.4;
    let l = 10.0;
    let c = [5.0, 5.0];
    let p0 = [c[0] - 0.5 * th0.cos(), c[1] - 0.5 * th0.sin()];
    let p1 = [c[0] + 0.5 * th0.cos(), c[1] + 0.5 * th0.sin()];
    let mut sim = Simulation::<2>::from_state(
        vec![p0, p1],
        vec![0.5, 0.5],
        l,
        0.0,
        Ensemble::Volume,
        fine(),
    )
    .unwrap();
    assert_eq!(sim.contacts(), &[(0, 1)]);
    let g_open = -1.0 / th0.tan();
    let mut g = 0.0;
    while g + 0.05 < 0.9 * g_open {
        sim.run(0.05).unwrap();
        g += 0.05;
        let p = sim.positions();
        let dx = p[1][0] - p[0][0];
        let d = [dx - l * (dx / l).round(), p[1][1] - p[0][1]];
        let th = d[1].atan2(d[0]);
        let cot = 1.0 / th0.tan() + sim.strain();
        let th_exact = std::f64::consts::FRAC_PI_2 - cot.atan();
        assert!(rel(th, th_exact) < 1e-8, "θ {th} vs {th_exact}");
        let f = -th.cos() * th.sin() / 2.0;
        assert!(
            rel(sim.forces()[0], f) < 1e-8,
            "f {} vs {f}",
            sim.forces()[0]
        );
    }
    sim.run(0.2).unwrap();
    let ev = sim.events();
    assert_eq!(ev.len(), 1, "{ev:?}");
    assert_eq!(ev[0].kind, EventKind::Opening);
    assert!(
        (ev[0].strain - g_open).abs() < 1e-8,
        "{} vs {g_open}",
        ev[0].strain
    );
    assert!(sim.contacts().is_empty());
}

/// A free pair brought together by the affine flow: collision strain, v_coll, f_coll,
/// Ω_v = 1/2, Ω_c = 1 and the opening strain, all by hand.
#[test]
fn free_pair_collides_and_opens() {
    let (dx0, dy) = (-2.0f64, 0.6f64);
    let l = 12.0;
    let p0 = [6.0, 6.0];
    let p1 = [6.0 + dx0, 6.0 + dy];
    let mut sim = Simulation::<2>::from_state(
        vec![p0, p1],
        vec![0.5, 0.5],
        l,
        0.0,
        Ensemble::Volume,
        fine(),
    )
    .unwrap();
    // (dx0 + dy γ)² + dy² = 1, earliest root
    let gc = (-(1.0 - dy * dy).sqrt() - dx0) / dy;
    let (nx, ny) = (dx0 + dy * gc, dy);
    let v_coll = nx * ny; // r n_x n_y with r = 1
    let cot_c = nx / ny;
    let g_open = gc - cot_c;
    sim.run(g_open + 0.5).unwrap();
    let ev = sim.events();
    assert_eq!(ev.len(), 2, "{ev:?}");
    assert_eq!(ev[0].kind, EventKind::Collision);
    assert!((ev[0].strain - gc).abs() < 1e-8, "{} vs {gc}", ev[0].strain);
    assert!(rel(ev[0].v_coll, v_coll) < 1e-8);
    assert!(rel(ev[0].f_coll, -v_coll / 2.0) < 1e-8);
    assert!(rel(ev[0].omega_v, 0.5) < 1e-12);
    assert!(rel(ev[0].omega_c, 1.0) < 1e-12);
    assert_eq!(ev[1].kind, EventKind::Opening);
    assert!(
        (ev[1].strain - g_open).abs() < 1e-8,
        "{} vs {g_open}",
        ev[1].strain
    );
}

/// Heun's global error is O(dt²): closed-form comparisons at 1e-8 need a small step bound.
fn fine() -> Accuracy {
    Accuracy {
        max_step: 1e-4,
        ..Accuracy::default()
    }
}

/// The default preset, without a hand-set `max_step`: the step's error control alone holds
/// the rotating pair's orientation and opening strain to 1e-6 (Heun at the default
/// `max_step`, without error control, was off by 1e-4).
#[test]
fn default_preset_holds_the_rotating_pair_to_1e_6() {
    let th0: f64 = 2.4;
    let (l, c) = (10.0, [5.0, 5.0]);
    let p0 = [c[0] - 0.5 * th0.cos(), c[1] - 0.5 * th0.sin()];
    let p1 = [c[0] + 0.5 * th0.cos(), c[1] + 0.5 * th0.sin()];
    let mut sim = Simulation::<2>::from_state(vec![p0, p1], vec![0.5, 0.5], l, 0.0, Ensemble::Volume, Accuracy::default()).unwrap();
    let g_open = -1.0 / th0.tan();
    while sim.strain() + 0.05 < g_open - 0.02 {
        sim.run(0.05).unwrap();
        let p = sim.positions();
        let dx = p[1][0] - p[0][0];
        let th = (p[1][1] - p[0][1]).atan2(dx - l * (dx / l).round());
        let th_exact = std::f64::consts::FRAC_PI_2 - (1.0 / th0.tan() + sim.strain()).atan();
        assert!((th - th_exact).abs() < 1e-6, "θ {th} vs {th_exact} at strain {}", sim.strain());
    }
    sim.run(g_open + 0.1 - sim.strain()).unwrap();
    let ev = sim.events();
    assert_eq!(ev.len(), 1, "{ev:?}");
    assert!((ev[0].strain - g_open).abs() < 1e-6, "{} vs {g_open}", ev[0].strain);
}
