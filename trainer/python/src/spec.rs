//! What an environment is: the simulator settings, the reward weights and thresholds, and
//! the observation layout, from the keywords Python passes (or an experiment file).

use std::path::Path;
use std::str::FromStr;

use pyo3::prelude::*;
use pyo3::types::{PyBool, PyDict, PyFloat, PyInt, PyList, PyString, PyTuple};
use rally_sim::{BallDistribution, Disturbances, MotorConfig, MotorModel, SimConfig};
use rally_trainer::config::Experiment;
use rally_trainer::rewards::{RewardThresholds, RewardWeights};

/// Everything an environment (or a Rust rollout of the same episodes) needs.
#[derive(Clone, Debug)]
pub struct EnvSpec {
    pub sim: SimConfig,
    pub weights: RewardWeights,
    pub thresholds: RewardThresholds,
    /// Observations are the policy's window of the last 8 observations (oldest first)
    /// instead of the newest one.
    pub history: bool,
}

/// The keywords of `TableTennisEnv`, `VectorEnv` and `rollouts`, as given.
pub struct SpecArgs<'a, 'py> {
    pub dist: Option<&'a str>,
    pub rewards: Option<&'a Bound<'py, PyDict>>,
    pub thresholds: Option<&'a Bound<'py, PyDict>>,
    pub experiment: Option<&'a str>,
    pub stage: Option<&'a Bound<'py, PyAny>>,
    pub simulator: Option<&'a Bound<'py, PyDict>>,
    pub motor: Option<&'a str>,
    pub disturbed: bool,
    pub history: bool,
}

/// A Python value as TOML (the experiment files' types): bool, int, float, str, lists and
/// dicts of them.
pub fn to_toml(value: &Bound<'_, PyAny>, what: &str) -> Result<toml::Value, String> {
    if value.is_instance_of::<PyBool>() {
        return Ok(toml::Value::Boolean(
            value.extract::<bool>().map_err(|e| e.to_string())?,
        ));
    }
    if value.is_instance_of::<PyInt>() {
        let int: i64 = value
            .extract()
            .map_err(|_| format!("{what}: integer out of range"))?;
        return Ok(toml::Value::Integer(int));
    }
    if value.is_instance_of::<PyFloat>() {
        return Ok(toml::Value::Float(
            value.extract::<f64>().map_err(|e| e.to_string())?,
        ));
    }
    if value.is_instance_of::<PyString>() {
        return Ok(toml::Value::String(
            value.extract::<String>().map_err(|e| e.to_string())?,
        ));
    }
    if let Ok(dict) = value.cast::<PyDict>() {
        return Ok(toml::Value::Table(dict_to_table(dict, what)?));
    }
    if value.is_instance_of::<PyList>() || value.is_instance_of::<PyTuple>() {
        let mut items = Vec::new();
        for item in value.try_iter().map_err(|e| e.to_string())? {
            items.push(to_toml(&item.map_err(|e| e.to_string())?, what)?);
        }
        return Ok(toml::Value::Array(items));
    }
    // NumPy scalars and anything else that converts to a float.
    if let Ok(float) = value.extract::<f64>() {
        return Ok(toml::Value::Float(float));
    }
    Err(format!(
        "{what}: unsupported value {}",
        value.repr().map(|r| r.to_string()).unwrap_or_default()
    ))
}

pub fn dict_to_table(dict: &Bound<'_, PyDict>, what: &str) -> Result<toml::Table, String> {
    let mut table = toml::Table::new();
    for (key, value) in dict.iter() {
        let key: String = key
            .extract()
            .map_err(|_| format!("{what}: keys must be strings"))?;
        let value = to_toml(&value, &format!("{what}.{key}"))?;
        table.insert(key, value);
    }
    Ok(table)
}

fn toml_message(e: toml::de::Error) -> String {
    e.message().trim().replace('\n', " ")
}

/// A table of weights or thresholds; integers are taken as floats (`st = 1`).
fn floats(mut table: toml::Table) -> toml::Table {
    fn widen(value: &mut toml::Value) {
        match value {
            toml::Value::Integer(i) => *value = toml::Value::Float(*i as f64),
            toml::Value::Array(items) => items.iter_mut().for_each(widen),
            _ => {}
        }
    }
    table.iter_mut().for_each(|(_, value)| widen(value));
    table
}

pub fn parse_dist(text: &str) -> Result<BallDistribution, String> {
    BallDistribution::from_str(text).map_err(|e| format!("dist: {e}"))
}

fn stage_index(experiment: &Experiment, stage: Option<&Bound<'_, PyAny>>) -> Result<usize, String> {
    let Some(stage) = stage else { return Ok(0) };
    let count = experiment.stages.len();
    if let Ok(index) = stage.extract::<usize>() {
        if index < count {
            return Ok(index);
        }
        return Err(format!(
            "stage {index}: the experiment has {count} stage(s)"
        ));
    }
    let name: String = stage
        .extract()
        .map_err(|_| "stage: expected a stage index or name".to_string())?;
    experiment
        .stages
        .iter()
        .position(|s| s.name == name)
        .ok_or_else(|| {
            let names: Vec<&str> = experiment.stages.iter().map(|s| s.name.as_str()).collect();
            format!("stage {name:?}: not one of {names:?}")
        })
}

impl EnvSpec {
    pub fn from_args(args: &SpecArgs<'_, '_>) -> Result<EnvSpec, String> {
        let dist = args.dist.map(parse_dist).transpose()?;
        let overrides = args
            .simulator
            .map(|d| dict_to_table(d, "simulator"))
            .transpose()?;
        let (mut sim, mut weights, mut thresholds) = match args.experiment {
            Some(path) => {
                let mut experiment =
                    Experiment::load(Path::new(path)).map_err(|e| e.to_string())?;
                let stage = stage_index(&experiment, args.stage)?;
                if let Some(overrides) = overrides {
                    experiment.simulator.extend(overrides);
                }
                let ball = dist.unwrap_or(experiment.stages[stage].ball);
                let sim = experiment
                    .sim_config(ball)
                    .map_err(|e| format!("{path}: simulator: {e}"))?;
                let thresholds = experiment
                    .stage_thresholds(stage)
                    .map_err(|e| format!("{path}: stage {stage} thresholds: {e}"))?;
                (sim, experiment.stages[stage].rewards, thresholds)
            }
            None => {
                if args.stage.is_some() {
                    return Err("stage: needs an experiment file (experiment=...)".into());
                }
                let mut sim: SimConfig = overrides
                    .unwrap_or_default()
                    .try_into()
                    .map_err(|e| format!("simulator: {}", toml_message(e)))?;
                sim.distribution = dist.unwrap_or(BallDistribution::Forehand);
                let weights = RewardWeights {
                    st: 1.0,
                    ..RewardWeights::default()
                };
                (sim, weights, RewardThresholds::default())
            }
        };
        if let Some(rewards) = args.rewards {
            weights = floats(dict_to_table(rewards, "rewards")?)
                .try_into()
                .map_err(|e| format!("rewards: {}", toml_message(e)))?;
            if [
                weights.st,
                weights.ic,
                weights.bbr,
                weights.ph,
                weights.ja,
                weights.v,
                weights.a,
                weights.j,
                weights.cps,
                weights.dcps,
                weights.cpt,
                weights.dtr,
                weights.landing_bonus,
                weights.jw,
                weights.vm,
                weights.am,
                weights.jrm,
            ]
            .iter()
            .any(|w| !w.is_finite())
            {
                return Err("rewards: every weight must be finite".into());
            }
        }
        if let Some(overrides) = args.thresholds {
            let mut table = toml::Table::try_from(&thresholds).map_err(|e| e.to_string())?;
            table.extend(floats(dict_to_table(overrides, "thresholds")?));
            thresholds = table
                .try_into()
                .map_err(|e| format!("thresholds: {}", toml_message(e)))?;
        }
        match args.motor {
            None => {}
            Some("servo") => sim.motor.model = MotorModel::Servo,
            Some("kinematic") => sim.motor = MotorConfig::kinematic(),
            Some(other) => {
                return Err(format!(
                    "motor {other:?}: expected \"servo\" or \"kinematic\""
                ));
            }
        }
        if args.disturbed {
            sim.disturbances = Disturbances::paper();
        }
        sim.validate().map_err(|e| format!("simulator: {e}"))?;
        // Thresholds are checked as the trainer checks an experiment's.
        if thresholds.paddle_table_min_distance > sim.paddle_table_distance_cap {
            return Err(format!(
                "thresholds: paddle_table_min_distance {} is above the simulator's paddle_table_distance_cap {}",
                thresholds.paddle_table_min_distance, sim.paddle_table_distance_cap
            ));
        }
        Ok(EnvSpec {
            sim,
            weights,
            thresholds,
            history: args.history,
        })
    }
}
