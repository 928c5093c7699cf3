//! `rally` refuses bad input with one line naming the problem and exit code 2.

use std::process::Command;

fn refused(args: &[&str], expected: &str) {
    let out = Command::new(env!("CARGO_BIN_EXE_rally"))
        .args(args)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{args:?}: {stderr}");
    assert_eq!(stderr.trim().lines().count(), 1, "{args:?}: {stderr}");
    assert!(stderr.starts_with("rally: "), "{args:?}: {stderr}");
    assert!(stderr.contains(expected), "{args:?}: {stderr}");
}

#[test]
fn bad_input_is_one_line_and_exit_code_2() {
    refused(&["play", "--throws", "0"], "--throws");
    refused(&["play", "--mode", "fast"], "'fast'");
    refused(
        &["play", "--policy", "/nonexistent/p.safetensors"],
        "does not exist",
    );
    refused(&["play", "--instance", "a b"], "instance name contains ' '");
    refused(&["soak", "--duration", "5y"], "unknown duration unit");
    refused(
        &["soak", "--duration", "10m", "--status-every-s", "0"],
        "must be positive",
    );
    refused(
        &[
            "publish",
            "--instance",
            "x",
            "--params",
            "/nonexistent/blob",
        ],
        "cannot read /nonexistent/blob",
    );
    refused(&["probe", "--cores", "0,0"], "--cores lists core 0 twice");
    refused(
        &["probe", "--cores", "100000"],
        "core 100000 does not exist",
    );
    refused(&["probe", "--threshold-us", "0"], "--threshold-us");
    refused(
        &["play", "--rehearsal-lead-us", "200,x"],
        "`x` is not a lead in microseconds",
    );
    refused(
        &["bench", "--rehearsal-lead-us", "20,4500"],
        "--rehearsal-lead-us 4500 must be shorter than --sim-spin-window-us 4000",
    );
    refused(&["launch"], "unrecognized subcommand");
}

#[test]
fn probe_reports_the_probed_core_as_json() {
    let path = std::env::temp_dir().join(format!("rally-probe-{}.json", std::process::id()));
    let out = rally_test_kit::output_ok(
        Command::new(env!("CARGO_BIN_EXE_rally"))
            .args(["probe", "--cores", "0", "--duration", "200ms", "--report"])
            .arg(&path),
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("core 0 clock-read gap"), "{stdout}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let cores = report["cores"].as_array().unwrap();
    assert_eq!(cores.len(), 1);
    assert_eq!(cores[0]["core"], 0);
    assert!(cores[0]["clock_reads"].as_u64().unwrap() > 1000);
    assert!(cores[0]["gap_ns"]["p50"].as_u64().unwrap() > 0);
    let _ = std::fs::remove_file(path);
}

#[test]
fn durations_and_timeouts_that_do_not_fit_are_refused() {
    let huge = "99999999999999999999999h";
    refused(&["soak", "--duration", huge], "longer than 30 days");
    refused(&["probe", "--duration", huge], "longer than 30 days");
    refused(&["bench", "--loop-duration", huge], "longer than 30 days");
    for timeout in ["1e300", "NaN", "inf", "3601"] {
        refused(
            &[
                "publish",
                "--instance",
                "x",
                "--params",
                "p",
                "--timeout-s",
                timeout,
            ],
            "--timeout-s must be positive and at most 3600 seconds",
        );
    }
    refused(
        &[
            "publish",
            "--instance",
            "x",
            "--params",
            "p",
            "--timeout-s",
            "1e300",
        ],
        "at most 3600 seconds, got 1e300",
    );
    refused(
        &["soak", "--duration", "10s", "--status-every-s", "1e300"],
        "--status-every-s must be positive and at most 3600 seconds",
    );
}

#[test]
fn the_simulator_and_the_policy_on_one_core_are_refused() {
    let same = "are the same core: the policy would starve the simulator";
    refused(&["play", "--sim-core", "1", "--policy-core", "1"], same);
    refused(
        &[
            "soak",
            "--duration",
            "5s",
            "--sim-core",
            "0",
            "--policy-core",
            "0",
        ],
        same,
    );
    refused(&["bench", "--sim-core", "1", "--policy-core", "1"], same);
    refused(
        &[
            "play",
            "--mode",
            "lockstep",
            "--sim-core",
            "1",
            "--policy-core",
            "1",
        ],
        "lockstep runs both on one core with --no-fifo",
    );
    refused(
        &["play", "--sim-core", "1", "--policy-core", "1", "--no-fifo"],
        same,
    );
}

/// [`refused`], killing `rally` (and failing) if it has not exited after 10 s.
fn refused_within_10_s(args: &[&str], expected: &str) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_rally"))
        .args(args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let started = std::time::Instant::now();
    while child.try_wait().unwrap().is_none() {
        if started.elapsed() > std::time::Duration::from_secs(10) {
            let _ = child.kill();
            let _ = child.wait();
            panic!("rally {args:?} blocked for 10 s");
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{args:?}: {stderr}");
    assert_eq!(stderr.trim().lines().count(), 1, "{args:?}: {stderr}");
    assert!(stderr.starts_with("rally: "), "{args:?}: {stderr}");
    assert!(stderr.contains(expected), "{args:?}: {stderr}");
}

#[test]
fn publish_reads_only_a_regular_file_of_at_most_the_blob_limit() {
    let dir = std::env::temp_dir().join(format!("rally-cli-publish-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let fifo = dir.join("blob.fifo");
    assert!(
        Command::new("mkfifo")
            .arg(&fifo)
            .status()
            .unwrap()
            .success()
    );
    let big = dir.join("big.safetensors");
    std::fs::File::create(&big)
        .unwrap()
        .set_len(2 << 20)
        .unwrap();
    let publish = |params: &str, expected: &str| {
        refused_within_10_s(
            &[
                "publish",
                "--instance",
                "cli-publish",
                "--params",
                params,
                "--timeout-s",
                "1",
            ],
            expected,
        )
    };
    // The FIFO first: before the fix it blocked (and failed here) harmlessly, where
    // /dev/zero was read until the memory ran out.
    publish(fifo.to_str().unwrap(), "not a regular file (a FIFO)");
    publish(
        big.to_str().unwrap(),
        "the file is 2097152 bytes, a parameter blob is at most 1048576",
    );
    publish(
        "/dev/zero",
        "cannot read /dev/zero: not a regular file (a character device)",
    );
    refused_within_10_s(
        &["play", "--policy", fifo.to_str().unwrap()],
        "cannot read the policy",
    );
    refused_within_10_s(&["play", "--policy", "/dev/zero"], "a character device");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn argument_errors_name_the_argument_on_one_line() {
    refused(
        &["publish"],
        "the following required arguments were not provided: --instance <INSTANCE> --params <PARAMS>",
    );
    refused(&["soak"], "--duration <DURATION>");
    refused(
        &["play", "--seed", "x"],
        "invalid value 'x' for '--seed <SEED>'",
    );
    refused(&[], "a subcommand is required");
}

#[test]
fn what_a_child_would_refuse_is_refused_before_anything_starts() {
    refused(
        &["play", "--command-deadline-us", "0"],
        "invalid value '0' for '--command-deadline-us <COMMAND_DEADLINE_US>'",
    );
    refused(
        &["play", "--command-deadline-us", "10000"],
        "--command-deadline-us",
    );
    refused(
        &["soak", "--duration", "0.0000000001s"],
        "is shorter than 1 ms",
    );
    refused(
        &["soak", "--duration", "10s", "--status-every-s", "0.001"],
        "--status-every-s 0.001 is shorter than the period (10000 us)",
    );
    refused(
        &["play", "--sim-spin-window-us", "99999999999"],
        "--sim-spin-window-us",
    );
}

#[test]
fn an_output_path_in_a_missing_directory_is_refused_before_the_run() {
    let missing = "/nonexistent-rally-dir/report.json";
    let expected = "--report /nonexistent-rally-dir/report.json: the directory /nonexistent-rally-dir does not exist";
    refused(
        &[
            "play", "--mode", "lockstep", "--throws", "1", "--report", missing,
        ],
        expected,
    );
    refused(&["soak", "--duration", "1s", "--report", missing], expected);
    refused(
        &[
            "bench",
            "--rounds",
            "10",
            "--loop-duration",
            "1s",
            "--report",
            missing,
        ],
        expected,
    );
    refused(
        &["probe", "--duration", "1s", "--report", missing],
        expected,
    );
    refused(
        &[
            "play",
            "--mode",
            "lockstep",
            "--throws",
            "1",
            "--interval-log",
            missing,
        ],
        "--interval-log /nonexistent-rally-dir/report.json: the directory",
    );
    refused(
        &["play", "--mode", "lockstep", "--report", "/tmp"],
        "--report /tmp is a directory",
    );
}

#[test]
fn a_policy_process_that_fails_at_start_up_ends_the_launch_at_once_with_its_reason() {
    let dir = std::env::temp_dir().join(format!("rally-cli-bad-policy-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.safetensors");
    std::fs::write(&bad, "not a blob").unwrap();
    for mode in ["realtime", "lockstep"] {
        let started = std::time::Instant::now();
        let out = Command::new(env!("CARGO_BIN_EXE_rally"))
            .args(["play", "--throws", "1", "--mode", mode, "--policy"])
            .arg(&bad)
            .output()
            .unwrap();
        let elapsed = started.elapsed();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{mode}: {stderr}");
        // The simulator waits 30 s for a policy process to connect; the launch must not.
        assert!(
            elapsed < std::time::Duration::from_secs(10),
            "{mode}: {elapsed:?}"
        );
        // The policy and (in realtime) the standby refuse the same blob; whichever exits first
        // is the one the launcher names.
        let last = stderr.trim_end().lines().last().unwrap_or_default();
        let named = ["rally: policy-process", "rally: standby policy-process"]
            .iter()
            .any(|who| {
                last.starts_with(&format!(
                    "{who} exited during start-up (exit status: 2): the policy "
                ))
            });
        assert!(
            named && last.contains("bad.safetensors is invalid: not a safetensors blob"),
            "{mode}: {stderr}"
        );
        assert!(!stderr.contains("no policy process connected"), "{stderr}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_ball_distribution_the_simulator_refuses_ends_the_launch_with_its_reason() {
    for mode in ["realtime", "lockstep"] {
        let out = Command::new(env!("CARGO_BIN_EXE_rally"))
            .args(["play", "--throws", "1", "--no-fifo", "--mode", mode])
            .args(["--dist", "range:0.7,0.3"])
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{mode}: {stderr}");
        let last = stderr.trim_end().lines().last().unwrap_or_default();
        assert!(
            last.starts_with("rally: sim-process failed (exit status: 2): invalid value")
                && last.contains("'--dist <DIST>'")
                && last.contains("0 <= A < B"),
            "{mode}: {stderr}"
        );
    }
}
