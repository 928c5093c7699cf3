//! The chosen mount, axis travel, limits and paddle let the paddle centre
//! reach every throw of the full-table distribution: for each sampled
//! throw, some point of the ball's path after its bounce is reached by a
//! configuration that (a) puts the paddle centre on it (numeric IK within
//! the joint limits), (b) does not touch the table, and (c) every joint can
//! get to from the initial pose before the ball does, under the velocity
//! and acceleration limits.

use glam::DVec3;
use rally_contract::robot::{ACCELERATION_LIMITS, CONTROL_DT, JOINT_COUNT, VELOCITY_LIMITS};
use rally_sim::collision::CollisionModel;
use rally_sim::config::PosePerturbation;
use rally_sim::kinematics::{ArmPose, CENTRAL_POSE, FOREHAND_POSE, solve_paddle_position};
use rally_sim::paddle::Paddle;
use rally_sim::{BallDistribution, BallEvent, InitialPose, SimConfig, World};

/// Farthest a joint can move from rest in `time` under its limits.
fn travel(joint: usize, time: f64) -> f64 {
    let (v, a) = (VELOCITY_LIMITS[joint], ACCELERATION_LIMITS[joint]);
    if time <= v / a {
        0.5 * a * time * time
    } else {
        v * time - 0.5 * v * v / a
    }
}

fn reachable_in_time(from: &[f64; JOINT_COUNT], to: &[f64; JOINT_COUNT], time: f64) -> bool {
    (0..JOINT_COUNT).all(|joint| (to[joint] - from[joint]).abs() <= travel(joint, time))
}

#[test]
fn the_paddle_reaches_every_full_table_throw_after_its_bounce() {
    // Robot out of the ball's way, so the recorded path is the free one.
    let mut parked = CENTRAL_POSE;
    parked[1] = -2.1;
    parked[3] = -1.0;
    let config = SimConfig {
        distribution: BallDistribution::Full,
        initial_pose: InitialPose::Joints(parked),
        pose_perturbation: PosePerturbation {
            linear: 0.0,
            angular: 0.0,
        },
        ..SimConfig::default()
    };
    let mut world = World::new(config).unwrap();
    let collisions = CollisionModel::default();
    let paddle = Paddle::default();
    let mut backhand = FOREHAND_POSE;
    backhand[2] = -FOREHAND_POSE[2];
    let throws = 300;
    for seed in 0..throws {
        world.reset(seed).unwrap();
        while !world.step(&[0.0; JOINT_COUNT]).done {}
        let record = world.record();
        let bounce_step = record
            .events
            .iter()
            .position(|events| events.contains(BallEvent::TableRobot))
            .expect("every throw lands on the robot's half");
        let path: Vec<(f64, DVec3)> = record.ball_positions[bounce_step + 1..]
            .iter()
            .enumerate()
            .map(|(k, p)| ((bounce_step + 2 + k) as f64 * CONTROL_DT, *p))
            .filter(|(_, p)| p.z > 0.03 && p.y > -2.3)
            .collect();
        // The initial pose this episode would start from, and the nearest
        // standard poses as IK seeds.
        let initial = CENTRAL_POSE;
        let reached = path.iter().any(|&(time, point)| {
            let mut seeds = [CENTRAL_POSE, FOREHAND_POSE, backhand];
            for seed in &mut seeds {
                seed[0] = point.x.clamp(-0.8, 0.8);
            }
            let Some(joints) = solve_paddle_position(point, &seeds, 5e-3) else {
                return false;
            };
            let report = collisions.check(&ArmPose::new(&joints), &paddle);
            !report.flags.table
                && !report.flags.self_collision
                && reachable_in_time(&initial, &joints, time)
        });
        assert!(
            reached,
            "seed {seed}: throw {:?} lands at {:?}; no point of its path after the bounce is reachable in time",
            record.throw.position, record.incoming_bounce
        );
    }
}
