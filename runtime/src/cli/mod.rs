//! The command-line faces of the loops' configs: the options of `sim-process serve` and
//! `policy-process serve` (which flatten these clap structs into their own commands, and
//! which `rally` parses the options it passes on with), and the duration parser of every
//! `--duration`. Each converts into its loop's plain config ([`SimLoopConfig`],
//! [`PolicyLoopConfig`]), which holds the defaults and the one `validate()`.

use std::path::PathBuf;
use std::time::Duration;

use clap::Args;
use shm_schemas::frames::InstanceName;

use crate::loops::policy_loop::{
    DEFAULT_POLICY_SPIN_WINDOW_US, DEFAULT_SILENCE_CHECK_MS, MAX_SILENCE_CHECK_MS,
    PolicyLoopConfig, ServeRole, WaitMode,
};
use crate::loops::rehearsal::RehearsalLeads;
use crate::loops::sim_loop::{
    DEFAULT_COMMAND_DEADLINE_US, DEFAULT_INTERVAL_S, DEFAULT_LOCKSTEP_TIMEOUT_MS,
    DEFAULT_PERIOD_US, DEFAULT_PHASE_CALIBRATION_MS, DEFAULT_REPORT_EVERY_S,
    DEFAULT_SIM_SPIN_WINDOW_US, DEFAULT_THROWS, LOCKSTEP_TIMEOUT_MS_RANGE,
    MAX_PHASE_CALIBRATION_MS, MAX_RUN_DURATION, MIN_RUN_DURATION, PERIOD_US_RANGE, SimLoopConfig,
};
use crate::plumbing::ipc::DEFAULT_CONNECT_TIMEOUT_S;
use crate::plumbing::pacer::{Mode, SPIN_WINDOW_US_RANGE};
use crate::plumbing::realtime::{DEFAULT_FIFO_PRIORITY, FIFO_PRIORITY_RANGE, RealtimeRequest};

/// Scheduling options shared by both serve commands.
#[derive(Debug, Clone, Args)]
pub struct RealtimeArgs {
    /// Core to pin the control thread to.
    #[arg(long)]
    pub core: Option<usize>,
    /// SCHED_FIFO priority of the control thread.
    #[arg(long, default_value_t = DEFAULT_FIFO_PRIORITY, value_parser = clap::value_parser!(i32).range(FIFO_PRIORITY_RANGE))]
    pub fifo_priority: i32,
    /// Keep the normal scheduler instead of SCHED_FIFO.
    #[arg(long)]
    pub no_fifo: bool,
    /// Do not mlockall.
    #[arg(long)]
    pub no_mlock: bool,
}

impl From<&RealtimeArgs> for RealtimeRequest {
    fn from(args: &RealtimeArgs) -> Self {
        Self {
            core: args.core,
            fifo_priority: (!args.no_fifo).then_some(args.fifo_priority),
            lock_memory: !args.no_mlock,
        }
    }
}

/// Parses durations like `10m`, `30s`, `1.5h`, `250ms` or a plain number of seconds, from
/// [`MIN_RUN_DURATION`] to [`MAX_RUN_DURATION`].
pub fn parse_duration(text: &str) -> Result<Duration, DurationError> {
    let text = text.trim();
    let split = text
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(text.len());
    let (number, unit) = text.split_at(split);
    let refused = |problem| DurationError {
        text: text.to_owned(),
        problem,
    };
    let value: f64 = number
        .parse()
        .map_err(|_| refused(DurationProblem::NotANumber))?;
    let seconds = match unit {
        "" | "s" => value,
        "ms" => value / 1e3,
        "m" | "min" => value * 60.0,
        "h" => value * 3600.0,
        other => return Err(refused(DurationProblem::UnknownUnit(other.to_owned()))),
    };
    if !seconds.is_finite() || seconds <= 0.0 {
        return Err(refused(DurationProblem::NotPositive));
    }
    if seconds > MAX_RUN_DURATION.as_secs_f64() {
        return Err(refused(DurationProblem::TooLong));
    }
    if seconds < MIN_RUN_DURATION.as_secs_f64() {
        return Err(refused(DurationProblem::TooShort));
    }
    Ok(Duration::from_secs_f64(seconds))
}

/// A duration [`parse_duration`] refused: the text and what is wrong with it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DurationError {
    /// The text given (trimmed).
    pub text: String,
    /// What is wrong with it.
    pub problem: DurationProblem,
}

/// What is wrong with a [`DurationError`]'s text.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DurationProblem {
    /// It does not start with a number.
    NotANumber,
    /// Its unit is none of ms, s, m (min) or h.
    UnknownUnit(String),
    /// It is zero, negative or not finite.
    NotPositive,
    /// It is longer than [`MAX_RUN_DURATION`].
    TooLong,
    /// It is shorter than [`MIN_RUN_DURATION`].
    TooShort,
}

impl std::fmt::Display for DurationError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let text = &self.text;
        match &self.problem {
            DurationProblem::NotANumber => write!(
                f,
                "{text:?} is not a duration (examples: 90s, 10m, 1.5h, 250ms)"
            ),
            DurationProblem::UnknownUnit(unit) => write!(
                f,
                "unknown duration unit {unit:?} in {text:?} (use ms, s, m or h)"
            ),
            DurationProblem::NotPositive => write!(f, "the duration {text:?} must be positive"),
            DurationProblem::TooLong => write!(
                f,
                "the duration {text:?} is longer than 30 days, the longest run this takes"
            ),
            DurationProblem::TooShort => write!(
                f,
                "the duration {text:?} is shorter than 1 ms, the shortest run this takes"
            ),
        }
    }
}

impl std::error::Error for DurationError {}

/// `sim-process serve` options.
#[derive(Debug, Clone, Args)]
pub struct SimServeArgs {
    /// Instance name: the setup's services are rally/v<schema>/<instance>/...
    #[arg(long)]
    pub instance: InstanceName,
    /// Pacing mode.
    #[arg(long, value_enum, default_value_t = Mode::Realtime)]
    pub mode: Mode,
    /// Episodes (throws) to run; 0 runs until --duration or a stop signal.
    #[arg(long, default_value_t = DEFAULT_THROWS)]
    pub throws: u64,
    /// Stop after this long (e.g. 10m), whatever the number of throws.
    #[arg(long, value_parser = parse_duration)]
    pub duration: Option<Duration>,
    /// Run seed; episode seeds are derived from it.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Control period in microseconds (10000 = the contract's 100 Hz).
    #[arg(long, default_value_t = DEFAULT_PERIOD_US, value_parser = clap::value_parser!(u64).range(PERIOD_US_RANGE))]
    pub period_us: u64,
    /// Realtime: a command arriving later than this after its observation was published is a
    /// miss.
    #[arg(long, default_value_t = DEFAULT_COMMAND_DEADLINE_US, value_parser = clap::value_parser!(u64).range(1..))]
    pub command_deadline_us: u64,
    /// Realtime: sleep until this long before each deadline, then spin (keeping the next
    /// observation's sample and the ports in cache). A wake-up that comes later than this
    /// shows as tick lateness.
    #[arg(long, default_value_t = DEFAULT_SIM_SPIN_WINDOW_US, value_parser = clap::value_parser!(u64).range(SPIN_WINDOW_US_RANGE))]
    pub spin_window_us: u64,
    /// Realtime: these many microseconds before each deadline (comma-separated, e.g.
    /// 200,20), send a rehearsal frame that the policy answers at once without acting, so
    /// that both sides' transport paths are in cache when the real observation goes out (0:
    /// no rehearsal). Each must be shorter than the spin window.
    #[arg(long, default_value_t = RehearsalLeads::DEFAULT, value_parser = RehearsalLeads::parse)]
    pub rehearsal_lead_us: RehearsalLeads,
    /// Realtime: before the first tick, spin this long on the control thread, fold the
    /// stalls it sees onto one period and put the deadlines where the fewest came near
    /// (0: the first deadline is one period after the start, at whatever phase that is).
    #[arg(long, default_value_t = DEFAULT_PHASE_CALIBRATION_MS, value_parser = clap::value_parser!(u64).range(0..=MAX_PHASE_CALIBRATION_MS))]
    pub phase_calibration_ms: u64,
    /// Realtime: accept a hot standby's answer (`policy-process serve --standby`, on this
    /// core at a lower SCHED_FIFO priority) for a tick whose policy command has not come this
    /// long after its observation went out; must be shorter than --command-deadline-us.
    /// Without it no standby is used.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    pub standby_after_us: Option<u64>,
    /// Lockstep: a command not received within this long is a miss.
    #[arg(long, default_value_t = DEFAULT_LOCKSTEP_TIMEOUT_MS, value_parser = clap::value_parser!(u64).range(LOCKSTEP_TIMEOUT_MS_RANGE))]
    pub lockstep_timeout_ms: u64,
    /// How long to wait for the policy process to connect before the first tick.
    #[arg(long, default_value_t = DEFAULT_CONNECT_TIMEOUT_S)]
    pub connect_timeout_s: f64,
    /// Write the JSON run report here.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// With --report: rewrite the report, marked in progress, this often while the run goes
    /// on (at the end of the first --interval-s interval past it), so that a killed
    /// simulator leaves its report up to then.
    #[arg(long, allow_negative_numbers = true, default_value_t = DEFAULT_REPORT_EVERY_S)]
    pub report_every_s: f64,
    /// Write an HdrHistogram interval log here (one interval per --interval-s).
    #[arg(long)]
    pub interval_log: Option<PathBuf>,
    /// Length of one interval of the interval log and the status line.
    #[arg(long, default_value_t = DEFAULT_INTERVAL_S)]
    pub interval_s: f64,
    /// Print a status line (cycles, misses, latency p99, resident memory) every interval.
    #[arg(long)]
    pub status: bool,
    /// Record the run to this MCAP file (docs/RECORDING.md).
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Inject a timing fault (repeatable; docs/RUNTIME.md, "Injected faults"): the simulator
    /// applies `sim-late` and marks the ticks every fault falls on.
    #[arg(long)]
    pub inject: Vec<String>,
    /// The faults' seed (the same as the policy process's).
    #[arg(long, default_value_t = 0)]
    pub inject_seed: u64,
    /// With --record: attach this policy blob to the recording (what `rally replay` plays
    /// by default).
    #[arg(long, requires = "record")]
    pub record_policy: Option<PathBuf>,
    /// With --record: attach every swapped-in parameter blob the commands show, read from
    /// this directory (the policy's `--archive-accepted`), so that `rally replay` swaps as
    /// the run did.
    #[arg(long, requires = "record")]
    pub record_swaps_from: Option<PathBuf>,
    /// Lockstep: emulate the policy's --inject faults here, the policy process being given
    /// none: a tick whose planned delay reaches --command-deadline-us, or whose answer is to
    /// be dropped, is a miss and the world gets the safe command, as in realtime; nobody
    /// sleeps, and the run is deterministic (`rally sweep --mode lockstep`).
    #[arg(long)]
    pub emulate_policy_faults: bool,
    /// Scheduling of the control thread: its core, SCHED_FIFO priority and mlockall (`--core`,
    /// `--fifo-priority`, `--no-fifo`, `--no-mlock`).
    #[command(flatten)]
    pub realtime: RealtimeArgs,
}

impl From<&SimServeArgs> for SimLoopConfig {
    fn from(args: &SimServeArgs) -> Self {
        Self {
            instance: args.instance.clone(),
            mode: args.mode,
            throws: args.throws,
            duration: args.duration,
            seed: args.seed,
            period_us: args.period_us,
            command_deadline_us: args.command_deadline_us,
            spin_window_us: args.spin_window_us,
            rehearsal_lead_us: args.rehearsal_lead_us,
            phase_calibration_ms: args.phase_calibration_ms,
            standby_after_us: args.standby_after_us,
            lockstep_timeout_ms: args.lockstep_timeout_ms,
            connect_timeout_s: args.connect_timeout_s,
            report: args.report.clone(),
            report_every_s: args.report_every_s,
            interval_log: args.interval_log.clone(),
            interval_s: args.interval_s,
            status: args.status,
            record: args.record.clone(),
            record_policy: args.record_policy.clone(),
            record_swaps_from: args.record_swaps_from.clone(),
            emulate_policy_faults: args.emulate_policy_faults,
            inject: args.inject.clone(),
            inject_seed: args.inject_seed,
            realtime: RealtimeRequest::from(&args.realtime),
        }
    }
}

/// `policy-process serve` options.
#[derive(Debug, Clone, Args)]
pub struct PolicyServeArgs {
    /// Instance name (the same as the simulator's).
    #[arg(long)]
    pub instance: InstanceName,
    /// Parameter blob to start with.
    #[arg(long)]
    pub policy: PathBuf,
    /// How to wait for observations.
    #[arg(long, value_enum, default_value_t = WaitMode::Spin)]
    pub wait: WaitMode,
    /// How long to wait for a simulator to appear.
    #[arg(long, default_value_t = DEFAULT_CONNECT_TIMEOUT_S)]
    pub connect_timeout_s: f64,
    /// After this long without an observation, check whether the simulator is still alive.
    #[arg(long, default_value_t = DEFAULT_SILENCE_CHECK_MS, value_parser = clap::value_parser!(u64).range(0..=MAX_SILENCE_CHECK_MS))]
    pub silence_check_ms: u64,
    /// Spin mode, realtime simulator: sleep after each answer until this long before the next
    /// observation is due (one period after the last one's deadline), then poll; 0, or half the
    /// period or more, polls all the time. A SCHED_FIFO thread that never sleeps is
    /// throttled by the kernel (kernel.sched_rt_runtime_us) and starves the core's other
    /// tasks; one that sleeps must wake early enough to absorb its wake-up latency, which on
    /// a kernel without preemption (preempt=none) or in a VM reaches milliseconds.
    #[arg(long, default_value_t = DEFAULT_POLICY_SPIN_WINDOW_US, value_parser = clap::value_parser!(u64).range(SPIN_WINDOW_US_RANGE))]
    pub spin_window_us: u64,
    /// Run as the instance's hot standby instead of its policy: answer every observation, in
    /// order, on the standby's own command service when the simulator wakes it (after the
    /// policy's answer, to keep the same history; at once when the policy is late), so that
    /// a simulator started with `--standby-after-us` has an answer when the policy's core is
    /// taken away. Meant for the simulator's core at a lower SCHED_FIFO priority than the
    /// simulator; it always waits on its event (`--wait` and `--spin-window-us` do not apply).
    #[arg(long)]
    pub standby: bool,
    /// Inject a timing fault into this policy's answers (repeatable; docs/RUNTIME.md,
    /// "Injected faults"): `policy-delay`, `policy-stall` and `drop-command` apply here.
    #[arg(long)]
    pub inject: Vec<String>,
    /// The faults' seed (the same as the simulator's).
    #[arg(long, default_value_t = 0)]
    pub inject_seed: u64,
    /// Write every accepted parameter blob to this directory (named by its hash) before it
    /// is swapped in, for the simulator's recorder (`sim-process serve --record-swaps-from`;
    /// `rally --record` passes both). A blob that cannot be written is refused.
    #[arg(long)]
    pub archive_accepted: Option<PathBuf>,
    /// Scheduling of the control thread: its core, SCHED_FIFO priority and mlockall (`--core`,
    /// `--fifo-priority`, `--no-fifo`, `--no-mlock`).
    #[command(flatten)]
    pub realtime: RealtimeArgs,
}

impl From<&PolicyServeArgs> for PolicyLoopConfig {
    fn from(args: &PolicyServeArgs) -> Self {
        Self {
            instance: args.instance.clone(),
            policy: args.policy.clone(),
            wait: args.wait,
            connect_timeout_s: args.connect_timeout_s,
            silence_check_ms: args.silence_check_ms,
            spin_window_us: args.spin_window_us,
            role: if args.standby {
                ServeRole::Standby
            } else {
                ServeRole::Primary
            },
            inject: args.inject.clone(),
            inject_seed: args.inject_seed,
            archive_accepted: args.archive_accepted.clone(),
            realtime: RealtimeRequest::from(&args.realtime),
        }
    }
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;

    #[test]
    fn durations_parse_with_units_and_reject_nonsense() {
        assert_eq!(parse_duration("10m"), Ok(Duration::from_secs(600)));
        assert_eq!(parse_duration("1.5h"), Ok(Duration::from_secs(5400)));
        assert_eq!(parse_duration("250ms"), Ok(Duration::from_millis(250)));
        assert_eq!(parse_duration("42"), Ok(Duration::from_secs(42)));
        assert!(
            parse_duration("ten")
                .unwrap_err()
                .to_string()
                .contains("not a duration")
        );
        assert!(
            parse_duration("5y")
                .unwrap_err()
                .to_string()
                .contains("unknown duration unit")
        );
        assert_eq!(
            parse_duration("0s").unwrap_err().to_string(),
            "the duration \"0s\" must be positive"
        );
        assert_eq!(parse_duration("720h"), Ok(MAX_RUN_DURATION));
        assert_eq!(parse_duration("1ms"), Ok(MIN_RUN_DURATION));
        for huge in ["720.001h", "99999999999999999999999h", "3000000s"] {
            let message = parse_duration(huge).unwrap_err().to_string();
            assert!(message.contains("longer than 30 days"), "{huge}: {message}");
        }
        assert!(
            parse_duration("0.0000000001s")
                .unwrap_err()
                .to_string()
                .contains("shorter than 1 ms")
        );
    }

    #[derive(Parser)]
    struct SimCli {
        #[command(flatten)]
        args: SimServeArgs,
    }

    #[derive(Parser)]
    struct PolicyCli {
        #[command(flatten)]
        args: PolicyServeArgs,
    }

    #[test]
    fn the_command_lines_defaults_are_the_configs_defaults() {
        let instance = InstanceName::new("x").unwrap();
        let sim = SimCli::parse_from(["sim", "--instance", "x"]).args;
        assert_eq!(
            SimLoopConfig::from(&sim),
            SimLoopConfig::new(instance.clone())
        );
        let policy = PolicyCli::parse_from(["policy", "--instance", "x", "--policy", "p"]).args;
        assert_eq!(
            PolicyLoopConfig::from(&policy),
            PolicyLoopConfig::new(instance, PathBuf::from("p"))
        );
    }

    #[test]
    fn the_recording_and_emulation_options_reach_the_configs_and_are_checked() {
        let sim = SimCli::parse_from([
            "sim",
            "--instance",
            "x",
            "--mode",
            "lockstep",
            "--record",
            "run.mcap",
            "--record-swaps-from",
            "swaps",
            "--emulate-policy-faults",
        ])
        .args;
        let config = SimLoopConfig::from(&sim);
        assert_eq!(config.record_swaps_from, Some(PathBuf::from("swaps")));
        assert!(config.emulate_policy_faults);
        assert_eq!(config.validate(), Ok(()));
        // A realtime policy injects its faults itself: emulating them too is refused.
        let realtime = SimLoopConfig {
            mode: Mode::Realtime,
            ..config
        };
        assert_eq!(
            realtime.validate().unwrap_err().to_string(),
            "--emulate-policy-faults needs --mode lockstep (a realtime policy injects its faults itself)"
        );
        // The swapped blobs are read for a recording only.
        assert!(
            SimCli::try_parse_from(["sim", "--instance", "x", "--record-swaps-from", "d"]).is_err()
        );
        let policy = PolicyCli::parse_from([
            "policy",
            "--instance",
            "x",
            "--policy",
            "p",
            "--archive-accepted",
            "swaps",
        ])
        .args;
        assert_eq!(
            PolicyLoopConfig::from(&policy).archive_accepted,
            Some(PathBuf::from("swaps"))
        );
    }

    #[test]
    fn the_scheduling_flags_make_the_request() {
        let sim = SimCli::parse_from([
            "sim",
            "--instance",
            "x",
            "--core",
            "1",
            "--no-fifo",
            "--no-mlock",
        ])
        .args;
        assert_eq!(
            SimLoopConfig::from(&sim).realtime,
            RealtimeRequest {
                core: Some(1),
                fifo_priority: None,
                lock_memory: false,
            }
        );
        let standby = PolicyCli::parse_from([
            "policy",
            "--instance",
            "x",
            "--policy",
            "p",
            "--standby",
            "--fifo-priority",
            "79",
        ])
        .args;
        let config = PolicyLoopConfig::from(&standby);
        assert_eq!(config.role, ServeRole::Standby);
        assert_eq!(config.realtime.fifo_priority, Some(79));
        assert_eq!(config.effective_wait(), WaitMode::Event);
    }
}
