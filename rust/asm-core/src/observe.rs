//! What the engine measures at collisions beyond the event itself. Each observable is
//! computed only for the collisions a run asks for; the counters in [`crate::Stats`] show it.

/// Sampling of the per-collision observables: every k-th collision (counting from the first
/// collision of the log, which starts again after a preparation), 0 for never.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Observe {
    /// Linear response of docs/observables.md §2: f_coll, Ω_v, Ω_c, Δσ (one refined solve each).
    pub response_every: u64,
    /// The state just before the collision ([`PreState`]).
    pub pre_state_every: u64,
    /// The response fields Δf and ΔV with the configuration ([`Fields`]).
    pub fields_every: u64,
}

impl Default for Observe {
    /// The linear response at every collision; no pre-state, no fields.
    fn default() -> Self {
        Observe { response_every: 1, pre_state_every: 0, fields_every: 0 }
    }
}

impl Observe {
    /// Nothing beyond the events themselves (what a preparation uses).
    pub const NONE: Observe = Observe { response_every: 0, pre_state_every: 0, fields_every: 0 };

    /// Whether collision number `index` (0-based) is sampled with period `every`.
    pub fn due(every: u64, index: u64) -> bool {
        every > 0 && index % every == 0
    }
}

/// The state just before a collision.
#[derive(Clone, Debug, PartialEq)]
pub struct PreState {
    /// Pressure p.
    pub pressure: f64,
    /// Shear stress σ.
    pub shear_stress: f64,
    /// Number of contacts N_c.
    pub n_contacts: u64,
    /// Coordination 2N_c/N over all particles.
    pub z: f64,
    /// Coordination 2N_c'/N' with rattlers removed (docs/observables.md §1).
    pub z_rattler_free: f64,
    /// Number of rattlers.
    pub n_rattlers: u64,
    /// Smallest force among the rattler-free contacts (NaN if there is none).
    pub f_min: f64,
    /// Root mean square of |V_na| over the particles.
    pub rms_vna: f64,
}

/// The response to one collision (Fig. 1 of the seed): the network N_a (old contacts and α),
/// Δf on it, ΔV = S_aᵀΔf per particle, and the configuration just before the collision.
#[derive(Clone, Debug, PartialEq)]
pub struct Fields {
    /// Contacts of N_a, α among them.
    pub contacts: Vec<(u32, u32)>,
    /// Forces on these contacts just before the collision (0 for α).
    pub forces: Vec<f64>,
    /// Δf = −N_a⁻¹e_α v_coll on these contacts.
    pub delta_f: Vec<f64>,
    /// ΔV per particle, flat (D per particle).
    pub delta_v: Vec<f64>,
    /// Positions, flat (D per particle), wrapped into the box.
    pub positions: Vec<f64>,
    /// Box side.
    pub box_length: f64,
    /// Lees–Edwards offset.
    pub offset: f64,
}

/// Rattlers: particles left with fewer than D + 1 contacts when such particles are removed
/// recursively (docs/observables.md §1). Returns one flag per particle.
pub fn rattlers(n: usize, contacts: &[(u32, u32)], dim: usize) -> Vec<bool> {
    let mut adj: Vec<Vec<u32>> = vec![Vec::new(); n];
    for &(i, k) in contacts {
        adj[i as usize].push(k);
        adj[k as usize].push(i);
    }
    let mut degree: Vec<usize> = adj.iter().map(|a| a.len()).collect();
    let mut rattler = vec![false; n];
    let mut stack: Vec<usize> = (0..n).filter(|&a| degree[a] < dim + 1).collect();
    while let Some(a) = stack.pop() {
        if rattler[a] {
            continue;
        }
        rattler[a] = true;
        for &b in &adj[a] {
            let b = b as usize;
            if !rattler[b] {
                degree[b] -= 1;
                if degree[b] < dim + 1 {
                    stack.push(b);
                }
            }
        }
    }
    rattler
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rattlers_are_removed_recursively() {
        // 2D: a triangle 0-1-2 plus 3 hanging on 0 and 1; every particle has < 3 contacts
        // once 3 goes, so all are rattlers
        let c = [(0, 1), (1, 2), (0, 2), (0, 3), (1, 3)];
        assert_eq!(rattlers(4, &c, 2), vec![true; 4]);
        // K4 in 2D: every particle has 3 contacts, none is a rattler; a 5th with 2 is
        let c = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3), (0, 4), (1, 4)];
        assert_eq!(rattlers(5, &c, 2), vec![false, false, false, false, true]);
        // in 3D K4 is not rigid enough (3 < 4 contacts each)
        assert_eq!(rattlers(5, &c, 3), vec![true; 5]);
    }
}
