//! Missed-throw replay: a curriculum that spends part of each update on throws the policy
//! recently failed to hit, so the rare hard throws (short bounces near the net, the widest
//! landing points, the fastest and slowest balls) weigh in the gradient as much as the
//! common easy ones. It is a form of prioritized level replay (Jiang et al., 2021) over
//! episode seeds: a throw is fully named by its seed, so the buffer holds only seeds.
//!
//! Only fresh training episodes feed the buffer (a replayed throw is not re-added), and a
//! throw enters it when both halves of its antithetic pair missed the ball, i.e. it is hard
//! for the whole neighbourhood the update explores, not just for one bad perturbation.
//! Seeds age out first-in first-out. Check and evaluation seeds never enter it.

use serde::{Deserialize, Serialize};

use crate::seeds;

/// A stage's replay settings (`stages[i].replay`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReplayConfig {
    /// Expected fraction of an update's episodes that replay a missed throw, in (0, 1).
    pub fraction: f64,
    /// Most seeds kept; the oldest goes first.
    pub capacity: usize,
}

impl ReplayConfig {
    /// (field, message) of the first bad value.
    pub fn validate(&self) -> Result<(), (&'static str, String)> {
        if !(self.fraction > 0.0 && self.fraction < 1.0) {
            return Err((
                "replay.fraction",
                format!("must be in (0, 1), got {}", self.fraction),
            ));
        }
        if self.capacity == 0 {
            return Err(("replay.capacity", "must be >= 1, got 0".into()));
        }
        Ok(())
    }
}

/// The seeds of recently missed throws, as a ring. Plain data, so the checkpoint stores it
/// and a resumed run replays exactly the same throws.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReplayBuffer {
    /// Episode seeds of missed throws, at most `capacity` of them.
    pub seeds: Vec<u64>,
    /// Where the next seed goes once the ring is full.
    pub next: usize,
}

impl ReplayBuffer {
    /// Whether no seed is kept.
    pub fn is_empty(&self) -> bool {
        self.seeds.is_empty()
    }

    /// Seeds kept.
    pub fn len(&self) -> usize {
        self.seeds.len()
    }

    /// Drops every seed and restarts the ring.
    pub fn clear(&mut self) {
        self.seeds.clear();
        self.next = 0;
    }

    /// Adds `seed`, overwriting the oldest once `capacity` seeds are kept.
    pub fn push(&mut self, seed: u64, capacity: usize) {
        if self.seeds.len() < capacity {
            self.seeds.push(seed);
        } else {
            // A smaller capacity than the stored ring (an edited experiment) keeps the
            // first `capacity` slots.
            self.seeds.truncate(capacity);
            let slot = self.next % capacity;
            self.seeds[slot] = seed;
            self.next = (slot + 1) % capacity;
        }
    }

    /// The seed that training job (update, direction, repeat) replays, if it replays one:
    /// a pure function of its arguments and the buffer, so both halves of an antithetic
    /// pair and every thread count agree.
    pub fn draw(
        &self,
        config: &ReplayConfig,
        run_seed: u64,
        update: u64,
        direction: u32,
        repeat: u32,
    ) -> Option<u64> {
        if self.seeds.is_empty() {
            return None;
        }
        let word = seeds::replay_draw(run_seed, update, direction, repeat);
        let uniform = (word >> 11) as f64 / (1u64 << 53) as f64;
        (uniform < config.fraction)
            .then(|| self.seeds[(seeds::mix64(word) % self.seeds.len() as u64) as usize])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const CONFIG: ReplayConfig = ReplayConfig {
        fraction: 0.25,
        capacity: 3,
    };

    #[test]
    fn the_ring_keeps_the_newest_seeds() {
        let mut buffer = ReplayBuffer::default();
        for seed in 1..=5 {
            buffer.push(seed, CONFIG.capacity);
        }
        let mut kept = buffer.seeds.clone();
        kept.sort();
        assert_eq!(kept, vec![3, 4, 5]);
        buffer.push(6, CONFIG.capacity);
        let mut kept = buffer.seeds.clone();
        kept.sort();
        assert_eq!(kept, vec![4, 5, 6]);
        buffer.push(7, 2);
        assert_eq!(buffer.len(), 2);
        buffer.clear();
        assert!(buffer.is_empty());
    }

    #[test]
    fn draws_replay_about_the_configured_fraction_and_only_buffered_seeds() {
        let mut buffer = ReplayBuffer::default();
        assert_eq!(
            buffer.draw(&CONFIG, 1, 0, 0, 0),
            None,
            "empty: nothing to replay"
        );
        for seed in [10, 20, 30] {
            buffer.push(seed, CONFIG.capacity);
        }
        let mut replayed = 0;
        let mut seen = std::collections::BTreeSet::new();
        let jobs = 4000;
        for d in 0..jobs {
            if let Some(seed) = buffer.draw(&CONFIG, 1, 7, d, 0) {
                replayed += 1;
                seen.insert(seed);
            }
            assert_eq!(
                buffer.draw(&CONFIG, 1, 7, d, 0),
                buffer.draw(&CONFIG, 1, 7, d, 0)
            );
        }
        let fraction = replayed as f64 / jobs as f64;
        assert!((fraction - 0.25).abs() < 0.03, "replayed {fraction}");
        assert_eq!(seen.into_iter().collect::<Vec<_>>(), vec![10, 20, 30]);
    }

    #[test]
    fn bad_settings_are_refused_naming_the_field() {
        for (config, field) in [
            (
                ReplayConfig {
                    fraction: 0.0,
                    ..CONFIG
                },
                "replay.fraction",
            ),
            (
                ReplayConfig {
                    fraction: 1.0,
                    ..CONFIG
                },
                "replay.fraction",
            ),
            (
                ReplayConfig {
                    fraction: f64::NAN,
                    ..CONFIG
                },
                "replay.fraction",
            ),
            (
                ReplayConfig {
                    capacity: 0,
                    ..CONFIG
                },
                "replay.capacity",
            ),
        ] {
            assert_eq!(config.validate().unwrap_err().0, field);
        }
        assert!(CONFIG.validate().is_ok());
    }
}
