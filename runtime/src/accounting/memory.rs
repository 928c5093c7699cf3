//! The resident memory of a run's processes over time, as `rally` samples it from /proc (off
//! the control threads: the launcher's own thread reads it), for the report's `memory` and
//! the soak's status line.

use std::collections::BTreeMap;
use std::path::Path;

use crate::accounting::report::ProcessMemory;

/// The resident set of process `pid` (VmRSS of /proc/PID/status), KiB; None once it is gone.
pub fn resident_kib(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    status
        .lines()
        .find_map(|line| line.strip_prefix("VmRSS:"))?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

/// The role of a process whose argument vector is `argv` in a run on `instance`: simulator,
/// policy or standby, or None if it is not one of that instance's (a policy restarted by
/// hand or by a supervisor is found again by its `--instance`).
pub fn role_of(argv: &[String], instance: &str) -> Option<&'static str> {
    let binary = Path::new(argv.first()?).file_name()?.to_str()?;
    let on_instance = argv
        .windows(2)
        .any(|pair| pair[0] == "--instance" && pair[1] == instance);
    if !on_instance {
        return None;
    }
    match binary {
        "sim-process" => Some("simulator"),
        "policy-process" if argv.iter().any(|a| a == "--standby") => Some("standby"),
        "policy-process" => Some("policy"),
        _ => None,
    }
}

/// The processes of the run on `instance` (from every /proc/PID/cmdline), with their roles.
pub fn instance_processes(instance: &str) -> Vec<(u32, &'static str)> {
    let Ok(entries) = std::fs::read_dir("/proc") else {
        return Vec::new();
    };
    let mut found: Vec<(u32, &'static str)> = entries
        .flatten()
        .filter_map(|entry| {
            let pid: u32 = entry.file_name().to_str()?.parse().ok()?;
            let cmdline = std::fs::read(entry.path().join("cmdline")).ok()?;
            let argv: Vec<String> = cmdline
                .split(|b| *b == 0)
                .filter(|a| !a.is_empty())
                .map(|a| String::from_utf8_lossy(a).into_owned())
                .collect();
            Some((pid, role_of(&argv, instance)?))
        })
        .collect();
    found.sort_unstable();
    found
}

/// One process's samples.
#[derive(Debug, Clone, Default)]
struct Series {
    /// (seconds since the log started, KiB).
    samples: Vec<(f64, u64)>,
}

/// Every process's resident memory over a run.
#[derive(Debug, Default)]
pub struct MemoryLog {
    series: BTreeMap<(&'static str, u32), Series>,
    /// The newest sample's time, and the processes it found.
    latest: (f64, Vec<(&'static str, u32, u64)>),
}

impl MemoryLog {
    /// Records one round of samples at `t_s`: `(role, pid, KiB)` of every live process.
    pub fn record(&mut self, t_s: f64, round: Vec<(&'static str, u32, u64)>) {
        for &(role, pid, kib) in &round {
            self.series
                .entry((role, pid))
                .or_default()
                .samples
                .push((t_s, kib));
        }
        self.latest = (t_s, round);
    }

    /// Each process's first, peak and last sample and slope, by role then pid.
    pub fn summary(&self) -> Vec<ProcessMemory> {
        self.series
            .iter()
            .filter_map(|(&(role, pid), series)| {
                let first = *series.samples.first()?;
                let last = *series.samples.last()?;
                Some(ProcessMemory {
                    role: role.to_string(),
                    pid,
                    samples: series.samples.len() as u64,
                    first_s: first.0,
                    last_s: last.0,
                    first_kib: first.1,
                    peak_kib: series.samples.iter().map(|s| s.1).max()?,
                    last_kib: last.1,
                    slope_kib_per_h: slope_per_hour(&series.samples),
                })
            })
            .collect()
    }

    /// "simulator 21.3, policy 14.0, standby 13.9, launcher 3.1 MiB": the newest sample of
    /// each live process (empty before the first).
    pub fn status(&self) -> String {
        let parts: Vec<String> = self
            .latest
            .1
            .iter()
            .map(|(role, _, kib)| format!("{role} {:.1}", *kib as f64 / 1024.0))
            .collect();
        if parts.is_empty() {
            String::new()
        } else {
            format!("{} MiB", parts.join(", "))
        }
    }
}

/// The least-squares slope of `(seconds, KiB)` samples, KiB per hour (0 with fewer than two
/// samples or no time between them).
pub fn slope_per_hour(samples: &[(f64, u64)]) -> f64 {
    let n = samples.len() as f64;
    if samples.len() < 2 {
        return 0.0;
    }
    let mean_t = samples.iter().map(|s| s.0).sum::<f64>() / n;
    let mean_k = samples.iter().map(|s| s.1 as f64).sum::<f64>() / n;
    let (mut covariance, mut variance) = (0.0, 0.0);
    for &(t, k) in samples {
        covariance += (t - mean_t) * (k as f64 - mean_k);
        variance += (t - mean_t) * (t - mean_t);
    }
    if variance == 0.0 {
        0.0
    } else {
        covariance / variance * 3600.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn argv(args: &[&str]) -> Vec<String> {
        args.iter().map(|a| a.to_string()).collect()
    }

    #[test]
    fn processes_are_known_by_binary_instance_and_standby_flag() {
        let sim = argv(&["/x/sim-process", "serve", "--instance", "a"]);
        let policy = argv(&["policy-process", "serve", "--instance", "a"]);
        let standby = argv(&["/y/policy-process", "serve", "--standby", "--instance", "a"]);
        assert_eq!(role_of(&sim, "a"), Some("simulator"));
        assert_eq!(role_of(&policy, "a"), Some("policy"));
        assert_eq!(role_of(&standby, "a"), Some("standby"));
        assert_eq!(role_of(&policy, "b"), None);
        assert_eq!(role_of(&argv(&["bash", "--instance", "a"]), "a"), None);
        assert_eq!(role_of(&argv(&["policy-process", "--instance"]), "a"), None);
    }

    #[test]
    fn the_summary_gives_first_peak_last_and_slope_per_process() {
        let mut log = MemoryLog::default();
        // 1 KiB more per 36 s is 100 KiB per hour.
        for i in 0..5u64 {
            log.record(
                i as f64 * 36.0,
                vec![("policy", 7, 1000 + i), ("simulator", 3, 2000)],
            );
        }
        log.record(180.0, vec![("simulator", 3, 2000)]);
        let summary = log.summary();
        assert_eq!(summary.len(), 2);
        let policy = summary.iter().find(|m| m.role == "policy").unwrap();
        assert_eq!(
            (
                policy.samples,
                policy.first_kib,
                policy.peak_kib,
                policy.last_kib
            ),
            (5, 1000, 1004, 1004)
        );
        assert!((policy.slope_kib_per_h - 100.0).abs() < 1e-9, "{policy:?}");
        let simulator = summary.iter().find(|m| m.role == "simulator").unwrap();
        assert_eq!((simulator.samples, simulator.last_s), (6, 180.0));
        assert_eq!(simulator.slope_kib_per_h, 0.0);
        assert_eq!(log.status(), "simulator 2.0 MiB");
    }

    #[test]
    fn this_process_has_a_resident_set() {
        assert!(resident_kib(std::process::id()).is_some_and(|kib| kib > 0));
        assert_eq!(resident_kib(u32::MAX), None);
    }
}
