//! The per-tick paths of both serve loops allocate nothing of their own: a counting global
//! allocator that counts only on the two control threads, around thousands of lockstep ticks
//! over real iceoryx2 ports, with two parameter swaps installed in the middle of the counted
//! window: one adopted in place by the running backend (`PolicyBackend::adopt`), one that
//! replaces the backend whole.
//!
//! iceoryx2 0.10 itself heap-allocates one small reference-counted handle per loaned sample
//! (`ChunkMutSharedState::new` -> `Rc::new`), so every send costs one allocation and one free
//! inside the library. The test measures that per-send cost on a scratch service first and
//! requires the loops to allocate exactly `sends x per-send cost`: anything the loops added
//! (a Vec, a format!, a Box) would break the equality.

use std::cell::Cell;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use rally_runtime::loops::params::publish_params;
use rally_runtime::loops::policy_loop::{
    PolicyBackend, PolicyLoop, PolicyLoopConfig, PollOutcome, ServeRole,
};
use rally_runtime::loops::sim_loop::{
    EpisodeScore, Observation, SimBackend, SimLoop, SimLoopConfig, SimStep, TickOutcome,
};
use rally_runtime::plumbing::ipc::{self, Role};
use rally_runtime::plumbing::pacer::Mode;
use rally_runtime::plumbing::realtime::RealtimeRequest;
use rally_runtime::record::reader::Recording;
use rally_runtime::record::topics;
use shm_schemas::frames::{FRAME_JOINT_COUNT, InstanceName, ObservationFrame};

#[global_allocator]
static GLOBAL: rally_test_kit::CountingAllocator = rally_test_kit::CountingAllocator;

/// This thread's allocator events so far (allocations and frees, while counting).
fn events() -> u64 {
    rally_test_kit::counts().events()
}

struct LineWorld {
    tick: u64,
    state: Observation,
}

impl SimBackend for LineWorld {
    type Error = std::convert::Infallible;
    fn reset(&mut self, seed: u64) -> Result<Observation, Self::Error> {
        self.tick = 0;
        self.state = Observation {
            joints: [0.0; FRAME_JOINT_COUNT],
            ball: [(seed % 7) as f64 * 0.1, 2.0, 1.0],
        };
        Ok(self.state)
    }
    fn step(&mut self, velocities: &[f64; FRAME_JOINT_COUNT]) -> SimStep {
        for (j, v) in self.state.joints.iter_mut().zip(velocities) {
            *j += v * 0.01;
        }
        self.state.ball[1] -= 0.04;
        self.tick += 1;
        SimStep {
            state: self.state,
            done: self.tick == 20,
        }
    }
    fn episode_score(&self) -> EpisodeScore {
        EpisodeScore {
            hit: self.state.joints[0] > 0.0,
            success: false,
            legal_success: false,
        }
    }
}

thread_local! {
    /// Set on a policy thread: `act` sleeps `SLOW_ACT` on every tick whose sequence number is a
    /// multiple of this (0: never), so that its answers miss their deadlines. Per thread, so
    /// tests run as threads of one process do not see each other's.
    static SLOW_ACT_EVERY: Cell<u64> = const { Cell::new(0) };
}
const SLOW_ACT: Duration = Duration::from_millis(3);

/// The policy refuses to act on every tick whose sequence is a multiple of this, so that the
/// refusal's path (the safe command, flagged and counted) is in every counted window.
const REFUSE_EVERY: u64 = 97;

/// Why [`GainPolicy`] did not act.
#[derive(Debug, Clone, Copy)]
struct Refused;

impl std::fmt::Display for Refused {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "refused")
    }
}

/// A gain with episode state; gains of the same sign count as "the same architecture" and are
/// adopted in place, a change of sign replaces the backend.
struct GainPolicy {
    gain: f64,
    ticks: u64,
}

impl PolicyBackend for GainPolicy {
    fn param_hash(&self) -> u64 {
        self.gain.to_bits()
    }
    fn reset(&mut self) {
        self.ticks = 0;
    }
    type ActError = Refused;
    fn act(
        &mut self,
        obs: &ObservationFrame,
        velocities: &mut [f64; FRAME_JOINT_COUNT],
    ) -> Result<(), Refused> {
        self.ticks += 1;
        if obs.sequence.is_multiple_of(REFUSE_EVERY) {
            return Err(Refused);
        }
        let every = SLOW_ACT_EVERY.with(Cell::get);
        if every > 0 && obs.sequence.is_multiple_of(every) {
            std::thread::sleep(SLOW_ACT);
        }
        for (i, v) in velocities.iter_mut().enumerate() {
            *v = self.gain * (obs.ball[i % 3] - obs.joints[i]);
        }
        Ok(())
    }
    fn adopt(&mut self, incoming: &mut Self) -> bool {
        if self.gain.is_sign_negative() != incoming.gain.is_sign_negative() {
            return false;
        }
        std::mem::swap(&mut self.gain, &mut incoming.gain);
        true
    }
}

/// A blob that is not 8 bytes.
#[derive(Debug)]
struct NotEightBytes;

impl std::fmt::Display for NotEightBytes {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "need 8 bytes")
    }
}

impl std::error::Error for NotEightBytes {}

fn gain_from_blob(blob: &[u8]) -> Result<GainPolicy, NotEightBytes> {
    let bytes: [u8; 8] = blob.try_into().map_err(|_| NotEightBytes)?;
    Ok(GainPolicy {
        gain: f64::from_le_bytes(bytes),
        ticks: 0,
    })
}

/// The loops' threads keep the normal scheduler and their memory unlocked (a test machine
/// may not grant either).
const UNPRIVILEGED: RealtimeRequest = RealtimeRequest {
    core: None,
    fifo_priority: None,
    lock_memory: false,
};

/// Allocator events (allocations + frees) of one iceoryx2 loan-and-send, measured.
fn iceoryx2_events_per_send(instance: &InstanceName) -> u64 {
    let node = ipc::create_node(Role::PingPong, instance).unwrap();
    let service = ipc::observation_service(&node, instance).unwrap();
    let publisher = service.publisher_builder().create().unwrap();
    let subscriber = service.subscriber_builder().create().unwrap();
    let send = || {
        let sample = publisher.loan_uninit().unwrap();
        sample.write_payload(ObservationFrame::ZERO).send().unwrap();
        while subscriber.receive().unwrap().is_some() {}
    };
    for _ in 0..10 {
        send();
    }
    let before = events();
    rally_test_kit::set_counting(true);
    for _ in 0..100 {
        send();
    }
    rally_test_kit::set_counting(false);
    let events = events() - before;
    assert_eq!(
        events % 100,
        0,
        "iceoryx2's per-send cost is not constant: {events} / 100"
    );
    events / 100
}

/// What one counted run saw.
#[derive(Debug)]
struct CountedRun {
    ticks: u64,
    per_send: u64,
    sim_allocations: u64,
    policy_allocations: u64,
    counted_polls: u64,
    /// Rehearsal frames the simulator sent in the window (realtime only).
    rehearsals: u64,
    deadline_misses: u64,
    policy_slow_misses: u64,
    /// With a hot standby: the ticks it answered, and its thread's allocator events and
    /// answered polls in the window.
    standby_answers: u64,
    standby: Option<(u64, u64)>,
    /// Every tick of the run, warm-up and shutdown included.
    total_ticks: u64,
    /// With a recording: what it holds.
    recording: Option<RecordedCounts>,
    /// The ticks the policy refused to act on, by its own count and by the report's count
    /// of replaced outputs.
    refused: u64,
    replaced_outputs: u64,
    /// The cycles of the report the writer thread kept current, read before the run ended
    /// (None if it had not been written).
    progress_cycles: Option<u64>,
}

/// What a recording read back holds.
#[derive(Debug)]
#[allow(dead_code)]
struct RecordedCounts {
    observations: u64,
    commands: u64,
    misses: u64,
    swaps: u64,
    dropped: u64,
}

#[test]
fn sim_tick_and_policy_poll_allocate_nothing_including_a_parameter_swap() {
    let run = counted_run(Mode::Lockstep, 300, 4000, 0, false, false);
    // Lockstep has no wall clock, so a miss would be a bug, not a slow machine.
    assert_eq!(run.deadline_misses, 0);
    assert_allocations_are_only_sends(&run, 4000 - 1);
    // Every refusal was answered with the flagged safe command, which the report counts.
    assert!(run.refused >= 4000 / REFUSE_EVERY, "{run:?}");
    assert_eq!(run.replaced_outputs, run.refused, "{run:?}");
}

/// The realtime paths lockstep never takes: the simulator's sleep until shortly before each
/// deadline and its spin, the policy's sleep until the predicted observation and its wake-up
/// work. Misses are not asserted (a loaded machine may miss); a missed tick's safe command
/// must allocate nothing either.
#[test]
fn realtime_ticks_with_sleeps_and_spins_allocate_nothing() {
    let run = counted_run(Mode::Realtime, 20, 120, 0, false, false);
    // On a loaded machine some ticks miss (their command comes too late or is not counted
    // because the window opened mid-poll); most must still be answered and counted.
    assert_allocations_are_only_sends(&run, 60);
    // The rehearsals before the deadlines (and the policy's answers) were in the window.
    assert!(run.rehearsals > 0, "no rehearsal in {} ticks", run.ticks);
    // The report was kept current while the counted ticks ran.
    assert!(run.progress_cycles.is_some_and(|c| c > 0), "{run:?}");
}

/// A miss, and its late answer matched to it and classified (`rally_runtime::accounting::misses`), are on
/// the simulator's tick path too: a policy that sleeps 3 ms in act every 10th tick makes a
/// dozen of them inside the counted window.
#[test]
fn missed_ticks_and_their_late_answers_allocate_nothing() {
    let run = counted_run(Mode::Realtime, 20, 120, 10, false, false);
    assert!(
        run.deadline_misses >= 10,
        "{} misses in {} ticks",
        run.deadline_misses,
        run.ticks
    );
    assert!(run.policy_slow_misses >= 5, "{run:?}");
    assert_allocations_are_only_sends(&run, 60);
}

/// The hot standby's paths (`--standby-after-us`): the simulator's wake-up of the standby on
/// every tick, and on the policy's slow ticks its wait for the standby's answer (a blocking
/// event wait) and the standby's answer; the standby's own polls. A policy that sleeps 3 ms
/// every 10th tick leaves 20 ticks to the standby inside the counted window.
#[test]
fn ticks_the_hot_standby_answers_allocate_nothing() {
    let run = counted_run(Mode::Realtime, 20, 200, 10, true, false);
    // Most of the 20 slow ticks; with other tests' processes spinning on both cores (no
    // SCHED_FIFO here) the standby is not always given the core in time (4 of 12 seen).
    assert!(run.standby_answers >= 3, "{run:?}");
    assert_allocations_are_only_sends(&run, 60);
    let (standby_allocations, standby_polls) = run.standby.expect("a standby ran");
    // The standby reads every observation: most ticks of the window were answered by it.
    assert!(standby_polls >= 60, "{run:?}");
    assert!(
        standby_allocations.abs_diff(standby_polls * run.per_send) < run.per_send,
        "standby polls allocated beyond iceoryx2's sends: {standby_allocations} events in {standby_polls} answered polls"
    );
}

/// With `--record` (`rally_runtime::record`): the simulator's tick pushes its observation,
/// its command, its misses and the swaps into the recorder's preallocated queue, and the
/// recorder thread (not counted: it allocates at will) writes the file. Lockstep with both
/// parameter swaps, then realtime with misses and their late answers; the file is read back
/// and holds what the ticks pushed.
#[test]
fn recorded_ticks_allocate_nothing() {
    let run = counted_run(Mode::Lockstep, 300, 4000, 0, false, true);
    assert_eq!(run.deadline_misses, 0);
    assert_allocations_are_only_sends(&run, 4000 - 1);
    let recording = run.recording.as_ref().expect("a recording");
    // Lockstep waits for the recorder when its queue is full: the recording is whole.
    assert_eq!(recording.dropped, 0, "{recording:?}");
    assert_eq!(recording.swaps, 2, "{recording:?}");
    assert_eq!(recording.observations, run.total_ticks, "{recording:?}");
    assert!(recording.observations + recording.dropped >= run.total_ticks);

    let run = counted_run(Mode::Realtime, 20, 120, 10, false, true);
    assert!(run.deadline_misses >= 10, "{run:?}");
    assert_allocations_are_only_sends(&run, 60);
    let recording = run.recording.as_ref().expect("a recording");
    if recording.dropped == 0 {
        assert_eq!(recording.misses, run.deadline_misses, "{recording:?}");
        assert_eq!(recording.observations, run.total_ticks, "{recording:?}");
    }
}

fn assert_allocations_are_only_sends(run: &CountedRun, min_counted_polls: u64) {
    assert!(
        run.counted_polls >= min_counted_polls,
        "{} polls counted in {} ticks",
        run.counted_polls,
        run.ticks
    );
    // One observation sent per tick and one per rehearsal, one command per answered poll
    // (observation or rehearsal); nothing else.
    assert_eq!(
        run.sim_allocations,
        (run.ticks + run.rehearsals) * run.per_send,
        "simulator ticks allocated beyond iceoryx2's sends"
    );
    // The policy loans its next command sample right after each send, so a sample's
    // allocation and its free fall in two polls and the counting window's edge can split one
    // pair; anything a poll added itself would show once per poll, not once per window.
    assert!(
        run.policy_allocations
            .abs_diff(run.counted_polls * run.per_send)
            < run.per_send,
        "policy polls allocated beyond iceoryx2's sends: {} events in {} answered polls ({} per send)",
        run.policy_allocations,
        run.counted_polls,
        run.per_send
    );
}

/// Runs both loops in this process over real iceoryx2 ports in `mode`, counting the control
/// threads' allocator events over `counted_ticks` ticks (or longer, until both parameter
/// swaps were answered) after `warmup_ticks`; the policy is slow every `slow_act_every`th
/// tick (0: never, [`SLOW_ACT_EVERY`]).
fn counted_run(
    mode: Mode,
    warmup_ticks: u64,
    counted_ticks: u64,
    slow_act_every: u64,
    with_standby: bool,
    record: bool,
) -> CountedRun {
    let instance = format!(
        "alloc-{}-{}{}{}",
        mode.as_str(),
        std::process::id(),
        if with_standby { "-standby" } else { "" },
        if record { "-record" } else { "" }
    );
    let per_send =
        iceoryx2_events_per_send(&InstanceName::new(&format!("{instance}-base")).unwrap());
    assert!(
        per_send <= 2,
        "iceoryx2 costs {per_send} allocator events per send"
    );
    let dir = std::env::temp_dir().join(&instance);
    std::fs::create_dir_all(&dir).unwrap();
    let blob_path = dir.join("gain.bin");
    std::fs::write(&blob_path, 0.5f64.to_le_bytes()).unwrap();

    let instance_name = InstanceName::new(&instance).unwrap();
    let sim_config = SimLoopConfig {
        mode,
        throws: 100_000,
        standby_after_us: with_standby.then_some(500),
        realtime: UNPRIVILEGED,
        record: record.then(|| dir.join("run.mcap")),
        // Every run keeps its report current on disk: the counters the writer thread reads,
        // the intervals handed to it and the faults sent to it are on the tick's path.
        report: Some(dir.join("report.json")),
        report_every_s: 0.05,
        interval_s: 0.05,
        ..SimLoopConfig::new(instance_name.clone())
    };
    let policy_config = PolicyLoopConfig {
        realtime: UNPRIVILEGED,
        ..PolicyLoopConfig::new(instance_name, blob_path.clone())
    };

    let counting_window = Arc::new(AtomicBool::new(false));
    let policy_thread = spawn_counted_policy(
        policy_config.clone(),
        counting_window.clone(),
        slow_act_every,
    );
    let standby_thread = with_standby.then(|| {
        let standby_config = PolicyLoopConfig {
            role: ServeRole::Standby,
            ..policy_config.clone()
        };
        spawn_counted_policy(standby_config, counting_window.clone(), 0)
    });

    if with_standby {
        // The simulator only waits for a standby it sees connected.
        let instance = InstanceName::new(&instance).unwrap();
        let node = ipc::create_node(Role::PingPong, &instance).unwrap();
        let service = ipc::standby_command_service(&node, &instance).unwrap();
        while iceoryx2::service::port_factory::PortFactory::dynamic_config(&service)
            .number_of_publishers()
            == 0
        {
            std::thread::sleep(Duration::from_millis(1));
        }
    }
    let mut sim = SimLoop::new(
        &sim_config,
        LineWorld {
            tick: 0,
            state: Observation {
                joints: [0.0; FRAME_JOINT_COUNT],
                ball: [0.0; 3],
            },
        },
    )
    .unwrap();
    sim.wait_for_policy().unwrap();
    sim.start().unwrap();
    for _ in 0..warmup_ticks {
        assert_eq!(sim.tick().unwrap(), TickOutcome::Continue);
    }

    counting_window.store(true, Ordering::Release);
    let swaps_seen = Arc::new(AtomicU64::new(0));
    let publisher = {
        let instance = InstanceName::new(&instance).unwrap();
        let swaps_seen = swaps_seen.clone();
        std::thread::spawn(move || {
            // Let the counted window get going before the swaps land in it.
            std::thread::sleep(Duration::from_millis(20));
            let mut published = 0;
            [2.0f64, -1.0].map(|gain| {
                let verdict =
                    publish_params(&instance, &gain.to_le_bytes(), Duration::from_secs(10))
                        .unwrap();
                published += 1;
                // The next blob waits until the simulator has seen these parameters in an
                // answered command, however many ticks a slow policy (or a busy machine)
                // misses first: a fixed pause once let both swaps fall between two answers.
                let waited = std::time::Instant::now();
                while swaps_seen.load(Ordering::Acquire) < published
                    && waited.elapsed() < Duration::from_secs(10)
                {
                    std::thread::sleep(Duration::from_millis(5));
                }
                verdict
            })
        })
    };
    let rehearsals_before = sim.rehearsals_sent();
    let before = events();
    rally_test_kit::set_counting(true);
    let mut ticks = 0;
    // The publisher finishes once this loop has seen both swaps answered (or gave up), and
    // the counted window runs a few ticks past that.
    let mut ticks_after_verdicts = 0;
    while ticks < counted_ticks || ticks_after_verdicts < 3 {
        assert_eq!(sim.tick().unwrap(), TickOutcome::Continue);
        swaps_seen.store(sim.param_swaps_seen(), Ordering::Release);
        ticks += 1;
        ticks_after_verdicts += u64::from(publisher.is_finished());
    }
    rally_test_kit::set_counting(false);
    let sim_allocations = events() - before;
    let rehearsals = sim.rehearsals_sent() - rehearsals_before;
    counting_window.store(false, Ordering::Release);
    let verdicts = publisher.join().unwrap();
    let progress_cycles =
        rally_runtime::accounting::report::RunReport::read_json(&dir.join("report.json"))
            .ok()
            .map(|report| report.cycles);

    let report = sim.finish().unwrap();
    let total_ticks = report.cycles;
    let recording = record.then(|| {
        let file = Recording::open(&dir.join("run.mcap")).unwrap();
        let count = |topic: &str| file.message_counts.get(topic).copied().unwrap_or(0);
        RecordedCounts {
            observations: file.observations.len() as u64,
            commands: file.commands.len() as u64,
            misses: count(topics::MISS),
            swaps: count(topics::PARAM_SWAP),
            dropped: file.dropped(),
        }
    });
    let (policy_allocations, counted_polls, stats, active_hash) = policy_thread.join().unwrap();
    let standby = standby_thread.map(|thread| {
        let (allocations, polls, _, _) = thread.join().unwrap();
        (allocations, polls)
    });
    std::fs::remove_dir_all(&dir).unwrap();

    for verdict in verdicts {
        assert!(verdict.is_accepted(), "{verdict:?}");
    }
    assert_eq!(stats.swaps, 2, "{stats:?} after {ticks} ticks");
    assert_eq!(stats.swaps_in_place, 1);
    assert_eq!(active_hash, (-1.0f64).to_bits());
    assert_eq!(
        report.param_swaps, 2,
        "swaps seen in answered commands over {ticks} ticks with {} deadline misses",
        report.deadline_misses
    );
    CountedRun {
        ticks,
        per_send,
        sim_allocations,
        policy_allocations,
        counted_polls,
        rehearsals,
        deadline_misses: report.deadline_misses,
        policy_slow_misses: report.miss_causes.policy_slow,
        standby_answers: report.standby_answers,
        standby,
        total_ticks,
        recording,
        refused: stats.refused_outputs,
        replaced_outputs: report.replaced_outputs,
        progress_cycles,
    }
}

/// A policy loop (the policy, or with `--standby` its hot standby) on a thread of its own,
/// counting its allocator events and answered polls while `counting_window` is set; it is
/// slow every `slow_act_every`th tick ([`SLOW_ACT_EVERY`]).
fn spawn_counted_policy(
    config: PolicyLoopConfig,
    counting_window: Arc<AtomicBool>,
    slow_act_every: u64,
) -> std::thread::JoinHandle<(
    u64,
    u64,
    rally_runtime::loops::policy_loop::PolicyStats,
    u64,
)> {
    std::thread::spawn(move || {
        SLOW_ACT_EVERY.with(|every| every.set(slow_act_every));
        let initial = gain_from_blob(&std::fs::read(&config.policy).unwrap()).unwrap();
        let mut policy = PolicyLoop::new(&config, initial, gain_from_blob).unwrap();
        let mut counted_polls = 0u64;
        let mut allocations = 0u64;
        loop {
            let window = counting_window.load(Ordering::Acquire);
            let before = events();
            let silence_checks = policy.stats().silence_checks;
            rally_test_kit::set_counting(window);
            let outcome = policy.poll().unwrap();
            rally_test_kit::set_counting(false);
            // A poll that found no observation for 100 ms checked whether the simulator
            // still lives (listing and cleaning nodes allocates): not a tick's path, since
            // no loop was running. On a loaded machine (other tests' processes spinning)
            // the in-process simulator was once held up that long inside the window.
            if window && policy.stats().silence_checks == silence_checks {
                allocations += events() - before;
                counted_polls += u64::from(matches!(
                    outcome,
                    PollOutcome::Answered | PollOutcome::Rehearsed
                ));
            }
            if outcome == PollOutcome::Shutdown {
                return (
                    allocations,
                    counted_polls,
                    policy.stats(),
                    policy.active_hash(),
                );
            }
        }
    })
}
