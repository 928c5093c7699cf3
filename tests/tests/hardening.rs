//! Issue 24's hardening, with the real processes: the report is kept current on disk so that
//! a killed simulator leaves it, a killed standby is a fault, and the report gives the
//! resident memory of every process.

use std::time::Duration;

use rally_runtime::accounting::report::{Fault, ReportState, RunReport};
use rally_tests::{GENEROUS, Proc, Scratch};

/// The pid of the child of `launcher` whose command line is `binary` (with `--standby` or
/// not, as `standby` says).
fn child_of(launcher: i32, binary: &str, standby: bool) -> Option<i32> {
    let tasks = std::fs::read_dir(format!("/proc/{launcher}/task")).ok()?;
    tasks
        .flatten()
        .filter_map(|task| std::fs::read_to_string(task.path().join("children")).ok())
        .flat_map(|text| {
            text.split_whitespace()
                .filter_map(|p| p.parse::<i32>().ok())
                .collect::<Vec<_>>()
        })
        .find(|pid| {
            let argv = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
            let argv: Vec<&[u8]> = argv.split(|b| *b == 0).collect();
            argv.first().is_some_and(|a| a.ends_with(binary.as_bytes()))
                && argv.contains(&b"--standby".as_slice()) == standby
        })
}

/// Polls the report at `path` until it parses and `condition` holds of it.
fn wait_for_report(path: &str, condition: impl Fn(&RunReport) -> bool) -> Option<RunReport> {
    let started = std::time::Instant::now();
    while started.elapsed() < GENEROUS {
        if let Ok(report) = RunReport::read_json(std::path::Path::new(path))
            && condition(&report)
        {
            return Some(report);
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    None
}

fn soak(scratch: &Scratch, blob: &str, report: &str, duration: &str) -> Proc {
    Proc::spawn(
        "rally",
        &[
            "soak",
            "--policy",
            blob,
            "--report",
            report,
            "--report-every-s",
            "1",
            "--status-every-s",
            "1",
            "--no-fifo",
            "--instance",
            scratch.instance_name().as_str(),
            "--duration",
            duration,
        ],
    )
}

#[test]
fn a_killed_simulator_leaves_its_report_in_progress_up_to_the_last_seconds() {
    let scratch = Scratch::new("kill-sim-report");
    let blob = scratch.new_blob("p.safetensors", 5);
    let report = scratch.path_str("r.json");
    let mut rally = soak(&scratch, &blob, &report, "300s");
    let seen = wait_for_report(&report, |r| r.cycles > 0)
        .expect("the report was not written while the run went on");
    assert_eq!(seen.state, ReportState::InProgress);
    let sim = child_of(rally.pid(), "sim-process", false).expect("the simulator runs");
    // SAFETY: kill touches no memory of ours.
    unsafe { libc::kill(sim, libc::SIGKILL) };
    let (status, _, err) = rally.finish(GENEROUS);
    assert_eq!(status.code(), Some(1), "{err}");
    let left = rally_tests::read_report(&report);
    assert_eq!(left.state, ReportState::InProgress);
    assert!(
        left.cycles >= seen.cycles && left.cycles > 0,
        "{}",
        left.cycles
    );
    assert!(left.written_unix_s > 0.0);
    assert!(!left.intervals.is_empty());
    assert!(left.latency_ns.tick_lateness.max > 0);
    // The launcher added the memory it had sampled to what the simulator left.
    assert!(
        left.memory.iter().any(|m| m.role == "simulator"),
        "{:?}",
        left.memory
    );
    // No temporary file is left next to it.
    let entries: Vec<_> = std::fs::read_dir(scratch.path(""))
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|name| name.starts_with("r.json."))
        .collect();
    assert!(entries.is_empty(), "{entries:?}");
}

#[test]
fn a_killed_standby_is_a_fault_in_the_report() {
    let scratch = Scratch::new("kill-standby");
    let blob = scratch.new_blob("p.safetensors", 5);
    let report = scratch.path_str("r.json");
    let mut rally = soak(&scratch, &blob, &report, "8s");
    wait_for_report(&report, |r| r.cycles > 50).expect("the run did not start");
    let standby = child_of(rally.pid(), "policy-process", true).expect("the standby runs");
    // SAFETY: kill touches no memory of ours.
    unsafe { libc::kill(standby, libc::SIGKILL) };
    let (status, _, err) = rally.finish(GENEROUS);
    assert!(status.success(), "{err}");
    let report = rally_tests::read_report(&report);
    assert_eq!(report.state, ReportState::Complete);
    let lost: Vec<_> = report
        .faults
        .iter()
        .filter(|f| matches!(f, Fault::StandbyLost { .. }))
        .collect();
    assert!(!lost.is_empty(), "no standby_lost in {:?}", report.faults);
    // Killed, it never answers again: the last fault about it is its loss.
    let last = report
        .faults
        .iter()
        .rfind(|f| matches!(f, Fault::StandbyLost { .. } | Fault::StandbyResumed { .. }));
    assert!(
        matches!(last, Some(Fault::StandbyLost { tick, .. }) if *tick > 50),
        "{last:?}"
    );
}

#[test]
fn the_report_gives_the_resident_memory_of_every_process() {
    let scratch = Scratch::new("memory-report");
    let blob = scratch.new_blob("p.safetensors", 5);
    let report = scratch.path_str("r.json");
    let mut rally = soak(&scratch, &blob, &report, "5s");
    let (_, err) = rally.finish_ok();
    let report = rally_tests::read_report(&report);
    for role in ["simulator", "policy", "standby", "launcher"] {
        let memory = report
            .memory
            .iter()
            .find(|m| m.role == role)
            .unwrap_or_else(|| panic!("no {role} in {:?}", report.memory));
        // Each is a process of at least a few MiB that has not grown to gigabytes.
        assert!(
            (1024..4 << 20).contains(&memory.peak_kib),
            "{role}: {memory:?}"
        );
        assert!(memory.samples >= 1 && memory.pid > 0, "{role}: {memory:?}");
        assert!(memory.first_kib <= memory.peak_kib && memory.last_kib <= memory.peak_kib);
        assert!(memory.slope_kib_per_h.is_finite());
    }
    // The status lines give every process's memory, not the simulator's alone.
    let status = err
        .lines()
        .find(|l| l.starts_with('[') && l.contains("| rss ") && l.contains("launcher"))
        .unwrap_or_else(|| panic!("no status line with every process:\n{err}"));
    let memory = status.split("| rss ").nth(1).unwrap_or_default();
    for role in ["simulator", "policy", "standby"] {
        assert!(memory.contains(role), "{status}");
    }
}

#[test]
fn a_stopped_standby_is_lost_then_resumed_in_the_report() {
    let scratch = Scratch::new("stop-standby");
    let blob = scratch.new_blob("p.safetensors", 5);
    let report = scratch.path_str("r.json");
    let mut rally = soak(&scratch, &blob, &report, "8s");
    let before = wait_for_report(&report, |r| r.cycles > 50).expect("the run did not start");
    let standby = child_of(rally.pid(), "policy-process", true).expect("the standby runs");
    // SAFETY: kill touches no memory of ours.
    unsafe { libc::kill(standby, libc::SIGSTOP) };
    std::thread::sleep(Duration::from_secs(1));
    // SAFETY: as above; the standby is rally's child, alive (stopped) until the run ends.
    unsafe { libc::kill(standby, libc::SIGCONT) };
    let (status, _, err) = rally.finish(GENEROUS);
    assert!(status.success(), "{err}");
    let report = rally_tests::read_report(&report);
    // Lost during the stop (after the report seen before it), then answering again: 1 s is
    // 100 ticks, of which the loss is declared within a few.
    let lost = report
        .faults
        .iter()
        .position(|f| matches!(f, Fault::StandbyLost { tick, .. } if *tick >= before.cycles))
        .unwrap_or_else(|| panic!("no standby_lost in {:?}", report.faults));
    assert!(
        report.faults[lost..]
            .iter()
            .any(|f| matches!(f, Fault::StandbyResumed { lost_ticks, .. } if *lost_ticks >= 50)),
        "{:?}",
        report.faults
    );
}

#[test]
fn a_bad_report_interval_is_refused_in_one_line_before_anything_starts() {
    let scratch = Scratch::new("bad-report-every");
    let blob = scratch.new_blob("p.safetensors", 5);
    let report = scratch.path_str("r.json");
    for bad in ["0", "-1", "nan", "inf", "1e300"] {
        let mut rally = Proc::spawn(
            "rally",
            &[
                "play",
                "--policy",
                &blob,
                "--report",
                &report,
                "--report-every-s",
                bad,
                "--instance",
                scratch.instance_name().as_str(),
            ],
        );
        let (status, _, err) = rally.finish(GENEROUS);
        assert_eq!(status.code(), Some(2), "--report-every-s {bad}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{err}");
        assert!(err.contains("--report-every-s"), "{err}");
        assert!(
            !std::path::Path::new(&report).exists(),
            "a run started: {err}"
        );
    }
}
