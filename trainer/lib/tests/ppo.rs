//! PPO: GAE, the clipped objective and the value loss against hand-computed cases, the
//! networks' sizes, the exported blob's forward pass against the training one, learning on
//! the toy task, exact resume, thread-count independence, and bad `[ppo]` settings.

mod common;

use std::sync::atomic::AtomicBool;

use candle_core::{Device, Tensor};
use common::{ToyEnv, scratch_dir};
use rally_contract::robot::{JOINT_COUNT, OBS_LEN};
use rally_policy::{CnnSpec, Evaluation, HISTORY_LEN, Normalizer, Policy};
use rally_trainer::config::Experiment;
use rally_trainer::ppo::model::{self, Layout, LossCoefficients, MinibatchTensors, Model};
use rally_trainer::ppo::{
    PpoCheckpoint, PpoTrainer, clipped_surrogate, export_params, gae, orthogonal_init, value_loss,
};
use rally_trainer::rollout::EnvironmentError;
use rally_trainer::train::RunEnd;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

#[test]
fn gae_matches_a_hand_computed_episode() {
    // gamma 0.9, lambda 0.8; terminal after step 2.
    // delta2 = 1 - 0.3 = 0.7, A2 = 0.7
    // delta1 = 0.9 * 0.3 - 0.4 = -0.13, A1 = -0.13 + 0.72 * 0.7 = 0.374
    // delta0 = 0.9 * 0.4 - 0.5 = -0.14, A0 = -0.14 + 0.72 * 0.374 = 0.12928
    let (a, r) = gae(&[0.0, 0.0, 1.0], &[0.5, 0.4, 0.3], 0.9, 0.8);
    for (x, y) in a.iter().zip([0.12928, 0.374, 0.7]) {
        assert!(close(*x, y, 1e-12), "{a:?}");
    }
    for (x, y) in r.iter().zip([0.62928, 0.774, 1.0]) {
        assert!(close(*x, y, 1e-12), "{r:?}");
    }
    // lambda 1, gamma 1: advantages are return-to-go minus value.
    let (a, _) = gae(&[1.0, 2.0], &[0.0, 0.5], 1.0, 1.0);
    assert_eq!(a, vec![3.0, 1.5]);
}

#[test]
fn clipped_objective_takes_the_pessimistic_side() {
    // A > 0: the gain is capped at (1 + eps) A; below 1 - eps it is not clipped.
    assert!(close(clipped_surrogate(1.5, 2.0, 0.2), -2.4, 1e-12));
    assert!(close(clipped_surrogate(0.5, 2.0, 0.2), -1.0, 1e-12));
    // A < 0: the penalty is never reduced by clipping.
    assert!(close(clipped_surrogate(0.5, -1.0, 0.2), 0.8, 1e-12));
    assert!(close(clipped_surrogate(1.5, -1.0, 0.2), 1.5, 1e-12));
    assert!(close(clipped_surrogate(1.0, 3.0, 0.2), -3.0, 1e-12));
}

#[test]
fn value_loss_clipped_and_unclipped() {
    assert!(close(value_loss(1.0, 0.5, 2.0, None), 0.5, 1e-12));
    // Clipped prediction 0.5 + 0.2 = 0.7: 0.5 * max(1, 1.69).
    assert!(close(value_loss(1.0, 0.5, 2.0, Some(0.2)), 0.845, 1e-12));
    // Inside the clip range both agree.
    assert!(close(value_loss(0.6, 0.5, 2.0, Some(0.2)), 0.98, 1e-12));
}

#[test]
fn the_papers_ppo_sizes_have_their_parameter_counts() {
    let spec = |c: [usize; 3]| CnnSpec::new(&c, &[true; 3]).unwrap();
    // Policy + log-std + value (the paper counts both networks: 2.4k - 36k).
    let small = Layout::new(spec([8, 12, 8]), spec([8, 12, 8]));
    assert_eq!(small.policy_len, 1176);
    assert_eq!(small.total, 1176 + 8 + 1185);
    let medium = Layout::new(spec([16, 32, 16]), spec([16, 32, 16]));
    assert_eq!(medium.total, 5064 + 8 + 4945);
    let large = Layout::new(spec([32, 64, 32]), spec([32, 64, 32]));
    assert_eq!(large.total, 18312 + 8 + 18081);
}

/// A layout, random parameters of a visible scale and a batch of windows.
fn random_model(channels: [usize; 3], seed: u64) -> Model {
    let spec = CnnSpec::new(&channels, &[true; 3]).unwrap();
    let layout = Layout::new(spec, spec);
    let mut flat = orthogonal_init(&layout, -0.5, seed);
    // The policy's output layer starts near 0 (gain 0.01): scale it up for the test.
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for x in &mut flat {
        *x += 0.3 * ((rand::Rng::next_u64(&mut rng) >> 11) as f32 / (1u64 << 53) as f32 - 0.5);
    }
    Model::new(layout, &flat).unwrap()
}

fn experiment(source: &str) -> Result<Experiment, String> {
    Experiment::parse(source, std::path::Path::new("ppo.toml")).map_err(|e| e.to_string())
}

fn ppo_toml(channels: &str, updates: u64, extra: &str) -> String {
    format!(
        r#"
name = "ppo-toy"
seed = 5
algorithm = "ppo"

[policy]
architecture = {{ kind = "cnn", channels = [{channels}], gated = [true, true, true] }}
init_scale = 1.0
observation_clip = 5.0

[ppo]
episodes_per_update = 24
epochs = 4
minibatches = 4
learning_rate = 0.003
gamma = 0.99
gae_lambda = 0.95
clip = 0.2
value_coef = 0.5
max_grad_norm = 0.5
init_log_std = -1.0
value_channels = [{channels}]
{extra}

[training]
updates = {updates}
checkpoint_every = 2
check_every = 3
check_episodes = 8

[[stages]]
name = "only"
ball = "forehand"
rewards = {{ dtr = 1.0 }}
"#
    )
}

#[test]
fn exported_blob_acts_like_the_training_forward_pass() {
    for channels in [[8, 12, 8], [16, 32, 16]] {
        let model = random_model(channels, 3);
        let flat = model.flat().unwrap();
        let state = rally_trainer::ppo::PpoState {
            adam: rally_trainer::ppo::Adam::new(flat.len()),
            params: flat,
            update: 0,
            obs_stats: Default::default(),
            returns: Default::default(),
        };
        let exp = experiment(&ppo_toml(
            &channels.map(|c| c.to_string()).join(","),
            1,
            "state_normalization = false",
        ))
        .unwrap();
        let params = export_params(&exp, &model.layout, &state).unwrap();
        // The blob round-trips through bytes and passes the library's probe.
        let params = rally_policy::parse_blob(&params.to_bytes()).unwrap();
        let mut policy = Policy::with_evaluation(&params, Evaluation::FullWindow);
        let mut incremental = Policy::new(&params);
        let normalizer = Normalizer::identity().with_clip(Some(5.0)).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut window = [[0f32; OBS_LEN]; HISTORY_LEN];
        let mut worst = 0f32;
        for step in 0..20 {
            let mut obs = [0f32; OBS_LEN];
            common_fill(&mut rng, &mut obs);
            let normalized = normalizer.apply(&obs);
            if step == 0 {
                window = [normalized; HISTORY_LEN];
            } else {
                window.rotate_left(1);
                window[HISTORY_LEN - 1] = normalized;
            }
            let x = Model::windows(window.as_flattened(), 1).unwrap();
            let mean = model.forward(&x).unwrap().mean.to_vec2::<f32>().unwrap();
            let acted = policy.act(&obs).unwrap();
            let acted_incremental = incremental.act(&obs).unwrap();
            for j in 0..JOINT_COUNT {
                worst = worst.max((mean[0][j] - acted[j]).abs());
                worst = worst.max((mean[0][j] - acted_incremental[j]).abs());
            }
        }
        assert!(worst < 1e-5, "{channels:?}: worst difference {worst}");
    }
}

fn common_fill(rng: &mut ChaCha8Rng, out: &mut [f32]) {
    for x in out {
        *x = 2.0 * ((rand::Rng::next_u64(rng) >> 11) as f32 / (1u64 << 53) as f32) - 1.0;
    }
}

#[test]
fn the_candle_loss_is_the_hand_written_objective() {
    let model = random_model([8, 12, 8], 4);
    let n = 6;
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut windows = vec![0f32; n * HISTORY_LEN * OBS_LEN];
    common_fill(&mut rng, &mut windows);
    let mut actions = vec![0f32; n * JOINT_COUNT];
    common_fill(&mut rng, &mut actions);
    let old_log_prob: Vec<f32> = (0..n).map(|i| -3.0 + 0.4 * i as f32).collect();
    let old_value: Vec<f32> = (0..n).map(|i| 0.1 * i as f32).collect();
    let advantages: Vec<f32> = (0..n).map(|i| i as f32 - 2.5).collect();
    let returns: Vec<f32> = (0..n).map(|i| 0.3 * i as f32 - 0.2).collect();
    let cpu = &Device::Cpu;
    let t = |v: &[f32]| Tensor::from_slice(v, n, cpu).unwrap();
    let batch = MinibatchTensors {
        windows: Model::windows(&windows, n).unwrap(),
        actions: Tensor::from_slice(&actions, (n, JOINT_COUNT), cpu).unwrap(),
        old_log_prob: t(&old_log_prob),
        old_value: t(&old_value),
        advantages: t(&advantages),
        returns: t(&returns),
    };
    let c = LossCoefficients {
        clip: 0.2,
        value_clip: Some(0.1),
        value_coef: 0.5,
        entropy_coef: 0.01,
    };
    let (_, parts) = model::loss(&model, &batch, c).unwrap();
    // The same from the forward pass's numbers, with the hand-written formulas.
    let out = model.forward(&batch.windows).unwrap();
    let mean = out.mean.to_vec2::<f32>().unwrap();
    let log_std = out.log_std.to_vec1::<f32>().unwrap();
    let value = out.value.to_vec1::<f32>().unwrap();
    let (mut policy, mut vloss) = (0.0, 0.0);
    for i in 0..n {
        let mut lp = 0.0;
        for j in 0..JOINT_COUNT {
            let (m, s) = (f64::from(mean[i][j]), f64::from(log_std[j]));
            let z = (f64::from(actions[i * JOINT_COUNT + j]) - m) / s.exp();
            lp += -0.5 * z * z - s - 0.5 * (2.0 * std::f64::consts::PI).ln();
        }
        let ratio = (lp - f64::from(old_log_prob[i])).exp();
        policy += clipped_surrogate(ratio, f64::from(advantages[i]), 0.2) / n as f64;
        vloss += value_loss(
            f64::from(value[i]),
            f64::from(old_value[i]),
            f64::from(returns[i]),
            Some(0.1),
        ) / n as f64;
    }
    let entropy: f64 = log_std
        .iter()
        .map(|&s| 0.5 + 0.5 * (2.0 * std::f64::consts::PI).ln() + f64::from(s))
        .sum();
    assert!(
        close(parts.policy, policy, 1e-4 * policy.abs().max(1.0)),
        "{parts:?} {policy}"
    );
    assert!(close(parts.value, vloss, 1e-5), "{parts:?} {vloss}");
    assert!(close(parts.entropy, entropy, 1e-5));
    let total = policy + 0.5 * vloss - 0.01 * entropy;
    assert!(close(parts.total, total, 1e-4 * total.abs().max(1.0)));
}

#[test]
fn bad_ppo_settings_are_refused_naming_the_field() {
    let cases = [
        ("clip = 0.2", "clip = -0.1", "ppo.clip"),
        ("minibatches = 4", "minibatches = 0", "ppo.minibatches"),
        ("epochs = 4", "epochs = 0", "ppo.epochs"),
        ("gamma = 0.99", "gamma = 1.5", "ppo.gamma"),
        (
            "value_channels = [8,12,8]",
            "value_channels = [8, 12]",
            "ppo.value_channels",
        ),
        (
            "value_channels = [8,12,8]",
            "value_channels = [8, 0, 8]",
            "ppo.value_channels",
        ),
        (
            "value_channels = [8,12,8]",
            "value_channels = [8, 300, 8]",
            "ppo.value_channels",
        ),
        (
            "max_grad_norm = 0.5",
            "max_grad_norm = 0",
            "ppo.max_grad_norm",
        ),
        ("minibatches = 4", "minibatches = 25", "ppo.minibatches"),
        ("clip = 0.2", "clip = 0.2\nsurprise = 1", "surprise"),
    ];
    let good = ppo_toml("8,12,8", 2, "");
    experiment(&good).unwrap();
    for (from, to, field) in cases {
        assert!(good.contains(from), "{from}");
        let error = experiment(&good.replacen(from, to, 1)).unwrap_err();
        assert!(error.contains(field), "{to}: {error}");
        assert_eq!(error.lines().count(), 1, "{error}");
    }
    // No [ppo] with algorithm = "ppo"; an [es] table with it; PPO on an MLP.
    let without: String = good.replace("[ppo]", "[ignored]");
    assert!(experiment(&without).is_err());
    let cut = good.split("[ppo]").collect::<Vec<_>>();
    let rest = cut[1].split_once("[training]").unwrap().1;
    let error = experiment(&format!("{}[training]{rest}", cut[0])).unwrap_err();
    assert!(error.contains("ppo"), "{error}");
    let with_es = good.replace(
        "[training]",
        "[es]\ndirections = 1\nsigma = 0.1\nrepeats = 1\ntop_directions = 1\nshaping = \"none\"\nstate_normalization = true\noptimizer = { kind = \"sgd\", learning_rate = 0.1 }\n\n[training]",
    );
    let error = experiment(&with_es).unwrap_err();
    assert!(error.contains("es:"), "{error}");
    let mlp = good.replace(
        r#"{ kind = "cnn", channels = [8,12,8], gated = [true, true, true] }"#,
        r#"{ kind = "mlp", hidden = [50, 10] }"#,
    );
    let error = experiment(&mlp).unwrap_err();
    assert!(error.contains("policy.architecture"), "{error}");
    // The experiment copy written into a run parses back to the same experiment.
    let parsed = experiment(&good).unwrap();
    assert_eq!(experiment(&parsed.to_toml()).unwrap(), parsed);
}

fn make() -> Result<ToyEnv, EnvironmentError> {
    Ok(ToyEnv::new())
}

fn train(
    dir: &std::path::Path,
    updates: u64,
    run_for: Option<u64>,
    resume: bool,
    threads: usize,
) -> PpoCheckpoint {
    let exp = experiment(&ppo_toml("8,12,8", updates, "")).unwrap();
    let mut trainer = PpoTrainer::start(exp, dir, resume, threads, &make).unwrap();
    let end = trainer
        .run(run_for, &AtomicBool::new(false), &mut |_| {})
        .unwrap();
    assert_eq!(end, RunEnd::Finished);
    PpoCheckpoint::load(&dir.join("checkpoints/latest.json")).unwrap()
}

#[test]
fn ppo_resumes_bit_identically_on_any_thread_count() {
    let straight = scratch_dir("ppo-straight");
    let split = scratch_dir("ppo-split");
    let one = scratch_dir("ppo-one-thread");
    let a = train(&straight, 4, None, false, 2);
    let half = train(&split, 4, Some(2), false, 2);
    assert_eq!(half.ppo.update, 2);
    let b = train(&split, 4, None, true, 2);
    assert_eq!(b.ppo, a.ppo);
    assert_eq!(b.episodes, a.episodes);
    let c = train(&one, 4, None, false, 1);
    assert_eq!(c.ppo, a.ppo);
    let metrics = rally_trainer::metrics_log::read_metrics(&split.join("metrics.jsonl")).unwrap();
    assert_eq!(metrics.len(), 4);
    assert!(metrics.iter().all(|m| m.ppo.is_some()));
    // The checkpoint's blob is a normal Rally blob of the policy.
    let blob = rally_policy::load(split.join("checkpoints/latest.safetensors")).unwrap();
    assert_eq!(blob.num_params(), 1176);
    assert!(split.join("best.safetensors").exists());
}

#[test]
fn ppo_improves_the_toy_return() {
    let dir = scratch_dir("ppo-learns");
    let exp = experiment(&ppo_toml("8,12,8", 30, "")).unwrap();
    let mut trainer = PpoTrainer::start(exp, &dir, false, 2, &make).unwrap();
    let mut returns = Vec::new();
    trainer
        .run(None, &AtomicBool::new(false), &mut |m| {
            returns.push(m.mean_return)
        })
        .unwrap();
    let first = returns[..5].iter().sum::<f64>() / 5.0;
    let last = returns[returns.len() - 5..].iter().sum::<f64>() / 5.0;
    eprintln!("toy return: first {first:.3}, last {last:.3}");
    assert!(
        last > first + 0.1,
        "first {first:.3}, last {last:.3}: {returns:?}"
    );
}
