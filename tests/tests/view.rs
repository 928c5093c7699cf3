//! `rally view` (docs/RECORDING.md, "Watch") with the real binaries: a lockstep recording
//! becomes a page whose embedded data holds every tick, and the page, opened in headless
//! Chromium with its `#selftest` hook, loads without an error, draws a non-empty frame and
//! draws another picture after the scrub bar moves; a realtime recording's misses and the
//! hot standby's answers are marked at their ticks; bad input is refused in one line with exit 2 before anything is
//! written.
//!
//! Needs Chromium (`chromium` on the PATH, or `RALLY_CHROMIUM`): `.ci/run` installs
//! Debian's. Without it the browser test fails, saying so; it does not skip.

use std::path::Path;
use std::process::{Command, Output};

use rally_tests::*;
use serde_json::Value;

fn rally(args: &[&str]) -> Output {
    Command::new(binary("rally"))
        .args(args)
        .output()
        .expect("run rally")
}

/// `rally play --record` with `extra`; its report.
fn record(
    scratch: &Scratch,
    seed: u64,
    extra: &[&str],
) -> (rally_runtime::accounting::report::RunReport, String) {
    let blob = scratch.new_blob("p.safetensors", seed);
    let recording = scratch.path_str("run.mcap");
    let report = play_recorded(&blob, &scratch.path_str("r.json"), &recording, extra);
    (report, recording)
}

/// `rally view`, which must succeed; the page's embedded data.
fn view(recording: &str, page: &str, extra: &[&str]) -> Value {
    let mut args = vec!["view", recording, "--output", page];
    args.extend(extra);
    let out = rally(&args);
    assert!(out.status.success(), "{out:?}");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.starts_with(&format!("rally view: wrote {page} (")),
        "{text}"
    );
    let html = std::fs::read_to_string(page).expect("the page was written");
    rally_view::embedded_data(&html).unwrap_or_else(|e| panic!("{page}: {e}"))
}

/// Opens `page#selftest` in headless Chromium; the JSON the page's hook wrote.
fn selftest(scratch: &Scratch, page: &str) -> Value {
    let text = rally_test_kit::chromium_selftest(Path::new(page), &scratch.path("chromium"));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("the #selftest result {text}: {e}"))
}

#[test]
fn a_recording_views_in_headless_chromium_and_scrubbing_changes_the_picture() {
    let scratch = Scratch::new("view-lockstep");
    let (report, recording) = record(
        &scratch,
        1,
        &["--mode", "lockstep", "--throws", "2", "--wait", "event"],
    );
    let page = scratch.path_str("view.html");
    let data = view(&recording, &page, &[]);
    // Every observation is a tick of the page, with both throws' episodes.
    assert_eq!(data["ticks"], report.cycles, "{}", data["source"]);
    assert!(
        data["source"]
            .as_str()
            .unwrap()
            .starts_with("lockstep recording, seed 0, 2 throws"),
        "{}",
        data["source"]
    );
    let ticks = rally_view::decode_f64s(&data, "tick").unwrap();
    assert_eq!(ticks.len() as u64, report.cycles);
    assert!(ticks.windows(2).all(|w| w[1] > w[0]), "ticks in order");
    let mut episodes = rally_view::decode_f64s(&data, "episode").unwrap();
    episodes.dedup();
    assert_eq!(episodes.len(), 2, "{episodes:?}");
    // The scene: table and net, the ball, the arm's five links and the paddle, each drawn at
    // the first tick.
    assert_eq!(data["statics"].as_array().unwrap().len(), 2);
    let shapes: Vec<&str> = data["tracks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["shape"].as_str().unwrap())
        .collect();
    assert_eq!(
        shapes,
        [
            "sphere", "cylinder", "cylinder", "cylinder", "cylinder", "cylinder", "cylinder"
        ]
    );
    let samples = rally_view::decode_f32s(&data, "samples").unwrap();
    assert_eq!(samples.len(), ticks.len() * shapes.len() * 6);
    assert!(samples[..shapes.len() * 6].iter().all(|v| v.is_finite()));
    // Lockstep has no deadline and no misses, but every answered tick has its latency.
    assert!(data["deadline_us"].is_null());
    assert!(data["marks"].as_array().unwrap().is_empty());
    let latency = rally_view::decode_f32s(&data, "latency_us").unwrap();
    assert!(latency.iter().filter(|v| v.is_finite()).count() as u64 >= report.cycles - 1);

    let result = selftest(&scratch, &page);
    assert_eq!(result["errors"], serde_json::json!([]), "{result}");
    assert_eq!(result["ticks"], report.cycles, "{result}");
    let pixels = result["first"]["pixels"].as_f64().unwrap();
    let drawn = result["first"]["drawn"].as_f64().unwrap();
    // The table alone covers more than this of the view.
    assert!(drawn > 0.01 * pixels, "{result}");
    assert_eq!(
        result["later_index"],
        (report.cycles - 1) / 2,
        "the scrub bar moved: {result}"
    );
    assert!(result["later"]["drawn"].as_f64().unwrap() > 0.01 * pixels);
    assert_eq!(result["changed"], true, "{result}");
    // Play, pressed at the first tick, moves the picture on.
    assert!(result["played_to"].as_u64().unwrap() > 0, "{result}");
}

#[test]
fn a_realtime_recordings_misses_and_deadline_are_on_the_timeline() {
    let scratch = Scratch::new("view-realtime");
    // 5 ms after the receive is past the 2 ms deadline; without the hot standby no one
    // covers for the policy, so each of those ticks is a miss (the machine may add others).
    let (report, recording) = record(
        &scratch,
        2,
        &[
            "--throws",
            "2",
            "--wait",
            "event",
            "--standby-after-us",
            "0",
            "--inject",
            "policy-delay=5ms,ticks=100..104",
        ],
    );
    let page = scratch.path_str("view.html");
    let data = view(&recording, &page, &[]);
    assert_eq!(data["ticks"], report.cycles);
    assert!(data["deadline_us"].as_f64().unwrap() > 0.0);
    let ticks = rally_view::decode_f64s(&data, "tick").unwrap();
    let marks = data["marks"].as_array().unwrap();
    let missed: Vec<u64> = marks
        .iter()
        .filter(|m| m[1] == "miss")
        .map(|m| ticks[m[0].as_u64().unwrap() as usize] as u64)
        .collect();
    assert_eq!(missed.len() as u64, report.deadline_misses, "{marks:?}");
    for tick in 100..=104 {
        assert!(missed.contains(&tick), "tick {tick} not marked: {missed:?}");
    }
    // A late answer's latency is past the deadline on the timeline.
    let latency = rally_view::decode_f32s(&data, "latency_us").unwrap();
    let index = ticks.iter().position(|&t| t == 102.0).unwrap();
    assert!(
        latency[index] as f64 > data["deadline_us"].as_f64().unwrap(),
        "{}",
        latency[index]
    );

    // --max-ticks keeps the first ticks and says so.
    let short = view(
        &recording,
        &scratch.path_str("short.html"),
        &["--max-ticks", "50"],
    );
    assert_eq!(short["ticks"], 50);
    assert!(
        short["note"].as_str().unwrap().contains("the first 50 of"),
        "{short}"
    );
}

#[test]
fn the_hot_standbys_answers_are_marked_on_the_timeline() {
    let scratch = Scratch::new("view-standby");
    // The policy holds ticks 100-104 for 5 ms; the standby answers them 500 us after their
    // observations went out, so they are not misses but the standby's.
    let (report, recording) = record(
        &scratch,
        4,
        &[
            "--throws",
            "2",
            "--wait",
            "event",
            "--standby-after-us",
            "500",
            "--inject",
            "policy-delay=5ms,ticks=100..104",
        ],
    );
    let data = view(&recording, &scratch.path_str("view.html"), &[]);
    assert_eq!(data["ticks"], report.cycles);
    let ticks = rally_view::decode_f64s(&data, "tick").unwrap();
    let marked = |kind: &str| -> Vec<u64> {
        data["marks"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|m| m[1] == kind)
            .map(|m| ticks[m[0].as_u64().unwrap() as usize] as u64)
            .collect()
    };
    let (standby, missed) = (marked("standby"), marked("miss"));
    // As many standby marks as the ticks the report says the standby answered in time, as
    // many miss marks as misses; on a loaded machine the standby can be late too, so each
    // held tick is the standby's or a miss.
    assert_eq!(standby.len() as u64, report.standby_answers, "{standby:?}");
    assert_eq!(missed.len() as u64, report.deadline_misses, "{missed:?}");
    assert!(report.standby_answers > 0);
    for tick in 100..=104 {
        assert!(
            standby.contains(&tick) || missed.contains(&tick),
            "tick {tick} is neither the standby's nor a miss: {standby:?} {missed:?}"
        );
    }
}

#[test]
fn bad_input_is_refused_in_one_line_with_exit_2_and_nothing_written() {
    let scratch = Scratch::new("view-bad");
    let (_, recording) = record(&scratch, 3, &["--mode", "lockstep", "--throws", "1"]);
    let bytes = std::fs::read(&recording).unwrap();
    let truncated = scratch.path_str("truncated.mcap");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let text = scratch.path_str("text.mcap");
    std::fs::write(&text, b"not an mcap file\n").unwrap();
    let missing = scratch.path_str("missing.mcap");
    let page = scratch.path_str("view.html");
    let no_dir = scratch.path_str("no-such-dir/view.html");
    for (args, expected) in [
        // The output is checked before the recording is read.
        (
            vec!["view", &missing, "--output", &no_dir],
            "--output".to_string(),
        ),
        (
            vec!["view", &recording, "--output", &no_dir],
            "does not exist".into(),
        ),
        (
            vec!["view", &missing, "--output", &page],
            "cannot read the recording".into(),
        ),
        (
            vec!["view", &truncated, "--output", &page],
            "is truncated".into(),
        ),
        (
            vec!["view", &text, "--output", &page],
            "is not an MCAP file".into(),
        ),
        (
            vec!["view", &recording, "--output", &page, "--max-ticks", "0"],
            "--max-ticks".into(),
        ),
        (vec!["view", &recording], "--output".into()),
        (
            vec!["view", &recording, "--output", &recording],
            "is the recording itself".into(),
        ),
    ] {
        let out = rally(&args);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {stderr}");
        assert_eq!(stderr.lines().count(), 1, "{args:?}: {stderr}");
        assert!(
            stderr.starts_with("rally: ") && stderr.contains(&expected),
            "{args:?}: {stderr}"
        );
        assert!(!Path::new(&page).exists(), "{args:?} wrote a page");
    }
    assert_eq!(
        std::fs::read(&recording).unwrap(),
        bytes,
        "the recording is intact"
    );
}
