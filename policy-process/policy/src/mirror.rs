//! A policy mirrored in the table's centre line (the plane x = 0): the same network with its
//! weights changed so that, on the mirror image of any observation history, it gives the
//! mirror image of the original's actions. The task is symmetric under that mirror (the
//! table, the throws' ranges, the arm with J1, J4 and J6 negated, whose limits are
//! symmetric), so the mirror of a forehand policy is a backhand policy of the same skill on
//! the mirrored half, started from the mirrored pose, without training.
//!
//! The mirror S negates observation features axis_x, J1, J4, J6 and ball x, and actions
//! axis_x, J1, J4, J6. With the normalizer's mean negated on those features the normalized
//! input is S n; negating the first layer's weights on those input channels makes its
//! pre-activations what they were; the hidden layers are unchanged; negating the output
//! layer's rows of the mirrored joints (its filter, or the head, or the last linear layer,
//! never a gate) negates those actions, tanh being odd. The action filter is linear and
//! commutes with S.

use crate::arch::{Architecture, HISTORY_LEN};
use crate::params::PolicyParams;
use crate::robot::{JOINT_COUNT, OBS_LEN};

/// Observation features the mirror negates: axis_x, J1, J4, J6, ball x.
pub const MIRRORED_FEATURES: [usize; 5] = [0, 2, 5, 7, 8];
/// Joints (actions) the mirror negates: axis_x, J1, J4, J6.
pub const MIRRORED_JOINTS: [usize; 4] = [0, 2, 5, 7];

/// The mirror image of an observation.
pub fn mirror_observation(observation: &[f32; OBS_LEN]) -> [f32; OBS_LEN] {
    let mut mirrored = *observation;
    for feature in MIRRORED_FEATURES {
        mirrored[feature] = -mirrored[feature];
    }
    mirrored
}

/// The mirror image of an action (or a command, or joint positions).
pub fn mirror_joints<T: Copy + std::ops::Neg<Output = T>>(
    joints: &[T; JOINT_COUNT],
) -> [T; JOINT_COUNT] {
    let mut mirrored = *joints;
    for joint in MIRRORED_JOINTS {
        mirrored[joint] = -mirrored[joint];
    }
    mirrored
}

/// The mirrored policy: same architecture, normalizer spread, clip, filter and provenance.
pub fn mirrored(params: &PolicyParams) -> PolicyParams {
    let architecture = params.architecture();
    let mut flat = params.flat().to_vec();
    let output_layer = output_layer_prefix(architecture);
    for tensor in architecture.layout() {
        let values = &mut flat[tensor.offset..tensor.offset + tensor.len()];
        let name = tensor.name.as_str();
        let shape = &tensor.shape;
        // The first layer: conv1's filter and gate [out, 11, 2], or fc1 [out, 8 x 11] over
        // the flattened window (oldest first, 11 features per step).
        if name == "conv1.filter.weight" || name == "conv1.gate.weight" {
            let (inputs, kernel) = (shape[1], shape[2]);
            for (index, value) in values.iter_mut().enumerate() {
                if MIRRORED_FEATURES.contains(&((index / kernel) % inputs)) {
                    *value = -*value;
                }
            }
        } else if name == "fc1.weight" {
            let inputs = shape[1];
            debug_assert_eq!(inputs, HISTORY_LEN * OBS_LEN);
            for (index, value) in values.iter_mut().enumerate() {
                if MIRRORED_FEATURES.contains(&((index % inputs) % OBS_LEN)) {
                    *value = -*value;
                }
            }
        }
        // The output layer's rows of the mirrored joints (weight [8, ...] and bias [8]).
        if name == format!("{output_layer}.weight") || name == format!("{output_layer}.bias") {
            let row = values.len() / JOINT_COUNT;
            for joint in MIRRORED_JOINTS {
                for value in &mut values[joint * row..(joint + 1) * row] {
                    *value = -*value;
                }
            }
        }
    }
    let mut mirrored = params.clone();
    mirrored
        .set_flat(&flat)
        .expect("the mirrored vector has the architecture's length and finite values");
    let normalizer = params.normalizer();
    let mut mean = *normalizer.mean();
    for feature in MIRRORED_FEATURES {
        mean[feature] = -mean[feature];
    }
    mirrored.set_normalizer(
        crate::normalizer::Normalizer::new(mean, *normalizer.std(), normalizer.clip())
            .expect("a negated mean and the same spread are a valid normalizer"),
    );
    mirrored
}

/// The name prefix of the layer whose output is the action: the CNN's head when it has
/// one, else its last convolution's filter (never its gate); the MLP's last linear layer.
fn output_layer_prefix(architecture: &Architecture) -> String {
    let layout = architecture.layout();
    if layout.iter().any(|t| t.name == "head.weight") {
        return "head".into();
    }
    match architecture {
        Architecture::Cnn(spec) => format!("conv{}.filter", spec.channels().len()),
        Architecture::Mlp(spec) => format!("fc{}", spec.layer_sizes().len()),
    }
}
