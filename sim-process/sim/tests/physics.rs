//! The ball's physics through the public World API: free flight, table
//! bounces, paddle contacts, no tunnelling, throws landing on target.

use glam::DVec3;
use rally_contract::robot::{CONTROL_DT, JOINT_COUNT, VELOCITY_LIMITS};
use rally_sim::config::PosePerturbation;
use rally_sim::kinematics::{ArmPose, CENTRAL_POSE};
use rally_sim::{BallDistribution, BallEvent, InitialPose, SimConfig, Termination, Throw, World};

const G: f64 = 9.81;
const R: f64 = 0.02;

fn still_config(pose: [f64; JOINT_COUNT]) -> SimConfig {
    SimConfig {
        initial_pose: InitialPose::Joints(pose),
        pose_perturbation: PosePerturbation {
            linear: 0.0,
            angular: 0.0,
        },
        ..SimConfig::default()
    }
}

fn throw(position: DVec3, velocity: DVec3) -> Throw {
    Throw {
        position,
        velocity,
        target: DVec3::ZERO,
    }
}

#[test]
fn free_flight_follows_the_parabola_within_a_millimetre() {
    let mut world = World::new(still_config(CENTRAL_POSE)).unwrap();
    let p0 = DVec3::new(-0.3, 1.5, 0.35);
    let v0 = DVec3::new(0.4, -4.0, 1.8);
    world.reset_with_throw(1, throw(p0, v0));
    let mut steps = 0;
    let mut worst: f64 = 0.0;
    loop {
        let result = world.step(&[0.0; JOINT_COUNT]);
        if !result.events.is_empty() {
            break;
        }
        steps += 1;
        let t = steps as f64 * CONTROL_DT;
        let expected = p0 + v0 * t + 0.5 * DVec3::new(0.0, 0.0, -G) * t * t;
        worst = worst.max((result.ball.position - expected).length());
    }
    assert!(
        steps >= 40,
        "the throw flew only {steps} steps before an event"
    );
    assert!(worst < 1e-3, "deviation from the parabola {worst} m");
}

/// Drops the ball straight down and measures the outgoing over incoming
/// normal speed from the step that contains the bounce.
fn measured_restitution(config: &SimConfig, drop_speed: f64) -> f64 {
    let mut world = World::new(config.clone()).unwrap();
    let p0 = DVec3::new(0.2, 0.8, 0.3);
    world.reset_with_throw(0, throw(p0, DVec3::new(0.0, 0.0, -drop_speed)));
    let fall = p0.z - R;
    let impact_time = (-drop_speed + (drop_speed * drop_speed + 2.0 * G * fall).sqrt()) / G;
    let incoming = drop_speed + G * impact_time;
    for step in 1..200 {
        let result = world.step(&[0.0; JOINT_COUNT]);
        if result.events.contains(BallEvent::TableOpponent) {
            let since_bounce = step as f64 * CONTROL_DT - impact_time;
            let outgoing = result.ball.velocity.z + G * since_bounce;
            return outgoing / incoming;
        }
    }
    panic!("no bounce");
}

#[test]
fn bounce_restitution_is_the_configured_value_at_several_speeds() {
    for restitution in [0.88, 0.6] {
        let config = SimConfig {
            table_restitution: restitution,
            ..still_config(CENTRAL_POSE)
        };
        for drop_speed in [0.0, 1.0, 3.0, 6.0, 9.0] {
            let measured = measured_restitution(&config, drop_speed);
            assert!(
                (measured / restitution - 1.0).abs() < 0.01,
                "restitution {measured} for {restitution} at {drop_speed} m/s"
            );
        }
    }
}

#[test]
fn an_oblique_bounce_scales_the_horizontal_velocity_by_the_tangential_factor() {
    let mut world = World::new(still_config(CENTRAL_POSE)).unwrap();
    world.reset_with_throw(
        0,
        throw(DVec3::new(0.0, 0.9, 0.3), DVec3::new(0.5, -1.0, 0.0)),
    );
    loop {
        let result = world.step(&[0.0; JOINT_COUNT]);
        if result.events.contains(BallEvent::TableOpponent) {
            let v = result.ball.velocity;
            assert!(
                (v.x - 0.5 * 0.72).abs() < 1e-12 && (v.y + 0.72).abs() < 1e-12,
                "{v}"
            );
            return;
        }
        assert!(!result.done);
    }
}

/// Central pose: the paddle face normal is world -x. Fires the ball along
/// +x at the paddle centre from 0.3 m and returns (ball velocity just
/// before contact, ball velocity at the end of the contact step, time from
/// contact to the end of that step).
fn shoot_at_face(
    config: SimConfig,
    paddle_rates: [f64; JOINT_COUNT],
    ball_velocity: DVec3,
) -> (DVec3, DVec3) {
    let pose = ArmPose::new(&CENTRAL_POSE);
    assert!((pose.paddle_normal() + DVec3::X).length() < 1e-12);
    let mut world = World::new(config).unwrap();
    // Start high by the gravity drop over the flight, so it meets the centre.
    let flight_time = 0.3 / (ball_velocity.x - paddle_rates[0]);
    let start = pose.paddle_centre + DVec3::new(-0.3, 0.0, 0.5 * G * flight_time * flight_time);
    world.reset_with_throw(0, throw(start, ball_velocity));
    for step in 1..30 {
        let before = world.ball();
        let result = world.step(&paddle_rates);
        if result.events.contains(BallEvent::Paddle) {
            assert_eq!(world.record().contact_step, Some(step));
            return (before.velocity, result.ball.velocity);
        }
    }
    panic!("the ball never touched the paddle");
}

#[test]
fn ball_against_a_still_paddle_reverses_and_scales_its_normal_velocity() {
    let config = still_config(CENTRAL_POSE);
    let (_, after) = shoot_at_face(config, [0.0; JOINT_COUNT], DVec3::new(6.0, 0.5, 0.0));
    // Normal (x): -0.78 * 6; tangential (y) kept; z only ever sees gravity.
    assert!((after.x + 0.78 * 6.0).abs() < 1e-9, "{after}");
    assert!((after.y - 0.5).abs() < 1e-9, "{after}");
}

#[test]
fn ball_against_a_moving_paddle_follows_the_relative_velocity_law() {
    // The kinematic model moves the paddle at the commanded speed from the first step,
    // which is what this test of the contact law needs.
    let config = SimConfig {
        paddle_tangential: 0.5,
        motor: rally_sim::MotorConfig::kinematic(),
        ..still_config(CENTRAL_POSE)
    };
    let paddle_speed = -1.5;
    let mut rates = [0.0; JOINT_COUNT];
    rates[0] = paddle_speed;
    let (_, after) = shoot_at_face(config, rates, DVec3::new(6.0, 0.8, 0.0));
    // Relative normal velocity 6 - (-1.5) = 7.5, reversed and scaled by
    // 0.78, then carried by the paddle; tangential (y) relative velocity
    // 0.8 halved.
    let expected_x = paddle_speed - 0.78 * (6.0 - paddle_speed);
    assert!(
        (after.x - expected_x).abs() < 1e-9,
        "{after} vs {expected_x}"
    );
    assert!((after.y - 0.4).abs() < 1e-9, "{after}");
}

/// Brute-force check of one step without a reported contact: sampled densely along the
/// step's exact joint motion, the ball must never overlap the robot (paddle or links).
fn overlaps_during_step(world: &World, before: rally_sim::BallState) -> Option<String> {
    const SAMPLES: usize = 4000;
    let motion = world.motion();
    (0..=SAMPLES).find_map(|sample| {
        let t = sample as f64 / SAMPLES as f64 * CONTROL_DT;
        let centre = before.position + before.velocity * t + 0.5 * DVec3::new(0.0, 0.0, -G) * t * t;
        let pose = ArmPose::new(&motion.positions_at(t));
        let (gap, part) = world.robot().gap(&pose, centre, R);
        (gap < 0.0).then(|| format!("{part:?} overlapped by {:.2e} m at t {t:.5}", -gap))
    })
}

/// Shoots `speed` m/s balls at `target` (from 0.45 m away along +x) while the robot runs
/// `rates` from rest, and checks every step without a contact for overlaps. Returns the
/// contacts by kind (paddle, arm).
fn shoot_through_sweeps(
    config: &SimConfig,
    rate_sets: &[[f64; JOINT_COUNT]],
    targets: &[DVec3],
    speed: f64,
) -> (usize, usize) {
    let (mut paddle, mut arm) = (0, 0);
    for (set, rates) in rate_sets.iter().enumerate() {
        for (index, target) in targets.iter().enumerate() {
            let mut world = World::new(config.clone()).unwrap();
            let start = *target + DVec3::new(-0.45, 0.0, 0.0);
            world.reset_with_throw(0, throw(start, DVec3::new(speed, 0.0, 0.0)));
            for _ in 0..12 {
                let before = world.ball();
                let result = world.step(rates);
                if result.events.contains(BallEvent::Paddle) {
                    paddle += 1;
                    break;
                }
                if result.events.contains(BallEvent::Arm) {
                    arm += 1;
                    break;
                }
                if let Some(overlap) = overlaps_during_step(&world, before) {
                    panic!("rate set {set}, target {index}: the ball passed through: {overlap}");
                }
                if result.done {
                    break;
                }
            }
        }
    }
    (paddle, arm)
}

fn full_speed_rate_sets() -> Vec<[f64; JOINT_COUNT]> {
    // The x axis alone into the ball, and every joint at its velocity limit in both
    // directions: the robot sweeps through the ball's path at its top speeds (several m/s
    // at the paddle's rim).
    let mut rate_sets = Vec::new();
    let mut x_only = [0.0; JOINT_COUNT];
    x_only[0] = -VELOCITY_LIMITS[0];
    rate_sets.push(x_only);
    for sign in [1.0, -1.0] {
        rate_sets.push(std::array::from_fn(|j| sign * VELOCITY_LIMITS[j]));
        rate_sets.push(std::array::from_fn(
            |j| if j % 2 == 0 { sign } else { -sign } * VELOCITY_LIMITS[j],
        ));
    }
    rate_sets
}

#[test]
fn a_nine_metre_per_second_ball_never_tunnels_through_a_paddle_at_full_speed() {
    let pose = ArmPose::new(&CENTRAL_POSE);
    let targets: Vec<DVec3> = [-0.06, -0.03, 0.0, 0.03, 0.06]
        .iter()
        .map(|offset| pose.paddle_centre + DVec3::new(0.0, 0.0, 0.012 + offset))
        .collect();
    // The kinematic model moves at the full velocity limits from the first step (the
    // fastest sweeps); the servo accelerates at its limits (curved joint paths).
    let kinematic = SimConfig {
        motor: rally_sim::MotorConfig::kinematic(),
        ..still_config(CENTRAL_POSE)
    };
    let (paddle, _) = shoot_through_sweeps(&kinematic, &full_speed_rate_sets(), &targets, 9.0);
    // The x-axis sweep meets every ball head on (closing at 11 m/s, 11 cm per step
    // against a 15 mm paddle).
    assert!(paddle >= 5, "only {paddle} contacts");
    let (paddle, arm) = shoot_through_sweeps(
        &still_config(CENTRAL_POSE),
        &full_speed_rate_sets(),
        &targets,
        9.0,
    );
    assert!(paddle + arm >= 5, "servo: only {paddle} + {arm} contacts");
}

#[test]
fn the_fastest_balls_never_tunnel_through_the_arms_links() {
    // Balls at 11 m/s (faster than any accepted throw: vy >= -8.5 m/s and a drop of under
    // 1.5 m) aimed at the middle and both ends of every link, the arm sweeping at full speed.
    let pose = ArmPose::new(&CENTRAL_POSE);
    let mut targets = Vec::new();
    let origins = pose.joint_origins;
    for (a, b) in [
        (origins[0], origins[1]),
        (origins[1], origins[2]),
        (origins[3], origins[4]),
        (origins[4], origins[5]),
    ] {
        for fraction in [0.1, 0.5, 0.9] {
            targets.push(a + (b - a) * fraction);
        }
    }
    let kinematic = SimConfig {
        motor: rally_sim::MotorConfig::kinematic(),
        ..still_config(CENTRAL_POSE)
    };
    let (_, arm) = shoot_through_sweeps(&kinematic, &full_speed_rate_sets(), &targets, 11.0);
    assert!(arm >= targets.len(), "only {arm} link contacts");
    let (paddle, arm) = shoot_through_sweeps(
        &still_config(CENTRAL_POSE),
        &full_speed_rate_sets(),
        &targets,
        11.0,
    );
    assert!(
        arm >= targets.len(),
        "servo: only {arm} link contacts ({paddle} paddle)"
    );
    // Without ball-arm contact (the first releases' robot) the same balls pass through.
    let ghost = SimConfig {
        ball_arm_contact: false,
        ..kinematic
    };
    let mut world = World::new(ghost).unwrap();
    let target = targets[4];
    world.reset_with_throw(
        0,
        throw(
            target + DVec3::new(-0.45, 0.0, 0.0),
            DVec3::new(11.0, 0.0, 0.0),
        ),
    );
    let mut touched = false;
    for _ in 0..10 {
        let result = world.step(&[0.0; JOINT_COUNT]);
        touched |= result.events.contains(BallEvent::Arm);
    }
    assert!(!touched && world.record().arm_contacts == 0);
}

#[test]
fn every_accepted_throw_lands_on_target_and_clears_the_net() {
    let distributions = [
        BallDistribution::Forehand,
        BallDistribution::Backhand,
        BallDistribution::Full,
        "range:0.3,0.7".parse().unwrap(),
    ];
    for distribution in distributions {
        // Robot far to the side so it cannot touch the incoming ball.
        let mut pose = CENTRAL_POSE;
        pose[1] = -2.1;
        pose[3] = -1.0;
        let config = SimConfig {
            distribution,
            ..still_config(pose)
        };
        let mut world = World::new(config).unwrap();
        for seed in 0..150 {
            world.reset(seed).unwrap();
            let throw = world.record().throw;
            while !world.step(&[0.0; JOINT_COUNT]).done {}
            let record = world.record();
            assert!(!record.hit, "seed {seed}: the still robot touched the ball");
            let bounce = record.incoming_bounce.expect("the throw lands");
            let error = (bounce - throw.target).length();
            assert!(
                error < 5e-3,
                "{distribution} seed {seed}: landed {error} m from target"
            );
            let first_event = record.events.iter().find_map(|events| events.first());
            assert_eq!(first_event, Some(BallEvent::TableRobot), "seed {seed}");
            // Height of the centre over the net line, from the recorded path.
            let t_net = -throw.position.y / throw.velocity.y;
            let z_net = throw.position.z + throw.velocity.z * t_net - 0.5 * G * t_net * t_net;
            assert!(
                z_net > 0.1525 + R,
                "seed {seed}: crossed the net at {z_net}"
            );
            let x = throw.target.x;
            match distribution {
                BallDistribution::Forehand => assert!((-0.2..=0.7).contains(&x)),
                BallDistribution::Backhand => assert!((-0.7..=0.2).contains(&x)),
                BallDistribution::Full => assert!((-0.7..=0.7).contains(&x)),
                BallDistribution::Range { inner, outer } => {
                    assert!((inner..=outer).contains(&x.abs()))
                }
            }
            assert!((-8.5..=-3.5).contains(&throw.velocity.y));
        }
    }
}

#[test]
fn with_drag_throws_still_land_on_target() {
    let mut pose = CENTRAL_POSE;
    pose[1] = -2.1;
    pose[3] = -1.0;
    let mut config = still_config(pose);
    config.drag.enabled = true;
    let mut world = World::new(config.clone()).unwrap();
    let mut vacuum = World::new(still_config(pose)).unwrap();
    for seed in 0..20 {
        world.reset(seed).unwrap();
        vacuum.reset(seed).unwrap();
        let throw = world.record().throw;
        // Drag slows the ball, so the solver throws it harder.
        let vacuum_throw = vacuum.record().throw;
        if throw.position == vacuum_throw.position && throw.target == vacuum_throw.target {
            assert!(throw.velocity.y < vacuum_throw.velocity.y);
        }
        while !world.step(&[0.0; JOINT_COUNT]).done {}
        let bounce = world.record().incoming_bounce.expect("lands");
        assert!((bounce - throw.target).length() < 5e-3, "seed {seed}");
    }
}

#[test]
fn a_returned_ball_that_lands_on_the_opponents_half_is_a_success() {
    // J1 = 90 degrees turns the face normal to -y; the +y face meets the ball.
    let mut pose = CENTRAL_POSE;
    pose[2] = std::f64::consts::FRAC_PI_2;
    let paddle = ArmPose::new(&pose);
    let mut world = World::new(still_config(pose)).unwrap();
    // Meets the paddle centre after 0.1 s, rising at 2 m/s.
    let vz0 = 2.0 + G * 0.1;
    let start = paddle.paddle_centre + DVec3::new(0.0, 0.6, -(vz0 * 0.1 - 0.5 * G * 0.01));
    world.reset_with_throw(0, throw(start, DVec3::new(0.0, -6.0, vz0)));
    while !world.step(&[0.0; JOINT_COUNT]).done {}
    let record = world.record();
    assert!(record.hit && record.success, "{:?}", record.termination);
    assert_eq!(record.termination, Termination::LandedAfterHit);
    assert_eq!(record.min_return_distance, Some(0.0));
    assert!(record.landing_point.unwrap().y > 0.0);
    assert!(record.contact_step.is_some());
}

#[test]
fn a_returned_ball_that_misses_records_how_close_it_came() {
    // The central pose's face points across the table: the ball leaves sideways.
    let paddle = ArmPose::new(&CENTRAL_POSE);
    let mut world = World::new(still_config(CENTRAL_POSE)).unwrap();
    let start = paddle.paddle_centre + DVec3::new(-0.4, 0.0, 0.5 * G * 0.01);
    world.reset_with_throw(0, throw(start, DVec3::new(4.0, 0.0, 0.0)));
    while !world.step(&[0.0; JOINT_COUNT]).done {}
    let record = world.record();
    assert!(record.hit && !record.success);
    let distance = record.min_return_distance.unwrap();
    assert!(distance > 0.1, "{distance}");
}

#[test]
fn a_volley_succeeds_by_the_papers_rule_but_is_not_a_legal_return() {
    // The returned-ball construction above meets the paddle before any bounce.
    let mut pose = CENTRAL_POSE;
    pose[2] = std::f64::consts::FRAC_PI_2;
    let paddle = ArmPose::new(&pose);
    let mut world = World::new(still_config(pose)).unwrap();
    let vz0 = 2.0 + G * 0.1;
    let start = paddle.paddle_centre + DVec3::new(0.0, 0.6, -(vz0 * 0.1 - 0.5 * G * 0.01));
    world.reset_with_throw(0, throw(start, DVec3::new(0.0, -6.0, vz0)));
    while !world.step(&[0.0; JOINT_COUNT]).done {}
    let record = world.record();
    assert!(record.hit && record.success);
    assert_eq!(record.rules.robot_bounces_before_hit, 0);
    assert!(!record.legal_success);
}

#[test]
fn a_ball_that_bounces_once_then_is_returned_to_the_opponents_half_is_a_legal_return() {
    let mut pose = CENTRAL_POSE;
    pose[2] = std::f64::consts::FRAC_PI_2;
    let paddle = ArmPose::new(&pose);
    let config = SimConfig {
        ball_arm_contact: false,
        ..still_config(pose)
    };
    let mut world = World::new(config.clone()).unwrap();
    // Bounce 0.7 m in front of the paddle (on the table: the paddle is 0.63 m behind the end
    // line), then rise into its centre.
    let bounce = DVec3::new(paddle.paddle_centre.x, paddle.paddle_centre.y + 0.7, R);
    let vy_in: f64 = -10.0;
    let vy_out = vy_in * config.table_tangential;
    let rise = 0.7 / -vy_out;
    let vz_out = (paddle.paddle_centre.z - R + 0.5 * G * rise * rise) / rise;
    let vz_in = -vz_out / config.table_restitution;
    let before = 0.2;
    let v0 = DVec3::new(0.0, vy_in, vz_in + G * before);
    let start = bounce - v0 * before + DVec3::new(0.0, 0.0, 0.5 * G * before * before);
    world.reset_with_throw(0, throw(start, v0));
    while !world.step(&[0.0; JOINT_COUNT]).done {}
    let record = world.record();
    let events: Vec<_> = record
        .events
        .iter()
        .filter(|e| !e.is_empty())
        .map(|e| e.name())
        .collect();
    assert_eq!(
        record.rules.robot_bounces_before_hit, 1,
        "{:?} {events:?} paddle {}",
        record.rules, paddle.paddle_centre
    );
    assert!(record.hit && record.success, "{:?}", record.termination);
    assert!(record.legal_success);
    assert_eq!(
        record.rules.first_event_after_hit,
        Some(BallEvent::TableOpponent)
    );
}
