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
    let out = Command::new(env!("CARGO_BIN_EXE_rally"))
        .args(["probe", "--cores", "0", "--duration", "200ms", "--report"])
        .arg(&path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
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
