//! Frames and clocks: pacing, pinning, latency accounting, iceoryx2 plumbing, and the serve
//! loops of the simulator and the policy process, generic over their backends.
//!
//! Data flow of a tick: [`loops::sim_loop`] (world -> observation) -> iceoryx2 ->
//! [`loops::policy_loop`] (observation -> command) -> iceoryx2 -> [`loops::sim_loop`]
//! (command -> world).
//!
//! The modules are layered by job, lowest first; a layer uses only the layers below it
//! (runtime/tests/module_layers.rs checks it):
//! - [`plumbing`]: clock, pacer, pinning and SCHED_FIFO, iceoryx2 services, swap slot,
//!   stop signal;
//! - [`accounting`]: cadence, latency, misses, slowest ticks, interval log, steal, the run
//!   report;
//! - [`qualification`]: the stall probe, the deadline phase, the ping-pong floor;
//! - [`record`]: recordings (the control thread's queue, the recorder thread, the MCAP
//!   writer and reader; docs/RECORDING.md);
//! - [`loops`]: the two serve loops, the standby link, rehearsals, parameter publishing,
//!   injected faults, the replay's frame source;
//! - [`cli`]: the command-line options of the serve commands, which convert into the loops'
//!   configs.
//!
//! The `rally` launcher (src/bin/rally.rs) sits above them all.

pub mod accounting;
pub mod cli;
pub mod loops;
pub mod plumbing;
pub mod qualification;
pub mod record;

/// `trainer publish` reads its timeout and sends its blob through these paths.
pub use loops::params;
pub use plumbing::clock;
