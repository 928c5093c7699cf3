//! Seed derivation: every random stream of a run comes from the run seed through these.
//!
//! Training and evaluation episode seeds live in disjoint halves of the u64 space (the top
//! bit), so an evaluation can never replay a throw that training used, whatever the seeds.

/// SplitMix64 finalizer: a bijective 64-bit mixer, so distinct inputs never collide.
pub fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Folds a sequence of words into one seed; order matters.
pub fn derive(words: &[u64]) -> u64 {
    words
        .iter()
        .fold(0x6A09_E667_F3BC_C908, |acc, &w| mix64(acc ^ mix64(w)))
}

const DOMAIN_ES_KEY: u64 = 0x4553_5F4B_4559; // "ES_KEY"
const DOMAIN_TRAIN_EPISODE: u64 = 0x0054_5241_494E; // "TRAIN"
const DOMAIN_EVAL_EPISODE: u64 = 0x4556_414C; // "EVAL"
const DOMAIN_CHECK_EPISODE: u64 = 0x0043_4845_434B; // "CHECK"
const DOMAIN_REPLAY_DRAW: u64 = 0x5245_504C_4159; // "REPLAY"
const EVAL_BIT: u64 = 1 << 63;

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

/// Episode seed of one evaluation throw: always in the evaluation half of the seed space.
pub fn eval_episode(eval_seed: u64, episode: u64) -> u64 {
    derive(&[DOMAIN_EVAL_EPISODE, eval_seed, episode]) | EVAL_BIT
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
