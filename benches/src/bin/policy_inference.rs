//! Nanoseconds per policy step (`Policy::act`: normalize, network, no filter),
//! single thread, for the paper's architectures; then the cost of receiving a
//! new blob (`parse_blob`) and swapping it into a running policy (`set_params`).
//!
//! Then the hierarchical policy (two ES networks and the landing prediction that picks
//! one) on real full-table throws, by step of the episode: the first steps, while the rule
//! has not decided, also integrate the ball's flight.
//!
//! Last, the first step after a sleep like the 100 Hz loop's, with and without the
//! policy process's warming.
//!
//! cargo run --release -p rally-benches --bin policy_inference [-- STEPS]
//!
//! Each step is timed on its own (Instant around one act call), so the
//! percentiles include the timer's own cost, printed on the first line; the
//! "mean (batch)" column times whole batches and has no per-call timer cost.

use std::hint::black_box;
use std::time::Instant;

use rally_policy::hierarchical::{HierarchicalParams, HierarchicalPolicy, SelectionRule};
use rally_policy::robot::{JOINT_COUNT, OBS_LEN};
use rally_policy::{Architecture, CnnSpec, Evaluation, MlpSpec, Policy, PolicyParams, parse_blob};
use rally_sim::{BallDistribution, SimConfig, World};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

const EPISODE_STEPS: usize = 150;

fn percentile(sorted: &[u64], fraction: f64) -> u64 {
    let index = ((sorted.len() - 1) as f64 * fraction).round() as usize;
    sorted[index]
}

fn observations(count: usize) -> Vec<[f32; OBS_LEN]> {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    (0..count)
        .map(|_| std::array::from_fn(|_| rng.random_range(-1.5f32..1.5)))
        .collect()
}

fn timer_overhead_ns(samples: usize) -> u64 {
    let mut deltas: Vec<u64> = (0..samples)
        .map(|_| {
            let start = Instant::now();
            black_box(());
            start.elapsed().as_nanos() as u64
        })
        .collect();
    deltas.sort_unstable();
    percentile(&deltas, 0.5)
}

fn measure(label: &str, architecture: Architecture, evaluation: Evaluation, steps: usize) {
    let params = PolicyParams::initialize(architecture, 7);
    let mut policy = Policy::with_evaluation(&params, evaluation);
    let inputs = observations(4096);
    let mut step = |index: usize| {
        if index.is_multiple_of(EPISODE_STEPS) {
            policy.reset();
        }
        black_box(
            policy
                .act(black_box(&inputs[index % inputs.len()]))
                .unwrap(),
        );
    };
    for index in 0..steps / 10 {
        step(index);
    }
    let batch_start = Instant::now();
    for index in 0..steps {
        step(index);
    }
    let batch_mean = batch_start.elapsed().as_nanos() as f64 / steps as f64;
    let mut per_step: Vec<u64> = (0..steps)
        .map(|index| {
            let start = Instant::now();
            step(index);
            start.elapsed().as_nanos() as u64
        })
        .collect();
    per_step.sort_unstable();
    println!(
        "{label:<34} {:>7} {:>8.0} {:>7} {:>7} {:>7} {:>8} {:>8}",
        params.num_params(),
        batch_mean,
        percentile(&per_step, 0.5),
        percentile(&per_step, 0.9),
        percentile(&per_step, 0.99),
        percentile(&per_step, 0.999),
        per_step[per_step.len() - 1],
    );
}

/// Median and p99 of `samples` timings of `operation`, ns.
fn time_operation(samples: usize, mut operation: impl FnMut()) -> (u64, u64) {
    let mut deltas: Vec<u64> = (0..samples)
        .map(|_| {
            let start = Instant::now();
            operation();
            start.elapsed().as_nanos() as u64
        })
        .collect();
    deltas.sort_unstable();
    (percentile(&deltas, 0.5), percentile(&deltas, 0.99))
}

fn measure_swaps(label: &str, architecture: Architecture) {
    let running = PolicyParams::initialize(architecture.clone(), 1);
    let offered = PolicyParams::initialize(architecture, 2);
    let bytes = offered.to_bytes();
    let (parse_p50, parse_p99) = time_operation(2_000, || {
        black_box(parse_blob(black_box(&bytes)).unwrap());
    });
    let mut policy = Policy::new(&running);
    let inputs = observations(16);
    for observation in &inputs {
        policy.act(observation).unwrap();
    }
    let mut toggle = false;
    let (swap_p50, swap_p99) = time_operation(20_000, || {
        toggle = !toggle;
        let params = if toggle { &offered } else { &running };
        policy.set_params(black_box(params)).unwrap();
    });
    println!(
        "{label:<34} {:>7} {:>9} {:>9} {:>9} {:>9}",
        bytes.len(),
        parse_p50,
        parse_p99,
        swap_p50,
        swap_p99
    );
}

/// The observations of `throws` full-table episodes with the robot holding still (the
/// ball's flight is what the hierarchical rule reads; the joints only feed the networks).
fn full_table_episodes(throws: u64) -> Vec<Vec<[f32; OBS_LEN]>> {
    let config = SimConfig {
        distribution: BallDistribution::Full,
        ..SimConfig::default()
    };
    let mut world = World::new(config).expect("the default simulator");
    (0..throws)
        .map(|seed| {
            let mut episode = vec![world.reset(seed).expect("a throw").to_f32()];
            loop {
                let step = world.step(&[0.0; JOINT_COUNT]);
                episode.push(step.observation.to_f32());
                if step.done {
                    break episode;
                }
            }
        })
        .collect()
}

/// `HierarchicalPolicy::act` per step of the episode, over `throws` real throws, each
/// played `rounds` times: steps before the rule's decision (which also predict the
/// landing point) apart from the steps after it.
fn measure_hierarchical(throws: u64, rounds: usize) {
    let network = || PolicyParams::initialize(Architecture::Cnn(CnnSpec::ES), 7);
    let params = HierarchicalParams {
        forehand: network(),
        backhand: PolicyParams::initialize(Architecture::Cnn(CnnSpec::ES), 8),
        rule: SelectionRule::default(),
    };
    let mut policy = HierarchicalPolicy::new(&params);
    let episodes = full_table_episodes(throws);
    let (mut deciding, mut decided) = (Vec::new(), Vec::new());
    for round in 0..=rounds {
        for episode in &episodes {
            policy.reset();
            for observation in episode {
                let before = policy.chosen().is_none();
                let start = Instant::now();
                black_box(policy.act(black_box(observation)).unwrap());
                let took = start.elapsed().as_nanos() as u64;
                // Round 0 warms the caches and is not kept.
                if round > 0 {
                    if before { &mut deciding } else { &mut decided }.push(took);
                }
            }
        }
    }
    let mut single = Policy::new(&network());
    let mut alone = Vec::new();
    for round in 0..=rounds {
        for episode in &episodes {
            single.reset();
            for observation in episode {
                let start = Instant::now();
                black_box(single.act(black_box(observation)).unwrap());
                if round > 0 {
                    alone.push(start.elapsed().as_nanos() as u64);
                }
            }
        }
    }
    println!(
        "{:<34} {:>8} {:>7} {:>7} {:>7} {:>8} {:>8}",
        "hierarchical (ns per step)", "steps", "p50", "p90", "p99", "p99.9", "max"
    );
    for (label, mut times) in [
        ("until the rule decides", deciding),
        ("after the decision", decided),
        ("one cnn 8-12-8, same steps", alone),
    ] {
        times.sort_unstable();
        println!(
            "{label:<34} {:>8} {:>7} {:>7} {:>7} {:>8} {:>8}",
            times.len(),
            percentile(&times, 0.5),
            percentile(&times, 0.9),
            percentile(&times, 0.99),
            percentile(&times, 0.999),
            times[times.len() - 1],
        );
    }
}

/// How the control thread prepares for the observation after its sleep between ticks.
#[derive(Clone, Copy)]
enum Warming {
    Nothing,
    /// `set_params` with the running parameters: re-reads the weights and rebuilds the
    /// caches (the runtime's earlier warming, which left `act`'s code cold).
    Data,
    /// `set_params` and one step of a second policy of the same architecture (the
    /// policy process's understudy): `act`'s own code runs too.
    DataAndCode,
}

/// The first `act` after a pause like the 100 Hz loop's between ticks: sleep 8 ms, spin 2 ms
/// (reading only the clock; the loop's default spin window is 4 ms,
/// docs/decisions/0004-spin-windows.md, but what matters here is the sleep that leaves the
/// caches cold), warm, spin `lead_us`, act. Median and p99 of `ticks`, ns; and the warming's
/// own cost.
fn first_act_after_sleep(warming: Warming, lead_us: u64, ticks: usize) -> (u64, u64, u64) {
    let spin = |micros: u64| {
        let until = Instant::now() + std::time::Duration::from_micros(micros);
        while Instant::now() < until {
            std::hint::spin_loop();
        }
    };
    let params = PolicyParams::initialize(Architecture::Cnn(CnnSpec::ES), 7);
    let mut policy = Policy::new(&params);
    let mut understudy = policy.clone();
    let inputs = observations(EPISODE_STEPS);
    let mut firsts = Vec::with_capacity(ticks);
    let mut warms = Vec::with_capacity(ticks);
    for tick in 0..ticks {
        let input = &inputs[tick % EPISODE_STEPS];
        if tick % EPISODE_STEPS == 0 {
            policy.reset();
        }
        std::thread::sleep(std::time::Duration::from_millis(8));
        spin(2_000);
        let warm_start = Instant::now();
        match warming {
            Warming::Nothing => {}
            Warming::Data => policy.set_params(&params).unwrap(),
            Warming::DataAndCode => {
                policy.set_params(&params).unwrap();
                black_box(understudy.act(black_box(input)).ok());
            }
        }
        warms.push(warm_start.elapsed().as_nanos() as u64);
        spin(lead_us);
        let start = Instant::now();
        black_box(policy.act(black_box(input)).unwrap());
        firsts.push(start.elapsed().as_nanos() as u64);
    }
    firsts.sort_unstable();
    warms.sort_unstable();
    (
        percentile(&firsts, 0.5),
        percentile(&firsts, 0.99),
        percentile(&warms, 0.5),
    )
}

fn main() {
    let steps = match std::env::args().nth(1) {
        None => 200_000,
        Some(text) => match text.parse::<usize>() {
            Ok(steps) if steps > 0 => steps,
            _ => {
                eprintln!("policy_inference: STEPS must be a positive integer, got `{text}`");
                std::process::exit(2);
            }
        },
    };
    println!(
        "policy_inference: {steps} steps per row, episodes of {EPISODE_STEPS}, timer overhead p50 {} ns",
        timer_overhead_ns(100_000)
    );
    println!(
        "{:<34} {:>7} {:>8} {:>7} {:>7} {:>7} {:>8} {:>8}",
        "policy (ns per step)", "params", "mean", "p50", "p90", "p99", "p99.9", "max"
    );
    let ppo_small = CnnSpec::new(&[16, 32, 16], &[true; 3]).expect("valid spec");
    let ppo_large = CnnSpec::new(&[32, 64, 32], &[true; 3]).expect("valid spec");
    let rows = [
        (
            "cnn 8-12-8 (ES) incremental",
            Architecture::Cnn(CnnSpec::ES),
            Evaluation::Incremental,
        ),
        (
            "cnn 8-12-8 (ES) full window",
            Architecture::Cnn(CnnSpec::ES),
            Evaluation::FullWindow,
        ),
        (
            "cnn 16-32-16 gated incremental",
            Architecture::Cnn(ppo_small),
            Evaluation::Incremental,
        ),
        (
            "cnn 16-32-16 gated full window",
            Architecture::Cnn(ppo_small),
            Evaluation::FullWindow,
        ),
        (
            "cnn 32-64-32 gated incremental",
            Architecture::Cnn(ppo_large),
            Evaluation::Incremental,
        ),
        (
            "cnn 32-64-32 gated full window",
            Architecture::Cnn(ppo_large),
            Evaluation::FullWindow,
        ),
        (
            "mlp 88-50-10-8",
            Architecture::Mlp(MlpSpec::baseline()),
            Evaluation::Incremental,
        ),
    ];
    for (label, architecture, evaluation) in rows {
        measure(label, architecture, evaluation, steps);
    }
    println!();
    println!(
        "{:<34} {:>7} {:>9} {:>9} {:>9} {:>9}",
        "blob (ns)", "bytes", "parse p50", "parse p99", "swap p50", "swap p99"
    );
    measure_swaps("cnn 8-12-8 (ES)", Architecture::Cnn(CnnSpec::ES));
    measure_swaps("cnn 32-64-32 gated", Architecture::Cnn(ppo_large));
    measure_swaps("mlp 88-50-10-8", Architecture::Mlp(MlpSpec::baseline()));

    println!();
    measure_hierarchical(200, 5);

    const TICKS: usize = 300;
    println!();
    println!(
        "first act after 8 ms asleep + 2 ms spin, cnn 8-12-8 (ES), {TICKS} ticks (run it pinned: taskset -c 1)"
    );
    println!(
        "{:<34} {:>7} {:>9} {:>9} {:>9}",
        "warming (ns)", "lead us", "act p50", "act p99", "warm p50"
    );
    for (label, warming, lead_us) in [
        ("none", Warming::Nothing, 30),
        ("data (set_params)", Warming::Data, 30),
        ("data + code (understudy act)", Warming::DataAndCode, 30),
        ("data + code (understudy act)", Warming::DataAndCode, 200),
    ] {
        let (p50, p99, warm_p50) = first_act_after_sleep(warming, lead_us, TICKS);
        println!("{label:<34} {lead_us:>7} {p50:>9} {p99:>9} {warm_p50:>9}");
    }
}
