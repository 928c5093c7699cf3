//! Robot-table and self-collision, for the penalties: the arm's links as
//! capsules and the paddle as its cylinder, tested with parry only when
//! their bounding spheres are close.

use glam::DVec3;
use rapier3d_f64::parry::math::{Pose, Rot3};
use rapier3d_f64::parry::query;
use rapier3d_f64::parry::shape::{Capsule, Cuboid, Shape};
use serde::{Deserialize, Serialize};

use crate::kinematics::{ArmPose, PADDLE_OFFSET, PADDLE_RADIUS, paddle_bounding_radius};
use crate::paddle::Paddle;
use crate::table::{TABLE_HALF_LENGTH, TABLE_HALF_WIDTH, TABLE_THICKNESS, distance_to_table_box};

/// Paddle-table distances are exact up to this value and saturate at it.
pub const PADDLE_TABLE_DISTANCE_CAP: f64 = 0.25;

/// Capsule radii of base column, upper arm, forearm, wrist and handle.
const LINK_RADII: [f64; LINK_COUNT] = [0.09, 0.065, 0.055, 0.045, 0.015];
const LINK_COUNT: usize = 5;
const PADDLE: usize = LINK_COUNT;
/// Pairs that can touch without sharing a joint: (link, link or PADDLE).
const SELF_COLLISION_PAIRS: [(usize, usize); 8] = [
    (0, 2),
    (0, 3),
    (0, 4),
    (0, PADDLE),
    (1, 3),
    (1, 4),
    (1, PADDLE),
    (2, PADDLE),
];

/// Collision flags of one step.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct CollisionFlags {
    pub table: bool,
    pub self_collision: bool,
}

/// Collision state of one pose.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CollisionReport {
    pub flags: CollisionFlags,
    /// Distance between paddle and table top, saturated at
    /// [`PADDLE_TABLE_DISTANCE_CAP`].
    pub paddle_table_distance: f64,
}

/// The table top as a parry shape.
#[derive(Clone, Debug)]
pub struct CollisionModel {
    table: Cuboid,
    table_pose: Pose,
}

impl Default for CollisionModel {
    fn default() -> Self {
        CollisionModel {
            table: Cuboid::new(DVec3::new(
                TABLE_HALF_WIDTH,
                TABLE_HALF_LENGTH,
                0.5 * TABLE_THICKNESS,
            )),
            table_pose: Pose::from_translation(DVec3::new(0.0, 0.0, -0.5 * TABLE_THICKNESS)),
        }
    }
}

fn link_segments(pose: &ArmPose) -> [(DVec3, DVec3); LINK_COUNT] {
    let origins = &pose.joint_origins;
    let handle_end =
        pose.flange_position + pose.flange_rotation.x_axis * (PADDLE_OFFSET - PADDLE_RADIUS);
    [
        (origins[0], origins[1]),
        (origins[1], origins[2]),
        (origins[3], origins[4]),
        (origins[4], origins[5]),
        (pose.flange_position, handle_end),
    ]
}

/// Bounding sphere (centre, radius) of each link capsule and the paddle.
fn bounding_spheres(
    segments: &[(DVec3, DVec3); LINK_COUNT],
    pose: &ArmPose,
) -> [(DVec3, f64); LINK_COUNT + 1] {
    std::array::from_fn(|part| {
        if part == PADDLE {
            (pose.paddle_centre, paddle_bounding_radius())
        } else {
            let (a, b) = segments[part];
            (0.5 * (a + b), 0.5 * (b - a).length() + LINK_RADII[part])
        }
    })
}

impl CollisionModel {
    pub fn check(&self, pose: &ArmPose, paddle: &Paddle) -> CollisionReport {
        let segments = link_segments(pose);
        let spheres = bounding_spheres(&segments, pose);
        let capsule = |part: usize| {
            let (a, b) = segments[part];
            Capsule::new(a, b, LINK_RADII[part])
        };
        let paddle_pose =
            Pose::from_parts(pose.paddle_centre, Rot3::from_mat3(&pose.flange_rotation));

        let mut flags = CollisionFlags::default();
        // The base column cannot reach the table (the y axis stops behind it).
        for (part, &(centre, radius)) in spheres.iter().enumerate().take(LINK_COUNT).skip(1) {
            if distance_to_table_box(centre) <= radius
                && intersects(
                    &Pose::IDENTITY,
                    &capsule(part),
                    &self.table_pose,
                    &self.table,
                )
            {
                flags.table = true;
            }
        }
        let (centre, radius) = spheres[PADDLE];
        let sphere_distance = distance_to_table_box(centre) - radius;
        let paddle_table_distance = if sphere_distance >= PADDLE_TABLE_DISTANCE_CAP {
            PADDLE_TABLE_DISTANCE_CAP
        } else {
            query::distance(&paddle_pose, paddle.shape(), &self.table_pose, &self.table)
                .map(|d| d.distance)
                .unwrap_or(0.0)
                .min(PADDLE_TABLE_DISTANCE_CAP)
        };
        if paddle_table_distance <= 0.0 {
            flags.table = true;
        }
        for (first, second) in SELF_COLLISION_PAIRS {
            let (c1, r1) = spheres[first];
            let (c2, r2) = spheres[second];
            if (c1 - c2).length() > r1 + r2 {
                continue;
            }
            let hit = if second == PADDLE {
                intersects(
                    &Pose::IDENTITY,
                    &capsule(first),
                    &paddle_pose,
                    paddle.shape(),
                )
            } else {
                intersects(
                    &Pose::IDENTITY,
                    &capsule(first),
                    &Pose::IDENTITY,
                    &capsule(second),
                )
            };
            if hit {
                flags.self_collision = true;
            }
        }
        CollisionReport {
            flags,
            paddle_table_distance,
        }
    }
}

fn intersects(pose1: &Pose, shape1: &dyn Shape, pose2: &Pose, shape2: &dyn Shape) -> bool {
    query::intersection_test(pose1, shape1, pose2, shape2)
        .map(|result| result.intersecting)
        .unwrap_or(false)
}
