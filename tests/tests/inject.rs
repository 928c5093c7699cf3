//! Injected timing faults (`--inject`) with the real binaries: a policy delay past the
//! deadline on ticks K..L gives exactly those misses, each marked injected in the report and
//! in the recording (lockstep: no other miss is possible; realtime: the machine's own misses
//! may come too, and none of them is marked); dropped commands are `no_answer` misses on
//! their ticks; a bad fault is refused in one line with exit 2.

use std::path::Path;
use std::process::Command;

use rally_runtime::accounting::misses::{MISSES_KEPT, MissCause};
use rally_runtime::accounting::report::RunReport;
use rally_tests::*;

/// A recorded `rally play` in `scratch`: its report and the recording's path.
fn play(blob: &str, scratch: &Scratch, extra: &[&str]) -> (RunReport, String) {
    let recording = scratch.path_str("run.mcap");
    let report = play_recorded(blob, &scratch.path_str("r.json"), &recording, extra);
    (report, recording)
}

/// The ticks of the recording's misses marked injected, read by the Python reader.
fn recorded_injected_ticks(recording: &str) -> Vec<u64> {
    let python = std::env::var("RALLY_PYTHON").unwrap_or_else(|_| "python3".into());
    let out = Command::new(&python)
        .arg(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/python/check_recording.py"
        ))
        .arg(Path::new(recording))
        .output()
        .expect("run the Python check (RALLY_PYTHON, with mcap and jsonschema)");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    serde_json::from_value(summary["injected_miss_ticks"].clone()).unwrap()
}

fn injected_ticks(report: &RunReport) -> Vec<u64> {
    assert!(report.misses.len() < MISSES_KEPT, "every miss listed");
    report
        .misses
        .iter()
        .filter(|m| m.injected)
        .map(|m| m.tick)
        .collect()
}

#[test]
fn a_delay_past_the_lockstep_timeout_on_ticks_k_to_l_gives_exactly_those_misses() {
    let scratch = Scratch::new("inject-lockstep");
    let blob = scratch.new_blob("p.safetensors", 1);
    // The lockstep timeout is 1 s: a 1.1 s hold misses, and no other tick can.
    let (report, recording) = play(
        &blob,
        &scratch,
        &[
            "--mode",
            "lockstep",
            "--throws",
            "1",
            "--inject",
            "policy-delay=1100ms,ticks=20..22",
        ],
    );
    assert_eq!(report.deadline_misses, 3, "{:?}", report.misses);
    assert_eq!(injected_ticks(&report), vec![20, 21, 22]);
    // Each answer came late: the policy took longer than the observation took to reach it.
    assert!(
        report
            .misses
            .iter()
            .all(|m| m.cause == MissCause::PolicySlow)
    );
    let injection = report
        .injection
        .as_ref()
        .expect("the report says what was injected");
    assert_eq!(injection.policy_held_ticks, 3);
    assert_eq!(injection.injected_misses, 3);
    assert_eq!(injection.other_misses, 0);
    assert_eq!(recorded_injected_ticks(&recording), vec![20, 21, 22]);
}

#[test]
fn realtime_injected_delays_and_drops_are_misses_on_their_ticks_marked_apart_from_the_machines() {
    let scratch = Scratch::new("inject-realtime");
    let blob = scratch.new_blob("p.safetensors", 2);
    // 5 ms after the receive is past the 2 ms deadline; without the hot standby no one
    // covers for the policy.
    let (report, recording) = play(
        &blob,
        &scratch,
        &[
            "--throws",
            "2",
            "--wait",
            "event",
            "--standby-after-us",
            "0",
            "--inject",
            "policy-delay=5ms,ticks=100..109",
            "--inject",
            "drop-command,ticks=150..154",
        ],
    );
    assert!(report.cycles > 160, "{} cycles", report.cycles);
    let expected: Vec<u64> = (100..=109).chain(150..=154).collect();
    assert_eq!(injected_ticks(&report), expected, "{:?}", report.misses);
    for miss in report
        .misses
        .iter()
        .filter(|m| (150..=154).contains(&m.tick))
    {
        assert_eq!(
            miss.cause,
            MissCause::NoAnswer,
            "a dropped command never comes: {miss:?}"
        );
    }
    let injection = report.injection.as_ref().unwrap();
    assert_eq!(injection.policy_held_ticks, 10);
    assert_eq!(injection.dropped_command_ticks, 5);
    assert_eq!(injection.injected_misses, 15);
    assert_eq!(injection.other_misses, report.deadline_misses - 15);
    assert_eq!(recorded_injected_ticks(&recording), expected);
}

#[test]
fn a_bad_fault_is_refused_in_one_line_before_anything_starts() {
    for (fault, says) in [
        ("warp-drive=1", "unknown fault"),
        ("policy-delay=5ms,ticks=9..3", "is empty"),
        ("policy-delay=lognormal:9ms:3ms", "median <= p99"),
    ] {
        let out = Command::new(binary("rally"))
            .args([
                "play", "--mode", "lockstep", "--throws", "1", "--inject", fault,
            ])
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{fault}: {stderr}");
        assert_eq!(stderr.lines().count(), 1, "{fault}: {stderr}");
        assert!(stderr.contains(says), "{fault}: {stderr}");
    }
}

#[test]
fn a_sweep_runs_each_delay_and_every_tick_past_the_deadline_misses() {
    let scratch = Scratch::new("inject-sweep");
    let first = scratch.new_blob("a.safetensors", 3);
    let second = scratch.new_blob("b.safetensors", 4);
    let (json, svg) = (
        scratch.path_str("sweep.json"),
        scratch.path_str("sweep.svg"),
    );
    let policies = format!("{first},{second}");
    let out = rally_test_kit::output_ok(Command::new(binary("rally")).args([
        "sweep",
        "--inject",
        "policy-delay=0ms..4ms",
        "--steps",
        "2",
        "--throws",
        "1",
        "--policies",
        &policies,
        "--json",
        &json,
        "--svg",
        &svg,
        "--no-fifo",
        "--wait",
        "event",
    ]));
    let rows: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(rows.len(), 4, "two policies at two delays");
    for row in &rows {
        let cycles = row["cycles"].as_u64().unwrap();
        assert!(cycles > 50, "{row}");
        if row["delay_ms"] == 0.0 {
            // Nothing injected: whatever missed was the machine's.
            assert_eq!(row["injected_misses"], 0, "{row}");
        } else {
            // Every answer leaves 4 ms after its observation arrived: past the 2 ms deadline
            // on every tick, all injected.
            assert_eq!(row["delay_ms"], 4.0);
            assert_eq!(row["deadline_misses"].as_u64(), Some(cycles), "{row}");
            assert_eq!(row["injected_misses"].as_u64(), Some(cycles), "{row}");
        }
    }
    // The table closes the output (the simulator's own summaries come before it).
    let text = String::from_utf8_lossy(&out.stdout);
    let lines: Vec<&str> = text.lines().collect();
    let table = &lines[lines.len() - 5..];
    assert!(
        table[0].starts_with("policy") && table[0].contains("delay ms"),
        "{text}"
    );
    assert_eq!(
        table[1..].iter().filter(|l| l.starts_with(&first)).count(),
        2,
        "{text}"
    );
    assert_eq!(
        table[1..].iter().filter(|l| l.starts_with(&second)).count(),
        2,
        "{text}"
    );
    let plot = std::fs::read_to_string(&svg).unwrap();
    assert!(plot.starts_with("<svg") && plot.trim_end().ends_with("</svg>"));
    assert_eq!(plot.matches("<polyline class=\"success\"").count(), 2);
    assert_eq!(plot.matches("<polyline class=\"hit\"").count(), 2);

    let out = Command::new(binary("rally"))
        .args(["sweep", "--inject", "policy-delay=3ms", "--throws", "1"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("exactly one --inject policy-delay=A..B")
    );
}

/// `rally sweep --mode lockstep`: the simulator emulates the delay (the policy sleeps for
/// none), so a delay that reaches the 2 ms deadline misses every tick, deterministically.
fn lockstep_sweep(scratch: &Scratch, name: &str, seed: &str) -> Vec<serde_json::Value> {
    let json = scratch.path_str(name);
    rally_test_kit::output_ok(Command::new(binary("rally")).args([
        "sweep",
        "--mode",
        "lockstep",
        "--inject",
        "policy-delay=0ms..4ms",
        "--steps",
        "3",
        "--throws",
        "5",
        "--seed",
        seed,
        "--json",
        &json,
        "--no-fifo",
        "--wait",
        "event",
    ]));
    serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap()
}

#[test]
fn a_lockstep_sweep_is_deterministic_and_success_falls_once_the_delay_reaches_the_deadline() {
    let scratch = Scratch::new("inject-sweep-lockstep");
    // The shipped default policy (no --policy), which returns most throws at no delay.
    let rows = lockstep_sweep(&scratch, "a.json", "3");
    assert_eq!(rows.len(), 3);
    let delays: Vec<f64> = rows
        .iter()
        .map(|r| r["delay_ms"].as_f64().unwrap())
        .collect();
    assert_eq!(delays, vec![0.0, 2.0, 4.0]);
    // No delay: lockstep has no other miss, and the policy returns balls.
    assert_eq!(rows[0]["deadline_misses"], 0, "{}", rows[0]);
    assert!(
        rows[0]["success_rate"].as_f64().unwrap() > 0.5,
        "{}",
        rows[0]
    );
    for row in &rows[1..] {
        // At the deadline and past it every tick is an injected miss: the robot holds
        // still and returns nothing.
        let cycles = row["cycles"].as_u64().unwrap();
        assert!(cycles > 50, "{row}");
        assert_eq!(row["deadline_misses"].as_u64(), Some(cycles), "{row}");
        assert_eq!(row["injected_misses"].as_u64(), Some(cycles), "{row}");
        assert_eq!(row["success_rate"], 0.0, "{row}");
    }
    // The same seed, the same table, to the last field.
    assert_eq!(lockstep_sweep(&scratch, "b.json", "3"), rows);
    // Another seed throws other balls.
    assert_ne!(lockstep_sweep(&scratch, "c.json", "4"), rows);
}

#[test]
fn bench_takes_injected_faults_and_marks_them_in_its_output_and_report() {
    let scratch = Scratch::new("inject-bench");
    let blob = scratch.new_blob("p.safetensors", 2);
    let report = scratch.path_str("bench.json");
    // A short floor and loop: the floor is not what is tested. A 5 ms hold on ticks 50..59
    // misses each of them (bench runs no standby).
    let out = rally_test_kit::output_ok(Command::new(binary("rally")).args([
        "bench",
        "--policy",
        &blob,
        "--rounds",
        "2000",
        "--warmup",
        "200",
        "--loop-duration",
        "3s",
        "--no-fifo",
        "--inject",
        "policy-delay=5ms,ticks=50..59",
        "--report",
        &report,
    ]));
    let report = read_report(&report);
    assert!(report.cycles > 60, "{}", report.cycles);
    let injection = report
        .injection
        .as_ref()
        .expect("the report says what was injected");
    assert_eq!(injection.faults, vec!["policy-delay=5ms,ticks=50..59"]);
    assert_eq!(injection.policy_held_ticks, 10);
    assert_eq!(injection.injected_misses, 10);
    assert_eq!(
        injection.other_misses,
        report.deadline_misses - 10,
        "the machine's own misses are told apart"
    );
    if report.misses.len() < MISSES_KEPT {
        assert_eq!(injected_ticks(&report), (50..=59).collect::<Vec<u64>>());
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text
        .lines()
        .find(|l| l.starts_with("deadline misses: "))
        .unwrap_or_else(|| panic!("{text}"));
    assert!(
        line.contains("; 10 of them injected (--inject policy-delay=5ms,ticks=50..59)"),
        "{line}"
    );
}
