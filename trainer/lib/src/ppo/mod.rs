//! Proximal policy optimization (Schulman et al. 2017) for the paper's PPO rows, with the
//! continuous-control implementation details of CleanRL's `ppo_continuous_action`, each
//! named where it happens (docs/TRAINER.md, "PPO", says which and why):
//!
//! - D1 Gaussian policy head: mean = the gated CNN's output (in [-1, 1]), a learned,
//!   state-independent log-std per joint ([`model`]).
//! - D2 a separate value network: the same gated CNN, linear head to one output.
//! - D3 orthogonal initialization: hidden layers gain sqrt(2), the policy's output layer
//!   0.01, the value head 1, biases 0 ([`orthogonal_init`]).
//! - D4 observation normalization: ES's state normalizer, frozen within an update
//!   (`ppo.state_normalization`).
//! - D5 reward scaling: rewards divided by the running std of the discounted return
//!   (`ppo.reward_scaling`, [`ReturnScaler`]).
//! - D6 GAE(gamma, lambda) advantages and returns = advantages + values ([`gae`]).
//! - D7 minibatch epochs over a fresh shuffle per epoch, advantages normalized per
//!   minibatch (`ppo.normalize_advantages`).
//! - D8 the clipped surrogate objective; optional value clipping (`ppo.value_clip`);
//!   optional entropy bonus (`ppo.entropy_coef`) ([`model::loss`]).
//! - D9 global gradient-norm clipping (`ppo.max_grad_norm`), Adam with epsilon 1e-5
//!   ([`Adam`]), the learning rate annealed linearly to 0 (`ppo.anneal_lr`).
//! - D10 actions sampled unclipped (their log-probability is of the sampled value),
//!   clipped to [-1, 1] only when sent to the robot.
//!
//! Every random number comes from the run seed: an episode's throw from
//! `seeds::train_episode(seed, update, episode, 0)`, its action noise from a ChaCha8
//! stream of (seed, update, episode), each epoch's shuffle from (seed, update, epoch).
//! Episodes are gathered by index, so a run is the same on any number of threads.

/// PPO's policy and value networks on candle, and the loss.
pub mod model;

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use rally_contract::robot::{JOINT_COUNT, OBS_LEN};
use rally_policy::{
    Architecture, CnnSpec, HISTORY_LEN, Normalizer, ObsStats, ObsSums, Policy, PolicyParams,
    Provenance, actions_to_velocities,
};

use crate::checkpoint::BestPolicy;
use crate::config::Experiment;
use crate::es::noise::fill_standard_normal;
use crate::metrics_log::{MetricsLog, UpdateMetrics};
use crate::rewards::{RewardThresholds, RewardWeights};
use crate::rollout::{Environment, EnvironmentError, EpisodeOutcome, Job, Worker, WorkerPool};
use crate::seeds;
use crate::train::{PolicyError, RunEnd, TrainError, summarize};
use model::{Layout, LossCoefficients, LossParts, MinibatchTensors, Model, ModelError};

/// The checkpoint format of a PPO run (RUN/checkpoints/latest.json).
pub const PPO_CHECKPOINT_FORMAT: u32 = 1;
/// Bounds on the `[ppo]` table, so a typo cannot ask for a run that cannot fit in memory.
pub const MAX_EPISODES_PER_UPDATE: usize = 20_000;
/// Most `ppo.epochs`.
pub const MAX_EPOCHS: usize = 100;
/// Most `ppo.minibatches`.
pub const MAX_MINIBATCHES: usize = 4096;

const DOMAIN_NOISE: u64 = 0x5050_4F4E_4F49; // "PPONOI"
const DOMAIN_SHUFFLE: u64 = 0x5050_4F53_4846; // "PPOSHF"
const DOMAIN_INIT: u64 = 0x5050_4F49_4E49; // "PPOINI"

fn yes() -> bool {
    true
}
fn default_adam_epsilon() -> f64 {
    1e-5
}

/// The `[ppo]` table of an experiment (with `algorithm = "ppo"`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PpoConfig {
    /// Whole episodes (ball throws) collected per update.
    pub episodes_per_update: usize,
    /// Passes over the update's samples.
    pub epochs: usize,
    /// Minibatches per epoch (the samples are split evenly, the remainder spread).
    pub minibatches: usize,
    /// Adam's step size (at the first update when annealed), > 0.
    pub learning_rate: f64,
    /// D9: anneal the learning rate linearly to 0 over `training.updates`.
    #[serde(default = "yes")]
    pub anneal_lr: bool,
    /// Discount per control step, in [0, 1].
    pub gamma: f64,
    /// GAE lambda, in [0, 1].
    pub gae_lambda: f64,
    /// Surrogate clip epsilon.
    pub clip: f64,
    /// D8: clip the value change to +-this (absent: unclipped value loss).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub value_clip: Option<f64>,
    /// Weight of the value loss in the total loss, >= 0.
    pub value_coef: f64,
    /// D8: entropy bonus coefficient (0 = none).
    #[serde(default)]
    pub entropy_coef: f64,
    /// D9: global gradient norm bound.
    pub max_grad_norm: f64,
    /// D1: initial log-std of every joint's action noise.
    pub init_log_std: f64,
    /// D7.
    #[serde(default = "yes")]
    pub normalize_advantages: bool,
    /// D5.
    #[serde(default = "yes")]
    pub reward_scaling: bool,
    /// D4.
    #[serde(default = "yes")]
    pub state_normalization: bool,
    /// D2: the value network's three channel counts (gating as the policy's).
    pub value_channels: Vec<usize>,
    /// D9: Adam's epsilon; default 1e-5 (CleanRL's).
    #[serde(default = "default_adam_epsilon")]
    pub adam_epsilon: f64,
}

impl PpoConfig {
    /// Value checks; errors name the field.
    pub fn validate(&self, policy_gated: &[bool]) -> Result<(), (String, String)> {
        let fail = |field: &str, message: String| Err((format!("ppo.{field}"), message));
        if !(1..=MAX_EPISODES_PER_UPDATE).contains(&self.episodes_per_update) {
            return fail(
                "episodes_per_update",
                format!(
                    "must be in 1..={MAX_EPISODES_PER_UPDATE}, got {}",
                    self.episodes_per_update
                ),
            );
        }
        if !(1..=MAX_EPOCHS).contains(&self.epochs) {
            return fail(
                "epochs",
                format!("must be in 1..={MAX_EPOCHS}, got {}", self.epochs),
            );
        }
        if !(1..=MAX_MINIBATCHES).contains(&self.minibatches) {
            return fail(
                "minibatches",
                format!("must be in 1..={MAX_MINIBATCHES}, got {}", self.minibatches),
            );
        }
        if self.minibatches > self.episodes_per_update {
            return fail(
                "minibatches",
                format!(
                    "must be at most ppo.episodes_per_update ({}) so no minibatch is empty, got {}",
                    self.episodes_per_update, self.minibatches
                ),
            );
        }
        let positive = [
            ("learning_rate", self.learning_rate),
            ("clip", self.clip),
            ("max_grad_norm", self.max_grad_norm),
            ("adam_epsilon", self.adam_epsilon),
        ];
        for (name, value) in positive {
            if !(value > 0.0 && value.is_finite()) {
                return fail(name, format!("must be > 0, got {value}"));
            }
        }
        if let Some(v) = self.value_clip
            && !(v > 0.0 && v.is_finite())
        {
            return fail("value_clip", format!("must be > 0, got {v}"));
        }
        for (name, value) in [
            ("value_coef", self.value_coef),
            ("entropy_coef", self.entropy_coef),
        ] {
            if !(value >= 0.0 && value.is_finite()) {
                return fail(name, format!("must be >= 0, got {value}"));
            }
        }
        for (name, value) in [("gamma", self.gamma), ("gae_lambda", self.gae_lambda)] {
            if !(0.0..=1.0).contains(&value) {
                return fail(name, format!("must be in [0, 1], got {value}"));
            }
        }
        if !(-10.0..=2.0).contains(&self.init_log_std) {
            return fail(
                "init_log_std",
                format!("must be in [-10, 2], got {}", self.init_log_std),
            );
        }
        if let Err(e) = CnnSpec::new(&self.value_channels, policy_gated) {
            return fail("value_channels", e.to_string());
        }
        Ok(())
    }
}

/// D6: GAE over one episode that ends in a terminal state (the value after it is 0).
/// Returns (advantages, returns = advantages + values).
pub fn gae(rewards: &[f64], values: &[f64], gamma: f64, lambda: f64) -> (Vec<f64>, Vec<f64>) {
    assert_eq!(rewards.len(), values.len());
    let n = rewards.len();
    let mut advantages = vec![0.0; n];
    let mut next_value = 0.0;
    let mut next_advantage = 0.0;
    for t in (0..n).rev() {
        let delta = rewards[t] + gamma * next_value - values[t];
        next_advantage = delta + gamma * lambda * next_advantage;
        advantages[t] = next_advantage;
        next_value = values[t];
    }
    let returns = advantages.iter().zip(values).map(|(a, v)| a + v).collect();
    (advantages, returns)
}

/// D8, one sample: `max(-A r, -A clip(r, 1 - eps, 1 + eps))` (the loss to minimize).
pub fn clipped_surrogate(ratio: f64, advantage: f64, clip: f64) -> f64 {
    (-advantage * ratio).max(-advantage * ratio.clamp(1.0 - clip, 1.0 + clip))
}

/// D8, one sample: `0.5 (V - R)^2`, or with value clipping
/// `0.5 max((V - R)^2, (V_old + clip(V - V_old, -c, c) - R)^2)`.
pub fn value_loss(value: f64, old_value: f64, ret: f64, value_clip: Option<f64>) -> f64 {
    let unclipped = (value - ret).powi(2);
    match value_clip {
        Some(c) => {
            let clipped = old_value + (value - old_value).clamp(-c, c);
            0.5 * unclipped.max((clipped - ret).powi(2))
        }
        None => 0.5 * unclipped,
    }
}

/// D5: running variance of the discounted return, updated step by step in episode order
/// (the return restarts at 0 each episode); rewards are divided by its std.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReturnScaler {
    /// Control steps observed.
    pub count: u64,
    /// Running mean of the discounted return.
    pub mean: f64,
    /// Running sum of squared deviations (Welford).
    pub m2: f64,
}

impl ReturnScaler {
    /// Counts every step's discounted return of one episode's `rewards`.
    pub fn observe_episode(&mut self, rewards: &[f64], gamma: f64) {
        let mut ret = 0.0;
        for &r in rewards {
            ret = gamma * ret + r;
            self.count += 1;
            let delta = ret - self.mean;
            self.mean += delta / self.count as f64;
            self.m2 += delta * (ret - self.mean);
        }
    }

    /// The factor rewards are multiplied by: 1 / std of the discounted return (1 before two steps).
    pub fn scale(&self) -> f64 {
        let variance = if self.count > 1 {
            self.m2 / (self.count - 1) as f64
        } else {
            1.0
        };
        1.0 / (variance + 1e-8).sqrt()
    }
}

/// D9: Adam (PyTorch's update) over the flat vector.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Adam {
    /// First-moment estimate per parameter.
    pub m: Vec<f32>,
    /// Second-moment estimate per parameter.
    pub v: Vec<f32>,
    /// Steps taken, for the bias correction.
    pub t: u64,
}

impl Adam {
    /// Decay of the first moment (PyTorch's default).
    pub const BETA1: f32 = 0.9;
    /// Decay of the second moment (PyTorch's default).
    pub const BETA2: f32 = 0.999;

    /// Fresh state for `len` parameters.
    pub fn new(len: usize) -> Self {
        Self {
            m: vec![0.0; len],
            v: vec![0.0; len],
            t: 0,
        }
    }

    /// One descent step on `params` (the loss gradient `grad`, step size `lr`).
    pub fn step(&mut self, params: &mut [f32], grad: &[f32], lr: f32, epsilon: f32) {
        self.t += 1;
        let t = self.t as i32;
        let bias1 = 1.0 - Self::BETA1.powi(t);
        let bias2_sqrt = (1.0 - Self::BETA2.powi(t)).sqrt();
        let step_size = lr / bias1;
        for ((p, &g), (m, v)) in params
            .iter_mut()
            .zip(grad)
            .zip(self.m.iter_mut().zip(self.v.iter_mut()))
        {
            *m = Self::BETA1 * *m + (1.0 - Self::BETA1) * g;
            *v = Self::BETA2 * *v + (1.0 - Self::BETA2) * g * g;
            let denominator = v.sqrt() / bias2_sqrt + epsilon;
            *p -= step_size * *m / denominator;
        }
    }
}

/// D9: scales `grad` to global L2 norm at most `max_norm`; returns the norm before.
pub fn clip_grad_norm(grad: &mut [f32], max_norm: f64) -> f64 {
    let norm = grad
        .iter()
        .map(|&g| f64::from(g) * f64::from(g))
        .sum::<f64>()
        .sqrt();
    if norm > max_norm {
        let scale = (max_norm / (norm + 1e-6)) as f32;
        for g in grad.iter_mut() {
            *g *= scale;
        }
    }
    norm
}

/// D3: an orthogonal `rows x cols` matrix times `gain` (Gram-Schmidt on Gaussian rows, or
/// columns when there are more rows than columns), row-major.
pub fn orthogonal(rows: usize, cols: usize, gain: f64, rng: &mut ChaCha8Rng) -> Vec<f32> {
    let (n, m) = if rows <= cols {
        (rows, cols)
    } else {
        (cols, rows)
    };
    // n orthonormal vectors of length m.
    let mut gaussian = vec![0f32; n * m];
    fill_standard_normal(rng, &mut gaussian);
    let mut basis: Vec<Vec<f64>> = Vec::with_capacity(n);
    for i in 0..n {
        let mut v: Vec<f64> = gaussian[i * m..(i + 1) * m]
            .iter()
            .map(|&x| f64::from(x))
            .collect();
        for b in &basis {
            let dot: f64 = v.iter().zip(b).map(|(x, y)| x * y).sum();
            for (x, y) in v.iter_mut().zip(b) {
                *x -= dot * y;
            }
        }
        let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-12);
        v.iter_mut().for_each(|x| *x /= norm);
        basis.push(v);
    }
    let mut out = vec![0f32; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            let value = if rows <= cols {
                basis[r][c]
            } else {
                basis[c][r]
            };
            out[r * cols + c] = (gain * value) as f32;
        }
    }
    out
}

/// D3 for the whole flat vector: every weight orthogonal over (out, in * kernel), biases 0,
/// log-std `init_log_std`.
pub fn orthogonal_init(layout: &Layout, init_log_std: f64, seed: u64) -> Vec<f32> {
    let mut flat = vec![0f32; layout.total];
    let mut rng = ChaCha8Rng::seed_from_u64(seeds::derive(&[seed, DOMAIN_INIT]));
    let hidden = std::f64::consts::SQRT_2;
    let policy_has_head = layout.policy.has_head();
    let fill = |tensors: &[rally_policy::TensorSpec],
                base: usize,
                output_gain: f64,
                has_head: bool,
                flat: &mut Vec<f32>,
                rng: &mut ChaCha8Rng| {
        for t in tensors {
            if !t.name.ends_with(".weight") {
                continue;
            }
            let is_output = if has_head {
                t.name.starts_with("head.")
            } else {
                t.name.starts_with("conv3.")
            };
            let gain = if is_output { output_gain } else { hidden };
            let rows = t.shape[0];
            let cols = t.len() / rows;
            let w = orthogonal(rows, cols, gain, rng);
            flat[base + t.offset..base + t.offset + t.len()].copy_from_slice(&w);
        }
    };
    fill(
        &layout.policy_tensors,
        0,
        0.01,
        policy_has_head,
        &mut flat,
        &mut rng,
    );
    fill(
        &layout.value_tensors,
        layout.value_offset,
        1.0,
        true,
        &mut flat,
        &mut rng,
    );
    for x in &mut flat[layout.log_std_offset..layout.log_std_offset + JOINT_COUNT] {
        *x = init_log_std as f32;
    }
    flat
}

/// Everything that evolves during a PPO run: exact resume restores it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PpoState {
    /// Policy | log-std | value, see [`Layout`].
    pub params: Vec<f32>,
    /// The optimizer's moments over the whole flat vector.
    pub adam: Adam,
    /// Updates done so far.
    pub update: u64,
    /// Observation statistics of all training episodes so far (frozen within an update).
    pub obs_stats: ObsStats,
    /// D5: the running statistics of the discounted return.
    pub returns: ReturnScaler,
}

/// RUN/checkpoints/latest.json of a PPO run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PpoCheckpoint {
    /// [`PPO_CHECKPOINT_FORMAT`] at writing.
    pub format: u32,
    /// Always `"ppo"`: marks the file as a PPO run's checkpoint.
    pub algorithm: String,
    /// The experiment's `name` when the checkpoint was written.
    pub experiment_name: String,
    /// The run seed every random stream derives from.
    pub seed: u64,
    /// Parameters, Adam, update counter and the running statistics.
    pub ppo: PpoState,
    /// Current curriculum stage (0-based).
    pub stage: usize,
    /// The update at which the current stage started.
    pub stage_start_update: u64,
    /// Training episodes so far.
    pub episodes: u64,
    /// Wall time so far over all sessions (s).
    pub wall_s: f64,
    /// The best policy of the current stage by the periodic check, `None` before the first.
    pub best: Option<BestPolicy>,
}

impl PpoCheckpoint {
    /// Writes the checkpoint as JSON to `path` via a temporary file and a rename.
    pub fn save(&self, path: &Path) -> Result<(), TrainError> {
        let text = serde_json::to_string(self).expect("a PPO checkpoint always serializes");
        Ok(crate::checkpoint::write_atomically(path, text.as_bytes())?)
    }

    /// Reads a PPO checkpoint from `path`, rejecting another [`PPO_CHECKPOINT_FORMAT`].
    pub fn load(path: &Path) -> Result<Self, TrainError> {
        let text = std::fs::read_to_string(path).map_err(|error| TrainError::Io {
            path: path.to_owned(),
            error,
        })?;
        let checkpoint: PpoCheckpoint =
            serde_json::from_str(&text).map_err(|e| TrainError::RunDirectory {
                path: path.to_owned(),
                message: format!("not a PPO checkpoint: {e}"),
            })?;
        if checkpoint.format != PPO_CHECKPOINT_FORMAT {
            return Err(TrainError::RunDirectory {
                path: path.to_owned(),
                message: format!(
                    "PPO checkpoint format {}, expected {PPO_CHECKPOINT_FORMAT}",
                    checkpoint.format
                ),
            });
        }
        Ok(checkpoint)
    }
}

/// The PPO networks' shapes of an experiment.
pub fn layout(experiment: &Experiment) -> Result<Layout, TrainError> {
    let ppo = experiment
        .ppo
        .as_ref()
        .ok_or(TrainError::Policy(PolicyError::NoPpoTable))?;
    let Architecture::Cnn(policy) = crate::train::architecture(experiment)? else {
        return Err(TrainError::Policy(PolicyError::PpoNeedsCnn));
    };
    let value = CnnSpec::new(&ppo.value_channels, &policy.gated()).map_err(|error| {
        TrainError::Policy(PolicyError::Architecture {
            field: "ppo.value_channels",
            error,
        })
    })?;
    Ok(Layout::new(policy, value))
}

/// D4: the frozen normalizer of an update (ES's rule, see [`crate::train::normalizer`]).
pub fn normalizer(experiment: &Experiment, stats: &ObsStats) -> Normalizer {
    let mut rule = experiment.clone();
    rule.es.state_normalization = experiment
        .ppo
        .as_ref()
        .is_some_and(|p| p.state_normalization);
    crate::train::normalizer(&rule, stats)
}

/// The policy's mean action as a normal Rally blob: the policy part of the flat vector with
/// the run's normalizer (log-std and value network are training-only).
pub fn export_params(
    experiment: &Experiment,
    layout: &Layout,
    state: &PpoState,
) -> Result<PolicyParams, TrainError> {
    let mut params = PolicyParams::initialize(Architecture::Cnn(layout.policy), 0);
    params.set_flat(&state.params[..layout.policy_len])?;
    params.set_normalizer(normalizer(experiment, &state.obs_stats));
    params.set_provenance(Provenance {
        training_step: Some(state.update),
        parent: None,
    });
    Ok(params)
}

/// One collected episode: per step the normalized window, the sampled action; the return.
pub struct EpisodeData {
    /// Per step the normalized observation window (8 x 11 values, oldest first).
    pub windows: Vec<f32>,
    /// Per step the sampled action (8 values, unclipped: D10).
    pub actions: Vec<f32>,
    /// The episode's outcome and return.
    pub outcome: EpisodeOutcome,
}

impl EpisodeData {
    /// Control steps of the episode.
    pub fn steps(&self) -> usize {
        self.actions.len() / JOINT_COUNT
    }
}

/// One environment and the acting policy (the policy library's forward pass gives the
/// mean action; the Gaussian noise is added here).
pub struct Actor<E> {
    env: E,
    policy: Policy,
}

impl<E: Environment> Actor<E> {
    /// An actor on `env` with the policy of `params`.
    pub fn new(env: E, params: &PolicyParams) -> Self {
        Self {
            env,
            policy: Policy::new(params),
        }
    }

    /// One episode: the throw from `episode_seed`, the action noise from `noise_seed`.
    #[allow(clippy::too_many_arguments)]
    pub fn run_episode(
        &mut self,
        params: &PolicyParams,
        std: &[f32; JOINT_COUNT],
        episode_seed: u64,
        noise_seed: u64,
        weights: &RewardWeights,
        thresholds: &RewardThresholds,
    ) -> Result<EpisodeData, EnvironmentError> {
        self.policy
            .set_params(params)
            .map_err(EnvironmentError::Swap)?;
        self.policy.reset();
        let normalizer = *params.normalizer();
        let mut rng = ChaCha8Rng::seed_from_u64(noise_seed);
        let mut observation = self.env.reset(episode_seed)?;
        let mut sums = ObsSums::new();
        let mut window = [[0f32; OBS_LEN]; HISTORY_LEN];
        let mut windows = Vec::new();
        let mut actions = Vec::new();
        let mut noise = [0f32; JOINT_COUNT];
        let mut first = true;
        loop {
            sums.push(&observation.to_array())
                .map_err(EnvironmentError::Statistics)?;
            let raw: [f32; OBS_LEN] = observation.to_f32();
            let normalized = normalizer.apply(&raw);
            if first {
                window = [normalized; HISTORY_LEN];
                first = false;
            } else {
                window.rotate_left(1);
                window[HISTORY_LEN - 1] = normalized;
            }
            windows.extend(window.as_flattened());
            let mean = self.policy.act(&raw).map_err(EnvironmentError::Act)?;
            fill_standard_normal(&mut rng, &mut noise);
            let mut sent = [0f32; JOINT_COUNT];
            for j in 0..JOINT_COUNT {
                let action = mean[j] + std[j] * noise[j];
                actions.push(action);
                sent[j] = action.clamp(-1.0, 1.0);
            }
            match self.env.step(&actions_to_velocities(&sent))? {
                Some(next) => observation = next,
                None => break,
            }
        }
        let outcome = EpisodeOutcome::of(&self.env.trace(), &sums, weights, thresholds);
        Ok(EpisodeData {
            windows,
            actions,
            outcome,
        })
    }
}

/// Runs episodes `0..count` of `update` on all actors; results in episode order.
#[allow(clippy::too_many_arguments)]
pub fn collect<E: Environment>(
    actors: &mut [Actor<E>],
    experiment: &Experiment,
    update: u64,
    count: usize,
    params: &PolicyParams,
    std: &[f32; JOINT_COUNT],
    weights: &RewardWeights,
    thresholds: &RewardThresholds,
) -> Result<Vec<EpisodeData>, EnvironmentError> {
    let next = AtomicUsize::new(0);
    let failed = AtomicBool::new(false);
    let results: Mutex<Vec<Option<Result<EpisodeData, EnvironmentError>>>> =
        Mutex::new((0..count).map(|_| None).collect());
    let seed = experiment.seed;
    std::thread::scope(|scope| {
        for actor in actors.iter_mut() {
            let (next, failed, results) = (&next, &failed, &results);
            scope.spawn(move || {
                loop {
                    if failed.load(Ordering::Relaxed) {
                        break;
                    }
                    let k = next.fetch_add(1, Ordering::Relaxed);
                    if k >= count {
                        break;
                    }
                    let episode_seed = seeds::train_episode(seed, update, k as u32, 0);
                    let noise_seed = seeds::derive(&[DOMAIN_NOISE, seed, update, k as u64]);
                    let result = actor.run_episode(
                        params,
                        std,
                        episode_seed,
                        noise_seed,
                        weights,
                        thresholds,
                    );
                    if result.is_err() {
                        failed.store(true, Ordering::Relaxed);
                    }
                    results.lock().expect("no panics while held")[k] = Some(result);
                }
            });
        }
    });
    let mut episodes = Vec::with_capacity(count);
    for result in results.into_inner().expect("threads joined") {
        match result {
            Some(Ok(data)) => episodes.push(data),
            Some(Err(e)) => return Err(e),
            None => {}
        }
    }
    // A slot stays empty only when a failed episode stopped the threads, and that episode's
    // error was returned above.
    assert_eq!(
        episodes.len(),
        count,
        "an episode slot left empty without an error"
    );
    Ok(episodes)
}

/// PPO diagnostics of one update, in metrics.jsonl.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PpoMetrics {
    /// Samples (control steps) in the update's batch.
    pub samples: u64,
    /// Samples collected per second of rollout wall time.
    pub rollout_samples_per_s: f64,
    /// Samples processed per second of optimization (epochs x samples / time).
    pub update_samples_per_s: f64,
    /// The learning rate of this update (after annealing).
    pub learning_rate: f64,
    /// Clipped surrogate loss of the last minibatch.
    pub policy_loss: f64,
    /// Value loss of the last minibatch.
    pub value_loss: f64,
    /// Policy entropy (nats) at the last minibatch.
    pub entropy: f64,
    /// k3 estimate of KL(old || new) on the last minibatch.
    pub approx_kl: f64,
    /// Fraction of clipped ratios on the last minibatch.
    pub clip_fraction: f64,
    /// Mean gradient norm over the minibatches, before clipping.
    pub grad_norm: f64,
    /// Mean over joints of the action noise std (after the update).
    pub mean_std: f64,
}

/// The samples of one update, flattened in episode order.
pub struct Batch {
    /// Per sample the normalized observation window (8 x 11 values).
    pub windows: Vec<f32>,
    /// Per sample the sampled action (8 values).
    pub actions: Vec<f32>,
    /// Per sample the log-probability of the action under the parameters at the start of the
    /// update.
    pub old_log_prob: Vec<f32>,
    /// Per sample the value under the parameters at the start of the update.
    pub old_value: Vec<f32>,
    /// Per sample the GAE advantage of the scaled rewards.
    pub advantages: Vec<f32>,
    /// Per sample the value target (advantage + old value).
    pub returns: Vec<f32>,
}

impl Batch {
    /// Samples in the batch.
    pub fn len(&self) -> usize {
        self.old_value.len()
    }

    /// Whether the batch has no samples.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Forward pass over all samples without gradients, in chunks: (log-probs, values).
fn evaluate(
    model: &Model,
    windows: &[f32],
    actions: &[f32],
) -> Result<(Vec<f32>, Vec<f32>), ModelError> {
    const CHUNK: usize = 4096;
    let n = actions.len() / JOINT_COUNT;
    let window_len = HISTORY_LEN * OBS_LEN;
    let (mut log_probs, mut values) = (Vec::with_capacity(n), Vec::with_capacity(n));
    let mut start = 0;
    while start < n {
        let len = CHUNK.min(n - start);
        let x = Model::windows(
            &windows[start * window_len..(start + len) * window_len],
            len,
        )?;
        let a = candle_core::Tensor::from_slice(
            &actions[start * JOINT_COUNT..(start + len) * JOINT_COUNT],
            (len, JOINT_COUNT),
            &candle_core::Device::Cpu,
        )?;
        let out = model.forward(&x)?;
        let lp = model::log_prob(&out.mean, &out.log_std, &a)?;
        log_probs.extend(lp.detach().to_vec1::<f32>()?);
        values.extend(out.value.detach().to_vec1::<f32>()?);
        start += len;
    }
    Ok((log_probs, values))
}

/// Builds the update's batch: old log-probs and values from the current parameters
/// (so the first ratio is exactly 1), scaled rewards (D5), GAE (D6).
pub fn build_batch(
    config: &PpoConfig,
    model: &Model,
    episodes: &[EpisodeData],
    scaler: &mut ReturnScaler,
) -> Result<Batch, ModelError> {
    let mut windows = Vec::new();
    let mut actions = Vec::new();
    for e in episodes {
        windows.extend_from_slice(&e.windows);
        actions.extend_from_slice(&e.actions);
    }
    let (old_log_prob, old_value) = evaluate(model, &windows, &actions)?;
    // The episode's return is its reward, given at its last step.
    let rewards: Vec<Vec<f64>> = episodes
        .iter()
        .map(|e| {
            let mut r = vec![0.0; e.steps()];
            if let Some(last) = r.last_mut() {
                *last = e.outcome.episode_return;
            }
            r
        })
        .collect();
    let scale = if config.reward_scaling {
        for r in &rewards {
            scaler.observe_episode(r, config.gamma);
        }
        scaler.scale()
    } else {
        1.0
    };
    let (mut advantages, mut returns) = (Vec::new(), Vec::new());
    let mut start = 0;
    for r in &rewards {
        let scaled: Vec<f64> = r.iter().map(|x| x * scale).collect();
        let values: Vec<f64> = old_value[start..start + r.len()]
            .iter()
            .map(|&v| f64::from(v))
            .collect();
        let (a, ret) = gae(&scaled, &values, config.gamma, config.gae_lambda);
        advantages.extend(a.iter().map(|&x| x as f32));
        returns.extend(ret.iter().map(|&x| x as f32));
        start += r.len();
    }
    Ok(Batch {
        windows,
        actions,
        old_log_prob,
        old_value,
        advantages,
        returns,
    })
}

/// A permutation of `0..n` from `seed` (Fisher-Yates).
pub fn shuffle(n: usize, seed: u64) -> Vec<usize> {
    use rand::Rng;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut order: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        order.swap(i, j);
    }
    order
}

/// The minibatch of `indices` as tensors; advantages normalized within it (D7).
pub fn minibatch(
    batch: &Batch,
    indices: &[usize],
    normalize_advantages: bool,
) -> Result<MinibatchTensors, ModelError> {
    let cpu = &candle_core::Device::Cpu;
    let window_len = HISTORY_LEN * OBS_LEN;
    let n = indices.len();
    let mut windows = Vec::with_capacity(n * window_len);
    let mut actions = Vec::with_capacity(n * JOINT_COUNT);
    let gather = |v: &[f32]| indices.iter().map(|&i| v[i]).collect::<Vec<f32>>();
    for &i in indices {
        windows.extend_from_slice(&batch.windows[i * window_len..(i + 1) * window_len]);
        actions.extend_from_slice(&batch.actions[i * JOINT_COUNT..(i + 1) * JOINT_COUNT]);
    }
    let mut advantages = gather(&batch.advantages);
    if normalize_advantages && n > 1 {
        let mean = advantages.iter().map(|&a| f64::from(a)).sum::<f64>() / n as f64;
        let var = advantages
            .iter()
            .map(|&a| (f64::from(a) - mean).powi(2))
            .sum::<f64>()
            / (n - 1) as f64;
        let std = var.sqrt() + 1e-8;
        for a in &mut advantages {
            *a = ((f64::from(*a) - mean) / std) as f32;
        }
    }
    let vec = |v: Vec<f32>| candle_core::Tensor::from_vec(v, n, cpu);
    Ok(MinibatchTensors {
        windows: Model::windows(&windows, n)?,
        actions: candle_core::Tensor::from_vec(actions, (n, JOINT_COUNT), cpu)?,
        old_log_prob: vec(gather(&batch.old_log_prob))?,
        old_value: vec(gather(&batch.old_value))?,
        advantages: vec(advantages)?,
        returns: vec(gather(&batch.returns))?,
    })
}

/// D7-D9: the epochs of minibatch Adam steps on one batch; updates `state.params`.
/// Returns the last minibatch's loss parts and the mean pre-clip gradient norm.
pub fn optimize(
    config: &PpoConfig,
    model: &Model,
    state: &mut PpoState,
    batch: &Batch,
    learning_rate: f64,
    shuffle_seed: u64,
) -> Result<(LossParts, f64), ModelError> {
    let coefficients = LossCoefficients {
        clip: config.clip,
        value_clip: config.value_clip,
        value_coef: config.value_coef,
        entropy_coef: config.entropy_coef,
    };
    let n = batch.len();
    let mut last = LossParts::default();
    let (mut norm_sum, mut steps) = (0.0, 0usize);
    for epoch in 0..config.epochs {
        let order = shuffle(n, seeds::derive(&[shuffle_seed, epoch as u64]));
        let m = config.minibatches.min(n.max(1));
        let (size, extra) = (n / m, n % m);
        let mut start = 0;
        for k in 0..m {
            let len = size + usize::from(k < extra);
            let indices = &order[start..start + len];
            start += len;
            if indices.is_empty() {
                continue;
            }
            let tensors = minibatch(batch, indices, config.normalize_advantages)?;
            model.set_flat(&state.params)?;
            let (mut grad, parts) = model::gradient(model, &tensors, coefficients)?;
            norm_sum += clip_grad_norm(&mut grad, config.max_grad_norm);
            steps += 1;
            state.adam.step(
                &mut state.params,
                &grad,
                learning_rate as f32,
                config.adam_epsilon as f32,
            );
            last = parts;
        }
    }
    model.set_flat(&state.params)?;
    Ok((last, norm_sum / steps.max(1) as f64))
}

/// A PPO training run in a run directory laid out like ES's (see [`crate::train`]).
pub struct PpoTrainer<E> {
    experiment: Experiment,
    config: PpoConfig,
    run_dir: PathBuf,
    layout: Layout,
    model: Model,
    actors: Vec<Actor<E>>,
    checks: WorkerPool<E>,
    progress: PpoCheckpoint,
    log: MetricsLog,
}

impl<E: Environment> crate::train::UpdateSteps for PpoTrainer<E> {
    fn experiment(&self) -> &Experiment {
        &self.experiment
    }
    fn updates_done(&self) -> u64 {
        self.progress.ppo.update
    }
    fn step(&mut self) -> Result<UpdateMetrics, TrainError> {
        self.update()
    }
    fn log_update(&mut self, metrics: &UpdateMetrics) -> Result<(), TrainError> {
        Ok(self.log.append(metrics)?)
    }
    fn checkpoint(&self) -> Result<(), TrainError> {
        self.write_checkpoint()
    }
}

impl<E: Environment> PpoTrainer<E> {
    /// Starts a fresh run in `run_dir` or, with `resume`, continues the one there.
    pub fn start(
        experiment: Experiment,
        run_dir: &Path,
        resume: bool,
        threads: usize,
        make_env: &dyn Fn() -> Result<E, EnvironmentError>,
    ) -> Result<Self, TrainError> {
        let config = experiment
            .ppo
            .clone()
            .ok_or(TrainError::Policy(PolicyError::NoPpoTable))?;
        let layout = layout(&experiment)?;
        let checkpoints = run_dir.join("checkpoints");
        let latest = checkpoints.join("latest.json");
        let progress = if resume {
            if !latest.exists() {
                return Err(TrainError::RunDirectory {
                    path: run_dir.to_owned(),
                    message: "--resume given but there is no checkpoints/latest.json".into(),
                });
            }
            let checkpoint = PpoCheckpoint::load(&latest)?;
            if checkpoint.ppo.params.len() != layout.total {
                return Err(TrainError::RunDirectory {
                    path: latest,
                    message: format!(
                        "checkpoint has {} parameters, the experiment's networks {}",
                        checkpoint.ppo.params.len(),
                        layout.total
                    ),
                });
            }
            if checkpoint.stage >= experiment.stages.len() {
                return Err(TrainError::RunDirectory {
                    path: latest,
                    message: format!(
                        "checkpoint is in stage {} but the experiment has {} stages",
                        checkpoint.stage,
                        experiment.stages.len()
                    ),
                });
            }
            checkpoint
        } else {
            if latest.exists() {
                return Err(TrainError::RunDirectory {
                    path: run_dir.to_owned(),
                    message: "already holds a run: pass --resume or choose another --out".into(),
                });
            }
            let params = orthogonal_init(&layout, config.init_log_std, experiment.seed);
            PpoCheckpoint {
                format: PPO_CHECKPOINT_FORMAT,
                algorithm: "ppo".into(),
                experiment_name: experiment.name.clone(),
                seed: experiment.seed,
                ppo: PpoState {
                    adam: Adam::new(params.len()),
                    params,
                    update: 0,
                    obs_stats: ObsStats::default(),
                    returns: ReturnScaler::default(),
                },
                stage: 0,
                stage_start_update: 0,
                episodes: 0,
                wall_s: 0.0,
                best: None,
            }
        };
        let io = |path: &Path| {
            let path = path.to_owned();
            move |error| TrainError::Io { path, error }
        };
        std::fs::create_dir_all(&checkpoints).map_err(io(&checkpoints))?;
        let copy = run_dir.join("experiment.toml");
        std::fs::write(&copy, experiment.to_toml()).map_err(io(&copy))?;
        let log = MetricsLog::open(&run_dir.join("metrics.jsonl"), progress.ppo.update)?;
        let model = Model::new(layout.clone(), &progress.ppo.params).map_err(TrainError::Model)?;
        let template = export_params(&experiment, &layout, &progress.ppo)?;
        let ball = experiment.stages[progress.stage].ball;
        let mut actors = Vec::new();
        let mut workers = Vec::new();
        for _ in 0..threads.max(1) {
            let mut env = make_env()?;
            env.set_ball(ball)?;
            actors.push(Actor::new(env, &template));
            let (mut first, mut second) = (make_env()?, make_env()?);
            first.set_ball(ball)?;
            second.set_ball(ball)?;
            workers.push(Worker::paired(first, second, &template));
        }
        Ok(Self {
            experiment,
            config,
            run_dir: run_dir.to_owned(),
            layout,
            model,
            actors,
            checks: WorkerPool::new(workers),
            progress,
            log,
        })
    }

    /// The PPO state (parameters, Adam, update counter, statistics).
    pub fn state(&self) -> &PpoState {
        &self.progress.ppo
    }

    /// The run's checkpoint data as of the last update.
    pub fn progress(&self) -> &PpoCheckpoint {
        &self.progress
    }

    /// Where each network sits in the flat parameter vector.
    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    /// The current policy as a Rally blob.
    pub fn policy(&self) -> Result<PolicyParams, TrainError> {
        export_params(&self.experiment, &self.layout, &self.progress.ppo)
    }

    /// As [`crate::train::Trainer::run`].
    pub fn run(
        &mut self,
        max_updates: Option<u64>,
        stop: &AtomicBool,
        on_update: &mut dyn FnMut(&UpdateMetrics),
    ) -> Result<RunEnd, TrainError> {
        crate::train::run_updates(self, max_updates, stop, on_update)
    }

    /// One PPO update: collect, build the batch, optimize, and the periodic check.
    pub fn update(&mut self) -> Result<UpdateMetrics, TrainError> {
        let started = Instant::now();
        let experiment = &self.experiment;
        let config = &self.config;
        let stage = &experiment.stages[self.progress.stage];
        let thresholds = experiment
            .stage_thresholds(self.progress.stage)
            .map_err(TrainError::Thresholds)?;
        let update = self.progress.ppo.update;
        let params = export_params(experiment, &self.layout, &self.progress.ppo)?;
        let log_std = &self.progress.ppo.params
            [self.layout.log_std_offset..self.layout.log_std_offset + JOINT_COUNT];
        let std: [f32; JOINT_COUNT] = std::array::from_fn(|j| log_std[j].exp());
        let episodes = collect(
            &mut self.actors,
            experiment,
            update,
            config.episodes_per_update,
            &params,
            &std,
            &stage.rewards,
            &thresholds,
        )?;
        let rollout_s = started.elapsed().as_secs_f64();
        let optimize_started = Instant::now();
        let state = &mut self.progress.ppo;
        self.model
            .set_flat(&state.params)
            .map_err(TrainError::Model)?;
        let batch = build_batch(config, &self.model, &episodes, &mut state.returns)
            .map_err(TrainError::Model)?;
        let fraction = if config.anneal_lr {
            1.0 - update as f64 / experiment.training.updates as f64
        } else {
            1.0
        };
        let learning_rate = config.learning_rate * fraction;
        let shuffle_seed = seeds::derive(&[DOMAIN_SHUFFLE, experiment.seed, update]);
        let (parts, grad_norm) = optimize(
            config,
            &self.model,
            state,
            &batch,
            learning_rate,
            shuffle_seed,
        )
        .map_err(TrainError::Model)?;
        let update_s = optimize_started.elapsed().as_secs_f64();
        // D4: the statistics grow in episode order after the update that used them frozen.
        for e in &episodes {
            state.obs_stats.merge(&e.outcome.obs_stats);
        }
        state.update += 1;
        let outcomes: Vec<EpisodeOutcome> = episodes.iter().map(|e| e.outcome).collect();
        let summary = summarize(&outcomes);
        self.progress.episodes += summary.episodes as u64;
        let done = state.update;
        let samples = batch.len() as u64;
        let log_std =
            &state.params[self.layout.log_std_offset..self.layout.log_std_offset + JOINT_COUNT];
        let mean_std = log_std.iter().map(|l| f64::from(l.exp())).sum::<f64>() / 8.0;
        let mut metrics = UpdateMetrics {
            update: done,
            stage: self.progress.stage,
            episodes: self.progress.episodes,
            wall_s: 0.0,
            episodes_per_s: 0.0,
            mean_return: summary.mean_return,
            success: summary.success,
            hit: summary.hit,
            invalid_episodes: outcomes.iter().filter(|o| o.invalid_state).count() as u64,
            check_success: None,
            check_hit: None,
            best_hash: None,
            replayed: None,
            replay_seeds: None,
            ppo: Some(PpoMetrics {
                samples,
                rollout_samples_per_s: samples as f64 / rollout_s.max(1e-9),
                update_samples_per_s: (samples * config.epochs as u64) as f64 / update_s.max(1e-9),
                learning_rate,
                policy_loss: parts.policy,
                value_loss: parts.value,
                entropy: parts.entropy,
                approx_kl: parts.approx_kl,
                clip_fraction: parts.clip_fraction,
                grad_norm,
                mean_std,
            }),
        };
        let mut check_success = None;
        if self.experiment.is_check_update(done) {
            let check = self.check()?;
            metrics.check_success = Some(check.success);
            metrics.check_hit = Some(check.hit);
            check_success = Some(check.success);
        }
        let next_stage = self.experiment.stage_ends(
            self.progress.stage,
            self.progress.stage_start_update,
            done,
            check_success,
        );
        if next_stage {
            self.progress.stage += 1;
            self.progress.stage_start_update = done;
            self.progress.best = None;
            let ball = self.experiment.stages[self.progress.stage].ball;
            for actor in &mut self.actors {
                actor.env.set_ball(ball)?;
            }
            for worker in self.checks.workers_mut() {
                worker.set_ball(ball)?;
            }
        }
        let elapsed = started.elapsed().as_secs_f64();
        self.progress.wall_s += elapsed;
        metrics.wall_s = self.progress.wall_s;
        metrics.episodes_per_s = summary.episodes as f64 / elapsed.max(1e-9);
        metrics.best_hash = self.progress.best.as_ref().map(|b| b.hash.clone());
        Ok(metrics)
    }

    /// The mean-action policy on check seeds; saves RUN/best.safetensors when it is best.
    fn check(&mut self) -> Result<crate::train::BatchSummary, TrainError> {
        let experiment = &self.experiment;
        let done = self.progress.ppo.update;
        let jobs: Vec<Job> = (0..experiment.training.check_episodes)
            .map(|k| Job {
                direction: None,
                episode_seed: seeds::check_episode(experiment.seed, done, k),
            })
            .collect();
        let params = self.policy()?;
        for worker in self.checks.workers_mut() {
            worker.set_normalizer(*params.normalizer());
        }
        let stage = &experiment.stages[self.progress.stage];
        let thresholds = experiment
            .stage_thresholds(self.progress.stage)
            .map_err(TrainError::Thresholds)?;
        let mut outcomes = Vec::new();
        self.checks.run(
            &jobs,
            params.flat(),
            &|_| &[],
            &stage.rewards,
            &thresholds,
            &mut outcomes,
        )?;
        let summary = summarize(&outcomes);
        let better = self.progress.best.as_ref().is_none_or(|best| {
            (summary.success, summary.hit) > (best.check_success, best.check_hit)
        });
        if better {
            let path = self.run_dir.join("best.safetensors");
            params.save(&path)?;
            self.progress.best = Some(BestPolicy {
                update: done,
                stage: self.progress.stage,
                check_success: summary.success,
                check_hit: summary.hit,
                hash: params.content_hash().to_string(),
            });
        }
        Ok(summary)
    }

    /// Writes `checkpoints/latest.safetensors` (the current policy blob), then
    /// `checkpoints/latest.json`.
    pub fn write_checkpoint(&self) -> Result<(), TrainError> {
        let dir = self.run_dir.join("checkpoints");
        self.policy()?.save(dir.join("latest.safetensors"))?;
        self.progress.save(&dir.join("latest.json"))
    }
}
