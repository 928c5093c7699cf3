//! The robot/command contract as the policy sees it: re-exported from
//! `rally_contract::robot`, the one place the simulator and the policy share.

pub use rally_contract::robot::{CONTROL_HZ, JOINT_COUNT, OBS_LEN, VELOCITY_LIMITS};

/// Scales normalized actions in [-1, 1] to joint velocity commands.
#[inline]
pub fn actions_to_velocities(actions: &[f32; JOINT_COUNT]) -> [f64; JOINT_COUNT] {
    std::array::from_fn(|joint| f64::from(actions[joint]) * VELOCITY_LIMITS[joint])
}
