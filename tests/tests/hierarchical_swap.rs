//! The hierarchical baseline in the running loop: a policy process serving a single network
//! takes a hierarchical blob (replaced whole), a second hierarchical blob of the same
//! architectures (in place), and the single network again, each between two ticks of a
//! lockstep run, with no deadline miss.

use std::process::Command;

use rally_runtime::loops::params::publish_params;
use rally_tests::*;

#[test]
fn single_and_hierarchical_blobs_swap_in_a_running_loop_without_a_miss() {
    let scratch = Scratch::new("hierarchical-swap");
    let single = scratch.new_blob("single.safetensors", 31);
    let (forehand, backhand) = (
        scratch.new_blob("f.safetensors", 32),
        scratch.new_blob("b.safetensors", 33),
    );
    let combine = |name: &str, threshold: &str| {
        let path = scratch.path_str(name);
        rally_test_kit::output_ok(
            Command::new(binary("policy-process"))
                .args(["combine", "--forehand", &forehand, "--backhand", &backhand])
                .args(["--threshold-x", threshold, "--output", &path]),
        );
        std::fs::read(path).unwrap()
    };
    let (first, second) = (
        combine("h1.safetensors", "0"),
        combine("h2.safetensors", "0.1"),
    );
    let report = scratch.path_str("r.json");
    let instance = scratch.instance_name();
    let mut monitor = observation_monitor(&instance);
    let mut policy = Proc::policy(&scratch, &single, &["--wait", "event"]);
    let mut sim = Proc::sim(
        &scratch,
        &report,
        &["--mode", "lockstep", "--throws", "0", "--duration", "5s"],
    );
    assert!(
        wait_for(GENEROUS, || monitor() >= 300),
        "the loop did not start"
    );
    let send = |bytes: &[u8]| publish_params(&instance, bytes, GENEROUS).unwrap();
    let mut hashes = Vec::new();
    for (name, bytes) in [
        ("hierarchical", first),
        ("hierarchical, in place", second),
        ("single again", std::fs::read(&single).unwrap()),
    ] {
        let before = monitor();
        let verdict = send(&bytes);
        assert!(verdict.is_accepted(), "{name}: {}", verdict.reason());
        hashes.push(verdict.active_hash);
        // A few hundred ticks under each blob.
        assert!(
            wait_for(GENEROUS, || monitor() >= before + 200),
            "{name}: the loop stopped"
        );
    }
    assert_eq!(hashes.len(), 3);
    assert_ne!(hashes[0], hashes[1]);
    sim.finish_ok();
    policy.finish_ok();
    let report = read_report(&report);
    assert_eq!(report.param_swaps, 3);
    assert_eq!(report.policy_hash, Some(format!("{:016x}", hashes[2])));
    assert_eq!(report.deadline_misses, 0);
    assert_eq!(report.replaced_outputs, 0);
}
