//! The hot standby (`policy-process serve --standby`, `sim-process serve --standby-after-us`)
//! in real processes over real iceoryx2 (the fake backends of `examples/fake_node.rs`): it
//! answers the ticks of a stopped policy, its answers are accounted apart from the policy's,
//! it follows the policy's parameters, and the options that cannot work are refused.

use std::time::Duration;

use iceoryx2::prelude::*;
use rally_runtime::accounting::misses::MissCause;
use rally_runtime::accounting::report::Fault;
use rally_runtime::loops::policy_loop::{PolicyLoopConfig, ServeRole};
use rally_runtime::plumbing::realtime::RealtimeRequest;
use rally_tests::fake::*;
use rally_tests::*;
use shm_schemas::frames::{CommandFrame, command_flags};

type CommandSubscriber = iceoryx2::port::subscriber::Subscriber<ipc::Service, CommandFrame, ()>;

/// Everything waiting on `subscriber`.
fn drain(subscriber: &CommandSubscriber, seen: &mut Vec<CommandFrame>) {
    while let Some(sample) = subscriber.receive().unwrap() {
        seen.push(*sample.payload());
    }
}

/// A policy and its hot standby (fake backends, the same blob) on a test's instance, with a
/// second subscriber to the standby's commands; the standby is connected on return, so a
/// simulator started next hands ticks over from its first.
struct PolicyWithStandby {
    scratch: Scratch,
    policy: Proc,
    standby: Proc,
    standby_commands: CommandSubscriber,
    _node: Node<ipc::Service>,
}

impl PolicyWithStandby {
    fn start(test: &str) -> Self {
        Self::start_with(test, &[])
    }

    /// With `policy_extra` given to the policy (not the standby).
    fn start_with(test: &str, policy_extra: &[&str]) -> Self {
        let scratch = Scratch::new(test);
        let blob = write_fake_blob(&scratch, "p.bin", 0.5);
        let instance = scratch.instance_name();
        let node = watcher_node(&instance);
        let service =
            rally_runtime::plumbing::ipc::standby_command_service(&node, &instance).unwrap();
        let standby_commands = service.subscriber_builder().create().unwrap();
        let policy = fake_policy(&scratch, &blob, policy_extra);
        let standby = fake_policy(&scratch, &blob, &["--standby"]);
        assert!(
            wait_for(GENEROUS, || service.dynamic_config().number_of_publishers()
                > 0),
            "the standby did not connect"
        );
        Self {
            scratch,
            policy,
            standby,
            standby_commands,
            _node: node,
        }
    }

    /// A realtime fake simulator of `scratch`'s instance with `--standby-after-us 500` and
    /// `extra`, writing `r.json`; returns it and the report's path.
    fn sim_of(scratch: &Scratch, extra: &[&str]) -> (Proc, String) {
        let report = scratch.path_str("r.json");
        let mut args = vec!["--throws", "0", "--standby-after-us", "500"];
        args.extend(extra);
        (fake_sim(scratch, &report, &args), report)
    }
}

#[test]
fn a_stopped_policy_is_covered_by_the_hot_standby_and_its_misses_are_still_accounted() {
    const STOP: Duration = Duration::from_millis(300);
    const STOP_TICKS: u64 = 30;
    let PolicyWithStandby {
        scratch,
        mut policy,
        mut standby,
        standby_commands,
        _node,
    } = PolicyWithStandby::start("standby-stop");
    let mut seen = Vec::new();
    let mut monitor = observation_monitor(&scratch.instance_name());
    let (mut sim, report) = PolicyWithStandby::sim_of(
        &scratch,
        &["--duration", "3s", "--command-deadline-us", "8000"],
    );
    assert!(
        wait_for(GENEROUS, || monitor() >= 50),
        "the loop did not start"
    );
    drain(&standby_commands, &mut seen);
    // SAFETY: signalling our own child.
    unsafe { libc::kill(policy.pid(), libc::SIGSTOP) };
    let stopped_at = monitor();
    std::thread::sleep(STOP);
    // SAFETY: signalling our own child (still unreaped, so its pid names no other
    // process); kill touches no memory of ours.
    unsafe { libc::kill(policy.pid(), libc::SIGCONT) };
    let resumed_at = monitor();
    sim.finish_ok();
    policy.finish_ok();
    let (_, standby_err) = standby.finish_ok();
    drain(&standby_commands, &mut seen);
    let report = read_report(&report);
    check_miss_accounting(&report);

    // The standby answered every observation, each flagged as its own.
    assert!(!seen.is_empty());
    assert!(
        seen.iter()
            .all(|c| c.flags & command_flags::STANDBY != 0 && c.param_hash != 0),
        "{:?}",
        &seen[..seen.len().min(4)]
    );
    assert!(standby_err.contains("hot standby"), "{standby_err}");
    let answered: u64 = standby_err
        .split(" answered, ")
        .next()
        .and_then(|head| head.rsplit('(').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no answer count in {standby_err}"));
    assert!(
        answered >= report.cycles * 9 / 10,
        "{answered} of {}",
        report.cycles
    );

    // The stop's ticks went to the standby. Under the normal scheduler (the tests'
    // `--no-fifo`), with other tests' processes spinning on both cores, the simulator's wait
    // hands the core to whoever the scheduler picks, and with the 2 ms deadline the standby
    // can be late for many of the stop's ticks; the 8 ms deadline here leaves it 7.5 ms to
    // be given a core. Pinned and under SCHED_FIFO (the launcher's set-up) it answers within
    // a fraction of a millisecond (docs/RUNTIME.md, "The hot standby").
    let in_stop = |tick: u64| tick > stopped_at + 1 && tick < resumed_at.saturating_sub(1);
    let stop_ticks = (stopped_at + 2..resumed_at.saturating_sub(1)).count() as u64;
    assert!(stop_ticks >= 20, "{stopped_at}..{resumed_at}");
    let covered: Vec<_> = report
        .standby_covered
        .iter()
        .filter(|m| in_stop(m.tick))
        .collect();
    let missed = report.misses.iter().filter(|m| in_stop(m.tick)).count() as u64;
    assert!(
        covered.len() as u64 >= stop_ticks * 2 / 3,
        "the standby answered {} of the {stop_ticks} ticks of the stop ({missed} missed)",
        covered.len()
    );
    // Each stopped tick was the standby's or a miss, or (if this test's own thread was held
    // up before reading the tick the stop began at) answered just before the stop.
    assert!(covered.len() as u64 + missed <= stop_ticks);
    // The policy's misses on those ticks are explained like any other.
    assert_eq!(
        report.standby_covered_causes.total(),
        report.standby_answers
    );
    assert!(report.standby_answers >= covered.len() as u64);
    // A stopped policy had no answer out by the command deadline: each of those was a miss
    // prevented.
    assert!(
        report.standby_rescued >= covered.len() as u64,
        "{}",
        report.standby_rescued
    );
    assert!(report.standby_rescued <= report.standby_answers);
    assert!(covered.iter().all(|m| m.handed_over));
    assert!(covered.iter().all(|m| matches!(
        m.cause,
        MissCause::NoAnswer | MissCause::PolicyNotPolling | MissCause::PolicySlow
    )));
    // The robot kept its commands, but the policy's loss and return are on record (a busy
    // machine may have held the policy up just before the stop too).
    assert!(
        report
            .faults
            .iter()
            .any(|f| matches!(f, Fault::PolicyLost { tick, .. } if *tick < resumed_at)),
        "{:?}",
        report.faults
    );
    assert!(
        report.faults.iter().any(
            |f| matches!(f, Fault::PolicyResumed { tick, .. } if *tick > stopped_at + STOP_TICKS / 2)
        ),
        "{:?}",
        report.faults
    );
    let standby_latency = report.latency_ns.standby_end_to_end;
    assert_eq!(standby_latency.count, report.standby_answers);
    // Asked 500 us after the observation went out, and answered within the deadline.
    assert!(standby_latency.p50 >= 500_000, "{standby_latency:?}");
    assert!(standby_latency.max <= 8_000_000, "{standby_latency:?}");
    assert!(report.latency_ns.end_to_end.count + report.standby_answers <= report.cycles);
}

#[test]
fn a_blob_reaches_the_standby_only_once_the_policy_accepted_it() {
    let PolicyWithStandby {
        scratch,
        mut policy,
        mut standby,
        standby_commands,
        _node,
    } = PolicyWithStandby::start("standby-swap");
    let mut monitor = observation_monitor(&scratch.instance_name());
    let (mut sim, report) = PolicyWithStandby::sim_of(&scratch, &["--duration", "4s"]);
    assert!(
        wait_for(GENEROUS, || monitor() >= 50),
        "the loop did not start"
    );
    let mut seen = Vec::new();
    let standby_hash = |seen: &mut Vec<CommandFrame>| {
        drain(&standby_commands, seen);
        seen.last().map(|c| c.param_hash)
    };
    let original = standby_hash(&mut seen).expect("the standby answers");

    let publish = |path: &str| {
        std::process::Command::new(binary("rally"))
            .args(["publish", "--instance", &scratch.instance, "--params", path])
            .output()
            .unwrap()
    };
    let corrupt = scratch.path_str("corrupt.bin");
    std::fs::write(&corrupt, b"garbage").unwrap();
    let out = publish(&corrupt);
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("rejected"), "{stderr}");
    std::thread::sleep(Duration::from_millis(200));
    assert_eq!(standby_hash(&mut seen), Some(original));

    let good = write_fake_blob(&scratch, "good.bin", 0.25);
    let out = publish(&good);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(lines.len(), 2, "{stdout}");
    assert!(lines[0].starts_with("accepted: parameters "), "{stdout}");
    assert!(
        lines[1].starts_with("accepted by the hot standby: parameters "),
        "{stdout}"
    );
    let new_hash = &lines[0]["accepted: parameters ".len()..][..16];
    assert!(lines[1].contains(new_hash), "{stdout}");
    assert!(
        wait_for(GENEROUS, || standby_hash(&mut seen)
            .is_some_and(|h| format!("{h:016x}") == new_hash)),
        "the standby's commands do not carry {new_hash}"
    );

    sim.finish_ok();
    policy.finish_ok();
    standby.finish_ok();
    // (Not `assert_one_swap_to`: four processes that spin under the normal scheduler on two
    // cores miss ticks in a realtime run, whatever the swap does.)
    let report = read_report(&report);
    assert_eq!(report.param_swaps, 1);
    assert_eq!(report.policy_hash.as_deref(), Some(new_hash));
    assert_eq!(report.latency_ns.param_swap.count, 1);
}

#[test]
fn a_standby_that_cannot_work_is_refused_with_one_line() {
    let scratch = Scratch::new("standby-refusals");
    let report = scratch.path_str("r.json");
    let cases: [(&[&str], &str); 2] = [
        (
            &["--mode", "lockstep", "--standby-after-us", "500"],
            "--standby-after-us is for realtime runs",
        ),
        (
            &["--standby-after-us", "2000"],
            "--standby-after-us 2000 must be shorter than --command-deadline-us 2000",
        ),
    ];
    for (extra, expected) in cases {
        let (status, _, err) = Proc::sim(&scratch, &report, extra).finish(GENEROUS);
        assert_eq!(status.code(), Some(2), "{extra:?}: {err}");
        assert!(err.contains(expected), "{extra:?}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{err}");

        let out = std::process::Command::new(binary("rally"))
            .arg("play")
            .args(extra)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "rally play {extra:?}: {err}");
        assert!(err.contains(expected), "rally play {extra:?}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{err}");
    }
}

#[test]
fn a_stopped_standby_is_not_handed_ticks_and_a_resumed_one_is_again() {
    // The policy answers every 20th tick 9 ms late, so each of those is handed over; the
    // standby is stopped for 1 s (five of them) in the middle of a 4 s run.
    let PolicyWithStandby {
        scratch,
        mut policy,
        mut standby,
        _node,
        ..
    } = PolicyWithStandby::start_with(
        "standby-stopped",
        &["--slow-act-every", "20", "--slow-act-ms", "9"],
    );
    let mut monitor = observation_monitor(&scratch.instance_name());
    let (mut sim, report) = PolicyWithStandby::sim_of(
        &scratch,
        &["--duration", "4s", "--command-deadline-us", "8000"],
    );
    assert!(
        wait_for(GENEROUS, || monitor() >= 120),
        "the loop did not start"
    );
    // SAFETY: signalling our own child.
    unsafe { libc::kill(standby.pid(), libc::SIGSTOP) };
    let stopped_at = monitor();
    std::thread::sleep(Duration::from_secs(1));
    let resumed_at = monitor();
    // SAFETY: signalling our own child (still unreaped, so its pid names no other
    // process); kill touches no memory of ours.
    unsafe { libc::kill(standby.pid(), libc::SIGCONT) };
    sim.finish_ok();
    policy.finish_ok();
    standby.finish_ok();
    let report = read_report(&report);
    check_miss_accounting(&report);

    // Once the stopped standby's silence showed (3 ticks), no tick went to it: the stop's
    // misses were the policy's own, not waits for nobody. Its slow ticks (every 20th) are
    // misses there.
    let in_stop = |tick: u64| tick > stopped_at + 4 && tick < resumed_at;
    let missed_in_stop: Vec<_> = report.misses.iter().filter(|m| in_stop(m.tick)).collect();
    assert!(
        missed_in_stop.len() >= 3,
        "{stopped_at}..{resumed_at}: {missed_in_stop:?}"
    );
    assert!(
        missed_in_stop.iter().all(|m| !m.handed_over),
        "{missed_in_stop:?}"
    );
    // Before and after the stop it took slow ticks, and a miss it was handed is marked so.
    let answered_outside = report
        .standby_covered
        .iter()
        .filter(|m| !in_stop(m.tick))
        .count();
    assert!(answered_outside >= 5, "{answered_outside} answered");
    assert!(report.standby_covered.iter().all(|m| !in_stop(m.tick)));
    // Every hand-over was answered by the standby, missed (and marked), or answered by the
    // policy after all.
    assert!(
        report.standby_hand_overs
            >= report.standby_answers
                + report.misses.iter().filter(|m| m.handed_over).count() as u64
    );
    // The stop is on record: the standby's loss during it and its return after it.
    let lost = report.faults.iter().position(
        |f| matches!(f, Fault::StandbyLost { tick, .. } if *tick > stopped_at && *tick < resumed_at),
    );
    let lost = lost.unwrap_or_else(|| panic!("no standby_lost in {:?}", report.faults));
    assert!(
        report.faults[lost..].iter().any(
            |f| matches!(f, Fault::StandbyResumed { tick, lost_ticks } if *tick >= resumed_at && *lost_ticks >= 50)
        ),
        "{:?}",
        report.faults
    );
}

/// A standby backend that answers with its sequence number, so each answer says which
/// observation it was to.
struct EchoPolicy;

impl rally_runtime::loops::policy_loop::PolicyBackend for EchoPolicy {
    type ActError = std::convert::Infallible;
    fn param_hash(&self) -> u64 {
        7
    }
    fn reset(&mut self) {}
    fn act(
        &mut self,
        observation: &shm_schemas::frames::ObservationFrame,
        velocities: &mut [f64; shm_schemas::frames::FRAME_JOINT_COUNT],
    ) -> Result<(), Self::ActError> {
        velocities.fill(observation.sequence as f64);
        Ok(())
    }
}

/// A policy loop's config on `scratch`'s instance, starting with `blob`, on the normal
/// scheduler with its memory unlocked (a test machine may not grant either).
fn policy_config(scratch: &Scratch, blob: &str) -> PolicyLoopConfig {
    PolicyLoopConfig {
        realtime: RealtimeRequest {
            core: None,
            fifo_priority: None,
            lock_memory: false,
        },
        ..PolicyLoopConfig::new(scratch.instance_name(), blob.into())
    }
}

type ObservationPublisher =
    iceoryx2::port::publisher::Publisher<ipc::Service, shm_schemas::frames::ObservationFrame, ()>;

/// An in-process policy loop over [`EchoPolicy`] (configured by `configure`) on a
/// test's instance, driven one poll at a time, and a node of the test's own with the
/// instance's observation publisher: the test plays the simulator.
struct InProcessPolicy {
    scratch: Scratch,
    policy: rally_runtime::loops::policy_loop::PolicyLoop<EchoPolicy>,
    node: Node<ipc::Service>,
    observations: ObservationPublisher,
}

impl InProcessPolicy {
    fn start(test: &str, configure: impl FnOnce(&mut PolicyLoopConfig)) -> Self {
        use rally_runtime::plumbing::ipc::{self, Role};

        let scratch = Scratch::new(test);
        let blob = write_fake_blob(&scratch, "p.bin", 0.5);
        let instance = scratch.instance_name();
        let mut config = policy_config(&scratch, &blob);
        configure(&mut config);
        let policy =
            rally_runtime::loops::policy_loop::PolicyLoop::new(&config, EchoPolicy, |_| {
                Err(std::io::Error::other("no blobs here"))
            })
            .unwrap();
        let node = ipc::create_node(Role::PingPong, &instance).unwrap();
        let observations = ipc::observation_service(&node, &instance)
            .unwrap()
            .publisher_builder()
            .create()
            .unwrap();
        Self {
            scratch,
            policy,
            node,
            observations,
        }
    }
}

/// Sends the observation of tick `sequence` on `observations`.
fn publish_observation(observations: &ObservationPublisher, sequence: u64) {
    observations
        .loan_uninit()
        .unwrap()
        .write_payload(shm_schemas::frames::ObservationFrame {
            sequence,
            ..shm_schemas::frames::ObservationFrame::ZERO
        })
        .send()
        .unwrap();
}

/// The race a stop of both cores sets up (before the fix, every SIGSTOP of the simulator,
/// the policy and the standby together cost a miss): the standby's wait ended on its timeout
/// or the signal, the simulator published its late tick and handed it over while the
/// standby was not running, and the standby then read the observation before the wake that
/// handed it over. It answered in time but unannounced, and the simulator, blocked on
/// "answered", woke only when its wait slice ran out, milliseconds later on a halted vCPU,
/// past the deadline. Driven here in-process, one poll at a time, so the order is the race's.
#[test]
fn a_hand_over_raised_before_the_standby_read_its_observation_is_announced() {
    use rally_runtime::loops::policy_loop::PollOutcome;
    use rally_runtime::loops::standby::HAND_OVER_EVENT_ID;
    use rally_runtime::plumbing::ipc;
    use shm_schemas::frames::Channel;

    let InProcessPolicy {
        scratch,
        policy: mut standby,
        node,
        observations,
    } = InProcessPolicy::start("standby-race", |config| config.role = ServeRole::Standby);
    let instance = scratch.instance_name();
    let wake = ipc::event_service(&node, &instance, Channel::StandbyWake)
        .unwrap()
        .notifier_builder()
        .create()
        .unwrap();
    let answered = ipc::event_service(&node, &instance, Channel::StandbyAnswered)
        .unwrap()
        .listener_builder()
        .create()
        .unwrap();
    let commands = ipc::standby_command_service(&node, &instance)
        .unwrap()
        .subscriber_builder()
        .create()
        .unwrap();
    let publish = |sequence: u64| publish_observation(&observations, sequence);
    let announcements = || answered.try_wait(|_| {}).unwrap();
    let answer_to = |sequence: u64| {
        let mut last = None;
        while let Some(sample) = commands.receive().unwrap() {
            last = Some(*sample.payload());
        }
        let command = last.expect("the standby answered");
        assert_eq!(command.answers_sequence, sequence);
        assert_eq!(command.velocities[0], sequence as f64);
    };

    // An ordinary tick: announced to the standby with the plain wake, answered in silence
    // (the simulator is not waiting for it).
    publish(1);
    wake.notify().unwrap();
    assert_eq!(standby.poll().unwrap(), PollOutcome::Answered);
    answer_to(1);
    assert_eq!(announcements(), 0);

    // The race: the observation and then its hand-over are both waiting when the standby
    // next looks, and it reads the observation first.
    publish(2);
    wake.notify_with_custom_event_id(EventId::new(HAND_OVER_EVENT_ID))
        .unwrap();
    assert_eq!(standby.poll().unwrap(), PollOutcome::Answered);
    answer_to(2);
    assert!(
        announcements() >= 1,
        "the answer to a handed-over tick went out unannounced"
    );

    // The hand-over ends when the standby has answered all there was: the next plain tick
    // is silent again.
    assert_eq!(standby.poll().unwrap(), PollOutcome::Idle);
    publish(3);
    wake.notify().unwrap();
    assert_eq!(standby.poll().unwrap(), PollOutcome::Answered);
    answer_to(3);
    assert_eq!(announcements(), 0);
}

#[test]
fn a_policy_stopped_before_the_first_tick_has_it_handed_to_the_standby() {
    // Before it has answered anything the standby is handed the first ticks: the simulator
    // starts its clock only once it is connected, or a policy whose first poll comes late
    // loses tick 0 with the standby there and idle.
    let PolicyWithStandby {
        scratch,
        mut policy,
        mut standby,
        _node,
        ..
    } = PolicyWithStandby::start("standby-first");
    // Stopped once its ports are up, so that the simulator starts.
    let commands =
        rally_runtime::plumbing::ipc::command_service(&_node, &scratch.instance_name()).unwrap();
    assert!(
        wait_for(GENEROUS, || commands
            .dynamic_config()
            .number_of_publishers()
            > 0),
        "the policy did not connect"
    );
    // SAFETY: signalling our own child.
    unsafe { libc::kill(policy.pid(), libc::SIGSTOP) };
    let mut monitor = observation_monitor(&scratch.instance_name());
    let (mut sim, report) = PolicyWithStandby::sim_of(
        &scratch,
        &["--duration", "2s", "--command-deadline-us", "8000"],
    );
    // Resumed in the run, so that it sees its simulator and the end of the run.
    let resumed = wait_for(GENEROUS, || monitor() >= 20);
    // SAFETY: signalling our own child (still unreaped, so its pid names no other
    // process); kill touches no memory of ours.
    unsafe { libc::kill(policy.pid(), libc::SIGCONT) };
    assert!(resumed, "the loop did not start");
    sim.finish_ok();
    policy.finish_ok();
    standby.finish_ok();
    let report = read_report(&report);
    check_miss_accounting(&report);
    // Tick 0 was handed over; whether the standby then made the deadline is up to the
    // scheduler (the tests run without SCHED_FIFO), so either record may hold it.
    let tick_0 = report
        .standby_covered
        .iter()
        .chain(&report.misses)
        .find(|m| m.tick == 0)
        .unwrap_or_else(|| panic!("tick 0 neither covered nor missed: {report:?}"));
    assert!(tick_0.handed_over, "{tick_0:?}");
    assert!(report.standby_answers >= 5, "{}", report.standby_answers);
}

#[test]
fn a_standby_that_never_connects_is_reported_in_one_line() {
    let scratch = Scratch::new("standby-absent");
    let blob = write_fake_blob(&scratch, "p.bin", 0.5);
    let mut policy = fake_policy(&scratch, &blob, &[]);
    let report = scratch.path_str("r.json");
    let (status, _, err) = fake_sim(
        &scratch,
        &report,
        &["--standby-after-us", "500", "--connect-timeout-s", "1"],
    )
    .finish(GENEROUS);
    assert!(!status.success());
    // After the line that says what it waits for, the error in one line.
    let lines: Vec<_> = err.trim().lines().collect();
    assert_eq!(lines.len(), 2, "{err}");
    assert!(
        lines[0].contains("waiting for the policy process and its hot standby"),
        "{err}"
    );
    assert!(
        lines[1].contains("no hot standby connected within 1 s"),
        "{err}"
    );
    // The policy sees its simulator gone and exits cleanly.
    policy.finish_ok();
}

/// The silence clock (after 100 ms without an observation the policy checks whether its
/// simulator still lives, listing and cleaning nodes) runs only while the loop runs. The
/// project's VM host stops both vCPUs for about 100 ms every couple of minutes; counted, such
/// a stop ran the policy's and the standby's checks just as the simulator came back, and
/// cost the next few ticks each time. In-process: a thread that does not poll for 150 ms is
/// what a stopped core looks like to the loop.
#[test]
fn a_stop_of_the_policy_thread_is_not_taken_for_the_simulator_s_silence() {
    use rally_runtime::loops::policy_loop::PollOutcome;

    let InProcessPolicy {
        mut policy,
        observations,
        ..
    } = InProcessPolicy::start("policy-silence", |config| config.silence_check_ms = 100);
    publish_observation(&observations, 1);
    assert!(wait_for(GENEROUS, || policy.poll().unwrap() == PollOutcome::Answered));
    let checks = policy.stats().silence_checks;

    // Stopped for 150 ms right after an answer: no silence to check.
    std::thread::sleep(Duration::from_millis(150));
    assert_eq!(policy.poll().unwrap(), PollOutcome::Idle);
    assert_eq!(
        policy.stats().silence_checks,
        checks,
        "a stop of the policy's own thread was taken for the simulator's silence"
    );

    // Polling through 100 ms of silence still checks (the simulator is alive: its
    // publisher is there).
    assert!(wait_for(GENEROUS, || {
        assert_eq!(policy.poll().unwrap(), PollOutcome::Idle);
        policy.stats().silence_checks > checks
    }));
}

/// The simulator judges whether its standby is answering from the answers it reads on the
/// late path itself, not only from those read in the spin before a deadline, which a
/// simulator that woke too late skips (two such wake-ups in a row can leave a live standby
/// several ticks behind and its tick unanswered); an answer read there
/// to the tick itself is kept for the hand-over, and a late one to a handed-over miss says
/// when the standby got the observation.
#[test]
fn the_standby_s_answers_read_on_the_late_path_count_and_one_to_the_tick_is_kept() {
    use rally_runtime::accounting::misses::MissLog;
    use rally_runtime::loops::standby::StandbyLink;
    use rally_runtime::plumbing::ipc::{self, Role};

    let scratch = Scratch::new("standby-refresh");
    let instance = scratch.instance_name();
    let node = ipc::create_node(Role::PingPong, &instance).unwrap();
    let mut link = StandbyLink::open(&node, &instance, 500_000).unwrap();
    let answers = ipc::standby_command_service(&node, &instance)
        .unwrap()
        .publisher_builder()
        .create()
        .unwrap();
    let answer = |sequence: u64, receive_ns: u64, send_ns: u64| {
        answers
            .loan_uninit()
            .unwrap()
            .write_payload(CommandFrame {
                receive_ns,
                send_ns,
                ..CommandFrame::safe(sequence, 7, command_flags::STANDBY)
            })
            .send()
            .unwrap();
    };
    let mut misses = MissLog::default();
    link.note_answers(0, &mut misses);
    assert!(link.answering(0), "the first ticks are the standby's");
    assert!(!link.answering(10));

    // Tick 3 was handed over and missed (published at 1 ms, due at 3 ms); the answers to
    // ticks 1-5 arrive, the one to 3 received at 4 ms and sent at 4.1 ms; nothing has read
    // them yet.
    misses.missed(3, 1_000_000, 1_001_000, 3_000_000, 0, None);
    misses.note_standby(3, true, Some(2));
    for sequence in 1..=5 {
        answer(sequence, 4_000_000, 4_100_000);
    }
    assert!(!link.answering(6));
    link.note_answers(6, &mut misses);
    assert_eq!(link.last_answered(), Some(5));
    assert!(link.answering(6));
    let missed = misses.kept()[0];
    assert!(missed.handed_over);
    assert_eq!(missed.standby_last_answered, Some(2));
    assert_eq!(missed.standby_observation_to_standby_ns, Some(3_000_000));
    assert_eq!(missed.standby_sent_after_deadline_ns, Some(1_100_000));

    // An answer to the tick itself, read before the hand-over, is the hand-over's answer.
    link.new_tick(0);
    answer(6, 0, 0);
    link.note_answers(6, &mut misses);
    let kept = link
        .take_answer(6, &mut misses)
        .unwrap()
        .expect("the kept answer");
    assert_eq!(kept.answers_sequence, 6);
    assert!(link.take_answer(6, &mut misses).unwrap().is_none());
}

/// The CPUs thread `tid` may run on.
fn affinity_of(tid: libc::pid_t) -> Vec<usize> {
    // SAFETY: a zeroed cpu_set_t is a valid empty set, and the size passed is its own.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        assert_eq!(
            libc::sched_getaffinity(tid, std::mem::size_of::<libc::cpu_set_t>(), &mut set),
            0
        );
        (0..libc::CPU_SETSIZE as usize)
            .filter(|&cpu| libc::CPU_ISSET(cpu, &set))
            .collect()
    }
}

/// The simulator starts its clock once the standby's command publisher and wake listener
/// exist, so by then the standby's thread must be pinned (and locked and SCHED_FIFO where
/// granted): a standby that pinned itself after its ports were up was still setting up when
/// handed tick 0, starved by the simulator's 300 ms of calibration on its core. Watched
/// from another thread: the moment the publisher shows, the thread that
/// creates the loop must already be on its one core.
#[test]
fn a_standby_is_pinned_before_the_simulator_can_see_it() {
    use rally_runtime::plumbing::ipc::{self, Role};
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, AtomicI32, Ordering};

    let scratch = Scratch::new("standby-pinned-first");
    let blob = write_fake_blob(&scratch, "p.bin", 0.5);
    let instance = scratch.instance_name();
    // SAFETY: gettid has no preconditions.
    let allowed = affinity_of(unsafe { libc::gettid() });
    assert!(allowed.len() >= 2, "needs two CPUs: {allowed:?}");
    let core = *allowed.last().unwrap();
    let mut config = policy_config(&scratch, &blob);
    config.role = ServeRole::Standby;
    config.realtime.core = Some(core);

    let node = ipc::create_node(Role::PingPong, &instance).unwrap();
    let standby_commands = ipc::standby_command_service(&node, &instance).unwrap();
    let tid = Arc::new(AtomicI32::new(0));
    let done = Arc::new(AtomicBool::new(false));
    let standby = {
        let (tid, done) = (tid.clone(), done.clone());
        std::thread::spawn(move || {
            // SAFETY: gettid has no preconditions.
            tid.store(unsafe { libc::gettid() }, Ordering::Release);
            let policy =
                rally_runtime::loops::policy_loop::PolicyLoop::new(&config, EchoPolicy, |_| {
                    Err(std::io::Error::other("no blobs here"))
                })
                .unwrap();
            while !done.load(Ordering::Acquire) {
                std::thread::sleep(Duration::from_millis(1));
            }
            drop(policy);
        })
    };
    let give_up = std::time::Instant::now() + GENEROUS;
    let seen_on = loop {
        let tid = tid.load(Ordering::Acquire);
        if tid != 0 && standby_commands.dynamic_config().number_of_publishers() > 0 {
            break affinity_of(tid);
        }
        assert!(
            std::time::Instant::now() < give_up,
            "the standby never published"
        );
        std::hint::spin_loop();
    };
    done.store(true, Ordering::Release);
    standby.join().unwrap();
    assert_eq!(
        seen_on,
        vec![core],
        "the standby's publisher was up before its thread was pinned to core {core}"
    );
}
