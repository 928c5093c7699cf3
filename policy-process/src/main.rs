//! `policy-process`: create, inspect and run policy parameter blobs offline.
//!
//! Every failure prints one line, `policy-process: <problem>`, and exits with code 2.

mod episode_csv;
mod serve;

use std::fmt;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Parser, Subcommand, ValueEnum};
use rally_policy::landing::FlightModel;
use rally_policy::{
    ActionFilter, AnyPolicy, Architecture, BlobError, CnnSpec, HierarchicalParams, MlpSpec,
    PolicyBlob, PolicyParams, SelectionRule, load,
};

use crate::episode_csv::{CsvError, read_observations, write_actions};

#[derive(Parser)]
#[command(
    name = "policy-process",
    version,
    about = "Rally's table-tennis policies"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Write a freshly initialized parameter blob.
    New(NewArgs),
    /// Show a blob's architecture, parameter count, metadata and content hash.
    Inspect(InspectArgs),
    /// Run a blob over one episode of observations (CSV) and write its actions (CSV).
    Infer(InferArgs),
    /// Join a forehand and a backhand blob and the selection rule into one hierarchical blob.
    Combine(CombineArgs),
    /// Write the blob's mirror image in the table's centre line (a forehand policy's
    /// backhand twin: docs/POLICY.md, "Mirrored policies").
    Mirror(MirrorArgs),
    /// Serve the 100 Hz loop over shared memory and accept parameter blobs.
    Serve(rally_runtime::cli::PolicyServeArgs),
}

#[derive(Clone, Copy, ValueEnum)]
enum ArchKind {
    /// Gated dilated CNN (the paper's ES policy).
    Cnn,
    /// MLP over the flattened 8-step window.
    Mlp,
}

#[derive(clap::Args)]
struct NewArgs {
    #[arg(long, value_enum)]
    arch: ArchKind,
    /// CNN: channels of the 3 layers (default 8,12,8). MLP: hidden widths (default 50,10).
    #[arg(long, value_delimiter = ',')]
    channels: Option<Vec<usize>>,
    /// CNN only: 1 (gated) or 0 per layer (default 1,1,0).
    #[arg(long, value_delimiter = ',', value_parser = parse_gate_flag)]
    gating: Option<Vec<bool>>,
    /// Seed of the ChaCha8 generator drawing the initial weights.
    #[arg(long)]
    seed: u64,
    /// Default action-filter cutoff stored in the blob, in Hz.
    #[arg(long)]
    action_filter_hz: Option<f64>,
    /// Observation clip stored in the blob (applied after normalization).
    #[arg(long)]
    obs_clip: Option<f32>,
    #[arg(long)]
    output: PathBuf,
}

#[derive(clap::Args)]
struct InspectArgs {
    /// Blob to inspect.
    path: PathBuf,
}

#[derive(clap::Args)]
struct InferArgs {
    #[arg(long)]
    params: PathBuf,
    /// One episode: rows of 11 numbers (8 joint positions, ball x y z), optional header line.
    #[arg(long)]
    input: PathBuf,
    /// Overrides the blob's action-filter cutoff, in Hz.
    #[arg(long)]
    action_filter_hz: Option<f64>,
    /// Where to write the actions (default: standard output).
    #[arg(long)]
    output: Option<PathBuf>,
}

#[derive(clap::Args)]
struct CombineArgs {
    /// The sub-policy for throws predicted to land at x >= --threshold-x.
    #[arg(long)]
    forehand: PathBuf,
    /// The sub-policy for the other throws.
    #[arg(long)]
    backhand: PathBuf,
    /// Landing x (m) that divides the two sub-policies' throws.
    #[arg(long, allow_negative_numbers = true, default_value_t = SelectionRule::default().threshold_x)]
    threshold_x: f64,
    /// Moving ball samples after which the choice is fixed for the episode.
    #[arg(long, default_value_t = SelectionRule::default().samples)]
    samples: usize,
    /// Gravity of the predictor's flight equations (m/s^2).
    #[arg(long, allow_negative_numbers = true, default_value_t = SelectionRule::default().flight.gravity)]
    gravity: f64,
    /// Quadratic drag constant k of a = g - k|v|v (1/m); 0 for drag-free flight.
    #[arg(long, allow_negative_numbers = true, default_value_t = SelectionRule::default().flight.drag_constant)]
    drag_constant: f64,
    /// Ball radius (m): the ball lands when its centre is this far above the table.
    #[arg(long, allow_negative_numbers = true, default_value_t = SelectionRule::default().flight.ball_radius)]
    ball_radius: f64,
    #[arg(long)]
    output: PathBuf,
}

#[derive(clap::Args)]
struct MirrorArgs {
    #[arg(long)]
    params: PathBuf,
    #[arg(long)]
    output: PathBuf,
}

fn parse_gate_flag(text: &str) -> Result<bool, String> {
    match text.trim() {
        "1" => Ok(true),
        "0" => Ok(false),
        other => Err(format!("`{other}` is not 0 or 1")),
    }
}

/// Failures of `new`.
#[derive(Debug)]
enum NewError {
    Architecture(rally_policy::ArchError),
    GatingForMlp,
    Filter(rally_policy::FilterError),
    Clip(rally_policy::NormalizerError),
    Save(rally_policy::SaveError),
    Stdout(std::io::Error),
}

impl fmt::Display for NewError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Architecture(e) => write!(f, "bad architecture: {e}"),
            Self::GatingForMlp => write!(f, "--gating applies to --arch cnn only"),
            Self::Filter(e) => write!(f, "{e}"),
            Self::Clip(e) => write!(f, "{e}"),
            Self::Save(e) => write!(f, "{e}"),
            Self::Stdout(e) => write!(f, "cannot write standard output: {e}"),
        }
    }
}

fn run_new(args: NewArgs) -> Result<(), NewError> {
    let architecture = match args.arch {
        ArchKind::Cnn => {
            let spec = CnnSpec::new(
                args.channels.as_deref().unwrap_or(&CnnSpec::ES.channels()),
                args.gating.as_deref().unwrap_or(&CnnSpec::ES.gated()),
            )
            .map_err(NewError::Architecture)?;
            Architecture::Cnn(spec)
        }
        ArchKind::Mlp => {
            if args.gating.is_some() {
                return Err(NewError::GatingForMlp);
            }
            let spec = match &args.channels {
                Some(hidden) => MlpSpec::new(hidden).map_err(NewError::Architecture)?,
                None => MlpSpec::baseline(),
            };
            Architecture::Mlp(spec)
        }
    };
    let mut params = PolicyParams::initialize(architecture, args.seed);
    params
        .set_action_filter_hz(args.action_filter_hz)
        .map_err(NewError::Filter)?;
    let normalizer = params
        .normalizer()
        .with_clip(args.obs_clip)
        .map_err(NewError::Clip)?;
    params.set_normalizer(normalizer);
    params.save(&args.output).map_err(NewError::Save)?;
    print_stdout(&format!(
        "{} {} parameters {} -> {}\n",
        params.content_hash(),
        params.architecture().describe(),
        params.num_params(),
        args.output.display()
    ))
    .map_err(NewError::Stdout)
}

/// Writes to standard output, reporting (not panicking on) a closed pipe.
fn print_stdout(text: &str) -> std::io::Result<()> {
    let mut stdout = std::io::stdout().lock();
    stdout.write_all(text.as_bytes())?;
    stdout.flush()
}

/// A blob that failed to load, shown with its path (I/O errors already name it).
#[derive(Debug)]
struct LoadFailure {
    path: PathBuf,
    error: BlobError,
}

impl fmt::Display for LoadFailure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.error {
            BlobError::Io { .. } => write!(f, "{}", self.error),
            other => write!(f, "{}: {other}", self.path.display()),
        }
    }
}

fn load_blob(path: &Path) -> Result<PolicyParams, LoadFailure> {
    load(path).map_err(|error| LoadFailure {
        path: path.to_path_buf(),
        error,
    })
}

fn load_any_blob(path: &Path) -> Result<PolicyBlob, LoadFailure> {
    PolicyBlob::load(path).map_err(|error| LoadFailure {
        path: path.to_path_buf(),
        error,
    })
}

fn run_mirror(args: MirrorArgs) -> Result<(), CombineError> {
    let params = load_blob(&args.params).map_err(CombineError::Load)?;
    let mirror = rally_policy::mirror::mirrored(&params);
    mirror.save(&args.output).map_err(CombineError::Save)?;
    print_stdout(&format!(
        "{} mirror of {} -> {}\n",
        mirror.content_hash(),
        params.content_hash(),
        args.output.display()
    ))
    .map_err(CombineError::Stdout)
}

/// Failures of `combine` and `mirror`.
#[derive(Debug)]
enum CombineError {
    Load(LoadFailure),
    Rule(rally_policy::hierarchical::RuleError),
    Save(rally_policy::SaveError),
    Stdout(std::io::Error),
}

impl fmt::Display for CombineError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Load(e) => write!(f, "{e}"),
            Self::Rule(e) => write!(f, "bad selection rule: {e}"),
            Self::Save(e) => write!(f, "{e}"),
            Self::Stdout(e) => write!(f, "cannot write standard output: {e}"),
        }
    }
}

fn run_combine(args: CombineArgs) -> Result<(), CombineError> {
    let rule = SelectionRule {
        threshold_x: args.threshold_x,
        samples: args.samples,
        flight: FlightModel {
            gravity: args.gravity,
            drag_constant: args.drag_constant,
            ball_radius: args.ball_radius,
        },
    };
    rule.validate().map_err(CombineError::Rule)?;
    let params = HierarchicalParams {
        forehand: load_blob(&args.forehand).map_err(CombineError::Load)?,
        backhand: load_blob(&args.backhand).map_err(CombineError::Load)?,
        rule,
    };
    params.save(&args.output).map_err(CombineError::Save)?;
    print_stdout(&format!(
        "{} {} -> {}\n",
        params.content_hash(),
        PolicyBlob::Hierarchical(Box::new(params.clone())).describe(),
        args.output.display()
    ))
    .map_err(CombineError::Stdout)
}

/// Failures of `inspect`.
#[derive(Debug)]
enum InspectError {
    Load(LoadFailure),
    Stdout(std::io::Error),
}

impl fmt::Display for InspectError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Load(e) => write!(f, "{e}"),
            Self::Stdout(e) => write!(f, "cannot write standard output: {e}"),
        }
    }
}

fn run_inspect(args: InspectArgs) -> Result<(), InspectError> {
    let blob = load_any_blob(&args.path).map_err(InspectError::Load)?;
    let mut lines = vec![
        format!("blob: {}", args.path.display()),
        format!("hash: {}", blob.content_hash()),
        format!("hash_u64: {:016x}", blob.hash_u64()),
    ];
    match &blob {
        PolicyBlob::Single(params) => lines.extend(describe_network(params, "")),
        PolicyBlob::Hierarchical(params) => {
            lines.push(format!("kind: {}", blob.describe()));
            let rule = &params.rule;
            lines.push(format!(
                "rule: forehand when the predicted landing x >= {} m, fixed after {} moving ball samples; flight: gravity {} m/s^2, drag constant {} 1/m, ball radius {} m",
                rule.threshold_x,
                rule.samples,
                rule.flight.gravity,
                rule.flight.drag_constant,
                rule.flight.ball_radius
            ));
            for (name, sub) in [
                ("forehand", &params.forehand),
                ("backhand", &params.backhand),
            ] {
                lines.push(format!("{name}:"));
                lines.push(format!("  hash: {}", sub.content_hash()));
                lines.extend(describe_network(sub, &format!("{name}.")));
            }
        }
    }
    lines.push(String::new());
    print_stdout(&lines.join("\n")).map_err(InspectError::Stdout)
}

/// A network's architecture, counts, metadata and tensors (tensor names under `prefix`).
fn describe_network(params: &PolicyParams, prefix: &str) -> Vec<String> {
    let normalizer_params = 2 * params.normalizer().mean().len();
    let mut lines = vec![
        format!("architecture: {}", params.architecture().describe()),
        format!(
            "parameters: {} (network) + {normalizer_params} (normalizer)",
            params.num_params()
        ),
        "metadata:".to_string(),
    ];
    lines.extend(
        params
            .metadata()
            .into_iter()
            .filter(|(key, _)| prefix.is_empty() || !key.starts_with("format"))
            .map(|(key, value)| format!("  {key} = {value}")),
    );
    lines.push("tensors:".to_string());
    lines.extend(
        params
            .architecture()
            .layout()
            .into_iter()
            .map(|tensor| format!("  {prefix}{} {:?}", tensor.name, tensor.shape)),
    );
    lines.push(format!("  {prefix}obs_norm.mean [11]"));
    lines.push(format!("  {prefix}obs_norm.std [11]"));
    if !prefix.is_empty() {
        for line in &mut lines {
            line.insert_str(0, "  ");
        }
    }
    lines
}

/// Failures of `infer`.
#[derive(Debug)]
enum InferError {
    Load(LoadFailure),
    Filter(rally_policy::FilterError),
    /// `--action-filter-hz` on a hierarchical blob (each sub-network has its own).
    FilterOfHierarchical,
    Input(CsvError),
    Act {
        line: usize,
        error: rally_policy::ActError,
    },
    Output {
        path: String,
        message: String,
    },
}

impl fmt::Display for InferError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Load(e) => write!(f, "{e}"),
            Self::Filter(e) => write!(f, "{e}"),
            Self::FilterOfHierarchical => write!(
                f,
                "--action-filter-hz applies to single-network blobs (a hierarchical blob's sub-networks carry their own)"
            ),
            Self::Input(e) => write!(f, "{e}"),
            Self::Act { line, error } => write!(f, "input line {line}: {error}"),
            Self::Output { path, message } => write!(f, "cannot write {path}: {message}"),
        }
    }
}

fn run_infer(args: InferArgs) -> Result<(), InferError> {
    let blob = load_any_blob(&args.params).map_err(InferError::Load)?;
    let episode = read_observations(&args.input).map_err(InferError::Input)?;
    let mut policy = AnyPolicy::new(&blob);
    if let Some(hz) = args.action_filter_hz {
        let filter = ActionFilter::new(hz).map_err(InferError::Filter)?;
        match &mut policy {
            AnyPolicy::Single(single) => single.set_action_filter(Some(filter)),
            AnyPolicy::Hierarchical(_) => return Err(InferError::FilterOfHierarchical),
        }
    }
    policy.reset();
    let mut actions = Vec::with_capacity(episode.len());
    for (line, observation) in &episode {
        let action = policy
            .act(observation)
            .map_err(|error| InferError::Act { line: *line, error })?;
        actions.push(action);
    }
    let (path, result) = match &args.output {
        Some(path) => (
            path.display().to_string(),
            std::fs::File::create(path).and_then(|file| {
                let mut writer = std::io::BufWriter::new(file);
                write_actions(&mut writer, &actions)?;
                writer.flush()
            }),
        ),
        None => {
            let mut stdout = std::io::stdout().lock();
            (
                "standard output".to_string(),
                write_actions(&mut stdout, &actions).and_then(|()| stdout.flush()),
            )
        }
    };
    result.map_err(|e| InferError::Output {
        path,
        message: e.to_string(),
    })
}

fn fail(message: impl fmt::Display) -> ExitCode {
    rally_cli::fail("policy-process", message, rally_cli::BAD_INPUT)
}

fn main() -> ExitCode {
    let cli = match rally_cli::parse::<Cli>("policy-process") {
        Ok(cli) => cli,
        Err(code) => return code,
    };
    let result = match cli.command {
        Command::New(args) => run_new(args).map_err(|e| e.to_string()),
        Command::Inspect(args) => run_inspect(args).map_err(|e| e.to_string()),
        Command::Infer(args) => run_infer(args).map_err(|e| e.to_string()),
        Command::Combine(args) => run_combine(args).map_err(|e| e.to_string()),
        Command::Mirror(args) => run_mirror(args).map_err(|e| e.to_string()),
        Command::Serve(args) => return serve::run(&args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(message) => fail(message),
    }
}
