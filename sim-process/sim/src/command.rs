//! Deterministic command sources for the command line and the benchmark.

use rally_contract::robot::{CONTROL_DT, JOINT_COUNT, VELOCITY_LIMITS};

/// Zero joint velocity: the robot holds its initial pose.
pub fn held_still() -> [f64; JOINT_COUNT] {
    [0.0; JOINT_COUNT]
}

/// A fixed sinusoidal sweep of every joint at 60 % of its velocity limit,
/// with a different frequency and phase per joint, as a function of the
/// step index only.
pub fn fixed_pattern(step: usize) -> [f64; JOINT_COUNT] {
    let time = step as f64 * CONTROL_DT;
    std::array::from_fn(|joint| {
        let frequency = 0.7 + 0.23 * joint as f64;
        let phase = joint as f64;
        0.6 * VELOCITY_LIMITS[joint] * (std::f64::consts::TAU * frequency * time + phase).sin()
    })
}
