//! The acting policy: normalize the observation, step the network, filter the actions.

use std::fmt;

use crate::arch::{Architecture, HISTORY_LEN};
use crate::filter::ActionFilter;
use crate::network::{Evaluation, Network};
use crate::normalizer::Normalizer;
use crate::params::{FlatError, PolicyParams, check_flat};
use crate::robot::{JOINT_COUNT, OBS_LEN};

/// Why a step produced no action. The policy's history is unchanged by a
/// refused observation; after `NonFiniteAction` call `reset` before acting again.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ActError {
    /// An observation feature is NaN or infinite.
    NonFiniteObservation {
        /// Index of the observation feature, 0 to 10.
        feature: usize,
        /// Its value.
        value: f32,
    },
    /// A finite observation overflowed during normalization.
    NonFiniteNormalized {
        /// Index of the observation feature, 0 to 10.
        feature: usize,
    },
    /// Extreme inputs overflowed inside the network.
    NonFiniteAction {
        /// Index of the first non-finite action, 0 to 7.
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

/// The index of the first non-finite value. The common all-finite case is one test over
/// the whole array (vectorized, no branch per element); the index only on the error path.
#[inline(always)]
fn first_non_finite<const N: usize>(values: &[f32; N]) -> Option<usize> {
    if values.iter().fold(true, |finite, v| finite & v.is_finite()) {
        return None;
    }
    values.iter().position(|v| !v.is_finite())
}

/// Why parameters could not be swapped into a running policy.
#[derive(Clone, Debug, PartialEq)]
pub enum SwapError {
    /// In-place swaps keep every buffer, so the architecture must be the same;
    /// build a new `Policy` for another one.
    ArchitectureMismatch {
        /// Architecture of the running policy.
        running: Architecture,
        /// Architecture of the parameters offered.
        offered: Architecture,
    },
}

impl fmt::Display for SwapError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::ArchitectureMismatch { running, offered } => write!(
                f,
                "parameters are for {}, the running policy is {}",
                offered.describe(),
                running.describe()
            ),
        }
    }
}

impl std::error::Error for SwapError {}

/// A policy ready to act at 100 Hz. `act` allocates nothing, locks nothing and
/// makes no syscalls; all buffers are created by `new`.
#[derive(Clone, Debug)]
pub struct Policy {
    architecture: Architecture,
    num_params: usize,
    network: Network,
    normalizer: Normalizer,
    filter: Option<ActionFilter>,
    /// The raw observations of the window: lets new weights or a new normalizer
    /// take over mid-episode as if they had seen the whole window. A ring (the
    /// newest in slot `history_newest`), so a step stores one observation
    /// instead of shifting the whole window.
    history: [[f32; OBS_LEN]; HISTORY_LEN],
    history_newest: usize,
    episode_started: bool,
}

impl Policy {
    /// Incremental evaluation, the blob's default action filter.
    pub fn new(params: &PolicyParams) -> Self {
        Self::with_evaluation(params, Evaluation::Incremental)
    }

    /// A policy with the given evaluation and the blob's default action filter, its history empty.
    pub fn with_evaluation(params: &PolicyParams, evaluation: Evaluation) -> Self {
        let mut network = Network::new(params.architecture(), evaluation);
        network.load(params.flat());
        Self {
            architecture: params.architecture().clone(),
            num_params: params.num_params(),
            network,
            normalizer: *params.normalizer(),
            filter: params.action_filter(),
            history: [[0.0; OBS_LEN]; HISTORY_LEN],
            history_newest: 0,
            episode_started: false,
        }
    }

    /// The network's architecture.
    pub fn architecture(&self) -> &Architecture {
        &self.architecture
    }

    /// Network parameters, normalizer excluded.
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
    #[inline]
    pub fn act(&mut self, observation: &[f32; OBS_LEN]) -> Result<[f32; JOINT_COUNT], ActError> {
        let normalized = self.normalize(observation)?;
        let first = self.record(observation);
        let actions = self.network.step(&normalized, first);
        self.finish(actions)
    }

    /// `a.act(observations[0])` and `b.act(observations[1])`, bit for bit (results,
    /// errors and the state each policy is left in). When both are incremental CNNs of
    /// the same architecture (the weights may differ) and both observations are valid,
    /// the two networks are evaluated side by side: a step is bound by the latency of
    /// its dependency chains, so two interleaved steps cost little more than one. The
    /// trainer's rollouts step two episodes this way.
    #[inline]
    pub fn act_pair(
        a: &mut Policy,
        b: &mut Policy,
        observations: [&[f32; OBS_LEN]; 2],
    ) -> [Result<[f32; JOINT_COUNT], ActError>; 2] {
        if !a.network.pairable(&b.network) {
            return [a.act(observations[0]), b.act(observations[1])];
        }
        let (normalized_a, normalized_b) =
            match (a.normalize(observations[0]), b.normalize(observations[1])) {
                (Ok(x), Ok(y)) => (x, y),
                // The rare refused observation: the separate calls give the same
                // results and leave the same state.
                _ => return [a.act(observations[0]), b.act(observations[1])],
            };
        let first = [a.record(observations[0]), b.record(observations[1])];
        let [actions_a, actions_b] = Network::step_pair(
            &mut a.network,
            &mut b.network,
            [&normalized_a, &normalized_b],
            first,
        );
        [a.finish(actions_a), b.finish(actions_b)]
    }

    /// The normalized observation, or why it is refused (the policy is unchanged).
    #[inline(always)]
    fn normalize(&self, observation: &[f32; OBS_LEN]) -> Result<[f32; OBS_LEN], ActError> {
        if let Some(feature) = first_non_finite(observation) {
            return Err(ActError::NonFiniteObservation {
                feature,
                value: observation[feature],
            });
        }
        let normalized = self.normalizer.apply(observation);
        if let Some(feature) = first_non_finite(&normalized) {
            return Err(ActError::NonFiniteNormalized { feature });
        }
        Ok(normalized)
    }

    /// Stores an accepted observation in the window; whether it starts the episode.
    #[inline(always)]
    fn record(&mut self, observation: &[f32; OBS_LEN]) -> bool {
        let first = !self.episode_started;
        if first {
            self.history = [*observation; HISTORY_LEN];
        } else {
            self.history_newest = (self.history_newest + 1) % HISTORY_LEN;
            self.history[self.history_newest] = *observation;
        }
        self.episode_started = true;
        first
    }

    /// Checks the network's actions and runs them through the action filter.
    #[inline(always)]
    fn finish(&mut self, actions: [f32; JOINT_COUNT]) -> Result<[f32; JOINT_COUNT], ActError> {
        if let Some(joint) = first_non_finite(&actions) {
            return Err(ActError::NonFiniteAction { joint });
        }
        Ok(match &mut self.filter {
            Some(filter) => filter.apply(&actions),
            None => actions,
        })
    }

    /// Re-parameterizes in place without allocating (the ES inner loop). In
    /// mid-episode the next action is the one the new weights give for the
    /// same observation window.
    pub fn set_flat(&mut self, flat: &[f32]) -> Result<(), FlatError> {
        check_flat(self.num_params, flat)?;
        self.network.load(flat);
        self.rebuild_from_history();
        Ok(())
    }

    /// Replaces the normalizer; in mid-episode the window is re-normalized.
    pub fn set_normalizer(&mut self, normalizer: Normalizer) {
        self.normalizer = normalizer;
        self.rebuild_from_history();
    }

    /// Swaps in another blob of the same architecture without allocating:
    /// weights, normalizer and, if its cutoff differs, the action filter (a new
    /// filter primes at the next step; an unchanged one keeps its state so the
    /// actions stay continuous). The observation window is kept.
    pub fn set_params(&mut self, params: &PolicyParams) -> Result<(), SwapError> {
        if params.architecture() != &self.architecture {
            return Err(SwapError::ArchitectureMismatch {
                running: self.architecture.clone(),
                offered: params.architecture().clone(),
            });
        }
        self.network.load(params.flat());
        self.normalizer = *params.normalizer();
        if self.filter.map(|f| f.cutoff_hz()) != params.action_filter_hz() {
            self.filter = params.action_filter();
        }
        self.rebuild_from_history();
        Ok(())
    }

    fn rebuild_from_history(&mut self) {
        if self.episode_started {
            let oldest = self.history_newest + 1;
            let normalized: [[f32; OBS_LEN]; HISTORY_LEN] = std::array::from_fn(|t| {
                self.normalizer
                    .apply(&self.history[(oldest + t) % HISTORY_LEN])
            });
            self.network.rebuild(&normalized);
        }
    }

    /// The normalizer applied to each observation before the network.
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

    /// The action filter in use (`None`: the network's actions are returned unfiltered).
    pub fn action_filter(&self) -> Option<&ActionFilter> {
        self.filter.as_ref()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::arch::CnnSpec;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// ES parameters at a random scale (large scales saturate the activations) with a
    /// random normalizer, clipped or not.
    fn random_es_params(rng: &mut ChaCha8Rng) -> PolicyParams {
        let mut params = PolicyParams::initialize(Architecture::Cnn(CnnSpec::ES), rng.random());
        let scale = rng.random_range(0.3f32..6.0);
        let flat: Vec<f32> = params.flat().iter().map(|w| w * scale).collect();
        params.set_flat(&flat).unwrap();
        params.set_normalizer(random_normalizer(rng));
        params
    }

    fn random_normalizer(rng: &mut ChaCha8Rng) -> Normalizer {
        let clip = rng.random_bool(0.5).then_some(3.0);
        Normalizer::new(
            std::array::from_fn(|_| rng.random_range(-0.5f32..0.5)),
            std::array::from_fn(|_| rng.random_range(0.05f32..2.0)),
            clip,
        )
        .unwrap()
    }

    fn random_observation(rng: &mut ChaCha8Rng) -> [f32; OBS_LEN] {
        std::array::from_fn(|_| match rng.random_range(0..50) {
            0 => f32::NAN,
            1 => rng.random_range(-1e30f32..1e30),
            _ => rng.random_range(-3.0f32..3.0),
        })
    }

    /// A policy on the generic CNN code, whatever `Policy::new` picks for the architecture.
    fn generic(params: &PolicyParams) -> Policy {
        let mut policy = Policy::new(params);
        policy.network = Network::generic(params.architecture(), Evaluation::Incremental);
        policy.network.load(params.flat());
        policy
    }

    fn bits(result: Result<[f32; JOINT_COUNT], ActError>) -> Result<[u32; JOINT_COUNT], String> {
        result
            .map(|a| a.map(f32::to_bits))
            .map_err(|e| e.to_string())
    }

    /// The fixed-size ES path against the generic column code: single and paired steps,
    /// episode starts, refused observations and every kind of mid-episode swap.
    #[test]
    fn the_fixed_es_path_equals_the_generic_one_bit_for_bit() {
        let mut rng = ChaCha8Rng::seed_from_u64(4242);
        let mut compared = 0usize;
        for trial in 0..60 {
            let (params_a, params_b) = (random_es_params(&mut rng), random_es_params(&mut rng));
            let mut fixed = [Policy::new(&params_a), Policy::new(&params_b)];
            assert!(fixed.iter().all(|p| matches!(p.network, Network::Es(_))));
            let mut reference = [generic(&params_a), generic(&params_b)];
            assert!(
                reference
                    .iter()
                    .all(|p| matches!(p.network, Network::Cnn(_)))
            );
            for _episode in 0..4 {
                for policy in fixed.iter_mut().chain(&mut reference) {
                    policy.reset();
                }
                for step in 0..rng.random_range(1..80) {
                    let which = rng.random_range(0..2);
                    match rng.random_range(0..40) {
                        0 => {
                            let params = random_es_params(&mut rng);
                            fixed[which].set_params(&params).unwrap();
                            reference[which].set_params(&params).unwrap();
                        }
                        1 => {
                            let flat = random_es_params(&mut rng).flat().to_vec();
                            fixed[which].set_flat(&flat).unwrap();
                            reference[which].set_flat(&flat).unwrap();
                        }
                        2 => {
                            let normalizer = random_normalizer(&mut rng);
                            fixed[which].set_normalizer(normalizer);
                            reference[which].set_normalizer(normalizer);
                        }
                        _ => {}
                    }
                    let observations = [random_observation(&mut rng), random_observation(&mut rng)];
                    let (expected, found) = if rng.random_bool(0.7) {
                        let [ra, rb] = &mut reference;
                        let [fa, fb] = &mut fixed;
                        (
                            Policy::act_pair(ra, rb, [&observations[0], &observations[1]]),
                            Policy::act_pair(fa, fb, [&observations[0], &observations[1]]),
                        )
                    } else {
                        let single = |policies: &mut [Policy; 2]| {
                            [
                                policies[0].act(&observations[0]),
                                policies[1].act(&observations[1]),
                            ]
                        };
                        (single(&mut reference), single(&mut fixed))
                    };
                    for n in 0..2 {
                        let (expected, found) = (bits(expected[n]), bits(found[n]));
                        assert_eq!(found, expected, "trial {trial} step {step} policy {n}");
                        if found
                            .as_ref()
                            .is_err_and(|e| e.contains("network overflow"))
                        {
                            fixed[n].reset();
                            reference[n].reset();
                        }
                        compared += found.is_ok() as usize;
                    }
                }
            }
        }
        // Most steps produced actions (the comparison is not only of refusals).
        assert!(compared > 60 * 4 * 60, "{compared} actions compared");
    }
}
