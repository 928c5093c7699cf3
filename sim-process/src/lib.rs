//! The simulated table-tennis world.
