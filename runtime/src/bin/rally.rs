//! `rally`: starts the simulator and the policy process on their cores and collects the run
//! report. It links neither: it finds `sim-process` and `policy-process` next to itself.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitCode, ExitStatus};
use std::time::{Duration, Instant};

use clap::{Args, Parser, Subcommand};
use rally_runtime::latency::{Percentiles, format_table, micros};
use rally_runtime::params::{describe_accepted, publish_file};
use rally_runtime::pingpong;
use rally_runtime::policy_loop::{DEFAULT_POLICY_SPIN_WINDOW_US, WaitMode, spins_continuously};
use rally_runtime::realtime::{self, RealtimeRequest};
use rally_runtime::rehearsal::RehearsalLeads;
use rally_runtime::report::RunReport;
use rally_runtime::shutdown;
use rally_runtime::sim_loop::{
    DEFAULT_PHASE_CALIBRATION_MS, DEFAULT_SIM_SPIN_WINDOW_US, Mode, parse_duration,
};
use rally_runtime::stall_probe;
use rally_runtime::steal::{StealSnapshot, steal_summary};
use shm_schemas::frames::InstanceName;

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
    #[arg(long, default_value_t = DEFAULT_POLICY_SPIN_WINDOW_US)]
    policy_spin_window_us: u64,
    /// The simulator sleeps until this long before each tick deadline, then spins.
    #[arg(long, default_value_t = DEFAULT_SIM_SPIN_WINDOW_US)]
    sim_spin_window_us: u64,
    /// The simulator rehearses the exchange these many microseconds before each deadline
    /// (comma-separated; 0: never).
    #[arg(long, default_value_t = RehearsalLeads::DEFAULT, value_parser = RehearsalLeads::parse)]
    rehearsal_lead_us: RehearsalLeads,
    /// The simulator spins this long before the first tick to place its deadlines away
    /// from periodic stalls (0: no calibration).
    #[arg(long, default_value_t = DEFAULT_PHASE_CALIBRATION_MS, value_parser = clap::value_parser!(u64).range(0..=10_000))]
    phase_calibration_ms: u64,
    /// Command deadline after each observation's publish time, microseconds.
    #[arg(long, default_value_t = 2_000)]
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

fn bad_input(message: impl Into<String>) -> Failure {
    Failure {
        code: 2,
        message: message.into(),
    }
}

fn failed(message: impl Into<String>) -> Failure {
    Failure {
        code: 1,
        message: message.into(),
    }
}

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(error) if !error.use_stderr() => {
            // --help and --version.
            print!("{error}");
            return ExitCode::SUCCESS;
        }
        Err(error) => {
            let rendered = error.render().to_string();
            let line = rendered
                .lines()
                .next()
                .unwrap_or("error: invalid arguments");
            eprintln!("rally: {}", line.trim_start_matches("error: "));
            return ExitCode::from(2);
        }
    };
    let result = match cli.command {
        Cmd::Play(args) => play(args),
        Cmd::Soak(args) => soak(args),
        Cmd::Bench(args) => bench(args),
        Cmd::Publish(args) => publish(args),
        Cmd::Probe(args) => probe(args),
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

fn resolve_policy(setup: &SetupArgs) -> Result<PathBuf, Failure> {
    let path = setup.policy.clone().unwrap_or_else(default_policy);
    if path.is_file() {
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

/// The simulator's period as `rally` runs it (sim-process's default, the contract's 100 Hz).
const PERIOD_US: u64 = 10_000;

struct RunPlan {
    mode: Mode,
    /// `--standby-after-us`, resolved (0: no standby).
    standby_after_us: u64,
    throws: u64,
    duration: Option<Duration>,
    status_every_s: Option<f64>,
    report: PathBuf,
}

/// Children that are killed if the launcher leaves early.
struct Children(Vec<(&'static str, Child)>);

impl Drop for Children {
    fn drop(&mut self) {
        for (_, child) in &mut self.0 {
            if let Ok(None) = child.try_wait() {
                let _ = child.kill();
                let _ = child.wait();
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
fn check_setup(setup: &SetupArgs, mode: Mode, standby_after_us: u64) -> Result<(), Failure> {
    if standby_after_us != 0 {
        if mode == Mode::Lockstep {
            return Err(bad_input(
                "--standby-after-us is for realtime runs: lockstep waits for the policy's every answer",
            ));
        }
        if standby_after_us >= setup.command_deadline_us {
            return Err(bad_input(format!(
                "--standby-after-us {} must be shorter than --command-deadline-us {}",
                standby_after_us, setup.command_deadline_us
            )));
        }
    }
    setup
        .rehearsal_lead_us
        .check_fits(setup.sim_spin_window_us, "--sim-spin-window-us")
        .map_err(bad_input)
}

/// The simulator's SCHED_FIFO priority (sim-process's default) and the hot standby's, below it
/// on the same core so that it runs only while the simulator sleeps or waits for it.
const SIM_FIFO_PRIORITY: i32 = 80;
const STANDBY_FIFO_PRIORITY: i32 = SIM_FIFO_PRIORITY - 1;

fn run_loop(setup: &SetupArgs, plan: &RunPlan, prefix: &str) -> Result<RunReport, Failure> {
    shutdown::install_handlers();
    check_setup(setup, plan.mode, plan.standby_after_us)?;
    let policy = resolve_policy(setup)?;
    let sim_bin = sibling_binary("sim-process")?;
    let policy_bin = sibling_binary("policy-process")?;
    let instance = instance_of(setup, prefix);
    let policy_fifo = !(setup.no_fifo || setup.policy_no_fifo);
    if policy_fifo
        && setup.wait == WaitMode::Spin
        && plan.mode == Mode::Realtime
        && spins_continuously(setup.policy_spin_window_us, PERIOD_US)
        && let Some(warning) = realtime::rt_throttling_warning("the policy process")
    {
        eprintln!("rally: warning: {warning}");
    }

    let mut policy_cmd = Command::new(&policy_bin);
    policy_cmd
        .args(["serve", "--instance", instance.as_str(), "--policy"])
        .arg(&policy)
        .args(["--core", &setup.policy_core.to_string()])
        .args([
            "--wait",
            match setup.wait {
                WaitMode::Spin => "spin",
                WaitMode::Event => "event",
            },
        ])
        .args(["--spin-window-us", &setup.policy_spin_window_us.to_string()]);
    if !policy_fifo {
        policy_cmd.arg("--no-fifo");
    }

    let standby_cmd = (plan.standby_after_us != 0).then(|| {
        let mut cmd = Command::new(&policy_bin);
        cmd.args([
            "serve",
            "--standby",
            "--instance",
            instance.as_str(),
            "--policy",
        ])
        .arg(&policy)
        .args(["--core", &setup.sim_core.to_string()])
        .args(["--fifo-priority", &STANDBY_FIFO_PRIORITY.to_string()]);
        if setup.no_fifo {
            cmd.arg("--no-fifo");
        }
        cmd
    });

    let mut sim_cmd = Command::new(&sim_bin);
    sim_cmd
        .args(["serve", "--instance", instance.as_str()])
        .args([
            "--mode",
            match plan.mode {
                Mode::Realtime => "realtime",
                Mode::Lockstep => "lockstep",
            },
        ])
        .args(["--throws", &plan.throws.to_string()])
        .args(["--seed", &setup.seed.to_string()])
        .args(["--core", &setup.sim_core.to_string()])
        .args(["--fifo-priority", &SIM_FIFO_PRIORITY.to_string()])
        .args([
            "--command-deadline-us",
            &setup.command_deadline_us.to_string(),
        ])
        .args(["--spin-window-us", &setup.sim_spin_window_us.to_string()])
        .args(["--rehearsal-lead-us", &setup.rehearsal_lead_us.to_string()])
        .args([
            "--phase-calibration-ms",
            &setup.phase_calibration_ms.to_string(),
        ])
        .arg("--report")
        .arg(&plan.report);
    if let Some(duration) = plan.duration {
        sim_cmd.args(["--duration", &format!("{}s", duration.as_secs_f64())]);
    }
    if let Some(every) = plan.status_every_s {
        sim_cmd.args(["--status", "--interval-s", &every.to_string()]);
    }
    if let Some(log) = &setup.interval_log {
        sim_cmd.arg("--interval-log").arg(log);
    }
    if setup.no_fifo {
        sim_cmd.arg("--no-fifo");
    }
    if plan.standby_after_us != 0 {
        sim_cmd.args(["--standby-after-us", &plan.standby_after_us.to_string()]);
    }

    let _ = std::fs::remove_file(&plan.report);
    eprintln!("rally: instance {instance}, policy {}", policy.display());
    let mut children = Children(Vec::new());
    children.0.push((
        "policy-process",
        policy_cmd
            .spawn()
            .map_err(|e| failed(format!("cannot start {}: {e}", policy_bin.display())))?,
    ));
    children.0.push((
        "sim-process",
        sim_cmd
            .spawn()
            .map_err(|e| failed(format!("cannot start {}: {e}", sim_bin.display())))?,
    ));
    if let Some(mut cmd) = standby_cmd {
        children.0.push((
            "standby policy-process",
            cmd.spawn()
                .map_err(|e| failed(format!("cannot start {}: {e}", policy_bin.display())))?,
        ));
    }
    let sim_status = wait_child(&mut children.0[1].1, None)
        .ok_or_else(|| failed("sim-process did not finish"))?;
    let mut policy_statuses: Vec<(&str, Option<ExitStatus>)> = Vec::new();
    for (name, child) in children
        .0
        .iter_mut()
        .filter(|(name, _)| *name != "sim-process")
    {
        policy_statuses.push((name, wait_child(child, Some(Duration::from_secs(5)))));
    }
    if !sim_status.success() {
        return Err(failed(format!("sim-process failed ({sim_status})")));
    }
    for (name, status) in policy_statuses {
        match status {
            Some(status) if status.success() => {}
            Some(status) => eprintln!("rally: warning: {name} ended with {status}"),
            None => eprintln!("rally: warning: {name} did not exit after the run; killed it"),
        }
    }
    RunReport::read_json(&plan.report).map_err(failed)
}

fn report_path(given: &Option<PathBuf>, prefix: &str) -> PathBuf {
    given.clone().unwrap_or_else(|| {
        std::env::temp_dir().join(format!("rally-{prefix}-{}.json", std::process::id()))
    })
}

fn play(args: PlayArgs) -> Result<(), Failure> {
    let plan = RunPlan {
        mode: args.mode,
        standby_after_us: standby_after_us(&args.setup, args.mode, DEFAULT_STANDBY_AFTER_US),
        throws: args.throws,
        duration: None,
        status_every_s: None,
        report: report_path(&args.report, "play"),
    };
    let report = run_loop(&args.setup, &plan, "play")?;
    if args.report.is_some() {
        eprintln!("rally: report written to {}", plan.report.display());
    } else {
        let _ = std::fs::remove_file(&plan.report);
    }
    eprintln!(
        "rally: {} throws, success rate {:.3} (legal {:.3}), hit rate {:.3}, {} deadline misses ({}){}",
        report.throws,
        report.success_rate,
        report.legal_success_rate,
        report.hit_rate,
        report.deadline_misses,
        report.miss_causes.summary(),
        report.standby_note()
    );
    Ok(())
}

fn soak(args: SoakArgs) -> Result<(), Failure> {
    if !(args.status_every_s.is_finite() && args.status_every_s > 0.0) {
        return Err(bad_input("--status-every-s must be positive"));
    }
    let plan = RunPlan {
        mode: Mode::Realtime,
        standby_after_us: standby_after_us(&args.setup, Mode::Realtime, DEFAULT_STANDBY_AFTER_US),
        throws: 0,
        duration: Some(args.duration),
        status_every_s: Some(args.status_every_s),
        report: report_path(&args.report, "soak"),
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
    // Before the floor's minute of measuring, not after it.
    let standby_after_us = standby_after_us(&args.setup, Mode::Realtime, 0);
    check_setup(&args.setup, Mode::Realtime, standby_after_us)?;
    let instance = instance_of(&args.setup, "bench");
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
    let mut echo = Children(vec![(
        "echo",
        echo_cmd
            .spawn()
            .map_err(|e| failed(format!("cannot start the echo process: {e}")))?,
    )]);
    let steal_before_floor = StealSnapshot::read();
    let floor_started = Instant::now();
    // The pinger runs on a helper thread so that the launcher's own affinity stays untouched.
    let pinger = {
        let floor_instance = floor_instance.clone();
        let request = RealtimeRequest {
            core: Some(args.setup.sim_core),
            fifo_priority: (!args.setup.no_fifo).then_some(80),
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
    let _ = wait_child(&mut echo.0[0].1, Some(Duration::from_secs(2)));
    drop(echo);
    let floor = Percentiles::of(&floor);

    let plan = RunPlan {
        mode: Mode::Realtime,
        standby_after_us,
        throws: 0,
        duration: Some(args.loop_duration),
        status_every_s: None,
        report: report_path(&args.report, "bench"),
    };
    let report = run_loop(&args.setup, &plan, "bench")?;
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
        "deadline misses: {} in {} ticks ({}{}); cadence: {} late wake-ups, {} overrun ticks, {} skipped periods",
        report.deadline_misses,
        report.cycles,
        report.miss_causes.summary(),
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
    let scheduling = if args.fifo {
        stall_probe::ProbeScheduling::Fifo(80)
    } else {
        stall_probe::ProbeScheduling::Normal
    };
    eprintln!(
        "rally: probing cores {:?} for {:.1} s under {} (stall = gap of {} us or more)",
        args.cores,
        args.duration.as_secs_f64(),
        if args.fifo {
            "SCHED_FIFO 80, 90% duty"
        } else {
            "SCHED_OTHER"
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
    let listed = |stalls: &[stall_probe::Stall]| {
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

fn publish(args: PublishArgs) -> Result<(), Failure> {
    if !(args.timeout_s.is_finite() && args.timeout_s > 0.0) {
        return Err(bad_input("--timeout-s must be positive"));
    }
    let verdict = publish_file(
        &args.instance,
        &args.params,
        Duration::from_secs_f64(args.timeout_s),
    )
    .map_err(|e| {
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
        fifo_priority: (!args.no_fifo).then_some(80),
        lock_memory: true,
    });
    for warning in &setup.warnings {
        eprintln!("rally pingpong-echo: warning: {warning}");
    }
    pingpong::run_echo(&args.instance)
        .map(|_| ())
        .map_err(|e| failed(e.to_string()))
}
