//! The policy side of the loop: waits for each observation (busy-polling or on an iceoryx2
//! event), answers with a command computed by a [`PolicyBackend`], and swaps in new
//! parameters between two ticks.
//!
//! Parameter blobs arrive on a helper thread, which validates them and builds a complete new
//! backend there, off the control thread. The finished backend is handed over through a
//! lock-free [`SwapSlot`]; the control thread installs it before its next wait
//! ([`install_backend`]: the running backend adopts the new parameters in place, keeping its
//! episode state, if [`PolicyBackend::adopt`] can; otherwise a `mem::swap` of the whole
//! backend; no allocation either way) and hands the leftover backend back for the helper to
//! drop. A rejected blob never reaches the control thread, so the running parameters stay
//! untouched.

use std::mem::MaybeUninit;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use clap::ValueEnum;
use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample_mut_uninit::SampleMutUninit;
use shm_schemas::frames::{
    Channel, CommandFrame, FRAME_JOINT_COUNT, InstanceName, MAX_PARAM_BLOB_BYTES, ObservationFrame,
    ParamVerdict, SAFE_VELOCITIES, command_flags, observation_flags,
};

use crate::loops::inject::InjectPlan;
use crate::loops::params::read_blob_file;
use crate::loops::standby::HAND_OVER_EVENT_ID;
use crate::plumbing::clock::{
    RangeOptionError, SecondsOptionError, monotonic_ns, range_option, seconds_option,
    sleep_until_ns,
};
use crate::plumbing::ipc::{self, DEFAULT_CONNECT_TIMEOUT_S, Ipc, IpcError, TransportError};
use crate::plumbing::pacer::SPIN_WINDOW_US_RANGE;
use crate::plumbing::realtime::{self, RealtimeRequest, RealtimeRequestError, RealtimeSetup};
use crate::plumbing::shutdown;
use crate::plumbing::swap_slot::SwapSlot;

/// A policy the serve loop can run. `act` is called once per tick and must not allocate,
/// lock or make syscalls. A backend is built from a parameter blob by the validator given to
/// [`serve_policy`]; building happens off the control thread.
pub trait PolicyBackend: Send + 'static {
    /// Content hash of the parameters (carried by every command).
    fn param_hash(&self) -> u64;
    /// Forgets the history of the previous episode.
    fn reset(&mut self);
    /// Why the backend refused to act on an observation. Returned on the control thread, so
    /// it must not own heap memory (no `Box`, no `String`).
    type ActError: Copy + std::fmt::Debug + std::fmt::Display + Send;

    /// Computes joint velocities for a finite observation. On `Err` the loop sends the safe
    /// command instead, flagged [`command_flags::SAFE_COMMAND`] and
    /// [`command_flags::BACKEND_REFUSED`] (whatever `velocities` holds). An `Ok` whose
    /// velocities are not all finite is replaced the same way, flagged
    /// [`command_flags::OUTPUT_NAN`].
    fn act(
        &mut self,
        observation: &ObservationFrame,
        velocities: &mut [f64; FRAME_JOINT_COUNT],
    ) -> Result<(), Self::ActError>;

    /// Parameter swap, on the control thread between two ticks: `incoming` was built from a
    /// new blob on the parameter thread and is about to replace `self`. Returning `true`
    /// means `self` has taken over `incoming`'s parameters in place and kept its own episode
    /// state (observation history, filter state), so that a swap in the middle of an episode
    /// does not restart it; from then on `self.param_hash()` must be the new hash, and
    /// `incoming` (holding whatever `self` gave away) goes back to the parameter thread to be
    /// dropped there. Returning `false` (the default; e.g. for parameters of another
    /// architecture, which cannot keep the history) makes the loop swap `incoming` in whole:
    /// it starts with its own fresh episode state. Like `act`, this must not allocate, free,
    /// lock or make syscalls.
    fn adopt(&mut self, incoming: &mut Self) -> bool {
        let _ = incoming;
        false
    }

    /// Called on the control thread once after each sleep between ticks, a spin window ahead
    /// of the next observation, and after answering each rehearsal frame: bring the data and
    /// code `act` uses back into this core's caches (other tasks ran here during the sleep).
    /// Touching the data is not enough: the first `act` after a sleep stays several times
    /// slower than a hot one with its data re-read shortly before, and only comes close to
    /// hot when `act`'s own code has also run then (`policy_inference`'s last table measures
    /// both). Must leave every
    /// later action bit-identical, and must not allocate, lock or make syscalls. The default
    /// does nothing.
    fn warm(&mut self) {}
}

/// How [`install_backend`] installed new parameters.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SwapKind {
    /// The running backend adopted them in place and kept its episode state.
    InPlace,
    /// The new backend replaced the running one whole (fresh episode state).
    Replaced,
}

/// The control thread's parameter swap: `active` adopts `incoming`'s parameters in place if
/// [`PolicyBackend::adopt`] accepts them, otherwise the two are swapped. Afterwards `active`
/// runs the new parameters and `incoming` holds what is to be dropped (off the control
/// thread). Allocation-free as long as `adopt` is.
pub fn install_backend<B: PolicyBackend>(active: &mut B, incoming: &mut B) -> SwapKind {
    if active.adopt(incoming) {
        SwapKind::InPlace
    } else {
        std::mem::swap(active, incoming);
        SwapKind::Replaced
    }
}

/// How the policy waits for the next observation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum WaitMode {
    /// Busy-poll the subscriber (lowest latency, one core at 100 %).
    Spin,
    /// Sleep on the simulator's "observation ready" event.
    Event,
}

impl WaitMode {
    /// The mode's command-line spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            WaitMode::Spin => "spin",
            WaitMode::Event => "event",
        }
    }
}

/// The default `--silence-check-ms`.
pub const DEFAULT_SILENCE_CHECK_MS: u64 = 100;

/// The longest `--silence-check-ms`: an hour.
pub const MAX_SILENCE_CHECK_MS: u64 = 3_600_000;

/// What a policy run is: the plain config of [`PolicyLoop`] and [`serve_policy`]
/// (`policy-process serve`'s options, [`crate::cli::PolicyServeArgs`], convert into it).
/// Check it with [`PolicyLoopConfig::validate`].
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyLoopConfig {
    /// Instance name (the same as the simulator's).
    pub instance: InstanceName,
    /// Parameter blob to start with.
    pub policy: PathBuf,
    /// How to wait for observations (the standby always waits on its event).
    pub wait: WaitMode,
    /// How long to wait for a simulator to appear, seconds.
    pub connect_timeout_s: f64,
    /// After this long without an observation, check whether the simulator is still alive,
    /// milliseconds.
    pub silence_check_ms: u64,
    /// Spin mode, realtime simulator: sleep after each answer until this long before the
    /// next observation is due, then poll, microseconds (0, or half the period or more: poll
    /// all the time).
    pub spin_window_us: u64,
    /// The instance's policy, or its hot standby.
    pub role: ServeRole,
    /// `--inject`: the faults to inject into the answers ([`crate::loops::inject`]).
    pub inject: Vec<String>,
    /// Their seed.
    pub inject_seed: u64,
    /// `--archive-accepted`: write every blob the parameter thread accepts to this
    /// directory, as [`crate::record::archived_blob_path`], before it is swapped in, so that the
    /// simulator's recorder can attach it (docs/RECORDING.md). None: keep no copy.
    pub archive_accepted: Option<PathBuf>,
    /// Scheduling of the control thread.
    pub realtime: RealtimeRequest,
}

/// Writes `blob` as the archived blob of `hash` in `dir`: to a temporary name first and
/// renamed, so that a reader finds the whole blob or none.
fn archive_blob(dir: &Path, hash: u64, blob: &[u8]) -> std::io::Result<()> {
    let path = crate::record::archived_blob_path(dir, hash);
    let partial = path.with_extension("partial");
    std::fs::write(&partial, blob)?;
    std::fs::rename(&partial, &path)
}

impl PolicyLoopConfig {
    /// A policy of `policy-process serve`'s defaults on `instance`, starting with the blob
    /// at `policy`.
    pub fn new(instance: InstanceName, policy: PathBuf) -> Self {
        Self {
            instance,
            policy,
            wait: WaitMode::Spin,
            connect_timeout_s: DEFAULT_CONNECT_TIMEOUT_S,
            silence_check_ms: DEFAULT_SILENCE_CHECK_MS,
            spin_window_us: DEFAULT_POLICY_SPIN_WINDOW_US,
            role: ServeRole::Primary,
            inject: Vec::new(),
            inject_seed: 0,
            archive_accepted: None,
            realtime: RealtimeRequest::default(),
        }
    }

    /// Every check of the config that needs no blob and no shared memory, as the message
    /// of [`PolicyServeError::InvalidArguments`]. [`serve_policy`] runs it first; `rally`
    /// runs it on the config it passes on, before it starts anything.
    pub fn validate(&self) -> Result<(), PolicyConfigError> {
        seconds_option("--connect-timeout-s", self.connect_timeout_s)?;
        range_option(
            "--silence-check-ms",
            self.silence_check_ms,
            &(0..=MAX_SILENCE_CHECK_MS),
        )?;
        range_option(
            "--spin-window-us",
            self.spin_window_us,
            &SPIN_WINDOW_US_RANGE,
        )?;
        InjectPlan::parse(self.inject_seed, &self.inject).map_err(PolicyConfigError::Inject)?;
        Ok(self.realtime.validate()?)
    }

    /// How the loop waits: the standby always on its event.
    pub fn effective_wait(&self) -> WaitMode {
        match self.role {
            ServeRole::Primary => self.wait,
            ServeRole::Standby => WaitMode::Event,
        }
    }
}

/// Why a [`PolicyLoopConfig`] is refused ([`PolicyLoopConfig::validate`]): each names the
/// offending option.
#[derive(Debug, Clone, PartialEq)]
pub enum PolicyConfigError {
    /// An integer option is out of its range.
    Range(RangeOptionError),
    /// An option in seconds is out of its range.
    Seconds(SecondsOptionError),
    /// The scheduling request is refused.
    Realtime(RealtimeRequestError),
    /// An `--inject` option is malformed (the parser's message).
    Inject(String),
}

impl std::fmt::Display for PolicyConfigError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Range(e) => e.fmt(f),
            Self::Seconds(e) => e.fmt(f),
            Self::Realtime(e) => e.fmt(f),
            Self::Inject(e) => f.write_str(e),
        }
    }
}

impl std::error::Error for PolicyConfigError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Self::Range(e) => Some(e),
            Self::Seconds(e) => Some(e),
            Self::Realtime(e) => Some(e),
            Self::Inject(_) => None,
        }
    }
}

impl From<RangeOptionError> for PolicyConfigError {
    fn from(e: RangeOptionError) -> Self {
        Self::Range(e)
    }
}

impl From<SecondsOptionError> for PolicyConfigError {
    fn from(e: SecondsOptionError) -> Self {
        Self::Seconds(e)
    }
}

impl From<RealtimeRequestError> for PolicyConfigError {
    fn from(e: RealtimeRequestError) -> Self {
        Self::Realtime(e)
    }
}

/// Which of an instance's two policy loops a process is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ServeRole {
    /// The policy: answers the newest observation on the instance's command service.
    Primary,
    /// The hot standby: answers every observation, in order, on the standby's own command
    /// service when the simulator wakes it (after the policy's answer, to keep the same
    /// history; at once when the policy is late).
    Standby,
}

/// The policy's default `--spin-window-us`: 4 ms of polling before each predicted
/// observation (40 % of a 100 Hz period). The window must exceed the host's late timer
/// wake-up of a halted vCPU (about 4.1 ms on the project's VM, several times a minute), or
/// the policy wakes after its observation and misses (such misses show poll gaps just over
/// that delay); shorter windows miss more. See docs/decisions/0004-spin-windows.md.
pub const DEFAULT_POLICY_SPIN_WINDOW_US: u64 = 4_000;

/// Whether a policy with this `--spin-window-us` polls all the time against a simulator of
/// `period_us` (it never sleeps between ticks).
pub fn spins_continuously(spin_window_us: u64, period_us: u64) -> bool {
    spin_window_us == 0 || 2 * spin_window_us >= period_us
}

/// When a wall-clock-paced simulator publishes the observation after `frame`: one period
/// after `frame`'s deadline (`ObservationFrame::deadline_ns`), however late `frame` itself
/// went out. None for a frame without a deadline or a period (lockstep, or a hand-made frame):
/// the policy then polls all the time.
///
/// The policy used to predict this from the frames' send times on a grid it anchored
/// itself. Two ticks in a row sent more than half a period late (the host stopping
/// the simulator's vCPU) moved that anchor onto the late phase: the next, on-time observation
/// was predicted milliseconds after it came, the policy slept through it, and the miss looked
/// like `observation_delivery` (a polling policy that had not seen a sent frame). With the
/// deadline in the frame there is nothing to guess: skipped periods only make the
/// prediction early, and an early prediction only makes the policy poll longer.
pub fn next_observation_due(frame: &ObservationFrame) -> Option<u64> {
    let period_ns = u64::from(frame.period_us) * 1000;
    (frame.deadline_ns != 0 && period_ns != 0).then(|| frame.deadline_ns + period_ns)
}

/// Why `policy-process serve` stopped with an error.
#[derive(Debug)]
pub enum PolicyServeError {
    /// Options out of range or contradicting each other.
    InvalidArguments(PolicyConfigError),
    /// The initial parameter blob could not be read.
    ReadPolicy(PathBuf, std::io::Error),
    /// The initial parameter blob was rejected (the validator's error).
    InvalidPolicy(PathBuf, Box<dyn std::error::Error + Send + Sync + 'static>),
    /// iceoryx2 set-up failed (including "a policy process already runs on this instance").
    Ipc(IpcError),
    /// No simulator appeared within the connect timeout.
    SimulatorNeverConnected {
        /// The timeout, seconds.
        timeout_s: f64,
    },
    /// Sending or receiving a frame failed.
    Transport(TransportError),
    /// The parameter thread could not be started.
    ParamsThread(std::io::Error),
    /// The parameter thread stopped before it had opened its ports.
    ParamsThreadStopped,
}

impl std::fmt::Display for PolicyServeError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::InvalidArguments(e) => write!(f, "invalid arguments: {e}"),
            Self::ReadPolicy(path, e) => {
                write!(f, "cannot read the policy {}: {e}", path.display())
            }
            Self::InvalidPolicy(path, e) => {
                write!(f, "the policy {} is invalid: {e}", path.display())
            }
            Self::Ipc(e) => e.fmt(f),
            Self::SimulatorNeverConnected { timeout_s } => write!(
                f,
                "no simulator appeared within {timeout_s} s (start `sim-process serve` with the same --instance)"
            ),
            Self::Transport(e) => write!(f, "shared-memory transport failed: {e}"),
            Self::ParamsThread(e) => write!(
                f,
                "shared-memory transport failed: cannot start the parameter thread: {e}"
            ),
            Self::ParamsThreadStopped => write!(
                f,
                "shared-memory transport failed: the parameter thread stopped during set-up"
            ),
        }
    }
}

impl std::error::Error for PolicyServeError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Self::InvalidArguments(e) => Some(e),
            Self::ReadPolicy(_, e) => Some(e),
            Self::InvalidPolicy(_, e) => Some(e.as_ref()),
            Self::Ipc(e) => Some(e),
            Self::SimulatorNeverConnected { .. } | Self::ParamsThreadStopped => None,
            Self::Transport(e) => Some(e),
            Self::ParamsThread(e) => Some(e),
        }
    }
}

impl From<IpcError> for PolicyServeError {
    fn from(e: IpcError) -> Self {
        Self::Ipc(e)
    }
}

impl PolicyServeError {
    /// Whether the error comes from bad input (exit code 2) rather than a runtime failure.
    pub fn is_bad_input(&self) -> bool {
        matches!(
            self,
            Self::InvalidArguments(_)
                | Self::ReadPolicy(..)
                | Self::InvalidPolicy(..)
                | Self::Ipc(IpcError::AlreadyRunning { .. })
        )
    }
}

/// A validated backend on its way to the control thread, and (after the swap) the old one on
/// its way back.
struct PendingSwap<B> {
    backend: B,
    hash: u64,
    swap_ns: u64,
    installed_ns: u64,
}

struct ParamExchange<B> {
    ready: SwapSlot<PendingSwap<B>>,
    installed: SwapSlot<PendingSwap<B>>,
    active_hash: AtomicU64,
    stop: AtomicBool,
}

/// What one [`PolicyLoop::poll`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PollOutcome {
    /// Answered an observation.
    Answered,
    /// Answered a rehearsal frame (without acting).
    Rehearsed,
    /// No observation arrived.
    Idle,
    /// The simulator sent its shutdown frame.
    Shutdown,
    /// The simulator vanished (its process died or it closed its ports).
    SimulatorGone,
}

/// Counters of a policy run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PolicyStats {
    /// Observations answered.
    pub answered: u64,
    /// Observations with non-finite values (answered with the safe command).
    pub rejected_nan_inputs: u64,
    /// Non-finite policy outputs (replaced by the safe command).
    pub nan_outputs: u64,
    /// Observations the backend refused to act on ([`PolicyBackend::act`] returned `Err`;
    /// answered with the safe command).
    pub refused_outputs: u64,
    /// Parameter swaps installed.
    pub swaps: u64,
    /// Of these, swaps adopted in place (episode state kept; the others started afresh).
    pub swaps_in_place: u64,
    /// Observations skipped because a newer one was already waiting.
    pub skipped_observations: u64,
    /// Sleeps between ticks (spin mode against a realtime simulator).
    pub sleeps: u64,
    /// Of these, sleeps that ended after the predicted observation time: the wake-up delay
    /// exceeded the spin window, and the observation waited for the policy.
    pub woke_after_due: u64,
    /// The longest wake-up delay (wake-up minus the planned wake-up), nanoseconds.
    pub max_wake_delay_ns: u64,
    /// `--wait event`: waits on the simulator's event, and those that ended by the timeout
    /// rather than by a notification.
    pub event_waits: u64,
    /// Of those, waits that ended by the timeout.
    pub event_timeouts: u64,
    /// Rehearsal frames answered (not counted in `answered`).
    pub rehearsals: u64,
    /// Checks whether the simulator is still alive, after `--silence-check-ms` without an
    /// observation (off the tick path: there is no loop then; it lists and cleans nodes,
    /// which allocates).
    pub silence_checks: u64,
    /// `--inject`: answers held back (delays and stalls), and answers dropped.
    pub injected_holds: u64,
    /// Answers dropped by `--inject` (never sent).
    pub injected_drops: u64,
}

/// Time before the predicted observation below which the policy does not warm up (after its
/// sleep or a rehearsal): a cold warm-up takes over ten microseconds (`policy_inference`'s
/// last table measures it), and an observation that arrives during it waits for it, so the
/// budget leaves a wide margin over that cost.
const WARM_BUDGET_NS: u64 = 50_000;

/// When the control thread last looked for an observation and found none, or was due to:
/// what each command's `poll_gap_ns` is measured from.
///
/// An empty poll is known to have looked no earlier than the clock read before it, so that
/// read is the one kept: a thread stopped in the middle of an empty receive reads the clock
/// only after it runs again, and that read would hide the stop. After a sleep the thread was
/// due to look at the planned wake-up, so a late wake-up counts as not looking. An answer
/// does not count as looking: an observation that arrived while an earlier one was being
/// answered shows that answer in its gap.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PollWatch {
    looked_ns: u64,
    last_read_ns: u64,
}

impl PollWatch {
    /// A watch whose thread last read the clock at `now_ns`.
    pub fn starting_at(now_ns: u64) -> Self {
        Self {
            looked_ns: now_ns,
            last_read_ns: now_ns,
        }
    }

    /// A poll found nothing, and the clock read after it says `now_ns`.
    #[inline]
    pub fn polled_empty(&mut self, now_ns: u64) {
        self.looked_ns = self.last_read_ns;
        self.last_read_ns = now_ns;
    }

    /// The thread slept and was due to look again at `planned_ns`.
    #[inline]
    pub fn slept_until(&mut self, planned_ns: u64) {
        self.looked_ns = planned_ns;
        self.last_read_ns = planned_ns;
    }

    /// The gap before a receipt at `receive_ns`, ns (saturating at `u32::MAX`, 4.3 s).
    #[inline]
    pub fn gap_ns(&self, receive_ns: u64) -> u32 {
        receive_ns
            .saturating_sub(self.looked_ns)
            .min(u64::from(u32::MAX)) as u32
    }
}

fn is_rehearsal(frame: &ObservationFrame) -> bool {
    frame.flags & observation_flags::REHEARSAL != 0
}

/// What a [`PolicyLoop`] is to the simulator, with the parts only the standby has.
#[expect(
    clippy::large_enum_variant,
    reason = "one per loop, held in place for the run: the size does not matter, a box would \
              only add an indirection on the answer path"
)]
enum Role {
    /// The instance's policy: acts on the newest observation, answers rehearsals.
    Primary,
    /// The hot standby ([`ServeRole::Standby`]).
    Standby {
        /// The standby's "answered" event: the simulator blocks on it when the policy is
        /// late, which is what lets the standby run on the simulator's core.
        answered: Notifier<Ipc>,
        /// The standby's last wake handed a tick over ([`HAND_OVER_EVENT_ID`]): say when
        /// each answer is out until the queue is empty.
        handed_over: bool,
    },
}

impl Role {
    /// The standby acts on every observation, in order, and leaves the rehearsals (which
    /// warm the policy's path) alone; the policy acts on the newest observation only.
    fn reads_every_observation(&self) -> bool {
        matches!(self, Role::Standby { .. })
    }
}

/// The policy's serve loop over a [`PolicyBackend`].
pub struct PolicyLoop<B: PolicyBackend> {
    node: Node<Ipc>,
    observation_service: ipc::ObservationService,
    observations: Subscriber<Ipc, ObservationFrame, ()>,
    commands: Publisher<Ipc, CommandFrame, ()>,
    next_command: Option<SampleMutUninit<Ipc, MaybeUninit<CommandFrame>, ()>>,
    listener: Option<Listener<Ipc>>,
    /// What the scheduler granted this thread (applied while the loop is created).
    realtime: RealtimeSetup,
    /// The instance's policy or its hot standby, with what only the standby has.
    role: Role,
    active: B,
    exchange: Arc<ParamExchange<B>>,
    params_thread: Option<JoinHandle<()>>,
    last_swap_ns: u64,
    swapped_since_last_command: bool,
    silence_check_ns: u64,
    last_activity_ns: u64,
    /// When the loop last looked for an observation (or received one): the silence clock
    /// runs only while the loop runs ([`UNCOUNTED_GAP`]).
    last_look_ns: u64,
    simulator_seen: bool,
    stats: PolicyStats,
    spin_window_ns: u64,
    poll_from_ns: u64,
    next_due_ns: u64,
    poll_watch: PollWatch,
    /// `--inject`: the faults of the policy's answers (empty: none).
    inject: InjectPlan,
    /// Whether this loop injects faults: the policy with a plan (the standby never does).
    injects: bool,
}

const EVENT_WAIT: Duration = Duration::from_millis(10);

/// A gap between two looks for an observation longer than this (twice the longest wait
/// between looks, [`EVENT_WAIT`]) is a stop of this thread, and does not count as the
/// simulator's silence. The project's VM host stops both vCPUs for about 100 ms every
/// couple of minutes: counted, such a stop ran the policy's and the standby's silence checks
/// (listing and cleaning nodes, tens of ms) just as the simulator came back, and its next
/// few ticks were misses (SIGSTOPs of all three processes longer than this reproduce it).
const UNCOUNTED_GAP: Duration = Duration::from_millis(20);

/// How often the parameter thread looks for a blob. Blobs are rare, and each wake-up is a
/// timer interrupt (a VM exit here) on a loop core (see `ipc::DeadNodeCleaner`'s poll): a
/// blob waits up to this long before validation starts.
const PARAMS_POLL: Duration = Duration::from_millis(50);

impl<B: PolicyBackend> PolicyLoop<B> {
    /// Creates the node and ports (refusing to start if another policy process is alive on
    /// the instance), starts the parameter thread, which validates blobs with `validate`, and
    /// applies `config.realtime` to the calling thread, which is to run the loop.
    pub fn new<V, E>(
        config: &PolicyLoopConfig,
        initial: B,
        validate: V,
    ) -> Result<Self, PolicyServeError>
    where
        V: FnMut(&[u8]) -> Result<B, E> + Send + 'static,
        E: std::error::Error + Send + Sync + 'static,
    {
        let instance = &config.instance;
        let (node_role, params_role, command_channel, wake_channel, params_channel) =
            match config.role {
                ServeRole::Primary => (
                    ipc::Role::Policy,
                    ipc::Role::PolicyParams,
                    Channel::Command,
                    Channel::ObservationReady,
                    Channel::Params,
                ),
                ServeRole::Standby => (
                    ipc::Role::Standby,
                    ipc::Role::StandbyParams,
                    Channel::StandbyCommand,
                    Channel::StandbyWake,
                    Channel::StandbyParams,
                ),
            };
        let node = ipc::create_node(node_role, instance)?;
        ipc::cleanup_dead_nodes(&node);
        ipc::ensure_sole(node_role, instance, &node)?;
        let observation_service = ipc::observation_service(&node, instance)?;
        let command_service = match config.role {
            ServeRole::Primary => ipc::command_service(&node, instance)?,
            ServeRole::Standby => ipc::standby_command_service(&node, instance)?,
        };
        let observations = observation_service
            .subscriber_builder()
            .create()
            .map_err(|e| ipc::port_error(instance, Channel::Observation, e))?;
        let wait = config.effective_wait();
        let role = match config.role {
            ServeRole::Primary => Role::Primary,
            ServeRole::Standby => Role::Standby {
                answered: ipc::event_service(&node, instance, Channel::StandbyAnswered)?
                    .notifier_builder()
                    .create()
                    .map_err(|e| ipc::port_error(instance, Channel::StandbyAnswered, e))?,
                handed_over: false,
            },
        };
        let exchange = Arc::new(ParamExchange {
            ready: SwapSlot::new(),
            installed: SwapSlot::new(),
            active_hash: AtomicU64::new(initial.param_hash()),
            stop: AtomicBool::new(false),
        });
        let params_thread = spawn_params_thread(
            instance.clone(),
            params_role,
            params_channel,
            exchange.clone(),
            config.archive_accepted.clone(),
            validate,
        )?;
        // After spawning the parameter thread, so that it keeps the default scheduling; and
        // before the ports the simulator waits for (the command publisher, and the standby's
        // wake listener), so that a connected peer is a pinned, locked one: a standby pinned
        // to the simulator's core only after the simulator's 300 ms of spinning calibration
        // was still setting up when handed tick 0.
        let realtime = realtime::apply(config.realtime);
        let listener = match wait {
            WaitMode::Spin => None,
            WaitMode::Event => Some(
                ipc::event_service(&node, instance, wake_channel)?
                    .listener_builder()
                    .create()
                    .map_err(|e| ipc::port_error(instance, wake_channel, e))?,
            ),
        };
        let commands = command_service
            .publisher_builder()
            .create()
            .map_err(|e| ipc::port_error(instance, command_channel, e))?;
        let mut policy = Self {
            node,
            observation_service,
            observations,
            commands,
            next_command: None,
            listener,
            role,
            active: initial,
            exchange,
            params_thread: Some(params_thread),
            last_swap_ns: 0,
            swapped_since_last_command: false,
            silence_check_ns: config.silence_check_ms.max(1) * 1_000_000,
            last_activity_ns: monotonic_ns(),
            last_look_ns: monotonic_ns(),
            simulator_seen: false,
            stats: PolicyStats::default(),
            spin_window_ns: match wait {
                WaitMode::Spin => config.spin_window_us * 1000,
                WaitMode::Event => 0,
            },
            poll_from_ns: 0,
            next_due_ns: 0,
            poll_watch: PollWatch::default(),
            inject: InjectPlan::parse(config.inject_seed, &config.inject)
                .map_err(|e| PolicyServeError::InvalidArguments(PolicyConfigError::Inject(e)))?,
            injects: false,
            realtime,
        };
        policy.injects = matches!(policy.role, Role::Primary) && !policy.inject.is_empty();
        policy.loan_ahead()?;
        // The first act of a run otherwise runs its code and touches its pages for the first
        // time with the first observation waiting (hundreds of microseconds, cold).
        policy.active.warm();
        policy.poll_watch = PollWatch::starting_at(monotonic_ns());
        Ok(policy)
    }

    /// What the scheduler granted the thread that created the loop.
    pub fn realtime_setup(&self) -> &RealtimeSetup {
        &self.realtime
    }

    /// Hash of the running parameters.
    pub fn active_hash(&self) -> u64 {
        self.active.param_hash()
    }

    /// Counters so far.
    pub fn stats(&self) -> PolicyStats {
        self.stats
    }

    /// Whether a simulator has been seen since the loop started.
    pub fn simulator_seen(&self) -> bool {
        self.simulator_seen
    }

    /// Installs validated parameters if any are waiting (between two ticks: one atomic swap
    /// and [`install_backend`]; allocation-free). The reported swap time covers
    /// `install_backend` (the in-place adoption or the `mem::swap`).
    fn install_pending(&mut self) {
        if let Some(mut pending) = self.exchange.ready.take() {
            let start = monotonic_ns();
            let kind = install_backend(&mut self.active, &mut pending.backend);
            let end = monotonic_ns();
            debug_assert_eq!(self.active.param_hash(), pending.hash);
            self.stats.swaps_in_place += u64::from(kind == SwapKind::InPlace);
            pending.swap_ns = end - start;
            pending.installed_ns = end;
            self.last_swap_ns = pending.swap_ns;
            self.swapped_since_last_command = true;
            self.stats.swaps += 1;
            self.exchange
                .active_hash
                .store(pending.hash, Ordering::Release);
            // The helper drops the old backend, so its memory is freed off this thread.
            let _ = self.exchange.installed.put(pending);
        }
    }

    /// Waits for the next observation (spinning once, or up to 10 ms on the event) and
    /// answers it.
    pub fn poll(&mut self) -> Result<PollOutcome, PolicyServeError> {
        if self.poll_from_ns > monotonic_ns() {
            sleep_until_ns(self.poll_from_ns);
            let delay = monotonic_ns().saturating_sub(self.poll_from_ns);
            self.stats.sleeps += 1;
            self.stats.max_wake_delay_ns = self.stats.max_wake_delay_ns.max(delay);
            self.stats.woke_after_due += u64::from(self.poll_from_ns + delay > self.next_due_ns);
            self.poll_watch.slept_until(self.poll_from_ns);
            // Sleep once per tick: polling resumes until the next answer plans the next one.
            self.poll_from_ns = 0;
            // A policy that woke (nearly) too late answers first.
            if monotonic_ns() + WARM_BUDGET_NS < self.next_due_ns {
                self.active.warm();
            }
            if let Some(sample) = self.next_command.as_mut() {
                // Touches the loaned command's shared-memory lines; overwritten at the send.
                sample.payload_mut().write(CommandFrame::safe(0, 0, 0));
            }
        }
        self.install_pending();
        let mut latest = None;
        let mut poll_gap_ns = 0;
        loop {
            match self.observations.receive() {
                Ok(Some(sample)) => {
                    let receive_ns = monotonic_ns();
                    let frame = *sample.payload();
                    // Rehearsals warm the policy's path; the standby is not on it.
                    if self.role.reads_every_observation() && is_rehearsal(&frame) {
                        continue;
                    }
                    match latest {
                        None => poll_gap_ns = self.poll_watch.gap_ns(receive_ns),
                        Some((frame, _)) if !is_rehearsal(&frame) => {
                            self.stats.skipped_observations += 1;
                        }
                        Some(_) => {}
                    }
                    latest = Some((frame, receive_ns));
                    // The standby acts on every observation, in order, so that its history
                    // is the whole stream when it has to answer; the policy acts on the
                    // newest only.
                    if self.role.reads_every_observation() {
                        break;
                    }
                }
                Ok(None) => break,
                Err(e) => {
                    return Err(PolicyServeError::Transport(TransportError::new(
                        "receive observation",
                        e,
                    )));
                }
            }
        }
        let Some((frame, receive_ns)) = latest else {
            return self.idle();
        };
        self.simulator_seen = true;
        self.last_activity_ns = receive_ns;
        self.last_look_ns = receive_ns;
        if frame.flags & observation_flags::SHUTDOWN != 0 {
            return Ok(PollOutcome::Shutdown);
        }
        if is_rehearsal(&frame) {
            return self.answer_rehearsal(&frame, receive_ns, poll_gap_ns);
        }
        if frame.flags & observation_flags::EPISODE_START != 0 {
            self.active.reset();
        }
        let mut flags = match &mut self.role {
            Role::Primary => 0,
            Role::Standby { handed_over, .. } => {
                *handed_over |= pending_hand_over(self.listener.as_ref())?;
                command_flags::STANDBY
            }
        };
        if self.swapped_since_last_command {
            flags |= command_flags::PARAMS_SWAPPED;
            self.swapped_since_last_command = false;
        }
        let mut velocities = SAFE_VELOCITIES;
        if !frame.is_finite() {
            flags |= command_flags::SAFE_COMMAND | command_flags::INPUT_REJECTED_NAN;
            self.stats.rejected_nan_inputs += 1;
        } else {
            match self.active.act(&frame, &mut velocities) {
                Err(_) => {
                    velocities = SAFE_VELOCITIES;
                    flags |= command_flags::SAFE_COMMAND | command_flags::BACKEND_REFUSED;
                    self.stats.refused_outputs += 1;
                }
                // Checked even when the backend says it acted.
                Ok(()) if !velocities.iter().all(|v| v.is_finite()) => {
                    velocities = SAFE_VELOCITIES;
                    flags |= command_flags::SAFE_COMMAND | command_flags::OUTPUT_NAN;
                    self.stats.nan_outputs += 1;
                }
                Ok(()) => {}
            }
        }
        if self.injects && self.inject_fault(&frame, receive_ns) {
            return Ok(PollOutcome::Answered);
        }
        self.send_command(CommandFrame {
            answers_sequence: frame.sequence,
            param_hash: self.active.param_hash(),
            receive_ns,
            send_ns: 0,
            velocities,
            last_swap_ns: self.last_swap_ns,
            flags,
            poll_gap_ns,
        })?;
        if let Role::Standby {
            answered,
            handed_over: true,
        } = &self.role
        {
            // A failed notify leaves the waiting simulator to its next look (200 us at most),
            // not an error here.
            let _ = answered.notify();
        }
        self.stats.answered += 1;
        self.plan_next_poll(&frame);
        Ok(PollOutcome::Answered)
    }

    /// An injected fault on this answer: held until its delay after the receive (a sleep: the
    /// injection is a test of the loop, and the hold is its point), or dropped (`true`: not
    /// sent, counted as answered). Out of line and cold: a run without `--inject` pays one
    /// predictable branch on the tick path, not this code's place in it.
    #[cold]
    #[inline(never)]
    fn inject_fault(&mut self, frame: &ObservationFrame, receive_ns: u64) -> bool {
        let fault = self.inject.policy_fault(frame.sequence);
        if fault.hold_ns > 0 {
            self.stats.injected_holds += 1;
            sleep_until_ns(receive_ns + fault.hold_ns);
        }
        if fault.drop {
            self.stats.injected_drops += 1;
            self.stats.answered += 1;
            self.plan_next_poll(frame);
        }
        fault.drop
    }

    /// Stamps `command` with the send time and sends it in the loaned sample, then loans the
    /// next one: with the command out, the loan stays out of the next observation's
    /// receive-to-send window.
    fn send_command(&mut self, mut command: CommandFrame) -> Result<(), PolicyServeError> {
        self.loan_ahead()?;
        let sample = self
            .next_command
            .take()
            .expect("loan_ahead leaves a loaned sample");
        command.send_ns = monotonic_ns();
        sample
            .write_payload(command)
            .send()
            .map_err(|e| PolicyServeError::Transport(TransportError::new("send command", e)))?;
        self.loan_ahead()
    }

    /// Answers a rehearsal frame through the same loaned-sample send as a real command, and
    /// nothing else: the network, the history and the plan of the next poll are untouched.
    fn answer_rehearsal(
        &mut self,
        frame: &ObservationFrame,
        receive_ns: u64,
        poll_gap_ns: u32,
    ) -> Result<PollOutcome, PolicyServeError> {
        self.send_command(CommandFrame {
            receive_ns,
            poll_gap_ns,
            ..CommandFrame::safe(
                frame.sequence,
                self.active.param_hash(),
                command_flags::REHEARSAL,
            )
        })?;
        self.stats.rehearsals += 1;
        // The network's data and code go back into cache after the answer, so that the
        // rehearsal's round trip is not delayed by it.
        if monotonic_ns() + WARM_BUDGET_NS < self.next_due_ns {
            self.active.warm();
        }
        Ok(PollOutcome::Rehearsed)
    }

    /// In spin mode with a wall-clock-paced simulator, the next observation is due one period
    /// after this one's deadline ([`next_observation_due`]): poll from `spin_window` before
    /// that.
    fn plan_next_poll(&mut self, frame: &ObservationFrame) {
        let Some(due) = next_observation_due(frame).filter(|_| self.spin_window_ns != 0) else {
            self.poll_from_ns = 0;
            return;
        };
        self.next_due_ns = due;
        let period_us = u64::from(frame.period_us);
        self.poll_from_ns = if spins_continuously(self.spin_window_ns / 1000, period_us) {
            0
        } else {
            self.next_due_ns - self.spin_window_ns
        };
    }

    fn loan_ahead(&mut self) -> Result<(), PolicyServeError> {
        if self.next_command.is_none() {
            self.next_command = Some(self.commands.loan_uninit().map_err(|e| {
                PolicyServeError::Transport(TransportError::new("loan command", e))
            })?);
        }
        Ok(())
    }

    fn idle(&mut self) -> Result<PollOutcome, PolicyServeError> {
        if let Some(listener) = &self.listener {
            // Any activation means "look again"; for the standby, the hand-over id also
            // means "say when the answer is out".
            let mut notified = false;
            let mut handed_over = false;
            let waited = listener.timed_wait(
                |activation| {
                    notified = true;
                    handed_over |= activation.id.as_value() == HAND_OVER_EVENT_ID;
                },
                EVENT_WAIT,
            );
            // A signal during the wait (SIGCONT after a stop, say) only ends it early.
            if let Err(e) = waited
                && e != ListenerWaitError::InterruptSignal
            {
                return Err(PolicyServeError::Transport(TransportError::new(
                    "wait for event",
                    e,
                )));
            }
            if let Role::Standby {
                handed_over: pending,
                ..
            } = &mut self.role
            {
                *pending = handed_over;
            }
            self.stats.event_waits += 1;
            self.stats.event_timeouts += u64::from(!notified);
        } else {
            core::hint::spin_loop();
        }
        let now = monotonic_ns();
        self.poll_watch.polled_empty(now);
        let gap = now.saturating_sub(self.last_look_ns);
        self.last_look_ns = now;
        if gap > UNCOUNTED_GAP.as_nanos() as u64 {
            // This thread did not run (its core was stopped): no time for the simulator to
            // have been silent in.
            self.last_activity_ns = self.last_activity_ns.saturating_add(gap).min(now);
        }
        if now.saturating_sub(self.last_activity_ns) < self.silence_check_ns {
            return Ok(PollOutcome::Idle);
        }
        // Silence: this is off the tick path (no observation is waiting to be answered).
        self.last_activity_ns = now;
        self.stats.silence_checks += 1;
        ipc::cleanup_dead_nodes(&self.node);
        let publishers = self
            .observation_service
            .dynamic_config()
            .number_of_publishers();
        if publishers > 0 {
            self.simulator_seen = true;
            Ok(PollOutcome::Idle)
        } else if self.simulator_seen {
            Ok(PollOutcome::SimulatorGone)
        } else {
            Ok(PollOutcome::Idle)
        }
    }
}

/// The standby, about to answer: whether a hand-over raised after its last wait returned is
/// still pending (the observation can be read before the wake that hands its tick over
/// is, when the standby's wait ended on a timeout or a signal as its core came back from
/// a stop). Without this look the answer would go out unannounced and the simulator,
/// blocked on "answered", would find it only when its wait slice ran out, which on a
/// halted vCPU takes milliseconds, past the deadline (without it every stop of both
/// cores cost a miss).
/// One non-blocking receive, on the standby's own path only.
fn pending_hand_over(listener: Option<&Listener<Ipc>>) -> Result<bool, PolicyServeError> {
    let Some(listener) = listener else {
        return Ok(false);
    };
    let mut handed_over = false;
    let tried = listener.try_wait(|activation| {
        handed_over |= activation.id.as_value() == HAND_OVER_EVENT_ID;
    });
    if let Err(e) = tried
        && e != ListenerWaitError::InterruptSignal
    {
        return Err(PolicyServeError::Transport(TransportError::new(
            "look for a hand-over",
            e,
        )));
    }
    Ok(handed_over)
}

impl<B: PolicyBackend> Drop for PolicyLoop<B> {
    fn drop(&mut self) {
        self.exchange.stop.store(true, Ordering::Release);
        if let Some(thread) = self.params_thread.take() {
            let _ = thread.join();
        }
    }
}

fn spawn_params_thread<B, V, E>(
    instance: InstanceName,
    role: ipc::Role,
    channel: Channel,
    exchange: Arc<ParamExchange<B>>,
    archive: Option<PathBuf>,
    mut validate: V,
) -> Result<JoinHandle<()>, PolicyServeError>
where
    B: PolicyBackend,
    V: FnMut(&[u8]) -> Result<B, E> + Send + 'static,
    E: std::error::Error + Send + Sync + 'static,
{
    // The thread opens its own node: iceoryx2's ipc ports are single-threaded by design.
    let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<(), IpcError>>();
    let handle = std::thread::Builder::new()
        .name("policy-params".into())
        .spawn(move || {
            let setup = (|| {
                let node = ipc::create_node(role, &instance)?;
                let service = ipc::params_service(&node, &instance, channel)?;
                let server = service
                    .server_builder()
                    .create()
                    .map_err(|e| ipc::port_error(&instance, channel, e))?;
                Ok((node, service, server))
            })();
            let (_node, _service, server) = match setup {
                Ok(ports) => {
                    let _ = ready_tx.send(Ok(()));
                    ports
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                    return;
                }
            };
            while !exchange.stop.load(Ordering::Acquire) {
                let request = match server.receive() {
                    Ok(Some(request)) => request,
                    Ok(None) => {
                        std::thread::sleep(PARAMS_POLL);
                        continue;
                    }
                    Err(e) => {
                        eprintln!("policy-process: parameter service failed: {e:?}");
                        std::thread::sleep(Duration::from_millis(100));
                        continue;
                    }
                };
                let received_ns = monotonic_ns();
                let archived = |hash: u64| match &archive {
                    Some(dir) => archive_blob(dir, hash, request.payload()),
                    None => Ok(()),
                };
                let verdict = match validate(request.payload()) {
                    Ok(backend) => match archived(backend.param_hash()) {
                        // A swap the recording could not hold would make the recording
                        // unreplayable past it: refused, with the reason, before it is live.
                        Err(e) => ParamVerdict::rejected(
                            exchange.active_hash.load(Ordering::Acquire),
                            &format!("cannot keep a copy of the blob for the recording: {e}"),
                        ),
                        Ok(()) => {
                            let hash = backend.param_hash();
                            let _ = exchange.ready.put(Box::new(PendingSwap {
                                backend,
                                hash,
                                swap_ns: 0,
                                installed_ns: 0,
                            }));
                            match wait_until_installed(&exchange) {
                                Some(done) => ParamVerdict::accepted(
                                    hash,
                                    done.swap_ns,
                                    done.installed_ns.saturating_sub(received_ns),
                                ),
                                None => ParamVerdict::rejected(
                                    exchange.active_hash.load(Ordering::Acquire),
                                    "the policy process is shutting down",
                                ),
                            }
                        }
                    },
                    Err(reason) => ParamVerdict::rejected(
                        exchange.active_hash.load(Ordering::Acquire),
                        &reason.to_string(),
                    ),
                };
                let answer = request
                    .loan_uninit()
                    .map(|r| r.write_payload(verdict).send());
                if !matches!(answer, Ok(Ok(()))) {
                    eprintln!("policy-process: could not answer a parameter request");
                }
            }
        })
        .map_err(PolicyServeError::ParamsThread)?;
    match ready_rx.recv() {
        Ok(Ok(())) => Ok(handle),
        Ok(Err(e)) => {
            let _ = handle.join();
            Err(e.into())
        }
        Err(_) => Err(PolicyServeError::ParamsThreadStopped),
    }
}

fn wait_until_installed<B>(exchange: &ParamExchange<B>) -> Option<Box<PendingSwap<B>>> {
    loop {
        if let Some(done) = exchange.installed.take() {
            return Some(done);
        }
        if exchange.stop.load(Ordering::Acquire) {
            return None;
        }
        std::thread::sleep(Duration::from_micros(100));
    }
}

/// How a policy run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PolicyExit {
    /// The simulator sent its shutdown frame.
    SimulatorShutdown,
    /// The simulator vanished without a shutdown frame.
    SimulatorGone,
    /// A stop signal arrived.
    Stopped,
}

/// `policy-process serve`: reads and validates the initial blob with `validate`, then answers
/// observations until the simulator shuts down or vanishes, or a stop signal arrives.
pub fn serve_policy<B, V, E>(
    config: &PolicyLoopConfig,
    mut validate: V,
) -> Result<(PolicyExit, PolicyStats, RealtimeSetup), PolicyServeError>
where
    B: PolicyBackend,
    V: FnMut(&[u8]) -> Result<B, E> + Send + 'static,
    E: std::error::Error + Send + Sync + 'static,
{
    shutdown::install_handlers();
    config
        .validate()
        .map_err(PolicyServeError::InvalidArguments)?;
    let blob = read_blob_file(&config.policy, MAX_PARAM_BLOB_BYTES)
        .map_err(|e| PolicyServeError::ReadPolicy(config.policy.clone(), e))?;
    let initial = validate(&blob)
        .map_err(|e| PolicyServeError::InvalidPolicy(config.policy.clone(), Box::new(e)))?;
    drop(blob);
    let mut policy = PolicyLoop::new(config, initial, validate)?;
    let setup = policy.realtime_setup().clone();
    for warning in &setup.warnings {
        eprintln!("policy-process: warning: {warning}");
    }
    eprintln!(
        "policy-process: {}instance {}, parameters {:016x}, waiting with {:?} ({setup})",
        match config.role {
            ServeRole::Primary => "",
            ServeRole::Standby => "hot standby, ",
        },
        config.instance,
        policy.active_hash(),
        config.effective_wait()
    );
    let give_up = monotonic_ns() + (config.connect_timeout_s.max(0.0) * 1e9) as u64;
    let exit = loop {
        if shutdown::requested() {
            shutdown::say_if_launcher_ended("policy-process");
            break PolicyExit::Stopped;
        }
        match policy.poll()? {
            PollOutcome::Answered | PollOutcome::Rehearsed => {}
            PollOutcome::Idle => {
                if !policy.simulator_seen() && monotonic_ns() > give_up {
                    return Err(PolicyServeError::SimulatorNeverConnected {
                        timeout_s: config.connect_timeout_s,
                    });
                }
            }
            PollOutcome::Shutdown => break PolicyExit::SimulatorShutdown,
            PollOutcome::SimulatorGone => break PolicyExit::SimulatorGone,
        }
    };
    let stats = policy.stats();
    eprintln!(
        "policy-process: {} ({} answered, {} stale observations skipped, {} NaN inputs rejected, {} NaN outputs replaced, {} refused actions replaced, {} parameter swaps, {} of them in place; {} sleeps between ticks, {} woke after the observation was due, longest wake-up delay {:.1} us; {} event waits, {} timed out; {} rehearsals answered)",
        match exit {
            PolicyExit::SimulatorShutdown => "simulator finished",
            PolicyExit::SimulatorGone => "simulator vanished; exiting",
            PolicyExit::Stopped => "stopped",
        },
        stats.answered,
        stats.skipped_observations,
        stats.rejected_nan_inputs,
        stats.nan_outputs,
        stats.refused_outputs,
        stats.swaps,
        stats.swaps_in_place,
        stats.sleeps,
        stats.woke_after_due,
        stats.max_wake_delay_ns as f64 / 1e3,
        stats.event_waits,
        stats.event_timeouts,
        stats.rehearsals
    );
    Ok((exit, stats, setup))
}

#[cfg(test)]
mod tests {
    use super::*;

    const P: u64 = 10_000_000;
    const T0: u64 = 1_000_000_000_000;

    #[test]
    fn the_poll_gap_runs_from_before_the_last_empty_poll_or_from_the_planned_wake_up() {
        let mut watch = PollWatch::starting_at(T0);
        watch.polled_empty(T0 + 100);
        watch.polled_empty(T0 + 200);
        // The empty poll that ended at T0 + 200 looked after T0 + 100.
        assert_eq!(watch.gap_ns(T0 + 300), 200);
        // Stopped inside an empty poll begun after T0 + 200: its clock read (T0 + 5 ms)
        // comes after the stop, which the gap still shows.
        watch.polled_empty(T0 + 5_000_000);
        assert_eq!(watch.gap_ns(T0 + 5_000_100), 5_000_100 - 200);
        // Slept until T0 + 8 ms, but received only at T0 + 12.8 ms: 4.8 ms not looking.
        watch.slept_until(T0 + 8_000_000);
        assert_eq!(watch.gap_ns(T0 + 12_800_000), 4_800_000);
        watch.polled_empty(T0 + 12_900_000);
        assert_eq!(watch.gap_ns(T0 + 13_000_000), 5_000_000);
        // A receipt before the planned wake-up (a clock read of another core) is no gap.
        assert_eq!(watch.gap_ns(T0 + 7_000_000), 0);
        // Saturates rather than wraps.
        assert_eq!(watch.gap_ns(T0 + 10_000_000_000), u32::MAX);
    }

    fn frame(deadline_ns: u64, send_ns: u64, period_us: u32) -> ObservationFrame {
        ObservationFrame {
            deadline_ns,
            send_ns,
            period_us,
            ..ObservationFrame::ZERO
        }
    }

    #[test]
    fn the_next_observation_is_due_a_period_after_this_ones_deadline_however_late_it_was_sent() {
        assert_eq!(
            next_observation_due(&frame(T0, T0 + 300, 10_000)),
            Some(T0 + P)
        );
        // Sent 6 ms late (the host stopped the simulator), twice in a row: the next one is
        // still due on the grid. (The earlier send-time predictor expected it 6 ms late
        // here, and the policy slept through it.)
        assert_eq!(
            next_observation_due(&frame(T0 + P, T0 + P + 6_000_000, 10_000)),
            Some(T0 + 2 * P)
        );
        assert_eq!(
            next_observation_due(&frame(T0 + 2 * P, T0 + 2 * P + 6_000_000, 10_000)),
            Some(T0 + 3 * P)
        );
    }

    #[test]
    fn without_a_deadline_or_a_period_nothing_is_predicted() {
        assert_eq!(next_observation_due(&frame(0, T0, 10_000)), None);
        assert_eq!(next_observation_due(&frame(T0, T0, 0)), None);
    }

    #[test]
    fn a_window_of_half_the_period_or_zero_means_polling_all_the_time() {
        assert!(spins_continuously(0, 10_000));
        assert!(spins_continuously(5_000, 10_000));
        assert!(spins_continuously(20_000, 10_000));
        assert!(!spins_continuously(DEFAULT_POLICY_SPIN_WINDOW_US, 10_000));
    }
}
