//! `World::reset` and `World::step` allocate nothing: a counting global
//! allocator around whole episodes, with every disturbance and drag on.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use rally_sim::command::fixed_pattern;
use rally_sim::{Disturbances, SimConfig, World};

struct Counting;

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn episodes(world: &mut World, seeds: std::ops::Range<u64>) -> (usize, usize) {
    let (mut steps, mut hits) = (0, 0);
    for seed in seeds {
        world.reset(seed).unwrap();
        let mut step = 0;
        while !world.step(&fixed_pattern(step)).done {
            step += 1;
        }
        steps += step + 1;
        hits += world.record().hit as usize;
    }
    (steps, hits)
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
    for config in [plain, disturbed] {
        let mut world = World::new(config).unwrap();
        let before = ALLOCATIONS.load(Ordering::SeqCst);
        let (steps, hits) = episodes(&mut world, 0..200);
        let after = ALLOCATIONS.load(Ordering::SeqCst);
        assert!(steps > 10_000, "{steps} steps");
        // The pattern sweeps through the ball's path now and then, so
        // contact handling is inside the counted region too.
        assert!(hits > 0, "no paddle contact in {steps} steps");
        assert_eq!(
            after - before,
            0,
            "{} allocations in {steps} steps",
            after - before
        );
    }
}
