//! The serve loops: the simulator's ([`sim_loop`]) and the policy's ([`policy_loop`]), the
//! simulator's link to a hot standby, the rehearsal leads, and parameter publishing. Each
//! loop takes a plain config with one `validate()`; the command-line faces of those configs
//! are in [`crate::cli`].

pub mod inject;
pub mod params;
pub mod policy_loop;
pub mod rehearsal;
pub mod replay;
pub mod replay_world;
pub mod sim_loop;
pub mod standby;
