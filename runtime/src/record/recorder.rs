//! The recorder: the simulator's control thread pushes fixed-size [`LoopRecord`]s into a
//! bounded, preallocated, wait-free single-producer queue ([`RecordTap`]); a recorder thread
//! of normal priority drains it and writes the MCAP file. A full queue drops the record and
//! counts it: recording never delays a tick, never allocates on the control thread, never
//! takes a lock there and makes no syscall there.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use serde_json::{Value, json};
use shm_schemas::frames::{CommandFrame, ObservationFrame, command_flags};
use shm_schemas::robot::JOINT_NAMES;

use crate::accounting::misses::{MISSES_AWAITING, MissedPublish, classify_late_answer};
use crate::accounting::report::hex_hash;
use crate::record::PROFILE;
use crate::record::schemas;
use crate::record::topics;
use crate::record::wire::{encode_command, encode_observation};

/// Records the queue holds: at about three records a tick, some 50 s of the 100 Hz loop
/// (2.4 MiB, allocated when the run starts). The recorder thread drains it every few
/// milliseconds, so only a recorder stopped for most of a minute loses records.
pub const QUEUE_CAPACITY: usize = 16_384;

/// The MCAP chunk size, bytes before compression: each finished chunk is one compression
/// and one write of the file. Small, so that neither holds the core long (see
/// [`Recorder::start`]).
const CHUNK_BYTES: u64 = 64 * 1024;

/// How long the recorder thread sleeps when it found the queue empty.
const DRAIN_PAUSE: Duration = Duration::from_millis(5);

/// One thing the control thread saw, as it saw it: `Copy`, fixed size, heap-free.
#[derive(Debug, Clone, Copy)]
pub enum LoopRecord {
    /// A tick's observation, as it went out (its send stamp written).
    Observation(ObservationFrame),
    /// A command the simulator read: the tick's answer in time (`on_time`), or a late one.
    Command {
        /// The frame as received.
        frame: CommandFrame,
        /// When the simulator read it.
        received_ns: u64,
        /// Whether it was the tick's answer, in time.
        on_time: bool,
    },
    /// A tick that got the safe command (the policy's late answer, if one comes, is a
    /// `Command` with `on_time` false, which gives the miss its cause).
    Miss {
        /// The tick.
        tick: u64,
        /// Its observation's send stamp.
        published_ns: u64,
        /// How long that send took.
        send_took_ns: u64,
        /// The command deadline it missed.
        deadline_ns: u64,
        /// How late the simulator woke for it.
        lateness_ns: u64,
        /// Whether `--inject` put a fault on the tick.
        injected: bool,
    },
    /// The active parameter hash changed in an answered command.
    Swap {
        /// The tick of that command.
        tick: u64,
        /// The hash before.
        previous_hash: u64,
        /// The new hash.
        hash: u64,
        /// The control thread's swap time the command reported.
        swap_ns: u64,
    },
}

/// The control thread's end of the queue: [`RecordTap::push`] never blocks, allocates or
/// calls the kernel.
pub struct RecordTap {
    producer: rtrb::Producer<LoopRecord>,
    pushed: u64,
    dropped: u64,
}

impl RecordTap {
    /// Queues `record`, or drops and counts it if the queue is full.
    #[inline]
    pub fn push(&mut self, record: LoopRecord) {
        match self.producer.push(record) {
            Ok(()) => self.pushed += 1,
            Err(_) => self.dropped += 1,
        }
    }

    /// Queues `record`, waiting (yielding the core) while the queue is full, for at most
    /// `patience`: for lockstep runs, which have no deadline, so that the recording is whole
    /// however fast the loop goes. A recorder that frees no slot in that time (stopped or
    /// dead) has the record dropped and counted, so the run never hangs on it.
    pub fn push_patiently(&mut self, record: LoopRecord, patience: Duration) {
        let mut record = record;
        let mut waiting_since = None;
        loop {
            match self.producer.push(record) {
                Ok(()) => {
                    self.pushed += 1;
                    return;
                }
                Err(rtrb::PushError::Full(back)) => {
                    let since = *waiting_since.get_or_insert_with(std::time::Instant::now);
                    if since.elapsed() >= patience {
                        self.dropped += 1;
                        return;
                    }
                    record = back;
                    std::thread::yield_now();
                }
            }
        }
    }

    /// Records dropped because the queue was full.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }
}

/// A channel a [`SceneSource`] adds to the recording.
#[derive(Debug, Clone)]
pub struct SceneChannel {
    /// Its topic.
    pub topic: String,
    /// Its schema's name (e.g. `foxglove.SceneUpdate`, which Foxglove's 3-D panel draws).
    pub schema_name: String,
    /// Its JSON schema.
    pub schema: String,
}

/// What the world adds to a recording, for a viewer: computed on the recorder thread from
/// each recorded observation, so the runtime records a scene without knowing physics (the
/// simulator's backend, which does, provides it: `SimBackend::recording_scene`).
pub trait SceneSource: Send {
    /// The channels it writes (called once, before the first message).
    fn channels(&self) -> Vec<SceneChannel>;
    /// The messages for one observation: (index into [`SceneSource::channels`], JSON).
    fn messages(&mut self, frame: &ObservationFrame, out: &mut Vec<(usize, Vec<u8>)>);
}

/// Why a recording could not be made.
#[derive(Debug)]
pub enum RecordError {
    /// The file could not be created.
    Create(PathBuf, std::io::Error),
    /// The MCAP writer failed.
    Write(PathBuf, mcap::McapError),
    /// The recorder thread could not be started.
    Spawn(std::io::Error),
    /// The recorder thread panicked.
    Panicked,
}

impl std::fmt::Display for RecordError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Create(path, e) => {
                write!(f, "cannot create the recording {}: {e}", path.display())
            }
            Self::Write(path, e) => write!(f, "cannot write the recording {}: {e}", path.display()),
            Self::Spawn(e) => write!(f, "the recorder thread failed: {e}"),
            Self::Panicked => write!(f, "the recorder thread failed: it panicked"),
        }
    }
}

impl std::error::Error for RecordError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Self::Create(_, e) | Self::Spawn(e) => Some(e),
            Self::Write(_, e) => Some(e),
            Self::Panicked => None,
        }
    }
}

/// What a finished recording holds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RecordingSummary {
    /// Records the control thread queued.
    pub recorded: u64,
    /// Records dropped on a full queue.
    pub dropped: u64,
    /// MCAP messages written.
    pub messages: u64,
}

/// What the run gives the recording before its first tick.
pub struct RecordingSetup {
    /// The run configuration (the `/rally/config` message).
    pub config: Value,
    /// The policy blob the run started with, attached so that `rally replay` needs no other
    /// file: (file name, bytes).
    pub policy_blob: Option<(String, Vec<u8>)>,
    /// The world's scene channels.
    pub scene: Option<Box<dyn SceneSource>>,
    /// Where the policy keeps the blobs it accepted (`--archive-accepted`): each swap's blob
    /// is attached from there ([`swap_attachment_name`]) when the commands first show it.
    pub swapped_blobs: Option<PathBuf>,
    /// The core to run the recorder thread on (the simulator's: see [`Recorder::start`]).
    pub core: Option<usize>,
}

/// The recorder thread and its file.
pub struct Recorder {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<Result<McapState, RecordError>>>,
}

type McapWriter = mcap::Writer<BufWriter<File>>;

impl Recorder {
    /// Creates `path` and its channels, writes the configuration and the policy blob, and
    /// starts the recorder thread (normal scheduling: call it before the control thread
    /// pins itself) on `setup.core`, the simulator's: that core sleeps most of each period
    /// and spins a window before its deadline that absorbs a late wake-up, whereas the
    /// policy's wake-up, on this kernel that does not preempt a task in a system call, came
    /// milliseconds late behind a chunk's write (docs/decisions/0008-recorder.md). Returns
    /// the recorder and the control thread's tap.
    pub fn start(path: &Path, setup: RecordingSetup) -> Result<(Recorder, RecordTap), RecordError> {
        let core = setup.core;
        let state = McapState::create(path, setup)?;
        let (producer, mut consumer) = rtrb::RingBuffer::<LoopRecord>::new(QUEUE_CAPACITY);
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let stop = stop.clone();
            std::thread::Builder::new()
                .name("rally-recorder".into())
                .spawn(move || {
                    pin_to(core);
                    let mut state = state;
                    loop {
                        // Read before draining: once set, the control thread pushes nothing more,
                        // so an empty queue after it is the end.
                        let stopping = stop.load(Ordering::Acquire);
                        let mut drained = false;
                        while let Ok(record) = consumer.pop() {
                            state.write(&record)?;
                            drained = true;
                        }
                        if stopping {
                            return Ok(state);
                        }
                        if !drained {
                            std::thread::sleep(DRAIN_PAUSE);
                        }
                    }
                })
                .map_err(RecordError::Spawn)?
        };
        Ok((
            Recorder {
                stop,
                thread: Some(thread),
            },
            RecordTap {
                producer,
                pushed: 0,
                dropped: 0,
            },
        ))
    }

    /// Drains the queue, writes the misses still waiting for a cause, the report and the
    /// recorder's counts, and closes the file.
    pub fn finish(
        mut self,
        tap: RecordTap,
        report: Value,
    ) -> Result<RecordingSummary, RecordError> {
        self.stop.store(true, Ordering::Release);
        let thread = self.thread.take().expect("finish is called once");
        let state = thread.join().map_err(|_| RecordError::Panicked)??;
        state.finish(report, tap.pushed, tap.dropped)
    }
}

/// Runs the calling thread on `core`, if given and available (a refusal leaves it where the
/// scheduler puts it: recording still works, only off the planned core).
fn pin_to(core: Option<usize>) {
    if let Some(core) = core
        && let Some(id) = core_affinity::get_core_ids()
            .unwrap_or_default()
            .into_iter()
            .find(|id| id.id == core)
    {
        core_affinity::set_for_current(id);
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Release);
    }
}

/// A miss waiting for its late answer, which gives it its cause.
#[derive(Debug, Clone, Copy)]
struct PendingMiss {
    injected: bool,
    tick: u64,
    publish: MissedPublish,
    lateness_ns: u64,
}

/// The recorder thread's side: the writer, its channels, and what it needs to turn records
/// into messages.
struct McapState {
    path: PathBuf,
    writer: McapWriter,
    channels: Channels,
    sequence: u32,
    messages: u64,
    /// The latest observations' send stamps, by `tick % len` (a command's end to end).
    sent_ns: [(u64, u64); 64],
    /// The misses still waiting for their answers, at `tick % MISSES_AWAITING`: the slots
    /// `MissLog` keeps, so that a miss gets the cause the report gives it.
    pending: [Option<PendingMiss>; MISSES_AWAITING],
    scene: Option<Box<dyn SceneSource>>,
    scene_channels: Vec<u16>,
    scene_out: Vec<(usize, Vec<u8>)>,
    swapped_blobs: Option<PathBuf>,
    /// The swapped-in blobs attached so far, by hash.
    attached: std::collections::BTreeSet<u64>,
}

/// The attachment name of the swapped-in blob of parameter hash `hash`.
pub fn swap_attachment_name(hash: u64) -> String {
    format!("{SWAP_ATTACHMENT_PREFIX}{hash:016x}.safetensors")
}

/// The prefix of [`swap_attachment_name`].
pub const SWAP_ATTACHMENT_PREFIX: &str = "params/";

struct Channels {
    observation: u16,
    command_frame: u16,
    joint_states: u16,
    ball: u16,
    command: u16,
    miss: u16,
    swap: u16,
    config: u16,
    report: u16,
}

fn json_channel(
    writer: &mut McapWriter,
    topic: &str,
    name: &str,
    schema: &str,
) -> mcap::McapResult<u16> {
    let schema_id = writer.add_schema(name, "jsonschema", schema.as_bytes())?;
    writer.add_channel(schema_id, topic, "json", &BTreeMap::new())
}

fn frame_channel(
    writer: &mut McapWriter,
    topic: &str,
    frame: &str,
    bytes: usize,
) -> mcap::McapResult<u16> {
    let metadata = BTreeMap::from([
        ("frame".to_string(), frame.to_string()),
        ("bytes".to_string(), bytes.to_string()),
        (
            "schema_version".to_string(),
            shm_schemas::frames::SCHEMA_VERSION.to_string(),
        ),
        (
            "layout".to_string(),
            "every field of the #[repr(C)] frame little-endian in declaration order, no padding (docs/RECORDING.md)".to_string(),
        ),
    ]);
    writer.add_channel(0, topic, crate::record::FRAME_ENCODING, &metadata)
}

fn timestamp(ns: u64) -> Value {
    json!({"sec": ns / 1_000_000_000, "nsec": ns % 1_000_000_000})
}

impl McapState {
    fn create(path: &Path, setup: RecordingSetup) -> Result<Self, RecordError> {
        let fail = |e| RecordError::Write(path.to_path_buf(), e);
        let file = File::create(path).map_err(|e| RecordError::Create(path.to_path_buf(), e))?;
        let mut writer = mcap::WriteOptions::new()
            .profile(PROFILE)
            .library(concat!("rally-runtime ", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Zstd))
            .chunk_size(Some(CHUNK_BYTES))
            .create(BufWriter::new(file))
            .map_err(fail)?;
        let channels = Channels {
            observation: frame_channel(
                &mut writer,
                topics::OBSERVATION_FRAME,
                "ObservationFrame",
                crate::record::wire::OBSERVATION_BYTES,
            )
            .map_err(fail)?,
            command_frame: frame_channel(
                &mut writer,
                topics::COMMAND_FRAME,
                "CommandFrame",
                crate::record::wire::COMMAND_BYTES,
            )
            .map_err(fail)?,
            joint_states: json_channel(
                &mut writer,
                topics::JOINT_STATES,
                "rally.JointStates",
                schemas::JOINT_STATES,
            )
            .map_err(fail)?,
            ball: json_channel(&mut writer, topics::BALL, "rally.BallState", schemas::BALL)
                .map_err(fail)?,
            command: json_channel(
                &mut writer,
                topics::COMMAND,
                "rally.Command",
                schemas::COMMAND,
            )
            .map_err(fail)?,
            miss: json_channel(&mut writer, topics::MISS, "rally.Miss", schemas::MISS)
                .map_err(fail)?,
            swap: json_channel(
                &mut writer,
                topics::PARAM_SWAP,
                "rally.ParamSwap",
                schemas::PARAM_SWAP,
            )
            .map_err(fail)?,
            config: json_channel(
                &mut writer,
                topics::CONFIG,
                "rally.RunConfig",
                schemas::CONFIG,
            )
            .map_err(fail)?,
            report: json_channel(
                &mut writer,
                topics::REPORT,
                "rally.RunReport",
                schemas::REPORT,
            )
            .map_err(fail)?,
        };
        let mut scene_channels = Vec::new();
        if let Some(scene) = &setup.scene {
            for channel in scene.channels() {
                scene_channels.push(
                    json_channel(
                        &mut writer,
                        &channel.topic,
                        &channel.schema_name,
                        &channel.schema,
                    )
                    .map_err(fail)?,
                );
            }
        }
        let now = crate::plumbing::clock::monotonic_ns();
        if let Some((name, data)) = &setup.policy_blob {
            writer
                .attach(&mcap::Attachment {
                    log_time: now,
                    create_time: now,
                    name: name.clone(),
                    media_type: crate::record::POLICY_MEDIA_TYPE.into(),
                    data: std::borrow::Cow::Borrowed(data),
                })
                .map_err(fail)?;
        }
        let mut state = Self {
            path: path.to_path_buf(),
            writer,
            channels,
            sequence: 0,
            messages: 0,
            sent_ns: [(u64::MAX, 0); 64],
            pending: [None; MISSES_AWAITING],
            scene: setup.scene,
            scene_channels,
            scene_out: Vec::new(),
            swapped_blobs: setup.swapped_blobs,
            attached: Default::default(),
        };
        let config = state.channels.config;
        state.json(config, now, &setup.config)?;
        Ok(state)
    }

    fn message(&mut self, channel_id: u16, log_time: u64, data: &[u8]) -> Result<(), RecordError> {
        self.sequence = self.sequence.wrapping_add(1);
        self.messages += 1;
        self.writer
            .write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id,
                    sequence: self.sequence,
                    log_time,
                    publish_time: log_time,
                },
                data,
            )
            .map_err(|e| RecordError::Write(self.path.clone(), e))
    }

    fn json(&mut self, channel_id: u16, log_time: u64, value: &Value) -> Result<(), RecordError> {
        let bytes = serde_json::to_vec(value).expect("a JSON value serializes");
        self.message(channel_id, log_time, &bytes)
    }

    fn write(&mut self, record: &LoopRecord) -> Result<(), RecordError> {
        match *record {
            LoopRecord::Observation(frame) => self.observation(&frame),
            LoopRecord::Command {
                frame,
                received_ns,
                on_time,
            } => self.command(&frame, received_ns, on_time),
            LoopRecord::Miss {
                tick,
                published_ns,
                send_took_ns,
                deadline_ns,
                lateness_ns,
                injected,
            } => {
                let slot = (tick % MISSES_AWAITING as u64) as usize;
                // As `MissLog`: a later miss in the same slot ends the wait of the earlier
                // one, which was never answered.
                let unanswered = self.pending[slot].replace(PendingMiss {
                    injected,
                    tick,
                    publish: MissedPublish {
                        published_ns,
                        send_took_ns,
                        deadline_ns,
                    },
                    lateness_ns,
                });
                match unanswered {
                    Some(miss) => self.miss(&miss, None),
                    None => Ok(()),
                }
            }
            LoopRecord::Swap {
                tick,
                previous_hash,
                hash,
                swap_ns,
            } => {
                let at = self.sent_of(tick).unwrap_or(0);
                let attachment = self.attach_swapped(hash, at)?;
                let value = json!({
                    "timestamp": timestamp(at),
                    "tick": tick,
                    "previous_hash": hex_hash(previous_hash),
                    "hash": hex_hash(hash),
                    "accepted": true,
                    "swap_ns": swap_ns,
                    "attachment": attachment,
                });
                self.json(self.channels.swap, at, &value)
            }
        }
    }

    /// Attaches the blob of `hash` from the policy's archive, once per hash; its name, or
    /// None when the run keeps no archive or the archive has no such blob (the swap is
    /// recorded all the same, and `rally replay` says which blob it lacks).
    fn attach_swapped(&mut self, hash: u64, at: u64) -> Result<Option<String>, RecordError> {
        let Some(dir) = &self.swapped_blobs else {
            return Ok(None);
        };
        let name = swap_attachment_name(hash);
        if self.attached.contains(&hash) {
            return Ok(Some(name));
        }
        let path = crate::record::archived_blob_path(dir, hash);
        let Ok(data) = std::fs::read(&path) else {
            return Ok(None);
        };
        self.writer
            .attach(&mcap::Attachment {
                log_time: at,
                create_time: at,
                name: name.clone(),
                media_type: crate::record::POLICY_MEDIA_TYPE.into(),
                data: std::borrow::Cow::Owned(data),
            })
            .map_err(|e| RecordError::Write(self.path.clone(), e))?;
        self.attached.insert(hash);
        Ok(Some(name))
    }

    fn sent_of(&self, tick: u64) -> Option<u64> {
        let (at_tick, sent) = self.sent_ns[(tick % self.sent_ns.len() as u64) as usize];
        (at_tick == tick).then_some(sent)
    }

    fn observation(&mut self, frame: &ObservationFrame) -> Result<(), RecordError> {
        let at = frame.send_ns;
        self.sent_ns[(frame.sequence % self.sent_ns.len() as u64) as usize] = (frame.sequence, at);
        self.message(self.channels.observation, at, &encode_observation(frame))?;
        let joints = json!({
            "timestamp": timestamp(at),
            "tick": frame.sequence,
            "episode": frame.episode,
            "sim_time_s": frame.sim_time_s,
            "name": JOINT_NAMES,
            "position": frame.joints,
        });
        self.json(self.channels.joint_states, at, &joints)?;
        let ball = json!({
            "timestamp": timestamp(at),
            "tick": frame.sequence,
            "episode": frame.episode,
            "position": {"x": frame.ball[0], "y": frame.ball[1], "z": frame.ball[2]},
        });
        self.json(self.channels.ball, at, &ball)?;
        if let Some(scene) = self.scene.as_mut() {
            self.scene_out.clear();
            scene.messages(frame, &mut self.scene_out);
            let out = std::mem::take(&mut self.scene_out);
            for (index, bytes) in &out {
                if let Some(&channel) = self.scene_channels.get(*index) {
                    self.message(channel, at, bytes)?;
                }
            }
            self.scene_out = out;
        }
        Ok(())
    }

    fn command(
        &mut self,
        frame: &CommandFrame,
        received_ns: u64,
        on_time: bool,
    ) -> Result<(), RecordError> {
        self.message(
            self.channels.command_frame,
            received_ns,
            &encode_command(frame),
        )?;
        let sent = self.sent_of(frame.answers_sequence);
        let standby = frame.flags & command_flags::STANDBY != 0;
        let value = json!({
            "timestamp": timestamp(received_ns),
            "tick": frame.answers_sequence,
            "on_time": on_time,
            "standby": standby,
            "param_hash": hex_hash(frame.param_hash),
            "flags": frame.flags,
            "velocity": frame.velocities,
            "observation_sent_ns": sent,
            "policy_received_ns": frame.receive_ns,
            "policy_sent_ns": frame.send_ns,
            "simulator_received_ns": received_ns,
            "end_to_end_us": sent.map(|sent| received_ns.saturating_sub(sent) as f64 / 1e3),
            "inference_us": frame.send_ns.saturating_sub(frame.receive_ns) as f64 / 1e3,
        });
        self.json(self.channels.command, received_ns, &value)?;
        let slot = &mut self.pending[(frame.answers_sequence % MISSES_AWAITING as u64) as usize];
        if !on_time
            && !standby
            && let Some(miss) = slot.take_if(|miss| miss.tick == frame.answers_sequence)
        {
            self.miss(&miss, Some(frame))?;
        }
        Ok(())
    }

    fn miss(
        &mut self,
        miss: &PendingMiss,
        answer: Option<&CommandFrame>,
    ) -> Result<(), RecordError> {
        let cause = answer.map_or(crate::accounting::misses::MissCause::NoAnswer, |command| {
            classify_late_answer(&miss.publish, command)
        });
        let at = miss.publish.published_ns;
        let value = json!({
            "timestamp": timestamp(at),
            "tick": miss.tick,
            "cause": cause.key(),
            "tick_lateness_ns": miss.lateness_ns,
            "send_took_ns": miss.publish.send_took_ns,
            "deadline_ns": miss.publish.deadline_ns,
            "sent_after_deadline_ns": answer.map(|c| c.send_ns as i64 - miss.publish.deadline_ns as i64),
            "poll_gap_ns": answer.map(|c| c.poll_gap_ns),
            "injected": miss.injected,
        });
        self.json(self.channels.miss, at, &value)
    }

    fn finish(
        mut self,
        report: Value,
        recorded: u64,
        dropped: u64,
    ) -> Result<RecordingSummary, RecordError> {
        let mut unanswered: Vec<PendingMiss> =
            self.pending.iter_mut().filter_map(Option::take).collect();
        unanswered.sort_by_key(|miss| miss.tick);
        for miss in unanswered {
            self.miss(&miss, None)?;
        }
        let now = crate::plumbing::clock::monotonic_ns();
        let value = json!({"report": report, "recorded": recorded, "dropped": dropped});
        self.json(self.channels.report, now, &value)?;
        self.writer
            .finish()
            .map_err(|e| RecordError::Write(self.path.clone(), e))?;
        Ok(RecordingSummary {
            recorded,
            dropped,
            messages: self.messages,
        })
    }
}
