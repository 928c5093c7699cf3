//! Latency distribution of one `rally_sim::World::step` (a whole 100 Hz
//! control step: command checks, ball events, paddle contact search, FK,
//! collision checks, recording, observation), under the same fixed
//! joint-velocity pattern as `sim-process bench`, on one thread.
//!
//! Run: `cargo run --release -p rally-benches --bin sim_step_cost [-- STEPS]`

use std::time::Instant;

use rally_sim::World;
use rally_sim::command::fixed_pattern;

const DEFAULT_STEPS: usize = 1_000_000;

fn main() {
    let steps = rally_benches::steps_argument(DEFAULT_STEPS);
    let mut world = rally_benches::default_world();
    let mut nanos = Vec::with_capacity(steps);
    let (mut episode, mut step_in_episode, mut hits) = (0u64, 0usize, 0usize);
    let reset = |world: &mut World, episode: u64| {
        if let Err(error) = world.reset(episode) {
            eprintln!("error: {error}");
            std::process::exit(2);
        }
    };
    reset(&mut world, episode);
    let wall = Instant::now();
    while nanos.len() < steps {
        let command = fixed_pattern(step_in_episode);
        let start = Instant::now();
        let result = world.step(&command);
        nanos.push(start.elapsed().as_nanos() as u64);
        step_in_episode += 1;
        if result.done {
            hits += world.record().hit as usize;
            episode += 1;
            step_in_episode = 0;
            reset(&mut world, episode);
        }
    }
    let wall_s = wall.elapsed().as_secs_f64();
    nanos.sort_unstable();
    let percentile = |p: f64| nanos[((nanos.len() - 1) as f64 * p).round() as usize];
    let mean = nanos.iter().sum::<u64>() as f64 / nanos.len() as f64;
    println!(
        "{}",
        serde_json::json!({
            "control_steps": steps,
            "episodes": episode,
            "episodes_with_paddle_contact": hits,
            "step_ns_median": percentile(0.5),
            "step_ns_p99": percentile(0.99),
            "step_ns_p999": percentile(0.999),
            "step_ns_max": nanos[nanos.len() - 1],
            "step_ns_mean": mean,
            "control_steps_per_s_including_timer_and_resets": steps as f64 / wall_s,
        })
    );
}
