//! The fake simulator/policy processes (this crate's `examples/fake_node.rs`: the runtime's
//! serve loops over trivial backends) on top of this library's process helpers.

use crate::{Proc, Scratch};

/// The fake backends' executable, `target/<profile>/examples/fake_node`.
pub const FAKE_NODE: &str = "examples/fake_node";

/// A fake policy blob with all gains equal to `gain`.
pub fn fake_blob(gain: f64) -> Vec<u8> {
    let mut blob = b"FAKEPOL1".to_vec();
    for _ in 0..8 {
        blob.extend_from_slice(&gain.to_le_bytes());
    }
    blob
}

/// Writes [`fake_blob`]`(gain)` into the scratch directory; returns its path.
pub fn write_fake_blob(scratch: &Scratch, name: &str, gain: f64) -> String {
    let path = scratch.path_str(name);
    std::fs::write(&path, fake_blob(gain)).expect("write blob");
    path
}

/// `fake_node sim --instance I --report R <TEST_SCHED> <extra>`.
pub fn fake_sim(scratch: &Scratch, report: &str, extra: &[&str]) -> Proc {
    Proc::serve(FAKE_NODE, "sim", scratch, ("--report", report), extra)
}

/// `fake_node policy --instance I --policy P <TEST_SCHED> <extra>`.
pub fn fake_policy(scratch: &Scratch, blob: &str, extra: &[&str]) -> Proc {
    Proc::serve(FAKE_NODE, "policy", scratch, ("--policy", blob), extra)
}

/// A node of the test's own, to watch an instance's frames with a second subscriber.
pub fn watcher_node(
    instance: &shm_schemas::frames::InstanceName,
) -> iceoryx2::node::Node<iceoryx2::prelude::ipc::Service> {
    use iceoryx2::prelude::*;
    // As `ipc::create_node` does: creating a node cleans up dead nodes.
    rally_runtime::plumbing::ipc::remove_orphans();
    NodeBuilder::new()
        .name(&NodeName::new(&format!("rally.watcher.{instance}")).unwrap())
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .unwrap()
}
