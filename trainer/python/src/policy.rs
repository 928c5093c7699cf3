//! Policy blobs across the boundary: the Rust policy's forward pass, a blob's tensors for
//! PyTorch and back, and the trainer's evaluation and rollouts of a blob.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use numpy::{
    AllowTypeChange, PyArray1, PyArrayLike1, PyArrayLike2, PyReadonlyArray1, PyUntypedArrayMethods,
};
use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use rally_contract::robot::{JOINT_COUNT, OBS_LEN};
use rally_policy::{Policy, PolicyParams};
use rally_sim::SimConfig;
use rally_trainer::config::Experiment;
use rally_trainer::eval;
use rally_trainer::rollout::{Worker, WorkerPool};
use rally_trainer::seeds;
use rally_trainer::sim_env::SimEnvironment;
use safetensors::tensor::{Dtype, TensorView};

use crate::env::{spec_from_keywords, terms_dict};
use crate::spec::parse_dist;
use crate::{RallyError, error};

fn load(path: &Path) -> Result<PolicyParams, String> {
    rally_policy::load(path).map_err(|e| format!("{}: {e}", path.display()))
}

/// A blob's policy as the policy process runs it: incremental, with the blob's action
/// filter unless `action_filter` is false.
#[pyclass(name = "Policy", module = "rally._rally")]
pub struct PyPolicy {
    params: PolicyParams,
    policy: Policy,
}

#[pymethods]
impl PyPolicy {
    #[new]
    #[pyo3(signature = (path, action_filter=true))]
    fn new(path: PathBuf, action_filter: bool) -> PyResult<Self> {
        let params = load(&path).map_err(error)?;
        let mut policy = Policy::new(&params);
        if !action_filter {
            policy.set_action_filter(None);
        }
        Ok(PyPolicy { params, policy })
    }

    /// Starts an episode: the next observation fills the whole window.
    fn reset(&mut self) {
        self.policy.reset();
    }

    /// One control step: the newest observation (11 values, converted to float32 as the
    /// policy process receives them) in, 8 actions in [-1, 1] out.
    fn act<'py>(
        &mut self,
        py: Python<'py>,
        observation: PyArrayLike1<'py, f32, AllowTypeChange>,
    ) -> PyResult<Bound<'py, PyArray1<f32>>> {
        let observation = observation
            .as_slice()
            .map_err(|e| RallyError::new_err(format!("observation: {e}")))?;
        let observation: &[f32; OBS_LEN] = observation.try_into().map_err(|_| {
            RallyError::new_err(format!(
                "observation has {} values, expected {OBS_LEN}",
                observation.len()
            ))
        })?;
        let actions = self
            .policy
            .act(observation)
            .map_err(|e| error(e.to_string()))?;
        Ok(PyArray1::from_slice(py, &actions))
    }

    /// `reset()` then `act` on every row of `observations` (T x 11): the actions, flat.
    fn act_episode<'py>(
        &mut self,
        py: Python<'py>,
        observations: PyArrayLike2<'py, f32, AllowTypeChange>,
    ) -> PyResult<Bound<'py, PyArray1<f32>>> {
        let shape = observations.shape().to_vec();
        if shape.len() != 2 || shape[1] != OBS_LEN {
            return Err(RallyError::new_err(format!(
                "observations have shape {shape:?}, expected [T, {OBS_LEN}]"
            )));
        }
        let rows = observations
            .as_slice()
            .map_err(|e| RallyError::new_err(format!("observations: {e}")))?;
        self.policy.reset();
        let mut out = Vec::with_capacity(shape[0] * JOINT_COUNT);
        for row in rows.chunks_exact(OBS_LEN) {
            let row: &[f32; OBS_LEN] = row.try_into().expect("chunks of OBS_LEN");
            let actions = self.policy.act(row).map_err(|e| error(e.to_string()))?;
            out.extend_from_slice(&actions);
        }
        Ok(PyArray1::from_vec(py, out))
    }

    #[getter]
    fn num_params(&self) -> usize {
        self.params.num_params()
    }

    #[getter]
    fn architecture(&self) -> String {
        self.params.architecture().describe()
    }

    #[getter]
    fn content_hash(&self) -> String {
        self.params.content_hash().to_string()
    }

    #[getter]
    fn action_filter_hz(&self) -> Option<f64> {
        self.params.action_filter_hz()
    }

    /// The network weights in Rally's flat layout (PyTorch `parameters()` order).
    fn flat<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f32>> {
        PyArray1::from_slice(py, self.params.flat())
    }
}

/// A blob's metadata and its tensors (name, shape, values flat), in canonical order,
/// validated as every Rust loader validates it.
#[pyfunction]
#[allow(clippy::type_complexity)]
pub fn read_blob<'py>(
    py: Python<'py>,
    path: PathBuf,
) -> PyResult<(
    Bound<'py, PyDict>,
    Vec<(String, Vec<usize>, Bound<'py, PyArray1<f32>>)>,
)> {
    let blob = rally_policy::PolicyBlob::load(&path)
        .map_err(|e| error(format!("{}: {e}", path.display())))?;
    let metadata = PyDict::new(py);
    let mut tensors = Vec::new();
    match &blob {
        rally_policy::PolicyBlob::Single(params) => {
            for (key, value) in params.metadata() {
                metadata.set_item(key, value)?;
            }
            for tensor in params.architecture().layout() {
                let values = &params.flat()[tensor.offset..tensor.offset + tensor.len()];
                tensors.push((tensor.name, tensor.shape, PyArray1::from_slice(py, values)));
            }
            let normalizer = params.normalizer();
            tensors.push((
                rally_policy::blob::NORMALIZER_MEAN.to_string(),
                vec![OBS_LEN],
                PyArray1::from_slice(py, normalizer.mean()),
            ));
            tensors.push((
                rally_policy::blob::NORMALIZER_STD.to_string(),
                vec![OBS_LEN],
                PyArray1::from_slice(py, normalizer.std()),
            ));
        }
        rally_policy::PolicyBlob::Hierarchical(params) => {
            for (key, value) in params.metadata() {
                metadata.set_item(key, value)?;
            }
            for (name, shape, values) in params.tensors() {
                tensors.push((name, shape, PyArray1::from_slice(py, values)));
            }
        }
    }
    Ok((metadata, tensors))
}

/// Writes a blob (a single network, or the hierarchical baseline when the metadata's
/// `format` says so) from metadata and tensors (name -> (shape, float32 values flat)),
/// after the checks every Rust loader makes; `format` and `format_version` are added when
/// absent. Returns the blob's content hash.
#[pyfunction]
pub fn write_blob(
    path: PathBuf,
    metadata: HashMap<String, String>,
    tensors: Vec<(String, Vec<usize>, PyReadonlyArray1<'_, f32>)>,
) -> PyResult<String> {
    let mut metadata = metadata;
    metadata
        .entry("format".into())
        .or_insert_with(|| rally_policy::blob::FORMAT_NAME.into());
    metadata
        .entry("format_version".into())
        .or_insert_with(|| rally_policy::blob::FORMAT_VERSION.into());
    let mut data: Vec<(String, Vec<u8>, Vec<usize>)> = Vec::new();
    for (name, shape, values) in &tensors {
        let values = values
            .as_slice()
            .map_err(|e| RallyError::new_err(format!("tensor {name}: {e}")))?;
        let expected: usize = shape.iter().product();
        if expected != values.len() {
            return Err(RallyError::new_err(format!(
                "tensor {name}: shape {shape:?} holds {expected} values, got {}",
                values.len()
            )));
        }
        let bytes = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        data.push((name.clone(), bytes, shape.clone()));
    }
    let views = data
        .iter()
        .map(|(name, bytes, shape)| {
            TensorView::new(Dtype::F32, shape.clone(), bytes)
                .map(|view| (name.clone(), view))
                .map_err(|e| RallyError::new_err(format!("tensor {name}: {e}")))
        })
        .collect::<PyResult<Vec<_>>>()?;
    let bytes = safetensors::tensor::serialize(views, Some(metadata))
        .map_err(|e| RallyError::new_err(format!("blob: {e}")))?;
    // Either kind (a hierarchical blob names its format), checked by the same parser.
    let blob = rally_policy::PolicyBlob::parse(&bytes)
        .map_err(|e| error(format!("{}: {e}", path.display())))?;
    blob.save(&path)
        .map_err(|e| error(format!("{}: {e}", path.display())))?;
    Ok(blob.content_hash().to_string())
}

/// Largest episode count `evaluate` and `rollouts` accept, as `trainer eval`.
const MAX_EPISODES: usize = 10_000_000;

fn check_episodes(episodes: usize) -> PyResult<()> {
    if episodes == 0 || episodes > MAX_EPISODES {
        return Err(RallyError::new_err(format!(
            "episodes must be in 1..={MAX_EPISODES}, got {episodes}"
        )));
    }
    Ok(())
}

/// `trainer eval --json`: the same flow (simulator from the defaults or an experiment
/// file, the paper's disturbances on request, paired workers) and the same JSON.
#[pyfunction]
#[pyo3(signature = (path, dist="forehand", episodes=2500, seed=0, config=None, disturbed=false, action_filter_hz=None, threads=0))]
#[allow(clippy::too_many_arguments)]
pub fn evaluate_json(
    py: Python<'_>,
    path: PathBuf,
    dist: &str,
    episodes: usize,
    seed: u64,
    config: Option<PathBuf>,
    disturbed: bool,
    action_filter_hz: Option<f64>,
    threads: usize,
) -> PyResult<String> {
    check_episodes(episodes)?;
    if threads > rally_trainer::config::MAX_THREADS {
        return Err(RallyError::new_err(format!(
            "threads must be at most {} (0 = one per core), got {threads}",
            rally_trainer::config::MAX_THREADS
        )));
    }
    let threads = if threads > 0 {
        threads
    } else {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    };
    let dist = parse_dist(dist).map_err(error)?;
    let mut policy = load(&path).map_err(error)?;
    if let Some(hz) = action_filter_hz {
        policy
            .set_action_filter_hz((hz != 0.0).then_some(hz))
            .map_err(|e| error(format!("action_filter_hz {hz}: {e}")))?;
    }
    let mut sim_config = match &config {
        Some(file) => Experiment::load(file)
            .map_err(|e| error(e.to_string()))?
            .sim_config(dist)
            .map_err(|e| error(format!("{}: simulator: {e}", file.display())))?,
        None => SimConfig {
            distribution: dist,
            ..SimConfig::default()
        },
    };
    if disturbed {
        sim_config.disturbances = rally_sim::Disturbances::paper();
    }
    let robot = sim_config.robot_model();
    let disturbances = sim_config.disturbances;
    let workers = (0..threads)
        .map(|_| {
            let first = SimEnvironment::new(sim_config.clone())?;
            let second = SimEnvironment::new(sim_config.clone())?;
            Ok(Worker::paired(first, second, &policy))
        })
        .collect::<Result<Vec<_>, rally_trainer::rollout::EnvironmentError>>()
        .map_err(|e| error(e.to_string()))?;
    let mut pool = WorkerPool::new(workers);
    let report = py
        .detach(|| eval::evaluate(&mut pool, &policy, episodes, seed))
        .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
    let mut value = serde_json::to_value(&report).expect("report serializes");
    value["dist"] = dist.to_string().into();
    value["seed"] = seed.into();
    value["policy_hash"] = policy.content_hash().to_string().into();
    value["robot_model"] = robot.into();
    value["action_filter_hz"] =
        serde_json::to_value(policy.action_filter_hz()).expect("serializes");
    value["disturbances"] = serde_json::to_value(disturbances).expect("serializes");
    Ok(value.to_string())
}

/// Runs episodes k = 0..episodes of seed `seed` (the throws `TableTennisEnv.reset(seed)`
/// and its following resets run) with the blob's policy in Rust, in the environment the
/// keywords describe; one dict per episode.
#[pyfunction]
#[pyo3(signature = (path, episodes, seed, dist=None, rewards=None, thresholds=None, experiment=None, stage=None, simulator=None, motor=None, disturbed=false, action_filter=true))]
#[allow(clippy::too_many_arguments)]
pub fn rollouts<'py>(
    py: Python<'py>,
    path: PathBuf,
    episodes: usize,
    seed: u64,
    dist: Option<&str>,
    rewards: Option<&Bound<'py, PyDict>>,
    thresholds: Option<&Bound<'py, PyDict>>,
    experiment: Option<&str>,
    stage: Option<&Bound<'py, PyAny>>,
    simulator: Option<&Bound<'py, PyDict>>,
    motor: Option<&str>,
    disturbed: bool,
    action_filter: bool,
) -> PyResult<Vec<Bound<'py, PyDict>>> {
    check_episodes(episodes)?;
    let spec = spec_from_keywords(
        dist, rewards, thresholds, experiment, stage, simulator, motor, disturbed, false,
    )?;
    let params = load(&path).map_err(error)?;
    let env = SimEnvironment::new(spec.sim.clone()).map_err(|e| error(e.to_string()))?;
    let mut worker = Worker::new(env, &params);
    if !action_filter {
        worker.set_action_filter(None);
    }
    let outcomes = py
        .detach(|| {
            (0..episodes as u64)
                .map(|k| {
                    worker.run_episode(
                        seeds::eval_episode(seed, k),
                        &spec.weights,
                        &spec.thresholds,
                    )
                })
                .collect::<Result<Vec<_>, _>>()
        })
        .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
    outcomes
        .iter()
        .map(|o| {
            let dict = PyDict::new(py);
            dict.set_item("episode_return", o.episode_return)?;
            dict.set_item("hit", o.hit)?;
            dict.set_item("success", o.success)?;
            dict.set_item("legal_success", o.legal_success)?;
            dict.set_item("steps", o.steps)?;
            dict.set_item("terms", terms_dict(py, &o.terms)?)?;
            Ok(dict)
        })
        .collect()
}
