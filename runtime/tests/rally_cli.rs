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
    refused(&["launch"], "unrecognized subcommand");
}
