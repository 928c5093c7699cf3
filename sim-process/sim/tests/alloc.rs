//! `World::reset` and `World::step` allocate nothing: a counting global
//! allocator around whole episodes, with every disturbance and drag on.

use rally_sim::command::fixed_pattern;
use rally_sim::kinematics::CENTRAL_POSE;
use rally_sim::{Disturbances, InitialPose, SimConfig, World};

/// Allocations made by this thread while running `work`.
fn allocations_during<T>(work: impl FnOnce() -> T) -> (T, usize) {
    let (result, counts) = rally_test_kit::during(work);
    (result, counts.allocations as usize)
}

#[global_allocator]
static GLOBAL: rally_test_kit::CountingAllocator = rally_test_kit::CountingAllocator;

fn episodes(world: &mut World, seeds: std::ops::Range<u64>) -> (usize, usize, usize) {
    let (mut steps, mut hits, mut collisions) = (0, 0, 0);
    for seed in seeds {
        world.reset(seed).unwrap();
        let mut step = 0;
        while !world.step(&fixed_pattern(step)).done {
            step += 1;
        }
        steps += step + 1;
        let record = world.record();
        hits += record.hit as usize;
        collisions += (record.table_collision || record.self_collision) as usize;
    }
    (steps, hits, collisions)
}

#[test]
fn reset_and_step_allocate_nothing() {
    let plain = SimConfig::default();
    let mut disturbed = SimConfig {
        disturbances: Disturbances {
            ball_noise: 0.01,
            max_ball_delay_steps: 5,
            max_robot_delay_steps: 5,
            max_action_delay_steps: 3,
        },
        ..SimConfig::default()
    };
    disturbed.drag.enabled = true;
    // The counter itself must see allocations, or a zero proves nothing.
    let (_, boxed) = allocations_during(|| std::hint::black_box(Box::new(1u64)));
    assert!(boxed >= 1);
    // Starting folded into itself and into the table puts parry's
    // intersection and distance queries inside the counted region too.
    let folded = SimConfig {
        initial_pose: InitialPose::Joints([0.0, -1.55, 0.0, 1.9, 1.22, 0.0, 0.0, 0.0]),
        ..SimConfig::default()
    };
    let mut low = CENTRAL_POSE;
    low[1] = -1.55;
    low[3] = 1.6;
    low[4] = 0.5;
    let into_table = SimConfig {
        initial_pose: InitialPose::Joints(low),
        ..SimConfig::default()
    };
    let (mut hits_total, mut collisions_total) = (0, 0);
    for config in [plain, disturbed, folded, into_table] {
        let mut world = World::new(config).unwrap();
        let ((steps, hits, collisions), allocations) =
            allocations_during(|| episodes(&mut world, 0..100));
        assert!(steps > 5_000, "{steps} steps");
        assert_eq!(allocations, 0, "{allocations} allocations in {steps} steps");
        hits_total += hits;
        collisions_total += collisions;
    }
    // The pattern sweeps through the ball's path now and then, so contact
    // handling was exercised as well.
    assert!(hits_total > 0, "no paddle contact");
    assert!(collisions_total > 0, "no collision");
}
