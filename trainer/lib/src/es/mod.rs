//! Evolution strategies as an ask/tell core over explicit seeds (evosax style).
//!
//! `EsState` is plain data. `ask` names the perturbations of an update by seeds; whoever runs
//! the rollouts regenerates the vectors from those seeds, so only seeds and returns ever
//! cross a worker boundary. `tell` turns the returns into the Gaussian-smoothing gradient
//! estimate of the paper, grad F_sigma(theta) ~ 1/(2 b sigma) sum_k (R+_k - R-_k) g_k over the
//! kept antithetic pairs, and takes one optimizer step.

/// Perturbation vectors regenerated from (key, index) seeds.
pub mod noise;
/// Gradient-ascent steps (SGD, Adam) and their state.
pub mod optimizer;
/// Return shaping and top-b direction filtering.
pub mod shaping;

use serde::{Deserialize, Serialize};

pub use noise::{Perturbations, perturb};
pub use optimizer::{OptimizerConfig, OptimizerState};
use rally_policy::ObsStats;
pub use shaping::Shaping;

/// ES settings (the `[es]` table of an experiment).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EsConfig {
    /// N: antithetic direction pairs per update.
    pub directions: usize,
    /// Noise scale sigma of the Gaussian smoothing.
    pub sigma: f64,
    /// Rollouts per perturbation (and sign); their returns are averaged.
    pub repeats: usize,
    /// b: the directions kept by top-b filtering (b = N keeps all).
    pub top_directions: usize,
    /// How the returns are transformed before the gradient estimate (TOML `shaping`).
    pub shaping: Shaping,
    /// Orthogonalize the N directions of an update (Choromanski et al. 2018; needs N <=
    /// parameter count); default off.
    #[serde(default)]
    pub orthogonal: bool,
    /// The gradient-ascent step (TOML `[es.optimizer]`, `kind = "sgd"` or `"adam"`).
    pub optimizer: OptimizerConfig,
    /// L2 coefficient pulling theta towards 0 (0 = off).
    #[serde(default)]
    pub weight_decay: f64,
    /// Normalize observations by running statistics of the training rollouts.
    pub state_normalization: bool,
}

impl EsConfig {
    /// The `[es]` of an experiment that does not run ES (PPO): the paper's ES settings, so
    /// it passes the checks; nothing reads it.
    pub fn placeholder() -> Self {
        Self {
            directions: 125,
            sigma: 0.03,
            repeats: 6,
            top_directions: 125,
            shaping: Shaping::Standardize,
            orthogonal: false,
            optimizer: OptimizerConfig::Sgd {
                learning_rate: 0.01,
            },
            weight_decay: 0.0,
            state_normalization: true,
        }
    }
}

/// Everything that evolves during a run, as plain serializable data.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EsState {
    /// The policy's flat parameters.
    pub theta: Vec<f32>,
    /// The optimizer's moments, matching `optimizer` of the config.
    pub optimizer: OptimizerState,
    /// Updates done so far.
    pub update: u64,
    /// Observation statistics of all training rollouts so far (frozen within an update).
    pub obs_stats: ObsStats,
}

impl EsState {
    /// The state before the first update: `theta` as given, fresh optimizer state, no
    /// observation statistics.
    pub fn new(config: &EsConfig, theta: Vec<f32>) -> Self {
        Self {
            optimizer: config.optimizer.initial_state(theta.len()),
            theta,
            update: 0,
            obs_stats: ObsStats::default(),
        }
    }
}

/// Names one perturbation direction: the vector is regenerated from these two numbers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct DirectionSeed {
    /// The update's perturbation key (`seeds::es_key` of run seed and update).
    pub key: u64,
    /// The direction's index among the update's N.
    pub index: u32,
}

/// Mean returns of one direction's positive and negative perturbation.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct DirectionReturns {
    /// Mean return of the episodes run at theta + sigma * direction.
    pub plus: f64,
    /// Mean return of the episodes run at theta - sigma * direction.
    pub minus: f64,
}

/// Why `tell` refused an update.
#[derive(Debug, Clone, PartialEq)]
pub enum TellError {
    /// There are not as many returns as direction seeds.
    CountMismatch {
        /// Direction seeds given.
        seeds: usize,
        /// Returns given.
        returns: usize,
    },
    /// The direction seeds do not all share one key.
    MixedKeys,
    /// A seed names a direction index beyond `directions`.
    UnknownDirection {
        /// The offending direction index.
        direction: u32,
    },
    /// A direction's plus or minus return is NaN or infinite.
    NonFiniteReturn {
        /// The offending direction index.
        direction: u32,
    },
    /// The step made some parameter NaN or infinite.
    NonFiniteParameters,
    /// The optimizer state's kind or length does not match the configuration.
    OptimizerMismatch,
}

impl std::fmt::Display for TellError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            TellError::CountMismatch { seeds, returns } => {
                write!(f, "{seeds} direction seeds but {returns} returns")
            }
            TellError::MixedKeys => write!(f, "direction seeds come from different updates"),
            TellError::UnknownDirection { direction } => {
                write!(
                    f,
                    "direction seed {direction} is beyond the configured directions"
                )
            }
            TellError::NonFiniteReturn { direction } => {
                write!(f, "direction {direction} has a non-finite return")
            }
            TellError::NonFiniteParameters => {
                write!(f, "the update made the parameters non-finite")
            }
            TellError::OptimizerMismatch => {
                write!(
                    f,
                    "optimizer state does not match the optimizer configuration"
                )
            }
        }
    }
}

impl std::error::Error for TellError {}

/// The seeds of the N directions of an update with perturbation key `key`.
pub fn ask(config: &EsConfig, key: u64) -> Vec<DirectionSeed> {
    (0..config.directions as u32)
        .map(|index| DirectionSeed { key, index })
        .collect()
}

/// Owns the reusable buffers of the update (perturbation vectors, gradient, shaping scratch).
#[derive(Debug, Default)]
pub struct EsPipeline {
    perturbations: Perturbations,
    gradient: Vec<f64>,
    kept: Vec<usize>,
    shaped: Vec<f64>,
    plus: Vec<f64>,
    minus: Vec<f64>,
}

impl EsPipeline {
    /// The perturbation vectors named by `key` (regenerated only when the key changes).
    pub fn perturbations(&mut self, config: &EsConfig, key: u64, dim: usize) -> &Perturbations {
        self.perturbations
            .regenerate(key, config.directions, dim, config.orthogonal);
        &self.perturbations
    }

    /// Only directions `rows` of `key` (a rank's share; see
    /// [`Perturbations::regenerate_rows`]).
    pub fn perturbations_rows(
        &mut self,
        config: &EsConfig,
        key: u64,
        dim: usize,
        rows: impl IntoIterator<Item = usize>,
    ) -> &Perturbations {
        self.perturbations
            .regenerate_rows(key, config.directions, dim, config.orthogonal, rows);
        &self.perturbations
    }

    /// One update: top-b filtering, shaping, gradient estimate, optimizer step, and the
    /// observation statistics of this update's rollouts merged in.
    pub fn tell(
        &mut self,
        config: &EsConfig,
        state: &EsState,
        seeds: &[DirectionSeed],
        returns: &[DirectionReturns],
        rollout_obs_stats: &ObsStats,
    ) -> Result<EsState, TellError> {
        if seeds.len() != returns.len() {
            return Err(TellError::CountMismatch {
                seeds: seeds.len(),
                returns: returns.len(),
            });
        }
        let Some(first) = seeds.first() else {
            return Ok(state.clone());
        };
        if seeds.iter().any(|s| s.key != first.key) {
            return Err(TellError::MixedKeys);
        }
        if let Some((seed, _)) = seeds
            .iter()
            .zip(returns)
            .find(|(_, r)| !r.plus.is_finite() || !r.minus.is_finite())
        {
            return Err(TellError::NonFiniteReturn {
                direction: seed.index,
            });
        }
        if let Some(seed) = seeds.iter().find(|s| s.index as usize >= config.directions) {
            return Err(TellError::UnknownDirection {
                direction: seed.index,
            });
        }
        let dim = state.theta.len();
        self.plus.clear();
        self.plus.extend(returns.iter().map(|r| r.plus));
        self.minus.clear();
        self.minus.extend(returns.iter().map(|r| r.minus));
        shaping::top_directions(
            &self.plus,
            &self.minus,
            config.top_directions,
            &mut self.kept,
        );
        let kept = self.kept.len();
        // Only the kept directions' vectors enter the step (already there when this
        // process ran every rollout; a distributed rank 0 has only its own share).
        self.perturbations.regenerate_rows(
            first.key,
            config.directions,
            dim,
            config.orthogonal,
            self.kept.iter().map(|&k| seeds[k].index as usize),
        );

        // Shape the 2b kept returns together: [plus of kept..., minus of kept...].
        self.shaped.clear();
        self.shaped.extend(self.kept.iter().map(|&k| self.plus[k]));
        self.shaped.extend(self.kept.iter().map(|&k| self.minus[k]));
        shaping::shape(config.shaping, &mut self.shaped);

        self.gradient.clear();
        self.gradient.resize(dim, 0.0);
        let scale = 1.0 / (2.0 * kept as f64 * config.sigma);
        for (slot, &k) in self.kept.iter().enumerate() {
            let weight = (self.shaped[slot] - self.shaped[kept + slot]) * scale;
            let direction = self.perturbations.direction(seeds[k].index as usize);
            for (g, &d) in self.gradient.iter_mut().zip(direction) {
                *g += weight * f64::from(d);
            }
        }
        if config.weight_decay != 0.0 {
            for (g, &t) in self.gradient.iter_mut().zip(&state.theta) {
                *g -= config.weight_decay * f64::from(t);
            }
        }

        let mut next = state.clone();
        optimizer::ascend(
            &config.optimizer,
            &mut next.optimizer,
            &mut next.theta,
            &self.gradient,
        )
        .map_err(|_| TellError::OptimizerMismatch)?;
        if next.theta.iter().any(|t| !t.is_finite()) {
            return Err(TellError::NonFiniteParameters);
        }
        next.update += 1;
        next.obs_stats.merge(rollout_obs_stats);
        Ok(next)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(shaping: Shaping, orthogonal: bool, top: usize) -> EsConfig {
        EsConfig {
            directions: 8,
            sigma: 0.05,
            repeats: 1,
            top_directions: top,
            shaping,
            orthogonal,
            optimizer: OptimizerConfig::Adam {
                learning_rate: 0.05,
                beta1: 0.9,
                beta2: 0.999,
                epsilon: 1e-8,
            },
            weight_decay: 0.0,
            state_normalization: false,
        }
    }

    /// A smooth objective with its maximum at theta = (1, -2, 0.5, ...).
    fn objective(theta: &[f32]) -> f64 {
        theta
            .iter()
            .enumerate()
            .map(|(i, &t)| -(f64::from(t) - target(i)).powi(2))
            .sum()
    }

    fn target(i: usize) -> f64 {
        [1.0, -2.0, 0.5, 0.0, 1.5, -0.5, 0.25, -1.0, 2.0, 0.75][i % 10]
    }

    fn optimize(config: &EsConfig, updates: u64) -> EsState {
        let mut pipeline = EsPipeline::default();
        let mut state = EsState::new(config, vec![0.0; 20]);
        let mut candidate = vec![0.0f32; 20];
        for update in 0..updates {
            let key = crate::seeds::es_key(9, update);
            let seeds = ask(config, key);
            let perturbations = pipeline.perturbations(config, key, 20);
            let returns: Vec<_> = seeds
                .iter()
                .map(|s| {
                    let d = perturbations.direction(s.index as usize);
                    perturb(&state.theta, d, config.sigma, 1.0, &mut candidate);
                    let plus = objective(&candidate);
                    perturb(&state.theta, d, config.sigma, -1.0, &mut candidate);
                    DirectionReturns {
                        plus,
                        minus: objective(&candidate),
                    }
                })
                .collect();
            state = pipeline
                .tell(config, &state, &seeds, &returns, &ObsStats::default())
                .unwrap();
        }
        state
    }

    #[test]
    fn every_variant_climbs_a_quadratic() {
        let start = objective(&[0.0; 20]);
        for shaping in [Shaping::None, Shaping::Standardize, Shaping::CenteredRank] {
            for orthogonal in [false, true] {
                for top in [8, 4] {
                    let c = config(shaping, orthogonal, top);
                    let end = objective(&optimize(&c, 300).theta);
                    assert!(
                        end > 0.05 * start,
                        "{shaping:?} orthogonal={orthogonal} top={top}: {start} -> {end}"
                    );
                }
            }
        }
    }

    #[test]
    fn sgd_variant_climbs_too() {
        let mut c = config(Shaping::Standardize, false, 8);
        c.optimizer = OptimizerConfig::Sgd {
            learning_rate: 0.002,
        };
        let start = objective(&[0.0; 20]);
        let end = objective(&optimize(&c, 300).theta);
        assert!(end > 0.1 * start, "{start} -> {end}");
    }

    #[test]
    fn the_same_seeds_give_bit_identical_states() {
        let c = config(Shaping::CenteredRank, true, 4);
        assert_eq!(optimize(&c, 20), optimize(&c, 20));
    }

    #[test]
    fn gradient_estimate_points_uphill_on_a_linear_objective() {
        // F(theta) = sum(theta): the estimate must have positive projection on (1, ..., 1).
        let c = config(Shaping::None, false, 8);
        let mut pipeline = EsPipeline::default();
        let state = EsState::new(
            &EsConfig {
                optimizer: OptimizerConfig::Sgd { learning_rate: 1.0 },
                ..c.clone()
            },
            vec![0.0; 20],
        );
        let key = 77;
        let seeds = ask(&c, key);
        let p = pipeline.perturbations(&c, key, 20).clone();
        let returns: Vec<_> = seeds
            .iter()
            .map(|s| {
                let sum: f64 = p
                    .direction(s.index as usize)
                    .iter()
                    .map(|&d| f64::from(d))
                    .sum();
                DirectionReturns {
                    plus: c.sigma * sum,
                    minus: -c.sigma * sum,
                }
            })
            .collect();
        let sgd = EsConfig {
            optimizer: OptimizerConfig::Sgd { learning_rate: 1.0 },
            ..c
        };
        let next = pipeline
            .tell(&sgd, &state, &seeds, &returns, &ObsStats::default())
            .unwrap();
        let projection: f64 = next.theta.iter().map(|&t| f64::from(t)).sum();
        assert!(projection > 0.0);
        assert_eq!(next.update, 1);
    }

    #[test]
    fn bad_returns_are_refused_with_typed_errors() {
        let c = config(Shaping::Standardize, false, 8);
        let state = EsState::new(&c, vec![0.0; 20]);
        let mut pipeline = EsPipeline::default();
        let seeds = ask(&c, 1);
        let mut returns = vec![
            DirectionReturns {
                plus: 1.0,
                minus: 0.0
            };
            8
        ];
        let none = ObsStats::default();
        assert_eq!(
            pipeline.tell(&c, &state, &seeds, &returns[..3], &none),
            Err(TellError::CountMismatch {
                seeds: 8,
                returns: 3
            })
        );
        returns[5].minus = f64::NAN;
        assert_eq!(
            pipeline.tell(&c, &state, &seeds, &returns, &none),
            Err(TellError::NonFiniteReturn { direction: 5 })
        );
        let mut mixed = seeds.clone();
        mixed[2].key = 2;
        returns[5].minus = 0.0;
        let mut beyond = seeds.clone();
        beyond[7].index = 8;
        assert_eq!(
            pipeline.tell(&c, &state, &beyond, &returns, &none),
            Err(TellError::UnknownDirection { direction: 8 })
        );
        assert_eq!(
            pipeline.tell(&c, &state, &mixed, &returns, &none),
            Err(TellError::MixedKeys)
        );
    }

    #[test]
    fn rollout_statistics_are_merged_into_the_state() {
        let c = config(Shaping::Standardize, false, 8);
        let state = EsState::new(&c, vec![0.0; 20]);
        let mut stats = ObsStats::default();
        stats.push(&[1.0; crate::OBS_LEN]).unwrap();
        let seeds = ask(&c, 3);
        let returns = vec![
            DirectionReturns {
                plus: 0.0,
                minus: 0.0
            };
            8
        ];
        let next = EsPipeline::default()
            .tell(&c, &state, &seeds, &returns, &stats)
            .unwrap();
        assert_eq!(next.obs_stats.count(), 1);
    }
}
