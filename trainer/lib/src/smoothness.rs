//! Finite-difference motion quantities at the 100 Hz control rate, shared by the V/A/J
//! penalties and the evaluation columns so both use the same definitions and units:
//! velocity in m/s or rad/s (as recorded), acceleration a_t = (v_t - v_{t-1}) / dt in m/s^2
//! or rad/s^2, jerk j_t = (a_t - a_{t-1}) / dt in m/s^3 or rad/s^3, dt = 0.01 s.

use rally_contract::robot::{CONTROL_DT, JOINT_COUNT};

/// The acceleration at step `t >= 1` of every joint.
pub fn acceleration(velocities: &[[f64; JOINT_COUNT]], t: usize) -> [f64; JOINT_COUNT] {
    std::array::from_fn(|j| (velocities[t][j] - velocities[t - 1][j]) / CONTROL_DT)
}

/// The jerk at step `t >= 2` of every joint.
pub fn jerk(velocities: &[[f64; JOINT_COUNT]], t: usize) -> [f64; JOINT_COUNT] {
    std::array::from_fn(|j| {
        (velocities[t][j] - 2.0 * velocities[t - 1][j] + velocities[t - 2][j])
            / (CONTROL_DT * CONTROL_DT)
    })
}

fn max_abs(values: &[f64; JOINT_COUNT]) -> f64 {
    values.iter().fold(0.0, |m, v| m.max(v.abs()))
}

/// The paper's per-episode smoothness figures: for each time step the maximum over joints
/// of |v|, |a| or |j|, averaged over the steps where the quantity is defined (all steps for
/// v, from the second for a, from the third for j). 0 when there are no such steps.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EpisodeSmoothness {
    /// Mean per-step max joint |v| (m/s or rad/s).
    pub velocity: f64,
    /// Mean per-step max joint |a| (m/s^2 or rad/s^2), from the second step.
    pub acceleration: f64,
    /// Mean per-step max joint |j| (m/s^3 or rad/s^3), from the third step.
    pub jerk: f64,
}

/// The [`EpisodeSmoothness`] of one episode's joint velocities (one row per control step).
pub fn episode_smoothness(velocities: &[[f64; JOINT_COUNT]]) -> EpisodeSmoothness {
    let mean = |sum: f64, count: usize| if count == 0 { 0.0 } else { sum / count as f64 };
    let n = velocities.len();
    let velocity: f64 = velocities.iter().map(max_abs).sum();
    let acceleration: f64 = (1..n).map(|t| max_abs(&acceleration(velocities, t))).sum();
    let jerk_sum: f64 = (2..n).map(|t| max_abs(&jerk(velocities, t))).sum();
    EpisodeSmoothness {
        velocity: mean(velocity, n),
        acceleration: mean(acceleration, n.saturating_sub(1)),
        jerk: mean(jerk_sum, n.saturating_sub(2)),
    }
}

/// Per-joint position extremes over any number of episodes, for JR (the sum over joints of
/// max - min position, in mixed units: m for the linear axes, rad for J1..J6).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct JointRange {
    lowest: [f64; JOINT_COUNT],
    highest: [f64; JOINT_COUNT],
}

impl Default for JointRange {
    fn default() -> Self {
        Self {
            lowest: [f64::INFINITY; JOINT_COUNT],
            highest: [f64::NEG_INFINITY; JOINT_COUNT],
        }
    }
}

impl JointRange {
    /// The range from its per-joint lowest and highest positions ([`JointRange::bounds`]).
    pub fn from_bounds(lowest: [f64; JOINT_COUNT], highest: [f64; JOINT_COUNT]) -> Self {
        Self { lowest, highest }
    }

    /// The per-joint (lowest, highest) positions seen.
    pub fn bounds(&self) -> (&[f64; JOINT_COUNT], &[f64; JOINT_COUNT]) {
        (&self.lowest, &self.highest)
    }

    /// Every step's positions of an episode.
    pub fn extend(&mut self, positions: &[[f64; JOINT_COUNT]]) {
        for p in positions {
            self.include(p);
        }
    }

    /// One step's positions.
    #[inline]
    pub fn include(&mut self, p: &[f64; JOINT_COUNT]) {
        for ((low, high), &x) in self.lowest.iter_mut().zip(&mut self.highest).zip(p) {
            *low = low.min(x);
            *high = high.max(x);
        }
    }

    /// Widens the range to cover `other`'s too (episodes merged in any order give the same range).
    pub fn merge(&mut self, other: &JointRange) {
        for j in 0..JOINT_COUNT {
            self.lowest[j] = self.lowest[j].min(other.lowest[j]);
            self.highest[j] = self.highest[j].max(other.highest[j]);
        }
    }

    /// JR: the sum over joints of highest - lowest position; joints never seen add 0.
    pub fn sum_of_ranges(&self) -> f64 {
        (0..JOINT_COUNT)
            .filter(|&j| self.highest[j] >= self.lowest[j])
            .map(|j| self.highest[j] - self.lowest[j])
            .sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn joint0(values: &[f64]) -> Vec<[f64; JOINT_COUNT]> {
        values
            .iter()
            .map(|&v| {
                let mut row = [0.0; JOINT_COUNT];
                row[0] = v;
                row
            })
            .collect()
    }

    #[test]
    fn constant_velocity_has_no_acceleration_or_jerk() {
        let s = episode_smoothness(&joint0(&[2.0, 2.0, 2.0, 2.0]));
        assert_eq!(s.velocity, 2.0);
        assert_eq!(s.acceleration, 0.0);
        assert_eq!(s.jerk, 0.0);
    }

    #[test]
    fn ramp_has_constant_acceleration_in_si_units() {
        // v rises 0.1 rad/s per 10 ms step: a = 10 rad/s^2, jerk 0.
        let s = episode_smoothness(&joint0(&[0.0, 0.1, 0.2, 0.3]));
        assert!((s.velocity - 0.15).abs() < 1e-12);
        assert!((s.acceleration - 10.0).abs() < 1e-9);
        assert!(s.jerk.abs() < 1e-6);
    }

    #[test]
    fn a_velocity_step_gives_a_jerk_spike_and_the_max_is_over_joints() {
        let mut v = joint0(&[0.0, 0.0, 1.0, 1.0]);
        v[3][5] = -3.0;
        let s = episode_smoothness(&v);
        // Steps: max|v| = 0, 0, 1, 3 -> mean 1.
        assert!((s.velocity - 1.0).abs() < 1e-12);
        // a: t=1: 0; t=2: 100 (joint 0); t=3: 300 (joint 5 from 0 to -3) -> mean 133.3.
        assert!((s.acceleration - 400.0 / 3.0).abs() < 1e-9);
        // j: t=2: 10000 (joint 0); t=3: joint 0 -10000, joint 5 -30000 -> 30000.
        assert!((s.jerk - 20000.0).abs() < 1e-6);
    }

    #[test]
    fn short_episodes_do_not_divide_by_zero() {
        assert_eq!(episode_smoothness(&[]), EpisodeSmoothness::default());
        let s = episode_smoothness(&joint0(&[1.0]));
        assert_eq!((s.velocity, s.acceleration, s.jerk), (1.0, 0.0, 0.0));
    }

    #[test]
    fn joint_range_sums_extremes_over_episodes() {
        let mut range = JointRange::default();
        range.extend(&joint0(&[0.5, -0.25]));
        let mut other = JointRange::default();
        let mut p = joint0(&[1.0]);
        p[0][3] = 2.0;
        other.extend(&p);
        range.merge(&other);
        // joint 0: -0.25..1.0 = 1.25; joint 3: 0..2 = 2; others 0.
        assert!((range.sum_of_ranges() - 3.25).abs() < 1e-12);
        assert_eq!(JointRange::default().sum_of_ranges(), 0.0);
    }
}
