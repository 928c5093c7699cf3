//! The hypervisor's steal time: how long each vCPU was runnable but not run, from the `cpuN`
//! lines of /proc/stat. On a VM it tells a stall the host caused from one the guest caused,
//! which is the first question about a missed deadline there.
//!
//! Read only off the hot path (a file read is several syscalls): by `rally probe`'s sampler,
//! by the status line's writer thread, and at the start and the end of a run.

use serde::{Deserialize, Serialize};

use crate::plumbing::clock::NANOS_PER_SECOND;

/// Per-CPU steal time in nanoseconds from the text of /proc/stat (`cpuN` lines; the 8th
/// number is steal, in USER_HZ ticks).
pub fn parse_steal_ns(proc_stat: &str, user_hz: u64) -> Vec<(usize, u64)> {
    proc_stat
        .lines()
        .filter_map(|line| {
            let rest = line.strip_prefix("cpu")?;
            let (index, fields) = rest.split_once(' ')?;
            let cpu: usize = index.parse().ok()?;
            let steal: u64 = fields.split_whitespace().nth(7)?.parse().ok()?;
            Some((cpu, steal * (NANOS_PER_SECOND / user_hz.max(1))))
        })
        .collect()
}

/// Every CPU's steal time at one moment; empty where the kernel does not report it.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct StealSnapshot {
    per_cpu_ns: Vec<(usize, u64)>,
}

impl StealSnapshot {
    /// Reads /proc/stat now.
    pub fn read() -> Self {
        // SAFETY: sysconf has no preconditions.
        let user_hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as u64;
        std::fs::read_to_string("/proc/stat")
            .map(|text| Self::from_proc_stat(&text, user_hz))
            .unwrap_or_default()
    }

    /// Parses `/proc/stat`'s per-CPU lines, whose steal column counts `user_hz` ticks per second.
    pub fn from_proc_stat(proc_stat: &str, user_hz: u64) -> Self {
        Self {
            per_cpu_ns: parse_steal_ns(proc_stat, user_hz),
        }
    }

    /// The steal time of `cpu`, if reported.
    pub fn cpu_ns(&self, cpu: usize) -> Option<u64> {
        self.per_cpu_ns
            .iter()
            .find(|(c, _)| *c == cpu)
            .map(|&(_, ns)| ns)
    }

    /// The steal added on each CPU since `earlier` (CPUs in both snapshots only).
    pub fn since(&self, earlier: &StealSnapshot) -> Vec<CpuSteal> {
        self.per_cpu_ns
            .iter()
            .filter_map(|&(cpu, now)| {
                let before = earlier.cpu_ns(cpu)?;
                Some(CpuSteal {
                    cpu,
                    steal_ms: now.saturating_sub(before) as f64 / 1e6,
                })
            })
            .collect()
    }
}

/// One CPU's steal time over a stretch of a run.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CpuSteal {
    /// The CPU number, as `/proc/stat` names it (`cpuN`).
    pub cpu: usize,
    /// Steal time of that CPU over the stretch (ms).
    pub steal_ms: f64,
}

/// "cpu0 20 ms, cpu1 30 ms" (with each CPU's share of `over_s` when it is given), or
/// "not reported".
pub fn steal_summary(steal: &[CpuSteal], over_s: Option<f64>) -> String {
    if steal.is_empty() {
        return "not reported".into();
    }
    steal
        .iter()
        .map(|s| match over_s {
            Some(seconds) if seconds > 0.0 => format!(
                "cpu{} {:.0} ms ({:.3}%)",
                s.cpu,
                s.steal_ms,
                s.steal_ms / (seconds * 10.0)
            ),
            _ => format!("cpu{} {:.0} ms", s.cpu, s.steal_ms),
        })
        .collect::<Vec<_>>()
        .join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;

    const AT_START: &str = "cpu  10 0 10 500 0 0 0 7 0 0\n\
                            cpu0 5 0 5 250 0 0 0 3 0 0\n\
                            cpu1 5 0 5 250 0 0 0 4 0 0\n\
                            intr 1 2 3\n";
    const LATER: &str = "cpu  20 0 20 900 0 0 0 19 0 0\n\
                         cpu0 10 0 10 450 0 0 0 5 0 0\n\
                         cpu1 10 0 10 450 0 0 0 14 0 0\n";

    #[test]
    fn steal_is_read_per_cpu_from_proc_stat() {
        assert_eq!(
            parse_steal_ns(AT_START, 100),
            vec![(0, 30_000_000), (1, 40_000_000)],
            "the aggregate `cpu` line is not a CPU; steal is the 8th number, in 1/USER_HZ s"
        );
        assert!(
            parse_steal_ns("cpu0 1 2 3\n", 100).is_empty(),
            "a line without a steal field gives nothing"
        );
    }

    #[test]
    fn steal_since_an_earlier_snapshot_is_per_cpu_and_never_negative() {
        let start = StealSnapshot::from_proc_stat(AT_START, 100);
        let later = StealSnapshot::from_proc_stat(LATER, 100);
        assert_eq!(
            later.since(&start),
            vec![
                CpuSteal {
                    cpu: 0,
                    steal_ms: 20.0
                },
                CpuSteal {
                    cpu: 1,
                    steal_ms: 100.0
                }
            ]
        );
        assert!(start.since(&later).iter().all(|s| s.steal_ms == 0.0));
        assert!(
            later.since(&StealSnapshot::default()).is_empty(),
            "a CPU missing from the earlier snapshot has no steal to report"
        );
    }

    #[test]
    fn the_summary_gives_each_cpu_and_its_share_of_the_run() {
        let steal = [
            CpuSteal {
                cpu: 0,
                steal_ms: 20.0,
            },
            CpuSteal {
                cpu: 1,
                steal_ms: 100.0,
            },
        ];
        assert_eq!(
            steal_summary(&steal, Some(10.0)),
            "cpu0 20 ms (0.200%), cpu1 100 ms (1.000%)"
        );
        assert_eq!(steal_summary(&steal, None), "cpu0 20 ms, cpu1 100 ms");
        assert_eq!(steal_summary(&[], Some(1.0)), "not reported");
    }
}
