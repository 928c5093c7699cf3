//! Gradient-ascent steps: plain SGD and Adam, with the moments as plain serializable data.

use serde::{Deserialize, Serialize};

/// ES's gradient-ascent step (TOML `[es.optimizer]`, tagged by `kind`: `sgd` or `adam`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum OptimizerConfig {
    /// Plain gradient ascent: theta += learning_rate * gradient.
    Sgd {
        /// Step size per unit of gradient.
        learning_rate: f64,
    },
    /// Adam (Kingma and Ba 2015), as ascent, with bias correction.
    Adam {
        /// Step size: a parameter moves by at most about this much per step.
        learning_rate: f64,
        /// Decay of the first-moment average; default 0.9.
        #[serde(default = "default_beta1")]
        beta1: f64,
        /// Decay of the second-moment average; default 0.999.
        #[serde(default = "default_beta2")]
        beta2: f64,
        /// Added to the root of the second moment to avoid division by 0; default 1e-8.
        #[serde(default = "default_epsilon")]
        epsilon: f64,
    },
}

fn default_beta1() -> f64 {
    0.9
}
fn default_beta2() -> f64 {
    0.999
}
fn default_epsilon() -> f64 {
    1e-8
}

impl OptimizerConfig {
    /// The step size of either kind.
    pub fn learning_rate(&self) -> f64 {
        match *self {
            OptimizerConfig::Sgd { learning_rate }
            | OptimizerConfig::Adam { learning_rate, .. } => learning_rate,
        }
    }

    /// The state of a fresh run with `dim` parameters (Adam: zero moments, step 0).
    pub fn initial_state(&self, dim: usize) -> OptimizerState {
        match self {
            OptimizerConfig::Sgd { .. } => OptimizerState::Sgd,
            OptimizerConfig::Adam { .. } => OptimizerState::Adam {
                steps: 0,
                first_moment: vec![0.0; dim],
                second_moment: vec![0.0; dim],
            },
        }
    }
}

/// The optimizer's evolving state, stored in checkpoints.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum OptimizerState {
    /// SGD keeps nothing.
    Sgd,
    /// Adam's moment estimates.
    Adam {
        /// Steps taken, for the bias correction.
        steps: u64,
        /// Running mean of the gradient, per parameter.
        first_moment: Vec<f64>,
        /// Running mean of the squared gradient, per parameter.
        second_moment: Vec<f64>,
    },
}

/// The optimizer state does not match its configuration (e.g. a checkpoint from another run).
#[derive(Debug, Clone, PartialEq)]
pub struct OptimizerMismatch;

/// One ascent step `theta += step(gradient)`.
pub fn ascend(
    config: &OptimizerConfig,
    state: &mut OptimizerState,
    theta: &mut [f32],
    gradient: &[f64],
) -> Result<(), OptimizerMismatch> {
    match (config, state) {
        (OptimizerConfig::Sgd { learning_rate }, OptimizerState::Sgd) => {
            for (t, g) in theta.iter_mut().zip(gradient) {
                *t = (f64::from(*t) + learning_rate * g) as f32;
            }
            Ok(())
        }
        (
            &OptimizerConfig::Adam {
                learning_rate,
                beta1,
                beta2,
                epsilon,
            },
            OptimizerState::Adam {
                steps,
                first_moment,
                second_moment,
            },
        ) if first_moment.len() == theta.len() && second_moment.len() == theta.len() => {
            *steps += 1;
            let bias1 = 1.0 - beta1.powf(*steps as f64);
            let bias2 = 1.0 - beta2.powf(*steps as f64);
            for (((t, g), m), v) in theta
                .iter_mut()
                .zip(gradient)
                .zip(first_moment.iter_mut())
                .zip(second_moment.iter_mut())
            {
                *m = beta1 * *m + (1.0 - beta1) * g;
                *v = beta2 * *v + (1.0 - beta2) * g * g;
                let step = learning_rate * (*m / bias1) / ((*v / bias2).sqrt() + epsilon);
                *t = (f64::from(*t) + step) as f32;
            }
            Ok(())
        }
        _ => Err(OptimizerMismatch),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sgd_moves_along_the_gradient_by_the_learning_rate() {
        let config = OptimizerConfig::Sgd { learning_rate: 0.5 };
        let mut state = config.initial_state(2);
        let mut theta = [1.0f32, -1.0];
        ascend(&config, &mut state, &mut theta, &[2.0, -4.0]).unwrap();
        assert_eq!(theta, [2.0, -3.0]);
    }

    #[test]
    fn adam_first_step_is_learning_rate_times_sign() {
        let config = OptimizerConfig::Adam {
            learning_rate: 0.01,
            beta1: 0.9,
            beta2: 0.999,
            epsilon: 1e-8,
        };
        let mut state = config.initial_state(3);
        let mut theta = [0.0f32; 3];
        ascend(&config, &mut state, &mut theta, &[100.0, -0.001, 0.0]).unwrap();
        assert!((theta[0] - 0.01).abs() < 1e-6);
        assert!((theta[1] + 0.01).abs() < 1e-4);
        assert_eq!(theta[2], 0.0);
        let OptimizerState::Adam { steps, .. } = state else {
            panic!("adam state expected")
        };
        assert_eq!(steps, 1);
    }

    #[test]
    fn adam_climbs_a_quadratic() {
        let config = OptimizerConfig::Adam {
            learning_rate: 0.05,
            beta1: 0.9,
            beta2: 0.999,
            epsilon: 1e-8,
        };
        let mut state = config.initial_state(2);
        let mut theta = [3.0f32, -2.0];
        for _ in 0..500 {
            let gradient = [-2.0 * f64::from(theta[0]), -2.0 * f64::from(theta[1])];
            ascend(&config, &mut state, &mut theta, &gradient).unwrap();
        }
        assert!(theta[0].abs() < 0.05 && theta[1].abs() < 0.05, "{theta:?}");
    }

    #[test]
    fn mismatched_state_is_refused() {
        let config = OptimizerConfig::Sgd { learning_rate: 0.1 };
        let mut state = OptimizerState::Adam {
            steps: 0,
            first_moment: vec![0.0; 2],
            second_moment: vec![0.0; 2],
        };
        assert_eq!(
            ascend(&config, &mut state, &mut [0.0; 2], &[1.0; 2]),
            Err(OptimizerMismatch)
        );
    }
}
