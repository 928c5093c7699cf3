//! Real-time plumbing: the clock, deadline pacing, core pinning and SCHED_FIFO, the iceoryx2
//! services, the lock-free swap slot and the stop signal. Nothing here knows about ticks,
//! reports or the loops.

pub mod clock;
pub mod ipc;
pub mod pacer;
pub mod realtime;
pub mod shutdown;
pub mod swap_slot;
