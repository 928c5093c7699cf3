//! The acting policy: normalize the observation, step the network, filter the actions.

use std::fmt;

use crate::arch::Architecture;
use crate::filter::ActionFilter;
use crate::network::{Evaluation, Network};
use crate::normalizer::Normalizer;
use crate::params::{FlatError, PolicyParams, check_flat};
use crate::robot::{JOINT_COUNT, OBS_LEN};

/// Why a step produced no action. The policy's history is unchanged by a
/// refused observation; after `NonFiniteAction` call `reset` before acting again.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ActError {
    NonFiniteObservation {
        feature: usize,
        value: f32,
    },
    /// A finite observation overflowed during normalization.
    NonFiniteNormalized {
        feature: usize,
    },
    /// Extreme inputs overflowed inside the network.
    NonFiniteAction {
        joint: usize,
    },
}

impl fmt::Display for ActError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::NonFiniteObservation { feature, value } => {
                write!(f, "observation feature {feature} is {value}")
            }
            Self::NonFiniteNormalized { feature } => {
                write!(f, "observation feature {feature} overflows when normalized")
            }
            Self::NonFiniteAction { joint } => {
                write!(f, "action {joint} is not finite (network overflow)")
            }
        }
    }
}

impl std::error::Error for ActError {}

/// A policy ready to act at 100 Hz. `act` allocates nothing, locks nothing and
/// makes no syscalls; all buffers are created by `new`.
#[derive(Clone, Debug)]
pub struct Policy {
    architecture: Architecture,
    num_params: usize,
    network: Network,
    normalizer: Normalizer,
    filter: Option<ActionFilter>,
    episode_started: bool,
}

impl Policy {
    /// Incremental evaluation, the blob's default action filter.
    pub fn new(params: &PolicyParams) -> Self {
        Self::with_evaluation(params, Evaluation::Incremental)
    }

    pub fn with_evaluation(params: &PolicyParams, evaluation: Evaluation) -> Self {
        let mut network = Network::new(params.architecture(), evaluation);
        network.load(params.flat());
        Self {
            architecture: params.architecture().clone(),
            num_params: params.num_params(),
            network,
            normalizer: *params.normalizer(),
            filter: params.action_filter(),
            episode_started: false,
        }
    }

    pub fn architecture(&self) -> &Architecture {
        &self.architecture
    }

    pub fn num_params(&self) -> usize {
        self.num_params
    }

    /// Starts a new episode: the next observation fills the whole history and
    /// primes the action filter.
    pub fn reset(&mut self) {
        self.episode_started = false;
        if let Some(filter) = &mut self.filter {
            filter.reset();
        }
    }

    /// One control step: the newest observation in, 8 actions in [-1, 1] out
    /// (after the action filter, if any).
    pub fn act(&mut self, observation: &[f32; OBS_LEN]) -> Result<[f32; JOINT_COUNT], ActError> {
        if let Some(feature) = observation.iter().position(|v| !v.is_finite()) {
            return Err(ActError::NonFiniteObservation {
                feature,
                value: observation[feature],
            });
        }
        let normalized = self.normalizer.apply(observation);
        if let Some(feature) = normalized.iter().position(|v| !v.is_finite()) {
            return Err(ActError::NonFiniteNormalized { feature });
        }
        let actions = self.network.step(&normalized, !self.episode_started);
        self.episode_started = true;
        if let Some(joint) = actions.iter().position(|v| !v.is_finite()) {
            return Err(ActError::NonFiniteAction { joint });
        }
        Ok(match &mut self.filter {
            Some(filter) => filter.apply(&actions),
            None => actions,
        })
    }

    /// Re-parameterizes in place without allocating (the ES inner loop);
    /// takes effect from the next step, so call `reset` between episodes.
    pub fn set_flat(&mut self, flat: &[f32]) -> Result<(), FlatError> {
        check_flat(self.num_params, flat)?;
        self.network.load(flat);
        Ok(())
    }

    pub fn set_normalizer(&mut self, normalizer: Normalizer) {
        self.normalizer = normalizer;
    }

    pub fn normalizer(&self) -> &Normalizer {
        &self.normalizer
    }

    /// Replaces the action filter (`None` removes it); it primes at the next step.
    pub fn set_action_filter(&mut self, filter: Option<ActionFilter>) {
        self.filter = filter.map(|mut filter| {
            filter.reset();
            filter
        });
    }

    pub fn action_filter(&self) -> Option<&ActionFilter> {
        self.filter.as_ref()
    }
}
