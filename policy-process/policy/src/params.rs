//! A policy's parameters: architecture, network weights as one flat vector,
//! the frozen normalizer, the default action filter and provenance.

use std::fmt;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::arch::Architecture;
use crate::blob::ContentHash;
use crate::filter::{ActionFilter, FilterError};
use crate::normalizer::Normalizer;

/// Where a blob came from, carried in its metadata.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct Provenance {
    /// Trainer parameter update that produced the blob.
    pub training_step: Option<u64>,
    /// Content hash of the blob it was derived from.
    pub parent: Option<ContentHash>,
}

/// Why a flat parameter vector was refused.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum FlatError {
    /// The vector's length is not the architecture's parameter count.
    WrongLength {
        /// Parameters the architecture has.
        expected: usize,
        /// Values given.
        found: usize,
    },
    /// A value is NaN or infinite.
    NonFinite {
        /// Index of the first non-finite value in the flat vector.
        index: usize,
        /// Its value.
        value: f32,
    },
}

impl fmt::Display for FlatError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::WrongLength { expected, found } => write!(
                f,
                "flat parameter vector has {found} values, the architecture needs {expected}"
            ),
            Self::NonFinite { index, value } => {
                write!(f, "flat parameter {index} is {value}")
            }
        }
    }
}

impl std::error::Error for FlatError {}

/// Checks a flat vector against an expected length; shared by `PolicyParams` and `Policy`.
pub(crate) fn check_flat(expected: usize, flat: &[f32]) -> Result<(), FlatError> {
    if flat.len() != expected {
        return Err(FlatError::WrongLength {
            expected,
            found: flat.len(),
        });
    }
    // One vectorized pass for the common all-finite case (every ES episode loads a
    // vector); the index only on the error path.
    if flat.iter().fold(true, |finite, v| finite & v.is_finite()) {
        return Ok(());
    }
    let index = flat
        .iter()
        .position(|v| !v.is_finite())
        .expect("a non-finite value");
    Err(FlatError::NonFinite {
        index,
        value: flat[index],
    })
}

/// Everything a blob holds. Always valid: finite weights of the architecture's
/// length, a normalizer with std > 0, a cutoff inside (0, 50) Hz.
#[derive(Clone, Debug, PartialEq)]
pub struct PolicyParams {
    architecture: Architecture,
    weights: Vec<f32>,
    normalizer: Normalizer,
    action_filter: Option<ActionFilter>,
    provenance: Provenance,
}

impl PolicyParams {
    /// `weights` in the architecture's flat layout (`Architecture::layout`).
    pub fn new(
        architecture: Architecture,
        weights: Vec<f32>,
        normalizer: Normalizer,
    ) -> Result<Self, FlatError> {
        check_flat(architecture.num_params(), &weights)?;
        Ok(Self {
            architecture,
            weights,
            normalizer,
            action_filter: None,
            provenance: Provenance::default(),
        })
    }

    /// PyTorch's default Conv1d/Linear initialization: every weight and bias
    /// uniform in (-1/sqrt(fan_in), 1/sqrt(fan_in)), fan_in = in_channels *
    /// kernel for a convolution and in_features for a linear layer, drawn in
    /// flat-layout order from ChaCha8Rng::seed_from_u64(seed). Identity normalizer.
    pub fn initialize(architecture: Architecture, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut weights = Vec::with_capacity(architecture.num_params());
        let mut fan_in = 1;
        for tensor in architecture.layout() {
            // A bias (1-D) follows its weight and shares its fan-in.
            if tensor.shape.len() > 1 {
                fan_in = tensor.shape[1..].iter().product();
            }
            let bound = 1.0 / (fan_in as f32).sqrt();
            weights.extend((0..tensor.len()).map(|_| rng.random_range(-bound..bound)));
        }
        Self {
            architecture,
            weights,
            normalizer: Normalizer::identity(),
            action_filter: None,
            provenance: Provenance::default(),
        }
    }

    /// The network's shape; the flat vector's layout follows from it.
    pub fn architecture(&self) -> &Architecture {
        &self.architecture
    }

    /// Network weights in flat-layout order (PyTorch state_dict order, each tensor row-major).
    pub fn flat(&self) -> &[f32] {
        &self.weights
    }

    /// Replaces the network weights in place; the normalizer is untouched.
    pub fn set_flat(&mut self, flat: &[f32]) -> Result<(), FlatError> {
        check_flat(self.weights.len(), flat)?;
        self.weights.copy_from_slice(flat);
        Ok(())
    }

    /// Network parameters, normalizer excluded.
    pub fn num_params(&self) -> usize {
        self.weights.len()
    }

    /// The frozen observation normalizer the blob carries.
    pub fn normalizer(&self) -> &Normalizer {
        &self.normalizer
    }

    /// Replaces the normalizer; the network weights are untouched.
    pub fn set_normalizer(&mut self, normalizer: Normalizer) {
        self.normalizer = normalizer;
    }

    /// Default action-filter cutoff, `None` for no filter.
    pub fn action_filter_hz(&self) -> Option<f64> {
        self.action_filter.map(|filter| filter.cutoff_hz())
    }

    /// Sets the default action-filter cutoff (Hz), `None` for no filter; refused outside (0, 50)
    /// Hz, the control rate's Nyquist band.
    pub fn set_action_filter_hz(&mut self, cutoff_hz: Option<f64>) -> Result<(), FilterError> {
        self.action_filter = cutoff_hz.map(ActionFilter::new).transpose()?;
        Ok(())
    }

    /// A fresh (unprimed) filter at the default cutoff.
    pub fn action_filter(&self) -> Option<ActionFilter> {
        self.action_filter
    }

    /// Where the parameters came from (written to the blob's metadata).
    pub fn provenance(&self) -> &Provenance {
        &self.provenance
    }

    /// Replaces the provenance.
    pub fn set_provenance(&mut self, provenance: Provenance) {
        self.provenance = provenance;
    }

    /// A tensor of the flat layout by its state_dict name.
    pub fn tensor(&self, name: &str) -> Option<&[f32]> {
        self.architecture
            .layout()
            .into_iter()
            .find(|t| t.name == name)
            .map(|t| &self.weights[t.offset..t.offset + t.len()])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::arch::{CnnSpec, MlpSpec};

    #[test]
    fn initialization_is_seeded_and_bounded_by_fan_in() {
        let arch = Architecture::Cnn(CnnSpec::ES);
        let a = PolicyParams::initialize(arch.clone(), 7);
        let b = PolicyParams::initialize(arch.clone(), 7);
        let c = PolicyParams::initialize(arch, 8);
        assert_eq!(a.flat(), b.flat());
        assert_ne!(a.flat(), c.flat());
        assert_eq!(a.num_params(), 976);
        // conv1 fan_in = 11 * 2, conv3 fan_in = 12 * 2.
        let bound1 = 1.0 / 22f32.sqrt();
        let conv1 = a.tensor("conv1.gate.bias").unwrap();
        assert!(conv1.iter().all(|v| v.abs() < bound1));
        let conv3 = a.tensor("conv3.filter.weight").unwrap();
        let bound3 = 1.0 / 24f32.sqrt();
        assert!(conv3.iter().all(|v| v.abs() < bound3));
        // Not all tiny: the draw fills the range.
        assert!(conv3.iter().any(|v| v.abs() > 0.5 * bound3));
    }

    #[test]
    fn set_flat_checks_length_and_finiteness() {
        let mut params = PolicyParams::initialize(Architecture::Mlp(MlpSpec::baseline()), 1);
        let mut flat = vec![0.25; 5048];
        params.set_flat(&flat).unwrap();
        assert_eq!(params.flat(), flat.as_slice());
        assert_eq!(
            params.set_flat(&flat[1..]),
            Err(FlatError::WrongLength {
                expected: 5048,
                found: 5047
            })
        );
        flat[17] = f32::INFINITY;
        assert_eq!(
            params.set_flat(&flat),
            Err(FlatError::NonFinite {
                index: 17,
                value: f32::INFINITY
            })
        );
        assert_eq!(params.flat()[17], 0.25);
    }
}
