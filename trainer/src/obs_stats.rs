//! Running observation statistics for state normalization (Welford, mergeable).
//!
//! Each rollout accumulates its own statistics; the trainer merges them in rollout index
//! order after an update, so the merged result does not depend on thread scheduling.

use serde::{Deserialize, Serialize};

use crate::OBS_LEN;

/// Count, mean and sum of squared deviations per observation channel.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObsStats {
    pub count: u64,
    pub mean: [f64; OBS_LEN],
    pub m2: [f64; OBS_LEN],
}

impl Default for ObsStats {
    fn default() -> Self {
        Self {
            count: 0,
            mean: [0.0; OBS_LEN],
            m2: [0.0; OBS_LEN],
        }
    }
}

impl ObsStats {
    pub fn push(&mut self, observation: &[f64; OBS_LEN]) {
        self.count += 1;
        let n = self.count as f64;
        for ((mean, m2), &x) in self.mean.iter_mut().zip(&mut self.m2).zip(observation) {
            let delta = x - *mean;
            *mean += delta / n;
            *m2 += delta * (x - *mean);
        }
    }

    /// Chan et al.'s parallel combination of two sets of statistics.
    pub fn merge(&mut self, other: &ObsStats) {
        if other.count == 0 {
            return;
        }
        if self.count == 0 {
            *self = *other;
            return;
        }
        let (na, nb) = (self.count as f64, other.count as f64);
        let n = na + nb;
        for i in 0..OBS_LEN {
            let delta = other.mean[i] - self.mean[i];
            self.mean[i] += delta * nb / n;
            self.m2[i] += other.m2[i] + delta * delta * na * nb / n;
        }
        self.count += other.count;
    }

    /// Mean and standard deviation for the policy's normalizer. Channels with (almost) no
    /// spread get std 1 so that normalization never divides by zero.
    pub fn mean_std(&self) -> ([f64; OBS_LEN], [f64; OBS_LEN]) {
        let mut std = [1.0; OBS_LEN];
        if self.count >= 2 {
            for (s, m2) in std.iter_mut().zip(&self.m2) {
                let sd = (m2 / (self.count - 1) as f64).sqrt();
                if sd > 1e-8 {
                    *s = sd;
                }
            }
        }
        let mean = if self.count == 0 {
            [0.0; OBS_LEN]
        } else {
            self.mean
        };
        (mean, std)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(i: usize) -> [f64; OBS_LEN] {
        std::array::from_fn(|c| ((i * 7 + c * 3) % 11) as f64 * 0.5 - c as f64)
    }

    #[test]
    fn welford_matches_two_pass_mean_and_variance() {
        let mut stats = ObsStats::default();
        let data: Vec<_> = (0..100).map(sample).collect();
        for x in &data {
            stats.push(x);
        }
        let (mean, std) = stats.mean_std();
        for c in 0..OBS_LEN {
            let m: f64 = data.iter().map(|x| x[c]).sum::<f64>() / 100.0;
            let v: f64 = data.iter().map(|x| (x[c] - m).powi(2)).sum::<f64>() / 99.0;
            assert!((mean[c] - m).abs() < 1e-12);
            assert!((std[c] - v.sqrt()).abs() < 1e-12);
        }
    }

    #[test]
    fn merging_parts_equals_pushing_everything() {
        let mut whole = ObsStats::default();
        let mut parts = [ObsStats::default(); 3];
        for i in 0..90 {
            whole.push(&sample(i));
            parts[i % 3].push(&sample(i));
        }
        let mut merged = ObsStats::default();
        for p in &parts {
            merged.merge(p);
        }
        assert_eq!(merged.count, whole.count);
        for c in 0..OBS_LEN {
            assert!((merged.mean[c] - whole.mean[c]).abs() < 1e-12);
            assert!((merged.m2[c] - whole.m2[c]).abs() < 1e-9);
        }
    }

    #[test]
    fn constant_channels_normalize_with_unit_std() {
        let mut stats = ObsStats::default();
        for _ in 0..10 {
            stats.push(&[2.0; OBS_LEN]);
        }
        let (mean, std) = stats.mean_std();
        assert_eq!(mean, [2.0; OBS_LEN]);
        assert_eq!(std, [1.0; OBS_LEN]);
    }
}
