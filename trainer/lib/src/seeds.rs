//! The trainer's seed streams, derived with the contract's one seed scheme
//! (`rally_contract::seeds`, which also gives the evaluation episodes that `rally play`
//! and `sim-process throws` share): ES keys, training and check episodes, replay draws,
//! all in the training half of the seed space.

pub use rally_contract::seeds::{EVAL_BIT, derive, eval_episode, mix64};

const DOMAIN_ES_KEY: u64 = 0x4553_5F4B_4559; // "ES_KEY"
const DOMAIN_TRAIN_EPISODE: u64 = 0x0054_5241_494E; // "TRAIN"
const DOMAIN_CHECK_EPISODE: u64 = 0x0043_4845_434B; // "CHECK"
const DOMAIN_REPLAY_DRAW: u64 = 0x5245_504C_4159; // "REPLAY"

/// The perturbation key of one ES update.
pub fn es_key(run_seed: u64, update: u64) -> u64 {
    derive(&[DOMAIN_ES_KEY, run_seed, update])
}

/// Episode seed of one training rollout. The sign of the perturbation is deliberately not an
/// input: both halves of an antithetic pair see the same throw (common random numbers), so
/// their return difference measures the perturbation rather than the throw.
pub fn train_episode(run_seed: u64, update: u64, direction: u32, repeat: u32) -> u64 {
    derive(&[
        DOMAIN_TRAIN_EPISODE,
        run_seed,
        update,
        u64::from(direction),
        u64::from(repeat),
    ]) & !EVAL_BIT
}

/// The word that decides whether training job (update, direction, repeat) replays a missed
/// throw, and which one. Like the episode seed it ignores the sign.
pub fn replay_draw(run_seed: u64, update: u64, direction: u32, repeat: u32) -> u64 {
    derive(&[
        DOMAIN_REPLAY_DRAW,
        run_seed,
        update,
        u64::from(direction),
        u64::from(repeat),
    ])
}

/// Episode seed of the periodic unperturbed check of the current policy during training
/// (used for curriculum end conditions and the best-policy choice). Training half.
pub fn check_episode(run_seed: u64, update: u64, episode: u32) -> u64 {
    derive(&[DOMAIN_CHECK_EPISODE, run_seed, update, u64::from(episode)]) & !EVAL_BIT
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn training_and_evaluation_seeds_are_disjoint_by_construction() {
        for s in 0..50 {
            for e in 0..50 {
                assert_eq!(train_episode(s, e, 3, 1) & EVAL_BIT, 0);
                assert_eq!(check_episode(s, e, 2) & EVAL_BIT, 0);
                assert_ne!(eval_episode(s, e) & EVAL_BIT, 0);
            }
        }
    }

    #[test]
    fn derivation_depends_on_every_word_and_their_order() {
        let base = train_episode(1, 2, 3, 4);
        assert_ne!(base, train_episode(0, 2, 3, 4));
        assert_ne!(base, train_episode(1, 0, 3, 4));
        assert_ne!(base, train_episode(1, 2, 0, 4));
        assert_ne!(base, train_episode(1, 2, 3, 0));
        assert_ne!(derive(&[1, 2]), derive(&[2, 1]));
        assert_eq!(base, train_episode(1, 2, 3, 4));
    }
}
