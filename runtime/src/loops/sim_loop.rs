//! The simulator side of the loop: owns the clock, publishes observations, waits for the
//! matching command until the command deadline, applies it (or the safe command) and steps
//! the world. Generic over [`SimBackend`] so that it knows nothing about physics.

use std::ops::RangeInclusive;
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::mpsc::SyncSender;
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::sample_mut::SampleMut;
use shm_schemas::frames::{
    CommandFrame, FRAME_JOINT_COUNT, InstanceName, ObservationFrame, SAFE_VELOCITIES,
    SCHEMA_VERSION, command_flags, observation_flags,
};

use crate::accounting::cadence::{Cadence, TickTimes};
use crate::accounting::interval_log::{
    IntervalLogError, IntervalLogger, LoopCounters, ProgressReport,
};
use crate::accounting::latency::{LatencySet, Metric, format_table};
use crate::accounting::misses::MissLog;
use crate::accounting::report::{
    DeadlinePhaseReport, Fault, InjectionReport, OutputPathError, RealtimeReport, ReportState,
    RunReport, StreamHash, check_output_path, hex_hash, unix_now_s,
};
use crate::accounting::slowest_ticks::{SlowTick, SlowestTicks, slowest_ticks_table};
use crate::accounting::steal::StealSnapshot;
use crate::loops::inject::InjectPlan;
use crate::loops::rehearsal::{MAX_REHEARSALS, RehearsalFitError, RehearsalLeads};
use crate::loops::standby::StandbyLink;
use crate::plumbing::clock::{
    RangeOptionError, SecondsOptionError, monotonic_ns, range_option, seconds_option, spin_until_ns,
};
use crate::plumbing::ipc::{self, DEFAULT_CONNECT_TIMEOUT_S, Ipc, IpcError, TransportError};
pub use crate::plumbing::pacer::Mode;
use crate::plumbing::pacer::{Pacer, SPIN_WINDOW_US_RANGE, Wakeup};
use crate::plumbing::realtime::{self, RealtimeRequest, RealtimeRequestError, RealtimeSetup};
use crate::plumbing::shutdown;
use crate::qualification::deadline_phase;
use crate::record::recorder::{
    LoopRecord, RecordError, RecordTap, Recorder, RecordingSetup, RecordingSummary, SceneSource,
};

/// How long a lockstep tick waits for the recorder to free a queue slot before dropping the
/// record: far longer than the recorder takes to drain a chunk, short enough that a dead
/// recorder does not hang the run.
const LOCKSTEP_RECORD_PATIENCE: std::time::Duration = std::time::Duration::from_secs(1);

/// The robot and ball state the simulator publishes: the contract's observation.
pub use shm_schemas::Observation;

/// The result of one simulator step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimStep {
    /// State after the step.
    pub state: Observation,
    /// Whether the episode is over.
    pub done: bool,
}

/// How an episode ended, as the run report counts it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct EpisodeScore {
    /// The paddle hit the ball.
    pub hit: bool,
    /// The returned ball landed on the opponent's side.
    pub success: bool,
    /// A return by the rules (one bounce on the robot's half, then the opponent's half
    /// first).
    pub legal_success: bool,
}

/// A world the serve loop can drive. `step` is called once per tick and must not allocate,
/// lock or make syscalls.
pub trait SimBackend {
    /// Why the world could not start an episode.
    type Error: std::error::Error + Send + Sync + 'static;
    /// Starts an episode whose randomness comes from `episode_seed` only; an error ends the
    /// run ([`SimServeError::Backend`] holds it).
    fn reset(&mut self, episode_seed: u64) -> Result<Observation, Self::Error>;
    /// Applies joint velocities for one control period.
    fn step(&mut self, velocities: &[f64; FRAME_JOINT_COUNT]) -> SimStep;
    /// The outcome of the episode that just ended.
    fn episode_score(&self) -> EpisodeScore;
    /// One line naming the world's model, for the run report (called once, off the hot
    /// path).
    fn model_description(&self) -> String {
        String::new()
    }
    /// What the world adds to a recording for a viewer (the scene's channels), computed on
    /// the recorder thread from each observation; None records frames only.
    fn recording_scene(&self) -> Option<Box<dyn SceneSource>> {
        None
    }
}

/// The longest run a `--duration` asks for (`sim-process serve`, `rally soak`, `rally
/// probe`, `rally bench --loop-duration`): 30 days.
pub const MAX_RUN_DURATION: Duration = Duration::from_secs(30 * 24 * 3600);

/// The shortest: 1 ms (a shorter value would round to nothing on its way to a child
/// process, which would then refuse it).
pub const MIN_RUN_DURATION: Duration = Duration::from_millis(1);

/// The control period, microseconds: the contract's 100 Hz.
pub const DEFAULT_PERIOD_US: u64 = 10_000;

/// The periods the simulator runs, microseconds.
pub const PERIOD_US_RANGE: RangeInclusive<u64> = 100..=1_000_000;

/// How long after its observation went out a command may arrive and still count,
/// microseconds.
pub const DEFAULT_COMMAND_DEADLINE_US: u64 = 2_000;

/// The longest `--phase-calibration-ms`.
pub const MAX_PHASE_CALIBRATION_MS: u64 = 10_000;

/// The lockstep timeouts the simulator takes, milliseconds.
pub const LOCKSTEP_TIMEOUT_MS_RANGE: RangeInclusive<u64> = 1..=3_600_000;

/// The default lockstep timeout, milliseconds.
pub const DEFAULT_LOCKSTEP_TIMEOUT_MS: u64 = 1_000;

/// The default length of one interval of the interval log and the status line, seconds.
pub const DEFAULT_INTERVAL_S: f64 = 1.0;

/// How often the report is rewritten while the run goes on, seconds (`--report-every-s`).
pub const DEFAULT_REPORT_EVERY_S: f64 = 5.0;

/// The default number of throws (episodes) of a run.
pub const DEFAULT_THROWS: u64 = 10;

/// The command-line names of the options a [`SimLoopConfig`] check can name that a
/// launcher may spell differently (`rally` has `--sim-spin-window-us` and
/// `--status-every-s`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SimFlagNames {
    /// [`SimLoopConfig::spin_window_us`].
    pub spin_window: &'static str,
    /// [`SimLoopConfig::interval_s`].
    pub interval: &'static str,
}

impl SimFlagNames {
    /// `sim-process serve`'s names.
    pub const SIM_PROCESS: Self = Self {
        spin_window: "--spin-window-us",
        interval: "--interval-s",
    };
}

/// What a simulator run is: the plain config of [`SimLoop`] (`sim-process serve`'s options,
/// [`crate::cli::SimServeArgs`], convert into it). Check it with [`SimLoopConfig::validate`].
#[derive(Debug, Clone, PartialEq)]
pub struct SimLoopConfig {
    /// Instance name: the setup's services are rally/v<schema>/<instance>/...
    pub instance: InstanceName,
    /// Pacing mode.
    pub mode: Mode,
    /// Episodes (throws) to run; 0 runs until `duration` or a stop signal.
    pub throws: u64,
    /// Stop after this long, whatever the number of throws.
    pub duration: Option<Duration>,
    /// Run seed; episode seeds are derived from it ([`episode_seed`]).
    pub seed: u64,
    /// Control period, microseconds.
    pub period_us: u64,
    /// Realtime: a command arriving later than this after its observation was published is
    /// a miss, microseconds.
    pub command_deadline_us: u64,
    /// Realtime: sleep until this long before each deadline, then spin, microseconds.
    pub spin_window_us: u64,
    /// Realtime: when before each deadline to rehearse the exchange.
    pub rehearsal_lead_us: RehearsalLeads,
    /// Realtime: how long to spin before the first tick to place the deadlines away from
    /// periodic stalls, milliseconds (0: no calibration).
    pub phase_calibration_ms: u64,
    /// Realtime: hand a tick the policy has not answered this long after its observation
    /// went out to the hot standby, microseconds (None: no standby).
    pub standby_after_us: Option<u64>,
    /// Lockstep: a command not received within this long is a miss, milliseconds.
    pub lockstep_timeout_ms: u64,
    /// How long to wait for the policy process to connect before the first tick, seconds.
    pub connect_timeout_s: f64,
    /// Write the JSON run report here.
    pub report: Option<PathBuf>,
    /// Rewrite the report, marked in progress, this often while the run goes on, seconds
    /// (at the end of the first interval past it, off the control thread).
    pub report_every_s: f64,
    /// Write an HdrHistogram interval log here.
    pub interval_log: Option<PathBuf>,
    /// Length of one interval of the interval log and the status line, seconds.
    pub interval_s: f64,
    /// Print a status line every interval.
    pub status: bool,
    /// Record the run to this MCAP file ([`crate::record`]).
    pub record: Option<PathBuf>,
    /// The policy blob to attach to the recording.
    pub record_policy: Option<PathBuf>,
    /// Where the swapped-in blobs are to be found for the recording (the policy's
    /// `--archive-accepted`).
    pub record_swaps_from: Option<PathBuf>,
    /// Lockstep: emulate the policy's `--inject` faults here (the policy process is given
    /// none): a tick whose planned hold reaches the command deadline, or whose answer is to
    /// be dropped, is a miss and the world gets the safe command, as in realtime, without
    /// anyone sleeping, so that the run is deterministic.
    pub emulate_policy_faults: bool,
    /// `--inject`: the run's timing faults ([`crate::loops::inject`]); the simulator applies
    /// `sim-late` and marks the ticks every fault falls on.
    pub inject: Vec<String>,
    /// Their seed.
    pub inject_seed: u64,
    /// Scheduling of the control thread.
    pub realtime: RealtimeRequest,
}

impl SimLoopConfig {
    /// A run of `sim-process serve`'s defaults on `instance`.
    pub fn new(instance: InstanceName) -> Self {
        Self {
            instance,
            mode: Mode::Realtime,
            throws: DEFAULT_THROWS,
            duration: None,
            seed: 0,
            period_us: DEFAULT_PERIOD_US,
            command_deadline_us: DEFAULT_COMMAND_DEADLINE_US,
            spin_window_us: DEFAULT_SIM_SPIN_WINDOW_US,
            rehearsal_lead_us: RehearsalLeads::DEFAULT,
            phase_calibration_ms: DEFAULT_PHASE_CALIBRATION_MS,
            standby_after_us: None,
            lockstep_timeout_ms: DEFAULT_LOCKSTEP_TIMEOUT_MS,
            connect_timeout_s: DEFAULT_CONNECT_TIMEOUT_S,
            report: None,
            report_every_s: DEFAULT_REPORT_EVERY_S,
            interval_log: None,
            interval_s: DEFAULT_INTERVAL_S,
            status: false,
            record: None,
            record_policy: None,
            record_swaps_from: None,
            emulate_policy_faults: false,
            inject: Vec::new(),
            inject_seed: 0,
            realtime: RealtimeRequest::default(),
        }
    }

    /// Every check of the config that needs no world and no shared memory, as the message
    /// of [`SimServeError::InvalidArguments`], naming `sim-process serve`'s options.
    /// [`SimLoop::new`] runs it first; `rally` runs it ([`SimLoopConfig::validate_naming`])
    /// on the config it passes on, before it starts anything.
    pub fn validate(&self) -> Result<(), SimConfigError> {
        self.validate_naming(&SimFlagNames::SIM_PROCESS)
    }

    /// [`SimLoopConfig::validate`], naming the options a launcher spells differently as
    /// `flags` does.
    pub fn validate_naming(&self, flags: &SimFlagNames) -> Result<(), SimConfigError> {
        range_option("--period-us", self.period_us, &PERIOD_US_RANGE)?;
        range_option(
            "--command-deadline-us",
            self.command_deadline_us,
            &(1..=u64::MAX),
        )?;
        range_option(
            flags.spin_window,
            self.spin_window_us,
            &SPIN_WINDOW_US_RANGE,
        )?;
        range_option(
            "--phase-calibration-ms",
            self.phase_calibration_ms,
            &(0..=MAX_PHASE_CALIBRATION_MS),
        )?;
        range_option(
            "--lockstep-timeout-ms",
            self.lockstep_timeout_ms,
            &LOCKSTEP_TIMEOUT_MS_RANGE,
        )?;
        self.realtime.validate()?;
        if let Some(duration) = self.duration
            && !(MIN_RUN_DURATION..=MAX_RUN_DURATION).contains(&duration)
        {
            return Err(SimConfigError::Duration(duration));
        }
        if self.throws == 0 && self.duration.is_none() {
            return Err(SimConfigError::EndlessRun);
        }
        let interval = seconds_option(flags.interval, self.interval_s)?;
        if interval < Duration::from_micros(self.period_us) {
            return Err(SimConfigError::IntervalShorterThanPeriod {
                flag: flags.interval,
                interval_s: self.interval_s,
                period_us: self.period_us,
            });
        }
        seconds_option("--connect-timeout-s", self.connect_timeout_s)?;
        seconds_option("--report-every-s", self.report_every_s)?;
        self.rehearsal_lead_us
            .check_fits(self.spin_window_us, flags.spin_window)?;
        if let Some(after) = self.standby_after_us {
            if after == 0 {
                return Err(SimConfigError::StandbyAfterZero);
            }
            if self.mode == Mode::Lockstep {
                return Err(SimConfigError::StandbyInLockstep);
            }
            if after >= self.command_deadline_us {
                return Err(SimConfigError::StandbyAfterPastDeadline {
                    standby_after_us: after,
                    command_deadline_us: self.command_deadline_us,
                });
            }
        }
        if self.command_deadline_us >= self.period_us {
            return Err(SimConfigError::DeadlinePastPeriod {
                command_deadline_us: self.command_deadline_us,
                period_us: self.period_us,
            });
        }
        if let Some(path) = &self.report {
            check_output_path("--report", path)?;
        }
        if let Some(path) = &self.interval_log {
            check_output_path("--interval-log", path)?;
        }
        if let Some(path) = &self.record {
            check_output_path("--record", path)?;
        }
        InjectPlan::parse(self.inject_seed, &self.inject).map_err(SimConfigError::Inject)?;
        if self.record_policy.is_some() && self.record.is_none() {
            return Err(SimConfigError::RecordPolicyWithoutRecord);
        }
        if self.emulate_policy_faults && self.mode != Mode::Lockstep {
            return Err(SimConfigError::EmulationInRealtime);
        }
        Ok(())
    }
}

/// Why a [`SimLoopConfig`] is refused ([`SimLoopConfig::validate`]): each names the
/// offending option.
#[derive(Debug, Clone, PartialEq)]
pub enum SimConfigError {
    /// An integer option is out of its range.
    Range(RangeOptionError),
    /// An option in seconds is out of its range.
    Seconds(SecondsOptionError),
    /// The scheduling request is refused.
    Realtime(RealtimeRequestError),
    /// A rehearsal lead does not fit in the spin window.
    Rehearsal(RehearsalFitError),
    /// An output file could not be written at the end of the run.
    OutputPath(OutputPathError),
    /// An `--inject` option is malformed (the parser's message).
    Inject(String),
    /// `--duration` is outside [`MIN_RUN_DURATION`] to [`MAX_RUN_DURATION`].
    Duration(Duration),
    /// `--throws 0` without `--duration`.
    EndlessRun,
    /// The interval is shorter than the period.
    IntervalShorterThanPeriod {
        /// The interval's option.
        flag: &'static str,
        /// The interval, seconds.
        interval_s: f64,
        /// The period, microseconds.
        period_us: u64,
    },
    /// `--standby-after-us 0`.
    StandbyAfterZero,
    /// `--standby-after-us` in a lockstep run.
    StandbyInLockstep,
    /// `--emulate-policy-faults` in a realtime run (where the policy injects them itself).
    EmulationInRealtime,
    /// `--standby-after-us` is not shorter than `--command-deadline-us`.
    StandbyAfterPastDeadline {
        /// `--standby-after-us`.
        standby_after_us: u64,
        /// `--command-deadline-us`.
        command_deadline_us: u64,
    },
    /// `--command-deadline-us` is not shorter than the period.
    DeadlinePastPeriod {
        /// `--command-deadline-us`.
        command_deadline_us: u64,
        /// The period, microseconds.
        period_us: u64,
    },
    /// `--record-policy` without `--record`.
    RecordPolicyWithoutRecord,
}

impl std::fmt::Display for SimConfigError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Range(e) => e.fmt(f),
            Self::Seconds(e) => e.fmt(f),
            Self::Realtime(e) => e.fmt(f),
            Self::Rehearsal(e) => e.fmt(f),
            Self::OutputPath(e) => e.fmt(f),
            Self::Inject(e) => f.write_str(e),
            Self::Duration(duration) => write!(
                f,
                "--duration {duration:?} is outside 1 ms to 30 days, the runs this takes"
            ),
            Self::EndlessRun => write!(
                f,
                "--throws 0 needs --duration: a run with neither limit would never end"
            ),
            Self::IntervalShorterThanPeriod {
                flag,
                interval_s,
                period_us,
            } => write!(
                f,
                "{flag} {interval_s:?} is shorter than the period ({period_us} us)"
            ),
            Self::StandbyAfterZero => write!(f, "--standby-after-us must be at least 1"),
            Self::StandbyInLockstep => write!(
                f,
                "--standby-after-us is for realtime runs: lockstep waits for the policy's every answer"
            ),
            Self::StandbyAfterPastDeadline {
                standby_after_us,
                command_deadline_us,
            } => write!(
                f,
                "--standby-after-us {standby_after_us} must be shorter than --command-deadline-us {command_deadline_us}"
            ),
            Self::DeadlinePastPeriod {
                command_deadline_us,
                period_us,
            } => write!(
                f,
                "--command-deadline-us {command_deadline_us} must be shorter than the period ({period_us} us)"
            ),
            Self::RecordPolicyWithoutRecord => write!(f, "--record-policy needs --record"),
            Self::EmulationInRealtime => write!(
                f,
                "--emulate-policy-faults needs --mode lockstep (a realtime policy injects its faults itself)"
            ),
        }
    }
}

impl std::error::Error for SimConfigError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Self::Range(e) => Some(e),
            Self::Seconds(e) => Some(e),
            Self::Realtime(e) => Some(e),
            Self::Rehearsal(e) => Some(e),
            Self::OutputPath(e) => Some(e),
            _ => None,
        }
    }
}

impl From<RangeOptionError> for SimConfigError {
    fn from(e: RangeOptionError) -> Self {
        Self::Range(e)
    }
}

impl From<SecondsOptionError> for SimConfigError {
    fn from(e: SecondsOptionError) -> Self {
        Self::Seconds(e)
    }
}

impl From<RealtimeRequestError> for SimConfigError {
    fn from(e: RealtimeRequestError) -> Self {
        Self::Realtime(e)
    }
}

impl From<RehearsalFitError> for SimConfigError {
    fn from(e: RehearsalFitError) -> Self {
        Self::Rehearsal(e)
    }
}

impl From<OutputPathError> for SimConfigError {
    fn from(e: OutputPathError) -> Self {
        Self::OutputPath(e)
    }
}

/// How the line `sim-process serve` prints once its policy process (and hot standby)
/// connected and its loop starts begins: `rally` watches for it, since a policy process that
/// exits before it ends the launch.
pub const RUNNING_LINE: &str = "sim-process: running";

/// Why `sim-process serve` stopped with an error.
#[derive(Debug)]
pub enum SimServeError {
    /// Options that contradict each other.
    InvalidArguments(SimConfigError),
    /// `--record-policy`'s blob could not be read.
    RecordPolicy(PathBuf, std::io::Error),
    /// iceoryx2 set-up failed (including "a simulator already runs on this instance").
    Ipc(IpcError),
    /// No policy process connected within the connect timeout.
    PolicyNeverConnected {
        /// The timeout, seconds.
        timeout_s: f64,
    },
    /// `--standby-after-us` was given and no hot standby connected within the connect
    /// timeout (the policy did).
    StandbyNeverConnected {
        /// The timeout, seconds.
        timeout_s: f64,
    },
    /// The simulator's world produced an error (the backend's own error,
    /// [`SimBackend::Error`]).
    Backend(Box<dyn std::error::Error + Send + Sync + 'static>),
    /// Sending or receiving a frame failed.
    Transport(TransportError),
    /// The dead-node cleaner's thread could not be started.
    Cleaner(std::io::Error),
    /// The interval log failed.
    IntervalLog(IntervalLogError),
    /// The report could not be written.
    Report(PathBuf, std::io::Error),
    /// The recording failed.
    Record(RecordError),
}

impl std::fmt::Display for SimServeError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::InvalidArguments(e) => write!(f, "invalid arguments: {e}"),
            Self::RecordPolicy(path, e) => {
                write!(
                    f,
                    "invalid arguments: --record-policy {}: {e}",
                    path.display()
                )
            }
            Self::Ipc(e) => e.fmt(f),
            Self::PolicyNeverConnected { timeout_s } => write!(
                f,
                "no policy process connected within {timeout_s} s (start `policy-process serve` with the same --instance)"
            ),
            Self::StandbyNeverConnected { timeout_s } => write!(
                f,
                "no hot standby connected within {timeout_s} s (start `policy-process serve --standby` with the same --instance, or leave out --standby-after-us)"
            ),
            Self::Backend(e) => write!(f, "simulator error: {e}"),
            Self::Transport(e) => write!(f, "shared-memory transport failed: {e}"),
            Self::Cleaner(e) => write!(
                f,
                "shared-memory transport failed: start the dead-node cleaner: {e}"
            ),
            Self::IntervalLog(e) => e.fmt(f),
            Self::Report(path, e) => write!(f, "cannot write the report {}: {e}", path.display()),
            Self::Record(e) => e.fmt(f),
        }
    }
}

impl std::error::Error for SimServeError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Self::InvalidArguments(e) => Some(e),
            Self::RecordPolicy(_, e) => Some(e),
            Self::Ipc(e) => Some(e),
            Self::PolicyNeverConnected { .. } | Self::StandbyNeverConnected { .. } => None,
            Self::Backend(e) => Some(e.as_ref()),
            Self::Transport(e) => Some(e),
            Self::Cleaner(e) => Some(e),
            Self::IntervalLog(e) => Some(e),
            Self::Report(_, e) => Some(e),
            Self::Record(e) => Some(e),
        }
    }
}

impl From<IpcError> for SimServeError {
    fn from(e: IpcError) -> Self {
        Self::Ipc(e)
    }
}

impl SimServeError {
    /// Whether the error comes from bad input (exit code 2) rather than a runtime failure.
    pub fn is_bad_input(&self) -> bool {
        matches!(
            self,
            Self::InvalidArguments(_)
                | Self::RecordPolicy(..)
                | Self::Ipc(IpcError::AlreadyRunning { .. })
        )
    }
}

/// The seed of episode `episode` of a run seeded with `run_seed`: the contract's evaluation
/// episode seed, so `rally play --seed S` plays the throws `trainer eval --seed S` evaluates.
pub fn episode_seed(run_seed: u64, episode: u64) -> u64 {
    shm_schemas::seeds::eval_episode(run_seed, episode)
}

/// The simulator's default `--spin-window-us`: 4 ms (40 % of its core). The window must
/// exceed the host's late timer wake-up of a halted vCPU (about 4.1 ms on the project's VM,
/// several times a minute; the policy's poll gaps in `misses` show it), or the simulator
/// wakes after its rehearsals were due and skips them; see
/// docs/decisions/0004-spin-windows.md.
pub const DEFAULT_SIM_SPIN_WINDOW_US: u64 = 4_000;

/// The simulator's default `--phase-calibration-ms`. With the rehearsal 200 us ahead of the
/// deadline, a timer tick inside that window costs the warm-up of half the ticks (10 ms mod
/// 4 ms leaves two deadline phases); calibrating puts the deadlines where the fewest stalls
/// came near, which lowers the end-to-end tail, tick lateness and misses (figures in
/// the dated log in docs/measurements/).
pub const DEFAULT_PHASE_CALIBRATION_MS: u64 = 300;

/// How many of the report's slowest ticks the summary prints.
const SLOWEST_SHOWN: usize = 10;

/// Consecutive missed ticks after which the policy counts as lost.
pub const LOST_AFTER_MISSES: u64 = 2;
/// While the policy is lost, dead-node cleanup runs every this many ticks.
const CLEANUP_EVERY_TICKS: u64 = 50;
/// Faults kept in the report; later ones are only counted.
const FAULT_CAPACITY: usize = 1024;

/// Whether the loop goes on after a tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TickOutcome {
    /// More ticks to run.
    Continue,
    /// The run is over (throws done, duration elapsed or stop requested).
    Finished,
}

#[derive(Debug, Default)]
struct RunStats {
    cycles: u64,
    throws: u64,
    hits: u64,
    successes: u64,
    legal_successes: u64,
    late_commands: u64,
    rehearsals: u64,
    rehearsal_answers: u64,
    standby_answers: u64,
    invalid_commands: u64,
    replaced_outputs: u64,
    /// Whether the last answered command was a replaced output (a run in progress).
    replacing_outputs: bool,
    param_swaps: u64,
    consecutive_misses: u64,
    last_answered_tick: Option<u64>,
    lost_since: Option<u64>,
    /// The tick at which the standby was declared lost, while it is.
    standby_lost_since: Option<u64>,
    active_hash: Option<u64>,
    faults_dropped: u64,
}

/// When a tick's observation went out, and when its answer is due.
#[derive(Debug, Clone, Copy)]
struct Published {
    /// The send time stamped in the observation.
    sent_ns: u64,
    /// When the send returned (a miss whose observation took long to go out was the
    /// simulator's core stopping in the send: `misses`).
    send_returned_ns: u64,
    /// The command deadline.
    command_deadline_ns: u64,
    /// How late the simulator woke for the tick's deadline (0 in lockstep).
    lateness_ns: u64,
}

/// The simulator's serve loop over a [`SimBackend`].
pub struct SimLoop<B: SimBackend> {
    config: SimLoopConfig,
    backend: B,
    /// The simulator's node (kept alive for the run: it is what other processes see as this
    /// instance's simulator), its services and its ports.
    ports: ipc::SimulatorPorts,
    /// Cleans a lost peer's resources off the control thread.
    cleaner: ipc::DeadNodeCleaner,
    /// The next tick's observation, loaned and written ahead of its deadline (lockstep: at
    /// the end of the previous tick; realtime: while spinning, after the rehearsal): at the
    /// deadline only the send time is written before it goes out.
    next_observation: Option<SampleMut<Ipc, ObservationFrame, ()>>,
    pacer: Option<Pacer>,
    latency: LatencySet,
    slowest: SlowestTicks,
    misses: MissLog,
    /// The hot standby, with `--standby-after-us`.
    standby: Option<StandbyLink>,
    /// The ticks the standby answered: the policy's misses that the robot did not see.
    covered: MissLog,
    cadence: Cadence,
    intervals: Option<IntervalLogger>,
    counters: Arc<LoopCounters>,
    state: Observation,
    next_flags: u32,
    sequence: u64,
    episode: u64,
    tick_in_episode: u64,
    stats: RunStats,
    faults: Vec<Fault>,
    /// With `--report`: the faults' way to the thread that keeps the report current, and
    /// the report's fixed part, set once the run has started.
    fault_sender: Option<SyncSender<Fault>>,
    progress_template: Arc<OnceLock<RunReport>>,
    command_stream: StreamHash,
    realtime: RealtimeSetup,
    started_ns: u64,
    stop_at_ns: Option<u64>,
    deadline_phase: Option<DeadlinePhaseReport>,
    /// Read when the clock starts; the report gives the steal since.
    steal_at_start: StealSnapshot,
    /// With `--record`: the recorder thread, and the control thread's end of its queue.
    recorder: Option<Recorder>,
    tap: Option<RecordTap>,
    /// `--inject`: the run's faults (empty: none), and what fell on the ticks so far.
    inject: InjectPlan,
    injected: InjectedCounts,
}

/// What `--inject` put on the run's ticks, and the misses on those ticks.
#[derive(Debug, Clone, Copy, Default)]
struct InjectedCounts {
    policy_holds: u64,
    dropped_commands: u64,
    sim_late: u64,
    misses: u64,
}

impl<B: SimBackend> SimLoop<B> {
    /// Creates the node and ports, refusing to start if another simulator is alive on the
    /// instance, and resets the world for the first episode.
    pub fn new(config: &SimLoopConfig, mut backend: B) -> Result<Self, SimServeError> {
        config.validate().map_err(SimServeError::InvalidArguments)?;
        let instance = &config.instance;
        let ports = ipc::SimulatorPorts::open(instance)?;
        let standby = config
            .standby_after_us
            .map(|after_us| StandbyLink::open(&ports.node, instance, after_us * 1000))
            .transpose()?;
        let state = backend
            .reset(episode_seed(config.seed, 0))
            .map_err(|e| SimServeError::Backend(Box::new(e)))?;
        let cleaner = ipc::DeadNodeCleaner::spawn().map_err(SimServeError::Cleaner)?;
        let mut faults = Vec::with_capacity(FAULT_CAPACITY);
        if !state.is_finite() {
            faults.push(Fault::StateNan {
                tick: 0,
                episode: 0,
            });
        }
        Ok(Self {
            config: config.clone(),
            backend,
            ports,
            cleaner,
            next_observation: None,
            pacer: None,
            latency: LatencySet::default(),
            slowest: SlowestTicks::default(),
            misses: MissLog::default(),
            standby,
            covered: MissLog::with_grace(
                config
                    .command_deadline_us
                    .saturating_sub(config.standby_after_us.unwrap_or(0))
                    * 1000,
            ),
            cadence: Cadence::new(
                config.period_us * 1000,
                match config.mode {
                    Mode::Realtime => config.command_deadline_us * 1000,
                    Mode::Lockstep => config.lockstep_timeout_ms * 1_000_000,
                },
            ),
            intervals: None,
            counters: Arc::new(LoopCounters::default()),
            state,
            next_flags: observation_flags::EPISODE_START,
            sequence: 0,
            episode: 0,
            tick_in_episode: 0,
            stats: RunStats::default(),
            faults,
            fault_sender: None,
            progress_template: Arc::new(OnceLock::new()),
            command_stream: StreamHash::new(),
            realtime: RealtimeSetup::default(),
            started_ns: 0,
            stop_at_ns: None,
            deadline_phase: None,
            steal_at_start: StealSnapshot::default(),
            recorder: None,
            tap: None,
            inject: InjectPlan::parse(config.inject_seed, &config.inject)
                .map_err(|e| SimServeError::InvalidArguments(SimConfigError::Inject(e)))?,
            injected: InjectedCounts::default(),
        })
    }

    /// Waits until a policy process subscribes to observations and publishes commands, and
    /// with `--standby-after-us` until the hot standby is connected too (so that it can be
    /// handed the first ticks).
    pub fn wait_for_policy(&self) -> Result<(), SimServeError> {
        let give_up = monotonic_ns() + (self.config.connect_timeout_s.max(0.0) * 1e9) as u64;
        loop {
            let subscribed = self
                .ports
                .observation_service
                .dynamic_config()
                .number_of_subscribers()
                > 0;
            let publishing = self
                .ports
                .command_service
                .dynamic_config()
                .number_of_publishers()
                > 0;
            let standby = self.standby.as_ref().is_none_or(StandbyLink::is_connected);
            if subscribed && publishing && standby {
                return Ok(());
            }
            if shutdown::requested() {
                return Ok(());
            }
            if monotonic_ns() > give_up {
                let timeout_s = self.config.connect_timeout_s;
                return Err(if subscribed && publishing {
                    SimServeError::StandbyNeverConnected { timeout_s }
                } else {
                    SimServeError::PolicyNeverConnected { timeout_s }
                });
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    /// Applies the scheduling options to the calling thread, starts the interval logger and
    /// the clock. Call once, on the thread that runs the ticks.
    pub fn start(&mut self) -> Result<(), SimServeError> {
        let now = monotonic_ns();
        let progress = self.config.report.clone().map(|path| {
            // Room for every fault the report keeps, so that a send never finds it full.
            let (sender, faults) = std::sync::mpsc::sync_channel(FAULT_CAPACITY);
            for fault in &self.faults {
                let _ = sender.try_send(fault.clone());
            }
            self.fault_sender = Some(sender);
            ProgressReport {
                path,
                every: Duration::from_secs_f64(self.config.report_every_s),
                template: self.progress_template.clone(),
                faults,
            }
        });
        if self.config.interval_log.is_some() || self.config.status || progress.is_some() {
            self.intervals = Some(
                IntervalLogger::create(
                    self.config.interval_log.as_deref(),
                    Duration::from_secs_f64(self.config.interval_s),
                    now,
                    self.counters.clone(),
                    self.config.status,
                    progress,
                )
                .map_err(SimServeError::IntervalLog)?,
            );
        }
        if let Some(path) = &self.config.record {
            let (recorder, tap) =
                Recorder::start(path, self.recording_setup()?).map_err(SimServeError::Record)?;
            self.recorder = Some(recorder);
            self.tap = Some(tap);
        }
        // After spawning the logger and recorder threads, so that they do not inherit pinning
        // and priority.
        self.realtime = realtime::apply(self.config.realtime);
        if self.config.mode == Mode::Lockstep {
            self.prepare_observation(self.observation_frame())?;
        }
        let now = monotonic_ns();
        self.started_ns = now;
        self.steal_at_start = StealSnapshot::read();
        self.stop_at_ns = self.config.duration.map(|d| now + d.as_nanos() as u64);
        if self.config.mode == Mode::Realtime {
            let period = self.config.period_us * 1000;
            let spin_window = self.config.spin_window_us * 1000;
            self.pacer = Some(match self.config.phase_calibration_ms {
                0 => Pacer::new(period, spin_window),
                ms => {
                    let choice = deadline_phase::calibrate(period, ms * 1_000_000);
                    self.deadline_phase = Some(DeadlinePhaseReport {
                        calibration_ms: ms,
                        calibration_stalls: choice.stalls,
                        phase_us: choice.phase_ns as f64 / 1e3,
                        stalls_near_phase: choice.stalls_near,
                    });
                    let first = deadline_phase::first_deadline_on_phase(
                        monotonic_ns(),
                        period,
                        choice.phase_ns,
                    );
                    Pacer::starting_at(first, period, spin_window)
                }
            });
        }
        let _ = self.progress_template.set(self.report_template());
        Ok(())
    }

    /// The report's fixed part, as known once the run has started: what the thread that
    /// keeps the report current fills in.
    fn report_template(&self) -> RunReport {
        RunReport {
            state: ReportState::InProgress,
            written_unix_s: 0.0,
            schema_version: SCHEMA_VERSION,
            instance: self.config.instance.to_string(),
            mode: self.config.mode,
            seed: self.config.seed,
            robot_model: self.backend.model_description(),
            cycles: 0,
            throws: 0,
            hits: 0,
            successes: 0,
            success_rate: 0.0,
            legal_successes: 0,
            legal_success_rate: 0.0,
            hit_rate: 0.0,
            deadline_misses: 0,
            late_commands: 0,
            deadline_phase: self.deadline_phase,
            rehearsals: 0,
            rehearsal_answers: 0,
            standby_answers: 0,
            standby_hand_overs: 0,
            standby_rescued: 0,
            standby_covered_causes: Default::default(),
            standby_covered: Vec::new(),
            invalid_commands: 0,
            replaced_outputs: 0,
            skipped_periods: 0,
            overrun_ticks: 0,
            late_wakeups: 0,
            param_swaps: 0,
            policy_hash: None,
            command_stream_hash: String::new(),
            faults: Vec::new(),
            faults_dropped: 0,
            latency_ns: Default::default(),
            slowest_ticks: Vec::new(),
            miss_causes: Default::default(),
            misses: Vec::new(),
            duration_s: 0.0,
            period_us: self.config.period_us,
            command_deadline_us: self.config.command_deadline_us,
            realtime: RealtimeReport::from(&self.realtime),
            host_steal: Vec::new(),
            intervals: Vec::new(),
            recording: None,
            injection: None,
            memory: Vec::new(),
        }
    }

    /// What the recording starts with: the configuration, the policy blob and the world's
    /// scene.
    fn recording_setup(&self) -> Result<RecordingSetup, SimServeError> {
        let config = &self.config;
        let policy_blob = match &config.record_policy {
            Some(path) => {
                let bytes = crate::loops::params::read_blob_file(
                    path,
                    shm_schemas::frames::MAX_PARAM_BLOB_BYTES,
                )
                .map_err(|e| SimServeError::RecordPolicy(path.clone(), e))?;
                let name = path.file_name().map_or("policy.safetensors".into(), |n| {
                    n.to_string_lossy().into_owned()
                });
                Some((name, bytes))
            }
            None => None,
        };
        let run_config = serde_json::json!({
            "schema_version": SCHEMA_VERSION,
            "instance": config.instance.as_str(),
            "mode": config.mode.as_str(),
            "seed": config.seed,
            "throws": config.throws,
            "duration_s": config.duration.map(|d| d.as_secs_f64()),
            "period_us": config.period_us,
            "command_deadline_us": config.command_deadline_us,
            "lockstep_timeout_ms": config.lockstep_timeout_ms,
            "spin_window_us": config.spin_window_us,
            "rehearsal_lead_us": config.rehearsal_lead_us.to_string(),
            "phase_calibration_ms": config.phase_calibration_ms,
            "standby_after_us": config.standby_after_us,
            "robot_model": self.backend.model_description(),
            "policy_file": config.record_policy.as_ref().map(|p| p.display().to_string()),
            "policy_attachment": policy_blob.as_ref().map(|(name, _)| name.clone()),
            "queue_capacity": crate::record::recorder::QUEUE_CAPACITY,
            "argv": std::env::args().collect::<Vec<_>>(),
        });
        Ok(RecordingSetup {
            config: run_config,
            policy_blob,
            scene: self.backend.recording_scene(),
            swapped_blobs: config.record_swaps_from.clone(),
            core: config.realtime.core,
        })
    }

    /// Queues `record` for the recorder, if the run records. Realtime never blocks: a full
    /// queue drops it and counts. Lockstep has no deadline, so it waits (a bounded while)
    /// for the recorder to free a slot and the recording is whole.
    #[inline]
    fn note(&mut self, record: LoopRecord) {
        let lockstep = self.config.mode == Mode::Lockstep;
        if let Some(tap) = self.tap.as_mut() {
            if lockstep {
                tap.push_patiently(record, LOCKSTEP_RECORD_PATIENCE);
            } else {
                tap.push(record);
            }
        }
    }

    /// Rehearsal frames sent so far.
    pub fn rehearsals_sent(&self) -> u64 {
        self.stats.rehearsals
    }

    /// Parameter swaps seen so far: changes of the active hash in the policy's answers.
    pub fn param_swaps_seen(&self) -> u64 {
        self.stats.param_swaps
    }

    /// What [`SimLoop::start`] obtained from the scheduler.
    pub fn realtime_setup(&self) -> &RealtimeSetup {
        &self.realtime
    }

    /// Runs one tick: wait for the deadline (realtime), publish the observation, await the
    /// answer until the command deadline, judge it (the policy's, the standby's or the safe
    /// command), step the world with it and account for the tick.
    /// Allocates nothing unless a fault is recorded for the first time past capacity.
    pub fn tick(&mut self) -> Result<TickOutcome, SimServeError> {
        let sequence = self.sequence;
        let wake = self.wait(sequence);
        let published = self.publish(wake)?;
        let answer =
            self.await_command(sequence, published.sent_ns, published.command_deadline_ns)?;
        let emulated_miss = self.emulated_miss(sequence);
        // An emulated miss is a miss of the cadence as well: no command in time.
        let received_ns = answer
            .filter(|_| !emulated_miss)
            .map(|(_, received_ns)| received_ns);
        let velocities = self.judge(sequence, &published, answer, emulated_miss);
        let outcome = self.step(sequence, &velocities)?;
        Ok(self.account(wake, &published, received_ns, outcome))
    }

    /// Realtime: spins until the tick's deadline, rehearsing the policy's path and loaning
    /// the observation's sample on the way ([`WarmUp`]), and records how late it woke.
    /// Lockstep: nothing to wait for (the tick's sample was prepared at the end of the
    /// previous one).
    fn wait(&mut self, sequence: u64) -> Option<Wakeup> {
        let frame = self.pacer.is_some().then(|| self.observation_frame())?;
        let pacer = self.pacer.as_mut()?;
        // Once per tick, before the spin: a subscriber that connected since the last tick (a
        // restarted policy) is mapped now, not inside the spin or the send.
        let _ = self.ports.observations.update_connections();
        let mut warm = WarmUp {
            commands: &self.ports.commands,
            observations: &self.ports.observations,
            prepared: &mut self.next_observation,
            frame,
            loan_pending: true,
            stats: &mut self.stats,
            misses: &mut self.misses,
            covered: &mut self.covered,
            standby: self.standby.as_mut(),
            rehearse_at_ns: rehearsal_times(
                &self.config.rehearsal_lead_us,
                pacer.next_deadline_ns(),
            ),
            rehearsals_sent: 0,
            sequence,
            tap: self.tap.as_mut(),
        };
        let mut wake = pacer.wait_warming(|| warm.step());
        // An injected late wake-up: the tick goes on that much after the real one, and is
        // judged as if the simulator had woken then.
        let late_ns = self.inject.sim_late_ns(sequence);
        if late_ns > 0 {
            wake.woke_ns = spin_until_ns(wake.woke_ns + late_ns);
        }
        self.record(Metric::TickLateness, wake.lateness_ns());
        Some(wake)
    }

    /// Sends the tick's observation, stamped with its deadline, and starts the standby's
    /// tick.
    fn publish(&mut self, wake: Option<Wakeup>) -> Result<Published, SimServeError> {
        let (sent_ns, send_returned_ns, frame) =
            self.publish_prepared(wake.map_or(0, |wake| wake.deadline_ns))?;
        self.note(LoopRecord::Observation(frame));
        let published = Published {
            sent_ns,
            send_returned_ns,
            command_deadline_ns: self.cadence.command_deadline(sent_ns),
            lateness_ns: wake.map_or(0, |wake| wake.lateness_ns()),
        };
        if let Some(standby) = self.standby.as_mut() {
            standby.new_tick(published.lateness_ns);
        }
        Ok(published)
    }

    /// What the robot does this tick: the policy's answer if it came in time, the standby's
    /// if it covered for the policy, else the safe command (a miss). Then the standby is woken
    /// to read the observation, and a lost policy's dead node cleaned up.
    fn judge(
        &mut self,
        sequence: u64,
        published: &Published,
        answer: Option<(CommandFrame, u64)>,
        emulated_miss: bool,
    ) -> [f64; FRAME_JOINT_COUNT] {
        if !self.inject.is_empty() {
            let fault = self.inject.policy_fault(sequence);
            self.injected.policy_holds += u64::from(fault.hold_ns > 0);
            self.injected.dropped_commands += u64::from(fault.drop);
            self.injected.sim_late +=
                u64::from(self.pacer.is_some() && self.inject.sim_late_ns(sequence) > 0);
        }
        let velocities = match answer {
            Some((command, received_ns))
                if !emulated_miss && self.cadence.on_time(published.sent_ns, Some(received_ns)) =>
            {
                self.note(LoopRecord::Command {
                    frame: command,
                    received_ns,
                    on_time: true,
                });
                if command.flags & command_flags::STANDBY != 0 {
                    self.covered_by_standby(sequence, published, &command, received_ns)
                } else {
                    self.accept_command(
                        &command,
                        published.sent_ns,
                        received_ns,
                        published.lateness_ns,
                    )
                }
            }
            late_or_none => {
                if emulated_miss {
                    // Judged against the command deadline a realtime tick has, not the
                    // lockstep timeout.
                    let late = self.emulated_late_answer(sequence, late_or_none);
                    let due = Published {
                        command_deadline_ns: published.sent_ns
                            + self.config.command_deadline_us * 1000,
                        ..*published
                    };
                    self.miss(sequence, &due, late.as_ref())
                } else {
                    self.miss(sequence, published, late_or_none.as_ref())
                }
            }
        };
        // The standby reads every observation, the answered ones while this core sleeps.
        if let Some(standby) = self.standby.as_mut() {
            standby.wake();
        }
        self.watch_standby(sequence);
        self.tend_lost_policy(sequence);
        velocities
    }

    /// Opens a [`Fault::StandbyLost`] when the standby stops answering (killed or stopped),
    /// and a [`Fault::StandbyResumed`] when it (or one restarted in its place) answers again.
    fn watch_standby(&mut self, sequence: u64) {
        let Some(standby) = self.standby.as_ref() else {
            return;
        };
        let answering = standby.answering(sequence);
        let last_answered_tick = standby.last_answered();
        match (answering, self.stats.standby_lost_since) {
            (false, None) => {
                self.stats.standby_lost_since = Some(sequence);
                self.push_fault(Fault::StandbyLost {
                    tick: sequence,
                    last_answered_tick,
                });
            }
            (true, Some(lost_at)) => {
                self.stats.standby_lost_since = None;
                self.push_fault(Fault::StandbyResumed {
                    tick: sequence,
                    lost_ticks: sequence - lost_at,
                });
            }
            _ => {}
        }
    }

    /// The standby answered in time for a policy that did not: its command is the robot's.
    fn covered_by_standby(
        &mut self,
        sequence: u64,
        published: &Published,
        command: &CommandFrame,
        received_ns: u64,
    ) -> [f64; FRAME_JOINT_COUNT] {
        self.stats.standby_answers += 1;
        self.record(
            Metric::StandbyEndToEnd,
            received_ns.saturating_sub(published.sent_ns),
        );
        // The policy missed the tick all the same: logged, with the hand-over as its
        // deadline, where its late answer will explain it, and counted towards its loss.
        let handed_over_ns = self
            .standby
            .as_ref()
            .map_or(published.command_deadline_ns, |standby| {
                published.sent_ns + standby.after_ns
            });
        self.covered.missed(
            sequence,
            published.sent_ns,
            published.send_returned_ns,
            handed_over_ns,
            published.lateness_ns,
            None,
        );
        if let Some(standby) = self.standby.as_ref() {
            self.covered
                .note_standby(sequence, true, standby.last_answered());
        }
        self.count_miss(sequence);
        self.count_replaced_output(command);
        self.finite_velocities(command)
    }

    /// Counts a command the policy process replaced by the safe command (its output was not
    /// finite, or its backend refused to act), and opens a fault at the first of each run of
    /// them.
    fn count_replaced_output(&mut self, command: &CommandFrame) {
        let replaced =
            command.flags & (command_flags::OUTPUT_NAN | command_flags::BACKEND_REFUSED) != 0;
        if replaced {
            self.stats.replaced_outputs += 1;
            if !self.stats.replacing_outputs {
                self.push_fault(Fault::PolicyOutputReplaced {
                    tick: command.answers_sequence,
                });
            }
        }
        self.stats.replacing_outputs = replaced;
    }

    /// No answer in time (`late`: the matching one, first seen after the deadline): the
    /// tick is a miss and the robot gets the safe command.
    fn miss(
        &mut self,
        sequence: u64,
        published: &Published,
        late: Option<&(CommandFrame, u64)>,
    ) -> [f64; FRAME_JOINT_COUNT] {
        // A matching command first seen after the deadline (the simulator was not running
        // when it arrived) is too late for this tick as well.
        self.stats.late_commands += u64::from(late.is_some());
        let injected = self.injected_on(sequence);
        self.injected.misses += u64::from(injected);
        self.note(LoopRecord::Miss {
            injected,
            tick: sequence,
            published_ns: published.sent_ns,
            send_took_ns: published.send_returned_ns.saturating_sub(published.sent_ns),
            deadline_ns: published.command_deadline_ns,
            lateness_ns: published.lateness_ns,
        });
        if let Some(&(frame, received_ns)) = late {
            self.note(LoopRecord::Command {
                frame,
                received_ns,
                on_time: false,
            });
        }
        self.misses.missed(
            sequence,
            published.sent_ns,
            published.send_returned_ns,
            published.command_deadline_ns,
            published.lateness_ns,
            late.map(|(command, _)| command)
                .filter(|command| command.flags & command_flags::STANDBY == 0),
        );
        if let Some(standby) = self.standby.as_ref() {
            self.misses
                .note_standby(sequence, standby.handed_over(), standby.last_answered());
        }
        if injected {
            self.misses.note_injected(sequence);
        }
        self.count_miss(sequence);
        SAFE_VELOCITIES
    }

    /// `--emulate-policy-faults`: whether the policy's planned fault on `tick` makes it a
    /// miss (a hold that reaches the command deadline, or a dropped answer). A pure function
    /// of the plan and the tick, as on the policy's side.
    #[inline]
    fn emulated_miss(&self, tick: u64) -> bool {
        if !self.config.emulate_policy_faults || self.inject.is_empty() {
            return false;
        }
        let fault = self.inject.policy_fault(tick);
        fault.drop || fault.hold_ns >= self.config.command_deadline_us * 1000
    }

    /// The answer a realtime policy would have given on an emulated miss: none for a dropped
    /// one; for a held one the command as it came, stamped as sent its hold after the policy
    /// received the observation and read then (so the miss's cause is the policy's, as it
    /// would be in realtime).
    fn emulated_late_answer(
        &self,
        tick: u64,
        answer: Option<(CommandFrame, u64)>,
    ) -> Option<(CommandFrame, u64)> {
        let fault = self.inject.policy_fault(tick);
        if fault.drop {
            return None;
        }
        answer.map(|(command, received_ns)| {
            let send_ns = command.receive_ns + fault.hold_ns;
            (
                CommandFrame { send_ns, ..command },
                received_ns.max(send_ns),
            )
        })
    }

    /// Whether `--inject` put a fault on `tick` (the policy's, or a late wake-up in realtime).
    fn injected_on(&self, tick: u64) -> bool {
        !self.inject.is_empty()
            && (self.inject.policy_fault(tick).any()
                || (self.pacer.is_some() && self.inject.sim_late_ns(tick) > 0))
    }

    /// While the policy is lost, asks for dead-node cleanup every [`CLEANUP_EVERY_TICKS`],
    /// and reports what the cleaner removed.
    fn tend_lost_policy(&mut self, sequence: u64) {
        if let Some(lost_at) = self.stats.lost_since
            && (sequence - lost_at).is_multiple_of(CLEANUP_EVERY_TICKS)
        {
            self.cleaner.request();
        }
        let nodes = self.cleaner.take_cleaned();
        if nodes > 0 {
            self.push_fault(Fault::DeadNodesCleaned {
                tick: sequence,
                nodes,
            });
        }
    }

    /// Steps the world with `velocities` (hashed into the command stream first), ends the
    /// episode when it is done or its state is not finite, and in lockstep prepares the next
    /// tick's observation.
    fn step(
        &mut self,
        sequence: u64,
        velocities: &[f64; FRAME_JOINT_COUNT],
    ) -> Result<TickOutcome, SimServeError> {
        self.command_stream.add(sequence, velocities);
        let step = self.backend.step(velocities);
        self.stats.cycles += 1;
        self.sequence += 1;
        self.tick_in_episode += 1;
        self.state = step.state;
        self.next_flags = 0;
        let state_nan = !step.state.is_finite();
        if state_nan {
            self.push_fault(Fault::StateNan {
                tick: sequence,
                episode: self.episode,
            });
        }
        let outcome = if step.done || state_nan {
            self.end_episode(state_nan)?
        } else {
            TickOutcome::Continue
        };
        // A realtime tick loans its sample while spinning before its deadline (`WarmUp`).
        if outcome == TickOutcome::Continue && self.pacer.is_none() {
            self.prepare_observation(self.observation_frame())?;
        }
        Ok(outcome)
    }

    /// Counts the episode's outcome (none for a state that is not finite) and resets the
    /// world for the next one, unless that was the last throw.
    fn end_episode(&mut self, state_nan: bool) -> Result<TickOutcome, SimServeError> {
        let result = if state_nan {
            EpisodeScore::default()
        } else {
            self.backend.episode_score()
        };
        self.stats.throws += 1;
        self.stats.hits += u64::from(result.hit);
        self.stats.successes += u64::from(result.success);
        self.stats.legal_successes += u64::from(result.legal_success);
        self.episode += 1;
        self.tick_in_episode = 0;
        if self.config.throws != 0 && self.stats.throws >= self.config.throws {
            return Ok(TickOutcome::Finished);
        }
        self.state = self
            .backend
            .reset(episode_seed(self.config.seed, self.episode))
            .map_err(|e| SimServeError::Backend(Box::new(e)))?;
        self.next_flags = observation_flags::EPISODE_START;
        Ok(TickOutcome::Continue)
    }

    /// Judges the tick's timing ([`Cadence`]), publishes the counters the interval logger
    /// reads, rotates the interval log, and ends the run on a stop request or at its
    /// duration.
    fn account(
        &mut self,
        wake: Option<Wakeup>,
        published: &Published,
        received_ns: Option<u64>,
        outcome: TickOutcome,
    ) -> TickOutcome {
        let finished_ns = monotonic_ns();
        match wake {
            Some(wake) => {
                self.cadence.account(&TickTimes {
                    deadline_ns: wake.deadline_ns,
                    woke_ns: wake.woke_ns,
                    skipped_periods: wake.skipped,
                    published_ns: published.sent_ns,
                    command_received_ns: received_ns,
                    finished_ns,
                });
            }
            None => {
                self.cadence.account_unpaced(published.sent_ns, received_ns);
            }
        }
        self.publish_counters();
        if let Some(intervals) = self.intervals.as_mut() {
            intervals.rotate_if_due(finished_ns);
        }
        if shutdown::requested() || self.stop_at_ns.is_some_and(|stop| finished_ns >= stop) {
            TickOutcome::Finished
        } else {
            outcome
        }
    }

    /// The counters the interval logger's thread reads.
    fn publish_counters(&self) {
        self.counters
            .cycles
            .store(self.stats.cycles, Ordering::Relaxed);
        self.counters
            .misses
            .store(self.cadence.deadline_misses, Ordering::Relaxed);
        for (counter, count) in self
            .counters
            .miss_causes
            .iter()
            .zip(self.misses.counts().to_array())
        {
            counter.store(count, Ordering::Relaxed);
        }
        self.counters
            .throws
            .store(self.stats.throws, Ordering::Relaxed);
        self.counters
            .standby_answers
            .store(self.stats.standby_answers, Ordering::Relaxed);
        let counters = &self.counters;
        let stats = &self.stats;
        let cadence = &self.cadence;
        for (counter, value) in [
            (&counters.hits, stats.hits),
            (&counters.successes, stats.successes),
            (&counters.legal_successes, stats.legal_successes),
            (&counters.late_commands, stats.late_commands),
            (&counters.invalid_commands, stats.invalid_commands),
            (&counters.replaced_outputs, stats.replaced_outputs),
            (&counters.param_swaps, stats.param_swaps),
            (&counters.rehearsals, stats.rehearsals),
            (&counters.rehearsal_answers, stats.rehearsal_answers),
            (&counters.faults_dropped, stats.faults_dropped),
            (&counters.late_wakeups, cadence.late_wakeups),
            (&counters.overrun_ticks, cadence.overrun_ticks),
            (&counters.skipped_periods, cadence.skipped_periods),
            (
                &counters.standby_hand_overs,
                self.standby
                    .as_ref()
                    .map_or(0, |standby| standby.hand_overs),
            ),
        ] {
            counter.store(value, Ordering::Relaxed);
        }
    }

    /// The observation of the coming tick, as far as it is known before its deadline (all
    /// but the send time).
    fn observation_frame(&self) -> ObservationFrame {
        ObservationFrame {
            sequence: self.sequence,
            episode: self.episode,
            sim_time_s: self.tick_in_episode as f64 * self.config.period_us as f64 * 1e-6,
            send_ns: 0,
            deadline_ns: 0,
            joints: self.state.joints,
            ball: self.state.ball,
            flags: self.next_flags,
            period_us: match self.config.mode {
                Mode::Realtime => self.config.period_us as u32,
                Mode::Lockstep => 0,
            },
        }
    }

    /// Loans the next observation's sample (if not yet loaned) and writes `frame` into it,
    /// ahead of the deadline.
    fn prepare_observation(&mut self, frame: ObservationFrame) -> Result<(), SimServeError> {
        match self.next_observation.as_mut() {
            Some(sample) => *sample.payload_mut() = frame,
            None => {
                let sample = self.ports.observations.loan_uninit().map_err(|e| {
                    SimServeError::Transport(TransportError::new("loan observation", e))
                })?;
                self.next_observation = Some(sample.write_payload(frame));
            }
        }
        Ok(())
    }

    /// Stamps the prepared observation with its tick's deadline (0 in lockstep) and the send
    /// time and sends it; returns that time and when the send returned (a miss whose
    /// observation took milliseconds to go out was the simulator's core stopping in the send,
    /// not the transport: `misses`).
    fn publish_prepared(
        &mut self,
        deadline_ns: u64,
    ) -> Result<(u64, u64, ObservationFrame), SimServeError> {
        if self.next_observation.is_none() {
            self.prepare_observation(self.observation_frame())?;
        }
        let mut sample = self
            .next_observation
            .take()
            .expect("prepare_observation leaves a loaned sample");
        let send_ns = monotonic_ns();
        let payload = sample.payload_mut();
        payload.deadline_ns = deadline_ns;
        payload.send_ns = send_ns;
        let frame = *payload;
        sample
            .send()
            .map_err(|e| SimServeError::Transport(TransportError::new("send observation", e)))?;
        let send_returned_ns = monotonic_ns();
        // Wakes a policy waiting with `--wait event`; a failure only slows such a policy down
        // to its wait timeout, so it is not an error of the tick. Without a listener it is
        // skipped: iceoryx2's notify refreshes its listener list and walks every listener
        // slot on each call (about 1.5 us on the project's VM), during which the command
        // cannot be received (a listener that connects later is picked up by the first
        // notify after it is counted).
        if self
            .ports
            .ready_service
            .dynamic_config()
            .number_of_listeners()
            > 0
        {
            let _ = self.ports.observation_ready.notify();
        }
        Ok((send_ns, send_returned_ns, frame))
    }

    /// Spins for the policy's answer to `sequence` until `deadline_ns`; with a connected
    /// standby, only until `--standby-after-us` after `published_ns`, and then waits for
    /// whichever of the two answers first ([`SimLoop::await_either`]).
    fn await_command(
        &mut self,
        sequence: u64,
        published_ns: u64,
        deadline_ns: u64,
    ) -> Result<Option<(CommandFrame, u64)>, SimServeError> {
        let standby_from_ns = match &self.standby {
            Some(standby) if self.pacer.is_some() => Some(published_ns + standby.after_ns),
            _ => None,
        };
        if let Some(at) = standby_from_ns {
            if let Some(answer) = self.spin_for_policy(sequence, at.min(deadline_ns))? {
                return Ok(Some(answer));
            }
            // Whether the standby is answering is judged from its answers read now, on the
            // late path: those read in the spin before the deadline can be ticks old when
            // the simulator woke too late for a spin (two late wake-ups in a row can leave a
            // live standby's answers read in the spin several ticks behind, and its tick
            // unanswered).
            let standby = self.standby.as_mut().expect("standby_from_ns needs one");
            standby.note_answers(sequence, &mut self.misses);
            if standby.answering(sequence) {
                return self.await_either(sequence, deadline_ns);
            }
        }
        self.spin_for_policy(sequence, deadline_ns)
    }

    /// Spins for the policy's answer to `sequence` until `until_ns`.
    fn spin_for_policy(
        &mut self,
        sequence: u64,
        until_ns: u64,
    ) -> Result<Option<(CommandFrame, u64)>, SimServeError> {
        loop {
            if let Some(answer) = self.take_policy_answer(sequence)? {
                return Ok(Some(answer));
            }
            if monotonic_ns() >= until_ns {
                return Ok(None);
            }
            core::hint::spin_loop();
        }
    }

    /// The policy's answer to `sequence` if it is waiting, with its receive time; answers
    /// to rehearsals and to earlier ticks are counted on the way.
    fn take_policy_answer(
        &mut self,
        sequence: u64,
    ) -> Result<Option<(CommandFrame, u64)>, SimServeError> {
        loop {
            match self.ports.commands.receive() {
                Ok(Some(sample)) => {
                    let receive_ns = monotonic_ns();
                    let command = *sample.payload();
                    if command.flags & command_flags::REHEARSAL != 0 {
                        self.stats.rehearsal_answers += 1;
                    } else if command.answers_sequence == sequence {
                        return Ok(Some((command, receive_ns)));
                    } else {
                        self.stats.late_commands += 1;
                        late_answer(&mut self.misses, &mut self.covered, &command);
                        self.note(LoopRecord::Command {
                            frame: command,
                            received_ns: receive_ns,
                            on_time: false,
                        });
                    }
                }
                Ok(None) => return Ok(None),
                Err(e) => {
                    return Err(SimServeError::Transport(TransportError::new(
                        "receive command",
                        e,
                    )));
                }
            }
        }
    }

    /// The policy is late: wake the standby and block on its answer (which is what gives it
    /// this core) until `deadline_ns`, looking at the policy's commands between waits. The
    /// policy's answer is taken if it is there first.
    fn await_either(
        &mut self,
        sequence: u64,
        deadline_ns: u64,
    ) -> Result<Option<(CommandFrame, u64)>, SimServeError> {
        let Some(standby) = self.standby.as_mut() else {
            return Ok(None);
        };
        standby.hand_over();
        loop {
            if let Some(answer) = self.take_policy_answer(sequence)? {
                return Ok(Some(answer));
            }
            let standby = self.standby.as_mut().expect("checked above");
            if let Some(command) = standby
                .take_answer(sequence, &mut self.misses)
                .map_err(SimServeError::Transport)?
            {
                return Ok(Some((command, monotonic_ns())));
            }
            let now = monotonic_ns();
            if now >= deadline_ns {
                return Ok(None);
            }
            standby
                .wait_answered(Duration::from_nanos(deadline_ns - now))
                .map_err(SimServeError::Transport)?;
        }
    }

    fn accept_command(
        &mut self,
        command: &CommandFrame,
        send_ns: u64,
        receive_ns: u64,
        tick_lateness_ns: u64,
    ) -> [f64; FRAME_JOINT_COUNT] {
        let sequence = command.answers_sequence;
        let tick = SlowTick {
            tick: sequence,
            tick_in_episode: self.tick_in_episode,
            end_to_end_ns: receive_ns.saturating_sub(send_ns),
            observation_to_policy_ns: command.receive_ns.saturating_sub(send_ns),
            inference_ns: command.send_ns.saturating_sub(command.receive_ns),
            command_to_simulator_ns: receive_ns.saturating_sub(command.send_ns),
            tick_lateness_ns,
        };
        self.record(Metric::ObservationToPolicy, tick.observation_to_policy_ns);
        self.record(Metric::Inference, tick.inference_ns);
        self.record(Metric::CommandToSimulator, tick.command_to_simulator_ns);
        self.record(Metric::EndToEnd, tick.end_to_end_ns);
        self.slowest.offer(tick);
        if let Some(lost_at) = self.stats.lost_since.take() {
            self.push_fault(Fault::PolicyResumed {
                tick: sequence,
                lost_ticks: sequence - lost_at,
            });
        }
        self.stats.consecutive_misses = 0;
        self.stats.last_answered_tick = Some(sequence);
        match self.stats.active_hash {
            Some(hash) if hash != command.param_hash => {
                self.note(LoopRecord::Swap {
                    tick: sequence,
                    previous_hash: hash,
                    hash: command.param_hash,
                    swap_ns: command.last_swap_ns,
                });
                self.stats.param_swaps += 1;
                self.record(Metric::ParamSwap, command.last_swap_ns);
                self.stats.active_hash = Some(command.param_hash);
            }
            Some(_) => {}
            None => self.stats.active_hash = Some(command.param_hash),
        }
        self.count_replaced_output(command);
        self.finite_velocities(command)
    }

    /// `command`'s velocities, or the safe command (counted) if any is not finite.
    fn finite_velocities(&mut self, command: &CommandFrame) -> [f64; FRAME_JOINT_COUNT] {
        if command.velocities.iter().all(|v| v.is_finite()) {
            command.velocities
        } else {
            self.stats.invalid_commands += 1;
            SAFE_VELOCITIES
        }
    }

    /// The policy side of a miss (the count itself is the cadence probe's).
    fn count_miss(&mut self, sequence: u64) {
        self.stats.consecutive_misses += 1;
        if self.stats.consecutive_misses == LOST_AFTER_MISSES {
            self.stats.lost_since = Some(sequence);
            self.push_fault(Fault::PolicyLost {
                tick: sequence,
                last_answered_tick: self.stats.last_answered_tick,
            });
        }
    }

    #[inline]
    fn record(&mut self, metric: Metric, value_ns: u64) {
        self.latency.record(metric, value_ns);
        if let Some(intervals) = self.intervals.as_mut() {
            intervals.record(metric, value_ns);
        }
    }

    fn push_fault(&mut self, fault: Fault) {
        if self.faults.len() < FAULT_CAPACITY {
            if let Some(sender) = self.fault_sender.as_ref() {
                // A bounded channel with room for every kept fault: the send neither waits
                // nor allocates, and takes no lock while the writer polls rather than blocks.
                let _ = sender.try_send(fault.clone());
            }
            self.faults.push(fault);
        } else {
            self.stats.faults_dropped += 1;
        }
    }

    /// Sends the shutdown frame, closes the interval log and builds the report.
    pub fn finish(mut self) -> Result<RunReport, SimServeError> {
        let shutdown_frame = ObservationFrame {
            sequence: self.sequence,
            episode: self.episode,
            flags: observation_flags::SHUTDOWN,
            ..ObservationFrame::ZERO
        };
        self.prepare_observation(shutdown_frame)?;
        self.publish_prepared(0)?;
        let now = monotonic_ns();
        let intervals = match self.intervals.take() {
            Some(logger) => logger.finish(now).map_err(SimServeError::IntervalLog)?,
            None => Vec::new(),
        };
        let recorder = self.recorder.take();
        let tap = self.tap.take();
        let stats = &self.stats;
        let rate = |n: u64| {
            if stats.throws == 0 {
                0.0
            } else {
                n as f64 / stats.throws as f64
            }
        };
        let mut report = RunReport {
            state: ReportState::Complete,
            written_unix_s: unix_now_s(),
            schema_version: SCHEMA_VERSION,
            instance: self.config.instance.to_string(),
            mode: self.config.mode,
            seed: self.config.seed,
            robot_model: self.backend.model_description(),
            cycles: stats.cycles,
            throws: stats.throws,
            hits: stats.hits,
            successes: stats.successes,
            success_rate: rate(stats.successes),
            legal_successes: stats.legal_successes,
            legal_success_rate: rate(stats.legal_successes),
            hit_rate: rate(stats.hits),
            deadline_misses: self.cadence.deadline_misses,
            late_commands: stats.late_commands,
            deadline_phase: self.deadline_phase,
            rehearsals: stats.rehearsals,
            rehearsal_answers: stats.rehearsal_answers,
            standby_answers: stats.standby_answers,
            standby_hand_overs: self
                .standby
                .as_ref()
                .map_or(0, |standby| standby.hand_overs),
            standby_rescued: stats.standby_answers - self.covered.answered_within_grace(),
            standby_covered_causes: self.covered.counts(),
            standby_covered: self.covered.kept().to_vec(),
            invalid_commands: stats.invalid_commands,
            replaced_outputs: stats.replaced_outputs,
            skipped_periods: self.cadence.skipped_periods,
            overrun_ticks: self.cadence.overrun_ticks,
            late_wakeups: self.cadence.late_wakeups,
            param_swaps: stats.param_swaps,
            policy_hash: stats.active_hash.map(hex_hash),
            command_stream_hash: hex_hash(self.command_stream.value()),
            faults: std::mem::take(&mut self.faults),
            faults_dropped: stats.faults_dropped,
            latency_ns: self.latency.summary(),
            slowest_ticks: self.slowest.slowest_first(),
            miss_causes: self.misses.counts(),
            misses: self.misses.kept().to_vec(),
            duration_s: now.saturating_sub(self.started_ns) as f64 / 1e9,
            period_us: self.config.period_us,
            command_deadline_us: self.config.command_deadline_us,
            realtime: RealtimeReport::from(&self.realtime),
            host_steal: StealSnapshot::read().since(&self.steal_at_start),
            intervals,
            recording: None,
            injection: (!self.inject.is_empty()).then(|| InjectionReport {
                seed: self.inject.seed,
                faults: self.inject.faults.iter().map(|f| f.text.clone()).collect(),
                policy_held_ticks: self.injected.policy_holds,
                dropped_command_ticks: self.injected.dropped_commands,
                sim_late_ticks: self.injected.sim_late,
                injected_misses: self.injected.misses,
                other_misses: self.cadence.deadline_misses - self.injected.misses,
            }),
            memory: Vec::new(),
        };
        if let (Some(recorder), Some(tap), Some(path)) = (recorder, tap, &self.config.record) {
            let value = serde_json::to_value(&report).expect("a report serializes");
            let RecordingSummary {
                recorded,
                dropped,
                messages,
            } = recorder.finish(tap, value).map_err(SimServeError::Record)?;
            report.recording = Some(crate::accounting::report::RecordingReport {
                path: path.display().to_string(),
                recorded,
                dropped,
                messages,
                bytes: std::fs::metadata(path).map_or(0, |m| m.len()),
            });
        }
        Ok(report)
    }
}

/// A policy command that came after its tick's deadline: it explains that tick's miss, or the
/// policy's miss on a tick the standby answered.
fn late_answer(misses: &mut MissLog, covered: &mut MissLog, command: &CommandFrame) {
    if !misses.late_answer(command) {
        covered.late_answer(command);
    }
}

/// The moments of the rehearsals before `deadline_ns`, earliest first.
fn rehearsal_times(leads: &RehearsalLeads, deadline_ns: u64) -> [u64; MAX_REHEARSALS] {
    let mut times = [u64::MAX; MAX_REHEARSALS];
    for (time, lead_us) in times.iter_mut().zip(leads.as_slice()) {
        *time = deadline_ns.saturating_sub(lead_us * 1000);
    }
    times
}

/// The simulator's work while it spins towards a deadline: at each of `rehearse_at_ns`,
/// rehearse the exchange; after the first, loan the tick's sample and write its
/// observation; on every step touch what publishing at the deadline touches (the prepared
/// sample) and drain commands that arrived too late for their tick, so that the deadline
/// finds them in cache and the command queue empty.
///
/// Why the rehearsals: after most of a period asleep, the lines and page-table entries the
/// transport touches on both sides are cold (the host runs other work on the physical cores
/// while the vCPUs halt), and the first exchange of a tick took several times the hot round
/// trip. A flagged frame that the policy answers at once without acting runs the same
/// send and receive paths on both sides before they count ([`crate::loops::rehearsal`]).
///
/// Why the loan waits for the spin: a sample loaned at the end of the previous tick and
/// held through the sleep made its own send slow even after a rehearsal (several times the
/// send of one loaned in the spin; figures in the dated log in docs/measurements/).
struct WarmUp<'a> {
    commands: &'a Subscriber<Ipc, CommandFrame, ()>,
    observations: &'a Publisher<Ipc, ObservationFrame, ()>,
    prepared: &'a mut Option<SampleMut<Ipc, ObservationFrame, ()>>,
    /// The coming tick's observation (all but the send time), written into `prepared` once
    /// the rehearsal is out.
    frame: ObservationFrame,
    loan_pending: bool,
    stats: &'a mut RunStats,
    misses: &'a mut MissLog,
    covered: &'a mut MissLog,
    standby: Option<&'a mut StandbyLink>,
    /// When to send each rehearsal, earliest first; u64::MAX past the last one.
    rehearse_at_ns: [u64; MAX_REHEARSALS],
    rehearsals_sent: usize,
    /// The coming tick's.
    sequence: u64,
    /// The recorder's queue, with `--record`.
    tap: Option<&'a mut RecordTap>,
}

impl WarmUp<'_> {
    #[inline]
    fn step(&mut self) {
        if let Some(sample) = self.prepared.as_mut() {
            let payload = sample.payload_mut();
            payload.send_ns = 0;
            core::hint::black_box(payload);
        }
        // Any command waiting before this tick's observation is out answers an earlier tick
        // or the rehearsal.
        while let Ok(Some(sample)) = self.commands.receive() {
            if sample.payload().flags & command_flags::REHEARSAL != 0 {
                self.stats.rehearsal_answers += 1;
            } else {
                self.stats.late_commands += 1;
                late_answer(self.misses, self.covered, sample.payload());
                if let Some(tap) = self.tap.as_mut() {
                    tap.push(LoopRecord::Command {
                        frame: *sample.payload(),
                        received_ns: monotonic_ns(),
                        on_time: false,
                    });
                }
            }
        }
        if let Some(standby) = self.standby.as_mut() {
            standby.note_answers(self.sequence, self.misses);
        }
        if self
            .rehearse_at_ns
            .get(self.rehearsals_sent)
            .is_some_and(|&at| at != u64::MAX && monotonic_ns() >= at)
        {
            self.rehearsals_sent += 1;
            self.rehearse();
        }
        let no_rehearsals = self.rehearse_at_ns[0] == u64::MAX;
        if self.loan_pending && (self.rehearsals_sent > 0 || no_rehearsals) {
            self.loan_pending = false;
            // A failed loan is tried again at the deadline, where it fails the tick.
            if self.prepared.is_none()
                && let Ok(sample) = self.observations.loan_uninit()
            {
                *self.prepared = Some(sample.write_payload(self.frame));
            }
        }
    }

    /// Sends the rehearsal frame. A failed loan or send only loses the warm-up, so it is not
    /// an error of the tick (the publisher keeps a second sample for it: the prepared
    /// observation holds the first).
    fn rehearse(&mut self) {
        let Ok(sample) = self.observations.loan_uninit() else {
            return;
        };
        let frame = ObservationFrame {
            sequence: self.sequence,
            flags: observation_flags::REHEARSAL,
            send_ns: monotonic_ns(),
            ..ObservationFrame::ZERO
        };
        if sample.write_payload(frame).send().is_ok() {
            self.stats.rehearsals += 1;
        }
    }
}

/// `sim-process serve`: runs the loop over `backend` and returns the report (also written to
/// `--report` if given, and printed as a summary to stdout).
pub fn serve_simulator<B: SimBackend>(
    config: &SimLoopConfig,
    backend: B,
) -> Result<RunReport, SimServeError> {
    shutdown::install_handlers();
    let mut sim = SimLoop::new(config, backend)?;
    eprintln!(
        "sim-process: instance {} ({:?}), waiting for the policy process{}",
        config.instance,
        config.mode,
        if config.standby_after_us.is_some() {
            " and its hot standby"
        } else {
            ""
        }
    );
    sim.wait_for_policy()?;
    sim.start()?;
    for warning in &sim.realtime_setup().warnings {
        eprintln!("sim-process: warning: {warning}");
    }
    eprintln!("{RUNNING_LINE} ({})", sim.realtime_setup());
    if let Some(phase) = sim.deadline_phase {
        eprintln!(
            "sim-process: deadlines at {:.0} us mod the period, where {} of the {} stalls seen in \
             {} ms of spinning came within 100 us (stall x 10 us bins)",
            phase.phase_us, phase.stalls_near_phase, phase.calibration_stalls, phase.calibration_ms
        );
    }
    while sim.tick()? == TickOutcome::Continue {}
    if shutdown::requested() {
        shutdown::say_if_launcher_ended("sim-process");
    }
    let report = sim.finish()?;
    if let Some(path) = &config.report {
        report
            .write_json(path)
            .map_err(|e| SimServeError::Report(path.clone(), e))?;
    }
    println!("{}", report.summary_text());
    println!("{}", format_table(report.latency_ns.rows()));
    let shown = report.slowest_ticks.len().min(SLOWEST_SHOWN);
    if shown > 0 {
        println!("{}", slowest_ticks_table(&report.slowest_ticks[..shown]));
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn episode_seeds_are_distinct_and_reproducible() {
        let seeds: Vec<u64> = (0..1000).map(|e| episode_seed(7, e)).collect();
        let mut unique = seeds.clone();
        unique.sort_unstable();
        unique.dedup();
        assert_eq!(unique.len(), seeds.len());
        assert_eq!(episode_seed(7, 3), seeds[3]);
        assert_ne!(episode_seed(8, 3), seeds[3]);
    }
}
