//! What the policy sees each control step, and its one flattening into the network's input
//! vector. Every layer uses this type: the simulator produces it, the observation frame
//! carries its two arrays, the trainer and the policy process flatten it here and nowhere
//! else.

use crate::robot::{JOINT_COUNT, OBS_LEN};

/// The observed robot and ball state: 8 joint positions and the ball centre, after any
/// disturbance the simulator applies (delay, noise).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Observation {
    /// Joint positions in contract order (m for the linear axes, rad for J1..J6).
    pub joints: [f64; JOINT_COUNT],
    /// Ball centre (m, table frame).
    pub ball: [f64; 3],
}

impl Observation {
    /// All zeros (a placeholder before the first real observation).
    pub const ZERO: Self = Self {
        joints: [0.0; JOINT_COUNT],
        ball: [0.0; 3],
    };

    /// Whether every value is finite.
    #[inline]
    pub fn is_finite(&self) -> bool {
        self.joints.iter().chain(&self.ball).all(|v| v.is_finite())
    }

    /// The observation vector: the joint positions in contract order, then the ball's
    /// x, y, z.
    #[inline]
    pub fn to_array(&self) -> [f64; OBS_LEN] {
        std::array::from_fn(|i| {
            if i < JOINT_COUNT {
                self.joints[i]
            } else {
                self.ball[i - JOINT_COUNT]
            }
        })
    }

    /// [`Self::to_array`] in single precision, the policy network's input.
    #[inline]
    pub fn to_f32(&self) -> [f32; OBS_LEN] {
        self.to_array().map(|v| v as f32)
    }

    /// The inverse of [`Self::to_array`].
    #[inline]
    pub fn from_array(values: &[f64; OBS_LEN]) -> Self {
        Self {
            joints: std::array::from_fn(|i| values[i]),
            ball: std::array::from_fn(|i| values[JOINT_COUNT + i]),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_vector_is_joints_then_ball_and_round_trips() {
        let observation = Observation {
            joints: std::array::from_fn(|i| i as f64 + 0.5),
            ball: [10.25, -11.0, 12.125],
        };
        let values = observation.to_array();
        assert_eq!(values[..JOINT_COUNT], observation.joints);
        assert_eq!(values[JOINT_COUNT..], observation.ball);
        assert_eq!(Observation::from_array(&values), observation);
        let single = observation.to_f32();
        assert_eq!(single[JOINT_COUNT + 2], 12.125f32);
        assert_eq!(single[3], 3.5f32);
    }

    #[test]
    fn a_non_finite_value_anywhere_is_seen() {
        assert!(Observation::ZERO.is_finite());
        for i in 0..OBS_LEN {
            let mut values = [0.0; OBS_LEN];
            values[i] = f64::NAN;
            assert!(!Observation::from_array(&values).is_finite(), "index {i}");
        }
    }
}
