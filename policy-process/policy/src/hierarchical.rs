//! The paper's hand-engineered baseline for full-table play: a forehand and a backhand
//! sub-policy and a fixed rule that picks one per throw from the ball's predicted landing x
//! (`crate::landing`), and the one blob that holds all three.
//!
//! The rule: each observation goes to both sub-policies, so each keeps the whole
//! observation window whichever acts; the landing x is predicted from the moving ball
//! samples seen so far, and once `samples` of them have been seen the choice is fixed for
//! the rest of the episode: the forehand sub-policy when the predicted x >= `threshold_x`
//! (or no prediction), the backhand one otherwise. Before that the side of the current
//! prediction acts (the forehand before there is one).
//!
//! The blob (safetensors): metadata `format` = `rally-hierarchical`, `format_version`,
//! the rule's `rule.*` keys, and each sub-network's metadata under `forehand.` and
//! `backhand.`; tensors are each sub-network's state_dict and normalizer under the same
//! prefixes, so `{k[len("forehand."):]: v for k, v in state.items() if
//! k.startswith("forehand.")}` loads into the PyTorch module of a single blob.

use std::collections::HashMap;
use std::fmt;
use std::path::Path;

use sha2::{Digest, Sha256};

use crate::blob::{
    self, BlobError, ContentHash, NETWORK_KEYS, SaveError, check_format, format_of,
    network_tensor_names, open_safetensors, parse_network, safetensors_bytes, unexpected_tensor,
};
use crate::landing::{FlightError, FlightModel, LandingPredictor, MAX_SAMPLES};
use crate::params::PolicyParams;
use crate::policy::{ActError, Policy, SwapError};
use crate::robot::{JOINT_COUNT, OBS_LEN};

/// Value of the `format` metadata key of a hierarchical blob.
pub const FORMAT_NAME: &str = "rally-hierarchical";
/// Value of its `format_version` key this library reads and writes.
pub const FORMAT_VERSION: &str = "1";

const KEY_THRESHOLD: &str = "rule.threshold_x";
const KEY_SAMPLES: &str = "rule.samples";
const KEY_GRAVITY: &str = "rule.gravity";
const KEY_DRAG: &str = "rule.drag_constant";
const KEY_RADIUS: &str = "rule.ball_radius";
const RULE_KEYS: [&str; 5] = [
    KEY_THRESHOLD,
    KEY_SAMPLES,
    KEY_GRAVITY,
    KEY_DRAG,
    KEY_RADIUS,
];

/// Half the table's width (m): a threshold outside it would send every throw to one side.
const TABLE_HALF_WIDTH: f64 = 0.7625;

/// Which sub-policy acts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SubPolicy {
    /// The sub-policy for throws predicted to land at x >= the rule's threshold, or with no
    /// prediction.
    Forehand,
    /// The sub-policy for throws predicted to land at x < the rule's threshold.
    Backhand,
}

impl SubPolicy {
    /// The blob prefix (without the dot) and the name in messages.
    pub fn name(self) -> &'static str {
        match self {
            SubPolicy::Forehand => "forehand",
            SubPolicy::Backhand => "backhand",
        }
    }
}

/// The fixed rule that picks a sub-policy.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SelectionRule {
    /// Throws predicted to land at x >= this (m) go to the forehand sub-policy.
    pub threshold_x: f64,
    /// Moving ball samples after which the choice is fixed.
    pub samples: usize,
    /// The flight equations the prediction integrates.
    pub flight: FlightModel,
}

impl Default for SelectionRule {
    /// The centre line, eight moving samples (the paper's noise gives a median landing
    /// error of about 2 cm there), the drag-free flight of the default simulator.
    fn default() -> Self {
        SelectionRule {
            threshold_x: 0.0,
            samples: 8,
            flight: FlightModel {
                gravity: 9.81,
                drag_constant: 0.0,
                ball_radius: 0.02,
            },
        }
    }
}

/// Why a rule cannot be used.
#[derive(Clone, Debug, PartialEq)]
pub enum RuleError {
    /// `threshold_x` is not within the table's half width.
    Threshold(f64),
    /// `samples` is not in [2, `MAX_SAMPLES`].
    Samples(usize),
    /// The flight model is not valid.
    Flight(FlightError),
}

impl fmt::Display for RuleError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RuleError::Threshold(x) => write!(
                f,
                "threshold x {x} is not within the table's half width {TABLE_HALF_WIDTH}"
            ),
            RuleError::Samples(samples) => {
                write!(f, "samples {samples} is not in [2, {MAX_SAMPLES}]")
            }
            RuleError::Flight(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for RuleError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            RuleError::Flight(e) => Some(e),
            RuleError::Threshold(_) | RuleError::Samples(_) => None,
        }
    }
}

impl SelectionRule {
    /// Checks that the threshold lies within the table's half width (0.7625 m), that
    /// `samples` is in [2, `MAX_SAMPLES`] and that the flight model is valid.
    pub fn validate(&self) -> Result<(), RuleError> {
        if !(self.threshold_x.is_finite() && self.threshold_x.abs() <= TABLE_HALF_WIDTH) {
            return Err(RuleError::Threshold(self.threshold_x));
        }
        if !(2..=MAX_SAMPLES).contains(&self.samples) {
            return Err(RuleError::Samples(self.samples));
        }
        self.flight.validate().map_err(RuleError::Flight)
    }

    /// The sub-policy for a predicted landing x (`None`: no prediction, the forehand).
    pub fn side_of(&self, landing_x: Option<f64>) -> SubPolicy {
        match landing_x {
            Some(x) if x < self.threshold_x => SubPolicy::Backhand,
            _ => SubPolicy::Forehand,
        }
    }

    fn metadata(&self) -> Vec<(String, String)> {
        [
            (KEY_THRESHOLD, self.threshold_x.to_string()),
            (KEY_SAMPLES, self.samples.to_string()),
            (KEY_GRAVITY, self.flight.gravity.to_string()),
            (KEY_DRAG, self.flight.drag_constant.to_string()),
            (KEY_RADIUS, self.flight.ball_radius.to_string()),
        ]
        .into_iter()
        .map(|(key, value)| (key.to_string(), value))
        .collect()
    }

    fn parse(metadata: &HashMap<String, String>) -> Result<SelectionRule, BlobError> {
        let text = |key: &'static str| {
            metadata
                .get(key)
                .ok_or(BlobError::MissingMetadataKey { key })
        };
        let number = |key: &'static str| -> Result<f64, BlobError> {
            let value = text(key)?;
            value.parse().map_err(|_| BlobError::InvalidMetadata {
                key,
                value: value.clone(),
                reason: "not a number".into(),
            })
        };
        let samples_text = text(KEY_SAMPLES)?;
        let samples = samples_text
            .parse()
            .map_err(|_| BlobError::InvalidMetadata {
                key: KEY_SAMPLES,
                value: samples_text.clone(),
                reason: "not an unsigned integer".into(),
            })?;
        let rule = SelectionRule {
            threshold_x: number(KEY_THRESHOLD)?,
            samples,
            flight: FlightModel {
                gravity: number(KEY_GRAVITY)?,
                drag_constant: number(KEY_DRAG)?,
                ball_radius: number(KEY_RADIUS)?,
            },
        };
        rule.validate().map_err(|e| BlobError::InvalidMetadata {
            key: "rule",
            value: format!("{rule:?}"),
            reason: e.to_string(),
        })?;
        Ok(rule)
    }
}

/// The parameters of a hierarchical policy: two networks and the rule.
#[derive(Clone, Debug, PartialEq)]
pub struct HierarchicalParams {
    /// The network for throws the rule sends to the forehand side.
    pub forehand: PolicyParams,
    /// The network for throws the rule sends to the backhand side.
    pub backhand: PolicyParams,
    /// The rule that picks between them each episode.
    pub rule: SelectionRule,
}

impl HierarchicalParams {
    /// The network of `side`.
    pub fn sub_policy(&self, side: SubPolicy) -> &PolicyParams {
        match side {
            SubPolicy::Forehand => &self.forehand,
            SubPolicy::Backhand => &self.backhand,
        }
    }

    /// SHA-256 over the format, the rule's metadata (sorted) and the two sub-networks'
    /// content hashes: the same networks and rule always have the same hash, and it is
    /// never a single network's.
    pub fn content_hash(&self) -> ContentHash {
        let mut hasher = Sha256::new();
        hasher.update(FORMAT_NAME.as_bytes());
        let mut rule = self.rule.metadata();
        rule.sort();
        for (key, value) in rule {
            hasher.update((key.len() as u64).to_le_bytes());
            hasher.update(key.as_bytes());
            hasher.update((value.len() as u64).to_le_bytes());
            hasher.update(value.as_bytes());
        }
        hasher.update(self.forehand.content_hash().as_bytes());
        hasher.update(self.backhand.content_hash().as_bytes());
        ContentHash::from_bytes(hasher.finalize().into())
    }

    /// [`content_hash`](Self::content_hash)'s first 8 bytes as a u64: the blob's identifier in
    /// frames.
    pub fn hash_u64(&self) -> u64 {
        self.content_hash().as_u64()
    }

    /// The blob's metadata as written: format, rule, each sub-network's under its prefix.
    pub fn metadata(&self) -> Vec<(String, String)> {
        let mut metadata = vec![
            ("format".to_string(), FORMAT_NAME.to_string()),
            ("format_version".to_string(), FORMAT_VERSION.to_string()),
        ];
        metadata.extend(self.rule.metadata());
        for side in [SubPolicy::Forehand, SubPolicy::Backhand] {
            for (key, value) in self.sub_policy(side).network_metadata() {
                metadata.push((format!("{}.{key}", side.name()), value));
            }
        }
        metadata
    }

    /// Every tensor in canonical order, (prefixed name, shape, values): the forehand
    /// network's, then the backhand's.
    pub fn tensors(&self) -> Vec<(String, Vec<usize>, &[f32])> {
        let mut tensors = Vec::new();
        for side in [SubPolicy::Forehand, SubPolicy::Backhand] {
            for (name, shape, values) in self.sub_policy(side).tensors() {
                tensors.push((format!("{}.{name}", side.name()), shape, values));
            }
        }
        tensors
    }

    /// The blob's bytes, deterministic.
    pub fn to_bytes(&self) -> Vec<u8> {
        safetensors_bytes(self.metadata(), &self.tensors())
    }

    /// Writes the blob next to `path` then renames it into place, so a reader never sees a
    /// half-written file.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), SaveError> {
        blob::write_atomically(path.as_ref(), &self.to_bytes())
    }
}

/// Parses and validates a hierarchical blob held in memory.
pub fn parse_hierarchical_blob(bytes: &[u8]) -> Result<HierarchicalParams, BlobError> {
    let (tensors, metadata) = open_safetensors(bytes)?;
    check_format(&metadata, FORMAT_NAME, FORMAT_VERSION)?;
    let mut keys: Vec<&String> = metadata.keys().collect();
    keys.sort();
    let mut sub_metadata: [HashMap<String, String>; 2] = Default::default();
    for key in keys {
        let known = key == "format" || key == "format_version" || RULE_KEYS.contains(&key.as_str());
        let sub = [SubPolicy::Forehand, SubPolicy::Backhand]
            .iter()
            .enumerate()
            .find_map(|(i, side)| {
                let rest = key.strip_prefix(side.name())?.strip_prefix('.')?;
                NETWORK_KEYS.contains(&rest).then_some((i, rest))
            });
        match (known, sub) {
            (true, _) => {}
            (false, Some((i, rest))) => {
                sub_metadata[i].insert(rest.to_string(), metadata[key].clone());
            }
            (false, None) => {
                return Err(BlobError::UnknownMetadataKey { key: key.clone() });
            }
        }
    }
    let rule = SelectionRule::parse(&metadata)?;
    let network = |side: SubPolicy, i: usize| {
        parse_network(&tensors, &sub_metadata[i], &format!("{}.", side.name())).map_err(|error| {
            BlobError::SubNetwork {
                name: side.name(),
                error: Box::new(error),
            }
        })
    };
    let forehand = network(SubPolicy::Forehand, 0)?;
    let backhand = network(SubPolicy::Backhand, 1)?;
    let mut expected = Vec::new();
    for (side, params) in [
        (SubPolicy::Forehand, &forehand),
        (SubPolicy::Backhand, &backhand),
    ] {
        for name in network_tensor_names(params.architecture()) {
            expected.push(format!("{}.{name}", side.name()));
        }
    }
    unexpected_tensor(&tensors, &expected)?;
    Ok(HierarchicalParams {
        forehand,
        backhand,
        rule,
    })
}

/// Any blob Rally runs: a single network or a hierarchical policy. The common single
/// network is kept inline, the rarer pair boxed.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Debug, PartialEq)]
pub enum PolicyBlob {
    /// A single network's blob (`rally-policy` format).
    Single(PolicyParams),
    /// A hierarchical blob (`rally-hierarchical` format): two networks and the rule.
    Hierarchical(Box<HierarchicalParams>),
}

impl PolicyBlob {
    /// Parses either kind, told apart by the `format` metadata key.
    pub fn parse(bytes: &[u8]) -> Result<PolicyBlob, BlobError> {
        let (_, metadata) = open_safetensors(bytes)?;
        if format_of(&metadata) == Some(FORMAT_NAME) {
            parse_hierarchical_blob(bytes).map(|p| PolicyBlob::Hierarchical(Box::new(p)))
        } else {
            blob::parse_blob(bytes).map(PolicyBlob::Single)
        }
    }

    /// Reads and parses a blob file of either kind (the same file checks as `blob::load`).
    pub fn load(path: impl AsRef<Path>) -> Result<PolicyBlob, BlobError> {
        PolicyBlob::parse(&blob::read_file(path.as_ref())?)
    }

    /// The content hash of whichever kind it is (a single network's or the hierarchical one).
    pub fn content_hash(&self) -> ContentHash {
        match self {
            PolicyBlob::Single(params) => params.content_hash(),
            PolicyBlob::Hierarchical(params) => params.content_hash(),
        }
    }

    /// [`content_hash`](Self::content_hash)'s first 8 bytes as a u64: the blob's identifier in
    /// frames.
    pub fn hash_u64(&self) -> u64 {
        self.content_hash().as_u64()
    }

    /// Writes the blob (atomically, as [`PolicyParams::save`]).
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), SaveError> {
        match self {
            PolicyBlob::Single(params) => params.save(path),
            PolicyBlob::Hierarchical(params) => params.save(path),
        }
    }

    /// One line: the kind and the architecture(s).
    pub fn describe(&self) -> String {
        match self {
            PolicyBlob::Single(params) => params.architecture().describe(),
            PolicyBlob::Hierarchical(params) => format!(
                "hierarchical: forehand {}, backhand {}, threshold x {} m after {} samples",
                params.forehand.architecture().describe(),
                params.backhand.architecture().describe(),
                params.rule.threshold_x,
                params.rule.samples
            ),
        }
    }
}

/// Two sub-policies and the rule, ready to act at 100 Hz: `act` allocates nothing.
#[derive(Clone, Debug)]
pub struct HierarchicalPolicy {
    forehand: Policy,
    backhand: Policy,
    rule: SelectionRule,
    predictor: LandingPredictor,
    chosen: Option<SubPolicy>,
}

impl HierarchicalPolicy {
    /// A policy in its first episode, each sub-policy built as [`Policy::new`] builds it.
    pub fn new(params: &HierarchicalParams) -> Self {
        Self {
            forehand: Policy::new(&params.forehand),
            backhand: Policy::new(&params.backhand),
            rule: params.rule,
            predictor: LandingPredictor::new(params.rule.flight),
            chosen: None,
        }
    }

    /// Starts a new episode: both sub-policies' histories, the landing prediction and the choice
    /// are cleared.
    pub fn reset(&mut self) {
        self.forehand.reset();
        self.backhand.reset();
        self.predictor.reset();
        self.chosen = None;
    }

    /// The sub-policy fixed for this episode, once the rule has decided.
    pub fn chosen(&self) -> Option<SubPolicy> {
        self.chosen
    }

    /// One control step: both sub-policies see the observation; the rule's side acts.
    #[inline]
    pub fn act(&mut self, observation: &[f32; OBS_LEN]) -> Result<[f32; JOINT_COUNT], ActError> {
        if let Some(feature) = observation.iter().position(|v| !v.is_finite()) {
            // Refused before the predictor sees it (the sub-policies refuse it too).
            return Err(ActError::NonFiniteObservation {
                feature,
                value: observation[feature],
            });
        }
        let ball = std::array::from_fn(|i| f64::from(observation[JOINT_COUNT + i]));
        self.predictor.push(ball);
        let forehand = self.forehand.act(observation);
        let backhand = self.backhand.act(observation);
        let side = match self.chosen {
            Some(side) => side,
            None => {
                let side = self.rule.side_of(self.predictor.predict_landing_x());
                if self.predictor.moving_samples() >= self.rule.samples {
                    self.chosen = Some(side);
                }
                side
            }
        };
        match side {
            SubPolicy::Forehand => forehand,
            SubPolicy::Backhand => backhand,
        }
    }

    /// Swaps in parameters whose sub-networks have the running ones' architectures, in place
    /// and without allocating; both observation windows and the episode's choice are kept.
    pub fn set_params(&mut self, params: &HierarchicalParams) -> Result<(), SwapError> {
        // Both checked before either changes, so a refused swap changes nothing; the error
        // (which clones the architectures) only on a mismatch.
        if self.takes_in_place(params) {
            self.forehand.set_params(&params.forehand)?;
            self.backhand.set_params(&params.backhand)?;
            self.rule = params.rule;
            self.predictor.set_model(params.rule.flight);
            return Ok(());
        }
        for (running, offered) in [
            (&self.forehand, &params.forehand),
            (&self.backhand, &params.backhand),
        ] {
            if running.architecture() != offered.architecture() {
                return Err(SwapError::ArchitectureMismatch {
                    running: running.architecture().clone(),
                    offered: offered.architecture().clone(),
                });
            }
        }
        unreachable!("one of the architectures differs")
    }

    /// Whether both sub-networks have the running ones' architectures.
    pub fn takes_in_place(&self, params: &HierarchicalParams) -> bool {
        self.forehand.architecture() == params.forehand.architecture()
            && self.backhand.architecture() == params.backhand.architecture()
    }
}

/// A policy of either kind; the single network inline (one indirection less on its hot
/// path), the pair boxed.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Debug)]
pub enum AnyPolicy {
    /// A single network.
    Single(Policy),
    /// A forehand and a backhand network with the rule that picks between them.
    Hierarchical(Box<HierarchicalPolicy>),
}

impl AnyPolicy {
    /// The policy for `blob`, in its first episode.
    pub fn new(blob: &PolicyBlob) -> Self {
        match blob {
            PolicyBlob::Single(params) => AnyPolicy::Single(Policy::new(params)),
            PolicyBlob::Hierarchical(params) => {
                AnyPolicy::Hierarchical(Box::new(HierarchicalPolicy::new(params)))
            }
        }
    }

    /// Starts a new episode (see [`Policy::reset`] and [`HierarchicalPolicy::reset`]).
    pub fn reset(&mut self) {
        match self {
            AnyPolicy::Single(policy) => policy.reset(),
            AnyPolicy::Hierarchical(policy) => policy.reset(),
        }
    }

    /// One control step: the newest observation in, 8 actions in [-1, 1] out.
    #[inline]
    pub fn act(&mut self, observation: &[f32; OBS_LEN]) -> Result<[f32; JOINT_COUNT], ActError> {
        match self {
            AnyPolicy::Single(policy) => policy.act(observation),
            AnyPolicy::Hierarchical(policy) => policy.act(observation),
        }
    }

    /// Takes `blob` in place when it is of the same kind and architecture(s) (no
    /// allocation, the history kept); `false` otherwise, nothing changed.
    pub fn adopt(&mut self, blob: &PolicyBlob) -> bool {
        match (self, blob) {
            (AnyPolicy::Single(policy), PolicyBlob::Single(params)) => {
                policy.architecture() == params.architecture() && policy.set_params(params).is_ok()
            }
            (AnyPolicy::Hierarchical(policy), PolicyBlob::Hierarchical(params)) => {
                policy.takes_in_place(params) && policy.set_params(params).is_ok()
            }
            _ => false,
        }
    }
}
