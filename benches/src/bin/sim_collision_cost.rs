//! Cost of `rally_sim::World::step` when the arm stays near the table and
//! near itself, where the robot collision checks (IC penalty flags and the
//! paddle-table distance) do real work on every step. A learned policy is
//! not available here, so a scripted motion reproduces what profiles of
//! training showed: the paddle low over the table end, the wrist folded,
//! the elbow bent toward the base column. Each joint is driven toward one
//! of a few such target poses (switching every 50 steps) plus a sinusoid at
//! 30 % of its velocity limit. One thread; prints median / p99 ns per step
//! and steps/s, plus how often the flags fired (to show the motion is the
//! intended one).
//!
//! Run: `cargo run --release -p rally-benches --bin sim_collision_cost [-- STEPS]`

use std::time::Instant;

use rally_sim::World;
use rally_sim::collision::PADDLE_TABLE_DISTANCE_CAP;
use shm_schemas::robot::{CONTROL_DT, JOINT_COUNT, VELOCITY_LIMITS};

const DEFAULT_STEPS: usize = 1_000_000;

/// Poses near the table and near the arm itself (axis x, axis y, J1..J6).
const TARGETS: [[f64; JOINT_COUNT]; 4] = [
    // Paddle low over the table end, wrist folded down.
    [0.0, -1.55, 0.0, 1.25, 0.45, 0.0, -1.1, 0.0],
    // Reaching forward and to the right, face tilted toward the table.
    [0.3, -1.6, -0.6, 1.1, 0.6, 0.8, -1.4, 1.0],
    // Elbow bent back toward the base column.
    [0.0, -1.85, 0.0, 1.6, 1.0, 0.0, -0.9, 0.0],
    // Wrist folded back onto the forearm, paddle near the upper arm.
    [-0.2, -1.6, 0.4, 0.9, 0.9, -1.2, -2.0, 0.5],
];

fn command(step: usize, joints: &[f64; JOINT_COUNT]) -> [f64; JOINT_COUNT] {
    let target = &TARGETS[(step / 50) % TARGETS.len()];
    let time = step as f64 * CONTROL_DT;
    std::array::from_fn(|j| {
        let wobble = 0.3
            * VELOCITY_LIMITS[j]
            * (std::f64::consts::TAU * (1.1 + 0.37 * j as f64) * time + j as f64).sin();
        (8.0 * (target[j] - joints[j]) + wobble).clamp(-VELOCITY_LIMITS[j], VELOCITY_LIMITS[j])
    })
}

fn main() {
    let steps = rally_benches::steps_argument(DEFAULT_STEPS);
    let mut world = rally_benches::default_world();
    let reset = |world: &mut World, episode: u64| {
        if let Err(error) = world.reset(episode) {
            eprintln!("error: {error}");
            std::process::exit(2);
        }
    };
    let mut nanos = Vec::with_capacity(steps);
    let (mut episode, mut global_step) = (0u64, 0usize);
    let (mut table_steps, mut self_steps, mut near_steps) = (0usize, 0usize, 0usize);
    reset(&mut world, episode);
    let wall = Instant::now();
    while nanos.len() < steps {
        let command = command(global_step, world.joints());
        let start = Instant::now();
        let result = world.step(&command);
        nanos.push(start.elapsed().as_nanos() as u64);
        global_step += 1;
        table_steps += result.collisions.table as usize;
        self_steps += result.collisions.self_collision as usize;
        let distances = &world.record().paddle_table_distances;
        if distances
            .last()
            .is_some_and(|&d| d < PADDLE_TABLE_DISTANCE_CAP)
        {
            near_steps += 1;
        }
        if result.done {
            episode += 1;
            reset(&mut world, episode);
        }
    }
    let wall_s = wall.elapsed().as_secs_f64();
    nanos.sort_unstable();
    let percentile = |p: f64| nanos[((nanos.len() - 1) as f64 * p).round() as usize];
    let mean = nanos.iter().sum::<u64>() as f64 / nanos.len() as f64;
    let fraction = |count: usize| count as f64 / steps as f64;
    println!(
        "{}",
        serde_json::json!({
            "control_steps": steps,
            "episodes": episode,
            "fraction_table_flag": fraction(table_steps),
            "fraction_self_collision_flag": fraction(self_steps),
            "fraction_paddle_within_cap": fraction(near_steps),
            "step_ns_median": percentile(0.5),
            "step_ns_p99": percentile(0.99),
            "step_ns_mean": mean,
            "steps_per_s_from_median": 1e9 / percentile(0.5) as f64,
            "control_steps_per_s_including_timer_and_resets": steps as f64 / wall_s,
        })
    );
}
