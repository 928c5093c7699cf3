//! Validating parameters by running them: a blob whose every value is finite can still
//! overflow inside the network (weights of 3e38 sum to infinity, infinities to NaN), and
//! such a policy would answer every step with an invalid command. A blob becomes active
//! only after a probe forward pass over representative observations gives finite actions.

use std::fmt;

use rally_contract::robot::{POSITION_LOWER, POSITION_UPPER};

use crate::arch::HISTORY_LEN;
use crate::params::PolicyParams;
use crate::policy::{ActError, Policy};
use crate::robot::{JOINT_COUNT, OBS_LEN};

/// How many observation sequences the probe plays.
pub const PROBE_SEQUENCES: usize = 16;
/// Steps of each sequence: the whole history window, then two more so that the window
/// also holds distinct observations.
pub const PROBE_STEPS: usize = HISTORY_LEN + 2;

/// Where the probe's ball positions lie (m, world frame): around the table, from below
/// its surface to above the highest throw, on both sides of the net.
const BALL_LOWER: [f64; 3] = [-1.5, -3.0, 0.0];
const BALL_UPPER: [f64; 3] = [1.5, 3.0, 2.0];

/// The probe's verdict on parameters that do not run.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ProbeError {
    /// Which probe sequence (0-based) and step failed.
    pub sequence: usize,
    /// Step (0-based) within that sequence.
    pub step: usize,
    /// What the policy reported at that step.
    pub error: ActError,
}

impl fmt::Display for ProbeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "the probe forward pass fails on representative observations (sequence {}, step {}): {}",
            self.sequence, self.step, self.error
        )
    }
}

impl std::error::Error for ProbeError {}

/// The probe's observation of sequence `sequence` at step `step`: joint positions within
/// the contract's limits and a ball around the table. Sequence 0 is every value at its
/// lower bound, 1 at its upper bound, 2 at the middle; the others move in a straight
/// line between two points drawn from a fixed generator, so every run probes the same
/// observations.
pub fn probe_observation(sequence: usize, step: usize) -> [f32; OBS_LEN] {
    let lower: [f64; OBS_LEN] = std::array::from_fn(|i| {
        if i < JOINT_COUNT {
            POSITION_LOWER[i]
        } else {
            BALL_LOWER[i - JOINT_COUNT]
        }
    });
    let upper: [f64; OBS_LEN] = std::array::from_fn(|i| {
        if i < JOINT_COUNT {
            POSITION_UPPER[i]
        } else {
            BALL_UPPER[i - JOINT_COUNT]
        }
    });
    let fraction = |i: usize| -> f64 {
        match sequence {
            0 => 0.0,
            1 => 1.0,
            2 => 0.5,
            _ => {
                let start = unit_interval(sequence as u64, 2 * i as u64);
                let end = unit_interval(sequence as u64, 2 * i as u64 + 1);
                start + (end - start) * step as f64 / (PROBE_STEPS - 1) as f64
            }
        }
    };
    std::array::from_fn(|i| (lower[i] + (upper[i] - lower[i]) * fraction(i)) as f32)
}

/// A fixed value in [0, 1) for (sequence, index), from the one seed scheme, so the probe
/// needs no generator state.
fn unit_interval(sequence: u64, index: u64) -> f64 {
    let z = rally_contract::seeds::derive(&[PROBE_DOMAIN, sequence, index]);
    (z >> 11) as f64 / (1u64 << 53) as f64
}

/// The probe's domain word ("PROBE").
const PROBE_DOMAIN: u64 = 0x50_524F_4245;

/// Runs the parameters (their normalizer, network and action filter) over the probe's
/// sequences, each from a fresh episode; the first step that gives no finite action is
/// the error.
pub fn probe(params: &PolicyParams) -> Result<(), ProbeError> {
    let mut policy = Policy::new(params);
    for sequence in 0..PROBE_SEQUENCES {
        policy.reset();
        for step in 0..PROBE_STEPS {
            policy
                .act(&probe_observation(sequence, step))
                .map_err(|error| ProbeError {
                    sequence,
                    step,
                    error,
                })?;
        }
    }
    Ok(())
}
