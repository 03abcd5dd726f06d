//! The distributional critic's arithmetic on plain `f32` slices: the fixed
//! support, N-step returns, the categorical projection of Bellemare et al.
//! (2017) and the per-sample cross-entropy that D4PG minimises (paper
//! section 7.6, Eq. 7).
//!
//! Nothing here allocates; callers pass preallocated output slices.

/// The fixed support `z_i = v_min + i * (v_max - v_min) / (atoms - 1)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Support {
    /// Smallest atom.
    pub v_min: f32,
    /// Largest atom.
    pub v_max: f32,
    /// Number of atoms (at least 2).
    pub atoms: usize,
}

impl Support {
    /// A support of `atoms` evenly spaced atoms on `[v_min, v_max]`.
    pub fn new(v_min: f32, v_max: f32, atoms: usize) -> Self {
        assert!(atoms >= 2, "a support needs at least 2 atoms, got {atoms}");
        assert!(v_max > v_min, "v_max ({v_max}) must exceed v_min ({v_min})");
        Self {
            v_min,
            v_max,
            atoms,
        }
    }

    /// Distance between neighbouring atoms.
    pub fn delta(&self) -> f32 {
        (self.v_max - self.v_min) / (self.atoms - 1) as f32
    }

    /// The value of atom `i`.
    pub fn atom(&self, i: usize) -> f32 {
        self.v_min + i as f32 * self.delta()
    }

    /// The expectation `sum_i p_i z_i` of a distribution on this support.
    pub fn mean(&self, probs: &[f32]) -> f32 {
        debug_assert_eq!(probs.len(), self.atoms);
        probs
            .iter()
            .enumerate()
            .map(|(i, p)| p * self.atom(i))
            .sum()
    }

    /// Projects the distribution `target_probs` on the shifted atoms
    /// `reward + discount * z_j` back onto this support (the categorical
    /// projection `Phi`), writing the result into `out`.
    ///
    /// Shifted atoms outside `[v_min, v_max]` are clamped to the edge atoms.
    /// With `discount = 0` (a terminal transition) every atom lands on
    /// `reward`, so the whole mass collapses onto the one or two atoms
    /// around the (clamped) reward. Mass is conserved exactly up to rounding.
    pub fn project(&self, target_probs: &[f32], reward: f32, discount: f32, out: &mut [f32]) {
        assert_eq!(target_probs.len(), self.atoms, "target_probs length");
        assert_eq!(out.len(), self.atoms, "projection output length");
        out.fill(0.0);
        let delta = self.delta();
        let last = (self.atoms - 1) as f32;
        for (j, &p) in target_probs.iter().enumerate() {
            if p == 0.0 {
                continue;
            }
            let shifted = (reward + discount * self.atom(j)).clamp(self.v_min, self.v_max);
            // Position on the support in units of atoms, in [0, atoms - 1].
            let b = ((shifted - self.v_min) / delta).clamp(0.0, last);
            let lower = b.floor();
            let upper = b.ceil();
            let l = lower as usize;
            if upper == lower {
                out[l] += p;
            } else {
                out[l] += p * (upper - b);
                out[upper as usize] += p * (b - lower);
            }
        }
    }
}

/// The discounted sum `sum_{n < steps} gamma^n r_n` of the first `steps`
/// rewards of an N-step sequence (`steps <= rewards.len()`; a sequence cut
/// by an episode end has fewer steps than N).
pub fn n_step_return(rewards: &[f32], steps: usize, gamma: f32) -> f32 {
    assert!(
        steps <= rewards.len(),
        "steps ({steps}) exceeds the sequence length ({})",
        rewards.len()
    );
    let mut total = 0.0;
    let mut weight = 1.0;
    for &r in &rewards[..steps] {
        total += weight * r;
        weight *= gamma;
    }
    total
}

/// The discount applied to the bootstrap value after `steps` steps:
/// `gamma^steps`, or 0 when the sequence ended in a terminal state.
pub fn bootstrap_discount(steps: usize, gamma: f32, terminal: bool) -> f32 {
    if terminal {
        0.0
    } else {
        gamma.powi(steps as i32)
    }
}

/// Numerically stable softmax of one row of logits into `out`.
pub fn softmax(logits: &[f32], out: &mut [f32]) {
    assert_eq!(logits.len(), out.len(), "softmax output length");
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0.0;
    for (o, &l) in out.iter_mut().zip(logits) {
        *o = (l - max).exp();
        sum += *o;
    }
    let inv = 1.0 / sum;
    for o in out.iter_mut() {
        *o *= inv;
    }
}

/// The cross-entropy `H(target, softmax(logits)) = -sum_i t_i log p_i` of
/// one sample, and its gradient `softmax(logits) - target` with respect to
/// the logits (scaled by `grad_scale`) written into `grad`.
pub fn cross_entropy_with_logits(
    logits: &[f32],
    target: &[f32],
    grad_scale: f32,
    grad: &mut [f32],
) -> f32 {
    assert_eq!(logits.len(), target.len(), "target length");
    assert_eq!(logits.len(), grad.len(), "gradient length");
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let sum: f32 = logits.iter().map(|&l| (l - max).exp()).sum();
    let log_sum = max + sum.ln();
    let mut loss = 0.0;
    for ((g, &l), &t) in grad.iter_mut().zip(logits).zip(target) {
        let log_p = l - log_sum;
        loss -= t * log_p;
        *g = grad_scale * (log_p.exp() - t);
    }
    loss
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f32, b: f32) -> bool {
        (a - b).abs() < 1e-5
    }

    #[test]
    fn atoms_are_evenly_spaced() {
        let s = Support::new(0.0, 100.0, 101);
        assert!(close(s.delta(), 1.0));
        assert!(close(s.atom(0), 0.0));
        assert!(close(s.atom(100), 100.0));
        assert!(close(s.atom(37), 37.0));
    }

    #[test]
    fn projection_splits_mass_between_neighbours_by_distance() {
        // Support {0, 1, 2, 3, 4}; all mass on atom 1; shift by 0.25 with
        // discount 1: 1.25 lies between atoms 1 and 2, a quarter of the way.
        let s = Support::new(0.0, 4.0, 5);
        let mut out = [0.0; 5];
        s.project(&[0.0, 1.0, 0.0, 0.0, 0.0], 0.25, 1.0, &mut out);
        assert!(close(out[1], 0.75) && close(out[2], 0.25), "{out:?}");
        assert!(close(out.iter().sum(), 1.0));
    }

    #[test]
    fn projection_hand_computed_case_with_discount() {
        // Support {0, 1, 2, 3, 4}; p = [0.1, 0.2, 0.3, 0.4, 0.0];
        // r = 1, gamma = 0.5: shifted atoms 1, 1.5, 2, 2.5, 3.
        // atom0 -> 1: m1 += 0.1
        // atom1 -> 1.5: m1 += 0.1, m2 += 0.1
        // atom2 -> 2: m2 += 0.3
        // atom3 -> 2.5: m2 += 0.2, m3 += 0.2
        let s = Support::new(0.0, 4.0, 5);
        let mut out = [0.0; 5];
        s.project(&[0.1, 0.2, 0.3, 0.4, 0.0], 1.0, 0.5, &mut out);
        let expected = [0.0, 0.2, 0.6, 0.2, 0.0];
        for (o, e) in out.iter().zip(expected) {
            assert!(close(*o, e), "{out:?} vs {expected:?}");
        }
    }

    #[test]
    fn projection_conserves_mass_and_clamps_at_the_edges() {
        let s = Support::new(0.0, 100.0, 101);
        let mut probs = vec![0.0; 101];
        let mut out = vec![0.0; 101];
        for (i, p) in probs.iter_mut().enumerate() {
            *p = (i as f32 * 0.37).sin().abs() + 0.01;
        }
        let total: f32 = probs.iter().sum();
        probs.iter_mut().for_each(|p| *p /= total);
        // A large reward pushes every atom beyond v_max: all mass on the last.
        s.project(&probs, 150.0, 0.99, &mut out);
        assert!(close(out[100], 1.0), "{}", out[100]);
        // A negative reward below v_min with discount 0: all mass on atom 0.
        s.project(&probs, -5.0, 0.0, &mut out);
        assert!(close(out[0], 1.0), "{}", out[0]);
        // An ordinary case conserves mass and keeps the top edge populated.
        s.project(&probs, 3.3, 0.99, &mut out);
        assert!(close(out.iter().sum(), 1.0));
        assert!(out.iter().all(|&m| m >= 0.0));
        // Expected value moves exactly as r + gamma * E[z] when no clamping
        // happens: everything shifted stays below 100 only if E small, so
        // check with a distribution on low atoms.
        let mut low = vec![0.0; 101];
        low[10] = 0.5;
        low[20] = 0.5;
        s.project(&low, 3.3, 0.99, &mut out);
        assert!((s.mean(&out) - (3.3 + 0.99 * 15.0)).abs() < 1e-4);
    }

    #[test]
    fn terminal_transition_collapses_onto_the_reward() {
        let s = Support::new(0.0, 100.0, 101);
        let probs = vec![1.0 / 101.0; 101];
        let mut out = vec![0.0; 101];
        // discount 0: every atom lands on 2.4 -> 0.6 on atom 2, 0.4 on atom 3.
        s.project(&probs, 2.4, bootstrap_discount(5, 0.99, true), &mut out);
        assert!(close(out[2], 0.6) && close(out[3], 0.4), "{:?}", &out[..5]);
        assert!(close(out.iter().sum(), 1.0));
        // exactly on an atom: all mass there
        s.project(&probs, 7.0, 0.0, &mut out);
        assert!(close(out[7], 1.0));
    }

    #[test]
    fn n_step_return_stops_at_the_episode_end() {
        let rewards = [1.0, 2.0, 3.0, 4.0, 5.0];
        let g = 0.5f32;
        assert!(close(
            n_step_return(&rewards, 5, g),
            1.0 + 0.5 * 2.0 + 0.25 * 3.0 + 0.125 * 4.0 + 0.0625 * 5.0
        ));
        // A sequence cut after 2 steps ignores the padding rewards and
        // bootstraps with gamma^2 (or 0 when the cut is terminal).
        assert!(close(n_step_return(&rewards, 2, g), 2.0));
        assert!(close(bootstrap_discount(2, g, false), 0.25));
        assert_eq!(bootstrap_discount(2, g, true), 0.0);
        // The full target z'_i = R + gamma^steps z_i on a projected support.
        let s = Support::new(0.0, 10.0, 11);
        let mut target = vec![0.0; 11];
        target[4] = 1.0;
        let mut out = vec![0.0; 11];
        s.project(
            &target,
            n_step_return(&rewards, 2, g),
            bootstrap_discount(2, g, false),
            &mut out,
        );
        // 2 + 0.25 * 4 = 3 exactly.
        assert!(close(out[3], 1.0), "{out:?}");
    }

    #[test]
    fn cross_entropy_matches_its_definition_and_gradient() {
        let logits = [0.3, -1.2, 2.0, 0.0];
        let target = [0.1, 0.2, 0.6, 0.1];
        let mut p = [0.0; 4];
        softmax(&logits, &mut p);
        let expected: f32 = -target.iter().zip(&p).map(|(t, q)| t * q.ln()).sum::<f32>();
        let mut grad = [0.0; 4];
        let loss = cross_entropy_with_logits(&logits, &target, 2.0, &mut grad);
        assert!(close(loss, expected));
        for i in 0..4 {
            let mut bumped = logits;
            bumped[i] += 1e-2;
            let mut g2 = [0.0; 4];
            let up = cross_entropy_with_logits(&bumped, &target, 1.0, &mut g2);
            bumped[i] -= 2e-2;
            let down = cross_entropy_with_logits(&bumped, &target, 1.0, &mut g2);
            let numeric = (up - down) / 2e-2;
            assert!(
                (2.0 * numeric - grad[i]).abs() < 1e-3,
                "{i}: {numeric} {}",
                grad[i]
            );
        }
    }
}
