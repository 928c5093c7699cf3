//! The real simulator and policy processes in the 100 Hz loop: a short realtime run through
//! `rally play`, lockstep determinism, start orders and the "one simulator per instance" rule.

use std::process::Command;

use rally_runtime::ipc::{self, Role};
use rally_tests::*;

fn blob_hash_prefix(scratch: &Scratch, blob: &str) -> String {
    let out = Command::new(binary("policy-process"))
        .args(["inspect", blob])
        .output()
        .unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    let _ = scratch;
    text.split(|c: char| !c.is_ascii_hexdigit())
        .find(|word| word.len() == 64)
        .unwrap_or_else(|| panic!("no content hash in: {text}"))[..16]
        .to_lowercase()
}

fn play(blob: &str, report: &str, extra: &[&str]) -> rally_runtime::report::RunReport {
    let mut args = vec!["play", "--policy", blob, "--report", report, "--no-fifo"];
    args.extend(extra);
    let mut rally = Proc::spawn("rally", &args);
    rally.finish_ok();
    read_report(report)
}

#[test]
fn rally_play_runs_a_short_realtime_session_and_reports_every_key() {
    let scratch = Scratch::new("play-rt");
    let blob = scratch.new_blob("p.safetensors", 1);
    let report_path = scratch.path_str("r.json");
    let report = play(&blob, &report_path, &["--throws", "2", "--wait", "event"]);
    assert_eq!(report.throws, 2);
    assert!(report.cycles > 0);
    assert_eq!(
        report.latency_ns.end_to_end.count + report.deadline_misses,
        report.cycles,
        "every tick is either answered or a miss"
    );
    assert_eq!(report.latency_ns.tick_lateness.count, report.cycles);
    assert_eq!(report.policy_hash, Some(blob_hash_prefix(&scratch, &blob)));

    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report_path).unwrap()).unwrap();
    for key in [
        "cycles",
        "throws",
        "success_rate",
        "hit_rate",
        "deadline_misses",
        "param_swaps",
        "policy_hash",
        "faults",
        "latency_ns",
    ] {
        assert!(json.get(key).is_some(), "report lacks {key}");
    }
    for metric in ["end_to_end", "tick_lateness", "inference"] {
        for stat in ["p50", "p99", "p999", "max"] {
            assert!(
                json["latency_ns"][metric][stat].is_u64(),
                "latency_ns.{metric}.{stat}"
            );
        }
    }
    assert!(json["faults"].is_array());
}

#[test]
fn lockstep_runs_with_the_same_seed_give_the_same_command_stream() {
    let scratch = Scratch::new("play-det");
    let blob = scratch.new_blob("p.safetensors", 2);
    let run = |seed: &str, name: &str| {
        play(
            &blob,
            &scratch.path_str(name),
            &[
                "--mode", "lockstep", "--throws", "4", "--seed", seed, "--wait", "event",
            ],
        )
    };
    let first = run("11", "a.json");
    let second = run("11", "b.json");
    let other = run("12", "c.json");
    assert_eq!(first.deadline_misses, 0);
    assert_eq!(first.throws, 4);
    assert_eq!(first.cycles, second.cycles);
    assert_eq!(first.command_stream_hash, second.command_stream_hash);
    assert_ne!(first.command_stream_hash, other.command_stream_hash);
}

#[test]
fn the_simulator_may_start_before_the_policy() {
    let scratch = Scratch::new("order");
    let blob = scratch.new_blob("p.safetensors", 3);
    let report = scratch.path_str("r.json");
    let mut sim = Proc::sim(&scratch, &report, &["--mode", "lockstep", "--throws", "2"]);
    let instance = scratch.instance_name();
    assert!(wait_for(GENEROUS, || ipc::is_role_alive(
        Role::Simulator,
        &instance
    )
    .unwrap()));
    let mut policy = Proc::policy(&scratch, &blob, &["--wait", "event"]);
    sim.finish_ok();
    policy.finish_ok();
    let report = read_report(&report);
    assert_eq!(report.throws, 2);
    assert_eq!(report.deadline_misses, 0);
}

#[test]
fn a_second_simulator_on_an_instance_is_refused_while_another_instance_coexists() {
    let scratch = Scratch::new("twosims");
    let other = Scratch::new("twosims-other");
    let report = scratch.path_str("r.json");
    let first = Proc::sim(&scratch, &report, &["--connect-timeout-s", "60"]);
    let instance = scratch.instance_name();
    assert!(wait_for(GENEROUS, || ipc::is_role_alive(
        Role::Simulator,
        &instance
    )
    .unwrap()));

    let mut second = Proc::sim(&scratch, &report, &[]);
    let (status, _, err) = second.finish(GENEROUS);
    assert_eq!(status.code(), Some(2), "{err}");
    let message = err.trim().lines().last().unwrap();
    assert!(
        message.contains("a simulator is already running on instance"),
        "{err}"
    );
    assert!(message.contains(&format!("pid {}", first.pid())), "{err}");

    let other_report = other.path_str("r.json");
    let mut third = Proc::sim(&other, &other_report, &["--connect-timeout-s", "60"]);
    let other_instance = other.instance_name();
    assert!(
        wait_for(GENEROUS, || ipc::is_role_alive(
            Role::Simulator,
            &other_instance
        )
        .unwrap()),
        "a simulator on another instance was refused"
    );
    assert!(third.is_running());
}
