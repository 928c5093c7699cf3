//! Rally's robot contract: joint order, sizes, rates and limits that the simulator
//! enforces, the policy scales its actions by and the frames carry. It depends on nothing,
//! so every crate can use it without linking the transport.

pub mod hash;
pub mod observation;
pub mod robot;
pub mod seeds;

pub use observation::Observation;

/// Largest policy parameter blob anywhere: the policy library refuses bigger files, and the
/// parameter service's shared-memory slice is this size (allocated up front, so no blob up
/// to it reallocates).
pub const MAX_PARAM_BLOB_BYTES: usize = 1 << 20;
