//! The reward the learner optimises, per step of a sampled N-step sequence
//! (paper Eq. 5 and Eq. 6; Algorithm 2 recomputes `D(s')` in the learner).

use protocol::config::RewardKind;

/// The per-step signals a reward is mixed from.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StepSignals {
    /// The sparse task reward (1 when stacked, else 0).
    pub sparse: f32,
    /// The dense staged task reward (section 7.4).
    pub dense: f32,
    /// `D(s')`: the discriminator's score of the next state, in (0, 1).
    pub imitation: f32,
    /// `D_goal(s')`: the goal discriminator's score of the next state.
    pub goal: f32,
}

/// Mixes one step's reward:
///
/// | kind | reward |
/// |---|---|
/// | `Dense` | dense |
/// | `Sparse` | sparse |
/// | `SparseImitation` | `alpha * sparse + (1 - alpha) * D(s')` (Eq. 5) |
/// | `GoalImitation` | `alpha * D_goal(s') + (1 - alpha) * D(s')` (Eq. 6) |
/// | `Imitation` | `D(s')` |
pub fn mix_reward(kind: RewardKind, alpha: f32, s: StepSignals) -> f32 {
    match kind {
        RewardKind::Dense => s.dense,
        RewardKind::Sparse => s.sparse,
        RewardKind::SparseImitation => alpha * s.sparse + (1.0 - alpha) * s.imitation,
        RewardKind::GoalImitation => alpha * s.goal + (1.0 - alpha) * s.imitation,
        RewardKind::Imitation => s.imitation,
    }
}

/// Whether the reward needs `D(s')` on the sequence's next states.
pub fn uses_discriminator(kind: RewardKind) -> bool {
    matches!(
        kind,
        RewardKind::SparseImitation | RewardKind::GoalImitation | RewardKind::Imitation
    )
}

/// Whether the reward needs `D_goal(s')` (and so a trained goal discriminator).
pub fn uses_goal_discriminator(kind: RewardKind) -> bool {
    kind == RewardKind::GoalImitation
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_kind_mixes_as_the_paper_says() {
        let s = StepSignals {
            sparse: 1.0,
            dense: 0.25,
            imitation: 0.8,
            goal: 0.4,
        };
        assert_eq!(mix_reward(RewardKind::Dense, 0.5, s), 0.25);
        assert_eq!(mix_reward(RewardKind::Sparse, 0.5, s), 1.0);
        assert!(
            (mix_reward(RewardKind::SparseImitation, 0.25, s) - (0.25 + 0.75 * 0.8)).abs() < 1e-6
        );
        assert!((mix_reward(RewardKind::GoalImitation, 0.5, s) - (0.2 + 0.4)).abs() < 1e-6);
        assert_eq!(mix_reward(RewardKind::Imitation, 0.5, s), 0.8);
        assert!(!uses_discriminator(RewardKind::Sparse));
        assert!(uses_discriminator(RewardKind::GoalImitation));
        assert!(uses_goal_discriminator(RewardKind::GoalImitation));
        assert!(!uses_goal_discriminator(RewardKind::Imitation));
    }
}
