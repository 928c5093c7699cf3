//! The one seed scheme: every random stream of every Rally program comes from a run seed
//! through these, so the same `--seed` draws the same throws in `rally`, `sim-process` and
//! `trainer`.
//!
//! Training and evaluation episode seeds live in disjoint halves of the u64 space (the top
//! bit): a throw a policy is evaluated or played on can never be one it was trained on,
//! whatever the seeds. The trainer's own streams (ES keys, training episodes) are derived
//! with [`derive`] under their own domain words in the training half.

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

/// The top bit: set in evaluation (and played) episode seeds, clear in training ones.
pub const EVAL_BIT: u64 = 1 << 63;

const DOMAIN_EVAL_EPISODE: u64 = 0x4556_414C; // "EVAL"

/// Episode seed of throw `episode` of an evaluation or a played run seeded `seed`
/// (`trainer eval --seed`, `rally play --seed`, `sim-process throws --seed`): always in
/// the evaluation half of the seed space.
pub fn eval_episode(seed: u64, episode: u64) -> u64 {
    derive(&[DOMAIN_EVAL_EPISODE, seed, episode]) | EVAL_BIT
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn evaluation_seeds_are_distinct_reproducible_and_in_their_half() {
        let seeds: Vec<u64> = (0..1000).map(|e| eval_episode(7, e)).collect();
        let mut unique = seeds.clone();
        unique.sort_unstable();
        unique.dedup();
        assert_eq!(unique.len(), seeds.len());
        assert!(seeds.iter().all(|s| s & EVAL_BIT != 0));
        assert_eq!(eval_episode(7, 3), seeds[3]);
        assert_ne!(eval_episode(8, 3), seeds[3]);
        assert_ne!(derive(&[1, 2]), derive(&[2, 1]));
    }
}
