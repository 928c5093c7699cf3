//! Machine qualification: how long, how often and when the machine takes a core away from a
//! thread that never yields (`rally probe`), in the spirit of rt-tests' hwlatdetect.
//!
//! One thread per probed core reads the monotonic clock in a tight loop; a gap between two
//! consecutive reads is time the thread did not run (an interrupt, a kernel thread, another
//! task, or the host not running the vCPU). A sampler thread reads each CPU's steal time
//! (the hypervisor's count of time the vCPU was runnable but not run) from /proc/stat, so a
//! report can tell stalls the guest causes from stalls the host causes. Gaps that overlap on
//! every probed core point at the host or at something that stops all CPUs at once.
//!
//! The loop's figures are only those of a quiet machine: other work on the cores shows up
//! as gaps (which is the point when judging a machine, and noise otherwise).

use std::time::Duration;

use hdrhistogram::Histogram;
use serde::Serialize;

use crate::accounting::latency::Percentiles;
use crate::accounting::steal::StealSnapshot;
use crate::plumbing::clock::{NANOS_PER_SECOND, monotonic_ns, sleep_until_ns};
use crate::plumbing::realtime::{self, RealtimeRequest};
use crate::qualification::deadline_phase::{PhaseConcentration, concentration};
use crate::qualification::gaps::{GapRecorder, Stall};

/// What `recorder` saw on `core`, with the core's steal time over the same stretch.
pub fn core_report(recorder: &GapRecorder, core: usize, steal_ns: u64) -> CoreReport {
    let mut lengths =
        Histogram::<u64>::new_with_bounds(1, 3_600 * NANOS_PER_SECOND, 3).expect("valid bounds");
    for stall in &recorder.stalls {
        lengths.saturating_record(stall.length_ns);
    }
    CoreReport {
        core,
        clock_reads: recorder.reads,
        gap_ns: Percentiles::of(&recorder.gaps),
        stall_ns: Percentiles::of(&lengths),
        stalls_per_s: recorder.stall_count() as f64 / (recorder.observed_ns as f64 / 1e9).max(1e-9),
        stalls_of_1ms_or_more: recorder
            .stalls
            .iter()
            .filter(|s| s.length_ns >= 1_000_000)
            .take(LONG_STALLS_LISTED)
            .copied()
            .collect(),
        stalls: recorder.stall_count(),
        stalled_ms: recorder.stalled_ns() as f64 / 1e6,
        steal_ms: steal_ns as f64 / 1e6,
        longest: longest(&recorder.stalls, 10),
        periodic: PERIODS_CHECKED_NS
            .iter()
            .map(|&period| concentration(&recorder.stalls, recorder.origin_ns, period))
            .collect(),
    }
}

/// The `count` longest stalls, longest first.
pub fn longest(stalls: &[Stall], count: usize) -> Vec<Stall> {
    let mut sorted = stalls.to_vec();
    sorted.sort_by(|a, b| {
        b.length_ns
            .cmp(&a.length_ns)
            .then(a.start_ns.cmp(&b.start_ns))
    });
    sorted.truncate(count);
    sorted
}

/// Stalls of `first` that overlap a stall of every other list: times when all the probed
/// cores stood still together.
pub fn simultaneous(first: &[Stall], others: &[&[Stall]]) -> Vec<Stall> {
    let overlaps = |a: &Stall, b: &Stall| {
        a.start_ns < b.start_ns + b.length_ns && b.start_ns < a.start_ns + a.length_ns
    };
    first
        .iter()
        .filter(|a| {
            others
                .iter()
                .all(|list| list.iter().any(|b| overlaps(a, b)))
        })
        .copied()
        .collect()
}

/// Time between the starts of consecutive stalls of at least `min_ns`: a regular pattern
/// (a timer, a periodic host task) shows as repeated intervals.
pub fn intervals_between(stalls: &[Stall], min_ns: u64) -> Vec<u64> {
    let starts: Vec<u64> = stalls
        .iter()
        .filter(|s| s.length_ns >= min_ns)
        .map(|s| s.start_ns)
        .collect();
    starts.windows(2).map(|w| w[1] - w[0]).collect()
}

/// Each of `cores`' steal time now (0 where not reported), from one read of /proc/stat.
fn steal_of(cores: &[usize]) -> Vec<u64> {
    let now = StealSnapshot::read();
    cores.iter().map(|&c| now.cpu_ns(c).unwrap_or(0)).collect()
}

/// One second of the run in which some CPU's steal time rose.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StealSample {
    /// Seconds after the probe started.
    pub at_s: f64,
    /// Steal added since the previous sample, per probed core, milliseconds.
    pub steal_ms: Vec<f64>,
}

/// What one probed core saw.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CoreReport {
    /// The CPU number probed.
    pub core: usize,
    /// Clock reads the probe thread made.
    pub clock_reads: u64,
    /// Every gap between two clock reads.
    pub gap_ns: Percentiles,
    /// Lengths of the kept stalls.
    pub stall_ns: Percentiles,
    /// Per second of observed (spinning) time.
    pub stalls_per_s: f64,
    /// Every stall of 1 ms or more (up to a few thousand), in time order.
    pub stalls_of_1ms_or_more: Vec<Stall>,
    /// Gaps of at least the threshold.
    pub stalls: u64,
    /// Total length of the kept stalls (ms).
    pub stalled_ms: f64,
    /// The hypervisor's steal time of this CPU during the run.
    pub steal_ms: f64,
    /// The 10 longest stalls, longest first.
    pub longest: Vec<Stall>,
    /// How strongly the stalls' starts cluster at one phase of 1, 2, 4 and 10 ms on
    /// CLOCK_MONOTONIC: a timer tick shows as a share near 1 at its period (what the loop's
    /// deadline phase calibration avoids, see [`crate::qualification::deadline_phase`]).
    pub periodic: Vec<PhaseConcentration>,
}

/// Periods at which [`CoreReport::periodic`] looks for clustering.
pub const PERIODS_CHECKED_NS: [u64; 4] = [1_000_000, 2_000_000, 4_000_000, 10_000_000];

/// What `rally probe` prints and writes.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ProbeReport {
    /// How long the probe ran (s).
    pub duration_s: f64,
    /// Shortest gap counted as a stall (ns).
    pub threshold_ns: u64,
    /// One report per probed core, in the order given.
    pub cores: Vec<CoreReport>,
    /// Stalls of the first core that overlapped a stall on every other core.
    pub simultaneous_stalls: u64,
    /// The longest of those.
    pub simultaneous_longest: Vec<Stall>,
    /// Seconds between consecutive stalls of 1 ms or more on the first core.
    pub intervals_between_1ms_stalls_s: Vec<f64>,
    /// Seconds in which steal time rose, with the rise per core.
    pub steal: Vec<StealSample>,
}

/// Why the probe could not run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ProbeError {
    /// No core was given.
    NoCores,
    /// A core to probe does not exist on this machine.
    UnknownCore(usize),
    /// A core is listed twice.
    DuplicateCore(usize),
    /// A probe thread or the steal sampler panicked.
    ThreadFailed,
    /// SCHED_FIFO was asked for and refused (needs CAP_SYS_NICE).
    FifoRefused,
}

impl std::fmt::Display for ProbeError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ProbeError::NoCores => write!(f, "probe: give at least one core"),
            ProbeError::UnknownCore(core) => {
                write!(f, "probe: core {core} does not exist on this machine")
            }
            ProbeError::DuplicateCore(core) => {
                write!(f, "probe: --cores lists core {core} twice")
            }
            ProbeError::ThreadFailed => write!(f, "probe: a probe thread failed"),
            ProbeError::FifoRefused => write!(
                f,
                "probe: SCHED_FIFO was refused (needs CAP_SYS_NICE or root); run without --fifo"
            ),
        }
    }
}

impl std::error::Error for ProbeError {}

/// The affinity ids of `cores`, or why they cannot be probed.
pub fn core_ids(cores: &[usize]) -> Result<Vec<core_affinity::CoreId>, ProbeError> {
    if cores.is_empty() {
        return Err(ProbeError::NoCores);
    }
    if let Some((_, &core)) = cores
        .iter()
        .enumerate()
        .find(|&(i, core)| cores[..i].contains(core))
    {
        return Err(ProbeError::DuplicateCore(core));
    }
    let available = core_affinity::get_core_ids().unwrap_or_default();
    cores
        .iter()
        .map(|&core| {
            available
                .iter()
                .find(|c| c.id == core)
                .copied()
                .ok_or(ProbeError::UnknownCore(core))
        })
        .collect()
}

/// The report lists at most this many stalls of 1 ms or more per core.
const LONG_STALLS_LISTED: usize = 10_000;

/// Keeps at most this many stalls per core with their times.
const STALL_CAPACITY: usize = 1 << 20;

/// How the probe threads are scheduled.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ProbeScheduling {
    /// SCHED_OTHER, spinning all the time: every other runnable task shows as a stall.
    Normal,
    /// SCHED_FIFO at this priority, spinning `FIFO_DUTY` of every second and sleeping the
    /// rest, so that the kernel's RT limit (`sched_rt_runtime_us`, 95% by default) never
    /// stops it: what is left is what a real-time loop thread suffers (interrupts, higher
    /// priorities, the host). The deliberate sleeps are not counted as stalls.
    Fifo(i32),
}

/// The share of each second a SCHED_FIFO probe spins.
pub const FIFO_DUTY: f64 = 0.9;

/// Probes `cores` for `duration`, one pinned spinning thread each.
pub fn run(
    cores: &[usize],
    duration: Duration,
    threshold_ns: u64,
    scheduling: ProbeScheduling,
) -> Result<ProbeReport, ProbeError> {
    let ids = core_ids(cores)?;
    let steal_at_start: Vec<u64> = steal_of(cores);
    let origin = monotonic_ns();
    let end = origin + duration.as_nanos() as u64;
    let (recorders, steal) = std::thread::scope(|scope| {
        let probes: Vec<_> = ids
            .iter()
            .map(|&id| {
                scope.spawn(move || {
                    let fifo = match scheduling {
                        ProbeScheduling::Normal => None,
                        ProbeScheduling::Fifo(priority) => Some(priority),
                    };
                    let setup = realtime::apply(RealtimeRequest {
                        core: Some(id.id),
                        fifo_priority: fifo,
                        lock_memory: false,
                    });
                    if fifo.is_some() && setup.fifo_priority.is_none() {
                        return Err(ProbeError::FifoRefused);
                    }
                    let mut recorder = GapRecorder::new(origin, threshold_ns, STALL_CAPACITY);
                    let spin_ns = (FIFO_DUTY * NANOS_PER_SECOND as f64) as u64;
                    let mut rest_at = match fifo {
                        Some(_) => origin + spin_ns,
                        None => u64::MAX,
                    };
                    loop {
                        let now = monotonic_ns();
                        if now >= rest_at {
                            let resume = rest_at - spin_ns + NANOS_PER_SECOND;
                            sleep_until_ns(resume.min(end));
                            recorder.restart();
                            rest_at = resume + spin_ns;
                            continue;
                        }
                        recorder.observe(now);
                        if now >= end {
                            return Ok(recorder);
                        }
                    }
                })
            })
            .collect();
        // The sampler sleeps a second at a time and is not pinned: under SCHED_OTHER its
        // read of /proc/stat can show as one short stall a second on some core; under
        // SCHED_FIFO it runs in the probes' pauses.
        let steal_at_start = &steal_at_start;
        let sampler = scope.spawn(move || {
            let mut samples = Vec::new();
            let mut previous = steal_at_start.clone();
            while monotonic_ns() < end {
                std::thread::sleep(Duration::from_secs(1).min(Duration::from_nanos(
                    end.saturating_sub(monotonic_ns()).max(1),
                )));
                let now: Vec<u64> = steal_of(cores);
                if now.iter().zip(&previous).any(|(n, p)| n > p) {
                    samples.push(StealSample {
                        at_s: (monotonic_ns() - origin) as f64 / 1e9,
                        steal_ms: now
                            .iter()
                            .zip(&previous)
                            .map(|(n, p)| n.saturating_sub(*p) as f64 / 1e6)
                            .collect(),
                    });
                }
                previous = now;
            }
            samples
        });
        let recorders: Result<Vec<GapRecorder>, ProbeError> = probes
            .into_iter()
            .map(|p| {
                p.join()
                    .map_err(|_| ProbeError::ThreadFailed)
                    .and_then(|r| r)
            })
            .collect();
        let steal = sampler.join().map_err(|_| ProbeError::ThreadFailed);
        (recorders, steal)
    });
    let (recorders, steal) = (recorders?, steal?);
    let steal_at_end: Vec<u64> = steal_of(cores);
    let core_reports: Vec<CoreReport> = recorders
        .iter()
        .zip(cores)
        .zip(steal_at_end.iter().zip(&steal_at_start))
        .map(|((recorder, &core), (end, start))| {
            core_report(recorder, core, end.saturating_sub(*start))
        })
        .collect();
    let others: Vec<&[Stall]> = recorders[1..].iter().map(GapRecorder::stalls).collect();
    let together = if others.is_empty() {
        Vec::new()
    } else {
        simultaneous(recorders[0].stalls(), &others)
    };
    Ok(ProbeReport {
        duration_s: duration.as_secs_f64(),
        threshold_ns,
        cores: core_reports,
        simultaneous_stalls: together.len() as u64,
        simultaneous_longest: longest(&together, 10),
        intervals_between_1ms_stalls_s: intervals_between(recorders[0].stalls(), 1_000_000)
            .into_iter()
            .map(|ns| ns as f64 / 1e9)
            .collect(),
        steal,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stall(start_ns: u64, length_ns: u64) -> Stall {
        Stall {
            start_ns,
            length_ns,
        }
    }

    #[test]
    fn gaps_at_or_above_the_threshold_are_stalls_with_their_times() {
        let mut recorder = GapRecorder::new(1_000, 500, 2);
        for now in [1_100, 1_150, 1_700, 1_750, 2_900, 2_950, 4_000] {
            recorder.observe(now);
        }
        // Gaps: 50, 550, 50, 1150, 50, 1050; the third stall is counted, not kept.
        assert_eq!(recorder.stalls(), &[stall(150, 550), stall(750, 1_150)]);
        assert_eq!(recorder.stall_count(), 3);
        assert_eq!(recorder.stalled_ns(), 1_700);
        let report = core_report(&recorder, 3, 2_000_000);
        assert_eq!(report.clock_reads, 7);
        assert_eq!(report.gap_ns.count, 6);
        assert_eq!(report.gap_ns.max, 1_150);
        assert_eq!(report.stall_ns.count, 2);
        assert_eq!(report.stall_ns.max, 1_150);
        // 3 stalls over the 2.9 us from the first read to the last.
        assert!(
            (report.stalls_per_s - 3.0 / 2.9e-6).abs() < 1.0,
            "{}",
            report.stalls_per_s
        );
        assert!(report.stalls_of_1ms_or_more.is_empty());
        assert_eq!(report.steal_ms, 2.0);
        assert_eq!(report.longest, vec![stall(750, 1_150), stall(150, 550)]);
    }

    #[test]
    fn a_restart_does_not_count_the_pause_as_a_stall() {
        let mut recorder = GapRecorder::new(0, 500, 8);
        recorder.observe(100);
        recorder.restart();
        recorder.observe(10_000);
        recorder.observe(10_100);
        assert_eq!(recorder.stall_count(), 0);
        // 100 ns observed (the pause is not), no stall in it.
        assert_eq!(recorder.observed_ns, 100);
        assert_eq!(core_report(&recorder, 0, 0).gap_ns.count, 1);
    }

    #[test]
    fn stalls_on_every_core_at_once_are_found() {
        let first = [stall(0, 10), stall(100, 50), stall(300, 5)];
        let second = [stall(120, 100), stall(303, 1)];
        let third = [stall(140, 5), stall(250, 10)];
        assert_eq!(
            simultaneous(&first, &[&second, &third]),
            vec![stall(100, 50)]
        );
        assert_eq!(
            simultaneous(&first, &[&second]),
            vec![stall(100, 50), stall(300, 5)]
        );
        // Touching ends do not overlap.
        assert!(simultaneous(&[stall(0, 10)], &[&[stall(10, 5)]]).is_empty());
    }

    #[test]
    fn intervals_between_long_stalls_show_a_period() {
        let stalls = [
            stall(5, 2_000),
            stall(50, 10),
            stall(120_005, 3_000),
            stall(240_010, 1_000),
        ];
        assert_eq!(intervals_between(&stalls, 1_000), vec![120_000, 120_005]);
        assert!(intervals_between(&stalls, 5_000).is_empty());
    }

    #[test]
    fn bad_core_lists_are_refused_before_anything_runs() {
        assert_eq!(
            run(
                &[],
                Duration::from_millis(1),
                1_000,
                ProbeScheduling::Normal
            )
            .unwrap_err(),
            ProbeError::NoCores
        );
        assert_eq!(
            run(
                &[100_000],
                Duration::from_millis(1),
                1_000,
                ProbeScheduling::Normal
            )
            .unwrap_err(),
            ProbeError::UnknownCore(100_000)
        );
        assert_eq!(
            run(
                &[0, 0],
                Duration::from_millis(1),
                1_000,
                ProbeScheduling::Normal
            )
            .unwrap_err(),
            ProbeError::DuplicateCore(0)
        );
    }

    #[test]
    fn a_short_probe_reports_every_core() {
        let report = run(
            &[0],
            Duration::from_millis(20),
            1_000_000,
            ProbeScheduling::Normal,
        )
        .unwrap();
        assert_eq!(report.cores.len(), 1);
        assert!(report.cores[0].clock_reads > 1);
        assert_eq!(
            report.simultaneous_stalls, 0,
            "one core has nothing to overlap"
        );
    }
}
