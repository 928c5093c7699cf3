//! Recording runs to MCAP, and reading them back (`--record RUN.mcap`, `rally replay`).
//! The channels are documented in docs/RECORDING.md.
//!
//! The control thread only pushes fixed-size records into a preallocated queue
//! ([`recorder::RecordTap`]); the recorder thread turns them into messages and writes the
//! file. The runtime records frames and clocks; a scene (table, arm links) comes from the
//! simulator's backend through [`recorder::SceneSource`], so the runtime links no physics.

pub mod reader;
pub mod recorder;
pub mod schemas;
pub mod view;
pub mod wire;

/// The MCAP profile of a Rally recording (the header's `profile`): a reader refuses a file
/// of another profile as not a Rally recording.
pub const PROFILE: &str = "rally";

/// The message encoding of the raw frame channels: [`wire`]'s layout.
pub const FRAME_ENCODING: &str = "rally.frame.v3";

/// The media type of the attached policy blob.
pub const POLICY_MEDIA_TYPE: &str = "application/x-safetensors";

/// Where a policy's `--archive-accepted DIR` keeps the blob of parameter hash `hash`: the
/// policy process writes it there before the swap, and the simulator's recorder reads it
/// from there once the commands show the hash.
pub fn archived_blob_path(dir: &std::path::Path, hash: u64) -> std::path::PathBuf {
    dir.join(format!("{hash:016x}.safetensors"))
}

/// The recording's topics.
pub mod topics {
    /// Raw observation frames, as sent (log time: the send stamp).
    pub const OBSERVATION_FRAME: &str = "/rally/frames/observation";
    /// Raw command frames, as the simulator read them (log time: when it read them).
    pub const COMMAND_FRAME: &str = "/rally/frames/command";
    /// Joint positions per observation (JSON).
    pub const JOINT_STATES: &str = "/rally/joint_states";
    /// Ball position per observation (JSON).
    pub const BALL: &str = "/rally/ball";
    /// Every command read, with its timing (JSON).
    pub const COMMAND: &str = "/rally/command";
    /// Every deadline miss with its cause (JSON).
    pub const MISS: &str = "/rally/miss";
    /// Every change of the active parameters (JSON).
    pub const PARAM_SWAP: &str = "/rally/param_swap";
    /// The run's configuration, once (JSON).
    pub const CONFIG: &str = "/rally/config";
    /// The run report, once at the end (JSON).
    pub const REPORT: &str = "/rally/report";
}
