//! The robot/command contract as the policy sees it.
//!
//! `shm_schemas::robot` is the single source of these numbers once it lands;
//! until then they live here, in one place, so switching is a one-file change.

/// Joints commanded by the policy: linear axes x, y, then IRB120 J1..J6.
pub const JOINT_COUNT: usize = 8;
/// Observation length: 8 joint positions then ball x, y, z.
pub const OBS_LEN: usize = 11;
/// Control rate: one observation and one command per step.
pub const CONTROL_HZ: f64 = 100.0;
/// Velocity limit per joint (m/s for the linear axes, rad/s for J1..J6): the
/// policy's [-1, 1] actions are scaled by these. IRB120 values from ROS-Industrial's
/// `abb_irb120_support`; the linear axes' 2 m/s is a placeholder for the simulator's choice.
pub const VELOCITY_LIMITS: [f64; JOINT_COUNT] = [
    2.0, 2.0, 4.36332, 4.36332, 4.36332, 5.58505, 5.58505, 7.33038,
];

/// Scales normalized actions in [-1, 1] to joint velocity commands.
pub fn actions_to_velocities(actions: &[f32; JOINT_COUNT]) -> [f64; JOINT_COUNT] {
    std::array::from_fn(|joint| f64::from(actions[joint]) * VELOCITY_LIMITS[joint])
}
