//! `rally._rally`: the Rust half of the Python package `rally` (trainer/python/README.md).
//!
//! Environments (`Env`, `VecEnv`) wrap the trainer's `SimEnvironment` and its reward
//! terms; `Policy`, `read_blob` and `write_blob` carry policy blobs to and from PyTorch;
//! `evaluate_json` and `rollouts` run the trainer's own evaluation and episodes.

mod env;
mod policy;
mod spec;

use pyo3::create_exception;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

create_exception!(
    _rally,
    RallyError,
    PyValueError,
    "Bad input refused by Rally's Rust side (a blob, a configuration, an action); the message is Rust's."
);

/// A refusal with Rust's one-line message.
pub(crate) fn error(message: impl Into<String>) -> PyErr {
    RallyError::new_err(message.into())
}

#[pymodule]
fn _rally(m: &Bound<'_, PyModule>) -> PyResult<()> {
    use rally_contract::robot::{
        ACCELERATION_LIMITS, CONTROL_HZ, JOINT_COUNT, JOINT_NAMES, OBS_LEN, POSITION_LOWER,
        POSITION_UPPER, VELOCITY_LIMITS,
    };
    m.add("RallyError", m.py().get_type::<RallyError>())?;
    m.add_class::<env::PyEnv>()?;
    m.add_class::<env::PyVecEnv>()?;
    m.add_class::<policy::PyPolicy>()?;
    m.add_function(wrap_pyfunction!(policy::read_blob, m)?)?;
    m.add_function(wrap_pyfunction!(policy::write_blob, m)?)?;
    m.add_function(wrap_pyfunction!(policy::evaluate_json, m)?)?;
    m.add_function(wrap_pyfunction!(policy::rollouts, m)?)?;
    m.add("JOINT_COUNT", JOINT_COUNT)?;
    m.add("OBS_LEN", OBS_LEN)?;
    m.add("HISTORY_LEN", rally_policy::HISTORY_LEN)?;
    m.add("CONTROL_HZ", CONTROL_HZ)?;
    m.add("JOINT_NAMES", JOINT_NAMES.to_vec())?;
    m.add("VELOCITY_LIMITS", VELOCITY_LIMITS.to_vec())?;
    m.add("ACCELERATION_LIMITS", ACCELERATION_LIMITS.to_vec())?;
    m.add("POSITION_LOWER", POSITION_LOWER.to_vec())?;
    m.add("POSITION_UPPER", POSITION_UPPER.to_vec())?;
    m.add(
        "EVENT_NAMES",
        env::EVENTS.iter().map(|e| e.name()).collect::<Vec<_>>(),
    )?;
    m.add(
        "TERMINATION_NAMES",
        env::TERMINATIONS
            .iter()
            .map(|t| env::termination_name(*t))
            .collect::<Vec<_>>(),
    )?;
    Ok(())
}
