//! The run report the simulator writes (JSON) and the launcher reads.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use shm_schemas::frames::FRAME_JOINT_COUNT;
use shm_schemas::hash::Fnv1a;

use crate::accounting::latency::LatencySummary;
use crate::accounting::misses::{MissCauseCounts, MissedTick};
use crate::accounting::slowest_ticks::SlowTick;
use crate::accounting::steal::{CpuSteal, steal_summary};
use crate::plumbing::pacer::Mode;
use crate::plumbing::realtime::RealtimeSetup;

/// Something that went wrong during a run and was handled.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Fault {
    /// The policy missed `LOST_AFTER_MISSES` consecutive ticks; the simulator applies the safe
    /// command until it answers again.
    PolicyLost {
        /// Tick at which the policy was declared lost.
        tick: u64,
        /// Last tick the policy answered in time (None if it never did).
        last_answered_tick: Option<u64>,
    },
    /// A lost policy answered in time again.
    PolicyResumed {
        /// First tick answered again.
        tick: u64,
        /// Ticks between loss and resumption.
        lost_ticks: u64,
    },
    /// The simulator removed the iceoryx2 resources of dead nodes.
    DeadNodesCleaned {
        /// Tick of the cleanup.
        tick: u64,
        /// Nodes removed.
        nodes: u64,
    },
    /// The policy's output was not finite (`command_flags::OUTPUT_NAN`) or its backend
    /// refused to act (`command_flags::BACKEND_REFUSED`), so the policy process sent the safe
    /// command in its place: the robot was held, not driven. One fault per run of
    /// consecutive replaced outputs; `replaced_outputs` counts every one.
    PolicyOutputReplaced {
        /// First tick of the run.
        tick: u64,
    },
    /// The hot standby stopped answering: [`crate::loops::standby::StandbyLink::answering`]
    /// turned false (more ticks that gave it its chance went unanswered than it ever leaves
    /// when alive), so it was killed or stopped. Ticks are no longer handed over to it.
    StandbyLost {
        /// Tick at which it was declared lost.
        tick: u64,
        /// The newest observation it had answered (None if it never answered).
        last_answered_tick: Option<u64>,
    },
    /// A lost standby (or one restarted in its place) answered again.
    StandbyResumed {
        /// Tick at which it counted as answering again.
        tick: u64,
        /// Ticks between loss and resumption.
        lost_ticks: u64,
    },
    /// The world's state became non-finite; the episode was ended as a failure.
    StateNan {
        /// Tick at which it was detected.
        tick: u64,
        /// The episode.
        episode: u64,
    },
}

/// What the scheduler granted, as reported.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct RealtimeReport {
    /// Core the simulator's control thread ran on.
    pub pinned_core: Option<usize>,
    /// SCHED_FIFO priority in effect.
    pub fifo_priority: Option<i32>,
    /// Whether memory was locked.
    pub memory_locked: bool,
    /// What was refused.
    pub warnings: Vec<String>,
}

impl From<&RealtimeSetup> for RealtimeReport {
    fn from(setup: &RealtimeSetup) -> Self {
        Self {
            pinned_core: setup.pinned_core,
            fifo_priority: setup.fifo_priority,
            memory_locked: setup.memory_locked,
            warnings: setup.warnings.clone(),
        }
    }
}

/// Where the realtime deadlines were put (`--phase-calibration-ms`, [`crate::qualification::deadline_phase`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DeadlinePhaseReport {
    /// How long the simulator's control thread spun to find the stalls.
    pub calibration_ms: u64,
    /// Stalls (gaps of 10 us or more) it saw.
    pub calibration_stalls: u64,
    /// Deadlines fall at this offset modulo the period on CLOCK_MONOTONIC.
    pub phase_us: f64,
    /// Stall hits within 100 us of that phase during the calibration (stalls x 10 us bins;
    /// 0 when a 200 us stall-free stretch was found).
    pub stalls_near_phase: u64,
}

/// Whether a report is a run's final account or one kept current while it ran.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ReportState {
    /// Written at the end of the run.
    #[default]
    Complete,
    /// Rewritten every `--report-every-s` while the run goes on: a run whose simulator was
    /// killed leaves this one. It holds the counts, the faults, the intervals and the latency
    /// of the intervals written so far; the slowest ticks, the misses one by one, the
    /// hashes and the injection's account are filled only at the end.
    InProgress,
}

/// The resident memory of one process of a run over time (`rally` samples
/// /proc/PID/status's VmRSS of every process of the instance, off the control threads).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProcessMemory {
    /// simulator, policy, standby or launcher.
    pub role: String,
    /// The process (a restarted policy or standby is another process).
    pub pid: u32,
    /// Samples taken.
    pub samples: u64,
    /// Seconds after the launcher started sampling of the first and the last sample.
    pub first_s: f64,
    /// Of the last.
    pub last_s: f64,
    /// Resident memory at the first sample, KiB.
    pub first_kib: u64,
    /// The most of any sample, KiB.
    pub peak_kib: u64,
    /// At the last sample, KiB.
    pub last_kib: u64,
    /// Least-squares slope of the samples, KiB per hour (0 with fewer than two samples): a
    /// flat process has one near 0.
    pub slope_kib_per_h: f64,
}

/// One interval of a run, as the report's `intervals` gives it: where in a long run the misses
/// came, and what the host took from each CPU at the same time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IntervalRecord {
    /// End of the interval, seconds after the run started.
    pub end_s: f64,
    /// Length of the interval (s).
    pub length_s: f64,
    /// Ticks and deadline misses in the interval.
    pub cycles: u64,
    /// Deadline misses in the interval.
    pub deadline_misses: u64,
    /// p99 of the ticks in the interval (0 if none).
    pub end_to_end_p99_ns: u64,
    /// p99 of the ticks' lateness (wake-up minus deadline) in the interval (ns, 0 if none).
    pub tick_lateness_p99_ns: u64,
    /// The hypervisor's steal time of each CPU since the previous interval's record.
    pub host_steal: Vec<CpuSteal>,
}

/// The simulator's account of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunReport {
    /// Whether the run had ended when this was written ([`ReportState`]).
    #[serde(default)]
    pub state: ReportState,
    /// When this was written, seconds since the Unix epoch.
    #[serde(default)]
    pub written_unix_s: f64,
    /// Frame schema version.
    pub schema_version: u32,
    /// Instance name.
    pub instance: String,
    /// Pacing mode.
    pub mode: Mode,
    /// Run seed.
    pub seed: u64,
    /// The simulated robot's model, as the simulator describes it (motor model, contacts).
    #[serde(default)]
    pub robot_model: String,
    /// Ticks run.
    pub cycles: u64,
    /// Episodes finished.
    pub throws: u64,
    /// Episodes in which the paddle hit the ball.
    pub hits: u64,
    /// Episodes in which the ball was returned onto the opponent's side.
    pub successes: u64,
    /// successes / throws.
    pub success_rate: f64,
    /// Episodes returned by the rules (one bounce, then the opponent's half first).
    #[serde(default)]
    pub legal_successes: u64,
    /// legal_successes / throws.
    #[serde(default)]
    pub legal_success_rate: f64,
    /// hits / throws.
    pub hit_rate: f64,
    /// Ticks whose matching command the simulator had not received by the command deadline
    /// (observation publish time + `command_deadline_us`; lockstep: + the lockstep
    /// timeout); they stepped with the safe command. See [`crate::accounting::cadence`].
    pub deadline_misses: u64,
    /// Commands that arrived after their command deadline (discarded).
    pub late_commands: u64,
    /// None in lockstep or with `--phase-calibration-ms 0`.
    #[serde(default)]
    pub deadline_phase: Option<DeadlinePhaseReport>,
    /// Rehearsal frames sent before deadlines (`--rehearsal-lead-us`) and answers to them
    /// received (an answer that comes after its tick's observation is counted too).
    #[serde(default)]
    pub rehearsals: u64,
    /// Answers to those rehearsal frames received.
    #[serde(default)]
    pub rehearsal_answers: u64,
    /// Ticks the hot standby answered in time because the policy had not
    /// (`--standby-after-us`): not deadline misses, since the robot had a command.
    #[serde(default)]
    pub standby_answers: u64,
    /// Ticks handed over to the standby (the policy had not answered by the hand-over and the
    /// standby was answering); those it did not answer in time are deadline misses.
    #[serde(default)]
    pub standby_hand_overs: u64,
    /// Of those, the ticks whose policy answer had not left by the command deadline: the
    /// misses the standby prevented (on the others the policy was later than the hand-over
    /// but would have been in time).
    #[serde(default)]
    pub standby_rescued: u64,
    /// Why the policy was later than the hand-over to the standby on those ticks (the
    /// hand-over is their deadline here; [`crate::accounting::misses::MissCause`]), and the first
    /// [`crate::accounting::misses::MISSES_KEPT`] of them.
    #[serde(default)]
    pub standby_covered_causes: MissCauseCounts,
    /// The first [`crate::accounting::misses::MISSES_KEPT`] of those ticks, one by one.
    #[serde(default)]
    pub standby_covered: Vec<MissedTick>,
    /// Commands with non-finite velocities (replaced by the safe command).
    pub invalid_commands: u64,
    /// Commands the policy process itself replaced by the safe command because the
    /// policy's output was not finite or its backend refused to act.
    #[serde(default)]
    pub replaced_outputs: u64,
    /// Tick deadlines that got no tick because the loop was more than a period behind
    /// (missed cycles).
    #[serde(default)]
    pub skipped_periods: u64,
    /// Ticks whose work ran past the next tick's deadline (overrun cycles).
    #[serde(default)]
    pub overrun_ticks: u64,
    /// Ticks the simulator woke at least `command_deadline_us` after their tick deadline: a
    /// cadence fault of the simulator, not by itself a deadline miss (the policy's budget
    /// runs from the publish time), so it may exceed `deadline_misses`.
    pub late_wakeups: u64,
    /// Parameter swaps seen (changes of the commands' parameter hash).
    pub param_swaps: u64,
    /// Hash of the parameters of the last command (hex), None if no command arrived.
    pub policy_hash: Option<String>,
    /// FNV-1a hash (hex) of the sequence of applied commands: equal streams, equal hash.
    pub command_stream_hash: String,
    /// Faults in order.
    pub faults: Vec<Fault>,
    /// Faults beyond the report's capacity (counted only).
    pub faults_dropped: u64,
    /// Latency percentiles, nanoseconds.
    pub latency_ns: LatencySummary,
    /// The answered ticks with the longest end-to-end times (at most
    /// [`crate::accounting::slowest_ticks::SLOWEST_KEPT`]), slowest first, with each phase's share.
    #[serde(default)]
    pub slowest_ticks: Vec<SlowTick>,
    /// `deadline_misses` by cause ([`crate::accounting::misses::MissCause`]): whose failure each was.
    #[serde(default)]
    pub miss_causes: MissCauseCounts,
    /// The first [`crate::accounting::misses::MISSES_KEPT`] misses, in tick order, each with its cause and
    /// its late answer's times.
    #[serde(default)]
    pub misses: Vec<MissedTick>,
    /// Wall time of the run, seconds.
    pub duration_s: f64,
    /// Control period, microseconds.
    pub period_us: u64,
    /// Command deadline after the tick deadline, microseconds.
    pub command_deadline_us: u64,
    /// The simulator's scheduling.
    pub realtime: RealtimeReport,
    /// The hypervisor's steal time of each CPU over the run (/proc/stat, 10 ms resolution;
    /// empty where the kernel reports none): time the host did not run a vCPU that had work.
    #[serde(default)]
    pub host_steal: Vec<CpuSteal>,
    /// Every interval of a run with a status line or an interval log (`--interval-s`; empty
    /// otherwise): its ticks, misses, p99s and the host's steal.
    #[serde(default)]
    pub intervals: Vec<IntervalRecord>,
    /// With `--record`: the file and what the recorder kept and dropped (null otherwise).
    #[serde(default)]
    pub recording: Option<RecordingReport>,
    /// With `--inject`: the faults, the ticks they fell on and the misses on those ticks
    /// (null otherwise).
    #[serde(default)]
    pub injection: Option<InjectionReport>,
    /// Resident memory of every process of the run over time, added by `rally` (empty for
    /// a `sim-process serve` run on its own).
    #[serde(default)]
    pub memory: Vec<ProcessMemory>,
}

/// What `--inject` did to a run (docs/RUNTIME.md, "Injected faults").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InjectionReport {
    /// The faults' seed.
    pub seed: u64,
    /// The faults, as given.
    pub faults: Vec<String>,
    /// Ticks whose policy answer the plan held back (delays and stalls).
    pub policy_held_ticks: u64,
    /// Ticks whose policy answer the plan dropped.
    pub dropped_command_ticks: u64,
    /// Ticks the simulator was made to wake late for (realtime).
    pub sim_late_ticks: u64,
    /// Deadline misses on ticks a fault fell on (`injected` in `misses`).
    pub injected_misses: u64,
    /// The machine's own: the other misses.
    pub other_misses: u64,
}

/// What a run's recording holds (`--record`, docs/RECORDING.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordingReport {
    /// The MCAP file.
    pub path: String,
    /// Records the control thread queued.
    pub recorded: u64,
    /// Records dropped because the recorder's queue was full (the tick went on).
    pub dropped: u64,
    /// MCAP messages written.
    pub messages: u64,
    /// The file's size, bytes.
    pub bytes: u64,
}

impl RunReport {
    /// Writes the report as pretty JSON, atomically: into a temporary file in the same
    /// directory, then renamed over `path`, so that a reader (or a kill) never finds half a
    /// report.
    pub fn write_json(&self, path: &Path) -> std::io::Result<()> {
        let text = serde_json::to_string_pretty(self).map_err(std::io::Error::other)?;
        write_atomically(path, (text + "\n").as_bytes())
    }

    /// Reads a report written by [`RunReport::write_json`].
    pub fn read_json(path: &Path) -> Result<Self, ReadReportError> {
        let text = std::fs::read_to_string(path).map_err(|source| ReadReportError::Read {
            path: path.to_owned(),
            source,
        })?;
        serde_json::from_str(&text).map_err(|source| ReadReportError::Malformed {
            path: path.to_owned(),
            source,
        })
    }

    /// "; the hot standby answered 3 ticks ... (3 policy not polling); without it 2 would have
    /// been misses", or
    /// nothing if it answered none.
    pub fn standby_note(&self) -> String {
        if self.standby_answers == 0 {
            return String::new();
        }
        let plural =
            |n: u64, one: &'static str, many: &'static str| if n == 1 { one } else { many };
        format!(
            "; the hot standby answered {} {} the policy had not answered by the hand-over ({}); without it {} would have been {}",
            self.standby_answers,
            plural(self.standby_answers, "tick", "ticks"),
            self.standby_covered_causes.summary(),
            self.standby_rescued,
            plural(self.standby_rescued, "a miss", "misses")
        )
    }

    /// "; 10 of them injected (--inject policy-delay=5ms,ticks=50..59)", or nothing in a run
    /// without `--inject`: which misses the run was given on purpose.
    pub fn injection_note(&self) -> String {
        match &self.injection {
            Some(injection) => format!(
                "; {} of them injected (--inject {})",
                injection.injected_misses,
                injection.faults.join(" --inject ")
            ),
            None => String::new(),
        }
    }

    /// A few human-readable lines.
    pub fn summary_text(&self) -> String {
        format!(
            "{} run on instance {}: {} cycles in {:.1} s, {} throws, hit rate {:.3}, success rate {:.3}, legal {:.3}\n\
             deadline misses {}, late commands {}, parameter swaps {}, faults {}, rehearsals {} ({} answered)\n\
             misses by cause: {}{}\n\
             cadence: {} late wake-ups (>= the command budget), {} overrun ticks, {} skipped periods\n\
             host steal: {}\n\
             policy hash {}, command stream hash {}",
            match self.mode {
                Mode::Realtime => "realtime",
                Mode::Lockstep => "lockstep",
            },
            self.instance,
            self.cycles,
            self.duration_s,
            self.throws,
            self.hit_rate,
            self.success_rate,
            self.legal_success_rate,
            self.deadline_misses,
            self.late_commands,
            self.param_swaps,
            self.faults.len() as u64 + self.faults_dropped,
            self.rehearsals,
            self.rehearsal_answers,
            self.miss_causes.summary(),
            self.standby_note(),
            self.late_wakeups,
            self.overrun_ticks,
            self.skipped_periods,
            steal_summary(&self.host_steal, Some(self.duration_s)),
            self.policy_hash.as_deref().unwrap_or("-"),
            self.command_stream_hash,
        )
    }
}

/// Writes `bytes` to a temporary file next to `path` and renames it over `path`.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let name = path
        .file_name()
        .ok_or_else(|| std::io::Error::other(format!("{} names no file", path.display())))?;
    let mut temporary = name.to_os_string();
    temporary.push(format!(".tmp-{}", std::process::id()));
    let temporary = path.with_file_name(temporary);
    std::fs::write(&temporary, bytes)?;
    std::fs::rename(&temporary, path).inspect_err(|_| {
        let _ = std::fs::remove_file(&temporary);
    })
}

/// Seconds since the Unix epoch, now.
pub fn unix_now_s() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// Refuses an output file (`--report`, `--interval-log`) that could not be written at the
/// end of a run: one in a directory that does not exist, or a path that is a directory.
/// Checked before the run, so a typing error does not cost the run.
pub fn check_output_path(flag: &'static str, path: &Path) -> Result<(), OutputPathError> {
    if path.is_dir() {
        return Err(OutputPathError::IsDirectory {
            flag,
            path: path.to_owned(),
        });
    }
    match path.parent() {
        Some(dir) if !dir.as_os_str().is_empty() && !dir.is_dir() => {
            Err(OutputPathError::NoDirectory {
                flag,
                path: path.to_owned(),
            })
        }
        _ => Ok(()),
    }
}

/// Why [`RunReport::read_json`] could not read a report.
#[derive(Debug)]
pub enum ReadReportError {
    /// The file could not be read.
    Read {
        /// The report.
        path: PathBuf,
        /// What reading it said.
        source: std::io::Error,
    },
    /// The file is not a report's JSON.
    Malformed {
        /// The report.
        path: PathBuf,
        /// What parsing it said.
        source: serde_json::Error,
    },
}

impl std::fmt::Display for ReadReportError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Read { path, source } => {
                write!(f, "cannot read report {}: {source}", path.display())
            }
            Self::Malformed { path, source } => {
                write!(f, "report {} is malformed: {source}", path.display())
            }
        }
    }
}

impl std::error::Error for ReadReportError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Self::Read { source, .. } => Some(source),
            Self::Malformed { source, .. } => Some(source),
        }
    }
}

/// An output file a run could not write at its end ([`check_output_path`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum OutputPathError {
    /// The path is a directory.
    IsDirectory {
        /// The option.
        flag: &'static str,
        /// The path.
        path: PathBuf,
    },
    /// The path's directory does not exist.
    NoDirectory {
        /// The option.
        flag: &'static str,
        /// The path.
        path: PathBuf,
    },
}

impl std::fmt::Display for OutputPathError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::IsDirectory { flag, path } => {
                write!(f, "{flag} {} is a directory", path.display())
            }
            Self::NoDirectory { flag, path } => write!(
                f,
                "{flag} {}: the directory {} does not exist",
                path.display(),
                path.parent().map_or(Path::new(""), |dir| dir).display()
            ),
        }
    }
}

impl std::error::Error for OutputPathError {}

/// A 64-bit hash as 16 hex digits.
pub fn hex_hash(hash: u64) -> String {
    format!("{hash:016x}")
}

/// FNV-1a over the applied command stream (tick number and velocity bits), allocation-free.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StreamHash(Fnv1a);

impl StreamHash {
    /// The hash of the empty stream.
    pub fn new() -> Self {
        Self(Fnv1a::new())
    }

    fn add_bytes(&mut self, bytes: [u8; 8]) {
        self.0.write(&bytes);
    }

    /// Adds one applied command.
    pub fn add(&mut self, tick: u64, velocities: &[f64; FRAME_JOINT_COUNT]) {
        self.add_bytes(tick.to_le_bytes());
        for v in velocities {
            self.add_bytes(v.to_bits().to_le_bytes());
        }
    }

    /// The hash so far.
    pub fn value(&self) -> u64 {
        self.0.value()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_stream_hash_sees_every_bit_and_the_order() {
        let mut a = StreamHash::new();
        let mut b = StreamHash::new();
        a.add(0, &[1.0; 8]);
        b.add(0, &[1.0; 8]);
        assert_eq!(a, b);
        let mut c = b;
        c.add(1, &[0.0; 8]);
        let mut d = b;
        d.add(1, &[-0.0; 8]);
        assert_ne!(c, d, "the sign bit of zero must count");
        let mut e = StreamHash::new();
        e.add(1, &[1.0; 8]);
        assert_ne!(e, a, "the tick number must count");
    }

    #[test]
    fn faults_serialize_with_a_kind_tag() {
        let json = serde_json::to_string(&Fault::PolicyLost {
            tick: 12,
            last_answered_tick: Some(10),
        })
        .unwrap();
        assert_eq!(
            json,
            r#"{"kind":"policy_lost","tick":12,"last_answered_tick":10}"#
        );
    }
}
