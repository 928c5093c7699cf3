//! Rally's policies: the paper's gated dilated CNN and the MLP baseline, the
//! observation normalizer, the Butterworth action filter, and safetensors
//! parameter blobs laid out like the equivalent PyTorch module.
//!
//! Data flows observation -> `Normalizer` -> network (`Policy`) ->
//! `ActionFilter` -> actions in [-1, 1] -> `actions_to_velocities` -> command.

pub mod arch;
pub mod blob;
pub mod filter;
pub mod hierarchical;
pub mod landing;
pub mod mirror;
mod network;
pub mod normalizer;
pub mod params;
pub mod policy;
pub mod probe;
pub mod robot;

pub use arch::{ArchError, Architecture, CnnSpec, HISTORY_LEN, MlpSpec, TensorSpec};
pub use blob::{BlobError, ContentHash, MAX_BLOB_BYTES, SaveError, load, parse_blob};
pub use filter::{ActionFilter, ButterworthCoefficients, FilterError};
pub use hierarchical::{
    AnyPolicy, HierarchicalParams, HierarchicalPolicy, PolicyBlob, SelectionRule, SubPolicy,
};
pub use network::Evaluation;
pub use normalizer::{Normalizer, NormalizerError, ObsStats, ObsStatsError, ObsSums};
pub use params::{FlatError, PolicyParams, Provenance};
pub use policy::{ActError, Policy, SwapError};
pub use probe::{ProbeError, probe};
pub use robot::actions_to_velocities;
