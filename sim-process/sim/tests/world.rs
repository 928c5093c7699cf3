//! World behaviour through the public API: determinism, command handling,
//! limits, disturbances, collisions.

use rally_contract::robot::{
    ACCELERATION_LIMITS, CONTROL_DT, JOINT_COUNT, POSITION_UPPER, VELOCITY_LIMITS,
};
use rally_sim::MotorConfig;
use rally_sim::command::fixed_pattern;
use rally_sim::config::PosePerturbation;
use rally_sim::kinematics::CENTRAL_POSE;
use rally_sim::{
    BallEvent, Disturbances, EpisodeRecord, InitialPose, SimConfig, Termination, World,
};

fn run_episode(world: &mut World, seed: u64) -> (Vec<[f32; 11]>, EpisodeRecord) {
    let mut observations = vec![world.reset(seed).unwrap().to_f32()];
    let mut step = 0;
    loop {
        let result = world.step(&fixed_pattern(step));
        observations.push(result.observation.to_f32());
        step += 1;
        if result.done {
            return (observations, world.record().clone());
        }
    }
}

fn disturbed_config() -> SimConfig {
    let mut config = SimConfig {
        disturbances: Disturbances {
            ball_noise: 0.01,
            max_ball_delay_steps: 4,
            max_robot_delay_steps: 3,
            max_action_delay_steps: 2,
        },
        ..SimConfig::default()
    };
    config.drag.enabled = true;
    config
}

#[test]
fn the_same_seed_gives_a_bit_identical_episode_and_different_seeds_differ() {
    for config in [SimConfig::default(), disturbed_config()] {
        let mut first = World::new(config.clone()).unwrap();
        let mut second = World::new(config).unwrap();
        let (observations_a, record_a) = run_episode(&mut first, 42);
        // A different episode in between must not leak into the next one.
        run_episode(&mut second, 7);
        let (observations_b, record_b) = run_episode(&mut second, 42);
        assert_eq!(record_a, record_b);
        let bits = |o: &Vec<[f32; 11]>| o.iter().flatten().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&observations_a), bits(&observations_b));
        let (observations_c, record_c) = run_episode(&mut second, 43);
        assert_ne!(record_a.throw, record_c.throw);
        assert_ne!(record_a.initial_joints, record_c.initial_joints);
        assert_ne!(bits(&observations_a), bits(&observations_c));
    }
}

fn central_still(motor: MotorConfig) -> SimConfig {
    SimConfig {
        initial_pose: InitialPose::Central,
        pose_perturbation: PosePerturbation {
            linear: 0.0,
            angular: 0.0,
        },
        time_limit_steps: 300,
        motor,
        ..SimConfig::default()
    }
}

#[test]
fn the_servo_reaches_a_clamped_command_within_the_acceleration_limit_and_stops_at_limits() {
    let mut world = World::new(central_still(MotorConfig::default())).unwrap();
    world.reset(3).unwrap();
    let command = [100.0; JOINT_COUNT];
    world.step(&command);
    let record = world.record();
    for joint in 0..JOINT_COUNT {
        // From rest, one step at the full acceleration limit (A dt is below every
        // velocity limit); the command is recorded clamped to the velocity limit.
        let velocity = record.joint_velocities[0][joint];
        let reached = ACCELERATION_LIMITS[joint] * CONTROL_DT;
        assert!(
            (velocity - reached).abs() < 1e-9,
            "joint {joint}: {velocity}"
        );
        assert_eq!(record.commands[0][joint], VELOCITY_LIMITS[joint]);
        let expected = CENTRAL_POSE[joint] + 0.5 * reached * CONTROL_DT;
        assert!((record.joint_positions[0][joint] - expected).abs() < 1e-9);
    }
    while !world.step(&command).done {}
    let record = world.record();
    let last = record.joint_positions.last().unwrap();
    for joint in 0..JOINT_COUNT {
        assert!(last[joint] <= POSITION_UPPER[joint]);
        for pair in record.joint_velocities.windows(2) {
            let acceleration = (pair[1][joint] - pair[0][joint]).abs() / CONTROL_DT;
            assert!(acceleration <= ACCELERATION_LIMITS[joint] * (1.0 + 1e-9));
        }
    }
    assert!(record.max_acceleration_ratio <= 1.0 + 1e-12);
    assert!(record.max_acceleration_ratio > 0.99);
    // J2 (index 3) runs into its upper limit within the episode, braked to rest on it.
    assert!((last[3] - POSITION_UPPER[3]).abs() < 1e-9, "{}", last[3]);
    assert!(record.joint_velocities.last().unwrap()[3].abs() < 1e-9);
}

#[test]
fn the_kinematic_model_realises_commands_at_once_and_clamps_positions() {
    let mut world = World::new(central_still(MotorConfig::kinematic())).unwrap();
    world.reset(3).unwrap();
    let command = [100.0; JOINT_COUNT];
    world.step(&command);
    let record = world.record();
    for joint in 0..JOINT_COUNT {
        let rate = record.joint_velocities[0][joint];
        assert!(
            (rate - VELOCITY_LIMITS[joint]).abs() < 1e-9,
            "joint {joint}: {rate}"
        );
        let expected = CENTRAL_POSE[joint] + VELOCITY_LIMITS[joint] * CONTROL_DT;
        let position = record.joint_positions[0][joint];
        assert!((position - expected.min(POSITION_UPPER[joint])).abs() < 1e-9);
    }
    // Unbounded acceleration: the first step's jump is 100x the velocity limit per second.
    assert!(world.record().max_acceleration_ratio > 10.0);
    while !world.step(&command).done {}
    let last = world.record().joint_positions.last().unwrap();
    for joint in 0..JOINT_COUNT {
        assert!(last[joint] <= POSITION_UPPER[joint]);
    }
    // J2 (index 3) runs into its upper limit within the episode and stays.
    assert_eq!(last[3], POSITION_UPPER[3]);
}

#[test]
fn a_non_finite_command_is_replaced_by_zero_velocity_and_flagged() {
    let mut world = World::new(SimConfig::default()).unwrap();
    world.reset(5).unwrap();
    let before = *world.joints();
    let mut command = [0.5; JOINT_COUNT];
    command[4] = f64::NAN;
    let result = world.step(&command);
    assert!(result.invalid_command);
    assert_eq!(*world.joints(), before);
    assert!(world.record().invalid_command);
    command[4] = f64::INFINITY;
    assert!(world.step(&command).invalid_command);
    assert!(result.observation.joints.iter().all(|v| v.is_finite()));
}

#[test]
fn observation_delays_and_noise_follow_the_episode_draw() {
    let config = SimConfig {
        disturbances: Disturbances {
            ball_noise: 0.005,
            max_ball_delay_steps: 5,
            max_robot_delay_steps: 5,
            max_action_delay_steps: 0,
        },
        ..SimConfig::default()
    };
    let mut world = World::new(config).unwrap();
    let mut drawn = std::collections::BTreeSet::new();
    for seed in 0..40 {
        let first = world.reset(seed).unwrap();
        let delays = world.record().delays;
        drawn.insert(delays.ball);
        let initial_ball = world.ball().position;
        let initial_joints = *world.joints();
        let mut observations = vec![first];
        for step in 0..20 {
            let result = world.step(&fixed_pattern(step));
            observations.push(result.observation);
            if result.done {
                break;
            }
        }
        let record = world.record();
        let mut noise_seen = false;
        for (k, observation) in observations.iter().enumerate() {
            let true_ball = if k > delays.ball {
                record.ball_positions[k - delays.ball - 1]
            } else {
                initial_ball
            };
            let true_joints = if k > delays.robot {
                record.joint_positions[k - delays.robot - 1]
            } else {
                initial_joints
            };
            assert_eq!(observation.joints, true_joints, "seed {seed} step {k}");
            for axis in 0..3 {
                let error = observation.ball[axis] - true_ball[axis];
                assert!(error.abs() <= 0.005, "seed {seed} step {k}: noise {error}");
                noise_seen |= error != 0.0;
            }
        }
        assert!(noise_seen);
    }
    assert!(drawn.len() > 3, "ball delays drawn: {drawn:?}");
}

#[test]
fn an_action_delay_applies_each_command_that_many_steps_later() {
    let config = SimConfig {
        disturbances: Disturbances {
            max_action_delay_steps: 6,
            ..Disturbances::default()
        },
        // The kinematic model realises each applied command exactly, so the delay can be
        // read off the realised velocities.
        motor: MotorConfig::kinematic(),
        ..SimConfig::default()
    };
    let mut world = World::new(config).unwrap();
    let seed = (0..100)
        .find(|seed| {
            world.reset(*seed).unwrap();
            world.record().delays.action >= 2
        })
        .unwrap();
    world.reset(seed).unwrap();
    let delay = world.record().delays.action;
    for step in 0..10 {
        world.step(&fixed_pattern(step));
    }
    let record = world.record();
    for step in 0..10 {
        let expected = if step >= delay {
            fixed_pattern(step - delay)
        } else {
            [0.0; JOINT_COUNT]
        };
        for (realised, commanded) in record.joint_velocities[step].iter().zip(expected) {
            assert!((realised - commanded).abs() < 1e-9);
        }
    }
}

#[test]
fn folding_the_arm_into_the_table_and_into_itself_is_flagged() {
    // Arm stretched down over the table end: links cross the table top.
    let mut down = CENTRAL_POSE;
    down[1] = -1.55;
    down[3] = 1.6;
    down[4] = 0.5;
    // Shoulder forward and elbow fully bent: the forearm comes back into
    // the base column (worked out by hand from the link lengths).
    let folded = [0.0, -1.85, 0.0, 1.9, 1.22, 0.0, 0.0, 0.0];
    let expectations = [
        (CENTRAL_POSE, false, false),
        (down, true, false),
        (folded, false, true),
    ];
    for (pose, table, self_collision) in expectations {
        let config = SimConfig {
            initial_pose: InitialPose::Joints(pose),
            pose_perturbation: PosePerturbation {
                linear: 0.0,
                angular: 0.0,
            },
            ..SimConfig::default()
        };
        let mut world = World::new(config).unwrap();
        world.reset(0).unwrap();
        let result = world.step(&[0.0; JOINT_COUNT]);
        assert_eq!(result.collisions.table, table, "{pose:?}");
        assert_eq!(result.collisions.self_collision, self_collision, "{pose:?}");
        let distance = world.record().paddle_table_distances[0];
        if table {
            assert!(world.record().table_collision);
        } else {
            assert!(distance > 0.0);
        }
    }
}

#[test]
fn an_episode_ends_at_the_time_limit_and_stepping_after_the_end_changes_nothing() {
    let config = SimConfig {
        time_limit_steps: 7,
        ..SimConfig::default()
    };
    let mut world = World::new(config).unwrap();
    world.reset(1).unwrap();
    for step in 0..7 {
        assert_eq!(world.step(&fixed_pattern(step)).done, step == 6);
    }
    assert_eq!(world.record().termination, Termination::TimeLimit);
    let record = world.record().clone();
    let after = world.step(&[1.0; JOINT_COUNT]);
    assert!(after.done && after.events.is_empty());
    assert_eq!(world.record(), &record);
}

#[test]
fn bad_configurations_are_refused_with_the_field_named() {
    let cases: Vec<(SimConfig, &str)> = vec![
        (
            SimConfig {
                gravity: f64::NAN,
                ..SimConfig::default()
            },
            "gravity",
        ),
        (
            SimConfig {
                table_restitution: 1.5,
                ..SimConfig::default()
            },
            "table_restitution",
        ),
        (
            SimConfig {
                time_limit_steps: 0,
                ..SimConfig::default()
            },
            "time_limit_steps",
        ),
        (
            SimConfig {
                throw_ranges: rally_sim::ThrowRanges {
                    x0: [-1e308, 1e308],
                    ..rally_sim::ThrowRanges::default()
                },
                ..SimConfig::default()
            },
            "throw_ranges.x0",
        ),
        (
            SimConfig {
                disturbances: Disturbances {
                    ball_noise: 1e300,
                    ..Disturbances::default()
                },
                ..SimConfig::default()
            },
            "ball_noise",
        ),
        (
            SimConfig {
                pose_perturbation: PosePerturbation {
                    linear: -0.1,
                    angular: 0.0,
                },
                ..SimConfig::default()
            },
            "pose_perturbation.linear",
        ),
        (
            SimConfig {
                distribution: rally_sim::BallDistribution::Range {
                    inner: 0.6,
                    outer: 0.2,
                },
                ..SimConfig::default()
            },
            "ball range (0.6, 0.2)",
        ),
        (
            SimConfig {
                time_limit_steps: usize::MAX,
                ..SimConfig::default()
            },
            "time_limit_steps",
        ),
        (
            SimConfig {
                disturbances: Disturbances {
                    max_ball_delay_steps: 99,
                    ..Disturbances::default()
                },
                ..SimConfig::default()
            },
            "max_ball_delay_steps",
        ),
        (
            SimConfig {
                drag: rally_sim::DragConfig {
                    substeps: 1_000_000,
                    ..rally_sim::DragConfig::default()
                },
                ..SimConfig::default()
            },
            "drag.substeps",
        ),
        (
            SimConfig {
                initial_pose: InitialPose::Joints([f64::NAN; 8]),
                ..SimConfig::default()
            },
            "initial_pose",
        ),
    ];
    for (config, field) in cases {
        let message = World::new(config).unwrap_err().to_string();
        assert!(message.contains(field), "{message}");
    }
}

#[test]
fn a_non_finite_ball_state_ends_the_episode_as_invalid() {
    let mut world = World::new(SimConfig::default()).unwrap();
    let throw = rally_sim::Throw {
        position: glam::DVec3::new(0.0, 1.4, f64::NAN),
        velocity: glam::DVec3::new(0.0, -5.0, 1.0),
        target: glam::DVec3::ZERO,
    };
    world.reset_with_throw(0, throw);
    let result = world.step(&[0.0; JOINT_COUNT]);
    assert!(result.done);
    assert_eq!(world.record().termination, Termination::InvalidBallState);
    assert!(!world.record().hit);
}

#[test]
fn reset_reports_ranges_that_admit_no_throw() {
    let mut config = SimConfig::default();
    // No throw from behind the far end reaches the robot's half this slowly.
    config.throw_ranges.vy = [-1.0, -0.5];
    let mut world = World::new(config).unwrap();
    let error = world.reset(0).unwrap_err();
    assert!(matches!(
        error,
        rally_sim::ThrowError::NoAcceptedThrow { .. }
    ));
    assert!(error.to_string().contains("no acceptable throw"), "{error}");
}

#[test]
fn fine_drag_substeps_give_the_same_episode_as_coarse_ones_up_to_integration_error() {
    let mut coarse = SimConfig::default();
    coarse.drag.enabled = true;
    let mut fine = coarse.clone();
    fine.drag.substeps = 100;
    let mut coarse_world = World::new(coarse).unwrap();
    let mut fine_world = World::new(fine).unwrap();
    for seed in 0..5 {
        let (_, a) = run_episode(&mut coarse_world, seed);
        let (_, b) = run_episode(&mut fine_world, seed);
        assert_ne!(b.termination, Termination::InvalidBallState);
        assert_eq!(a.termination, b.termination);
        assert_eq!(a.steps(), b.steps());
        // Up to the first robot contact the two differ by integration error only; a
        // contact is located to the contact search's tolerance (1e-5 m), which then
        // carries into the flight after it.
        let touched = |record: &EpisodeRecord, step: usize| {
            record.events[step].contains(BallEvent::Paddle)
                || record.events[step].contains(BallEvent::Arm)
        };
        let first_contact = (0..a.steps())
            .find(|&step| touched(&a, step) || touched(&b, step))
            .unwrap_or(a.steps());
        for (step, (p, q)) in a.ball_positions.iter().zip(&b.ball_positions).enumerate() {
            let gap = (*p - *q).length();
            let bound = if step < first_contact { 1e-6 } else { 1e-4 };
            assert!(gap < bound, "seed {seed} step {step}: {gap}");
        }
    }
}

#[test]
fn each_distribution_starts_from_its_pose_and_the_backhand_pose_mirrors_the_forehand() {
    use rally_sim::BallDistribution;
    use rally_sim::kinematics::{ArmPose, BACKHAND_POSE, FOREHAND_POSE};
    let cases = [
        (BallDistribution::Forehand, FOREHAND_POSE),
        (BallDistribution::Backhand, BACKHAND_POSE),
        (BallDistribution::Full, CENTRAL_POSE),
    ];
    for (distribution, pose) in cases {
        let mut world = World::new(SimConfig {
            distribution,
            pose_perturbation: PosePerturbation {
                linear: 0.0,
                angular: 0.0,
            },
            ..SimConfig::default()
        })
        .unwrap();
        world.reset(5).unwrap();
        assert_eq!(world.record().initial_joints, pose, "{distribution}");
    }
    // The mirror in the plane x = 0: the paddle's centre and normal have the opposite x.
    let (forehand, backhand) = (ArmPose::new(&FOREHAND_POSE), ArmPose::new(&BACKHAND_POSE));
    assert!(
        forehand.paddle_centre.x > 0.1,
        "the forehand pose reaches to +x"
    );
    let mirrored = forehand.paddle_centre * glam::DVec3::new(-1.0, 1.0, 1.0);
    assert!((backhand.paddle_centre - mirrored).length() < 1e-9);
    // A mirror turns the frame's handedness, so the mirrored face normal is the other face's:
    // the forehand pose shows the opponent (+y) one face, the backhand pose the other.
    let (normal_forehand, normal_backhand) = (forehand.paddle_normal(), backhand.paddle_normal());
    assert!(normal_forehand.y > 0.5 && normal_backhand.y < -0.5);
    let mirrored_normal = normal_forehand * glam::DVec3::new(-1.0, 1.0, 1.0);
    assert!((normal_backhand + mirrored_normal).length() < 1e-9);
}
