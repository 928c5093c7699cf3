//! Frames and clocks: pacing, pinning, latency accounting, iceoryx2 plumbing, and the serve
//! loops of the simulator and the policy process, generic over their backends.
//!
//! Data flow of a tick: [`sim_loop`] (world -> observation) -> iceoryx2 -> [`policy_loop`]
//! (observation -> command) -> iceoryx2 -> [`sim_loop`] (command -> world).

pub mod cadence;
pub mod clock;
pub mod deadline_phase;
pub mod interval_log;
pub mod ipc;
pub mod latency;
pub mod misses;
pub mod pacer;
pub mod params;
pub mod pingpong;
pub mod policy_loop;
pub mod realtime;
pub mod rehearsal;
pub mod report;
pub mod shutdown;
pub mod sim_loop;
pub mod slowest_ticks;
pub mod stall_probe;
pub mod standby;
pub mod steal;
pub mod swap_slot;
