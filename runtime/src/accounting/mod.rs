//! Run accounting and reports: how each tick is judged (cadence), latency histograms, why
//! each miss happened, the slowest ticks, the interval log, the host's steal time and the run
//! report. Uses the plumbing only.

pub mod cadence;
pub mod interval_log;
pub mod latency;
pub mod memory;
pub mod misses;
pub mod report;
pub mod slowest_ticks;
pub mod steal;
