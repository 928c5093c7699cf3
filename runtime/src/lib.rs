//! Frames and clocks: pacing, pinning, latency accounting, iceoryx2 plumbing.
