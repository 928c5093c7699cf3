//! Network architectures and the parameter layout they imply.
//!
//! The layout is the state_dict order of the equivalent PyTorch module, so the
//! flat vector the ES trainer perturbs is `torch.cat([p.flatten() for p in
//! module.parameters()])` of that module, and the blob's tensor names are its
//! state_dict keys.

use std::fmt;

use crate::robot::{JOINT_COUNT, OBS_LEN};

/// Observations in the policy's input window, oldest first.
pub const HISTORY_LEN: usize = 8;
/// Every convolution has kernel size 2 and stride 1.
pub const KERNEL_SIZE: usize = 2;
/// Dilations of the three convolutions: the window shrinks 8 -> 7 -> 5 -> 1.
pub const DILATIONS: [usize; 3] = [1, 2, 4];
/// Largest channel count or hidden width accepted; keeps every blob far below
/// the 1 MiB shared-memory slice.
pub const MAX_WIDTH: usize = 256;
/// Largest number of MLP hidden layers accepted.
pub const MAX_HIDDEN_LAYERS: usize = 4;

/// Gated dilated CNN: three 1-D convolutions over time.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CnnSpec {
    channels: [usize; 3],
    gated: [bool; 3],
}

/// Multi-layer perceptron over the flattened window (88 inputs, oldest first).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct MlpSpec {
    hidden: Vec<usize>,
}

/// A policy network's shape.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Architecture {
    /// A gated dilated CNN over the observation window.
    Cnn(CnnSpec),
    /// An MLP over the flattened observation window.
    Mlp(MlpSpec),
}

/// Why an architecture cannot be built.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ArchError {
    /// A CNN needs exactly one channel count per layer.
    WrongLayerCount {
        /// Layers a CNN has (3).
        expected: usize,
        /// Channel counts given.
        found: usize,
    },
    /// A CNN needs exactly one gating flag per layer.
    WrongGatingCount {
        /// Layers a CNN has (3).
        expected: usize,
        /// Gating flags given.
        found: usize,
    },
    /// An MLP needs between 1 and MAX_HIDDEN_LAYERS hidden layers.
    WrongHiddenLayerCount {
        /// Hidden layers given.
        found: usize,
    },
    /// A channel count or hidden width is 0 or above MAX_WIDTH.
    WidthOutOfRange {
        /// The layer, numbered from 1.
        layer: usize,
        /// The width given.
        width: usize,
    },
}

impl fmt::Display for ArchError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::WrongLayerCount { expected, found } => {
                write!(f, "a CNN has {expected} layers, got {found} channel counts")
            }
            Self::WrongGatingCount { expected, found } => {
                write!(f, "a CNN has {expected} layers, got {found} gating flags")
            }
            Self::WrongHiddenLayerCount { found } => write!(
                f,
                "an MLP has 1 to {MAX_HIDDEN_LAYERS} hidden layers, got {found}"
            ),
            Self::WidthOutOfRange { layer, width } => write!(
                f,
                "layer {layer} has width {width}, expected 1 to {MAX_WIDTH}"
            ),
        }
    }
}

impl std::error::Error for ArchError {}

fn check_width(layer: usize, width: usize) -> Result<(), ArchError> {
    if (1..=MAX_WIDTH).contains(&width) {
        Ok(())
    } else {
        Err(ArchError::WidthOutOfRange { layer, width })
    }
}

impl CnnSpec {
    /// The seed paper's ES policy: channels 8, 12, 8, gating Y, Y, N (976 parameters).
    pub const ES: CnnSpec = CnnSpec {
        channels: [8, 12, 8],
        gated: [true, true, false],
    };

    /// Channels and gating per layer (layers numbered from 1 in errors).
    pub fn new(channels: &[usize], gated: &[bool]) -> Result<Self, ArchError> {
        let channels: [usize; 3] = channels
            .try_into()
            .map_err(|_| ArchError::WrongLayerCount {
                expected: 3,
                found: channels.len(),
            })?;
        let gated: [bool; 3] = gated.try_into().map_err(|_| ArchError::WrongGatingCount {
            expected: 3,
            found: gated.len(),
        })?;
        for (index, &width) in channels.iter().enumerate() {
            check_width(index + 1, width)?;
        }
        Ok(Self { channels, gated })
    }

    /// Output channels of the three convolutions, first layer first.
    pub fn channels(&self) -> [usize; 3] {
        self.channels
    }

    /// Whether each convolution is gated (tanh filter times sigmoid gate) rather than a plain tanh.
    pub fn gated(&self) -> [bool; 3] {
        self.gated
    }

    /// Input channels of each convolution.
    pub fn in_channels(&self) -> [usize; 3] {
        [OBS_LEN, self.channels[0], self.channels[1]]
    }

    /// Whether a linear head maps layer 3 to the actions: needed exactly when
    /// layer 3 does not have one channel per joint (the paper's PPO sizes).
    pub fn has_head(&self) -> bool {
        self.channels[2] != JOINT_COUNT
    }
}

impl MlpSpec {
    /// The seed paper's MLP baseline: 88 -> 50 -> 10 -> 8 (5,048 parameters).
    pub fn baseline() -> Self {
        Self {
            hidden: vec![50, 10],
        }
    }

    /// Hidden layer widths; the output layer always has one unit per joint.
    pub fn new(hidden: &[usize]) -> Result<Self, ArchError> {
        if hidden.is_empty() || hidden.len() > MAX_HIDDEN_LAYERS {
            return Err(ArchError::WrongHiddenLayerCount {
                found: hidden.len(),
            });
        }
        for (index, &width) in hidden.iter().enumerate() {
            check_width(index + 1, width)?;
        }
        Ok(Self {
            hidden: hidden.to_vec(),
        })
    }

    /// Hidden layer widths, input side first; the output layer (one unit per joint) is not listed.
    pub fn hidden(&self) -> &[usize] {
        &self.hidden
    }

    /// (inputs, outputs) of each linear layer, input first.
    pub fn layer_sizes(&self) -> Vec<(usize, usize)> {
        let mut sizes = Vec::with_capacity(self.hidden.len() + 1);
        let mut inputs = HISTORY_LEN * OBS_LEN;
        for &width in self.hidden.iter().chain(std::iter::once(&JOINT_COUNT)) {
            sizes.push((inputs, width));
            inputs = width;
        }
        sizes
    }
}

/// One tensor of the layout: its state_dict name, PyTorch shape and place in the flat vector.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TensorSpec {
    /// The state_dict key, e.g. `conv1.filter.weight`.
    pub name: String,
    /// PyTorch shape, outermost dimension first.
    pub shape: Vec<usize>,
    /// Index of the tensor's first value in the flat parameter vector.
    pub offset: usize,
}

impl TensorSpec {
    /// Number of values: the product of the shape's dimensions.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// Whether the tensor has no values (a dimension of 0).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl Architecture {
    /// Name used in blob metadata and on the command line.
    pub fn kind(&self) -> &'static str {
        match self {
            Self::Cnn(_) => "cnn",
            Self::Mlp(_) => "mlp",
        }
    }

    /// Network tensors in flat-vector order (PyTorch state_dict order). The
    /// normalizer's tensors are not part of it.
    pub fn layout(&self) -> Vec<TensorSpec> {
        let mut shapes: Vec<(String, Vec<usize>)> = Vec::new();
        match self {
            Self::Cnn(spec) => {
                let layers = spec
                    .in_channels()
                    .into_iter()
                    .zip(spec.channels)
                    .zip(spec.gated);
                for (layer, ((cin, cout), gated)) in layers.enumerate() {
                    let number = layer + 1;
                    shapes.push((
                        format!("conv{number}.filter.weight"),
                        vec![cout, cin, KERNEL_SIZE],
                    ));
                    shapes.push((format!("conv{number}.filter.bias"), vec![cout]));
                    if gated {
                        shapes.push((
                            format!("conv{number}.gate.weight"),
                            vec![cout, cin, KERNEL_SIZE],
                        ));
                        shapes.push((format!("conv{number}.gate.bias"), vec![cout]));
                    }
                }
                if spec.has_head() {
                    shapes.push(("head.weight".into(), vec![JOINT_COUNT, spec.channels[2]]));
                    shapes.push(("head.bias".into(), vec![JOINT_COUNT]));
                }
            }
            Self::Mlp(spec) => {
                for (layer, (inputs, outputs)) in spec.layer_sizes().into_iter().enumerate() {
                    let number = layer + 1;
                    shapes.push((format!("fc{number}.weight"), vec![outputs, inputs]));
                    shapes.push((format!("fc{number}.bias"), vec![outputs]));
                }
            }
        }
        let mut offset = 0;
        shapes
            .into_iter()
            .map(|(name, shape)| {
                let spec = TensorSpec {
                    name,
                    shape,
                    offset,
                };
                offset += spec.len();
                spec
            })
            .collect()
    }

    /// Network parameters (the flat vector's length), normalizer excluded.
    pub fn num_params(&self) -> usize {
        self.layout().iter().map(TensorSpec::len).sum()
    }

    /// One-line human description, e.g. `cnn channels 8,12,8 gating 1,1,0`.
    pub fn describe(&self) -> String {
        match self {
            Self::Cnn(spec) => format!(
                "cnn channels {} gating {}",
                join(&spec.channels),
                join(&spec.gated.map(u8::from))
            ),
            Self::Mlp(spec) => format!("mlp hidden {}", join(&spec.hidden)),
        }
    }
}

/// Comma-separated list, the form used in metadata and on the command line.
pub(crate) fn join<T: fmt::Display>(values: &[T]) -> String {
    values
        .iter()
        .map(ToString::to_string)
        .collect::<Vec<_>>()
        .join(",")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn es_cnn_has_the_papers_976_parameters_by_layer() {
        let layout = Architecture::Cnn(CnnSpec::ES).layout();
        let per_layer = |prefix: &str| -> usize {
            layout
                .iter()
                .filter(|t| t.name.starts_with(prefix))
                .map(TensorSpec::len)
                .sum()
        };
        assert_eq!(per_layer("conv1."), 368);
        assert_eq!(per_layer("conv2."), 408);
        assert_eq!(per_layer("conv3."), 200);
        assert_eq!(Architecture::Cnn(CnnSpec::ES).num_params(), 976);
        assert!(!CnnSpec::ES.has_head());
    }

    #[test]
    fn mlp_baseline_has_5048_parameters() {
        let arch = Architecture::Mlp(MlpSpec::baseline());
        assert_eq!(arch.num_params(), 5048);
        let names: Vec<_> = arch.layout().into_iter().map(|t| t.name).collect();
        assert_eq!(
            names,
            [
                "fc1.weight",
                "fc1.bias",
                "fc2.weight",
                "fc2.bias",
                "fc3.weight",
                "fc3.bias"
            ]
        );
    }

    #[test]
    fn ppo_sizes_get_a_linear_head() {
        let small = CnnSpec::new(&[16, 32, 16], &[true; 3]).unwrap();
        // 2*(16*11*2+16) + 2*(32*16*2+32) + 2*(16*32*2+16) + (8*16+8)
        assert_eq!(
            Architecture::Cnn(small).num_params(),
            736 + 2112 + 2080 + 136
        );
        let large = CnnSpec::new(&[32, 64, 32], &[true; 3]).unwrap();
        assert_eq!(
            Architecture::Cnn(large).num_params(),
            1472 + 8320 + 8256 + 264
        );
    }

    #[test]
    fn layout_offsets_are_contiguous_in_state_dict_order() {
        let layout = Architecture::Cnn(CnnSpec::ES).layout();
        let names: Vec<_> = layout.iter().map(|t| t.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "conv1.filter.weight",
                "conv1.filter.bias",
                "conv1.gate.weight",
                "conv1.gate.bias",
                "conv2.filter.weight",
                "conv2.filter.bias",
                "conv2.gate.weight",
                "conv2.gate.bias",
                "conv3.filter.weight",
                "conv3.filter.bias"
            ]
        );
        let mut expected_offset = 0;
        for tensor in &layout {
            assert_eq!(tensor.offset, expected_offset, "{}", tensor.name);
            expected_offset += tensor.len();
        }
        assert_eq!(layout[0].shape, [8, 11, 2]);
        assert_eq!(layout[8].shape, [8, 12, 2]);
    }

    #[test]
    fn bad_shapes_are_typed_errors() {
        assert_eq!(
            CnnSpec::new(&[8, 12], &[true, true, false]),
            Err(ArchError::WrongLayerCount {
                expected: 3,
                found: 2
            })
        );
        assert_eq!(
            CnnSpec::new(&[8, 12, 8], &[true]),
            Err(ArchError::WrongGatingCount {
                expected: 3,
                found: 1
            })
        );
        assert_eq!(
            CnnSpec::new(&[8, 0, 8], &[true; 3]),
            Err(ArchError::WidthOutOfRange { layer: 2, width: 0 })
        );
        assert_eq!(
            MlpSpec::new(&[]),
            Err(ArchError::WrongHiddenLayerCount { found: 0 })
        );
        assert_eq!(
            MlpSpec::new(&[50, 257]),
            Err(ArchError::WidthOutOfRange {
                layer: 2,
                width: 257
            })
        );
    }
}
