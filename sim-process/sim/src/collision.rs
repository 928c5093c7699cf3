//! Robot-table and self-collision, for the penalties: the arm's links as
//! capsules and the paddle as its cylinder.
//!
//! Every query the flags and the paddle-table distance need is answered in
//! closed form where one exists, so the cost of a step does not depend on
//! where the arm is:
//!
//! - capsule-capsule: segment-segment closest points (intersecting iff the
//!   segment distance is at most the radius sum);
//! - capsule-table: exact segment-box distance (the squared distance is a
//!   piecewise quadratic in the segment parameter, with breakpoints where a
//!   coordinate crosses a face plane, minimised piece by piece);
//! - paddle-table: the cylinder's lowest point (centre z minus radius times
//!   the horizontal part of the face normal minus half the thickness times
//!   its vertical part) gives the exact distance whenever it lies over the
//!   table top; the cylinder's bounding box gives a lower bound that
//!   saturates the distance at the cap or proves contact-free;
//! - paddle-capsule: the face-plane slab and the distance to the paddle's
//!   axis segment separate or prove contact in almost every case.
//!
//! Only the remaining, rare configurations (the paddle beside a table edge
//! within the cap, a capsule grazing the paddle rim) ask parry, as the
//! whole check did before; [`CollisionModel::check_reference`] keeps that
//! parry-only version, and the tests compare the two on random poses.

use glam::DVec3;
use rapier3d_f64::parry::math::{Pose, Rot3};
use rapier3d_f64::parry::query;
use rapier3d_f64::parry::shape::{Capsule, Cuboid, Shape};
use serde::{Deserialize, Serialize};

use rally_contract::robot::JOINT_COUNT;

use crate::kinematics::{
    ArmPose, ELBOW_OFFSET, FOREARM, PADDLE_OFFSET, PADDLE_RADIUS, PADDLE_THICKNESS,
    SHOULDER_HEIGHT, UPPER_ARM, WRIST, lever_arms, paddle_bounding_radius,
};
use crate::paddle::Paddle;
use crate::table::{TABLE_HALF_LENGTH, TABLE_HALF_WIDTH, TABLE_THICKNESS, distance_to_table_box};

/// Paddle-table distances are exact up to this value and saturate at it, unless a model is
/// built with another cap ([`CollisionModel::with_distance_cap`]).
pub const PADDLE_TABLE_DISTANCE_CAP: f64 = 0.25;

/// Capsule radii of base column, upper arm, forearm, wrist and handle.
pub(crate) const LINK_RADII: [f64; LINK_COUNT] = [0.09, 0.065, 0.055, 0.045, 0.015];
pub(crate) const LINK_COUNT: usize = 5;
/// For each link of [`link_segments`], the revolute joints that move it: J1..J(n).
pub(crate) const LINK_MOVED_BY: [usize; LINK_COUNT] = [1, 2, 4, 5, 6];
/// Link names in [`link_segments`] order, for reports.
pub const LINK_NAMES: [&str; LINK_COUNT] =
    ["base_column", "upper_arm", "forearm", "wrist", "handle"];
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
    /// Whether the arm or the paddle touches the table.
    pub table: bool,
    /// Whether two arm links, or a link and the paddle, touch (pairs that share no joint).
    pub self_collision: bool,
}

/// Collision state of one pose.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CollisionReport {
    /// The step's collision flags.
    pub flags: CollisionFlags,
    /// Distance between paddle and table top, saturated at the model's cap
    /// ([`PADDLE_TABLE_DISTANCE_CAP`] unless built with another).
    pub paddle_table_distance: f64,
}

/// Per self-collision pair and joint, an upper bound of the distance from
/// the joint's axis to any point of the pair's second part, for the joints
/// that move that part relative to the first (zero for the others). The
/// linear axes and the joints before the first part move both parts rigidly
/// together (J1 turns everything about the base column's own axis), joints
/// after the second move neither, and a joint turning a link about that
/// link's own axis (J4 for the forearm, J6 for the handle) leaves it in
/// place. The bounds are sums of the link lengths from the joint's origin
/// out to the part's far end (the paddle's: the lever arms).
fn pair_levers() -> [[f64; JOINT_COUNT]; SELF_COLLISION_PAIRS.len()] {
    // Far ends measured from the origins of J2 (index 3) .. J6 (index 7).
    let forearm = [UPPER_ARM + ELBOW_OFFSET + FOREARM, ELBOW_OFFSET + FOREARM];
    let wrist = [
        forearm[0] + WRIST,
        forearm[1] + WRIST,
        FOREARM + WRIST,
        WRIST,
    ];
    let handle_length = PADDLE_OFFSET - PADDLE_RADIUS;
    let handle = wrist.map(|reach| reach + handle_length);
    let paddle = lever_arms();
    let levers = |reach: &[f64], first_joint: usize| {
        let mut row = [0.0; JOINT_COUNT];
        for (offset, &value) in reach.iter().enumerate().skip(first_joint - 3) {
            row[3 + offset] = value;
        }
        row
    };
    let paddle_from = |first_joint: usize| {
        let mut row = [0.0; JOINT_COUNT];
        row[first_joint..].copy_from_slice(&paddle[first_joint..]);
        row
    };
    [
        levers(&forearm, 3), // base column - forearm: J2, J3
        levers(&wrist, 3),   // base column - wrist: J2..J5
        levers(&handle, 3),  // base column - handle: J2..J5
        paddle_from(3),      // base column - paddle: J2..J6
        levers(&wrist, 4),   // upper arm - wrist: J3..J5
        levers(&handle, 4),  // upper arm - handle: J3..J5
        paddle_from(4),      // upper arm - paddle: J3..J6
        paddle_from(5),      // forearm - paddle: J4..J6
    ]
}

/// Per self-collision pair: the joints at its last exact test and a lower
/// bound of its clearance (surface distance) then.
///
/// Why a skip is exact: in the first part's frame only the pair's relative
/// joints move the second part, and along the straight joint-space path
/// between the two poses a point of it moves at most sum_k |dq_k| lever_k
/// ([`pair_levers`]). The clearance can have shrunk by no more than that;
/// when the cached value still exceeds it by a margin far above rounding and
/// parry's tolerance, the exact test would report no contact.
#[derive(Clone, Debug)]
pub struct ClearanceCache {
    joints: [[f64; JOINT_COUNT]; SELF_COLLISION_PAIRS.len()],
    clearance: [f64; SELF_COLLISION_PAIRS.len()],
    levers: [[f64; JOINT_COUNT]; SELF_COLLISION_PAIRS.len()],
}

impl Default for ClearanceCache {
    fn default() -> Self {
        ClearanceCache {
            joints: [[0.0; JOINT_COUNT]; SELF_COLLISION_PAIRS.len()],
            clearance: [f64::NEG_INFINITY; SELF_COLLISION_PAIRS.len()],
            levers: pair_levers(),
        }
    }
}

/// Clearance a skip must keep beyond the motion bound.
const CLEARANCE_MARGIN: f64 = 1e-6;

impl ClearanceCache {
    /// Forgets every pair.
    pub fn clear(&mut self) {
        self.clearance = [f64::NEG_INFINITY; SELF_COLLISION_PAIRS.len()];
    }

    fn still_clear(&self, pair: usize, joints: &[f64; JOINT_COUNT]) -> bool {
        let clearance = self.clearance[pair];
        if clearance <= CLEARANCE_MARGIN {
            return false;
        }
        let then = &self.joints[pair];
        let levers = &self.levers[pair];
        let mut motion = 0.0;
        for k in 3..JOINT_COUNT {
            motion += (joints[k] - then[k]).abs() * levers[k];
        }
        clearance - motion > CLEARANCE_MARGIN
    }

    fn remember(&mut self, pair: usize, joints: &[f64; JOINT_COUNT], clearance: f64) {
        self.joints[pair] = *joints;
        self.clearance[pair] = clearance;
    }
}

/// The table top as a parry shape.
#[derive(Clone, Debug)]
pub struct CollisionModel {
    table: Cuboid,
    table_pose: Pose,
    /// Skips work whose outcome a bound already decides (see
    /// [`CollisionModel::without_culling`]); on by default.
    cull: bool,
    /// Where paddle-table distances saturate.
    distance_cap: f64,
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
            cull: true,
            distance_cap: PADDLE_TABLE_DISTANCE_CAP,
        }
    }
}

/// The arm's links as capsules (segment end points and radius), in [`LINK_NAMES`] order.
pub fn link_capsules(pose: &ArmPose) -> [(DVec3, DVec3, f64); LINK_COUNT] {
    let segments = link_segments(pose);
    std::array::from_fn(|link| (segments[link].0, segments[link].1, LINK_RADII[link]))
}

pub(crate) fn link_segments(pose: &ArmPose) -> [(DVec3, DVec3); LINK_COUNT] {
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

/// Lengths of the link segments of [`link_segments`]: each is a link offset along one
/// column of a rotation matrix, so its computed length differs from these only by rounding.
const LINK_LENGTHS: [f64; LINK_COUNT] = [
    SHOULDER_HEIGHT,
    UPPER_ARM,
    FOREARM,
    WRIST,
    PADDLE_OFFSET - PADDLE_RADIUS,
];
/// Covers that rounding (rotation columns are unit vectors to ~1e-15), so the spheres,
/// which only decide what to skip, stay bounding.
const SPHERE_MARGIN: f64 = 1e-9;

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
            (
                0.5 * (a + b),
                0.5 * LINK_LENGTHS[part] + LINK_RADII[part] + SPHERE_MARGIN,
            )
        }
    })
}

impl CollisionModel {
    /// The same model computing everything the culls would skip: the
    /// reference the exactness tests compare the default against.
    pub fn without_culling() -> CollisionModel {
        CollisionModel {
            cull: false,
            ..CollisionModel::default()
        }
    }

    /// The same model with paddle-table distances saturating at `cap` (> 0) instead of
    /// [`PADDLE_TABLE_DISTANCE_CAP`].
    pub fn with_distance_cap(self, cap: f64) -> CollisionModel {
        CollisionModel {
            distance_cap: cap,
            ..self
        }
    }

    /// Collision flags and paddle-table distance of one pose, closed form
    /// first (see the module documentation), parry only for the rare rest.
    pub fn check(&self, pose: &ArmPose, paddle: &Paddle) -> CollisionReport {
        self.check_inner(pose, paddle, &[0.0; JOINT_COUNT], None)
    }

    /// [`CollisionModel::check`] of the pose of `joints`, skipping the exact
    /// test of a self-collision pair whose clearance at an earlier pose
    /// (kept in `cache`) exceeds the most the joints' change since can have
    /// closed (see [`ClearanceCache`]); a model built by
    /// [`CollisionModel::without_culling`] tests every pair.
    pub fn check_cached(
        &self,
        pose: &ArmPose,
        paddle: &Paddle,
        joints: &[f64; JOINT_COUNT],
        cache: &mut ClearanceCache,
    ) -> CollisionReport {
        let cache = self.cull.then_some(cache);
        self.check_inner(pose, paddle, joints, cache)
    }

    fn check_inner(
        &self,
        pose: &ArmPose,
        paddle: &Paddle,
        joints: &[f64; JOINT_COUNT],
        mut cache: Option<&mut ClearanceCache>,
    ) -> CollisionReport {
        let segments = link_segments(pose);
        let spheres = bounding_spheres(&segments, pose);
        let mut flags = CollisionFlags::default();
        // The base column cannot reach the table (the y axis stops behind it).
        for part in 1..LINK_COUNT {
            let (centre, radius) = spheres[part];
            if distance_to_table_box(centre) > radius {
                continue;
            }
            let (a, b) = segments[part];
            if segment_table_distance(a, b) <= LINK_RADII[part] {
                flags.table = true;
                break;
            }
        }
        let disc = PaddleDisc::new(pose);
        let paddle_table_distance =
            self.paddle_table_distance(pose, &disc, paddle, spheres[PADDLE]);
        if paddle_table_distance <= 0.0 {
            flags.table = true;
        }
        for (pair, (first, second)) in SELF_COLLISION_PAIRS.into_iter().enumerate() {
            let (c1, r1) = spheres[first];
            let (c2, r2) = spheres[second];
            if (c1 - c2).length_squared() > (r1 + r2) * (r1 + r2) {
                continue;
            }
            if cache
                .as_ref()
                .is_some_and(|cache| cache.still_clear(pair, joints))
            {
                continue;
            }
            if self.cull && pair_separated(&segments, pose, first, second) {
                #[cfg(test)]
                PAIR_CULLS.with(|count| count.set(count.get() + 1));
                continue;
            }
            let (a, b) = segments[first];
            let radius = LINK_RADII[first];
            let (hit, clearance) = if second == PADDLE {
                match disc.capsule_test(a, b, radius) {
                    (Some(hit), clearance) => (hit, clearance),
                    (None, _) => (
                        intersects(
                            &Pose::IDENTITY,
                            &Capsule::new(a, b, radius),
                            &disc.pose(),
                            paddle.shape(),
                        ),
                        f64::NEG_INFINITY,
                    ),
                }
            } else {
                let (c, d) = segments[second];
                let distance = segment_segment_distance(a, b, c, d);
                let radii = radius + LINK_RADII[second];
                (distance <= radii, distance - radii)
            };
            if let Some(cache) = &mut cache {
                cache.remember(pair, joints, clearance);
            }
            if hit {
                flags.self_collision = true;
                break;
            }
        }
        CollisionReport {
            flags,
            paddle_table_distance,
        }
    }

    /// Paddle-table distance, saturated at the cap.
    fn paddle_table_distance(
        &self,
        pose: &ArmPose,
        disc: &PaddleDisc,
        paddle: &Paddle,
        (centre, radius): (DVec3, f64),
    ) -> f64 {
        let cap = self.distance_cap;
        if distance_to_table_box(centre) - radius >= cap {
            return cap;
        }
        let (low, high) = disc.aabb();
        // Distance between the paddle's bounding box and the table box: a
        // lower bound of the true distance.
        let gap = |low: f64, high: f64, box_low: f64, box_high: f64| {
            (box_low - high).max(low - box_high).max(0.0)
        };
        let gx = gap(low.x, high.x, -TABLE_HALF_WIDTH, TABLE_HALF_WIDTH);
        let gy = gap(low.y, high.y, -TABLE_HALF_LENGTH, TABLE_HALF_LENGTH);
        let gz = gap(low.z, high.z, -TABLE_THICKNESS, 0.0);
        let bound_squared = gx * gx + gy * gy + gz * gz;
        if bound_squared >= cap * cap {
            return cap;
        }
        // Lowest point over the table top and not below it: every table
        // point is at z <= 0, so the lowest point's height is the distance.
        let lowest = disc.lowest_point();
        if lowest.z >= 0.0
            && lowest.x.abs() <= TABLE_HALF_WIDTH
            && lowest.y.abs() <= TABLE_HALF_LENGTH
        {
            return lowest.z.min(cap);
        }
        // Lowest point inside the table box: touching.
        if lowest.z >= -TABLE_THICKNESS && distance_to_table_box(lowest) == 0.0 {
            return 0.0;
        }
        if let Some(distance) =
            feature_distance(pose, disc, paddle, low, high, self.cull.then_some(cap))
        {
            return distance.min(cap);
        }
        query::distance(&disc.pose(), paddle.shape(), &self.table_pose, &self.table)
            .map(|d| d.distance)
            .unwrap_or(0.0)
            .min(cap)
    }

    /// The parry-only version of [`CollisionModel::check`] (GJK on every
    /// pair whose bounding spheres overlap): same meaning, kept as the
    /// reference the closed forms are tested against.
    pub fn check_reference(&self, pose: &ArmPose, paddle: &Paddle) -> CollisionReport {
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
        let cap = self.distance_cap;
        let paddle_table_distance = if sphere_distance >= cap {
            cap
        } else {
            query::distance(&paddle_pose, paddle.shape(), &self.table_pose, &self.table)
                .map(|d| d.distance)
                .unwrap_or(0.0)
                .min(cap)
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

/// The paddle cylinder in world coordinates: centre, unit face normal
/// (parry's cylinder axis, flange y), radius and half thickness.
#[derive(Clone, Copy, Debug)]
struct PaddleDisc {
    centre: DVec3,
    normal: DVec3,
    rotation: glam::DMat3,
}

const PADDLE_HALF_THICKNESS: f64 = 0.5 * PADDLE_THICKNESS;

impl PaddleDisc {
    fn new(pose: &ArmPose) -> PaddleDisc {
        PaddleDisc {
            centre: pose.paddle_centre,
            normal: pose.flange_rotation.y_axis,
            rotation: pose.flange_rotation,
        }
    }

    fn pose(&self) -> Pose {
        Pose::from_parts(self.centre, Rot3::from_mat3(&self.rotation))
    }

    /// Half extents of the axis-aligned bounding box along each world axis:
    /// radius times the in-plane part plus half thickness times the normal
    /// part.
    fn half_extents(&self) -> DVec3 {
        let n = self.normal;
        let in_plane = |c: f64| (1.0 - c * c).max(0.0).sqrt();
        DVec3::new(
            PADDLE_RADIUS * in_plane(n.x) + PADDLE_HALF_THICKNESS * n.x.abs(),
            PADDLE_RADIUS * in_plane(n.y) + PADDLE_HALF_THICKNESS * n.y.abs(),
            PADDLE_RADIUS * in_plane(n.z) + PADDLE_HALF_THICKNESS * n.z.abs(),
        )
    }

    fn aabb(&self) -> (DVec3, DVec3) {
        let e = self.half_extents();
        (self.centre - e, self.centre + e)
    }

    /// The cylinder's support point along a unit direction, `None` where it
    /// is not unique (the direction along or across the face normal).
    fn support(&self, direction: DVec3) -> Option<DVec3> {
        let along = direction.dot(self.normal);
        if along.abs() < 1e-9 || along.abs() > 1.0 - 1e-9 {
            return None;
        }
        let in_plane = direction - along * self.normal;
        Some(
            self.centre
                + in_plane * (PADDLE_RADIUS / in_plane.length())
                + PADDLE_HALF_THICKNESS * along.signum() * self.normal,
        )
    }

    /// A lowest point of the cylinder (its support point along -z).
    fn lowest_point(&self) -> DVec3 {
        let n = self.normal;
        // Downward direction within the face plane.
        let down = DVec3::new(0.0, 0.0, -1.0) + n.z * n;
        let length = down.length();
        let rim = if length > 1e-12 {
            down * (PADDLE_RADIUS / length)
        } else {
            DVec3::ZERO
        };
        let face = if n.z > 0.0 { -n } else { n };
        self.centre + rim + PADDLE_HALF_THICKNESS * face
    }

    /// Whether a capsule (segment a-b, radius r) intersects the paddle, if
    /// that is decided without parry (`None` leaves it to the exact query),
    /// and a lower bound of the capsule-paddle clearance (distance between
    /// the surfaces; -inf when nothing is known).
    fn capsule_test(&self, a: DVec3, b: DVec3, radius: f64) -> (Option<bool>, f64) {
        let slab = PADDLE_HALF_THICKNESS + radius;
        let (ha, hb) = (
            (a - self.centre).dot(self.normal),
            (b - self.centre).dot(self.normal),
        );
        if (ha > slab && hb > slab) || (ha < -slab && hb < -slab) {
            // Every segment point is that far beyond the face plane.
            return (Some(false), ha.abs().min(hb.abs()) - slab);
        }
        let axis_a = self.centre - PADDLE_HALF_THICKNESS * self.normal;
        let axis_b = self.centre + PADDLE_HALF_THICKNESS * self.normal;
        let axis_distance = segment_segment_distance(a, b, axis_a, axis_b);
        // The cylinder lies within its radius of its axis and contains it.
        if axis_distance > PADDLE_RADIUS + radius + 1e-9 {
            return (Some(false), axis_distance - (PADDLE_RADIUS + radius));
        }
        if axis_distance <= radius {
            return (Some(true), f64::NEG_INFINITY);
        }
        (None, f64::NEG_INFINITY)
    }
}

/// Room a separation bound must leave beyond the radius sum: far above the rounding of the
/// bound and of the exact test, so a pair it separates is one the exact test would not
/// report.
const SEPARATION_MARGIN: f64 = 1e-9;

/// Whether a lower bound of the distance between the two parts, cheaper than the exact
/// test (no division or square root), already exceeds their radius sum: the sphere test
/// bounds both parts by whole-part spheres, which under real strokes overlap on most steps
/// while the parts stay centimetres apart.
///
/// - Against the base column (a vertical segment: J1 turns about its own axis, so both
///   ends share x and y exactly): for each point of the other segment the nearest column
///   point is on the axis at the clamped height, so the squared distance is the
///   horizontal one plus the height beyond the column's ends, and the sum of both minima
///   over the segment bounds it from below.
/// - Otherwise: every point of the second part lies within its half length (a link) or
///   bounding radius (the paddle) of its centre, so the distance from the first segment to
///   that centre, less that, bounds the distance.
fn pair_separated(
    segments: &[(DVec3, DVec3); LINK_COUNT],
    pose: &ArmPose,
    first: usize,
    second: usize,
) -> bool {
    let (a, b) = segments[first];
    let radii = LINK_RADII[first]
        + if second == PADDLE {
            0.0
        } else {
            LINK_RADII[second]
        };
    if first == 0 && second != PADDLE {
        let (c, d) = segments[second];
        let reach = radii + SEPARATION_MARGIN;
        return column_separated(a, b, c, d, reach * reach);
    }
    let (centre, extent) = if second == PADDLE {
        (pose.paddle_centre, paddle_bounding_radius())
    } else {
        let (c, d) = segments[second];
        (0.5 * (c + d), 0.5 * LINK_LENGTHS[second] + SPHERE_MARGIN)
    };
    let reach = radii + extent + SEPARATION_MARGIN;
    point_beyond(centre, a, b, reach * reach)
}

/// Whether point p is farther than sqrt(room) from segment a-b, the projection parameter
/// compared against its denominator instead of divided by it.
fn point_beyond(p: DVec3, a: DVec3, b: DVec3, room: f64) -> bool {
    let axis = b - a;
    let offset = p - a;
    let along = offset.dot(axis);
    let length_squared = axis.length_squared();
    if along <= 0.0 {
        offset.length_squared() > room
    } else if along >= length_squared {
        (p - b).length_squared() > room
    } else {
        offset.length_squared() * length_squared - along * along > room * length_squared
    }
}

/// Whether segment c-d is farther than sqrt(room) from the vertical column a-b.
///
/// First a bound: for each point of c-d the nearest column point is on the axis at the
/// clamped height, so the squared distance is the horizontal one plus the height beyond
/// the column's ends, and the sum of both minima bounds it from below. It settles the
/// column's pairs on most steps; where it does not (the forearm passes the column's top
/// while dipping below it elsewhere, which real strokes do most of the time within
/// centimetres), the distance itself: the squared distance over both segment parameters
/// is convex, so its minimum is the interior critical point's or lies on an edge of the
/// parameter square, an end of one segment against the other. At an interior critical
/// point the joining vector is perpendicular to the vertical axis, so horizontal, and to
/// c-d: the distance is the horizontal one from the axis to the projected line, provided
/// the projection parameter and the height there lie within both segments. Everything
/// compares squares, without divisions or square roots.
fn column_separated(a: DVec3, b: DVec3, c: DVec3, d: DVec3, room: f64) -> bool {
    let (low, high) = (a.z.min(b.z), a.z.max(b.z));
    let vertical = (low - c.z.max(d.z)).max(c.z.min(d.z) - high).max(0.0);
    let horizontal_room = room - vertical * vertical;
    if horizontal_room < 0.0 {
        return true;
    }
    let (wx, wy) = (a.x - c.x, a.y - c.y);
    let (ex, ey) = (d.x - c.x, d.y - c.y);
    let along = wx * ex + wy * ey;
    let length_squared = ex * ex + ey * ey;
    let to_c = wx * wx + wy * wy;
    let horizontal_beyond = if along <= 0.0 {
        to_c > horizontal_room
    } else if along >= length_squared {
        let (fx, fy) = (a.x - d.x, a.y - d.y);
        fx * fx + fy * fy > horizontal_room
    } else {
        to_c * length_squared - along * along > horizontal_room * length_squared
    };
    if horizontal_beyond {
        return true;
    }
    // A nearly vertical c-d makes the interior case ill-conditioned; leave it to the
    // exact test.
    if length_squared <= 1e-12 {
        return false;
    }
    let beyond_column = |p: DVec3| {
        let (hx, hy) = (p.x - a.x, p.y - a.y);
        let above = (p.z - high).max(low - p.z).max(0.0);
        hx * hx + hy * hy + above * above > room
    };
    if !(beyond_column(c) && beyond_column(d)) {
        return false;
    }
    let (bottom, top) = (DVec3::new(a.x, a.y, low), DVec3::new(a.x, a.y, high));
    if !(point_beyond(bottom, c, d, room) && point_beyond(top, c, d, room)) {
        return false;
    }
    if along > 0.0 && along < length_squared {
        // Height of c-d at the projection parameter, times the denominator.
        let height = c.z * length_squared + along * (d.z - c.z);
        if height > low * length_squared && height < high * length_squared {
            let cross = wx * ey - wy * ex;
            return cross * cross > room * length_squared;
        }
    }
    true
}

/// Distance between segments p1-q1 and p2-q2 (closest points, Ericson,
/// Real-Time Collision Detection, 5.1.9), robust for parallel and
/// degenerate segments.
pub fn segment_segment_distance(p1: DVec3, q1: DVec3, p2: DVec3, q2: DVec3) -> f64 {
    let d1 = q1 - p1;
    let d2 = q2 - p2;
    let r = p1 - p2;
    let a = d1.length_squared();
    let e = d2.length_squared();
    let f = d2.dot(r);
    const EPS: f64 = 1e-18;
    let (s, t);
    if a <= EPS && e <= EPS {
        return r.length();
    }
    if a <= EPS {
        s = 0.0;
        t = (f / e).clamp(0.0, 1.0);
    } else {
        let c = d1.dot(r);
        if e <= EPS {
            t = 0.0;
            s = (-c / a).clamp(0.0, 1.0);
        } else {
            let b = d1.dot(d2);
            let denom = a * e - b * b;
            let mut s0 = if denom > EPS * a * e {
                ((b * f - c * e) / denom).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let mut t0 = (b * s0 + f) / e;
            if t0 < 0.0 {
                t0 = 0.0;
                s0 = (-c / a).clamp(0.0, 1.0);
            } else if t0 > 1.0 {
                t0 = 1.0;
                s0 = ((b - c) / a).clamp(0.0, 1.0);
            }
            s = s0;
            t = t0;
        }
    }
    ((p1 + d1 * s) - (p2 + d2 * t)).length()
}

/// Exact distance from segment a-b to the table-top box (zero if they
/// meet). Along the segment, p(t) = a + t (b - a), the squared distance to
/// the box is a quadratic in t between the parameters where a coordinate
/// crosses a face plane; each piece is minimised in closed form.
pub fn segment_table_distance(a: DVec3, b: DVec3) -> f64 {
    let centre = DVec3::new(0.0, 0.0, -0.5 * TABLE_THICKNESS);
    let half = DVec3::new(TABLE_HALF_WIDTH, TABLE_HALF_LENGTH, 0.5 * TABLE_THICKNESS);
    segment_box_distance(a - centre, b - centre, half)
}

/// Exact distance from segment a-b to the box |x_i| <= half_i.
pub fn segment_box_distance(a: DVec3, b: DVec3, half: DVec3) -> f64 {
    let d = b - a;
    let mut breaks = [0.0f64; 8];
    let mut count = 0;
    breaks[count] = 0.0;
    count += 1;
    for axis in 0..3 {
        if d[axis] != 0.0 {
            for bound in [-half[axis], half[axis]] {
                let t = (bound - a[axis]) / d[axis];
                if t > 0.0 && t < 1.0 {
                    breaks[count] = t;
                    count += 1;
                }
            }
        }
    }
    breaks[count] = 1.0;
    count += 1;
    let breaks = &mut breaks[..count];
    breaks.sort_unstable_by(|x, y| x.total_cmp(y));
    let point_distance_squared = |t: f64| {
        let p = a + d * t;
        let q = p.abs() - half;
        q.max(DVec3::ZERO).length_squared()
    };
    let mut best = point_distance_squared(0.0).min(point_distance_squared(1.0));
    for window in breaks.windows(2) {
        let (t0, t1) = (window[0], window[1]);
        if t1 <= t0 {
            continue;
        }
        let middle = a + d * (0.5 * (t0 + t1));
        // The pattern of clamped axes is fixed on (t0, t1).
        let (mut qa, mut qb, mut clamped) = (0.0, 0.0, false);
        for axis in 0..3 {
            let offset = if middle[axis] > half[axis] {
                a[axis] - half[axis]
            } else if middle[axis] < -half[axis] {
                a[axis] + half[axis]
            } else {
                continue;
            };
            qa += d[axis] * d[axis];
            qb += offset * d[axis];
            clamped = true;
        }
        if !clamped {
            // The segment runs inside the box here.
            return 0.0;
        }
        let t = if qa > 0.0 {
            (-qb / qa).clamp(t0, t1)
        } else {
            t0
        };
        best = best.min(point_distance_squared(t));
        if best == 0.0 {
            break;
        }
    }
    best.sqrt()
}

/// Exact paddle-table distance when the paddle's bounding box is, along
/// every world axis, either within the table box's range or wholly beyond
/// one of its faces (`None` when it straddles a face plane). Then for every
/// paddle point the closest table point clamps the same axes to the same
/// bounds, so the distance is that from the paddle to a plane (one axis
/// beyond: the bounding-box gap, exact), a line (two: a 1D convex
/// minimisation along the table edge with the closed-form point projection
/// onto the cylinder, its derivative from the projection's normal), or a
/// point (three: the table corner's projection).
fn feature_distance(
    pose: &ArmPose,
    disc: &PaddleDisc,
    paddle: &Paddle,
    low: DVec3,
    high: DVec3,
    cull_at: Option<f64>,
) -> Option<f64> {
    let box_low = DVec3::new(-TABLE_HALF_WIDTH, -TABLE_HALF_LENGTH, -TABLE_THICKNESS);
    let box_high = DVec3::new(TABLE_HALF_WIDTH, TABLE_HALF_LENGTH, 0.0);
    let mut base = DVec3::ZERO;
    let mut outside = [false; 3];
    let mut straddles = [false; 3];
    let mut gaps = DVec3::ZERO;
    let mut beyond = None;
    for axis in 0..3 {
        if low[axis] >= box_low[axis] && high[axis] <= box_high[axis] {
            continue;
        } else if low[axis] > box_high[axis] {
            base[axis] = box_high[axis];
            gaps[axis] = low[axis] - box_high[axis];
            beyond = Some((axis, 1.0));
        } else if high[axis] < box_low[axis] {
            base[axis] = box_low[axis];
            gaps[axis] = box_low[axis] - high[axis];
            beyond = Some((axis, -1.0));
        } else {
            straddles[axis] = true;
            continue;
        }
        outside[axis] = true;
    }
    let straddle_count = straddles.iter().filter(|&&s| s).count();
    if straddle_count > 0 {
        // Only one face beyond: its support point decides. If it lies in
        // the face's range on the straddled axes, the plane gap is attained;
        // if it is beyond one edge of the face while the third axis is free
        // (inside), the problem is two-dimensional and the nearest feature
        // is that edge (the distance along the face is convex with its
        // unconstrained minimum at the support point).
        let (axis, sign) = beyond?;
        if outside.iter().filter(|&&o| o).count() != 1 {
            return None;
        }
        let mut direction = DVec3::ZERO;
        direction[axis] = -sign;
        let support = disc.support(direction)?;
        let mut edge = None;
        for other in 0..3 {
            if other == axis {
                continue;
            }
            let bound = if support[other] > box_high[other] {
                box_high[other]
            } else if support[other] < box_low[other] {
                box_low[other]
            } else {
                continue;
            };
            if edge.is_some() || !straddles[other] {
                return None;
            }
            edge = Some((other, bound));
        }
        let Some((other, bound)) = edge else {
            return Some(gaps[axis]);
        };
        let free = 3 - axis - other;
        if straddles[free] {
            return None;
        }
        base[other] = bound;
        let edge = EdgeLine::new(pose, base, free);
        return Some(minimise_along_edge(
            |x| edge.distance(x),
            low[free],
            high[free],
            cull_at,
        ));
    }
    let count = outside.iter().filter(|&&o| o).count();
    match count {
        // Wholly inside the table box.
        0 => Some(0.0),
        // A face: the support distance along its normal.
        1 => Some(gaps.x + gaps.y + gaps.z),
        2 => {
            let free = outside.iter().position(|&o| !o).unwrap_or(0);
            let edge = EdgeLine::new(pose, base, free);
            Some(minimise_along_edge(
                |x| edge.distance(x),
                low[free],
                high[free],
                cull_at,
            ))
        }
        _ => Some(paddle.closest(pose, base).0.max(0.0)),
    }
}

/// A table edge, the line `base + x e_free`, in the paddle's frame (parry's
/// cylinder frame: local y is the face normal), where the distance to the
/// cylinder and its derivative along the line are a few flops: no rotation
/// per evaluation, unlike a world-frame point query.
struct EdgeLine {
    /// The line's point at x = 0 and its unit direction, paddle frame.
    origin: DVec3,
    direction: DVec3,
}

impl EdgeLine {
    fn new(pose: &ArmPose, mut base: DVec3, free: usize) -> EdgeLine {
        base[free] = 0.0;
        let rotation = pose.flange_rotation;
        EdgeLine {
            origin: rotation.transpose() * (base - pose.paddle_centre),
            direction: DVec3::new(
                rotation.x_axis[free],
                rotation.y_axis[free],
                rotation.z_axis[free],
            ),
        }
    }

    /// Distance from the line's point at `x` to the cylinder (0 on or
    /// inside it) and its derivative in x: the unit offset from the closest
    /// surface point, projected on the line.
    fn distance(&self, x: f64) -> (f64, f64) {
        let p = self.origin + x * self.direction;
        let radial = (p.x * p.x + p.z * p.z).sqrt();
        let beyond_rim = (radial - PADDLE_RADIUS).max(0.0);
        let beyond_face = (p.y.abs() - PADDLE_HALF_THICKNESS).max(0.0);
        if beyond_rim == 0.0 && beyond_face == 0.0 {
            return (0.0, 0.0);
        }
        let distance = (beyond_rim * beyond_rim + beyond_face * beyond_face).sqrt();
        // Offset from the surface: radial part along (p.x, 0, p.z) / radial
        // (radial > PADDLE_RADIUS wherever beyond_rim > 0), axial part.
        let radial_scale = if beyond_rim > 0.0 {
            beyond_rim / radial
        } else {
            0.0
        };
        let offset = DVec3::new(
            p.x * radial_scale,
            beyond_face.copysign(p.y),
            p.z * radial_scale,
        );
        (distance, offset.dot(self.direction) / distance)
    }
}

/// Minimum of a convex, differentiable distance f on [a, b], given f and
/// f' at any point (safeguarded regula falsi, Illinois variant, on f'),
/// or `cull_at` (the cap) when the minimum is at least that (the callers saturate there
/// anyway).
fn minimise_along_edge(
    at: impl Fn(f64) -> (f64, f64),
    a: f64,
    b: f64,
    cull_at: Option<f64>,
) -> f64 {
    let (fa, mut da) = at(a);
    let (fb, mut db) = at(b);
    if fa <= 0.0 || fb <= 0.0 {
        return 0.0;
    }
    if da >= 0.0 {
        return fa;
    }
    if db <= 0.0 {
        return fb;
    }
    if let Some(cap) = cull_at {
        // Convexity: f lies above both end tangents, so above their meeting
        // point, fa + da (x - a) with x where the tangents cross (da < 0 < db).
        // The margin covers rounding in f and f' (unit-normal components).
        let crossing = (fb - fa + da * a - db * b) / (da - db);
        if fa + da * (crossing - a) >= cap + 1e-9 {
            #[cfg(test)]
            EDGE_CULLS.with(|count| count.set(count.get() + 1));
            return cap;
        }
    }
    let (mut a, mut b) = (a, b);
    let mut best = fa.min(fb);
    let mut side = 0i8;
    for _ in 0..100 {
        let x = (a * db - b * da) / (db - da);
        let x = if x > a && x < b { x } else { 0.5 * (a + b) };
        let (fx, dx) = at(x);
        if fx <= 0.0 {
            return 0.0;
        }
        best = best.min(fx);
        if dx < 0.0 {
            a = x;
            da = dx;
            if side == -1 {
                db *= 0.5;
            }
            side = -1;
        } else if dx > 0.0 {
            b = x;
            db = dx;
            if side == 1 {
                da *= 0.5;
            }
            side = 1;
        } else {
            return fx;
        }
        // Convexity: f >= f(x) - |f'| (b - a) on the bracket.
        if (b - a) * dx.abs().max(1e-300) <= 1e-13 || b - a <= 1e-13 {
            break;
        }
    }
    best
}

#[cfg(test)]
thread_local! {
    static EDGE_CULLS: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
    static PAIR_CULLS: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

#[cfg(test)]
mod tests {
    use super::*;
    use rally_contract::robot::{POSITION_LOWER, POSITION_UPPER};
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Surface distance of a self-collision pair, by parry.
    fn pair_distance(pose: &ArmPose, paddle: &Paddle, pair: usize) -> f64 {
        let (first, second) = SELF_COLLISION_PAIRS[pair];
        let segments = link_segments(pose);
        let capsule = |part: usize| {
            let (a, b) = segments[part];
            Capsule::new(a, b, LINK_RADII[part])
        };
        let result = if second == PADDLE {
            let disc = PaddleDisc::new(pose).pose();
            query::distance(&Pose::IDENTITY, &capsule(first), &disc, paddle.shape())
        } else {
            query::distance(
                &Pose::IDENTITY,
                &capsule(first),
                &Pose::IDENTITY,
                &capsule(second),
            )
        };
        result.unwrap().distance
    }

    #[test]
    fn pair_clearances_change_no_faster_than_the_relative_joints_allow() {
        // Every joint changes, the rigid ones by a lot: the bound must hold
        // through those too, since it ignores them.
        let paddle = Paddle::default();
        let levers = pair_levers();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut tightest = f64::INFINITY;
        let mut contacts_begun = 0;
        for case in 0..20_000 {
            let joints: [f64; JOINT_COUNT] =
                std::array::from_fn(|j| rng.random_range(POSITION_LOWER[j]..=POSITION_UPPER[j]));
            let scale = [1e-3, 1e-2, 0.1, 0.5][case % 4];
            let moved: [f64; JOINT_COUNT] = std::array::from_fn(|j| {
                let step = if j < 3 { 1.0 } else { scale };
                joints[j] + step * rng.random_range(-1.0..=1.0)
            });
            let (before, after) = (ArmPose::new(&joints), ArmPose::new(&moved));
            for (pair, row) in levers.iter().enumerate() {
                let (d0, d1) = (
                    pair_distance(&before, &paddle, pair),
                    pair_distance(&after, &paddle, pair),
                );
                let bound: f64 = (3..JOINT_COUNT)
                    .map(|k| (moved[k] - joints[k]).abs() * row[k])
                    .sum();
                if d0 > 0.0 && d1 <= 0.0 {
                    // Contact begins: the case a wrong skip would hide. The clearance that
                    // closed cannot exceed the bound.
                    assert!(
                        d0 <= bound + 1e-7,
                        "case {case} pair {pair}: clearance {d0} closed, bound {bound}"
                    );
                    contacts_begun += 1;
                }
                if d0 <= 0.0 || d1 <= 0.0 {
                    continue;
                }
                let change = (d1 - d0).abs();
                assert!(
                    change <= bound + 1e-7,
                    "case {case} pair {pair}: changed {change}, bound {bound}"
                );
                if bound > 1e-3 {
                    tightest = tightest.min((bound - change) / bound);
                }
            }
        }
        // The bounds are not vacuous: some cases come close to them.
        assert!(tightest < 0.5, "slack at least {tightest} of the bound");
        assert!(contacts_begun > 0, "no case began a contact");
    }

    #[test]
    fn link_spheres_bound_their_capsules_at_any_pose() {
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        for _ in 0..20_000 {
            let joints: [f64; JOINT_COUNT] =
                std::array::from_fn(|j| rng.random_range(POSITION_LOWER[j]..=POSITION_UPPER[j]));
            let pose = ArmPose::new(&joints);
            let segments = link_segments(&pose);
            let spheres = bounding_spheres(&segments, &pose);
            for part in 0..LINK_COUNT {
                let (a, b) = segments[part];
                let (centre, radius) = spheres[part];
                // Both ends plus the capsule radius lie inside the sphere, with room.
                for end in [a, b] {
                    assert!(
                        (end - centre).length() + LINK_RADII[part] < radius - 0.5 * SPHERE_MARGIN,
                        "part {part} at {joints:?}"
                    );
                }
                assert!(((b - a).length() - LINK_LENGTHS[part]).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn the_base_column_is_exactly_vertical() {
        // The column bound of `pair_separated` takes the column's x and y from one end.
        let mut rng = ChaCha8Rng::seed_from_u64(23);
        for _ in 0..10_000 {
            let joints: [f64; JOINT_COUNT] =
                std::array::from_fn(|j| rng.random_range(POSITION_LOWER[j]..=POSITION_UPPER[j]));
            let (a, b) = link_segments(&ArmPose::new(&joints))[0];
            assert_eq!(
                (a.x.to_bits(), a.y.to_bits()),
                (b.x.to_bits(), b.y.to_bits())
            );
        }
    }

    /// The column test against the exact segment distance on random segments around a
    /// column, many of them passing within a few millimetres of its ends, its side or
    /// above its top: it never separates a pair the exact distance puts within reach, and
    /// it separates every pair the exact distance puts clearly beyond (it is the distance,
    /// not only a bound, except for nearly vertical segments).
    #[test]
    fn the_column_test_agrees_with_the_segment_distance() {
        let mut rng = ChaCha8Rng::seed_from_u64(31);
        let (a, b) = (DVec3::new(0.3, -1.9, -0.15), DVec3::new(0.3, -1.9, 0.14));
        let reach: f64 = 0.145;
        let (mut separated, mut close) = (0, 0);
        for case in 0..200_000 {
            // Around the column's side, its top or bottom, in any direction.
            let anchor = [a, b, 0.5 * (a + b)][case % 3];
            let offset = DVec3::new(
                rng.random_range(-0.3..=0.3),
                rng.random_range(-0.3..=0.3),
                rng.random_range(-0.3..=0.3),
            );
            let direction = DVec3::new(
                rng.random_range(-1.0..=1.0),
                rng.random_range(-1.0..=1.0),
                rng.random_range(-1.0..=1.0),
            );
            let c = anchor + offset;
            let d = c + direction * rng.random_range(0.05..=0.4);
            let distance = segment_segment_distance(a, b, c, d);
            let says = column_separated(a, b, c, d, reach * reach);
            if says {
                assert!(distance > reach - 1e-12, "case {case}: {distance}");
                separated += 1;
                close += usize::from(distance < reach + 0.005);
            } else {
                assert!(distance < reach + 1e-9, "case {case}: missed at {distance}");
            }
        }
        assert!(
            separated > 50_000 && close > 1_000,
            "{separated} separated, {close} close"
        );
    }

    /// Strokes through and near self-contact: from poses where a pair touches or nearly
    /// does, joint steps of up to a control step at the velocity limits, the cached and
    /// culled model against the one testing every pair exactly.
    #[test]
    fn the_pair_bounds_fire_near_contact_and_change_no_report() {
        use rally_contract::robot::VELOCITY_LIMITS;
        let (culled, reference) = (CollisionModel::default(), CollisionModel::without_culling());
        let paddle = Paddle::default();
        let mut rng = ChaCha8Rng::seed_from_u64(29);
        let mut cache = ClearanceCache::default();
        let before = PAIR_CULLS.with(|count| count.get());
        let (mut contacts, mut close, mut steps) = (0, 0, 0);
        let mut starts = 0;
        while starts < 400 {
            let mut joints: [f64; JOINT_COUNT] =
                std::array::from_fn(|j| rng.random_range(POSITION_LOWER[j]..=POSITION_UPPER[j]));
            let pose = ArmPose::new(&joints);
            let nearest = (0..SELF_COLLISION_PAIRS.len())
                .map(|pair| pair_distance(&pose, &paddle, pair))
                .fold(f64::INFINITY, f64::min);
            if nearest > 0.03 {
                continue;
            }
            starts += 1;
            cache.clear();
            let rates: [f64; JOINT_COUNT] =
                std::array::from_fn(|j| rng.random_range(-1.0..=1.0) * VELOCITY_LIMITS[j]);
            for _ in 0..60 {
                for j in 0..JOINT_COUNT {
                    let jitter = rng.random_range(-0.3..=0.3) * VELOCITY_LIMITS[j];
                    joints[j] = (joints[j] + 0.01 * (rates[j] + jitter))
                        .clamp(POSITION_LOWER[j], POSITION_UPPER[j]);
                }
                let pose = ArmPose::new(&joints);
                let a = culled.check_cached(&pose, &paddle, &joints, &mut cache);
                let b = reference.check(&pose, &paddle);
                assert_eq!(a.flags, b.flags, "{joints:?}");
                assert_eq!(
                    a.paddle_table_distance.to_bits(),
                    b.paddle_table_distance.to_bits()
                );
                steps += 1;
                contacts += usize::from(b.flags.self_collision);
                let nearest = (0..SELF_COLLISION_PAIRS.len())
                    .map(|pair| pair_distance(&pose, &paddle, pair))
                    .fold(f64::INFINITY, f64::min);
                close += usize::from(nearest > 0.0 && nearest < 0.01);
            }
        }
        let fired = PAIR_CULLS.with(|count| count.get()) - before;
        // The comparison covers contacts, near misses and skips by the bounds.
        assert!(
            contacts > steps / 20,
            "{contacts} contacts in {steps} steps"
        );
        assert!(close > steps / 50, "{close} near misses in {steps} steps");
        assert!(
            fired > steps,
            "the bounds fired {fired} times in {steps} steps"
        );
    }

    #[test]
    fn the_edge_cap_bound_fires_and_changes_no_report() {
        let (culled, reference) = (CollisionModel::default(), CollisionModel::without_culling());
        let paddle = Paddle::default();
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let before = EDGE_CULLS.with(|count| count.get());
        for case in 0..200_000 {
            let joints: [f64; JOINT_COUNT] =
                std::array::from_fn(|j| rng.random_range(POSITION_LOWER[j]..=POSITION_UPPER[j]));
            let pose = ArmPose::new(&joints);
            let (a, b) = (
                culled.check(&pose, &paddle),
                reference.check(&pose, &paddle),
            );
            assert_eq!(a.flags, b.flags, "case {case}");
            assert_eq!(
                a.paddle_table_distance.to_bits(),
                b.paddle_table_distance.to_bits(),
                "case {case}: {joints:?}"
            );
        }
        let fired = EDGE_CULLS.with(|count| count.get()) - before;
        assert!(fired > 100, "the bound fired {fired} times");
    }
}
