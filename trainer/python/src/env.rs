//! One simulated episode at a time, stepped by Python (`Env`) or N at a time in Rust
//! (`VecEnv`, Gymnasium's next-step autoreset).

use numpy::{PyArray1, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use rally_contract::robot::{JOINT_COUNT, OBS_LEN, VELOCITY_LIMITS};
use rally_policy::HISTORY_LEN;
use rally_sim::{BallEvent, Termination};
use rally_trainer::rewards::{RewardTerms, score_episode};
use rally_trainer::rollout::Environment;
use rally_trainer::seeds;
use rally_trainer::sim_env::SimEnvironment;
use rayon::prelude::*;

use crate::spec::{EnvSpec, SpecArgs};
use crate::{RallyError, error};

/// The ball events in the order of the bits of `events` (`EVENT_NAMES`).
pub const EVENTS: [BallEvent; 6] = [
    BallEvent::TableRobot,
    BallEvent::TableOpponent,
    BallEvent::Net,
    BallEvent::Paddle,
    BallEvent::Floor,
    BallEvent::Arm,
];

pub fn termination_name(termination: Termination) -> &'static str {
    match termination {
        Termination::Running => "running",
        Termination::Floor => "floor",
        Termination::LandedAfterHit => "landed_after_hit",
        Termination::BallSettled => "ball_settled",
        Termination::TimeLimit => "time_limit",
        Termination::InvalidBallState => "invalid_ball_state",
    }
}

/// Termination codes as `VectorEnv` reports them (index into `TERMINATIONS`).
pub const TERMINATIONS: [Termination; 6] = [
    Termination::Running,
    Termination::Floor,
    Termination::LandedAfterHit,
    Termination::BallSettled,
    Termination::TimeLimit,
    Termination::InvalidBallState,
];

/// What one step tells besides the observation.
#[derive(Clone, Copy, Debug, Default)]
pub struct StepOut {
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
    /// Bit k: `EVENTS[k]` happened this step.
    pub events: u8,
    pub hit: bool,
    pub success: bool,
    pub legal_success: bool,
    pub termination: u8,
    pub steps: u32,
    /// The episode's reward terms (unweighted), once it is over.
    pub terms: Option<RewardTerms>,
}

/// One environment: the simulator, the reward, the observation window and the seeds.
pub struct Core {
    env: SimEnvironment,
    spec: EnvSpec,
    window: [[f32; OBS_LEN]; HISTORY_LEN],
    base_seed: u64,
    episode: u64,
    /// The seed of the current (or last) episode's `World::reset`.
    current_seed: u64,
    running: bool,
    steps: u32,
}

impl Core {
    pub fn new(spec: EnvSpec) -> Result<Core, String> {
        let env = SimEnvironment::new(spec.sim.clone()).map_err(|e| e.to_string())?;
        Ok(Core {
            env,
            spec,
            window: [[0.0; OBS_LEN]; HISTORY_LEN],
            base_seed: 0,
            episode: 0,
            current_seed: 0,
            running: false,
            steps: 0,
        })
    }

    pub fn obs_len(&self) -> usize {
        if self.spec.history {
            HISTORY_LEN * OBS_LEN
        } else {
            OBS_LEN
        }
    }

    /// Episode k after a reset with seed s runs the throw `seeds::eval_episode(s, k)`: the
    /// throw of `trainer eval --seed s`'s episode k.
    pub fn episode_seed(&self) -> u64 {
        seeds::eval_episode(self.base_seed, self.episode)
    }

    fn write_observation(&self, out: &mut [f32]) {
        if self.spec.history {
            for (chunk, row) in out.chunks_exact_mut(OBS_LEN).zip(&self.window) {
                chunk.copy_from_slice(row);
            }
        } else {
            out.copy_from_slice(&self.window[HISTORY_LEN - 1]);
        }
    }

    /// Starts the next episode (of `seed`'s sequence when given) and writes its first
    /// observation.
    pub fn reset(&mut self, seed: Option<u64>, out: &mut [f32]) -> Result<(), String> {
        if let Some(seed) = seed {
            self.base_seed = seed;
            self.episode = 0;
        }
        self.current_seed = self.episode_seed();
        let observation = self
            .env
            .reset(self.current_seed)
            .map_err(|e| e.to_string())?;
        self.episode += 1;
        let first = observation.to_f32();
        self.window = [first; HISTORY_LEN];
        self.running = true;
        self.steps = 0;
        self.write_observation(out);
        Ok(())
    }

    /// Checks an action before anything is stepped.
    pub fn check_action(action: &[f64]) -> Result<(), String> {
        if action.len() != JOINT_COUNT {
            return Err(format!(
                "action has {} values, expected {JOINT_COUNT} (one per joint)",
                action.len()
            ));
        }
        if let Some(j) = action.iter().position(|a| !a.is_finite()) {
            return Err(format!(
                "action[{j}] is {}, expected a finite value",
                action[j]
            ));
        }
        Ok(())
    }

    /// One control step with actions in [-1, 1] (scaled by the joint velocity limits; the
    /// simulator clamps commands to the limits).
    pub fn step(&mut self, action: &[f64], out: &mut [f32]) -> Result<StepOut, String> {
        Self::check_action(action)?;
        if !self.running {
            return Err(
                "step() on a finished (or never started) episode: call reset() first".into(),
            );
        }
        let velocities: [f64; JOINT_COUNT] =
            std::array::from_fn(|j| action[j] * VELOCITY_LIMITS[j]);
        let result = self.env.step_world(&velocities);
        self.steps += 1;
        self.window.copy_within(1.., 0);
        self.window[HISTORY_LEN - 1] = result.observation.to_f32();
        self.write_observation(out);
        let mut events = 0u8;
        for (bit, event) in EVENTS.iter().enumerate() {
            if result.events.contains(*event) {
                events |= 1 << bit;
            }
        }
        let record = self.env.record();
        let termination = record.termination;
        let code = TERMINATIONS
            .iter()
            .position(|t| *t == termination)
            .unwrap_or(0) as u8;
        let mut out = StepOut {
            events,
            hit: record.hit,
            termination: code,
            steps: self.steps,
            ..StepOut::default()
        };
        if result.done {
            self.running = false;
            let trace = self.env.trace();
            let scores = score_episode(&trace, &self.spec.thresholds);
            out.reward = self.spec.weights.total(&scores.terms);
            out.terms = Some(scores.terms);
            out.success = trace.success;
            out.legal_success = trace.legal_success;
            out.truncated = termination == Termination::TimeLimit;
            out.terminated = !out.truncated;
        }
        Ok(out)
    }
}

pub fn terms_dict<'py>(py: Python<'py>, terms: &RewardTerms) -> PyResult<Bound<'py, PyDict>> {
    let dict = PyDict::new(py);
    let t = terms;
    for (name, value) in [
        ("st", t.st),
        ("ic", t.ic),
        ("bbr", t.bbr),
        ("ph", t.ph),
        ("ja", t.ja),
        ("v", t.v),
        ("a", t.a),
        ("j", t.j),
        ("cps", t.cps),
        ("dcps", t.dcps),
        ("cpt", t.cpt),
        ("dtr", t.dtr),
        ("landing_bonus", t.landing_bonus),
        ("jw", t.jw),
        ("vm", t.vm),
        ("am", t.am),
        ("jrm", t.jrm),
    ] {
        dict.set_item(name, value)?;
    }
    Ok(dict)
}

fn action_slice<'a>(action: &'a PyReadonlyArray1<'_, f64>) -> PyResult<&'a [f64]> {
    action
        .as_slice()
        .map_err(|e| RallyError::new_err(format!("action: {e}")))
}

#[allow(clippy::too_many_arguments)]
pub fn spec_from_keywords(
    dist: Option<&str>,
    rewards: Option<&Bound<'_, PyDict>>,
    thresholds: Option<&Bound<'_, PyDict>>,
    experiment: Option<&str>,
    stage: Option<&Bound<'_, PyAny>>,
    simulator: Option<&Bound<'_, PyDict>>,
    motor: Option<&str>,
    disturbed: bool,
    history: bool,
) -> PyResult<EnvSpec> {
    EnvSpec::from_args(&SpecArgs {
        dist,
        rewards,
        thresholds,
        experiment,
        stage,
        simulator,
        motor,
        disturbed,
        history,
    })
    .map_err(error)
}

/// What `Env.step` returns: (observation, reward, terminated, truncated, info).
type StepTuple<'py> = (
    Bound<'py, PyArray1<f32>>,
    f64,
    bool,
    bool,
    Bound<'py, PyDict>,
);

/// The Rust half of `rally.TableTennisEnv`.
#[pyclass(name = "Env", module = "rally._rally")]
pub struct PyEnv {
    core: Core,
}

#[pymethods]
impl PyEnv {
    #[new]
    #[pyo3(signature = (dist=None, rewards=None, thresholds=None, experiment=None, stage=None, simulator=None, motor=None, disturbed=false, history=false))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        dist: Option<&str>,
        rewards: Option<&Bound<'_, PyDict>>,
        thresholds: Option<&Bound<'_, PyDict>>,
        experiment: Option<&str>,
        stage: Option<&Bound<'_, PyAny>>,
        simulator: Option<&Bound<'_, PyDict>>,
        motor: Option<&str>,
        disturbed: bool,
        history: bool,
    ) -> PyResult<Self> {
        let spec = spec_from_keywords(
            dist, rewards, thresholds, experiment, stage, simulator, motor, disturbed, history,
        )?;
        Ok(PyEnv {
            core: Core::new(spec).map_err(error)?,
        })
    }

    /// Length of the (flattened) observation: 11, or 88 with the history.
    #[getter]
    fn obs_len(&self) -> usize {
        self.core.obs_len()
    }

    #[getter]
    fn history(&self) -> bool {
        self.core.spec.history
    }

    /// The seed `World::reset` got for the current (or last) episode.
    #[getter]
    fn episode_seed(&self) -> u64 {
        self.core.current_seed
    }

    /// The simulator's robot model, as `trainer eval` prints it.
    #[getter]
    fn robot_model(&self) -> String {
        self.core.spec.sim.robot_model()
    }

    #[getter]
    fn time_limit_steps(&self) -> usize {
        self.core.spec.sim.time_limit_steps
    }

    #[getter]
    fn dist(&self) -> String {
        self.core.spec.sim.distribution.to_string()
    }

    /// The reward weights in force (every term, 0 = off).
    #[getter]
    fn reward_weights<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        terms_dict(py, &self.core.spec.weights)
    }

    #[pyo3(signature = (seed=None))]
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        seed: Option<u64>,
    ) -> PyResult<Bound<'py, PyArray1<f32>>> {
        let mut out = vec![0.0f32; self.core.obs_len()];
        self.core.reset(seed, &mut out).map_err(error)?;
        Ok(PyArray1::from_vec(py, out))
    }

    /// (observation, reward, terminated, truncated, info).
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        action: PyReadonlyArray1<'py, f64>,
    ) -> PyResult<StepTuple<'py>> {
        let action = action_slice(&action)?;
        let mut out = vec![0.0f32; self.core.obs_len()];
        let step = self.core.step(action, &mut out).map_err(error)?;
        let info = PyDict::new(py);
        let events: Vec<&str> = EVENTS
            .iter()
            .enumerate()
            .filter(|(bit, _)| step.events & (1 << bit) != 0)
            .map(|(_, e)| e.name())
            .collect();
        info.set_item("events", events)?;
        info.set_item("hit", step.hit)?;
        info.set_item("success", step.success)?;
        info.set_item("legal_success", step.legal_success)?;
        info.set_item(
            "termination",
            termination_name(TERMINATIONS[usize::from(step.termination)]),
        )?;
        info.set_item("steps", step.steps)?;
        if let Some(terms) = &step.terms {
            info.set_item("terms", terms_dict(py, terms)?)?;
            info.set_item("episode_return", step.reward)?;
        }
        Ok((
            PyArray1::from_vec(py, out),
            step.reward,
            step.terminated,
            step.truncated,
            info,
        ))
    }
}

/// The Rust half of `rally.VectorEnv`: N cores stepped in parallel, next-step autoreset.
#[pyclass(name = "VecEnv", module = "rally._rally")]
pub struct PyVecEnv {
    cores: Vec<Core>,
    /// Sub-environments whose episode ended on the last step: the next step resets them.
    pending_reset: Vec<bool>,
}

/// One vector step's results, flat (built without the interpreter).
struct VecStep {
    obs: Vec<f32>,
    reward: Vec<f64>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    events: Vec<u8>,
    hit: Vec<bool>,
    success: Vec<bool>,
    legal_success: Vec<bool>,
    termination: Vec<u8>,
    steps: Vec<u32>,
}

impl VecStep {
    fn from_outs(obs: Vec<f32>, outs: &[StepOut]) -> VecStep {
        VecStep {
            obs,
            reward: outs.iter().map(|o| o.reward).collect(),
            terminated: outs.iter().map(|o| o.terminated).collect(),
            truncated: outs.iter().map(|o| o.truncated).collect(),
            events: outs.iter().map(|o| o.events).collect(),
            hit: outs.iter().map(|o| o.hit).collect(),
            success: outs.iter().map(|o| o.success).collect(),
            legal_success: outs.iter().map(|o| o.legal_success).collect(),
            termination: outs.iter().map(|o| o.termination).collect(),
            steps: outs.iter().map(|o| o.steps).collect(),
        }
    }
}

/// The most environments one `VecEnv` holds: each keeps its episode's record (about
/// 40 KiB), so this many take a few GiB.
const MAX_ENVS: usize = 1 << 16;

/// One sub-environment's part of a vector step: the reset it owes, or its step.
fn advance(
    core: &mut Core,
    pending: &mut bool,
    out: &mut [f32],
    action: &[f64],
) -> Result<StepOut, String> {
    if *pending {
        *pending = false;
        core.reset(None, out)?;
        Ok(StepOut::default())
    } else {
        let step = core.step(action, out)?;
        *pending = step.terminated || step.truncated;
        Ok(step)
    }
}

/// Below this many environments per task rayon's hand-offs cost more than they save.
const MIN_ENVS_PER_TASK: usize = 8;

type VecStepTuple<'py> = (
    Bound<'py, PyArray1<f32>>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<bool>>,
    Bound<'py, PyArray1<bool>>,
    Bound<'py, PyDict>,
);

#[pymethods]
impl PyVecEnv {
    #[new]
    #[pyo3(signature = (num_envs, dist=None, rewards=None, thresholds=None, experiment=None, stage=None, simulator=None, motor=None, disturbed=false, history=false))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        num_envs: usize,
        dist: Option<&str>,
        rewards: Option<&Bound<'_, PyDict>>,
        thresholds: Option<&Bound<'_, PyDict>>,
        experiment: Option<&str>,
        stage: Option<&Bound<'_, PyAny>>,
        simulator: Option<&Bound<'_, PyDict>>,
        motor: Option<&str>,
        disturbed: bool,
        history: bool,
    ) -> PyResult<Self> {
        if num_envs == 0 || num_envs > MAX_ENVS {
            return Err(RallyError::new_err(format!(
                "num_envs must be in 1..={MAX_ENVS}, got {num_envs}"
            )));
        }
        let spec = spec_from_keywords(
            dist, rewards, thresholds, experiment, stage, simulator, motor, disturbed, history,
        )?;
        let cores = (0..num_envs)
            .map(|_| Core::new(spec.clone()))
            .collect::<Result<Vec<_>, _>>()
            .map_err(error)?;
        Ok(PyVecEnv {
            pending_reset: vec![false; num_envs],
            cores,
        })
    }

    #[getter]
    fn num_envs(&self) -> usize {
        self.cores.len()
    }

    #[getter]
    fn obs_len(&self) -> usize {
        self.cores[0].obs_len()
    }

    /// Resets every sub-environment; `seeds[i]` (when given) restarts i's seed sequence.
    /// Returns the observations, flat (num_envs * obs_len).
    #[pyo3(signature = (seeds=None))]
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        seeds: Option<Vec<u64>>,
    ) -> PyResult<Bound<'py, PyArray1<f32>>> {
        let n = self.cores.len();
        if let Some(seeds) = &seeds
            && seeds.len() != n
        {
            return Err(RallyError::new_err(format!(
                "{} seeds for {n} environments",
                seeds.len()
            )));
        }
        let dim = self.obs_len();
        let mut obs = vec![0.0f32; n * dim];
        let cores = &mut self.cores;
        py.detach(|| {
            cores
                .par_iter_mut()
                .zip(obs.par_chunks_mut(dim))
                .enumerate()
                .with_min_len(MIN_ENVS_PER_TASK)
                .try_for_each(|(i, (core, out))| core.reset(seeds.as_ref().map(|s| s[i]), out))
        })
        .map_err(error)?;
        self.pending_reset.iter_mut().for_each(|p| *p = false);
        Ok(PyArray1::from_vec(py, obs))
    }

    /// Steps every sub-environment with `actions` (num_envs x 8, in [-1, 1]); one whose
    /// episode ended on the previous step is reset instead (its action ignored; reward 0,
    /// not terminated, not truncated), Gymnasium's next-step autoreset.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: PyReadonlyArray2<'py, f64>,
    ) -> PyResult<VecStepTuple<'py>> {
        let n = self.cores.len();
        let shape = actions.shape();
        if shape != [n, JOINT_COUNT] {
            return Err(RallyError::new_err(format!(
                "actions have shape {shape:?}, expected [{n}, {JOINT_COUNT}] (num_envs x joints)"
            )));
        }
        let actions = actions
            .as_slice()
            .map_err(|e| RallyError::new_err(format!("actions: {e}")))?;
        for (i, action) in actions.chunks_exact(JOINT_COUNT).enumerate() {
            if !self.pending_reset[i] {
                Core::check_action(action).map_err(|e| error(format!("environment {i}: {e}")))?;
            }
        }
        let dim = self.obs_len();
        let mut obs = vec![0.0f32; n * dim];
        let cores = &mut self.cores;
        let pending = &mut self.pending_reset;
        let outs: Vec<StepOut> = py
            .detach(|| {
                if n < 2 * MIN_ENVS_PER_TASK {
                    // Too few to share: stepped on this thread.
                    cores
                        .iter_mut()
                        .zip(pending.iter_mut())
                        .zip(obs.chunks_mut(dim).zip(actions.chunks(JOINT_COUNT)))
                        .map(|((core, pending), (out, action))| advance(core, pending, out, action))
                        .collect::<Result<Vec<StepOut>, String>>()
                } else {
                    cores
                        .par_iter_mut()
                        .zip(pending.par_iter_mut())
                        .zip(obs.par_chunks_mut(dim).zip(actions.par_chunks(JOINT_COUNT)))
                        .with_min_len(MIN_ENVS_PER_TASK)
                        .map(|((core, pending), (out, action))| advance(core, pending, out, action))
                        .collect::<Result<Vec<StepOut>, String>>()
                }
            })
            .map_err(error)?;
        let step = VecStep::from_outs(obs, &outs);
        let info = PyDict::new(py);
        info.set_item("events", PyArray1::from_vec(py, step.events))?;
        info.set_item("hit", PyArray1::from_vec(py, step.hit))?;
        info.set_item("success", PyArray1::from_vec(py, step.success))?;
        info.set_item("legal_success", PyArray1::from_vec(py, step.legal_success))?;
        info.set_item("termination", PyArray1::from_vec(py, step.termination))?;
        info.set_item("steps", PyArray1::from_vec(py, step.steps))?;
        Ok((
            PyArray1::from_vec(py, step.obs),
            PyArray1::from_vec(py, step.reward),
            PyArray1::from_vec(py, step.terminated),
            PyArray1::from_vec(py, step.truncated),
            info,
        ))
    }

    /// The reward weights in force (every term, 0 = off).
    #[getter]
    fn reward_weights<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        terms_dict(py, &self.cores[0].spec.weights)
    }
}
