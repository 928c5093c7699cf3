//! The stroke picture (`stroke_paths`): the shipped hierarchical policy returns a ball with
//! each stroke and both are drawn; bad arguments are one-line errors.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn root() -> &'static Path {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
}

fn stroke_paths(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_stroke_paths"))
        .args(args)
        .output()
        .expect("stroke_paths runs")
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rally-stroke-paths-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

#[test]
fn the_shipped_hierarchical_policy_draws_a_forehand_and_a_backhand_return() {
    let policy = root().join("policies/hierarchical.safetensors");
    let svg = scratch("strokes.svg");
    let run = stroke_paths(&[policy.to_str().unwrap(), svg.to_str().unwrap()]);
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(stdout.contains("Forehand return"), "{stdout}");
    assert!(stdout.contains("Backhand return"), "{stdout}");
    let picture = std::fs::read_to_string(&svg).unwrap();
    assert!(picture.starts_with("<svg") && picture.trim_end().ends_with("</svg>"));
    // The table and net in two views (4 lines), then paddle and ball in two views for
    // each of the two returns (8), and a hit dot per view and return (4).
    assert_eq!(picture.matches("<polyline").count(), 12, "{picture}");
    assert_eq!(picture.matches("<circle").count(), 4);
    // The same seed draws the same returns.
    let again = scratch("again.svg");
    assert!(
        stroke_paths(&[policy.to_str().unwrap(), again.to_str().unwrap()])
            .status
            .success()
    );
    assert_eq!(std::fs::read(&svg).unwrap(), std::fs::read(&again).unwrap());
}

#[test]
fn bad_arguments_exit_2_with_one_line_naming_the_problem() {
    let out = scratch("never.svg");
    let out = out.to_str().unwrap();
    let policy = root().join("policies/default.safetensors");
    let policy = policy.to_str().unwrap();
    for (args, names) in [
        (vec![], "usage"),
        (vec![policy, out, "sideways"], "sideways"),
        (vec![policy, out, "full", "-3"], "-3"),
        (
            vec!["/nonexistent/p.safetensors", out],
            "/nonexistent/p.safetensors",
        ),
    ] {
        let run = stroke_paths(&args);
        let stderr = String::from_utf8_lossy(&run.stderr);
        assert_eq!(run.status.code(), Some(2), "{args:?}: {stderr}");
        assert_eq!(stderr.trim_end().lines().count(), 1, "{args:?}: {stderr}");
        assert!(stderr.contains(names), "{args:?}: {stderr}");
    }
}
