//! The frames as bytes in a recording: every field little-endian, in declaration order, with
//! no padding (the layouts have none: 136 and 112 bytes). Written field by field rather than
//! by reinterpreting the `#[repr(C)]` struct, so a recording reads the same on any host and a
//! reader in another language needs only this order (docs/RECORDING.md).

use shm_schemas::frames::{CommandFrame, FRAME_JOINT_COUNT, ObservationFrame};

/// Bytes of an encoded [`ObservationFrame`].
pub const OBSERVATION_BYTES: usize = 136;
/// Bytes of an encoded [`CommandFrame`].
pub const COMMAND_BYTES: usize = 112;

struct Out<'a, const N: usize> {
    bytes: &'a mut [u8; N],
    at: usize,
}

impl<const N: usize> Out<'_, N> {
    fn put(&mut self, chunk: &[u8]) {
        self.bytes[self.at..self.at + chunk.len()].copy_from_slice(chunk);
        self.at += chunk.len();
    }
    fn u64(&mut self, v: u64) {
        self.put(&v.to_le_bytes());
    }
    fn f64(&mut self, v: f64) {
        self.put(&v.to_bits().to_le_bytes());
    }
    fn u32(&mut self, v: u32) {
        self.put(&v.to_le_bytes());
    }
}

struct In<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl In<'_> {
    fn take<const K: usize>(&mut self) -> [u8; K] {
        let chunk: [u8; K] = self.bytes[self.at..self.at + K]
            .try_into()
            .expect("length checked by the caller");
        self.at += K;
        chunk
    }
    fn u64(&mut self) -> u64 {
        u64::from_le_bytes(self.take())
    }
    fn f64(&mut self) -> f64 {
        f64::from_bits(self.u64())
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.take())
    }
    fn f64s<const K: usize>(&mut self) -> [f64; K] {
        std::array::from_fn(|_| self.f64())
    }
}

/// `frame` as the recording stores it.
pub fn encode_observation(frame: &ObservationFrame) -> [u8; OBSERVATION_BYTES] {
    let mut bytes = [0u8; OBSERVATION_BYTES];
    let mut out = Out {
        bytes: &mut bytes,
        at: 0,
    };
    out.u64(frame.sequence);
    out.u64(frame.episode);
    out.f64(frame.sim_time_s);
    out.u64(frame.send_ns);
    out.u64(frame.deadline_ns);
    frame.joints.iter().for_each(|&v| out.f64(v));
    frame.ball.iter().for_each(|&v| out.f64(v));
    out.u32(frame.flags);
    out.u32(frame.period_us);
    debug_assert_eq!(out.at, OBSERVATION_BYTES);
    bytes
}

/// The frame `bytes` encode, or None if they are not one frame's length.
pub fn decode_observation(bytes: &[u8]) -> Option<ObservationFrame> {
    if bytes.len() != OBSERVATION_BYTES {
        return None;
    }
    let mut read = In { bytes, at: 0 };
    Some(ObservationFrame {
        sequence: read.u64(),
        episode: read.u64(),
        sim_time_s: read.f64(),
        send_ns: read.u64(),
        deadline_ns: read.u64(),
        joints: read.f64s::<FRAME_JOINT_COUNT>(),
        ball: read.f64s::<3>(),
        flags: read.u32(),
        period_us: read.u32(),
    })
}

/// `frame` as the recording stores it.
pub fn encode_command(frame: &CommandFrame) -> [u8; COMMAND_BYTES] {
    let mut bytes = [0u8; COMMAND_BYTES];
    let mut out = Out {
        bytes: &mut bytes,
        at: 0,
    };
    out.u64(frame.answers_sequence);
    out.u64(frame.param_hash);
    out.u64(frame.receive_ns);
    out.u64(frame.send_ns);
    frame.velocities.iter().for_each(|&v| out.f64(v));
    out.u64(frame.last_swap_ns);
    out.u32(frame.flags);
    out.u32(frame.poll_gap_ns);
    debug_assert_eq!(out.at, COMMAND_BYTES);
    bytes
}

/// The frame `bytes` encode, or None if they are not one frame's length.
pub fn decode_command(bytes: &[u8]) -> Option<CommandFrame> {
    if bytes.len() != COMMAND_BYTES {
        return None;
    }
    let mut read = In { bytes, at: 0 };
    Some(CommandFrame {
        answers_sequence: read.u64(),
        param_hash: read.u64(),
        receive_ns: read.u64(),
        send_ns: read.u64(),
        velocities: read.f64s::<FRAME_JOINT_COUNT>(),
        last_swap_ns: read.u64(),
        flags: read.u32(),
        poll_gap_ns: read.u32(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_round_trip_bit_for_bit_including_nan_and_negative_zero() {
        let observation = ObservationFrame {
            sequence: 7,
            episode: 2,
            sim_time_s: 0.07,
            send_ns: u64::MAX - 3,
            deadline_ns: 11,
            joints: [f64::NAN, -0.0, 1.5, -2.25, 1e-300, 3.0, 4.0, f64::INFINITY],
            ball: [0.1, 0.2, 0.3],
            flags: 5,
            period_us: 10_000,
        };
        let back = decode_observation(&encode_observation(&observation)).unwrap();
        assert_eq!(encode_observation(&back), encode_observation(&observation));
        assert_eq!(back.joints[1].to_bits(), (-0.0f64).to_bits());
        assert_eq!(back.sequence, 7);
        assert_eq!(back.period_us, 10_000);
        let command = CommandFrame {
            answers_sequence: 9,
            param_hash: 0xdead_beef,
            receive_ns: 1,
            send_ns: 2,
            velocities: [0.5, -0.5, 0.25, f64::NAN, 0.0, 1.0, 2.0, 3.0],
            last_swap_ns: 4,
            flags: 3,
            poll_gap_ns: 99,
        };
        let back = decode_command(&encode_command(&command)).unwrap();
        assert_eq!(encode_command(&back), encode_command(&command));
        assert_eq!(back.poll_gap_ns, 99);
        assert!(decode_command(&[0u8; 111]).is_none());
        assert!(decode_observation(&[0u8; 137]).is_none());
    }
}
