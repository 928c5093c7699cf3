//! The robot/command contract: joint order, sizes, rates and limits that the
//! simulator enforces and the policy scales its actions by.
//!
//! Joint order everywhere: 0 = linear axis x (m), 1 = linear axis y (m),
//! 2..=7 = IRB120 joints J1..J6 (rad). The IRB120 values are ABB's (through
//! ROS-Industrial `abb_irb120_support`); the linear-axis values and every
//! acceleration limit are Rally's choices, justified in docs/SIMULATOR.md.

/// Degrees of freedom: two linear axes and the six IRB120 joints.
pub const JOINT_COUNT: usize = 8;

/// Observation length: 8 joint positions then the ball centre x, y, z.
pub const OBS_LEN: usize = JOINT_COUNT + 3;

/// Control rate of the policy and of the simulator's command interface.
pub const CONTROL_HZ: u32 = 100;

/// Control period in seconds (1 / CONTROL_HZ).
pub const CONTROL_DT: f64 = 1.0 / CONTROL_HZ as f64;

/// Joint names in contract order, for logs and file headers.
pub const JOINT_NAMES: [&str; JOINT_COUNT] =
    ["axis_x", "axis_y", "j1", "j2", "j3", "j4", "j5", "j6"];

/// Velocity limits (m/s for the linear axes, rad/s for J1..J6). The policy's
/// [-1, 1] actions are scaled by these; the simulator clamps commands to them.
pub const VELOCITY_LIMITS: [f64; JOINT_COUNT] = [
    2.0, 1.5, 4.36332, 4.36332, 4.36332, 5.58505, 5.58505, 7.33038,
];

/// Acceleration limits (m/s^2, rad/s^2). ABB publishes none for the IRB120:
/// these are Rally's choices (docs/SIMULATOR.md). The simulator's servo motor model (the
/// default) never exceeds them times its `acceleration_scale` (1 by default); they also
/// scale the acceleration penalty and the reachability check.
pub const ACCELERATION_LIMITS: [f64; JOINT_COUNT] =
    [15.0, 10.0, 30.0, 30.0, 30.0, 40.0, 40.0, 50.0];

/// Lower position limits. Linear axes: the position of the IRB120 base
/// (J1 origin) in table coordinates, x across and y behind the table.
pub const POSITION_LOWER: [f64; JOINT_COUNT] = [
    -0.8, -2.1, -2.87979, -1.91986, -1.91986, -2.79253, -2.094395, -6.98132,
];

/// Upper position limits, same order and units as [`POSITION_LOWER`].
pub const POSITION_UPPER: [f64; JOINT_COUNT] = [
    0.8, -1.55, 2.87979, 1.91986, 1.22173, 2.79253, 2.094395, 6.98132,
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn limits_are_ordered_and_positive_and_sizes_agree() {
        assert_eq!(OBS_LEN, 11);
        assert_eq!(CONTROL_DT * CONTROL_HZ as f64, 1.0);
        for joint in 0..JOINT_COUNT {
            assert!(
                POSITION_LOWER[joint] < POSITION_UPPER[joint],
                "{}",
                JOINT_NAMES[joint]
            );
            assert!(VELOCITY_LIMITS[joint] > 0.0 && ACCELERATION_LIMITS[joint] > 0.0);
        }
        // The IRB120 ranges of robot.md are symmetric except J3.
        for joint in [2, 3, 5, 6, 7] {
            assert_eq!(POSITION_LOWER[joint], -POSITION_UPPER[joint]);
        }
        const { assert!(POSITION_LOWER[4] < -POSITION_UPPER[4]) };
    }
}
