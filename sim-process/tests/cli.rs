//! The `sim-process` command line: output formats and every kind of bad
//! input (one-line error naming the problem, exit code 2).

use std::process::{Command, Output};

fn run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_sim-process"))
        .args(args)
        .output()
        .expect("the binary starts")
}

fn stdout(output: &Output) -> String {
    String::from_utf8(output.stdout.clone()).unwrap()
}

fn assert_bad_input(args: &[&str], mentions: &str) {
    let output = run(args);
    let stderr = String::from_utf8(output.stderr.clone()).unwrap();
    assert_eq!(output.status.code(), Some(2), "{args:?}: {stderr}");
    assert_eq!(stderr.trim_end().lines().count(), 1, "{args:?}: {stderr}");
    assert!(stderr.starts_with("sim-process: "), "{args:?}: {stderr}");
    assert!(
        stderr.contains(mentions),
        "{args:?}: {stderr:?} should mention {mentions:?}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(output.stdout.is_empty());
}

const THROW: &str = "0.1,1.4,0.3,-0.2,-5.0,1.0";

/// `throws --dist DIST --n N --seed SEED`.
fn throws<'a>(dist: &'a str, n: &'a str, seed: &'a str) -> [&'a str; 7] {
    ["throws", "--dist", dist, "--n", n, "--seed", seed]
}

#[test]
fn trajectory_csv_has_one_row_per_step_and_names_events() {
    let output = run(&["trajectory", "--throw", THROW, "--steps", "120"]);
    assert!(output.status.success());
    let text = stdout(&output);
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("step,t,x,y,z,vx,vy,vz,event"));
    let rows: Vec<Vec<&str>> = lines.map(|line| line.split(',').collect()).collect();
    assert!(rows.len() > 30 && rows.len() <= 121);
    for (index, row) in rows.iter().enumerate() {
        assert_eq!(row.len(), 9);
        assert_eq!(row[0].parse::<usize>().unwrap(), index);
        let t: f64 = row[1].parse().unwrap();
        assert!((t - index as f64 * 0.01).abs() < 1e-12);
        assert!(
            [
                "none",
                "table_robot",
                "table_opponent",
                "net",
                "paddle",
                "floor"
            ]
            .contains(&row[8])
        );
    }
    assert_eq!(rows[0][2..5], ["0.1", "1.4", "0.3"]);
    assert!(
        rows.iter().any(|row| row[8] == "table_robot"),
        "the throw lands on the robot's half"
    );
}

#[test]
fn trajectory_json_holds_rows_and_params() {
    let output = run(&[
        "trajectory",
        "--throw",
        THROW,
        "--steps",
        "10",
        "--format",
        "json",
    ]);
    assert!(output.status.success());
    let document: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    let params = &document["params"];
    assert_eq!(params["dt"], 0.01);
    assert_eq!(params["gravity"], 9.81);
    assert_eq!(params["ball_radius"], 0.02);
    assert_eq!(params["table_restitution"], 0.88);
    assert_eq!(params["paddle_restitution"], 0.78);
    let rows = document["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 11);
    assert_eq!(rows[10]["step"], 10);
    // Free flight for 0.1 s: z = 0.3 + 1.0 t - g t^2 / 2.
    let z = rows[10]["z"].as_f64().unwrap();
    assert!((z - (0.3 + 0.1 - 0.5 * 9.81 * 0.01)).abs() < 1e-12);
}

#[test]
fn throws_are_seeded_and_in_the_distribution() {
    let args = throws("range:0.4,0.6", "50", "9");
    let first = stdout(&run(&args));
    assert_eq!(first, stdout(&run(&args)));
    let other = stdout(&run(&throws("range:0.4,0.6", "50", "10")));
    assert_ne!(first, other);
    let mut lines = first.lines();
    assert_eq!(lines.next(), Some("x0,y0,z0,vx,vy,vz,x1,y1"));
    let mut count = 0;
    for line in lines {
        let values: Vec<f64> = line.split(',').map(|v| v.parse().unwrap()).collect();
        assert_eq!(values.len(), 8);
        assert!((0.4..=0.6).contains(&values[6].abs()));
        assert!((-8.5..=-3.5).contains(&values[4]));
        count += 1;
    }
    assert_eq!(count, 50);
}

#[test]
fn bench_prints_the_three_figures() {
    let output = run(&["bench", "--seconds", "0.2", "--threads", "2"]);
    assert!(output.status.success());
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    let keys: Vec<&String> = report.as_object().unwrap().keys().collect();
    assert_eq!(keys.len(), 3, "{report}");
    assert!(report["control_steps_per_s"].as_f64().unwrap() > 0.0);
    assert!(report["episodes_per_s"].as_f64().unwrap() > 0.0);
    assert_eq!(report["threads"], 2);
}

#[test]
fn malformed_numbers_are_refused() {
    assert_bad_input(
        &["trajectory", "--throw", "0.1,1.4,zero,0,-5,1"],
        "\"zero\" is not a number",
    );
    assert_bad_input(&["trajectory", "--throw", "0.1,1.4,0.3"], "expected 6");
    assert_bad_input(
        &["trajectory", "--throw", THROW, "--steps", "ten"],
        "--steps",
    );
    assert_bad_input(&throws("full", "5", "x"), "--seed");
    assert_bad_input(&throws("range:0.1,abc", "5", "1"), "malformed ball range");
    assert_bad_input(&["bench", "--seconds", "soon"], "not a number");
}

#[test]
fn missing_arguments_and_subcommands_are_named() {
    assert_bad_input(&["trajectory"], "--throw");
    assert_bad_input(&["throws", "--dist", "full", "--seed", "1"], "--n");
    assert_bad_input(&[], "subcommand is required");
    assert_bad_input(&["frobnicate"], "frobnicate");
}

#[test]
fn an_unknown_distribution_is_refused() {
    assert_bad_input(&throws("sideways", "5", "1"), "unknown ball distribution");
}

#[test]
fn an_unsolvable_throw_is_refused() {
    // Thrown away from the table: it never comes down on it.
    assert_bad_input(
        &["trajectory", "--throw", "0,1.4,0.3,0,6,1"],
        "never touches the table",
    );
    // Thrown so hard it flies over the far end.
    assert_bad_input(
        &["trajectory", "--throw", "0,1.4,0.3,0,-30,3"],
        "never touches the table",
    );
    // A range outside the table has no landing points.
    assert_bad_input(&throws("range:0.5,0.9", "5", "1"), "0 <= A < B");
}

#[test]
fn out_of_range_values_are_refused() {
    assert_bad_input(&throws("full", "-3", "1"), "--n");
    assert_bad_input(&throws("full", "0", "1"), "--n");
    assert_bad_input(&["trajectory", "--throw", THROW, "--steps", "0"], "--steps");
    assert_bad_input(&["bench", "--threads", "0"], "--threads");
    assert_bad_input(&["bench", "--seconds", "-1"], "--seconds");
    assert_bad_input(
        &["trajectory", "--throw", "0.1,1.4,NaN,0,-5,1"],
        "not a finite number",
    );
    assert_bad_input(
        &["trajectory", "--throw", "0.1,1.4,0.3,inf,-5,1"],
        "not a finite number",
    );
    assert_bad_input(
        &["trajectory", "--throw", "0.1,0.4,0.005,0,-1,0"],
        "at or below the table",
    );
    assert_bad_input(
        &[&throws("full", "5", "1")[..], &["--format", "xml"]].concat(),
        "--format",
    );
}

#[test]
fn serve_refuses_durations_and_timeouts_that_do_not_fit() {
    fn serve<'a>(extra: &[&'a str]) -> Vec<&'a str> {
        [&["serve", "--instance", "cli-bounds"][..], extra].concat()
    }
    assert_bad_input(
        &serve(&["--duration", "99999999999999999999999h"]),
        "longer than 30 days",
    );
    for timeout in ["NaN", "1e300", "0"] {
        assert_bad_input(
            &serve(&["--connect-timeout-s", timeout]),
            "--connect-timeout-s must be positive and at most 3600 seconds",
        );
    }
    assert_bad_input(
        &serve(&["--interval-s", "1e300", "--status"]),
        "--interval-s must be positive and at most 3600 seconds",
    );
}

#[test]
fn serve_refuses_a_report_it_could_not_write_before_it_waits_for_a_policy() {
    let started = std::time::Instant::now();
    assert_bad_input(
        &[
            "serve",
            "--instance",
            "cli-report",
            "--report",
            "/nonexistent-sim-dir/report.json",
        ],
        "--report /nonexistent-sim-dir/report.json: the directory /nonexistent-sim-dir does not exist",
    );
    assert_bad_input(
        &[
            "serve",
            "--instance",
            "cli-report",
            "--interval-log",
            "/nonexistent-sim-dir/log.hlog",
        ],
        "--interval-log /nonexistent-sim-dir/log.hlog: the directory",
    );
    assert!(started.elapsed() < std::time::Duration::from_secs(10));
}

#[test]
fn replay_world_refuses_what_is_not_a_whole_recording() {
    let dir = std::env::temp_dir().join(format!("sim-replay-world-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let text = dir.join("text.mcap");
    std::fs::write(&text, "not an mcap file\n").unwrap();
    let missing = dir.join("missing.mcap");
    assert_bad_input(
        &["replay-world", missing.to_str().unwrap()],
        "cannot read the recording",
    );
    assert_bad_input(
        &["replay-world", text.to_str().unwrap()],
        "is not an MCAP file",
    );
    assert_bad_input(&["replay-world"], "RECORDING");
    std::fs::remove_dir_all(&dir).unwrap();
}
