//! The frames the simulator and the policy exchange through iceoryx2 shared memory.
//!
//! Every frame is `#[repr(C)]`, `Copy` and heap-free, so it can be written straight into a
//! loaned shared-memory sample. Timestamps are `CLOCK_MONOTONIC` nanoseconds: that clock is
//! system-wide, so a timestamp taken in one process can be subtracted from one taken in another.
//!
//! The schema version is part of every service name: a process built against another layout
//! opens a different service instead of misreading this one.
//!
//! Data flow of one 100 Hz tick: the simulator publishes an [`ObservationFrame`] (sequence `k`),
//! the policy answers with a [`CommandFrame`] whose `answers_sequence` is `k`. Parameter blobs
//! travel on their own request-response service as a byte slice; the policy answers each with
//! a [`ParamVerdict`].

use core::fmt;
use rally_contract::Observation;

use iceoryx2::prelude::ZeroCopySend;

/// Version of the frame layouts below. Bump on any layout or meaning change.
pub const SCHEMA_VERSION: u32 = 3;

/// Joints carried by the frames (equals `robot::JOINT_COUNT`, asserted below; spelled out
/// here so that the frame layout is visibly fixed in this file).
pub const FRAME_JOINT_COUNT: usize = 8;

/// Largest parameter blob the parameter service accepts: the contract's limit.
pub use rally_contract::MAX_PARAM_BLOB_BYTES;

/// The documented safe command: zero velocity on every joint, i.e. hold the current position.
/// The simulator applies it when a command is missing or late; the policy sends it when it
/// cannot produce a trustworthy command.
pub const SAFE_VELOCITIES: [f64; FRAME_JOINT_COUNT] = [0.0; FRAME_JOINT_COUNT];

/// Bits of [`ObservationFrame::flags`].
pub mod observation_flags {
    /// First observation of an episode: the policy resets its history before acting.
    pub const EPISODE_START: u32 = 1 << 0;
    /// The simulator is finishing: no answer is expected and the policy exits.
    pub const SHUTDOWN: u32 = 1 << 1;
    /// A warm-up frame sent shortly before a deadline: the policy answers it at once with a
    /// [`super::command_flags::REHEARSAL`] command and leaves its state alone. It carries
    /// the coming tick's sequence and nothing else.
    pub const REHEARSAL: u32 = 1 << 2;
}

/// Bits of [`CommandFrame::flags`].
pub mod command_flags {
    /// `velocities` is the safe command ([`super::SAFE_VELOCITIES`]).
    pub const SAFE_COMMAND: u32 = 1 << 0;
    /// The observation contained a non-finite value; the policy did not run on it.
    pub const INPUT_REJECTED_NAN: u32 = 1 << 1;
    /// The policy produced a non-finite value; it was replaced by the safe command.
    pub const OUTPUT_NAN: u32 = 1 << 2;
    /// First command computed with newly swapped parameters.
    pub const PARAMS_SWAPPED: u32 = 1 << 3;
    /// The answer to a [`super::observation_flags::REHEARSAL`] frame: never applied.
    pub const REHEARSAL: u32 = 1 << 4;
    /// Sent by the hot-standby policy (`policy-process serve --standby`), not the primary.
    pub const STANDBY: u32 = 1 << 5;
    /// The policy backend refused to act on the (finite) observation and said why, rather
    /// than producing a value; the safe command was sent in its place (with
    /// [`SAFE_COMMAND`]). Counted with [`OUTPUT_NAN`] as a replaced output.
    pub const BACKEND_REFUSED: u32 = 1 << 6;
}

/// What the simulator tells the policy each tick.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("rally::v3::ObservationFrame")]
pub struct ObservationFrame {
    /// Tick number since the simulator started; strictly increasing across episodes.
    pub sequence: u64,
    /// Episode (throw) number, from 0.
    pub episode: u64,
    /// Simulated time since the start of the episode, seconds.
    pub sim_time_s: f64,
    /// `CLOCK_MONOTONIC` ns just before the frame was sent.
    pub send_ns: u64,
    /// The tick's deadline on the simulator's grid (`CLOCK_MONOTONIC` ns), which the frame
    /// goes out at or after, never before; 0 in lockstep (schema 3). The next observation is
    /// due one period (or, after skipped periods, a whole number of periods) later, however
    /// late this one was sent, so a policy that sleeps between ticks plans from this rather
    /// than from `send_ns`.
    pub deadline_ns: u64,
    /// Joint positions in the contract's order (m for the linear axes, rad for J1..J6).
    pub joints: [f64; FRAME_JOINT_COUNT],
    /// Ball position (m, world frame).
    pub ball: [f64; 3],
    /// [`observation_flags`] bits.
    pub flags: u32,
    /// The simulator's control period in microseconds when it paces ticks by the wall clock
    /// (the next observation is sent one period after this one); 0 in lockstep, where the
    /// next observation follows the command at once.
    pub period_us: u32,
}

/// What the policy answers.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("rally::v3::CommandFrame")]
pub struct CommandFrame {
    /// The [`ObservationFrame::sequence`] this command answers.
    pub answers_sequence: u64,
    /// Content hash of the parameters that computed this command.
    pub param_hash: u64,
    /// `CLOCK_MONOTONIC` ns when the policy received the observation.
    pub receive_ns: u64,
    /// `CLOCK_MONOTONIC` ns just before the command was sent.
    pub send_ns: u64,
    /// Joint velocity commands (m/s, rad/s), within `robot::VELOCITY_LIMITS`.
    pub velocities: [f64; FRAME_JOINT_COUNT],
    /// Duration of the most recent parameter swap on the policy's control thread, ns
    /// (0 before the first swap).
    pub last_swap_ns: u64,
    /// [`command_flags`] bits.
    pub flags: u32,
    /// How long before receiving the observation the policy's control thread had last looked
    /// for one, or was due to wake up and look, ns (saturating). A polling thread looks every
    /// ~100 ns: a gap of milliseconds is a thread that was not running when the observation
    /// may have arrived, which is how the simulator tells a stopped core from slow code
    /// (`rally_runtime::misses`). Before schema 2 this was padding.
    pub poll_gap_ns: u32,
}

/// Capacity of [`ParamVerdict::reason`].
pub const VERDICT_REASON_BYTES: usize = 240;

/// The policy's answer to a parameter blob.
#[derive(Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("rally::v3::ParamVerdict")]
pub struct ParamVerdict {
    /// 1 if the blob was validated and swapped in, 0 if it was rejected.
    pub accepted: u32,
    /// Length of the UTF-8 text in `reason`.
    pub reason_len: u32,
    /// Hash of the parameters active after this request (the new one if accepted, the
    /// unchanged running one if rejected).
    pub active_hash: u64,
    /// Time the control thread spent installing the new parameters, ns (0 if rejected).
    pub swap_ns: u64,
    /// From the blob's arrival to the installed swap (validation included), ns.
    pub request_to_swap_ns: u64,
    /// Why the blob was rejected (empty if accepted), UTF-8, truncated to the capacity.
    pub reason: [u8; VERDICT_REASON_BYTES],
}

impl ParamVerdict {
    /// An accepted verdict.
    pub fn accepted(active_hash: u64, swap_ns: u64, request_to_swap_ns: u64) -> Self {
        Self {
            accepted: 1,
            reason_len: 0,
            active_hash,
            swap_ns,
            request_to_swap_ns,
            reason: [0; VERDICT_REASON_BYTES],
        }
    }

    /// A rejected verdict; `reason` is truncated at a character boundary if it is too long.
    pub fn rejected(active_hash: u64, reason: &str) -> Self {
        let mut end = reason.len().min(VERDICT_REASON_BYTES);
        while !reason.is_char_boundary(end) {
            end -= 1;
        }
        let mut bytes = [0; VERDICT_REASON_BYTES];
        bytes[..end].copy_from_slice(&reason.as_bytes()[..end]);
        Self {
            accepted: 0,
            reason_len: end as u32,
            active_hash,
            swap_ns: 0,
            request_to_swap_ns: 0,
            reason: bytes,
        }
    }

    /// Whether the blob was accepted.
    pub fn is_accepted(&self) -> bool {
        self.accepted == 1
    }

    /// The rejection reason ("" if accepted). A frame from a misbehaving peer with an
    /// out-of-range length or invalid UTF-8 yields a placeholder instead of a panic.
    pub fn reason(&self) -> &str {
        let len = (self.reason_len as usize).min(VERDICT_REASON_BYTES);
        core::str::from_utf8(&self.reason[..len]).unwrap_or("<reason is not valid UTF-8>")
    }
}

impl fmt::Debug for ParamVerdict {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("ParamVerdict")
            .field("accepted", &self.is_accepted())
            .field("active_hash", &format_args!("{:016x}", self.active_hash))
            .field("swap_ns", &self.swap_ns)
            .field("request_to_swap_ns", &self.request_to_swap_ns)
            .field("reason", &self.reason())
            .finish()
    }
}

impl ObservationFrame {
    /// A frame with every value zero (used to initialise loaned samples).
    pub const ZERO: Self = Self {
        sequence: 0,
        episode: 0,
        sim_time_s: 0.0,
        send_ns: 0,
        deadline_ns: 0,
        joints: [0.0; FRAME_JOINT_COUNT],
        ball: [0.0; 3],
        flags: 0,
        period_us: 0,
    };

    /// The observation the frame carries.
    #[inline]
    pub fn observation(&self) -> Observation {
        Observation {
            joints: self.joints,
            ball: self.ball,
        }
    }

    /// Whether every joint and ball value is finite.
    pub fn is_finite(&self) -> bool {
        self.observation().is_finite()
    }
}

impl CommandFrame {
    /// The safe command answering `answers_sequence`, with `extra_flags` added to
    /// [`command_flags::SAFE_COMMAND`].
    pub fn safe(answers_sequence: u64, param_hash: u64, extra_flags: u32) -> Self {
        Self {
            answers_sequence,
            param_hash,
            receive_ns: 0,
            send_ns: 0,
            velocities: SAFE_VELOCITIES,
            last_swap_ns: 0,
            flags: command_flags::SAFE_COMMAND | extra_flags,
            poll_gap_ns: 0,
        }
    }
}

/// The channels of one Rally instance.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Channel {
    /// Publish-subscribe of [`ObservationFrame`], simulator -> policy.
    Observation,
    /// Event that the simulator raises after each observation (for `--wait event`).
    ObservationReady,
    /// Publish-subscribe of [`CommandFrame`], policy -> simulator.
    Command,
    /// Request-response: `[u8]` parameter blob -> [`ParamVerdict`].
    Params,
    /// Publish-subscribe of [`CommandFrame`] from the hot-standby policy (flagged
    /// [`command_flags::STANDBY`]), which answers a tick the policy has not answered in time.
    StandbyCommand,
    /// Event, simulator -> standby: an observation is waiting to be read (after the policy's
    /// answer, so that the standby keeps the same history, or at once when the policy is late).
    StandbyWake,
    /// Event, standby -> simulator: the standby has published its command.
    StandbyAnswered,
    /// The standby's own parameter service (the same request and verdict as [`Channel::Params`]),
    /// so that a publisher can tell the two verdicts apart.
    StandbyParams,
}

impl Channel {
    fn suffix(self) -> &'static str {
        match self {
            Channel::Observation => "observation",
            Channel::ObservationReady => "observation-ready",
            Channel::Command => "command",
            Channel::Params => "params",
            Channel::StandbyCommand => "standby-command",
            Channel::StandbyWake => "standby-wake",
            Channel::StandbyAnswered => "standby-answered",
            Channel::StandbyParams => "standby-params",
        }
    }
}

/// Longest accepted instance name.
pub const MAX_INSTANCE_NAME_LEN: usize = 64;

/// Why an instance name was refused.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum InstanceNameError {
    /// The name is empty.
    Empty,
    /// The name is longer than [`MAX_INSTANCE_NAME_LEN`] bytes.
    TooLong(usize),
    /// The name contains a character other than ASCII letters, digits, `-` and `_`.
    InvalidCharacter(char),
}

impl fmt::Display for InstanceNameError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Empty => write!(f, "the instance name is empty"),
            Self::TooLong(len) => write!(
                f,
                "the instance name is {len} bytes long, at most {MAX_INSTANCE_NAME_LEN} are allowed"
            ),
            Self::InvalidCharacter(c) => write!(
                f,
                "the instance name contains {c:?}; only ASCII letters, digits, '-' and '_' are allowed"
            ),
        }
    }
}

impl core::error::Error for InstanceNameError {}

/// A validated instance name: several Rally setups coexist on one machine under different
/// instance names because every service name contains it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InstanceName(String);

impl InstanceName {
    /// Validates `name`.
    pub fn new(name: &str) -> Result<Self, InstanceNameError> {
        if name.is_empty() {
            return Err(InstanceNameError::Empty);
        }
        if name.len() > MAX_INSTANCE_NAME_LEN {
            return Err(InstanceNameError::TooLong(name.len()));
        }
        if let Some(c) = name
            .chars()
            .find(|c| !(c.is_ascii_alphanumeric() || *c == '-' || *c == '_'))
        {
            return Err(InstanceNameError::InvalidCharacter(c));
        }
        Ok(Self(name.to_owned()))
    }

    /// The name as text.
    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// `rally/v<SCHEMA_VERSION>/<instance>/<channel>`.
    pub fn service_name(&self, channel: Channel) -> String {
        format!("rally/v{SCHEMA_VERSION}/{}/{}", self.0, channel.suffix())
    }
}

impl core::str::FromStr for InstanceName {
    type Err = InstanceNameError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::new(s)
    }
}

impl fmt::Display for InstanceName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

// The layouts are part of the wire contract: a change here must bump SCHEMA_VERSION.
const _: () = {
    assert!(core::mem::size_of::<ObservationFrame>() == 136);
    assert!(core::mem::align_of::<ObservationFrame>() == 8);
    assert!(core::mem::size_of::<CommandFrame>() == 112);
    assert!(core::mem::align_of::<CommandFrame>() == 8);
    assert!(core::mem::size_of::<ParamVerdict>() == 32 + VERDICT_REASON_BYTES);
    assert!(core::mem::align_of::<ParamVerdict>() == 8);
    assert!(MAX_PARAM_BLOB_BYTES >= 1 << 20);
    assert!(FRAME_JOINT_COUNT == crate::robot::JOINT_COUNT);
};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn service_names_carry_schema_version_and_instance() {
        let name = InstanceName::new("lab-2_a").unwrap();
        assert_eq!(
            name.service_name(Channel::Observation),
            format!("rally/v{SCHEMA_VERSION}/lab-2_a/observation")
        );
        assert_ne!(
            name.service_name(Channel::Command),
            name.service_name(Channel::Observation)
        );
    }

    #[test]
    fn bad_instance_names_are_refused_with_a_reason() {
        assert_eq!(InstanceName::new(""), Err(InstanceNameError::Empty));
        assert_eq!(
            InstanceName::new("a/b"),
            Err(InstanceNameError::InvalidCharacter('/'))
        );
        assert_eq!(
            InstanceName::new(&"x".repeat(65)),
            Err(InstanceNameError::TooLong(65))
        );
    }

    #[test]
    fn verdict_reason_round_trips_and_truncates_on_char_boundary() {
        let v = ParamVerdict::rejected(7, "bad magic");
        assert!(!v.is_accepted());
        assert_eq!(v.reason(), "bad magic");
        assert_eq!(v.active_hash, 7);
        let long = "é".repeat(200); // 400 bytes, two per char
        let v = ParamVerdict::rejected(0, &long);
        assert_eq!(v.reason().len(), VERDICT_REASON_BYTES);
        assert!(v.reason().chars().all(|c| c == 'é'));
        let mut corrupt = v;
        corrupt.reason_len = 10_000;
        assert_eq!(corrupt.reason().len(), VERDICT_REASON_BYTES);
    }

    #[test]
    fn observation_finiteness_sees_every_value() {
        let mut frame = ObservationFrame::ZERO;
        assert!(frame.is_finite());
        frame.ball[2] = f64::NAN;
        assert!(!frame.is_finite());
        frame.ball[2] = 0.0;
        frame.joints[7] = f64::INFINITY;
        assert!(!frame.is_finite());
    }
}
