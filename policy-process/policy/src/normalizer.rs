//! Observation normalization: running statistics gathered by workers, merged,
//! then frozen into a `Normalizer` that the policy applies while acting.

use std::fmt;

use serde::{Deserialize, Serialize};

use crate::robot::OBS_LEN;

/// Frozen per-feature normalization x' = (x - mean) / std, then optionally
/// clipped to [-clip, clip]. `std` already includes its floor, so it is > 0.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Normalizer {
    mean: [f32; OBS_LEN],
    std: [f32; OBS_LEN],
    clip: Option<f32>,
}

/// Why a normalizer cannot be built.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum NormalizerError {
    /// A mean is NaN or infinite.
    NonFiniteMean {
        /// Index of the observation feature, 0 to 10.
        feature: usize,
        /// The mean given.
        value: f32,
    },
    /// std must be finite and strictly positive.
    InvalidStd {
        /// Index of the observation feature, 0 to 10.
        feature: usize,
        /// The std given.
        value: f32,
    },
    /// The clip must be finite and strictly positive.
    InvalidClip {
        /// The clip given.
        value: f32,
    },
    /// The std floor must be finite and strictly positive.
    InvalidStdFloor {
        /// The floor given.
        value: f32,
    },
    /// Statistics of zero observations describe nothing.
    NoSamples,
}

impl fmt::Display for NormalizerError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::NonFiniteMean { feature, value } => {
                write!(f, "normalizer mean of feature {feature} is {value}")
            }
            Self::InvalidStd { feature, value } => write!(
                f,
                "normalizer std of feature {feature} is {value}, expected finite and > 0"
            ),
            Self::InvalidClip { value } => {
                write!(f, "observation clip is {value}, expected finite and > 0")
            }
            Self::InvalidStdFloor { value } => {
                write!(f, "std floor is {value}, expected finite and > 0")
            }
            Self::NoSamples => write!(f, "observation statistics hold no samples"),
        }
    }
}

impl std::error::Error for NormalizerError {}

impl Normalizer {
    /// A normalizer from per-feature mean and std (std finite and > 0, its floor already applied)
    /// and an optional clip (finite and > 0; `None` leaves values unclipped).
    pub fn new(
        mean: [f32; OBS_LEN],
        std: [f32; OBS_LEN],
        clip: Option<f32>,
    ) -> Result<Self, NormalizerError> {
        for (feature, &value) in mean.iter().enumerate() {
            if !value.is_finite() {
                return Err(NormalizerError::NonFiniteMean { feature, value });
            }
        }
        for (feature, &value) in std.iter().enumerate() {
            if !(value.is_finite() && value > 0.0) {
                return Err(NormalizerError::InvalidStd { feature, value });
            }
        }
        if let Some(value) = clip
            && !(value.is_finite() && value > 0.0)
        {
            return Err(NormalizerError::InvalidClip { value });
        }
        Ok(Self { mean, std, clip })
    }

    /// Mean 0, std 1, no clip: observations pass through unchanged.
    pub fn identity() -> Self {
        Self {
            mean: [0.0; OBS_LEN],
            std: [1.0; OBS_LEN],
            clip: None,
        }
    }

    /// Per-feature mean subtracted from each observation.
    pub fn mean(&self) -> &[f32; OBS_LEN] {
        &self.mean
    }

    /// Per-feature standard deviation each observation is divided by; every value is > 0.
    pub fn std(&self) -> &[f32; OBS_LEN] {
        &self.std
    }

    /// Bound of the symmetric clip applied after scaling (`None`: no clip).
    pub fn clip(&self) -> Option<f32> {
        self.clip
    }

    /// Same statistics, another clip.
    pub fn with_clip(self, clip: Option<f32>) -> Result<Self, NormalizerError> {
        Self::new(self.mean, self.std, clip)
    }

    /// Division (not multiplication by a reciprocal) so the result is the one
    /// PyTorch's `(x - mean) / std` gives.
    #[inline(always)]
    pub fn apply(&self, observation: &[f32; OBS_LEN]) -> [f32; OBS_LEN] {
        // Loops, not `map`/`from_fn`: LLVM sometimes leaves those as calls that pass
        // the arrays through memory.
        let mut scaled = [0.0; OBS_LEN];
        for i in 0..OBS_LEN {
            scaled[i] = (observation[i] - self.mean[i]) / self.std[i];
        }
        if let Some(clip) = self.clip {
            for v in &mut scaled {
                *v = v.clamp(-clip, clip);
            }
        }
        scaled
    }
}

/// Running per-feature mean and variance (Welford), in f64 so that millions of
/// samples do not lose precision. Workers each keep one and the trainer merges them.
///
/// Serializes as `{"count", "mean", "m2"}`: the trainer's checkpoints store it this way
/// and resume from it bit for bit (shortest round-trip f64 text), so the field names and
/// their meaning are part of the checkpoint format.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObsStats {
    count: u64,
    mean: [f64; OBS_LEN],
    /// Sum of squared deviations from the mean.
    m2: [f64; OBS_LEN],
}

/// Why an observation was not added to the statistics.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ObsStatsError {
    /// An observation feature is NaN or infinite.
    NonFiniteObservation {
        /// Index of the observation feature, 0 to 10.
        feature: usize,
        /// Its value.
        value: f64,
    },
}

impl fmt::Display for ObsStatsError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::NonFiniteObservation { feature, value } => {
                write!(f, "observation feature {feature} is {value}")
            }
        }
    }
}

impl std::error::Error for ObsStatsError {}

impl Default for ObsStats {
    fn default() -> Self {
        Self::new()
    }
}

impl ObsStats {
    /// Statistics of no observation yet.
    pub fn new() -> Self {
        Self {
            count: 0,
            mean: [0.0; OBS_LEN],
            m2: [0.0; OBS_LEN],
        }
    }

    /// Statistics from their exact Welford state (count, mean, [`ObsStats::m2`]), as a
    /// process that did not gather them receives them (the trainer's MPI backend).
    pub fn from_parts(count: u64, mean: [f64; OBS_LEN], m2: [f64; OBS_LEN]) -> Self {
        Self { count, mean, m2 }
    }

    /// Observations added (or merged in) so far.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// Per-feature running mean (0 before any observation).
    pub fn mean(&self) -> &[f64; OBS_LEN] {
        &self.mean
    }

    /// Sum of squared deviations from the mean (the exact Welford state, for comparisons
    /// that must not go through a division).
    pub fn m2(&self) -> &[f64; OBS_LEN] {
        &self.m2
    }

    /// Sample variance (divides by n - 1); 0 with fewer than two samples.
    pub fn variance(&self) -> [f64; OBS_LEN] {
        if self.count < 2 {
            return [0.0; OBS_LEN];
        }
        let denominator = (self.count - 1) as f64;
        self.m2.map(|m2| m2 / denominator)
    }

    /// Adds one observation, f32 (as the policy sees it) or f64 (as the simulator makes
    /// it); a non-finite one is refused so it cannot poison the statistics.
    pub fn push<T: Copy + Into<f64>>(
        &mut self,
        observation: &[T; OBS_LEN],
    ) -> Result<(), ObsStatsError> {
        let observation: [f64; OBS_LEN] = observation.map(Into::into);
        if let Some(feature) = observation.iter().position(|v| !v.is_finite()) {
            return Err(ObsStatsError::NonFiniteObservation {
                feature,
                value: observation[feature],
            });
        }
        self.count += 1;
        let count = self.count as f64;
        for (i, &value) in observation.iter().enumerate() {
            let delta = value - self.mean[i];
            self.mean[i] += delta / count;
            self.m2[i] += delta * (value - self.mean[i]);
        }
        Ok(())
    }

    /// Combines two workers' statistics (Chan et al.'s parallel variance):
    /// the result equals one pass over both sample sets, up to rounding.
    pub fn merge(&mut self, other: &ObsStats) {
        if other.count == 0 {
            return;
        }
        if self.count == 0 {
            *self = *other;
            return;
        }
        let (na, nb) = (self.count as f64, other.count as f64);
        let total = na + nb;
        for i in 0..OBS_LEN {
            let delta = other.mean[i] - self.mean[i];
            self.mean[i] += delta * nb / total;
            self.m2[i] += other.m2[i] + delta * delta * na * nb / total;
        }
        self.count += other.count;
    }

    /// Freezes the statistics: std = max(sqrt(variance), std_floor) per feature.
    pub fn to_normalizer(
        &self,
        std_floor: f32,
        clip: Option<f32>,
    ) -> Result<Normalizer, NormalizerError> {
        if !(std_floor.is_finite() && std_floor > 0.0) {
            return Err(NormalizerError::InvalidStdFloor { value: std_floor });
        }
        if self.count == 0 {
            return Err(NormalizerError::NoSamples);
        }
        let variance = self.variance();
        let std = std::array::from_fn(|i| (variance[i].sqrt() as f32).max(std_floor));
        Normalizer::new(self.mean.map(|m| m as f32), std, clip)
    }
}

/// One episode's observation statistics gathered without a division per sample: sums of
/// the deviations from the episode's first observation and of their squares, turned into
/// an [`ObsStats`] once at the end. Welford's update divides every feature by the count
/// at every step, which cost a rollout ~2.5% of its time. Shifting by a sample of the same
/// episode keeps the sums small, so the cancellation in `sum_sq - sum^2 / n` stays at the
/// level of rounding (tests compare both against a two-pass reference); the results equal
/// Welford's only up to rounding, not bit for bit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ObsSums {
    count: u64,
    shift: [f64; OBS_LEN],
    sum: [f64; OBS_LEN],
    sum_sq: [f64; OBS_LEN],
}

impl Default for ObsSums {
    fn default() -> Self {
        Self::new()
    }
}

impl ObsSums {
    /// Sums of no observation yet.
    pub fn new() -> Self {
        Self {
            count: 0,
            shift: [0.0; OBS_LEN],
            sum: [0.0; OBS_LEN],
            sum_sq: [0.0; OBS_LEN],
        }
    }

    /// Observations added so far in this episode.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// Adds one observation; a non-finite one is refused (nothing is added).
    #[inline(always)]
    pub fn push(&mut self, observation: &[f64; OBS_LEN]) -> Result<(), ObsStatsError> {
        // One vectorizable test on the common path; the position only on the error path.
        if observation
            .iter()
            .fold(false, |bad, v| bad | !v.is_finite())
        {
            let feature = observation
                .iter()
                .position(|v| !v.is_finite())
                .expect("a non-finite feature");
            return Err(ObsStatsError::NonFiniteObservation {
                feature,
                value: observation[feature],
            });
        }
        if self.count == 0 {
            self.shift = *observation;
        }
        self.count += 1;
        let sums = self.sum.iter_mut().zip(&mut self.sum_sq);
        for ((sum, sum_sq), (&value, &shift)) in sums.zip(observation.iter().zip(&self.shift)) {
            let deviation = value - shift;
            *sum += deviation;
            *sum_sq += deviation * deviation;
        }
        Ok(())
    }

    /// The statistics of the samples pushed: mean = shift + sum / n and
    /// M2 = sum_sq - sum^2 / n (floored at 0 against rounding; exactly 0 for a
    /// constant feature, as with Welford).
    pub fn to_stats(&self) -> ObsStats {
        if self.count == 0 {
            return ObsStats::new();
        }
        let n = self.count as f64;
        ObsStats {
            count: self.count,
            mean: std::array::from_fn(|i| self.shift[i] + self.sum[i] / n),
            m2: std::array::from_fn(|i| (self.sum_sq[i] - self.sum[i] * self.sum[i] / n).max(0.0)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_observations(seed: u64, count: usize) -> Vec<[f32; OBS_LEN]> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..count)
            .map(|_| {
                std::array::from_fn(|i| rng.random_range(-1.0f32..1.0) * (i as f32 + 1.0) + 3.0)
            })
            .collect()
    }

    #[test]
    fn welford_matches_the_two_pass_formula() {
        let samples = random_observations(1, 500);
        let mut stats = ObsStats::new();
        for sample in &samples {
            stats.push(sample).unwrap();
        }
        for i in 0..OBS_LEN {
            let n = samples.len() as f64;
            let mean = samples.iter().map(|s| f64::from(s[i])).sum::<f64>() / n;
            let var = samples
                .iter()
                .map(|s| (f64::from(s[i]) - mean).powi(2))
                .sum::<f64>()
                / (n - 1.0);
            assert!((stats.mean()[i] - mean).abs() < 1e-12);
            assert!((stats.variance()[i] - var).abs() < 1e-12 * var.max(1.0));
        }
    }

    /// Mean and M2 by the two-pass formulas in f64.
    fn two_pass(samples: &[[f64; OBS_LEN]]) -> ([f64; OBS_LEN], [f64; OBS_LEN]) {
        let n = samples.len() as f64;
        let mean: [f64; OBS_LEN] =
            std::array::from_fn(|i| samples.iter().map(|s| s[i]).sum::<f64>() / n);
        let m2 = std::array::from_fn(|i| samples.iter().map(|s| (s[i] - mean[i]).powi(2)).sum());
        (mean, m2)
    }

    /// Episode-like samples: features drifting far from their first value (a ball flying
    /// several metres) around large offsets, plus one constant feature.
    fn drifting_episode(seed: u64, steps: usize) -> Vec<[f64; OBS_LEN]> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let offset: [f64; OBS_LEN] = std::array::from_fn(|_| rng.random_range(-5.0..5.0));
        let drift: [f64; OBS_LEN] = std::array::from_fn(|i| rng.random_range(-0.1..0.1) * i as f64);
        (0..steps)
            .map(|t| {
                std::array::from_fn(|i| {
                    if i == 4 {
                        1.25
                    } else {
                        offset[i] + drift[i] * t as f64 + rng.random_range(-0.01..0.01)
                    }
                })
            })
            .collect()
    }

    #[test]
    fn episode_sums_match_the_two_pass_formula_and_merge_like_welford() {
        let mut merged_sums = ObsStats::new();
        let mut merged_welford = ObsStats::new();
        let mut all = Vec::new();
        for episode in 0..40u64 {
            let samples = drifting_episode(episode, 20 + 7 * episode as usize);
            let mut sums = ObsSums::new();
            let mut welford = ObsStats::new();
            for sample in &samples {
                sums.push(sample).unwrap();
                welford.push(sample).unwrap();
            }
            let stats = sums.to_stats();
            assert_eq!(stats.count(), samples.len() as u64);
            let (mean, m2) = two_pass(&samples);
            for i in 0..OBS_LEN {
                let scale = mean[i].abs().max(1.0);
                assert!(
                    (stats.mean()[i] - mean[i]).abs() <= 1e-14 * scale,
                    "mean {i}"
                );
                assert!(
                    (stats.m2()[i] - m2[i]).abs() <= 1e-11 * m2[i].max(1e-6),
                    "m2 {i}: {} vs {}",
                    stats.m2()[i],
                    m2[i]
                );
            }
            // A constant feature has exactly no spread, as with Welford.
            assert_eq!(stats.m2()[4], 0.0);
            assert_eq!(stats.mean()[4], 1.25);
            merged_sums.merge(&stats);
            merged_welford.merge(&welford);
            all.extend(samples);
        }
        let (mean, m2) = two_pass(&all);
        assert_eq!(merged_sums.count(), all.len() as u64);
        for i in 0..OBS_LEN {
            for (name, merged) in [("sums", &merged_sums), ("welford", &merged_welford)] {
                let scale = mean[i].abs().max(1.0);
                assert!(
                    (merged.mean()[i] - mean[i]).abs() <= 1e-13 * scale,
                    "{name} mean {i}"
                );
                assert!(
                    (merged.m2()[i] - m2[i]).abs() <= 1e-11 * m2[i].max(1e-6),
                    "{name} m2 {i}"
                );
            }
        }
    }

    #[test]
    fn episode_sums_refuse_non_finite_observations_and_start_empty() {
        let mut sums = ObsSums::new();
        assert_eq!(sums.to_stats(), ObsStats::new());
        sums.push(&[1.0; OBS_LEN]).unwrap();
        let mut bad = [2.0f64; OBS_LEN];
        bad[7] = f64::NAN;
        assert!(matches!(
            sums.push(&bad),
            Err(ObsStatsError::NonFiniteObservation { feature: 7, .. })
        ));
        bad[7] = 2.0;
        bad[2] = f64::NEG_INFINITY;
        assert_eq!(
            sums.push(&bad),
            Err(ObsStatsError::NonFiniteObservation {
                feature: 2,
                value: f64::NEG_INFINITY
            })
        );
        assert_eq!(sums.count(), 1);
        sums.push(&[3.0; OBS_LEN]).unwrap();
        let stats = sums.to_stats();
        assert_eq!(
            (stats.count(), stats.mean()[0], stats.m2()[0]),
            (2, 2.0, 2.0)
        );
    }

    #[test]
    fn merging_workers_equals_a_single_pass() {
        let samples = random_observations(2, 1000);
        let mut single = ObsStats::new();
        for sample in &samples {
            single.push(sample).unwrap();
        }
        // Three workers of unequal sizes, one of them empty.
        let mut merged = ObsStats::new();
        for chunk in [&samples[..123], &samples[123..123], &samples[123..]] {
            let mut worker = ObsStats::new();
            for sample in chunk {
                worker.push(sample).unwrap();
            }
            merged.merge(&worker);
        }
        assert_eq!(merged.count(), single.count());
        for i in 0..OBS_LEN {
            assert!((merged.mean()[i] - single.mean()[i]).abs() < 1e-12);
            let var = single.variance()[i];
            assert!((merged.variance()[i] - var).abs() < 1e-12 * var.max(1.0));
        }
    }

    #[test]
    fn f64_observations_keep_their_precision() {
        let narrow: [f32; OBS_LEN] = std::array::from_fn(|i| i as f32 * 0.1 - 0.3);
        let mut from_f32 = ObsStats::new();
        let mut widened = ObsStats::new();
        from_f32.push(&narrow).unwrap();
        widened.push(&narrow.map(f64::from)).unwrap();
        assert_eq!(from_f32, widened);
        // 0.1 has no exact f32: an f64 sample must not be rounded through f32 first.
        let mut wide = ObsStats::new();
        wide.push(&[0.1f64; OBS_LEN]).unwrap();
        assert_eq!(wide.mean()[0].to_bits(), 0.1f64.to_bits());
        let mut bad = [0.0f64; OBS_LEN];
        bad[3] = f64::INFINITY;
        assert_eq!(
            wide.push(&bad),
            Err(ObsStatsError::NonFiniteObservation {
                feature: 3,
                value: f64::INFINITY
            })
        );
        assert_eq!(wide.count(), 1);
    }

    #[test]
    fn statistics_serialize_as_count_mean_and_m2() {
        let mut stats = ObsStats::new();
        stats.push(&[0.5f64; OBS_LEN]).unwrap();
        stats.push(&[1.5f64; OBS_LEN]).unwrap();
        let json = serde_json::to_value(stats).unwrap();
        let keys: Vec<&str> = json
            .as_object()
            .unwrap()
            .keys()
            .map(|k| k.as_str())
            .collect();
        assert_eq!(keys, ["count", "m2", "mean"]);
        assert_eq!(json["count"], 2);
        assert_eq!(json["mean"][OBS_LEN - 1], 1.0);
        assert_eq!(json["m2"][0], 0.5);
        let back: ObsStats = serde_json::from_value(json).unwrap();
        assert_eq!(back, stats);
    }

    #[test]
    fn frozen_normalizer_applies_the_floor_and_clip() {
        let mut stats = ObsStats::new();
        let mut a = [5.0; OBS_LEN];
        let mut b = [5.0; OBS_LEN];
        a[0] = 1.0;
        b[0] = 3.0;
        stats.push(&a).unwrap();
        stats.push(&b).unwrap();
        let normalizer = stats.to_normalizer(0.01, Some(4.0)).unwrap();
        // Feature 0: mean 2, sample std sqrt(2); the constant features get the floor.
        assert_eq!(normalizer.mean()[0], 2.0);
        assert_eq!(normalizer.std()[0], 2f64.sqrt() as f32);
        assert_eq!(normalizer.std()[1], 0.01);
        let mut observation = [5.0; OBS_LEN];
        observation[0] = 2.0 + 2f64.sqrt() as f32;
        observation[1] = 5.02;
        observation[2] = 4.0;
        let normalized = normalizer.apply(&observation);
        assert!((normalized[0] - 1.0).abs() < 1e-6);
        assert!((normalized[1] - 2.0).abs() < 1e-3);
        // (4 - 5) / 0.01 = -100, clipped.
        assert_eq!(normalized[2], -4.0);
    }

    #[test]
    fn bad_statistics_are_typed_errors() {
        let mut stats = ObsStats::new();
        assert_eq!(
            stats.to_normalizer(0.01, None),
            Err(NormalizerError::NoSamples)
        );
        let mut bad = [0.0; OBS_LEN];
        bad[9] = f32::NAN;
        assert!(matches!(
            stats.push(&bad),
            Err(ObsStatsError::NonFiniteObservation { feature: 9, .. })
        ));
        assert_eq!(stats.count(), 0);
        stats.push(&[0.0; OBS_LEN]).unwrap();
        assert_eq!(
            stats.to_normalizer(0.0, None),
            Err(NormalizerError::InvalidStdFloor { value: 0.0 })
        );
        assert_eq!(
            stats.to_normalizer(0.1, Some(-1.0)),
            Err(NormalizerError::InvalidClip { value: -1.0 })
        );
        let mut std = [1.0; OBS_LEN];
        std[4] = 0.0;
        assert_eq!(
            Normalizer::new([0.0; OBS_LEN], std, None),
            Err(NormalizerError::InvalidStd {
                feature: 4,
                value: 0.0
            })
        );
    }
}
