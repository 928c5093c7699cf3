//! What the `trainer` binary's test files share: running the binary and judging its exit.
//! Each test binary uses only some of this module.
#![allow(dead_code)]

use std::path::Path;
use std::process::{Command, Output};

/// Runs `trainer` with `args` and returns its output, whatever its exit.
pub fn trainer(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_trainer"))
        .args(args)
        .output()
        .expect("trainer runs")
}

/// [`trainer`] that must succeed.
pub fn trainer_ok(args: &[&str]) -> Output {
    let output = trainer(args);
    assert!(
        output.status.success(),
        "trainer {args:?}: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    output
}

/// Bad input: exit code 2 and one line on stderr that contains `needle`.
pub fn assert_bad_input(output: &Output, needle: &str) {
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(2), "stderr: {stderr}");
    assert!(stderr.contains(needle), "{needle:?} not in {stderr:?}");
    assert_eq!(stderr.trim_end().lines().count(), 1, "one line: {stderr:?}");
    assert!(!stderr.contains("panicked"));
}

/// Writes `text` to `dir/name` and returns the path as a string.
pub fn write(dir: &Path, name: &str, text: &str) -> String {
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path.to_str().unwrap().to_string()
}

/// A small experiment that trains in well under a second (4 updates of 4 directions).
pub const SMALL: &str = r#"
name = "small"
seed = 5

[policy]
architecture = { kind = "cnn", channels = [8, 12, 8], gated = [true, true, false] }
init_scale = 0.5

[es]
directions = 4
sigma = 0.03
repeats = 1
top_directions = 2
shaping = "centered_rank"
state_normalization = true
optimizer = { kind = "adam", learning_rate = 0.02 }

[training]
updates = 4
threads = 2
checkpoint_every = 1
check_every = 2
check_episodes = 8

[[stages]]
name = "only"
ball = "forehand"
rewards = { st = 1.0, dtr = 0.3, v = 0.1 }
"#;
