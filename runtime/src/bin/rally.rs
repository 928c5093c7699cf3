//! `rally`: starts the simulator and the policy process on their cores and collects the run
//! report. It links neither: it finds `sim-process` and `policy-process` next to itself.

use std::ffi::OsString;
use std::io::{BufRead, BufReader, Write};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStderr, Command, ExitCode, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use clap::{Args, Parser, Subcommand};
use rally_runtime::accounting::latency::{Percentiles, format_table, micros};
use rally_runtime::accounting::memory::{MemoryLog, instance_processes, resident_kib};
use rally_runtime::accounting::report::{RunReport, check_output_path, hex_hash};
use rally_runtime::accounting::steal::{StealSnapshot, steal_summary};
use rally_runtime::cli::{PolicyServeArgs, SimServeArgs, parse_duration};
use rally_runtime::loops::inject::{Delay, FaultKind, FaultSpec};
use rally_runtime::loops::params::{describe_accepted, publish_file, read_blob_file};
use rally_runtime::loops::policy_loop::{
    DEFAULT_POLICY_SPIN_WINDOW_US, PolicyLoopConfig, WaitMode, spins_continuously,
};
use rally_runtime::loops::rehearsal::RehearsalLeads;
use rally_runtime::loops::replay::{
    ReplayOutcome, ReplayStep, drive, missing_swap_blob, replay_steps,
};
use rally_runtime::loops::sim_loop::{
    DEFAULT_COMMAND_DEADLINE_US, DEFAULT_PERIOD_US, DEFAULT_PHASE_CALIBRATION_MS,
    DEFAULT_REPORT_EVERY_S, DEFAULT_SIM_SPIN_WINDOW_US, MAX_PHASE_CALIBRATION_MS, RUNNING_LINE,
    SimFlagNames, SimLoopConfig,
};
use rally_runtime::plumbing::clock::seconds_option;
use rally_runtime::plumbing::pacer::{MAX_SPIN_WINDOW_US, Mode};
use rally_runtime::plumbing::realtime::{self, DEFAULT_FIFO_PRIORITY, RealtimeRequest};
use rally_runtime::plumbing::shutdown;
use rally_runtime::qualification::gaps::Stall;
use rally_runtime::qualification::{pingpong, stall_probe};
use rally_runtime::record::reader::Recording;
use rally_runtime::record::view::{DEFAULT_MAX_TICKS, view_recording};
use shm_schemas::frames::{InstanceName, MAX_PARAM_BLOB_BYTES};

#[derive(Parser)]
#[command(
    name = "rally",
    about = "Run Rally's simulator and policy process together"
)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run N throws and print a summary (and a JSON report with --report).
    Play(PlayArgs),
    /// Run for a duration with a status line every few seconds.
    Soak(SoakArgs),
    /// Measure the iceoryx2 ping-pong floor and the full loop in the same run.
    Bench(BenchArgs),
    /// Send a parameter blob to a running policy process.
    Publish(PublishArgs),
    /// Qualify the machine: spin on each core and report when and for how long it was
    /// taken away, with the hypervisor's steal time (run it on a quiet machine).
    Probe(ProbeArgs),
    /// Feed a recording's observations to a policy in lockstep and compare every command
    /// with the recorded one, bit for bit (exit 0 only when all are identical).
    Replay(ReplayArgs),
    /// Play K throws at each of N injected policy delays (realtime, or lockstep with the
    /// delay emulated), for one policy or several, and tabulate success, hits and misses
    /// per delay (and plot them as SVG).
    Sweep(SweepArgs),
    /// Write a recording as one self-contained HTML page that replays it in 3-D, with a
    /// timeline of each tick's latency and misses (docs/RECORDING.md, "Watch").
    View(ViewArgs),
    /// The echo side of `rally bench`'s ping-pong (started by `rally bench`).
    #[command(hide = true)]
    PingpongEcho(EchoArgs),
}

#[derive(Args, Clone)]
struct SetupArgs {
    /// Instance name (default: unique per run).
    #[arg(long)]
    instance: Option<InstanceName>,
    /// Parameter blob (default: the repository's policies/default.safetensors).
    #[arg(long)]
    policy: Option<PathBuf>,
    /// How the policy waits for observations.
    #[arg(long, value_enum, default_value_t = WaitMode::Spin)]
    wait: WaitMode,
    /// Run seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Ball distribution of the throws: forehand, backhand, full or range:A,B (the values of
    /// `trainer eval --dist`; the simulator checks it).
    #[arg(long, default_value = "forehand")]
    dist: String,
    /// Core of the simulator.
    #[arg(long, default_value_t = 0)]
    sim_core: usize,
    /// Core of the policy process.
    #[arg(long, default_value_t = 1)]
    policy_core: usize,
    /// Keep both processes under the normal scheduler (no SCHED_FIFO).
    #[arg(long)]
    no_fifo: bool,
    /// Keep only the policy process under the normal scheduler (e.g. with
    /// --policy-spin-window-us 20000, a policy that polls all the time).
    #[arg(long)]
    policy_no_fifo: bool,
    /// Spin mode: the policy sleeps between ticks until this long before the next
    /// observation is due, then polls; 0 or half the period or more polls all the time.
    #[arg(long, default_value_t = DEFAULT_POLICY_SPIN_WINDOW_US, value_parser = clap::value_parser!(u64).range(0..=MAX_SPIN_WINDOW_US))]
    policy_spin_window_us: u64,
    /// The simulator sleeps until this long before each tick deadline, then spins.
    #[arg(long, default_value_t = DEFAULT_SIM_SPIN_WINDOW_US, value_parser = clap::value_parser!(u64).range(0..=MAX_SPIN_WINDOW_US))]
    sim_spin_window_us: u64,
    /// The simulator rehearses the exchange these many microseconds before each deadline
    /// (comma-separated; 0: never).
    #[arg(long, default_value_t = RehearsalLeads::DEFAULT, value_parser = RehearsalLeads::parse)]
    rehearsal_lead_us: RehearsalLeads,
    /// The simulator spins this long before the first tick to place its deadlines away
    /// from periodic stalls (0: no calibration).
    #[arg(long, default_value_t = DEFAULT_PHASE_CALIBRATION_MS, value_parser = clap::value_parser!(u64).range(0..=MAX_PHASE_CALIBRATION_MS))]
    phase_calibration_ms: u64,
    /// Command deadline after each observation's publish time, microseconds (shorter than
    /// the 10 ms period).
    #[arg(long, default_value_t = DEFAULT_COMMAND_DEADLINE_US, value_parser = clap::value_parser!(u64).range(1..DEFAULT_PERIOD_US))]
    command_deadline_us: u64,
    /// Realtime: also start a hot-standby policy process on the simulator's core, one
    /// SCHED_FIFO priority below the simulator, which answers a tick that the policy has not
    /// answered this many microseconds after its observation went out (0: no standby). It
    /// covers the ticks whose policy core the machine stops. [default: 500 for realtime
    /// `play` and `soak`; 0 for `bench`, which measures the loop alone, and for lockstep]
    #[arg(long)]
    standby_after_us: Option<u64>,
    /// Write an HdrHistogram interval log here.
    #[arg(long)]
    interval_log: Option<PathBuf>,
    /// Record the run to this MCAP file: every frame with its timestamps, every miss with
    /// its cause, every parameter swap, the configuration, the report and the policy blob
    /// (docs/RECORDING.md; `rally replay` plays it back).
    #[arg(long)]
    record: Option<PathBuf>,
    /// Inject a seeded timing fault (repeatable): policy-delay=8ms | =2ms..12ms |
    /// =lognormal:3ms:12ms (median:p99), policy-stall=50ms/10s, drop-command, sim-late=3ms;
    /// each optionally with ,ticks=K..L and ,p=P. The policy (not the hot standby) gets the
    /// policy's faults; the report and the recording mark the misses on the ticks they fell
    /// on (docs/RUNTIME.md, "Injected faults").
    #[arg(long)]
    inject: Vec<String>,
    /// The faults' seed [default: the run's --seed].
    #[arg(long)]
    inject_seed: Option<u64>,
    /// Rewrite the report, marked in progress, this often while the run goes on (the
    /// simulator does, off its control thread), so that a killed simulator leaves its
    /// report up to then.
    #[arg(long, allow_negative_numbers = true, default_value_t = DEFAULT_REPORT_EVERY_S)]
    report_every_s: f64,
}

#[derive(Args)]
struct PlayArgs {
    #[command(flatten)]
    setup: SetupArgs,
    /// Throws (episodes) to run.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..))]
    throws: u64,
    /// Pacing mode.
    #[arg(long, value_enum, default_value_t = Mode::Realtime)]
    mode: Mode,
    /// Write the JSON report here.
    #[arg(long)]
    report: Option<PathBuf>,
}

#[derive(Args)]
struct SoakArgs {
    #[command(flatten)]
    setup: SetupArgs,
    /// How long to run (e.g. 10m).
    #[arg(long, value_parser = parse_duration)]
    duration: Duration,
    /// Seconds between status lines.
    #[arg(long, default_value_t = 5.0)]
    status_every_s: f64,
    /// Write the JSON report here.
    #[arg(long)]
    report: Option<PathBuf>,
}

#[derive(Args)]
struct BenchArgs {
    #[command(flatten)]
    setup: SetupArgs,
    /// Recorded ping-pong round trips.
    #[arg(long, default_value_t = 200_000)]
    rounds: u64,
    /// Unrecorded warm-up round trips.
    #[arg(long, default_value_t = 20_000)]
    warmup: u64,
    /// How long to run the full loop.
    #[arg(long, value_parser = parse_duration, default_value = "30s")]
    loop_duration: Duration,
    /// Write the full loop's JSON report here.
    #[arg(long)]
    report: Option<PathBuf>,
}

#[derive(Args)]
struct ProbeArgs {
    /// How long to probe (e.g. 10m).
    #[arg(long, value_parser = parse_duration, default_value = "60s")]
    duration: Duration,
    /// Cores to probe, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "0,1")]
    cores: Vec<usize>,
    /// A gap between two clock reads of at least this long is a stall, microseconds.
    #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u64).range(1..))]
    threshold_us: u64,
    /// Probe under SCHED_FIFO 80 (spinning 90% of each second, under the kernel's RT
    /// limit), as the loop threads run; without it the probe runs under SCHED_OTHER and
    /// every other runnable task shows as a stall.
    #[arg(long)]
    fifo: bool,
    /// Write the JSON report here.
    #[arg(long)]
    report: Option<PathBuf>,
}

#[derive(Args)]
struct PublishArgs {
    /// Instance of the running policy process.
    #[arg(long)]
    instance: InstanceName,
    /// The blob to send.
    #[arg(long)]
    params: PathBuf,
    /// How long to wait for the policy process and its answer.
    #[arg(long, default_value_t = 10.0)]
    timeout_s: f64,
}

#[derive(Args)]
struct SweepArgs {
    /// The run's set-up; exactly one --inject is the swept range, policy-delay=A..B (the
    /// others apply at every step).
    #[command(flatten)]
    setup: SetupArgs,
    /// Delays to run, evenly from A to B.
    #[arg(long, default_value_t = 7, value_parser = clap::value_parser!(u64).range(2..=1000))]
    steps: u64,
    /// Throws at each delay.
    #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u64).range(1..))]
    throws: u64,
    /// Pacing mode. Lockstep emulates the delay: a tick whose delay reaches
    /// --command-deadline-us is a miss and the world gets the safe command, as in realtime,
    /// with nobody sleeping, so the same seed gives the same table.
    #[arg(long, value_enum, default_value_t = Mode::Realtime)]
    mode: Mode,
    /// Compare these policies (comma-separated) instead of --policy.
    #[arg(long, value_delimiter = ',')]
    policies: Vec<PathBuf>,
    /// Write the rows as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Plot success and hit rate against the delay, one line per policy, as SVG here.
    #[arg(long)]
    svg: Option<PathBuf>,
}

#[derive(Args)]
struct ReplayArgs {
    /// The recording (`rally play|soak --record RUN.mcap`).
    recording: PathBuf,
    /// Replay with this blob instead of the one attached to the recording.
    #[arg(long, conflicts_with = "world")]
    policy: Option<PathBuf>,
    /// Re-simulate the world instead: from the recorded seed and simulator options, stepped
    /// with the commands the simulator applied (`sim-process replay-world`), every recorded
    /// observation compared bit for bit with the re-simulated one.
    #[arg(long)]
    world: bool,
    /// Instance name (default: unique per run).
    #[arg(long)]
    instance: Option<InstanceName>,
    /// Core of the policy process.
    #[arg(long, default_value_t = 1)]
    policy_core: usize,
    /// How long to wait for each answer.
    #[arg(long, default_value_t = 10.0)]
    timeout_s: f64,
}

#[derive(Args)]
struct ViewArgs {
    /// The recording (`rally play|soak --record RUN.mcap`).
    recording: PathBuf,
    /// The page to write.
    #[arg(long)]
    output: PathBuf,
    /// Show at most the first N ticks (the page holds about 300 bytes a tick).
    #[arg(long, default_value_t = DEFAULT_MAX_TICKS as u64, value_parser = clap::value_parser!(u64).range(1..=MAX_VIEW_TICKS as u64))]
    max_ticks: u64,
}

/// The most ticks a page holds: a day of the loop, about 2.6 GB of page (a browser needs
/// several times that); anything more is a typing error.
const MAX_VIEW_TICKS: usize = 8_640_000;

#[derive(Args)]
struct EchoArgs {
    #[arg(long)]
    instance: InstanceName,
    #[arg(long)]
    core: Option<usize>,
    #[arg(long)]
    no_fifo: bool,
}

/// A failure with its exit code: 2 for bad input, 1 for a failed run.
struct Failure {
    code: u8,
    message: String,
}

fn bad_input(message: impl std::fmt::Display) -> Failure {
    Failure {
        code: 2,
        message: message.to_string(),
    }
}

fn failed(message: impl std::fmt::Display) -> Failure {
    Failure {
        code: 1,
        message: message.to_string(),
    }
}

fn main() -> ExitCode {
    let cli = match rally_cli::parse::<Cli>("rally") {
        Ok(cli) => cli,
        Err(code) => return code,
    };
    let result = match cli.command {
        Cmd::Play(args) => play(args),
        Cmd::Soak(args) => soak(args),
        Cmd::Bench(args) => bench(args),
        Cmd::Publish(args) => publish(args),
        Cmd::Probe(args) => probe(args),
        Cmd::Replay(args) => replay(args),
        Cmd::Sweep(args) => sweep(args),
        Cmd::View(args) => view(args),
        Cmd::PingpongEcho(args) => echo(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(failure) => {
            eprintln!("rally: {}", failure.message);
            ExitCode::from(failure.code)
        }
    }
}

fn sibling_binary(name: &str) -> Result<PathBuf, Failure> {
    let exe = std::env::current_exe().map_err(|e| failed(format!("cannot locate rally: {e}")))?;
    let dir = exe
        .parent()
        .ok_or_else(|| failed("rally has no parent directory"))?;
    let path = dir.join(name);
    if path.is_file() {
        Ok(path)
    } else {
        Err(failed(format!(
            "{} not found next to rally (build it: cargo build --release -p {name})",
            path.display()
        )))
    }
}

fn default_policy() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../policies/default.safetensors")
}

/// `path`, the policy of `setup` (given or the default), if the policy processes can read it.
fn resolve_policy(setup: &SetupArgs, path: PathBuf) -> Result<PathBuf, Failure> {
    if path.exists() {
        // What the policy processes will read, read the same way (no FIFO, no device, at
        // most the blob limit), so that they do not start only to refuse it.
        read_blob_file(&path, MAX_PARAM_BLOB_BYTES)
            .map_err(|e| bad_input(format!("cannot read the policy {}: {e}", path.display())))?;
        Ok(path)
    } else if setup.policy.is_some() {
        Err(bad_input(format!(
            "the policy {} does not exist",
            path.display()
        )))
    } else {
        Err(bad_input(format!(
            "the default policy {} does not exist; pass --policy",
            path.display()
        )))
    }
}

fn instance_of(setup: &SetupArgs, prefix: &str) -> InstanceName {
    setup.instance.clone().unwrap_or_else(|| {
        InstanceName::new(&format!("{prefix}-{}", std::process::id()))
            .expect("prefix and pid form a valid instance name")
    })
}

struct RunPlan {
    mode: Mode,
    /// `--standby-after-us`, resolved (0: no standby).
    standby_after_us: u64,
    throws: u64,
    duration: Option<Duration>,
    status_every_s: Option<f64>,
    report: PathBuf,
    /// Lockstep: the simulator emulates the policy's faults (`--emulate-policy-faults`) and
    /// the policy process is given none.
    emulate_policy_faults: bool,
}

/// `command`, set to end when this launcher dies (and to know its pid, to say why).
fn tie_to_launcher(command: &mut Command) -> &mut Command {
    let launcher = std::process::id();
    command.env(shutdown::LAUNCHER_PID_ENV, launcher.to_string());
    // SAFETY: the closure calls only async-signal-safe functions (prctl, getppid).
    unsafe { command.pre_exec(move || shutdown::end_with_launcher(launcher)) }
}

/// A child process of the launcher. Its standard error, if piped, is passed on line by line
/// by a thread that keeps the last line: the child's reason when it fails.
struct Launched {
    name: &'static str,
    child: Child,
    last_line: Arc<Mutex<String>>,
    tee: Option<std::thread::JoinHandle<()>>,
}

impl Launched {
    /// Starts `command` with its standard error passed on through the launcher's; with
    /// `running`, sets it once the child prints [`RUNNING_LINE`] (the simulator's loop runs).
    fn spawn(
        name: &'static str,
        command: &mut Command,
        running: Option<Arc<AtomicBool>>,
    ) -> Result<Self, Failure> {
        Self::spawn_with_memory(name, command, running, None)
    }

    /// [`Launched::spawn`], and with `memory` the resident memory of every process of the
    /// run in place of the simulator's own in its status lines.
    fn spawn_with_memory(
        name: &'static str,
        command: &mut Command,
        running: Option<Arc<AtomicBool>>,
        memory: Option<Arc<Mutex<String>>>,
    ) -> Result<Self, Failure> {
        let mut child = tie_to_launcher(command)
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| failed(format!("cannot start {name}: {e}")))?;
        let last_line = Arc::new(Mutex::new(String::new()));
        let tee = child.stderr.take().map(|stderr| {
            let last_line = last_line.clone();
            std::thread::spawn(move || {
                pass_on(stderr, &last_line, running.as_deref(), memory.as_deref())
            })
        });
        Ok(Self {
            name,
            child,
            last_line,
            tee,
        })
    }

    /// Starts `command` with the launcher's standard error.
    fn spawn_inheriting(name: &'static str, command: &mut Command) -> Result<Self, Failure> {
        let child = tie_to_launcher(command)
            .spawn()
            .map_err(|e| failed(format!("cannot start {name}: {e}")))?;
        Ok(Self {
            name,
            child,
            last_line: Arc::default(),
            tee: None,
        })
    }

    /// The child's reason for an exit: the last line it wrote to standard error, without its
    /// own prefix. Call once it has exited (waits for the end of its standard error).
    fn reason(&mut self) -> String {
        if let Some(tee) = self.tee.take() {
            let _ = tee.join();
        }
        let line = self
            .last_line
            .lock()
            .map(|line| line.clone())
            .unwrap_or_default();
        let binary = self.name.rsplit(' ').next().unwrap_or(self.name);
        let line = line.strip_prefix(&format!("{binary}: ")).unwrap_or(&line);
        let line = line.strip_prefix("error: ").unwrap_or(line);
        if line.is_empty() {
            "it printed no reason".to_string()
        } else {
            line.to_string()
        }
    }

    /// The failure of a child that ended with `status`: exit code 2 (bad input) if the
    /// child's was 2, else 1, and the child's reason.
    fn failure(&mut self, status: ExitStatus, when: &str) -> Failure {
        Failure {
            code: if status.code() == Some(2) { 2 } else { 1 },
            message: {
                let reason = self.reason();
                format!("{} {when} ({status}): {reason}", self.name)
            },
        }
    }
}

/// The part of the simulator's status line that gives its own resident memory.
const STATUS_RSS: &str = "| rss ";

/// Copies `stderr` to the launcher's standard error line by line, keeping the last non-empty
/// line in `last_line` and setting `running` at the simulator's [`RUNNING_LINE`]; with
/// `memory`, a status line's resident memory (the simulator's own) becomes every process's.
fn pass_on(
    stderr: ChildStderr,
    last_line: &Mutex<String>,
    running: Option<&AtomicBool>,
    memory: Option<&Mutex<String>>,
) {
    let mut reader = BufReader::new(stderr);
    let mut line = Vec::new();
    loop {
        line.clear();
        match reader.read_until(b'\n', &mut line) {
            Ok(0) | Err(_) => return,
            Ok(_) => {}
        }
        if let Some(memory) = memory
            && line.starts_with(b"[")
            && let Some(at) = line
                .windows(STATUS_RSS.len())
                .position(|w| w == STATUS_RSS.as_bytes())
            && let Ok(memory) = memory.lock()
            && !memory.is_empty()
        {
            line.truncate(at + STATUS_RSS.len());
            line.extend_from_slice(memory.as_bytes());
            line.push(b'\n');
        }
        let _ = std::io::stderr().lock().write_all(&line);
        let text = String::from_utf8_lossy(&line);
        let text = text.trim_end();
        if text.is_empty() {
            continue;
        }
        if let Some(running) = running
            && text.starts_with(RUNNING_LINE)
        {
            running.store(true, Ordering::Relaxed);
        }
        if let Ok(mut last) = last_line.lock() {
            *last = text.to_string();
        }
    }
}

/// Children that are killed if the launcher leaves early.
struct Children(Vec<Launched>);

impl Drop for Children {
    fn drop(&mut self) {
        for launched in &mut self.0 {
            if let Ok(None) = launched.child.try_wait() {
                let _ = launched.child.kill();
                let _ = launched.child.wait();
            }
        }
    }
}

fn wait_child(child: &mut Child, timeout: Option<Duration>) -> Option<ExitStatus> {
    let started = Instant::now();
    loop {
        if let Ok(Some(status)) = child.try_wait() {
            return Some(status);
        }
        if shutdown::requested() {
            // Forward the stop to the child so that it finishes its report.
            // SAFETY: kill with a child pid we own.
            unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
        }
        if timeout.is_some_and(|t| started.elapsed() > t) {
            return None;
        }
        std::thread::sleep(CHILD_POLL);
    }
}

/// How often the launcher looks at its children. Each wake-up is a timer interrupt (a VM exit
/// here) on a loop core, where the launcher runs too (see `ipc::DeadNodeCleaner`'s poll).
const CHILD_POLL: Duration = Duration::from_millis(100);

/// The hot standby's `--standby-after-us` for a run in `mode`: as given, or the command's
/// `default` in realtime (0: none). The default yields to a command deadline it does not fit.
fn standby_after_us(setup: &SetupArgs, mode: Mode, default: u64) -> u64 {
    match setup.standby_after_us {
        Some(given) => given,
        None if mode == Mode::Realtime && default < setup.command_deadline_us => default,
        None => 0,
    }
}

/// The default `--standby-after-us` of `rally play` and `rally soak`. The host stops one
/// vCPU for milliseconds several times a minute, and the 2 ms deadline cannot be kept through
/// a stop of the core that must answer; a standby on the other core that takes over a tick
/// the policy has not answered 500 us after its publish leaves itself time to answer before
/// the deadline, and covers most such ticks at a small cost to end to end. See
/// docs/decisions/0005-hot-standby.md (and docs/RUNTIME.md, "The hot standby").
const DEFAULT_STANDBY_AFTER_US: u64 = 500;

/// What no run of `setup` could start with, refused before anything starts.
fn check_setup(setup: &SetupArgs, mode: Mode) -> Result<(), Failure> {
    // Both loop threads run under SCHED_FIFO and the policy polls its core: on one core
    // the policy starves the simulator (or the simulator's spinning the policy) and the run
    // hangs. Only the hot standby, which waits on its event one priority below, shares the
    // simulator's core. Lockstep under the normal scheduler takes turns and runs.
    if setup.sim_core == setup.policy_core && (mode == Mode::Realtime || !setup.no_fifo) {
        return Err(bad_input(format!(
            "--sim-core {} and --policy-core {} are the same core: the policy would starve the simulator (give them different cores; only the hot standby shares the simulator's core{})",
            setup.sim_core,
            setup.policy_core,
            if mode == Mode::Lockstep {
                ", and lockstep runs both on one core with --no-fifo"
            } else {
                ""
            }
        )));
    }
    Ok(())
}

/// How `rally` names the simulator's options it spells differently, in the messages of the
/// simulator's config check ([`SimLoopConfig::validate_naming`]).
const RALLY_SIM_FLAGS: SimFlagNames = SimFlagNames {
    spin_window: "--sim-spin-window-us",
    interval: "--status-every-s",
};

/// The hot standby's SCHED_FIFO priority: below the simulator's on the same core, so that it
/// runs only while the simulator sleeps or waits for it.
const STANDBY_FIFO_PRIORITY: i32 = DEFAULT_FIFO_PRIORITY - 1;

/// `args` parsed as the child parses its options `T` (`sim-process serve` and
/// `policy-process serve` flatten the runtime's `SimServeArgs` and `PolicyServeArgs`), so
/// that a value the child would refuse is refused before anything starts.
fn child_options<T: clap::Args + clap::FromArgMatches>(
    name: &'static str,
    args: &[OsString],
) -> Result<T, Failure> {
    let command = T::augment_args(clap::Command::new(name).no_binary_name(true));
    command
        .try_get_matches_from(args)
        .and_then(|matches| T::from_arg_matches(&matches))
        .map_err(|e| bad_input(format!("{name}: {}", rally_cli::one_line("rally", &e))))
}

/// A list of command-line arguments.
#[derive(Default)]
struct Argv(Vec<OsString>);

impl Argv {
    fn flag(&mut self, flag: &str) -> &mut Self {
        self.0.push(flag.into());
        self
    }

    fn value(&mut self, flag: &str, value: impl Into<OsString>) -> &mut Self {
        self.0.push(flag.into());
        self.0.push(value.into());
        self
    }
}

/// A run's processes and their options, every value checked.
struct Prepared {
    instance: InstanceName,
    policy: PathBuf,
    sim_bin: PathBuf,
    policy_bin: PathBuf,
    sim_args: Argv,
    policy_args: Argv,
    standby_args: Option<Argv>,
    /// With --record: the directory of the blobs the policy accepts (made at launch,
    /// removed after it).
    swap_archive: Option<PathBuf>,
}

/// Removes a run's swap archive when the launch ends, however it ends.
struct RemoveDirOnDrop(Option<PathBuf>);

impl Drop for RemoveDirOnDrop {
    fn drop(&mut self) {
        if let Some(dir) = &self.0 {
            let _ = std::fs::remove_dir_all(dir);
        }
    }
}

/// Runs the loop of `plan`: [`prepare`], then [`launch`].
fn run_loop(setup: &SetupArgs, plan: &RunPlan, prefix: &str) -> Result<RunReport, Failure> {
    let prepared = prepare(setup, plan, prefix)?;
    launch(setup, plan, &prepared)
}

/// Checks everything a run of `plan` needs and builds its processes' options, checked as
/// they will check them; starts nothing.
fn prepare(setup: &SetupArgs, plan: &RunPlan, prefix: &str) -> Result<Prepared, Failure> {
    check_setup(setup, plan.mode)?;
    let policy = setup.policy.clone().unwrap_or_else(default_policy);
    let instance = instance_of(setup, prefix);
    let policy_fifo = !(setup.no_fifo || setup.policy_no_fifo);
    let mut policy_args = Argv::default();
    policy_args
        .value("--instance", instance.as_str())
        .value("--policy", &policy)
        .value("--core", setup.policy_core.to_string())
        .value("--wait", setup.wait.as_str())
        .value("--spin-window-us", setup.policy_spin_window_us.to_string());
    if !policy_fifo {
        policy_args.flag("--no-fifo");
    }
    let inject_seed = setup.inject_seed.unwrap_or(setup.seed).to_string();
    if !setup.inject.is_empty() && !plan.emulate_policy_faults {
        policy_args.value("--inject-seed", &inject_seed);
        for fault in &setup.inject {
            policy_args.value("--inject", fault);
        }
    }

    let standby_args = (plan.standby_after_us != 0).then(|| {
        let mut args = Argv::default();
        args.flag("--standby")
            .value("--instance", instance.as_str())
            .value("--policy", &policy)
            .value("--core", setup.sim_core.to_string())
            .value("--fifo-priority", STANDBY_FIFO_PRIORITY.to_string());
        if setup.no_fifo {
            args.flag("--no-fifo");
        }
        args
    });

    let mut sim_args = Argv::default();
    sim_args
        .value("--instance", instance.as_str())
        .value("--mode", plan.mode.as_str())
        .value("--throws", plan.throws.to_string())
        .value("--seed", setup.seed.to_string())
        .value("--core", setup.sim_core.to_string())
        .value("--fifo-priority", DEFAULT_FIFO_PRIORITY.to_string())
        .value(
            "--command-deadline-us",
            setup.command_deadline_us.to_string(),
        )
        .value("--spin-window-us", setup.sim_spin_window_us.to_string())
        .value("--rehearsal-lead-us", setup.rehearsal_lead_us.to_string())
        .value(
            "--phase-calibration-ms",
            setup.phase_calibration_ms.to_string(),
        )
        .value("--report", &plan.report)
        .value("--report-every-s", setup.report_every_s.to_string());
    if let Some(duration) = plan.duration {
        sim_args.value("--duration", format!("{}s", duration.as_secs_f64()));
    }
    if let Some(every) = plan.status_every_s {
        sim_args
            .flag("--status")
            .value("--interval-s", every.to_string());
    }
    if let Some(log) = &setup.interval_log {
        sim_args.value("--interval-log", log);
    }
    if setup.no_fifo {
        sim_args.flag("--no-fifo");
    }
    if plan.standby_after_us != 0 {
        sim_args.value("--standby-after-us", plan.standby_after_us.to_string());
    }
    if !setup.inject.is_empty() {
        sim_args.value("--inject-seed", &inject_seed);
        for fault in &setup.inject {
            sim_args.value("--inject", fault);
        }
        if plan.emulate_policy_faults {
            sim_args.flag("--emulate-policy-faults");
        }
    }
    // A recorded run keeps every blob the policy accepts in a directory of its own, from
    // which the simulator's recorder attaches each swap's blob (docs/RECORDING.md).
    let swap_archive = setup.record.as_ref().map(|_| {
        std::env::temp_dir().join(format!(
            "rally-swaps-{}-{}",
            std::process::id(),
            instance.as_str()
        ))
    });
    if let (Some(record), Some(archive)) = (&setup.record, &swap_archive) {
        sim_args
            .value("--record", record)
            .value("--record-policy", &policy)
            .value("--record-swaps-from", archive);
        policy_args.value("--archive-accepted", archive);
    }

    // Every value as the children will check it, before any of them starts: parsed as they
    // parse it, and their configs validated as they validate them.
    let sim_options = child_options::<SimServeArgs>("sim-process serve", &sim_args.0)?;
    SimLoopConfig::from(&sim_options)
        .validate_naming(&RALLY_SIM_FLAGS)
        .map_err(bad_input)?;
    // The ball distribution is the simulator's own option (the runtime knows no physics):
    // passed on, and checked by sim-process, whose one-line refusal the launcher reports.
    sim_args.value("--dist", &setup.dist);
    for args in std::iter::once(&policy_args).chain(&standby_args) {
        let options = child_options::<PolicyServeArgs>("policy-process serve", &args.0)?;
        PolicyLoopConfig::from(&options)
            .validate()
            .map_err(|e| bad_input(format!("policy-process serve: {e}")))?;
    }
    let policy = resolve_policy(setup, policy)?;
    let sim_bin = sibling_binary("sim-process")?;
    let policy_bin = sibling_binary("policy-process")?;
    Ok(Prepared {
        instance,
        policy,
        sim_bin,
        policy_bin,
        sim_args,
        policy_args,
        standby_args,
        swap_archive,
    })
}

/// Starts the processes of `prepared` and waits for the run's end; a process that exits
/// before the simulator's loop runs ends the launch at once with that process's reason.
fn launch(setup: &SetupArgs, plan: &RunPlan, prepared: &Prepared) -> Result<RunReport, Failure> {
    shutdown::install_handlers();
    let Prepared {
        instance,
        policy,
        sim_bin,
        policy_bin,
        sim_args,
        policy_args,
        standby_args,
        swap_archive,
    } = prepared;
    if let Some(dir) = swap_archive {
        std::fs::create_dir_all(dir).map_err(|e| {
            failed(format!(
                "cannot make the directory {} for the swapped blobs of the recording: {e}",
                dir.display()
            ))
        })?;
    }
    let _remove_archive = RemoveDirOnDrop(swap_archive.clone());
    let policy_fifo = !(setup.no_fifo || setup.policy_no_fifo);

    if policy_fifo
        && setup.wait == WaitMode::Spin
        && plan.mode == Mode::Realtime
        && spins_continuously(setup.policy_spin_window_us, DEFAULT_PERIOD_US)
        && let Some(warning) = realtime::rt_throttling_warning("the policy process")
    {
        eprintln!("rally: warning: {warning}");
    }
    let _ = std::fs::remove_file(&plan.report);
    eprintln!("rally: instance {instance}, policy {}", policy.display());
    let running = Arc::new(AtomicBool::new(false));
    let mut children = Children(Vec::new());
    children.0.push(Launched::spawn(
        "policy-process",
        Command::new(policy_bin).arg("serve").args(&policy_args.0),
        None,
    )?);
    let memory = MemorySampler::start(instance, running.clone());
    children.0.push(Launched::spawn_with_memory(
        "sim-process",
        Command::new(sim_bin).arg("serve").args(&sim_args.0),
        Some(running.clone()),
        Some(memory.status.clone()),
    )?);
    if let Some(args) = standby_args {
        children.0.push(Launched::spawn(
            "standby policy-process",
            Command::new(policy_bin).arg("serve").args(&args.0),
            None,
        )?);
    }
    let (policies, sim) = children.0.split_at_mut(1);
    let (sim, standby) = sim.split_at_mut(1);
    let sim = &mut sim[0];
    // Until the simulator's loop runs, a policy process that exits ends the launch at once,
    // with its reason: the simulator would wait its whole connect timeout for it.
    let sim_status = loop {
        if let Ok(Some(status)) = sim.child.try_wait() {
            break status;
        }
        if shutdown::requested() {
            // Forward the stop to the simulator so that it finishes its report.
            // SAFETY: kill with a child pid we own.
            unsafe { libc::kill(sim.child.id() as i32, libc::SIGTERM) };
        } else if !running.load(Ordering::Relaxed) {
            for launched in policies.iter_mut().chain(standby.iter_mut()) {
                if let Ok(Some(status)) = launched.child.try_wait() {
                    return Err(launched.failure(status, "exited during start-up"));
                }
            }
        }
        std::thread::sleep(CHILD_POLL);
    };
    if !sim_status.success() {
        // The report the simulator kept current says how far the run got; the memory is
        // added to it. The policy processes are killed on the way out rather than left to
        // wait for a simulator that has gone.
        if let Ok(mut report) = RunReport::read_json(&plan.report) {
            report.memory = memory.finish();
            let _ = report.write_json(&plan.report);
        }
        return Err(sim.failure(sim_status, "failed"));
    }
    for launched in policies.iter_mut().chain(standby.iter_mut()) {
        match wait_child(&mut launched.child, Some(Duration::from_secs(5))) {
            Some(status) if status.success() => {}
            Some(status) => eprintln!("rally: warning: {} ended with {status}", launched.name),
            None => eprintln!(
                "rally: warning: {} did not exit after the run; killed it",
                launched.name
            ),
        }
    }
    let mut report = RunReport::read_json(&plan.report).map_err(failed)?;
    report.memory = memory.finish();
    report
        .write_json(&plan.report)
        .map_err(|e| failed(format!("cannot write {}: {e}", plan.report.display())))?;
    Ok(report)
}

/// How often the launcher samples the resident memory of the run's processes.
const MEMORY_SAMPLE_EVERY: Duration = Duration::from_secs(2);

/// The launcher's thread that samples the resident memory of every process of a run (the
/// launcher's own and those /proc shows on the instance, restarted ones too) every
/// [`MEMORY_SAMPLE_EVERY`] from when the simulator's loop runs (before, the processes are
/// still loading), for the report and the soak's status line.
struct MemorySampler {
    log: Arc<Mutex<MemoryLog>>,
    /// The newest round, for the status line.
    status: Arc<Mutex<String>>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl MemorySampler {
    fn start(instance: &InstanceName, running: Arc<AtomicBool>) -> Self {
        let log = Arc::new(Mutex::new(MemoryLog::default()));
        let status = Arc::new(Mutex::new(String::new()));
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let (log, status, stop) = (log.clone(), status.clone(), stop.clone());
            let instance = instance.as_str().to_owned();
            std::thread::Builder::new()
                .name("memory-sampler".into())
                .spawn(move || {
                    while !running.load(Ordering::Relaxed) && !stop.load(Ordering::Relaxed) {
                        std::thread::sleep(CHILD_POLL);
                    }
                    let started = Instant::now();
                    while !stop.load(Ordering::Relaxed) {
                        Self::sample(&instance, started, &log, &status);
                        let next = Instant::now() + MEMORY_SAMPLE_EVERY;
                        while Instant::now() < next && !stop.load(Ordering::Relaxed) {
                            std::thread::sleep(CHILD_POLL);
                        }
                    }
                })
                .ok()
        };
        Self {
            log,
            status,
            stop,
            thread,
        }
    }

    fn sample(instance: &str, started: Instant, log: &Mutex<MemoryLog>, status: &Mutex<String>) {
        let launcher = std::process::id();
        let round: Vec<(&'static str, u32, u64)> = instance_processes(instance)
            .into_iter()
            .chain([(launcher, "launcher")])
            .filter_map(|(pid, role)| Some((role, pid, resident_kib(pid)?)))
            .collect();
        if let Ok(mut log) = log.lock() {
            log.record(started.elapsed().as_secs_f64(), round);
            if let Ok(mut status) = status.lock() {
                *status = log.status();
            }
        }
    }

    /// Stops the thread and gives every process's account.
    fn finish(mut self) -> Vec<rally_runtime::accounting::report::ProcessMemory> {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
        self.log.lock().map(|log| log.summary()).unwrap_or_default()
    }
}

impl Drop for MemorySampler {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

/// Where the run's report goes: `--report` (checked now, so that a report that could not be
/// written does not cost the run) or a temporary file.
fn report_path(given: &Option<PathBuf>, prefix: &str) -> Result<PathBuf, Failure> {
    match given {
        Some(path) => {
            check_output_path("--report", path).map_err(bad_input)?;
            Ok(path.clone())
        }
        None => {
            Ok(std::env::temp_dir().join(format!("rally-{prefix}-{}.json", std::process::id())))
        }
    }
}

fn play(args: PlayArgs) -> Result<(), Failure> {
    let plan = RunPlan {
        mode: args.mode,
        standby_after_us: standby_after_us(&args.setup, args.mode, DEFAULT_STANDBY_AFTER_US),
        throws: args.throws,
        duration: None,
        status_every_s: None,
        report: report_path(&args.report, "play")?,
        emulate_policy_faults: false,
    };
    let report = run_loop(&args.setup, &plan, "play")?;
    if args.report.is_some() {
        eprintln!("rally: report written to {}", plan.report.display());
    } else {
        let _ = std::fs::remove_file(&plan.report);
    }
    eprintln!(
        "rally: {} throws, success rate {:.3} (legal {:.3}), hit rate {:.3}, {} deadline misses ({}{}){}",
        report.throws,
        report.success_rate,
        report.legal_success_rate,
        report.hit_rate,
        report.deadline_misses,
        report.miss_causes.summary(),
        report.injection_note(),
        report.standby_note()
    );
    Ok(())
}

fn soak(args: SoakArgs) -> Result<(), Failure> {
    // --status-every-s is the simulator's --interval-s, checked with its config.
    let plan = RunPlan {
        mode: Mode::Realtime,
        standby_after_us: standby_after_us(&args.setup, Mode::Realtime, DEFAULT_STANDBY_AFTER_US),
        throws: 0,
        duration: Some(args.duration),
        status_every_s: Some(args.status_every_s),
        report: report_path(&args.report, "soak")?,
        emulate_policy_faults: false,
    };
    let report = run_loop(&args.setup, &plan, "soak")?;
    eprintln!(
        "rally: soak of {:.0} s: {} cycles, {} deadline misses ({}{}), end-to-end p99 {} us, tick lateness p99 {} us (max {} us), {} late wake-ups, {} overrun ticks, {} skipped periods; host steal {}",
        report.duration_s,
        report.cycles,
        report.deadline_misses,
        report.miss_causes.summary(),
        report.standby_note(),
        micros(report.latency_ns.end_to_end.p99),
        micros(report.latency_ns.tick_lateness.p99),
        micros(report.latency_ns.tick_lateness.max),
        report.late_wakeups,
        report.overrun_ticks,
        report.skipped_periods,
        steal_summary(&report.host_steal, Some(report.duration_s))
    );
    Ok(())
}

fn bench(args: BenchArgs) -> Result<(), Failure> {
    shutdown::install_handlers();
    // Everything the loop needs is checked before the floor's minute of measuring, not
    // after it.
    let plan = RunPlan {
        mode: Mode::Realtime,
        standby_after_us: standby_after_us(&args.setup, Mode::Realtime, 0),
        throws: 0,
        duration: Some(args.loop_duration),
        status_every_s: None,
        report: report_path(&args.report, "bench")?,
        emulate_policy_faults: false,
    };
    let prepared = prepare(&args.setup, &plan, "bench")?;
    let instance = &prepared.instance;
    let floor_instance = InstanceName::new(&format!("{instance}-floor"))
        .map_err(|e| bad_input(format!("instance name: {e}")))?;
    let rally = std::env::current_exe().map_err(|e| failed(format!("cannot locate rally: {e}")))?;
    let mut echo_cmd = Command::new(&rally);
    echo_cmd
        .args(["pingpong-echo", "--instance", floor_instance.as_str()])
        .args(["--core", &args.setup.policy_core.to_string()]);
    if args.setup.no_fifo {
        echo_cmd.arg("--no-fifo");
    } else if let Some(warning) = realtime::rt_throttling_warning("the ping-pong floor") {
        eprintln!("rally: warning: {warning}");
    }
    let mut echo = Children(vec![Launched::spawn_inheriting(
        "the echo process",
        &mut echo_cmd,
    )?]);
    let steal_before_floor = StealSnapshot::read();
    let floor_started = Instant::now();
    // The pinger runs on a helper thread so that the launcher's own affinity stays untouched.
    let pinger = {
        let floor_instance = floor_instance.clone();
        let request = RealtimeRequest {
            core: Some(args.setup.sim_core),
            fifo_priority: (!args.setup.no_fifo).then_some(DEFAULT_FIFO_PRIORITY),
            lock_memory: true,
        };
        let (warmup, rounds) = (args.warmup, args.rounds);
        std::thread::spawn(move || {
            let setup = realtime::apply(request);
            for warning in &setup.warnings {
                eprintln!("rally: warning: {warning}");
            }
            pingpong::run_pinger(&floor_instance, warmup, rounds)
        })
    };
    let floor = pinger
        .join()
        .map_err(|_| failed("the ping-pong thread panicked"))?
        .map_err(|e| failed(e.to_string()))?;
    // The floor and the loop run minutes apart on a shared host: a bound missed in a minute
    // the host took much more from the loop than from the floor says more about the host.
    let floor_steal = StealSnapshot::read().since(&steal_before_floor);
    let floor_s = floor_started.elapsed().as_secs_f64();
    let _ = wait_child(&mut echo.0[0].child, Some(Duration::from_secs(2)));
    drop(echo);
    let floor = Percentiles::of(&floor);

    let report = launch(&args.setup, &plan, &prepared)?;
    let e2e = report.latency_ns.end_to_end;
    let inference = report.latency_ns.inference;
    println!();
    println!(
        "rally bench: ping-pong floor (round trip, {} rounds) vs full loop ({:.0} s, {} cycles)",
        args.rounds, report.duration_s, report.cycles
    );
    print!(
        "{}",
        format_table([
            ("floor_round_trip", floor),
            ("loop_end_to_end", e2e),
            ("loop_inference", inference),
            ("loop_tick_lateness", report.latency_ns.tick_lateness),
        ])
    );
    let ratio = |a: u64, b: u64| {
        if b == 0 {
            f64::NAN
        } else {
            a as f64 / b as f64
        }
    };
    println!(
        "end-to-end / floor: p50 {:.2}x, p99 {:.2}x; target p99 <= 2 x floor p99 + inference p99 = {} us: {}",
        ratio(e2e.p50, floor.p50),
        ratio(e2e.p99, floor.p99),
        micros(2 * floor.p99 + inference.p99),
        if e2e.p99 <= 2 * floor.p99 + inference.p99 {
            "met"
        } else {
            "missed"
        }
    );
    println!(
        "deadline misses: {} in {} ticks ({}{}{}); cadence: {} late wake-ups, {} overrun ticks, {} skipped periods",
        report.deadline_misses,
        report.cycles,
        report.miss_causes.summary(),
        report.injection_note(),
        report.standby_note(),
        report.late_wakeups,
        report.overrun_ticks,
        report.skipped_periods
    );
    println!(
        "host steal: floor ({:.1} s) {}; loop ({:.1} s) {}",
        floor_s,
        steal_summary(&floor_steal, Some(floor_s)),
        report.duration_s,
        steal_summary(&report.host_steal, Some(report.duration_s))
    );
    Ok(())
}

fn probe(args: ProbeArgs) -> Result<(), Failure> {
    // Checked before the start line, so bad input gets its one line only.
    stall_probe::core_ids(&args.cores).map_err(|e| bad_input(e.to_string()))?;
    if let Some(path) = &args.report {
        check_output_path("--report", path).map_err(bad_input)?;
    }
    let scheduling = if args.fifo {
        stall_probe::ProbeScheduling::Fifo(DEFAULT_FIFO_PRIORITY)
    } else {
        stall_probe::ProbeScheduling::Normal
    };
    eprintln!(
        "rally: probing cores {:?} for {:.1} s under {} (stall = gap of {} us or more)",
        args.cores,
        args.duration.as_secs_f64(),
        if args.fifo {
            format!("SCHED_FIFO {DEFAULT_FIFO_PRIORITY}, 90% duty")
        } else {
            "SCHED_OTHER".to_string()
        },
        args.threshold_us
    );
    let report = stall_probe::run(
        &args.cores,
        args.duration,
        args.threshold_us * 1000,
        scheduling,
    )
    .map_err(|e| match e {
        stall_probe::ProbeError::FifoRefused => bad_input(e.to_string()),
        other => failed(other.to_string()),
    })?;
    let rows: Vec<(String, Percentiles)> = report
        .cores
        .iter()
        .flat_map(|c| {
            [
                (format!("core {} clock-read gap", c.core), c.gap_ns),
                (format!("core {} stall", c.core), c.stall_ns),
            ]
        })
        .collect();
    print!(
        "{}",
        format_table(rows.iter().map(|(name, p)| (name.as_str(), *p)))
    );
    let listed = |stalls: &[Stall]| {
        stalls
            .iter()
            .map(|s| {
                format!(
                    "{:.1}: {:.2}",
                    s.start_ns as f64 / 1e9,
                    s.length_ns as f64 / 1e6
                )
            })
            .collect::<Vec<_>>()
            .join(", ")
    };
    for core in &report.cores {
        println!(
            "core {}: {} stalls ({:.0}/s), {:.1} ms stalled, {:.0} ms steal; longest (at s: ms): {}",
            core.core,
            core.stalls,
            core.stalls_per_s,
            core.stalled_ms,
            core.steal_ms,
            listed(&core.longest)
        );
        println!(
            "core {}: share of stalls starting within 100 us of one phase: {}",
            core.core,
            core.periodic
                .iter()
                .map(|p| format!(
                    "{:.0}% mod {} ms (at {:.0} us)",
                    100.0 * p.share_near_peak,
                    p.period_us / 1e3,
                    p.peak_phase_us
                ))
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    if report.cores.len() > 1 {
        println!(
            "all cores stalled together {} times; longest (at s: ms): {}",
            report.simultaneous_stalls,
            listed(&report.simultaneous_longest)
        );
    }
    let mut intervals = report.intervals_between_1ms_stalls_s.clone();
    if !intervals.is_empty() {
        let listed = if intervals.len() <= 20 {
            intervals
                .iter()
                .map(|s| format!("{s:.1}"))
                .collect::<Vec<_>>()
                .join(", ")
        } else {
            "(see --report)".to_owned()
        };
        intervals.sort_by(f64::total_cmp);
        println!(
            "seconds between stalls of 1 ms or more on core {}: median {:.2}, min {:.2}, max {:.2}: {listed}",
            report.cores[0].core,
            intervals[intervals.len() / 2],
            intervals[0],
            intervals[intervals.len() - 1],
        );
    }
    println!(
        "seconds with steal time (at s: ms per core): {}",
        report
            .steal
            .iter()
            .map(|s| format!(
                "{:.0}: {}",
                s.at_s,
                s.steal_ms
                    .iter()
                    .map(|v| format!("{v:.0}"))
                    .collect::<Vec<_>>()
                    .join("/")
            ))
            .collect::<Vec<_>>()
            .join(", ")
    );
    if let Some(path) = &args.report {
        let text = serde_json::to_string_pretty(&report).expect("the report serializes");
        std::fs::write(path, text)
            .map_err(|e| failed(format!("cannot write {}: {e}", path.display())))?;
    }
    Ok(())
}

/// One step of a sweep.
#[derive(serde::Serialize)]
struct SweepRow {
    policy: String,
    delay_ms: f64,
    throws: u64,
    cycles: u64,
    success_rate: f64,
    hit_rate: f64,
    deadline_misses: u64,
    injected_misses: u64,
    standby_answers: u64,
}

/// `rally sweep`: the swept delay range out of the --inject list, then one run per policy
/// and delay (the other faults at every step; realtime, or lockstep with the faults
/// emulated by the simulator), then the table, JSON and SVG.
fn sweep(args: SweepArgs) -> Result<(), Failure> {
    let (range, others): (Vec<&String>, Vec<&String>) = args
        .setup
        .inject
        .iter()
        .partition(|f| f.starts_with("policy-delay=") && f.contains(".."));
    let [range] = range.as_slice() else {
        return Err(bad_input(
            "rally sweep needs exactly one --inject policy-delay=A..B (the swept delays)",
        ));
    };
    let (low_ns, high_ns) = match FaultSpec::parse(range).map_err(bad_input)?.kind {
        FaultKind::PolicyDelay(Delay::Uniform(low, high)) if range.split(',').count() == 1 => {
            (low, high)
        }
        _ => {
            return Err(bad_input(format!(
                "--inject {range:?}: the swept range is policy-delay=A..B, with no ticks= or p="
            )));
        }
    };
    for path in [&args.json, &args.svg].into_iter().flatten() {
        check_output_path("--json/--svg", path).map_err(bad_input)?;
    }
    let policies = if args.policies.is_empty() {
        vec![args.setup.policy.clone().unwrap_or_else(default_policy)]
    } else {
        args.policies.clone()
    };
    let mut rows = Vec::new();
    for (p, policy) in policies.iter().enumerate() {
        for step in 0..args.steps {
            let delay_ns = low_ns + (high_ns - low_ns) * step / (args.steps - 1);
            let mut setup = args.setup.clone();
            setup.policy = Some(policy.clone());
            setup.instance = Some(
                InstanceName::new(&format!("sweep-{}-{p}-{step}", std::process::id()))
                    .map_err(|e| bad_input(format!("instance name: {e}")))?,
            );
            setup.inject = others.iter().map(|f| f.to_string()).collect();
            setup.inject.push(format!("policy-delay={delay_ns}ns"));
            let plan = RunPlan {
                mode: args.mode,
                // The misses are the policy's: no standby unless asked for.
                standby_after_us: standby_after_us(&setup, args.mode, 0),
                throws: args.throws,
                duration: None,
                status_every_s: None,
                report: report_path(&None, &format!("sweep-{p}-{step}"))?,
                emulate_policy_faults: args.mode == Mode::Lockstep,
            };
            let report = run_loop(&setup, &plan, "sweep")?;
            let _ = std::fs::remove_file(&plan.report);
            rows.push(SweepRow {
                policy: policy.display().to_string(),
                delay_ms: delay_ns as f64 / 1e6,
                throws: report.throws,
                cycles: report.cycles,
                success_rate: report.success_rate,
                hit_rate: report.hit_rate,
                deadline_misses: report.deadline_misses,
                injected_misses: report.injection.as_ref().map_or(0, |i| i.injected_misses),
                standby_answers: report.standby_answers,
            });
        }
    }
    println!(
        "{:<40} {:>9} {:>7} {:>8} {:>8} {:>8} {:>9}",
        "policy", "delay ms", "throws", "success", "hit", "misses", "injected"
    );
    for row in &rows {
        println!(
            "{:<40} {:>9.3} {:>7} {:>8.3} {:>8.3} {:>8} {:>9}",
            row.policy,
            row.delay_ms,
            row.throws,
            row.success_rate,
            row.hit_rate,
            row.deadline_misses,
            row.injected_misses
        );
    }
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&rows).expect("rows serialize");
        std::fs::write(path, text)
            .map_err(|e| failed(format!("cannot write {}: {e}", path.display())))?;
    }
    if let Some(path) = &args.svg {
        std::fs::write(path, sweep_svg(&rows, &policies))
            .map_err(|e| failed(format!("cannot write {}: {e}", path.display())))?;
    }
    Ok(())
}

/// Success (solid) and hit rate (dashed) against the injected delay, one colour per policy.
fn sweep_svg(rows: &[SweepRow], policies: &[PathBuf]) -> String {
    const W: f64 = 640.0;
    const H: f64 = 400.0;
    const M: f64 = 50.0;
    let max_delay = rows
        .iter()
        .map(|r| r.delay_ms)
        .fold(0.0, f64::max)
        .max(1e-9);
    let x = |d: f64| M + (W - 2.0 * M) * d / max_delay;
    let y = |rate: f64| H - M - (H - 2.0 * M) * rate;
    let colours = [
        "#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b",
    ];
    let mut svg = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{W}\" height=\"{H}\" viewBox=\"0 0 {W} {H}\">\n\
         <rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n\
         <line x1=\"{M}\" y1=\"{b}\" x2=\"{r}\" y2=\"{b}\" stroke=\"black\"/>\n\
         <line x1=\"{M}\" y1=\"{M}\" x2=\"{M}\" y2=\"{b}\" stroke=\"black\"/>\n\
         <text x=\"{cx}\" y=\"{lb}\" text-anchor=\"middle\" font-size=\"13\">injected policy delay (ms); max {max_delay:.1}</text>\n\
         <text x=\"12\" y=\"{M}\" font-size=\"13\">rate (0-1): success solid, hit dashed</text>\n",
        b = H - M,
        r = W - M,
        cx = W / 2.0,
        lb = H - 15.0,
    );
    for (p, policy) in policies.iter().enumerate() {
        let colour = colours[p % colours.len()];
        let name = policy.display().to_string();
        let points = |rate: fn(&SweepRow) -> f64| {
            rows.iter()
                .filter(|r| r.policy == name)
                .map(|r| format!("{:.1},{:.1}", x(r.delay_ms), y(rate(r))))
                .collect::<Vec<_>>()
                .join(" ")
        };
        svg += &format!(
            "<polyline class=\"success\" fill=\"none\" stroke=\"{colour}\" stroke-width=\"2\" points=\"{}\"/>\n",
            points(|r| r.success_rate)
        );
        svg += &format!(
            "<polyline class=\"hit\" fill=\"none\" stroke=\"{colour}\" stroke-dasharray=\"6 4\" points=\"{}\"/>\n",
            points(|r| r.hit_rate)
        );
        let escaped = name
            .replace('&', "&amp;")
            .replace('<', "&lt;")
            .replace('>', "&gt;");
        svg += &format!(
            "<text x=\"{}\" y=\"{}\" font-size=\"12\" fill=\"{colour}\">{escaped}</text>\n",
            M + 10.0,
            M + 16.0 * (p as f64 + 1.0)
        );
    }
    svg + "</svg>\n"
}

/// `rally view`: the output's directory checked first, then the recording read (refused in
/// one line as `rally replay` refuses it) and its first `--max-ticks` ticks written as one
/// page.
fn view(args: ViewArgs) -> Result<(), Failure> {
    check_output_path("--output", &args.output).map_err(bad_input)?;
    if same_file(&args.output, &args.recording) {
        return Err(bad_input(format!(
            "--output {} is the recording itself",
            args.output.display()
        )));
    }
    let viewed = view_recording(&args.recording, args.max_ticks as usize).map_err(bad_input)?;
    let write = || -> std::io::Result<u64> {
        let mut out = std::io::BufWriter::new(std::fs::File::create(&args.output)?);
        viewed.view.write_html(&mut out)?;
        drop(out);
        Ok(std::fs::metadata(&args.output)?.len())
    };
    let bytes = write().map_err(|e| failed(format!("writing {}: {e}", args.output.display())))?;
    println!(
        "rally view: wrote {} ({} of {} ticks, {} marks, {bytes} bytes)",
        args.output.display(),
        viewed.view.ticks().len(),
        viewed.observations,
        viewed.view.marks().len(),
    );
    Ok(())
}

/// Whether `a` and `b` name one existing file.
fn same_file(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    }
}

/// `rally replay`: read the recording (refused in one line if it is not a whole Rally
/// recording), start the policy process on the recorded or given blob, feed it the recorded
/// observations in lockstep and compare.
fn replay(args: ReplayArgs) -> Result<(), Failure> {
    if args.world {
        return replay_world(&args.recording);
    }
    let timeout = seconds_option("--timeout-s", args.timeout_s).map_err(bad_input)?;
    let recording = Recording::open(&args.recording).map_err(|e| bad_input(e.to_string()))?;
    let steps = replay_steps(&recording)
        .map_err(|e| bad_input(format!("cannot replay {}: {e}", args.recording.display())))?;
    if let Some((tick, hash)) = missing_swap_blob(&steps, &recording.swapped_blobs) {
        return Err(bad_input(format!(
            "cannot replay {}: the commands swap to parameters {} at tick {tick}, and the recording holds no blob of that hash (recorded without the policy's --archive-accepted)",
            args.recording.display(),
            hex_hash(hash)
        )));
    }
    let instance = args.instance.clone().unwrap_or_else(|| {
        InstanceName::new(&format!("replay-{}", std::process::id()))
            .expect("prefix and pid form a valid instance name")
    });
    // The policy: the one given, or the blob the recording carries, written out for the
    // policy process to read.
    let attached =
        std::env::temp_dir().join(format!("rally-replay-{}.safetensors", std::process::id()));
    let policy = match &args.policy {
        Some(path) => {
            read_blob_file(path, MAX_PARAM_BLOB_BYTES).map_err(|e| {
                bad_input(format!("cannot read the policy {}: {e}", path.display()))
            })?;
            path.clone()
        }
        None => {
            let (_, blob) = recording.policy_blob.as_ref().ok_or_else(|| {
                bad_input(format!(
                    "{} carries no policy blob; pass --policy",
                    args.recording.display()
                ))
            })?;
            std::fs::write(&attached, blob).map_err(|e| {
                failed(format!(
                    "cannot write the attached policy to {}: {e}",
                    attached.display()
                ))
            })?;
            attached.clone()
        }
    };
    let result = replay_with(
        &args,
        &instance,
        &policy,
        &steps,
        &recording.swapped_blobs,
        timeout,
    );
    let _ = std::fs::remove_file(&attached);
    let outcome = result?;
    let mut hash_note = if outcome.recorded_hash == outcome.replayed_hash {
        format!("policy {}", hex_hash(outcome.replayed_hash))
    } else {
        format!(
            "policy {} (recorded {})",
            hex_hash(outcome.replayed_hash),
            hex_hash(outcome.recorded_hash)
        )
    };
    if outcome.swaps > 0 {
        hash_note += &format!(
            ", {} recorded parameter swap{} replayed",
            outcome.swaps,
            if outcome.swaps == 1 { "" } else { "s" }
        );
    }
    match outcome.first {
        None => {
            println!(
                "rally replay: {} commands of {} ({} run), {hash_note}: all bit-identical",
                outcome.compared,
                args.recording.display(),
                recording.mode()
            );
            Ok(())
        }
        Some(first) => {
            println!(
                "rally replay: {} of {} commands differ ({hash_note}); first at tick {}, joint {} ({}): recorded {:e}, replayed {:e}",
                outcome.differing,
                outcome.compared,
                first.tick,
                first.joint,
                shm_schemas::robot::JOINT_NAMES[first.joint],
                first.recorded,
                first.replayed
            );
            Err(Failure {
                code: rally_cli::RUN_FAILED,
                message: format!(
                    "the replay diverged from {} at tick {}",
                    args.recording.display(),
                    first.tick
                ),
            })
        }
    }
}

/// `rally replay --world`: the simulator's binary re-simulates its own world (the runtime
/// links no physics); its lines and exit code are the launcher's.
fn replay_world(recording: &Path) -> Result<(), Failure> {
    let sim_bin = sibling_binary("sim-process")?;
    let status = Command::new(sim_bin)
        .arg("replay-world")
        .arg(recording)
        .status()
        .map_err(|e| failed(format!("cannot start sim-process: {e}")))?;
    match status.code() {
        Some(0) => Ok(()),
        // sim-process said why, in its one line.
        Some(code) => std::process::exit(code),
        None => Err(failed(format!(
            "sim-process replay-world ended with {status}"
        ))),
    }
}

/// Starts the policy process for a replay, drives it and waits for it to exit.
fn replay_with(
    args: &ReplayArgs,
    instance: &InstanceName,
    policy: &Path,
    steps: &[ReplayStep],
    swapped_blobs: &std::collections::BTreeMap<u64, Vec<u8>>,
    timeout: Duration,
) -> Result<ReplayOutcome, Failure> {
    shutdown::install_handlers();
    let policy_bin = sibling_binary("policy-process")?;
    let mut policy_args = Argv::default();
    policy_args
        .value("--instance", instance.as_str())
        .value("--policy", policy)
        .value("--core", args.policy_core.to_string())
        .value("--wait", "spin")
        .flag("--no-fifo")
        .flag("--no-mlock");
    let options = child_options::<PolicyServeArgs>("policy-process serve", &policy_args.0)?;
    PolicyLoopConfig::from(&options)
        .validate()
        .map_err(|e| bad_input(format!("policy-process serve: {e}")))?;
    let mut children = Children(vec![Launched::spawn(
        "policy-process",
        Command::new(policy_bin).arg("serve").args(&policy_args.0),
        None,
    )?]);
    let outcome = drive(
        instance,
        steps,
        swapped_blobs,
        Duration::from_secs(30),
        timeout,
    );
    let launched = &mut children.0[0];
    let outcome = match outcome {
        Ok(outcome) => outcome,
        Err(e) => {
            if let Ok(Some(status)) = launched.child.try_wait() {
                return Err(launched.failure(status, "exited"));
            }
            return Err(failed(format!("replay failed: {e}")));
        }
    };
    match wait_child(&mut launched.child, Some(Duration::from_secs(5))) {
        Some(status) if status.success() => {}
        Some(status) => eprintln!("rally: warning: policy-process ended with {status}"),
        None => {
            eprintln!("rally: warning: policy-process did not exit after the replay; killed it")
        }
    }
    Ok(outcome)
}

fn publish(args: PublishArgs) -> Result<(), Failure> {
    let timeout = seconds_option("--timeout-s", args.timeout_s).map_err(bad_input)?;
    let verdict = publish_file(&args.instance, &args.params, timeout).map_err(|e| {
        if e.is_bad_input() {
            bad_input(e.to_string())
        } else {
            failed(e.to_string())
        }
    })?;
    println!("{}", describe_accepted(&verdict));
    Ok(())
}

fn echo(args: EchoArgs) -> Result<(), Failure> {
    shutdown::install_handlers();
    let setup = realtime::apply(RealtimeRequest {
        core: args.core,
        fifo_priority: (!args.no_fifo).then_some(DEFAULT_FIFO_PRIORITY),
        lock_memory: true,
    });
    for warning in &setup.warnings {
        eprintln!("rally pingpong-echo: warning: {warning}");
    }
    pingpong::run_echo(&args.instance)
        .map(|_| ())
        .map_err(|e| failed(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn options(args: &[&str]) -> Vec<OsString> {
        args.iter().map(OsString::from).collect()
    }

    #[test]
    fn the_children_s_options_are_checked_as_the_children_check_them() {
        let sim = |args: &[&str]| {
            child_options::<SimServeArgs>("sim-process serve", &options(args))
                .and_then(|o| SimLoopConfig::from(&o).validate().map_err(bad_input))
                .map_err(|f| (f.code, f.message))
        };
        assert!(sim(&["--instance", "x", "--throws", "3"]).is_ok());
        for (args, expected) in [
            (
                &["--instance", "x", "--command-deadline-us", "0"][..],
                "sim-process serve: invalid value '0' for '--command-deadline-us <COMMAND_DEADLINE_US>'",
            ),
            (&["--instance", "x", "--duration", "0s"], "must be positive"),
            (
                &["--instance", "x", "--command-deadline-us", "10000"],
                "--command-deadline-us 10000 must be shorter than the period",
            ),
            (
                &["--instance", "x", "--status", "--interval-s", "1e-300"],
                "--interval-s 1e-300 is shorter than the period (10000 us)",
            ),
        ] {
            let (code, message) = sim(args).unwrap_err();
            assert_eq!(code, 2, "{args:?}");
            assert!(message.contains(expected), "{args:?}: {message}");
            assert!(!message.contains('\n'), "{message}");
        }
        let policy = child_options::<PolicyServeArgs>(
            "policy-process serve",
            &options(&[
                "--instance",
                "x",
                "--policy",
                "p",
                "--spin-window-us",
                "2000000",
            ]),
        );
        assert!(
            policy
                .err()
                .is_some_and(|f| f.message.contains("--spin-window-us")),
        );
    }
}
