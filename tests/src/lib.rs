//! Helpers for tests that start Rally's processes from the same target directory as the test
//! executable: the real binaries (`sim-process`, `policy-process`, `rally`; this crate's
//! tests) and the runtime's serve loops over fake backends (this crate's `examples/fake_node`,
//! driven through [`fake`]). Also the checks both kinds of process tests share.

pub mod fake;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output, Stdio};
use std::time::{Duration, Instant};

use iceoryx2::node::{NodeState, NodeView};
use iceoryx2::prelude::*;
use rally_runtime::accounting::misses::{MISSES_KEPT, MissCause, MissedTick};
use rally_runtime::accounting::report::{Fault, RunReport};
use rally_runtime::loops::sim_loop::LOST_AFTER_MISSES;
use rally_runtime::plumbing::ipc::{self, Ipc, Role};
use shm_schemas::frames::{CommandFrame, InstanceName, ObservationFrame};

/// Generous bound for process start-up and shutdown on a loaded 2-core CI machine.
pub const GENEROUS: Duration = Duration::from_secs(30);

/// Options every test passes to the serve commands: tests run in parallel on two cores, so
/// no SCHED_FIFO (two FIFO busy-pollers on one core would starve each other) and no mlock.
pub const TEST_SCHED: [&str; 2] = ["--no-fifo", "--no-mlock"];

/// `target/<profile>/<name>` (e.g. `sim-process`, `examples/fake_node`): the test executable
/// lives in `target/<profile>/deps/`.
pub fn binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let profile_dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("the test executable lives in target/<profile>/deps");
    let path = profile_dir.join(name);
    assert!(
        path.is_file(),
        "{} is missing: build the workspace first (cargo build --release --workspace; `cargo test -p rally-tests` builds its examples)",
        path.display()
    );
    path
}

/// A unique instance name and a scratch directory for one test.
pub struct Scratch {
    /// `<test>-<pid>`: distinct for each test name and test process, so concurrent tests do
    /// not share an instance.
    pub instance: String,
    /// `rally-it-<instance>` under the system's temp dir, removed on drop.
    pub dir: PathBuf,
}

impl Scratch {
    /// Creates the scratch directory for test `test`.
    pub fn new(test: &str) -> Self {
        let instance = format!("{test}-{}", std::process::id());
        let dir = std::env::temp_dir().join(format!("rally-it-{instance}"));
        std::fs::create_dir_all(&dir).expect("scratch dir");
        Self { instance, dir }
    }

    /// `name` inside the scratch directory.
    pub fn path(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }

    /// [`path`](Self::path) as a string, for command-line arguments.
    pub fn path_str(&self, name: &str) -> String {
        self.path(name)
            .to_str()
            .expect("UTF-8 temp path")
            .to_owned()
    }

    /// The instance name as the shared-memory layer takes it.
    pub fn instance_name(&self) -> InstanceName {
        InstanceName::new(&self.instance).expect("valid instance")
    }

    /// A fresh CNN blob from `policy-process new` (the shipped default may not exist yet).
    pub fn new_blob(&self, name: &str, seed: u64) -> String {
        let path = self.path_str(name);
        let out = Command::new(binary("policy-process"))
            .args([
                "new",
                "--arch",
                "cnn",
                "--seed",
                &seed.to_string(),
                "--output",
                &path,
            ])
            .output()
            .expect("run policy-process new");
        assert!(
            out.status.success(),
            "policy-process new failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        path
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// A child process, killed if the test ends early.
pub struct Proc {
    child: Option<Child>,
    name: String,
}

impl Proc {
    /// Starts `binary_name` (from the build's profile directory) with `args`, stdout and stderr
    /// piped.
    pub fn spawn(binary_name: &str, args: &[&str]) -> Self {
        let child = Command::new(binary(binary_name))
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {binary_name}: {e}"));
        Self {
            child: Some(child),
            name: format!("{binary_name} {}", args.join(" ")),
        }
    }

    /// `<binary> <subcommand> --instance I <option> <value> <TEST_SCHED> <extra>`: a serve
    /// loop of the test's instance.
    pub fn serve(
        binary_name: &str,
        subcommand: &str,
        scratch: &Scratch,
        (option, value): (&str, &str),
        extra: &[&str],
    ) -> Self {
        let mut args = vec![subcommand, "--instance", &scratch.instance, option, value];
        args.extend(TEST_SCHED);
        args.extend(extra);
        Self::spawn(binary_name, &args)
    }

    /// `sim-process serve --instance I --report R <TEST_SCHED> <extra>`.
    pub fn sim(scratch: &Scratch, report: &str, extra: &[&str]) -> Self {
        Self::serve("sim-process", "serve", scratch, ("--report", report), extra)
    }

    /// `policy-process serve --instance I --policy P <TEST_SCHED> <extra>`.
    pub fn policy(scratch: &Scratch, blob: &str, extra: &[&str]) -> Self {
        Self::serve(
            "policy-process",
            "serve",
            scratch,
            ("--policy", blob),
            extra,
        )
    }

    /// The child's process id.
    pub fn pid(&self) -> i32 {
        self.child.as_ref().expect("running").id() as i32
    }

    /// Whether the child has not exited yet.
    pub fn is_running(&mut self) -> bool {
        matches!(self.child.as_mut().map(Child::try_wait), Some(Ok(None)))
    }

    /// Kills the child with SIGKILL and reaps it.
    pub fn kill9(&mut self) {
        // SAFETY: signalling our own child.
        unsafe { libc::kill(self.pid(), libc::SIGKILL) };
        let _ = self.child.as_mut().expect("running").wait();
    }

    /// Waits up to `timeout` for the exit; returns status, stdout and stderr.
    pub fn finish(&mut self, timeout: Duration) -> (ExitStatus, String, String) {
        let started = Instant::now();
        while self.is_running() {
            if started.elapsed() > timeout {
                let child = self.child.as_mut().expect("running");
                let _ = child.kill();
                let out = self
                    .child
                    .take()
                    .expect("running")
                    .wait_with_output()
                    .unwrap();
                panic!(
                    "{} did not exit within {timeout:?}\nstdout:\n{}\nstderr:\n{}",
                    self.name,
                    String::from_utf8_lossy(&out.stdout),
                    String::from_utf8_lossy(&out.stderr)
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let Output {
            status,
            stdout,
            stderr,
        } = self
            .child
            .take()
            .expect("running")
            .wait_with_output()
            .unwrap();
        (
            status,
            String::from_utf8_lossy(&stdout).into_owned(),
            String::from_utf8_lossy(&stderr).into_owned(),
        )
    }

    /// Like [`Proc::finish`] but requires a successful exit.
    pub fn finish_ok(&mut self) -> (String, String) {
        let (status, out, err) = self.finish(GENEROUS);
        assert!(status.success(), "{} failed ({status}):\n{err}", self.name);
        (out, err)
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let Some(mut child) = self.child.take() else {
            return;
        };
        let _ = child.kill();
        // A test that failed while this process was still held shows what the process said
        // (or that it had died, and how): the failure may be this process's doing.
        if !std::thread::panicking() {
            let _ = child.wait();
        } else if let Ok(out) = child.wait_with_output() {
            eprintln!(
                "--- {} ({}) said:\nstdout:\n{}\nstderr:\n{}",
                self.name,
                out.status,
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            );
        }
    }
}

/// Reads a run report written by a serve loop; panics with the reason if it cannot.
pub fn read_report(path: &str) -> RunReport {
    RunReport::read_json(Path::new(path)).unwrap_or_else(|e| panic!("{e}"))
}

/// `rally play --policy BLOB --report REPORT --record RECORDING --no-fifo EXTRA...`, which must
/// succeed; its report.
pub fn play_recorded(blob: &str, report: &str, recording: &str, extra: &[&str]) -> RunReport {
    let mut args = vec![
        "play",
        "--policy",
        blob,
        "--report",
        report,
        "--record",
        recording,
        "--no-fifo",
    ];
    args.extend(extra);
    Proc::spawn("rally", &args).finish_ok();
    read_report(report)
}

/// Polls `condition` every 10 ms for up to `timeout`.
pub fn wait_for(timeout: Duration, mut condition: impl FnMut() -> bool) -> bool {
    let started = Instant::now();
    while started.elapsed() < timeout {
        if condition() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    false
}

/// Subscribes to the instance's observations (as a monitor) and returns a function giving
/// the highest sequence number seen so far.
pub fn observation_monitor(instance: &InstanceName) -> impl FnMut() -> u64 + use<> {
    let node = ipc::create_node(Role::PingPong, instance).expect("monitor node");
    let service = ipc::observation_service(&node, instance).expect("observation service");
    let subscriber = service
        .subscriber_builder()
        .create()
        .expect("monitor subscriber");
    let mut highest = 0;
    move || {
        let _keep_alive = (&node, &service);
        while let Some(sample) = subscriber.receive().expect("receive") {
            highest = highest.max(sample.payload().sequence);
        }
        highest
    }
}

/// The checks of a run in which the policy was killed (after answering) and restarted: the
/// loss was noticed at the 2nd consecutive miss, the simulator kept its clock and counted the
/// misses, the ticks between the kill (`killed_at`) and the restart (`restarted_at`) are all
/// misses without an answer, and the restarted policy resumed. Returns the tick at which it
/// resumed.
pub fn check_killed_policy_resumed(report: &RunReport, killed_at: u64, restarted_at: u64) -> u64 {
    // The outage of the kill is the loss whose resumption came 50 or more ticks later
    // (a loaded machine may add short losses of its own before or after it).
    let resumed = report
        .faults
        .iter()
        .position(|f| matches!(f, Fault::PolicyResumed { lost_ticks, .. } if *lost_ticks >= 50))
        .unwrap_or_else(|| panic!("the restarted policy never resumed: {:?}", report.faults));
    let Fault::PolicyResumed {
        tick: resumed_tick, ..
    } = report.faults[resumed]
    else {
        unreachable!()
    };
    let lost = report.faults[..resumed]
        .iter()
        .rposition(|f| matches!(f, Fault::PolicyLost { .. }))
        .unwrap_or_else(|| panic!("no policy_lost before the resumption: {:?}", report.faults));
    let Fault::PolicyLost {
        tick: lost_tick,
        last_answered_tick: Some(last_answered),
    } = report.faults[lost]
    else {
        panic!("{:?}", report.faults[lost]);
    };
    assert_eq!(
        lost_tick - last_answered,
        LOST_AFTER_MISSES,
        "noticed within 2 ticks"
    );
    // Whoever lists nodes first removes a dead one (the simulator, the restarted policy or
    // a process of another test), so the check is that none is left ([`assert_no_dead_node`]).
    assert!(
        report.deadline_misses >= 50,
        "misses while the policy was dead: {}",
        report.deadline_misses
    );
    assert!(
        report.cycles > lost_tick + 50,
        "the simulator kept its clock"
    );
    // A dead policy answers nothing: every tick published after it had died (`killed_at`,
    // the latest tick seen once the kill had been reaped) and before the restart was
    // launched (`restarted_at`) is a miss without an answer. The restarted policy's first
    // answers may come late while it starts and its ports connect.
    check_miss_accounting(report);
    let outage: Vec<&MissedTick> = report
        .misses
        .iter()
        .filter(|m| m.tick > killed_at && m.tick <= restarted_at)
        .collect();
    if report.misses.len() < MISSES_KEPT {
        assert_eq!(
            outage.len() as u64,
            restarted_at - killed_at,
            "every tick between the kill and the restart is a miss"
        );
    }
    assert!(
        outage.iter().all(|m| m.cause == MissCause::NoAnswer),
        "{outage:?}"
    );
    resumed_tick
}

/// The misses of `report` add up: every miss has one cause, the first ones are listed in
/// tick order, and each listed cause follows from its own times (the classification rule of
/// `rally_runtime::accounting::misses`, re-derived from the report alone).
pub fn check_miss_accounting(report: &RunReport) {
    assert_eq!(
        report.miss_causes.total(),
        report.deadline_misses,
        "{:?}",
        report.miss_causes
    );
    assert_eq!(
        report.misses.len() as u64,
        report.deadline_misses.min(MISSES_KEPT as u64)
    );
    assert!(report.misses.windows(2).all(|w| w[0].tick < w[1].tick));
    for missed in &report.misses {
        assert_eq!(cause_from_times(missed), missed.cause, "{missed:?}");
    }
}

fn cause_from_times(missed: &MissedTick) -> MissCause {
    let (Some(wait), Some(answering), Some(sent_late), Some(gap)) = (
        missed.observation_to_policy_ns,
        missed.inference_ns,
        missed.sent_after_deadline_ns,
        missed.poll_gap_ns,
    ) else {
        return MissCause::NoAnswer;
    };
    if sent_late <= 0 {
        MissCause::SimulatorLate
    } else if answering > wait {
        MissCause::PolicySlow
    } else if missed.send_took_ns >= wait / 2 {
        MissCause::SimulatorLate
    } else if u64::from(gap) >= wait / 2 {
        MissCause::PolicyNotPolling
    } else {
        MissCause::ObservationDelivery
    }
}

/// No dead iceoryx2 node of `role` on `instance` is left behind.
pub fn assert_no_dead_node(role: Role, instance: &InstanceName) {
    let wanted = role.node_name(instance);
    let mut dead = 0;
    Node::<Ipc>::list(Config::global_config(), |state| {
        if let NodeState::Dead(view) = &state
            && view
                .details()
                .as_ref()
                .is_some_and(|d| d.name().as_str() == wanted)
        {
            dead += 1;
        }
        CallbackProgression::Continue
    })
    .unwrap();
    assert_eq!(dead, 0, "the killed {wanted} iceoryx2 node was left behind");
}

/// The JSON report has every documented key and the latency statistics are integers.
pub fn assert_every_report_key(json: &serde_json::Value) {
    for key in [
        "cycles",
        "throws",
        "success_rate",
        "hit_rate",
        "deadline_misses",
        "late_commands",
        "late_wakeups",
        "overrun_ticks",
        "skipped_periods",
        "param_swaps",
        "replaced_outputs",
        "policy_hash",
        "faults",
        "latency_ns",
        "miss_causes",
        "misses",
        "host_steal",
    ] {
        assert!(json.get(key).is_some(), "report lacks {key}: {json}");
    }
    for metric in ["end_to_end", "tick_lateness", "inference"] {
        for stat in ["p50", "p99", "p999", "max"] {
            assert!(
                json["latency_ns"][metric][stat].is_u64(),
                "latency_ns.{metric}.{stat}"
            );
        }
    }
}

/// A second simulator on the instance of the running simulator `first_pid` was refused:
/// exit code 2, one line naming the running pid.
pub fn assert_refused_as_second_simulator(status: ExitStatus, err: &str, first_pid: i32) {
    assert_eq!(status.code(), Some(2), "{err}");
    let message = err.trim().lines().last().unwrap();
    assert!(
        message.contains("a simulator is already running on instance"),
        "{err}"
    );
    assert!(message.contains(&format!("pid {first_pid}")), "{err}");
    assert_eq!(message.matches("already running").count(), 1, "{err}");
}

/// The test plays the simulator of an instance: publishes observations and reads the
/// policy's commands.
pub struct PlayedSimulator {
    // Field order: the ports before the services and the node.
    publisher: iceoryx2::port::publisher::Publisher<Ipc, ObservationFrame, ()>,
    subscriber: iceoryx2::port::subscriber::Subscriber<Ipc, CommandFrame, ()>,
    _services: (ipc::ObservationService, ipc::CommandService),
    _node: Node<Ipc>,
}

impl PlayedSimulator {
    /// Opens the simulator's ports and waits until a policy is connected.
    pub fn connect(instance: &InstanceName) -> Self {
        let node = ipc::create_node(Role::Simulator, instance).unwrap();
        let observations = ipc::observation_service(&node, instance).unwrap();
        let commands = ipc::command_service(&node, instance).unwrap();
        let publisher = observations.publisher_builder().create().unwrap();
        let subscriber = commands.subscriber_builder().create().unwrap();
        assert!(
            wait_for(GENEROUS, || {
                commands.dynamic_config().number_of_publishers() > 0
                    && observations.dynamic_config().number_of_subscribers() > 0
            }),
            "no policy connected"
        );
        Self {
            publisher,
            subscriber,
            _services: (observations, commands),
            _node: node,
        }
    }

    /// Publishes `frame` without waiting for an answer.
    pub fn send(&self, frame: ObservationFrame) {
        self.publisher.send_copy(frame).unwrap();
    }

    /// Publishes `frame` and returns the command that answers it.
    pub fn ask(&self, frame: ObservationFrame) -> CommandFrame {
        self.send(frame);
        let mut answer = None;
        assert!(
            wait_for(GENEROUS, || {
                while let Some(sample) = self.subscriber.receive().unwrap() {
                    if sample.payload().answers_sequence == frame.sequence {
                        answer = Some(*sample.payload());
                    }
                }
                answer.is_some()
            }),
            "observation {} was not answered",
            frame.sequence
        );
        answer.unwrap()
    }
}

/// After one accepted swap to `hash` (bad blobs rejected before it): the report counts one
/// swap, ends with `hash` and has one swap time, and no deadline was missed.
pub fn assert_one_swap_to(report: &RunReport, hash: u64) {
    assert_eq!(report.param_swaps, 1);
    assert_eq!(report.policy_hash, Some(format!("{hash:016x}")));
    assert_eq!(report.deadline_misses, 0);
    assert_eq!(report.latency_ns.param_swap.count, 1);
}

/// Starts a simulator of `scratch`'s instance: `(scratch, report, extra options)`.
pub type StartSimulator<'a> = &'a dyn Fn(&Scratch, &str, &[&str]) -> Proc;

/// Whether a simulator publishes `instance`'s observations: it holds the service's only
/// publisher slot, which is what makes every later simulator on the instance refused.
pub fn simulator_publishes(instance: &InstanceName) -> bool {
    let node = ipc::create_node(Role::PingPong, instance).expect("probe node");
    let service = ipc::observation_service(&node, instance).expect("observation service");
    service.dynamic_config().number_of_publishers() > 0
}

/// A second simulator on an instance is refused (exit 2, one line naming the running pid)
/// while a simulator on another instance starts. The second starts once the first holds the
/// observation publisher: two simulators started within the same moment race for that slot,
/// and either may be the one refused.
pub fn check_one_simulator_per_instance(start: StartSimulator) {
    let scratch = Scratch::new("twosims");
    let other = Scratch::new("twosims-other");
    let report = scratch.path_str("r.json");
    let waiting = ["--connect-timeout-s", "60"];
    let first = start(&scratch, &report, &waiting);
    let instance = scratch.instance_name();
    assert!(
        wait_for(GENEROUS, || simulator_publishes(&instance)),
        "the first simulator did not come up"
    );
    let mut second = start(&scratch, &report, &waiting);
    let (status, _, err) = second.finish(GENEROUS);
    assert_refused_as_second_simulator(status, &err, first.pid());

    let other_report = other.path_str("r.json");
    let mut third = start(&other, &other_report, &waiting);
    let other_instance = other.instance_name();
    assert!(
        wait_for(GENEROUS, || ipc::is_role_alive(
            Role::Simulator,
            &other_instance
        )
        .unwrap()),
        "a simulator on another instance was refused"
    );
    assert!(third.is_running());
}

/// Starts a policy of `scratch`'s instance: `(scratch, extra options)`.
pub type StartPolicy<'a> = &'a dyn Fn(&Scratch, &[&str]) -> Proc;

/// A policy killed (kill -9) after 100 ticks is noticed at the 2nd miss while the simulator
/// keeps its clock, its node is cleaned up, and a policy restarted 50 ticks later resumes
/// ([`check_killed_policy_resumed`]). The simulator runs for `duration` (`--throws 0`).
/// Returns how many ticks after its start the restarted policy answered (a figure).
pub fn check_a_killed_policy_is_replaced(
    scratch: &Scratch,
    sim: StartSimulator,
    policy: StartPolicy,
    duration: &str,
) -> u64 {
    let report = scratch.path_str("r.json");
    let mut monitor = observation_monitor(&scratch.instance_name());
    let mut first = policy(scratch, &["--wait", "event"]);
    let mut sim = sim(scratch, &report, &["--throws", "0", "--duration", duration]);
    assert!(
        wait_for(GENEROUS, || monitor() >= 100),
        "the loop did not start"
    );
    first.kill9();
    let killed_at = monitor();
    assert!(
        wait_for(GENEROUS, || monitor() >= killed_at + 50),
        "the simulator's clock stopped"
    );
    let restarted_at = monitor();
    let mut restarted = policy(scratch, &["--wait", "event"]);
    sim.finish_ok();
    restarted.finish_ok();

    let resumed_tick = check_killed_policy_resumed(&read_report(&report), killed_at, restarted_at);
    assert_no_dead_node(Role::Policy, &scratch.instance_name());
    resumed_tick.saturating_sub(restarted_at)
}
