//! Machine qualification: what the machine does to a thread that never yields (the stall
//! probe, and where on the clock to put the deadlines) and the transport's ping-pong floor.
//! Uses the plumbing and the accounting only.

pub mod deadline_phase;
pub mod gaps;
pub mod pingpong;
pub mod stall_probe;
