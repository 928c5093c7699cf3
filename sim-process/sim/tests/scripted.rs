//! The world is playable: a scripted hitter that knows the physics (pose
//! IK plus the inverse of the paddle contact law) returns most full-table
//! throws to the opponent's half. A regression in the contact law, the
//! kinematics or the reach of the robot shows up as a collapse of this rate.

use glam::DVec3;
use rally_contract::robot::{CONTROL_DT, JOINT_COUNT, VELOCITY_LIMITS};
use rally_sim::collision::CollisionModel;
use rally_sim::kinematics::{
    ArmPose, FOREHAND_POSE, PADDLE_THICKNESS, joint_rates_for_paddle_twist, solve_paddle_pose,
};
use rally_sim::paddle::Paddle;
use rally_sim::{BallDistribution, SimConfig, Throw, World};

/// Where the scripted hitter aims on the opponent's half.
const AIM: DVec3 = DVec3::new(0.0, 0.9, 0.02);
/// How long before the hit the paddle moves at its hitting velocity.
const SWING: f64 = 0.04;

struct Plan {
    hit_time: f64,
    joints: [f64; JOINT_COUNT],
    rates: [f64; JOINT_COUNT],
}

/// The ball's state `t` seconds after the throw, through its first bounce.
fn predicted(config: &SimConfig, throw: &Throw, t: f64) -> (DVec3, DVec3) {
    let g = DVec3::new(0.0, 0.0, -config.gravity);
    let v = throw.velocity;
    let to_bounce = (v.z
        + (v.z * v.z + 2.0 * config.gravity * (throw.position.z - config.ball_radius)).sqrt())
        / config.gravity;
    if t <= to_bounce {
        return (throw.position + v * t + 0.5 * g * t * t, v + g * t);
    }
    let impact = v + g * to_bounce;
    let after = DVec3::new(
        impact.x * config.table_tangential,
        impact.y * config.table_tangential,
        -impact.z * config.table_restitution,
    );
    let s = t - to_bounce;
    (throw.target + after * s + 0.5 * g * s * s, after + g * s)
}

fn plan(config: &SimConfig, throw: &Throw, start: &[f64; JOINT_COUNT]) -> Option<Plan> {
    let collisions = CollisionModel::default();
    let paddle = Paddle::default();
    let e = config.paddle_restitution;
    let g = config.gravity;
    let mut backhand = FOREHAND_POSE;
    backhand[2] = -FOREHAND_POSE[2];
    backhand[0] = -0.3;
    let seeds = [*start, FOREHAND_POSE, backhand];
    for step in 20..120 {
        let hit_time = step as f64 * CONTROL_DT + 0.005;
        let (ball, incoming) = predicted(config, throw, hit_time);
        // Behind the end line, above the floor's reach of the paddle.
        if !(ball.y < -1.42 && ball.y > -1.9 && ball.z > 0.05) {
            continue;
        }
        for flight in [0.45, 0.55, 0.65, 0.75] {
            let outgoing = DVec3::new(
                (AIM.x - ball.x) / flight,
                (AIM.y - ball.y) / flight,
                (AIM.z - ball.z + 0.5 * g * flight * flight) / flight,
            );
            let at_net = -ball.y / outgoing.y;
            let net_height = ball.z + outgoing.z * at_net - 0.5 * g * at_net * at_net;
            if net_height < 0.1525 + 0.05 {
                continue;
            }
            // Outgoing minus incoming lies along the face normal; the
            // paddle's normal speed makes up the restitution loss.
            let normal = (outgoing - incoming).normalize();
            let normal_in = incoming.dot(normal);
            let paddle_speed = (outgoing.dot(normal) + e * normal_in) / (1.0 + e);
            let centre = ball - normal * (config.ball_radius + 0.5 * PADDLE_THICKNESS);
            let Some(joints) = solve_paddle_pose(centre, normal, &seeds, 1e-4) else {
                continue;
            };
            let Some(rates) =
                joint_rates_for_paddle_twist(&joints, normal * paddle_speed, DVec3::ZERO)
            else {
                continue;
            };
            let within_limits = (0..JOINT_COUNT).all(|j| rates[j].abs() <= VELOCITY_LIMITS[j]);
            let before: [f64; JOINT_COUNT] = std::array::from_fn(|j| joints[j] - rates[j] * SWING);
            let in_time = (0..JOINT_COUNT).all(|j| {
                (before[j] - start[j]).abs() <= 0.8 * VELOCITY_LIMITS[j] * (hit_time - SWING)
            });
            let clear = !collisions
                .check(&ArmPose::new(&joints), &paddle)
                .flags
                .table;
            if within_limits && in_time && clear {
                return Some(Plan {
                    hit_time,
                    joints,
                    rates,
                });
            }
        }
    }
    None
}

/// Command for the step starting at `now`: travel to the swing start, then
/// follow the swing through the hit.
fn command(plan: &Plan, now: f64, joints: &[f64; JOINT_COUNT]) -> [f64; JOINT_COUNT] {
    let next = now + CONTROL_DT;
    let swing_start = plan.hit_time - SWING;
    std::array::from_fn(|j| {
        let wanted = if next >= swing_start {
            plan.joints[j] + plan.rates[j] * (next - plan.hit_time)
        } else {
            let at_swing = plan.joints[j] - plan.rates[j] * SWING;
            joints[j] + (at_swing - joints[j]) * CONTROL_DT / (swing_start - now)
        };
        (wanted - joints[j]) / CONTROL_DT
    })
}

/// (hits, returns) of the scripted hitter over `episodes` throws.
fn scripted_returns(config: &SimConfig, episodes: usize) -> (usize, usize, usize) {
    let mut world = World::new(config.clone()).unwrap();
    let (mut planned, mut hits, mut successes) = (0, 0, 0);
    for seed in 0..episodes as u64 {
        world.reset(seed).unwrap();
        let throw = world.record().throw;
        let Some(plan) = plan(config, &throw, world.joints()) else {
            continue;
        };
        planned += 1;
        let mut step = 0;
        loop {
            let joints = *world.joints();
            let rates = command(&plan, step as f64 * CONTROL_DT, &joints);
            step += 1;
            if world.step(&rates).done {
                break;
            }
        }
        hits += world.record().hit as usize;
        successes += world.record().success as usize;
    }
    (planned, hits, successes)
}

/// The plan assumes commands are realised at once (the kinematic model). The servo lags a
/// changed command by up to |dv| / A, so the same script still meets nearly every ball but
/// with a paddle velocity short of the planned one: it must hit most throws and return a
/// good share.
#[test]
fn the_scripted_hitter_meets_most_throws_through_the_servo() {
    for distribution in [BallDistribution::Full, BallDistribution::Forehand] {
        let config = SimConfig {
            distribution,
            ..SimConfig::default()
        };
        let episodes = 100;
        let (planned, hits, successes) = scripted_returns(&config, episodes);
        eprintln!(
            "scripted hitter through the servo, {distribution}: planned {planned}, hit {hits}, returned {successes} of {episodes}"
        );
        assert!(
            hits * 10 >= episodes * 8,
            "{distribution}: hit only {hits} of {episodes}"
        );
        assert!(
            successes * 10 >= episodes * 3,
            "{distribution}: returned only {successes}"
        );
    }
}

#[test]
fn a_scripted_hitter_returns_most_throws() {
    for distribution in [BallDistribution::Full, BallDistribution::Forehand] {
        let config = SimConfig {
            distribution,
            motor: rally_sim::MotorConfig::kinematic(),
            ..SimConfig::default()
        };
        let mut world = World::new(config.clone()).unwrap();
        let episodes: usize = 100;
        let (mut planned, mut hits, mut successes) = (0, 0, 0);
        for seed in 0..episodes as u64 {
            world.reset(seed).unwrap();
            let throw = world.record().throw;
            let Some(plan) = plan(&config, &throw, world.joints()) else {
                continue;
            };
            planned += 1;
            let mut step = 0;
            loop {
                let joints = *world.joints();
                let rates = command(&plan, step as f64 * CONTROL_DT, &joints);
                step += 1;
                if world.step(&rates).done {
                    break;
                }
            }
            hits += world.record().hit as usize;
            successes += world.record().success as usize;
        }
        eprintln!(
            "scripted hitter, {distribution}: planned {planned}, hit {hits}, returned {successes} of {episodes}"
        );
        assert!(
            successes * 2 > episodes,
            "{distribution}: returned only {successes} of {episodes}"
        );
    }
}
