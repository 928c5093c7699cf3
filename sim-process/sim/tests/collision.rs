//! The closed-form collision checks against parry's answers: segment
//! distances, segment-table distances, and the whole per-step check
//! (flags and paddle-table distance) against the parry-only reference on
//! many random arm poses, most of them near the table or folded.

use glam::DVec3;
use rally_contract::robot::{JOINT_COUNT, POSITION_LOWER, POSITION_UPPER};
use rally_sim::collision::{
    CollisionModel, PADDLE_TABLE_DISTANCE_CAP, segment_segment_distance, segment_table_distance,
};
use rally_sim::kinematics::{ArmPose, CENTRAL_POSE, PADDLE_RADIUS, PADDLE_THICKNESS};
use rally_sim::paddle::Paddle;
use rally_sim::table::{
    TABLE_HALF_LENGTH, TABLE_HALF_WIDTH, TABLE_THICKNESS, distance_to_table_box,
};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d_f64::parry::math::Pose;
use rapier3d_f64::parry::query;
use rapier3d_f64::parry::shape::{Cuboid, Segment};

const TOLERANCE: f64 = 1e-9;
/// How far above the exact paddle-table distance parry's GJK on the
/// cylinder may stop without the test asking for an independent check.
const PARRY_TOLERANCE: f64 = 1e-8;

fn random_point(rng: &mut ChaCha8Rng, low: DVec3, high: DVec3) -> DVec3 {
    DVec3::new(
        rng.random_range(low.x..high.x),
        rng.random_range(low.y..high.y),
        rng.random_range(low.z..high.z),
    )
}

fn parry_distance(
    a: &dyn rapier3d_f64::parry::shape::Shape,
    pa: &Pose,
    b: &dyn rapier3d_f64::parry::shape::Shape,
    pb: &Pose,
) -> f64 {
    query::distance(pa, a, pb, b).unwrap().distance
}

#[test]
fn segment_segment_distance_matches_parry() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let (low, high) = (DVec3::splat(-0.5), DVec3::splat(0.5));
    for case in 0..20_000 {
        let p1 = random_point(&mut rng, low, high);
        let q1 = random_point(&mut rng, low, high);
        let p2 = random_point(&mut rng, low, high);
        let mut q2 = random_point(&mut rng, low, high);
        // Some parallel, some degenerate (point) segments.
        match case % 10 {
            0 => q2 = p2 + (q1 - p1) * rng.random_range(-1.5..1.5),
            1 => q2 = p2,
            _ => {}
        }
        let ours = segment_segment_distance(p1, q1, p2, q2);
        let theirs = parry_distance(
            &Segment::new(p1, q1),
            &Pose::IDENTITY,
            &Segment::new(p2, q2),
            &Pose::IDENTITY,
        );
        assert!(
            (ours - theirs).abs() <= TOLERANCE,
            "case {case}: {ours} vs parry {theirs}"
        );
    }
}

#[test]
fn segment_table_distance_matches_parry() {
    let table = Cuboid::new(DVec3::new(
        TABLE_HALF_WIDTH,
        TABLE_HALF_LENGTH,
        0.5 * TABLE_THICKNESS,
    ));
    let table_pose = Pose::from_translation(DVec3::new(0.0, 0.0, -0.5 * TABLE_THICKNESS));
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    // Around the robot's end of the table and its corners, where the arm is.
    let low = DVec3::new(-1.2, -2.0, -0.4);
    let high = DVec3::new(1.2, -0.8, 0.6);
    let mut touching = 0;
    for case in 0..20_000 {
        let a = random_point(&mut rng, low, high);
        let b = if case % 2 == 0 {
            a + random_point(&mut rng, DVec3::splat(-0.35), DVec3::splat(0.35))
        } else {
            random_point(&mut rng, low, high)
        };
        let ours = segment_table_distance(a, b);
        let theirs = parry_distance(&Segment::new(a, b), &Pose::IDENTITY, &table, &table_pose);
        assert!(
            (ours - theirs).abs() <= TOLERANCE,
            "case {case}: {a} {b}: {ours} vs parry {theirs}"
        );
        touching += (ours == 0.0) as usize;
    }
    assert!(touching > 1000, "{touching}");
}

/// Poses spread over the whole joint range, and poses near the table and
/// folded (around the central pose, the arm leaning over the table end).
fn random_pose(rng: &mut ChaCha8Rng, case: usize) -> [f64; JOINT_COUNT] {
    let mut joints: [f64; JOINT_COUNT] =
        std::array::from_fn(|j| rng.random_range(POSITION_LOWER[j]..POSITION_UPPER[j]));
    if case.is_multiple_of(2) {
        let mut near = CENTRAL_POSE;
        near[1] = rng.random_range(-1.75..-1.55);
        near[3] = rng.random_range(0.6..1.9);
        near[4] = rng.random_range(-0.3..1.2);
        for j in [0, 2, 5, 6, 7] {
            near[j] += rng.random_range(-1.2..1.2);
        }
        joints = std::array::from_fn(|j| near[j].clamp(POSITION_LOWER[j], POSITION_UPPER[j]));
    }
    joints
}

/// Distance from the paddle's two rims to the table box, by dense
/// sampling (200,000 points per rim; sampling error below 1e-10 m).
fn sampled_rim_distance(pose: &ArmPose) -> f64 {
    let rotation = pose.flange_rotation;
    let (u, normal, v) = (rotation.x_axis, rotation.y_axis, rotation.z_axis);
    let half = 0.5 * PADDLE_THICKNESS;
    let mut best = f64::INFINITY;
    for side in [-half, half] {
        for k in 0..200_000 {
            let angle = std::f64::consts::TAU * k as f64 / 200_000.0;
            let point = pose.paddle_centre
                + side * normal
                + PADDLE_RADIUS * (angle.cos() * u + angle.sin() * v);
            best = best.min(distance_to_table_box(point));
        }
    }
    best
}

#[test]
fn the_closed_form_check_gives_parrys_flags_and_paddle_table_distance() {
    let model = CollisionModel::default();
    let paddle = Paddle::default();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let (mut table, mut self_collision, mut within_cap) = (0, 0, 0);
    let (mut largest_below, mut refined) = (0.0f64, 0);
    for case in 0..100_000 {
        let joints = random_pose(&mut rng, case);
        let pose = ArmPose::new(&joints);
        let ours = model.check(&pose, &paddle);
        let reference = model.check_reference(&pose, &paddle);
        assert_eq!(ours.flags, reference.flags, "case {case}: {joints:?}");
        let difference = ours.paddle_table_distance - reference.paddle_table_distance;
        // The closed form is never above parry's answer (a distance between
        // two witness points) ...
        assert!(
            difference <= 1e-12,
            "case {case}: {joints:?}: {} vs parry {}",
            ours.paddle_table_distance,
            reference.paddle_table_distance
        );
        if difference < -PARRY_TOLERANCE {
            // ... and where it is more than 1e-8 below (up to ~5e-6 seen),
            // parry's GJK stopped early on the curved cylinder: dense
            // sampling of the rims reaches the closed form's value.
            let sampled = sampled_rim_distance(&pose);
            assert!(
                (ours.paddle_table_distance - sampled).abs() <= TOLERANCE,
                "case {case}: {joints:?}: {} vs sampled {sampled} (parry {})",
                ours.paddle_table_distance,
                reference.paddle_table_distance
            );
            refined += 1;
        }
        largest_below = largest_below.max(-difference);
        table += ours.flags.table as usize;
        self_collision += ours.flags.self_collision as usize;
        within_cap += (ours.paddle_table_distance < PADDLE_TABLE_DISTANCE_CAP) as usize;
    }
    eprintln!(
        "largest amount parry is above: {largest_below:e} m ({refined} cases above 1e-8, all matched by rim sampling); \
         table {table}, self {self_collision}, within cap {within_cap} of 100000"
    );
    // The sample exercises every outcome often.
    assert!(table > 5_000, "{table}");
    assert!(self_collision > 5_000, "{self_collision}");
    assert!(within_cap > 20_000, "{within_cap}");
}

/// The ball-robot gap of the contact search (paddle cylinder and link capsules) against
/// parry's exact distances on random poses, with balls near every part.
#[test]
fn the_ball_robot_gap_matches_parrys_distances_to_every_part() {
    use rally_sim::collision::{LINK_NAMES, link_capsules};
    use rally_sim::contact::{RobotPart, RobotShape};
    use rapier3d_f64::parry::shape::{Ball, Capsule, Cylinder};
    let robot = RobotShape::new(true);
    let radius = 0.02;
    let ball = Ball::new(radius);
    let cylinder = Cylinder::new(0.5 * PADDLE_THICKNESS, PADDLE_RADIUS);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut per_part = [0usize; LINK_NAMES.len() + 1];
    for case in 0..20_000 {
        let joints = random_pose(&mut rng, case);
        let pose = ArmPose::new(&joints);
        let capsules = link_capsules(&pose);
        // A ball within 15 cm of a random part's reference point.
        let anchor = match case % 6 {
            5 => pose.paddle_centre,
            link => {
                let (a, b, _) = capsules[link];
                a + (b - a) * rng.random_range(0.0..1.0)
            }
        };
        let offset = DVec3::new(
            rng.random_range(-0.15..0.15),
            rng.random_range(-0.15..0.15),
            rng.random_range(-0.15..0.15),
        );
        let centre = anchor + offset;
        let ball_pose = Pose::from_translation(centre);
        let mut parry_best = (f64::INFINITY, usize::MAX);
        for (link, (a, b, r)) in capsules.iter().enumerate() {
            let capsule = Capsule::new(*a, *b, *r);
            let distance = parry_distance(&capsule, &Pose::IDENTITY, &ball, &ball_pose);
            if distance < parry_best.0 {
                parry_best = (distance, link);
            }
        }
        let paddle_pose = Pose::from_parts(
            pose.paddle_centre,
            rapier3d_f64::parry::math::Rot3::from_mat3(&pose.flange_rotation),
        );
        let paddle = parry_distance(&cylinder, &paddle_pose, &ball, &ball_pose);
        if paddle < parry_best.0 {
            parry_best = (paddle, LINK_NAMES.len());
        }
        let (gap, part) = robot.gap(&pose, centre, radius);
        // parry reports 0 for overlapping shapes; the search's gap goes negative.
        assert!(
            (gap.max(0.0) - parry_best.0).abs() < 1e-7,
            "case {case}: gap {gap} vs parry {parry_best:?}"
        );
        if parry_best.0 > 1e-6 {
            let index = match part {
                RobotPart::Link(link) => link,
                RobotPart::Paddle { .. } => LINK_NAMES.len(),
            };
            let second = if index == parry_best.1 { 0.0 } else { 1.0 };
            assert!(
                second == 0.0 || (gap - parry_best.0).abs() < 1e-7,
                "case {case}: part"
            );
            per_part[index] += 1;
        }
    }
    assert!(per_part.iter().all(|&count| count > 100), "{per_part:?}");
}
