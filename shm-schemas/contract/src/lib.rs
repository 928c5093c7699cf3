//! Rally's robot contract: joint order, sizes, rates and limits that the simulator
//! enforces, the policy scales its actions by and the frames carry. It depends on nothing,
//! so every crate can use it without linking the transport.

pub mod robot;
pub mod seeds;
