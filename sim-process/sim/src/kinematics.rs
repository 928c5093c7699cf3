//! Forward kinematics of the 8-DoF robot: linear axis x, linear axis y, then
//! the IRB120 chain J1..J6 (robot.md), with the paddle on the flange.
//!
//! Mount (Rally's choice, docs/SIMULATOR.md): the linear axes carry the
//! IRB120 base frame; its origin (J1) sits at (axis_x, axis_y, MOUNT_HEIGHT)
//! and it is yawed +90 degrees so that the arm's zero pose reaches toward
//! the table (+y). The paddle is a disc whose centre is PADDLE_OFFSET along
//! the flange x axis (the J6 axis) and whose face normal is the flange y axis.

use glam::{DMat3, DVec3};
use rally_contract::robot::{JOINT_COUNT, POSITION_LOWER, POSITION_UPPER};

/// Height of the IRB120 base (J1 origin) above the playing surface.
pub const MOUNT_HEIGHT: f64 = -0.15;
/// Yaw of the IRB120 base frame relative to the table frame.
pub const MOUNT_YAW: f64 = std::f64::consts::FRAC_PI_2;
/// Link offsets from robot.md: J1->J2, J2->J3, J3->J4 (z), J4->J5, J5->J6 (x).
pub const SHOULDER_HEIGHT: f64 = 0.29;
/// J2 to J3 along z (m): the upper arm.
pub const UPPER_ARM: f64 = 0.27;
/// J3 to J4 along z (m).
pub const ELBOW_OFFSET: f64 = 0.07;
/// J4 to J5 along x (m): the forearm.
pub const FOREARM: f64 = 0.302;
/// J5 to J6 along x (m): the wrist.
pub const WRIST: f64 = 0.072;
/// Distance from the flange to the paddle centre along the flange x axis
/// (a 10 cm handle plus most of the blade radius).
pub const PADDLE_OFFSET: f64 = 0.17;
/// Paddle blade radius (Koc et al.'s 0.076 m disc).
pub const PADDLE_RADIUS: f64 = 0.076;
/// Paddle thickness: blade plus two rubbers.
pub const PADDLE_THICKNESS: f64 = 0.015;

/// Central pose (the paper's figure 2): carriage centred, arm reaching
/// toward the table, paddle centre just behind the end line and 0.25 m above
/// the surface, face across the table.
pub const CENTRAL_POSE: [f64; JOINT_COUNT] = [0.0, -2.0, 0.0, 0.4, 0.3, 0.0, -0.7, 0.0];
/// Forehand pose: the arm turned toward +x (the robot's right), the face
/// toward the table.
pub const FOREHAND_POSE: [f64; JOINT_COUNT] = [0.0, -1.85, -1.2, 0.4, 0.3, 0.0, -0.7, 0.0];
/// Backhand pose: the forehand pose mirrored in the arm's vertical plane through the
/// table's centre line (J1, J4 and J6 change sign), the arm turned toward -x.
pub const BACKHAND_POSE: [f64; JOINT_COUNT] = {
    let mut pose = FOREHAND_POSE;
    // 0.0 - x rather than -x: a mirrored 0 stays +0.
    pose[2] = 0.0 - pose[2];
    pose[5] = 0.0 - pose[5];
    pose[7] = 0.0 - pose[7];
    pose
};

/// Radius of the sphere around the paddle centre that contains the paddle.
pub fn paddle_bounding_radius() -> f64 {
    (PADDLE_RADIUS * PADDLE_RADIUS + 0.25 * PADDLE_THICKNESS * PADDLE_THICKNESS).sqrt()
}

/// For each joint, an upper bound of the distance from its axis to any point
/// of the paddle, whatever the configuration: the sum of the link lengths
/// beyond it plus the paddle's bounding radius. Linear axes: 1 (their
/// contribution to point speed is the axis speed itself).
pub fn lever_arms() -> [f64; JOINT_COUNT] {
    let tip = PADDLE_OFFSET + paddle_bounding_radius();
    let j6 = paddle_bounding_radius();
    let j5 = WRIST + tip;
    let j4 = FOREARM + j5;
    let j3 = ELBOW_OFFSET + j4;
    let j2 = UPPER_ARM + j3;
    let j1 = SHOULDER_HEIGHT + j2;
    [1.0, 1.0, j1, j2, j3, j4, j5, j6]
}

/// Where every joint and the paddle are for one configuration.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ArmPose {
    /// World origins of J1..J6.
    pub joint_origins: [DVec3; 6],
    /// World directions of the J1..J6 axes.
    pub joint_axes: [DVec3; 6],
    /// Flange position (J6 origin) and orientation.
    pub flange_position: DVec3,
    /// Flange orientation: its columns are the flange's x, y, z axes in the world frame.
    pub flange_rotation: DMat3,
    /// Paddle centre; the paddle frame has the flange's orientation, so its
    /// local y (parry's cylinder axis) is the face normal.
    pub paddle_centre: DVec3,
}

impl ArmPose {
    /// Forward kinematics.
    ///
    /// Each joint's rotation about a coordinate axis mixes only two columns
    /// of the accumulated rotation, and each link offset lies along one
    /// column, so both are applied column-wise: the same products and sums
    /// as the full 3x3 products (`new_by_matrices`, kept for the tests) without the
    /// terms multiplied by the rotation matrices' zeros and ones, hence the
    /// same values (up to the sign of a zero; a test compares the two).
    pub fn new(joints: &[f64; JOINT_COUNT]) -> ArmPose {
        let mut pose = ArmPose {
            joint_origins: [DVec3::ZERO; 6],
            joint_axes: [DVec3::ZERO; 6],
            flange_position: DVec3::ZERO,
            flange_rotation: DMat3::IDENTITY,
            paddle_centre: DVec3::ZERO,
        };
        pose.set(joints);
        pose
    }

    /// [`ArmPose::new`] in place: the world's step keeps one pose and rewrites it, rather
    /// than building a 400-byte value and copying it over.
    pub fn set(&mut self, joints: &[f64; JOINT_COUNT]) {
        // R * Rz(a): x' = x c + y s, y' = y c - x s (z unchanged).
        fn turn_z(r: &mut DMat3, a: f64) {
            let (s, c) = a.sin_cos();
            let (x, y) = (r.x_axis, r.y_axis);
            r.x_axis = x * c + y * s;
            r.y_axis = y * c - x * s;
        }
        // R * Ry(a): x' = x c - z s, z' = x s + z c.
        fn turn_y(r: &mut DMat3, a: f64) {
            let (s, c) = a.sin_cos();
            let (x, z) = (r.x_axis, r.z_axis);
            r.x_axis = x * c - z * s;
            r.z_axis = x * s + z * c;
        }
        // R * Rx(a): y' = y c + z s, z' = z c - y s.
        fn turn_x(r: &mut DMat3, a: f64) {
            let (s, c) = a.sin_cos();
            let (y, z) = (r.y_axis, r.z_axis);
            r.y_axis = y * c + z * s;
            r.z_axis = z * c - y * s;
        }
        let mut rotation = DMat3::from_rotation_z(MOUNT_YAW);
        let base = DVec3::new(joints[0], joints[1], MOUNT_HEIGHT);
        let origins = &mut self.joint_origins;
        let axes = &mut self.joint_axes;

        origins[0] = base;
        axes[0] = rotation.z_axis;
        turn_z(&mut rotation, joints[2]);

        origins[1] = origins[0] + rotation.z_axis * SHOULDER_HEIGHT;
        axes[1] = rotation.y_axis;
        turn_y(&mut rotation, joints[3]);

        origins[2] = origins[1] + rotation.z_axis * UPPER_ARM;
        axes[2] = rotation.y_axis;
        turn_y(&mut rotation, joints[4]);

        origins[3] = origins[2] + rotation.z_axis * ELBOW_OFFSET;
        axes[3] = rotation.x_axis;
        turn_x(&mut rotation, joints[5]);

        origins[4] = origins[3] + rotation.x_axis * FOREARM;
        axes[4] = rotation.y_axis;
        turn_y(&mut rotation, joints[6]);

        origins[5] = origins[4] + rotation.x_axis * WRIST;
        axes[5] = rotation.x_axis;
        turn_x(&mut rotation, joints[7]);

        let flange_position = origins[5];
        self.flange_position = flange_position;
        self.flange_rotation = rotation;
        self.paddle_centre = flange_position + rotation.x_axis * PADDLE_OFFSET;
    }

    /// Forward kinematics by full matrix products: the reference for
    /// [`ArmPose::new`].
    #[cfg(test)]
    fn new_by_matrices(joints: &[f64; JOINT_COUNT]) -> ArmPose {
        let mut rotation = DMat3::from_rotation_z(MOUNT_YAW);
        let base = DVec3::new(joints[0], joints[1], MOUNT_HEIGHT);
        let mut origins = [DVec3::ZERO; 6];
        let mut axes = [DVec3::ZERO; 6];

        origins[0] = base;
        axes[0] = rotation.z_axis;
        rotation *= DMat3::from_rotation_z(joints[2]);

        origins[1] = origins[0] + rotation * DVec3::new(0.0, 0.0, SHOULDER_HEIGHT);
        axes[1] = rotation.y_axis;
        rotation *= DMat3::from_rotation_y(joints[3]);

        origins[2] = origins[1] + rotation * DVec3::new(0.0, 0.0, UPPER_ARM);
        axes[2] = rotation.y_axis;
        rotation *= DMat3::from_rotation_y(joints[4]);

        origins[3] = origins[2] + rotation * DVec3::new(0.0, 0.0, ELBOW_OFFSET);
        axes[3] = rotation.x_axis;
        rotation *= DMat3::from_rotation_x(joints[5]);

        origins[4] = origins[3] + rotation * DVec3::new(FOREARM, 0.0, 0.0);
        axes[4] = rotation.y_axis;
        rotation *= DMat3::from_rotation_y(joints[6]);

        origins[5] = origins[4] + rotation * DVec3::new(WRIST, 0.0, 0.0);
        axes[5] = rotation.x_axis;
        rotation *= DMat3::from_rotation_x(joints[7]);

        let flange_position = origins[5];
        ArmPose {
            joint_origins: origins,
            joint_axes: axes,
            flange_position,
            flange_rotation: rotation,
            paddle_centre: flange_position + rotation.x_axis * PADDLE_OFFSET,
        }
    }

    /// Paddle face normal (one of its two faces).
    pub fn paddle_normal(&self) -> DVec3 {
        self.flange_rotation.y_axis
    }

    /// Velocity of a point rigidly attached to the paddle, for joint
    /// velocities `rates`.
    pub fn point_velocity(&self, point: DVec3, rates: &[f64; JOINT_COUNT]) -> DVec3 {
        self.point_velocity_moved_by(point, rates, 6)
    }

    /// Velocity of a point rigidly attached to a link that the linear axes and the first
    /// `revolute` joints J1..J(revolute) move (6: the paddle).
    pub fn point_velocity_moved_by(
        &self,
        point: DVec3,
        rates: &[f64; JOINT_COUNT],
        revolute: usize,
    ) -> DVec3 {
        let mut velocity = DVec3::new(rates[0], rates[1], 0.0);
        for joint in 0..revolute {
            let lever = point - self.joint_origins[joint];
            velocity += rates[joint + 2] * self.joint_axes[joint].cross(lever);
        }
        velocity
    }

    /// Columns of the paddle Jacobian: per joint, the centre's linear and the
    /// paddle's angular velocity for a unit rate of that joint.
    pub fn paddle_jacobian(&self) -> [[f64; 6]; JOINT_COUNT] {
        std::array::from_fn(|joint| {
            let mut unit = [0.0; JOINT_COUNT];
            unit[joint] = 1.0;
            let linear = self.point_velocity(self.paddle_centre, &unit);
            let angular = self.angular_velocity(&unit);
            [
                linear.x, linear.y, linear.z, angular.x, angular.y, angular.z,
            ]
        })
    }

    /// Angular velocity of the paddle.
    pub fn angular_velocity(&self, rates: &[f64; JOINT_COUNT]) -> DVec3 {
        (0..6).fold(DVec3::ZERO, |sum, joint| {
            sum + rates[joint + 2] * self.joint_axes[joint]
        })
    }
}

/// Configuration whose paddle centre is within `tolerance` of `target`,
/// found by damped least squares from each seed in turn (joint limits
/// enforced by clamping). Position only: the paddle orientation is free.
pub fn solve_paddle_position(
    target: DVec3,
    seeds: &[[f64; JOINT_COUNT]],
    tolerance: f64,
) -> Option<[f64; JOINT_COUNT]> {
    const ITERATIONS: usize = 200;
    const DAMPING_SQUARED: f64 = 1e-3;
    let zero_rates = [0.0; JOINT_COUNT];
    for seed in seeds {
        let mut joints = *seed;
        for _ in 0..ITERATIONS {
            let pose = ArmPose::new(&joints);
            let error = target - pose.paddle_centre;
            if error.length() < tolerance {
                return Some(joints);
            }
            // Columns of the 3x8 position Jacobian.
            let mut columns = [DVec3::ZERO; JOINT_COUNT];
            for (joint, column) in columns.iter_mut().enumerate() {
                let mut unit = zero_rates;
                unit[joint] = 1.0;
                *column = pose.point_velocity(pose.paddle_centre, &unit);
            }
            let jjt = columns.iter().fold(DMat3::ZERO, |sum, c| {
                sum + DMat3::from_cols(*c * c.x, *c * c.y, *c * c.z)
            }) + DMat3::from_diagonal(DVec3::splat(DAMPING_SQUARED));
            let solved = jjt.inverse() * error;
            for (joint, column) in columns.iter().enumerate() {
                joints[joint] = (joints[joint] + column.dot(solved))
                    .clamp(POSITION_LOWER[joint], POSITION_UPPER[joint]);
            }
        }
    }
    None
}

/// Solves the 6x6 system `matrix * x = rhs` by Gaussian elimination with
/// partial pivoting; None when singular.
fn solve6(mut matrix: [[f64; 6]; 6], mut rhs: [f64; 6]) -> Option<[f64; 6]> {
    for column in 0..6 {
        let pivot = (column..6)
            .max_by(|&a, &b| matrix[a][column].abs().total_cmp(&matrix[b][column].abs()))?;
        if matrix[pivot][column].abs() < 1e-12 {
            return None;
        }
        matrix.swap(column, pivot);
        rhs.swap(column, pivot);
        for row in column + 1..6 {
            let factor = matrix[row][column] / matrix[column][column];
            // Two rows of one matrix: an index reads both without splitting the borrow.
            #[allow(clippy::needless_range_loop)]
            for k in column..6 {
                matrix[row][k] -= factor * matrix[column][k];
            }
            rhs[row] -= factor * rhs[column];
        }
    }
    let mut solution = [0.0; 6];
    for row in (0..6).rev() {
        let tail: f64 = (row + 1..6).map(|k| matrix[row][k] * solution[k]).sum();
        solution[row] = (rhs[row] - tail) / matrix[row][row];
    }
    Some(solution)
}

/// Jᵀ (J Jᵀ + damping I)⁻¹ twist for the 6x8 paddle Jacobian J (columns).
fn damped_pseudo_inverse(
    columns: &[[f64; 6]; JOINT_COUNT],
    twist: [f64; 6],
    damping_squared: f64,
) -> Option<[f64; JOINT_COUNT]> {
    let mut jjt = [[0.0; 6]; 6];
    for (row, jjt_row) in jjt.iter_mut().enumerate() {
        for (col, entry) in jjt_row.iter_mut().enumerate() {
            *entry = columns.iter().map(|c| c[row] * c[col]).sum::<f64>()
                + if row == col { damping_squared } else { 0.0 };
        }
    }
    let solved = solve6(jjt, twist)?;
    Some(std::array::from_fn(|joint| {
        (0..6).map(|k| columns[joint][k] * solved[k]).sum()
    }))
}

/// Joint rates that give the paddle centre the linear velocity `linear` and
/// the paddle the angular velocity `angular` (resolved-rate control, damped
/// least squares); None at a singular configuration.
pub fn joint_rates_for_paddle_twist(
    joints: &[f64; JOINT_COUNT],
    linear: DVec3,
    angular: DVec3,
) -> Option<[f64; JOINT_COUNT]> {
    let columns = ArmPose::new(joints).paddle_jacobian();
    let twist = [
        linear.x, linear.y, linear.z, angular.x, angular.y, angular.z,
    ];
    damped_pseudo_inverse(&columns, twist, 1e-6)
}

/// Configuration whose paddle centre is within `tolerance` of `target` and
/// whose face normal is within `tolerance` (radians, roughly) of `normal`,
/// by damped least squares on position and orientation from each seed in
/// turn (joint limits enforced by clamping). The spin of the face about its
/// normal is left free.
pub fn solve_paddle_pose(
    target: DVec3,
    normal: DVec3,
    seeds: &[[f64; JOINT_COUNT]],
    tolerance: f64,
) -> Option<[f64; JOINT_COUNT]> {
    const ITERATIONS: usize = 300;
    const DAMPING_SQUARED: f64 = 1e-3;
    let normal = normal.normalize();
    for seed in seeds {
        let mut joints = *seed;
        for _ in 0..ITERATIONS {
            let pose = ArmPose::new(&joints);
            let position_error = target - pose.paddle_centre;
            // Rotation vector that turns the current normal onto the target.
            let rotation_error = pose.paddle_normal().cross(normal);
            let aligned = pose.paddle_normal().dot(normal) > 0.0;
            if position_error.length() < tolerance && rotation_error.length() < tolerance && aligned
            {
                return Some(joints);
            }
            let columns = pose.paddle_jacobian();
            // A face pointing away is turned through a right angle first.
            let rotation_error = if aligned {
                rotation_error
            } else if rotation_error.length() > 1e-9 {
                rotation_error.normalize()
            } else {
                pose.flange_rotation.x_axis
            };
            let error = [
                position_error.x,
                position_error.y,
                position_error.z,
                rotation_error.x,
                rotation_error.y,
                rotation_error.z,
            ];
            let Some(step) = damped_pseudo_inverse(&columns, error, DAMPING_SQUARED) else {
                break;
            };
            for joint in 0..JOINT_COUNT {
                joints[joint] = (joints[joint] + step[joint])
                    .clamp(POSITION_LOWER[joint], POSITION_UPPER[joint]);
            }
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: DVec3, b: DVec3) -> bool {
        (a - b).length() < 1e-12
    }

    #[test]
    fn column_wise_kinematics_equal_the_matrix_products() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        for case in 0..100_000 {
            let joints: [f64; JOINT_COUNT] = std::array::from_fn(|j| {
                let (low, high) = (POSITION_LOWER[j], POSITION_UPPER[j]);
                if case % 10 == 0 {
                    // Limits and zeros, where exact zeros appear in the products.
                    [low, high, 0.0][rng.random_range(0..3)]
                } else {
                    rng.random_range(low..=high)
                }
            });
            // PartialEq on f64: equal values (0.0 == -0.0).
            assert_eq!(
                ArmPose::new(&joints),
                ArmPose::new_by_matrices(&joints),
                "{joints:?}"
            );
        }
    }

    #[test]
    fn zero_pose_reaches_straight_toward_the_table() {
        let pose = ArmPose::new(&[0.1, -1.8, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let up = SHOULDER_HEIGHT + UPPER_ARM + ELBOW_OFFSET;
        let forward = FOREARM + WRIST;
        assert!(close(
            pose.flange_position,
            DVec3::new(0.1, -1.8 + forward, MOUNT_HEIGHT + up)
        ));
        assert!(close(
            pose.paddle_centre,
            DVec3::new(0.1, -1.8 + forward + PADDLE_OFFSET, MOUNT_HEIGHT + up)
        ));
        // Base y axis is world -x after the +90 degree yaw.
        assert!(close(pose.paddle_normal(), DVec3::new(-1.0, 0.0, 0.0)));
    }

    #[test]
    fn shoulder_at_quarter_turn_lays_the_upper_arm_forward() {
        let half_pi = std::f64::consts::FRAC_PI_2;
        let pose = ArmPose::new(&[0.0, -2.0, 0.0, half_pi, 0.0, 0.0, 0.0, 0.0]);
        let shoulder_z = MOUNT_HEIGHT + SHOULDER_HEIGHT;
        // Ry(90deg) maps local z to local x (= world +y) and local x to -z.
        assert!(close(
            pose.joint_origins[2],
            DVec3::new(0.0, -2.0 + UPPER_ARM, shoulder_z)
        ));
        let j5 = DVec3::new(0.0, -2.0 + UPPER_ARM + ELBOW_OFFSET, shoulder_z - FOREARM);
        assert!(close(pose.joint_origins[4], j5));
        assert!(close(
            pose.flange_position,
            j5 - DVec3::new(0.0, 0.0, WRIST)
        ));
    }

    #[test]
    fn base_quarter_turn_points_the_arm_to_minus_x() {
        let half_pi = std::f64::consts::FRAC_PI_2;
        let pose = ArmPose::new(&[0.0, -2.0, half_pi, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let up = SHOULDER_HEIGHT + UPPER_ARM + ELBOW_OFFSET;
        assert!(close(
            pose.flange_position,
            DVec3::new(-(FOREARM + WRIST), -2.0, MOUNT_HEIGHT + up)
        ));
        // Normal: base y rotated by 90 degrees about z = world -y.
        assert!(close(pose.paddle_normal(), DVec3::new(0.0, -1.0, 0.0)));
    }

    #[test]
    fn wrist_roll_turns_the_face_about_the_handle() {
        let half_pi = std::f64::consts::FRAC_PI_2;
        let pose = ArmPose::new(&[0.0, -2.0, 0.0, 0.0, 0.0, 0.0, 0.0, half_pi]);
        // Rx(90deg) maps local y to local z: the face now points up.
        assert!(close(pose.paddle_normal(), DVec3::Z));
        let still = ArmPose::new(&[0.0, -2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        assert!(close(pose.paddle_centre, still.paddle_centre));
    }

    #[test]
    fn point_velocity_matches_finite_differences() {
        let joints = [0.2, -1.9, 0.4, 0.3, -0.2, 0.5, -0.6, 1.1];
        let rates = [0.5, -0.3, 1.0, -2.0, 1.5, 3.0, -2.5, 4.0];
        let h = 1e-6;
        let mut ahead = joints;
        let mut behind = joints;
        for i in 0..JOINT_COUNT {
            ahead[i] += rates[i] * h;
            behind[i] -= rates[i] * h;
        }
        let numeric =
            (ArmPose::new(&ahead).paddle_centre - ArmPose::new(&behind).paddle_centre) / (2.0 * h);
        let pose = ArmPose::new(&joints);
        let analytic = pose.point_velocity(pose.paddle_centre, &rates);
        assert!(
            (numeric - analytic).length() < 1e-6,
            "{numeric} vs {analytic}"
        );
    }

    #[test]
    fn lever_arms_bound_the_paddle_speed() {
        let levers = lever_arms();
        let joints = [0.0, -1.9, 0.3, 0.5, 0.2, 0.1, 0.4, 0.0];
        let pose = ArmPose::new(&joints);
        for joint in 2..JOINT_COUNT {
            let mut unit = [0.0; JOINT_COUNT];
            unit[joint] = 1.0;
            let rim = pose.paddle_centre + pose.flange_rotation.z_axis * PADDLE_RADIUS;
            assert!(pose.point_velocity(rim, &unit).length() <= levers[joint] + 1e-12);
        }
    }

    #[test]
    fn pose_inverse_kinematics_places_and_turns_the_face() {
        let target = DVec3::new(0.3, -1.55, 0.25);
        let normal = DVec3::new(0.2, 1.0, 0.3).normalize();
        let joints = solve_paddle_pose(target, normal, &[FOREHAND_POSE, CENTRAL_POSE], 1e-4)
            .expect("reachable");
        let pose = ArmPose::new(&joints);
        assert!((pose.paddle_centre - target).length() < 1e-4);
        assert!(pose.paddle_normal().dot(normal) > 1.0 - 1e-7);
        for joint in 0..JOINT_COUNT {
            assert!((POSITION_LOWER[joint]..=POSITION_UPPER[joint]).contains(&joints[joint]));
        }
    }

    #[test]
    fn resolved_rates_produce_the_requested_paddle_twist() {
        let joints = [0.1, -1.9, -0.8, 0.5, 0.4, 0.3, -0.6, 0.2];
        let linear = DVec3::new(0.3, 1.2, -0.4);
        let rates = joint_rates_for_paddle_twist(&joints, linear, DVec3::ZERO).unwrap();
        let pose = ArmPose::new(&joints);
        assert!((pose.point_velocity(pose.paddle_centre, &rates) - linear).length() < 1e-4);
        assert!(pose.angular_velocity(&rates).length() < 1e-4);
    }

    #[test]
    fn inverse_kinematics_reaches_a_point_in_front_of_the_robot() {
        let target = DVec3::new(0.4, -1.5, 0.2);
        let seed = [0.0, -1.85, 0.0, 0.4, 0.3, 0.0, -0.7, 0.0];
        let joints = solve_paddle_position(target, &[seed], 1e-4).expect("reachable");
        assert!((ArmPose::new(&joints).paddle_centre - target).length() < 1e-4);
        for joint in 0..JOINT_COUNT {
            assert!(
                joints[joint] >= POSITION_LOWER[joint] && joints[joint] <= POSITION_UPPER[joint]
            );
        }
        assert!(solve_paddle_position(DVec3::new(0.0, 2.0, 0.2), &[seed], 1e-4).is_none());
    }
}
