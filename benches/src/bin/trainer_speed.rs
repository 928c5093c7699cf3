//! Trainer rollout throughput at one and two threads against `sim-process bench` on one
//! thread: the speed targets of the trainer (2 threads >= 1.6 x 1 thread; 1 thread >= 70%
//! of the bare simulator).
//!
//! cargo build --release -p trainer -p sim-process
//! cargo run --release -p rally-benches --bin trainer_speed [-- SECONDS ROUNDS [PARAMS]]
//!
//! Runs the two release binaries next to this one, alternating configurations for ROUNDS
//! rounds of SECONDS each, and prints medians. Other processes on the machine lower every
//! figure; the ratios are what to compare.

use std::path::{Path, PathBuf};
use std::process::Command;

fn binary(name: &str) -> PathBuf {
    let here = std::env::current_exe().expect("own path");
    here.parent().expect("target dir").join(name)
}

fn run_json(program: &Path, args: &[&str]) -> serde_json::Value {
    let output = Command::new(program)
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("cannot run {}: {e} (build it first)", program.display()));
    assert!(
        output.status.success(),
        "{} failed: {}",
        program.display(),
        String::from_utf8_lossy(&output.stderr)
    );
    let text = String::from_utf8_lossy(&output.stdout);
    serde_json::from_str(text.trim().lines().last().unwrap_or(""))
        .unwrap_or_else(|e| panic!("{}: not JSON ({e}): {text}", program.display()))
}

fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let seconds = args.first().map_or("3", String::as_str);
    let rounds: usize = args
        .get(1)
        .map_or(5, |r| r.parse().expect("ROUNDS is a count"));
    let params = args.get(2);
    let trainer = binary("trainer");
    let sim = binary("sim-process");

    let (mut t1_eps, mut t1_steps, mut t2_eps, mut t2_steps, mut sim_steps, mut sim_eps) =
        (vec![], vec![], vec![], vec![], vec![], vec![]);
    for _ in 0..rounds {
        for threads in ["1", "2"] {
            let mut trainer_args = vec!["bench", "--seconds", seconds, "--threads", threads];
            if let Some(p) = params {
                trainer_args.extend(["--params", p.as_str()]);
            }
            let report = run_json(&trainer, &trainer_args);
            let eps = report["episodes_per_s"].as_f64().expect("episodes_per_s");
            let steps = report["control_steps_per_s"]
                .as_f64()
                .expect("control_steps_per_s");
            if threads == "1" {
                t1_eps.push(eps);
                t1_steps.push(steps);
            } else {
                t2_eps.push(eps);
                t2_steps.push(steps);
            }
        }
        let report = run_json(&sim, &["bench", "--seconds", seconds, "--threads", "1"]);
        sim_steps.push(
            report["control_steps_per_s"]
                .as_f64()
                .expect("control_steps_per_s"),
        );
        sim_eps.push(report["episodes_per_s"].as_f64().expect("episodes_per_s"));
    }
    let (t1e, t1s, t2e, t2s) = (
        median(&mut t1_eps),
        median(&mut t1_steps),
        median(&mut t2_eps),
        median(&mut t2_steps),
    );
    let (se, ss) = (median(&mut sim_eps), median(&mut sim_steps));
    println!("medians over {rounds} rounds of {seconds} s");
    println!("trainer bench, 1 thread : {t1e:>9.0} episodes/s {t1s:>10.0} control steps/s");
    println!("trainer bench, 2 threads: {t2e:>9.0} episodes/s {t2s:>10.0} control steps/s");
    println!("sim-process bench, 1 thr: {se:>9.0} episodes/s {ss:>10.0} control steps/s");
    println!("2-thread / 1-thread (episodes/s): {:.2}", t2e / t1e);
    println!(
        "trainer 1 thread / sim-process bench (control steps/s): {:.2}",
        t1s / ss
    );
}
