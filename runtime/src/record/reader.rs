//! Reading a recording back (`rally replay`, the tests): a whole, well-formed Rally MCAP
//! file or a one-line reason it is not one. Truncated, corrupt and foreign files are told
//! apart in the message; each is bad input.

use std::path::{Path, PathBuf};

use enumset::EnumSet;
use serde_json::Value;
use shm_schemas::frames::{CommandFrame, ObservationFrame};

use crate::record::FRAME_ENCODING;
use crate::record::POLICY_MEDIA_TYPE;
use crate::record::PROFILE;
use crate::record::recorder::SWAP_ATTACHMENT_PREFIX;
use crate::record::topics;
use crate::record::wire::{decode_command, decode_observation};

/// The longest recording read (a soak of a day at the measured size per hour fits).
pub const MAX_RECORDING_BYTES: u64 = 64 << 30;

/// A recording, read whole.
#[derive(Debug, Clone)]
pub struct Recording {
    /// The run configuration (`/rally/config`).
    pub config: Value,
    /// The run report and the recorder's counts (`/rally/report`).
    pub report: Value,
    /// Every recorded observation, in order.
    pub observations: Vec<ObservationFrame>,
    /// Every command the simulator read, in the order it read them.
    pub commands: Vec<CommandFrame>,
    /// For each of [`Recording::commands`], whether it was its tick's answer in time (the
    /// command the world was stepped with): `/rally/command`'s `on_time`, written with
    /// each frame.
    pub commands_on_time: Vec<bool>,
    /// The policy blob the run started with: (name, bytes).
    pub policy_blob: Option<(String, Vec<u8>)>,
    /// The blobs swapped in during the run, by parameter hash (attachments named
    /// [`crate::record::recorder::swap_attachment_name`]).
    pub swapped_blobs: std::collections::BTreeMap<u64, Vec<u8>>,
    /// Messages per topic.
    pub message_counts: std::collections::BTreeMap<String, u64>,
}

/// One message of a recording, as [`Recording::open_visiting`] shows it.
#[derive(Debug, Clone, Copy)]
pub struct RecordedMessage<'a> {
    /// Its channel's topic.
    pub topic: &'a str,
    /// Its log time (CLOCK_MONOTONIC ns).
    pub log_time: u64,
    /// Its payload.
    pub data: &'a [u8],
}

/// Why a file is not a recording `rally replay` can use.
#[derive(Debug)]
pub enum ReadRecordingError {
    /// It could not be read.
    Io(PathBuf, std::io::Error),
    /// It is larger than [`MAX_RECORDING_BYTES`].
    TooLarge(PathBuf, u64),
    /// It does not start with the MCAP magic.
    NotMcap(PathBuf),
    /// It does not end with the MCAP footer and magic: the run did not finish writing it.
    Truncated(PathBuf),
    /// An MCAP file that fails to parse (bad record, chunk CRC, index).
    Corrupt(PathBuf, String),
    /// A well-formed MCAP file that is not a Rally recording.
    Foreign(PathBuf, String),
}

impl std::fmt::Display for ReadRecordingError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Io(path, e) => write!(f, "cannot read the recording {}: {e}", path.display()),
            Self::TooLarge(path, bytes) => write!(
                f,
                "the recording {} has {bytes} bytes, more than the {MAX_RECORDING_BYTES} read",
                path.display()
            ),
            Self::NotMcap(path) => write!(
                f,
                "{} is not an MCAP file (no MCAP magic at its start)",
                path.display()
            ),
            Self::Truncated(path) => write!(
                f,
                "the recording {} is truncated (no MCAP footer at its end: the run that wrote it did not finish)",
                path.display()
            ),
            Self::Corrupt(path, e) => write!(f, "the recording {} is corrupt: {e}", path.display()),
            Self::Foreign(path, e) => write!(f, "{} is not a Rally recording: {e}", path.display()),
        }
    }
}

impl std::error::Error for ReadRecordingError {}

impl Recording {
    /// Reads and checks `path`: MCAP magic at both ends, the Rally profile, every record and
    /// chunk (CRCs checked), every frame of the frame channels, the configuration and the
    /// report.
    pub fn open(path: &Path) -> Result<Recording, ReadRecordingError> {
        Self::open_visiting(path, &mut |_| Ok(()))
    }

    /// [`Recording::open`] that also shows `visit` every message, in the file's order (the
    /// order it was recorded in), e.g. the scene's (`rally view`). An `Err` of `visit`
    /// refuses the file as corrupt with its message.
    pub fn open_visiting(
        path: &Path,
        visit: &mut dyn FnMut(RecordedMessage<'_>) -> Result<(), String>,
    ) -> Result<Recording, ReadRecordingError> {
        let bytes = read_bounded(path)?;
        Self::parse(path, &bytes, visit)
    }

    fn parse(
        path: &Path,
        bytes: &[u8],
        visit: &mut dyn FnMut(RecordedMessage<'_>) -> Result<(), String>,
    ) -> Result<Recording, ReadRecordingError> {
        let owned = || path.to_path_buf();
        let corrupt = |e: mcap::McapError| ReadRecordingError::Corrupt(owned(), one_line(&e));
        if !bytes.starts_with(mcap::MAGIC) {
            return Err(ReadRecordingError::NotMcap(owned()));
        }
        if bytes.len() < 2 * mcap::MAGIC.len() || !bytes.ends_with(mcap::MAGIC) {
            return Err(ReadRecordingError::Truncated(owned()));
        }
        check_profile(path, bytes)?;
        let summary = mcap::Summary::read(bytes)
            .map_err(corrupt)?
            .ok_or_else(|| {
                ReadRecordingError::Corrupt(owned(), "it has no summary section".into())
            })?;
        let mut recording = Recording {
            config: Value::Null,
            report: Value::Null,
            observations: Vec::new(),
            commands: Vec::new(),
            commands_on_time: Vec::new(),
            policy_blob: None,
            swapped_blobs: Default::default(),
            message_counts: Default::default(),
        };
        let stream = mcap::MessageStream::new_with_options(
            bytes,
            EnumSet::only(mcap::read::Options::ValidateChunkCrcs),
        )
        .map_err(corrupt)?;
        for message in stream {
            let message = message.map_err(corrupt)?;
            let topic = message.channel.topic.as_str();
            visit(RecordedMessage {
                topic,
                log_time: message.log_time,
                data: &message.data,
            })
            .map_err(|e| ReadRecordingError::Corrupt(owned(), e))?;
            *recording
                .message_counts
                .entry(topic.to_string())
                .or_default() += 1;
            let frame_channel = |expected: &str| {
                if message.channel.message_encoding != FRAME_ENCODING {
                    Err(ReadRecordingError::Foreign(
                        owned(),
                        format!(
                            "its {expected} channel is encoded {:?}, not {FRAME_ENCODING:?}",
                            message.channel.message_encoding
                        ),
                    ))
                } else {
                    Ok(())
                }
            };
            match topic {
                topics::OBSERVATION_FRAME => {
                    frame_channel(topic)?;
                    let frame = decode_observation(&message.data).ok_or_else(|| {
                        ReadRecordingError::Corrupt(
                            owned(),
                            format!("an observation frame of {} bytes", message.data.len()),
                        )
                    })?;
                    recording.observations.push(frame);
                }
                topics::COMMAND_FRAME => {
                    frame_channel(topic)?;
                    let frame = decode_command(&message.data).ok_or_else(|| {
                        ReadRecordingError::Corrupt(
                            owned(),
                            format!("a command frame of {} bytes", message.data.len()),
                        )
                    })?;
                    recording.commands.push(frame);
                }
                topics::COMMAND => {
                    let value = json_message(path, topic, &message.data)?;
                    let on_time = value["on_time"].as_bool().ok_or_else(|| {
                        ReadRecordingError::Corrupt(
                            owned(),
                            format!("a {topic} message has no on_time"),
                        )
                    })?;
                    recording.commands_on_time.push(on_time);
                }
                topics::CONFIG => recording.config = json_message(path, topic, &message.data)?,
                topics::REPORT => recording.report = json_message(path, topic, &message.data)?,
                _ => {}
            }
        }
        if recording.config.is_null() {
            return Err(ReadRecordingError::Foreign(
                owned(),
                format!("it has no {} message", topics::CONFIG),
            ));
        }
        if recording.report.is_null() {
            return Err(ReadRecordingError::Truncated(owned()));
        }
        if recording.commands_on_time.len() != recording.commands.len() {
            return Err(ReadRecordingError::Corrupt(
                owned(),
                format!(
                    "it has {} command frames and {} {} messages",
                    recording.commands.len(),
                    recording.commands_on_time.len(),
                    topics::COMMAND
                ),
            ));
        }
        for index in &summary.attachment_indexes {
            let attachment = mcap::read::attachment(bytes, index).map_err(corrupt)?;
            if attachment.media_type != POLICY_MEDIA_TYPE {
                continue;
            }
            let swapped = attachment
                .name
                .strip_prefix(SWAP_ATTACHMENT_PREFIX)
                .and_then(|rest| rest.strip_suffix(".safetensors"))
                .map(|hex| u64::from_str_radix(hex, 16));
            match swapped {
                Some(Ok(hash)) => {
                    recording
                        .swapped_blobs
                        .insert(hash, attachment.data.into_owned());
                }
                Some(Err(_)) => {
                    return Err(ReadRecordingError::Corrupt(
                        owned(),
                        format!(
                            "its attachment {:?} does not name a parameter hash",
                            attachment.name
                        ),
                    ));
                }
                None => {
                    recording.policy_blob = Some((attachment.name, attachment.data.into_owned()))
                }
            }
        }
        Ok(recording)
    }

    /// The run's mode, as recorded (`realtime` or `lockstep`).
    pub fn mode(&self) -> &str {
        self.config["mode"].as_str().unwrap_or("")
    }

    /// Records the recorder dropped on a full queue.
    pub fn dropped(&self) -> u64 {
        self.report["dropped"].as_u64().unwrap_or(0)
    }
}

fn one_line(e: &dyn std::fmt::Display) -> String {
    e.to_string().replace('\n', " ")
}

fn read_bounded(path: &Path) -> Result<Vec<u8>, ReadRecordingError> {
    use std::io::Read;
    let io = |e| ReadRecordingError::Io(path.to_path_buf(), e);
    let metadata = std::fs::metadata(path).map_err(io)?;
    if !metadata.is_file() {
        return Err(ReadRecordingError::Io(
            path.to_path_buf(),
            std::io::Error::other("not a regular file"),
        ));
    }
    if metadata.len() > MAX_RECORDING_BYTES {
        return Err(ReadRecordingError::TooLarge(
            path.to_path_buf(),
            metadata.len(),
        ));
    }
    let mut bytes = Vec::with_capacity(metadata.len() as usize);
    std::fs::File::open(path)
        .and_then(|file| file.take(MAX_RECORDING_BYTES + 1).read_to_end(&mut bytes))
        .map_err(io)?;
    Ok(bytes)
}

fn check_profile(path: &Path, bytes: &[u8]) -> Result<(), ReadRecordingError> {
    let mut records = mcap::read::LinearReader::new(bytes)
        .map_err(|e| ReadRecordingError::Corrupt(path.to_path_buf(), one_line(&e)))?;
    match records.next() {
        Some(Ok(mcap::records::Record::Header(header))) if header.profile == PROFILE => Ok(()),
        Some(Ok(mcap::records::Record::Header(header))) => Err(ReadRecordingError::Foreign(
            path.to_path_buf(),
            format!("its MCAP profile is {:?}, not {PROFILE:?}", header.profile),
        )),
        Some(Ok(_)) | None => Err(ReadRecordingError::Corrupt(
            path.to_path_buf(),
            "its first record is not a header".into(),
        )),
        Some(Err(e)) => Err(ReadRecordingError::Corrupt(
            path.to_path_buf(),
            one_line(&e),
        )),
    }
}

fn json_message(path: &Path, topic: &str, data: &[u8]) -> Result<Value, ReadRecordingError> {
    serde_json::from_slice(data).map_err(|e| {
        ReadRecordingError::Corrupt(
            path.to_path_buf(),
            format!("its {topic} message is not JSON: {e}"),
        )
    })
}
