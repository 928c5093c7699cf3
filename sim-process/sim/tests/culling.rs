//! The culls are exact: a world with them and one without give bit-identical
//! episodes (every step result and the whole record), under random commands
//! and under commands that chase the ball or press the paddle toward the
//! table, where the skipped queries would otherwise run.

use glam::DVec3;
use rally_contract::robot::{JOINT_COUNT, POSITION_LOWER, POSITION_UPPER, VELOCITY_LIMITS};
use rally_sim::collision::CollisionModel;
use rally_sim::kinematics::{ArmPose, joint_rates_for_paddle_twist};
use rally_sim::paddle::Paddle;
use rally_sim::{BallDistribution, SimConfig, World};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[derive(Clone, Copy, Debug)]
enum Driver {
    /// Uniform random velocities within the limits.
    Random,
    /// Resolved-rate motion of the paddle centre toward the ball, plus noise.
    Chase,
    /// Toward a point just above the table's end edge, plus noise.
    Edge,
}

fn command(
    driver: Driver,
    world: &World,
    rng: &mut ChaCha8Rng,
    target_offset: DVec3,
) -> [f64; JOINT_COUNT] {
    let noise: [f64; JOINT_COUNT] =
        std::array::from_fn(|j| rng.random_range(-1.0..=1.0) * VELOCITY_LIMITS[j]);
    let target = match driver {
        Driver::Random => return noise,
        Driver::Chase => world.ball().position + target_offset,
        Driver::Edge => DVec3::new(0.0, -1.37, 0.03) + target_offset,
    };
    let pose = ArmPose::new(world.joints());
    let linear = 8.0 * (target - pose.paddle_centre);
    let rates = joint_rates_for_paddle_twist(world.joints(), linear, DVec3::ZERO)
        .unwrap_or([0.0; JOINT_COUNT]);
    std::array::from_fn(|j| rates[j] + 0.3 * noise[j])
}

/// Every step result and the final record, in a form that tells -0.0 from
/// 0.0 and keeps every f64 bit (Debug prints shortest round-trip values).
fn episode(world: &mut World, seed: u64, driver: Driver) -> Vec<String> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
    let target_offset = DVec3::new(
        rng.random_range(-0.1..=0.1),
        rng.random_range(-0.1..=0.1),
        rng.random_range(-0.05..=0.1),
    );
    let mut trace = vec![format!("{:?}", world.reset(seed).unwrap())];
    loop {
        let command = command(driver, world, &mut rng, target_offset);
        let result = world.step(&command);
        trace.push(format!("{result:?}"));
        if result.done {
            trace.push(format!("{:?}", world.record()));
            return trace;
        }
    }
}

#[test]
fn culled_and_unculled_worlds_give_bit_identical_episodes() {
    let mut config = SimConfig {
        distribution: BallDistribution::Forehand,
        ..SimConfig::default()
    };
    let mut drag = config.clone();
    drag.drag.enabled = true;
    config.time_limit_steps = 300;
    let (mut hits, mut near_table, mut steps) = (0, 0, 0);
    for config in [config, drag] {
        let mut culled = World::new(config.clone()).unwrap();
        let mut reference = World::new(config).unwrap();
        reference.set_culling(false);
        for seed in 0..300u64 {
            let driver = [Driver::Random, Driver::Chase, Driver::Edge][seed as usize % 3];
            let a = episode(&mut culled, seed, driver);
            let b = episode(&mut reference, seed, driver);
            assert_eq!(a.len(), b.len(), "seed {seed} {driver:?}: episode lengths");
            for (step, (a, b)) in a.iter().zip(&b).enumerate() {
                assert_eq!(a, b, "seed {seed} {driver:?}, entry {step}");
            }
            let record = culled.record();
            hits += record.hit as usize;
            steps += record.steps();
            near_table += record
                .paddle_table_distances
                .iter()
                .filter(|&&d| d < 0.25)
                .count();
        }
    }
    // The workload reaches the cases the culls are about.
    assert!(hits > 20, "only {hits} hits");
    assert!(
        near_table > steps / 10,
        "{near_table} of {steps} steps near the table"
    );
}

/// A lower `paddle_table_distance_cap` saturates the distances there and changes nothing
/// else: every recorded distance is the default world's, capped, bit for bit, and the
/// episodes are otherwise the same, with and without the culls.
#[test]
fn a_lower_distance_cap_only_saturates_the_distances() {
    let cap = 0.05;
    let exact_config = SimConfig {
        distribution: BallDistribution::Forehand,
        ..SimConfig::default()
    };
    let capped_config = SimConfig {
        paddle_table_distance_cap: cap,
        ..exact_config.clone()
    };
    let mut exact = World::new(exact_config).unwrap();
    let (mut below, mut saturated) = (0, 0);
    for culling in [true, false] {
        let mut capped = World::new(capped_config.clone()).unwrap();
        capped.set_culling(culling);
        for seed in 0..150u64 {
            let driver = [Driver::Random, Driver::Chase, Driver::Edge][seed as usize % 3];
            episode(&mut exact, seed, driver);
            episode(&mut capped, seed, driver);
            let (e, c) = (exact.record(), capped.record());
            assert_eq!(e.joint_positions, c.joint_positions, "seed {seed}");
            assert_eq!(e.ball_positions, c.ball_positions, "seed {seed}");
            assert_eq!(e.collisions, c.collisions, "seed {seed}");
            assert_eq!((e.hit, e.success), (c.hit, c.success), "seed {seed}");
            assert_eq!(
                e.paddle_table_distances.len(),
                c.paddle_table_distances.len()
            );
            for (d, s) in e
                .paddle_table_distances
                .iter()
                .zip(&c.paddle_table_distances)
            {
                assert_eq!(d.min(cap).to_bits(), s.to_bits(), "seed {seed}: {d} vs {s}");
                below += usize::from(*d < cap);
                saturated += usize::from(*d >= cap && *d < 0.25);
            }
            assert_eq!(
                c.min_paddle_table_distance.to_bits(),
                e.min_paddle_table_distance.min(cap).to_bits()
            );
        }
    }
    assert!(
        below > 100 && saturated > 100,
        "{below} below, {saturated} saturated"
    );
    let bad = SimConfig {
        paddle_table_distance_cap: 0.0,
        ..SimConfig::default()
    };
    let error = World::new(bad).err().unwrap().to_string();
    assert!(error.contains("paddle_table_distance_cap"), "{error}");
}

/// Strokes into self-contact, where the shipped policy's forehands spend most steps (the
/// forearm within centimetres of the base column, the pairs' bounding spheres overlapping):
/// each episode drives the joints toward a pose where the arm touches itself, sweeping
/// through near misses and contacts, and both worlds must agree bit for bit.
#[test]
fn strokes_into_self_contact_give_bit_identical_episodes() {
    let config = SimConfig {
        distribution: BallDistribution::Forehand,
        time_limit_steps: 150,
        ..SimConfig::default()
    };
    let mut culled = World::new(config.clone()).unwrap();
    let mut reference = World::new(config).unwrap();
    reference.set_culling(false);
    let model = CollisionModel::without_culling();
    let paddle = Paddle::default();
    let (mut contact_steps, mut free_steps) = (0, 0);
    for seed in 0..200u64 {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xf01d);
        let target: [f64; JOINT_COUNT] = loop {
            let joints: [f64; JOINT_COUNT] =
                std::array::from_fn(|j| rng.random_range(POSITION_LOWER[j]..=POSITION_UPPER[j]));
            if model
                .check(&ArmPose::new(&joints), &paddle)
                .flags
                .self_collision
            {
                break joints;
            }
        };
        let gain = rng.random_range(2.0..=8.0);
        let mut traces = [Vec::new(), Vec::new()];
        for (world, trace) in [&mut culled, &mut reference].into_iter().zip(&mut traces) {
            let mut rng = rng.clone();
            trace.push(format!("{:?}", world.reset(seed).unwrap()));
            loop {
                let joints = *world.joints();
                let command: [f64; JOINT_COUNT] = std::array::from_fn(|j| {
                    gain * (target[j] - joints[j])
                        + 0.3 * rng.random_range(-1.0..=1.0) * VELOCITY_LIMITS[j]
                });
                let result = world.step(&command);
                trace.push(format!("{result:?}"));
                if result.done {
                    trace.push(format!("{:?}", world.record()));
                    break;
                }
            }
        }
        assert_eq!(traces[0].len(), traces[1].len(), "seed {seed}");
        for (step, (a, b)) in traces[0].iter().zip(&traces[1]).enumerate() {
            assert_eq!(a, b, "seed {seed}, entry {step}");
        }
        for flags in &culled.record().collisions {
            contact_steps += usize::from(flags.self_collision);
            free_steps += usize::from(!flags.self_collision);
        }
    }
    // The strokes reach contact and spend time out of it too.
    assert!(
        contact_steps > 2_000 && free_steps > 2_000,
        "{contact_steps} steps in self-contact, {free_steps} free"
    );
}
