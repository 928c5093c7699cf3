//! The policy against independent references: a direct transcription of
//! torch.nn.Conv1d / nn.Linear semantics, hand-computed cases, and the
//! incremental evaluation against the full-window one.

use rally_policy::arch::DILATIONS;
use rally_policy::robot::{JOINT_COUNT, OBS_LEN};
use rally_policy::{
    ActError, ActionFilter, Architecture, CnnSpec, Evaluation, HISTORY_LEN, MlpSpec, Normalizer,
    Policy, PolicyParams, SwapError,
};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

type Window = Vec<[f32; OBS_LEN]>;

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// out[o][t] = b[o] + sum_i sum_k w[o][i][k] * x[i][t + k * dilation], valid
/// padding (torch.nn.Conv1d), accumulated in f64.
fn conv1d(x: &[Vec<f64>], weight: &[f32], bias: &[f32], dilation: usize) -> Vec<Vec<f64>> {
    let (cin, len) = (x.len(), x[0].len());
    let cout = bias.len();
    let out_len = len - dilation;
    (0..cout)
        .map(|o| {
            (0..out_len)
                .map(|t| {
                    let mut sum = f64::from(bias[o]);
                    for (i, row) in x.iter().enumerate() {
                        for k in 0..2 {
                            sum += f64::from(weight[(o * cin + i) * 2 + k]) * row[t + k * dilation];
                        }
                    }
                    sum
                })
                .collect()
        })
        .collect()
}

fn linear(x: &[f64], weight: &[f32], bias: &[f32]) -> Vec<f64> {
    bias.iter()
        .enumerate()
        .map(|(o, &b)| {
            let row = &weight[o * x.len()..(o + 1) * x.len()];
            f64::from(b)
                + row
                    .iter()
                    .zip(x)
                    .map(|(&w, &v)| f64::from(w) * v)
                    .sum::<f64>()
        })
        .collect()
}

/// The PyTorch module's forward pass on one normalized window (oldest first).
fn reference_forward(params: &PolicyParams, window: &Window) -> [f32; JOINT_COUNT] {
    let tensor = |name: &str| params.tensor(name).unwrap();
    let output: Vec<f64> = match params.architecture() {
        Architecture::Cnn(spec) => {
            // Channels are the 11 features, length is time.
            let mut x: Vec<Vec<f64>> = (0..OBS_LEN)
                .map(|c| window.iter().map(|obs| f64::from(obs[c])).collect())
                .collect();
            for (layer, dilation) in DILATIONS.into_iter().enumerate() {
                let n = layer + 1;
                let filter = conv1d(
                    &x,
                    tensor(&format!("conv{n}.filter.weight")),
                    tensor(&format!("conv{n}.filter.bias")),
                    dilation,
                );
                x = if spec.gated()[layer] {
                    let gate = conv1d(
                        &x,
                        tensor(&format!("conv{n}.gate.weight")),
                        tensor(&format!("conv{n}.gate.bias")),
                        dilation,
                    );
                    filter
                        .iter()
                        .zip(&gate)
                        .map(|(f, g)| {
                            f.iter()
                                .zip(g)
                                .map(|(f, g)| f.tanh() * sigmoid(*g))
                                .collect()
                        })
                        .collect()
                } else {
                    filter
                        .iter()
                        .map(|f| f.iter().map(|v| v.tanh()).collect())
                        .collect()
                };
            }
            assert!(x.iter().all(|channel| channel.len() == 1));
            let features: Vec<f64> = x.iter().map(|channel| channel[0]).collect();
            if spec.has_head() {
                linear(&features, tensor("head.weight"), tensor("head.bias"))
                    .iter()
                    .map(|v| v.tanh())
                    .collect()
            } else {
                features
            }
        }
        Architecture::Mlp(spec) => {
            let mut x: Vec<f64> = window
                .iter()
                .flat_map(|obs| obs.iter().map(|&v| f64::from(v)))
                .collect();
            for layer in 0..spec.layer_sizes().len() {
                let n = layer + 1;
                x = linear(
                    &x,
                    tensor(&format!("fc{n}.weight")),
                    tensor(&format!("fc{n}.bias")),
                )
                .iter()
                .map(|v| v.tanh())
                .collect();
            }
            x
        }
    };
    std::array::from_fn(|j| output[j] as f32)
}

fn random_observation(rng: &mut ChaCha8Rng) -> [f32; OBS_LEN] {
    std::array::from_fn(|i| rng.random_range(-2.0f32..2.0) + i as f32 * 0.1)
}

fn random_normalizer(rng: &mut ChaCha8Rng) -> Normalizer {
    Normalizer::new(
        std::array::from_fn(|_| rng.random_range(-0.5f32..0.5)),
        std::array::from_fn(|_| rng.random_range(0.5f32..2.0)),
        Some(3.0),
    )
    .unwrap()
}

/// Runs an episode through the policy and the reference; returns the largest difference.
fn compare_with_reference(params: &PolicyParams, evaluation: Evaluation, seed: u64) -> f32 {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut policy = Policy::with_evaluation(params, evaluation);
    let mut worst = 0.0f32;
    for _episode in 0..3 {
        policy.reset();
        let mut window: Window = Vec::new();
        for _step in 0..20 {
            let observation = random_observation(&mut rng);
            let normalized = params.normalizer().apply(&observation);
            if window.is_empty() {
                window = vec![normalized; HISTORY_LEN];
            } else {
                window.remove(0);
                window.push(normalized);
            }
            let expected = reference_forward(params, &window);
            let actual = policy.act(&observation).unwrap();
            for (a, e) in actual.iter().zip(&expected) {
                worst = worst.max((a - e).abs());
            }
        }
    }
    worst
}

fn architectures() -> Vec<Architecture> {
    vec![
        Architecture::Cnn(CnnSpec::ES),
        Architecture::Cnn(CnnSpec::new(&[16, 32, 16], &[true; 3]).unwrap()),
        Architecture::Cnn(CnnSpec::new(&[32, 64, 32], &[true; 3]).unwrap()),
        Architecture::Cnn(CnnSpec::new(&[5, 7, 8], &[false, true, true]).unwrap()),
        Architecture::Mlp(MlpSpec::baseline()),
    ]
}

#[test]
fn every_architecture_matches_the_torch_semantics_reference() {
    for (index, architecture) in architectures().into_iter().enumerate() {
        let mut rng = ChaCha8Rng::seed_from_u64(100 + index as u64);
        let mut params = PolicyParams::initialize(architecture.clone(), index as u64);
        params.set_normalizer(random_normalizer(&mut rng));
        for evaluation in [Evaluation::Incremental, Evaluation::FullWindow] {
            let worst = compare_with_reference(&params, evaluation, 7);
            assert!(
                worst < 1e-5,
                "{} {evaluation:?}: differs from the reference by {worst}",
                architecture.describe()
            );
        }
    }
}

#[test]
fn incremental_equals_full_window_bit_for_bit_over_a_long_episode() {
    for (index, architecture) in architectures().into_iter().enumerate() {
        let mut rng = ChaCha8Rng::seed_from_u64(index as u64);
        let mut params = PolicyParams::initialize(architecture, 40 + index as u64);
        params.set_normalizer(random_normalizer(&mut rng));
        let mut incremental = Policy::with_evaluation(&params, Evaluation::Incremental);
        let mut full = Policy::with_evaluation(&params, Evaluation::FullWindow);
        for step in 0..3000 {
            if step % 700 == 0 {
                incremental.reset();
                full.reset();
            }
            let observation = random_observation(&mut rng);
            let a = incremental.act(&observation).unwrap();
            let b = full.act(&observation).unwrap();
            assert_eq!(a.map(f32::to_bits), b.map(f32::to_bits), "step {step}");
        }
    }
}

/// Only conv1 channel 0 (newest tap of feature 0, weight 0.1), conv2 channel 0
/// (older tap of channel 0, weight 1) and conv3 channel 0 (older tap, weight 1)
/// are non-zero, all ungated: action 0 follows the input along the
/// receptive-field path t -> t-4 (conv3) -> t-6 (conv2) -> x[t-6] (conv1).
#[test]
fn dilations_reach_the_hand_computed_input_columns() {
    let spec = CnnSpec::new(&[8, 12, 8], &[false; 3]).unwrap();
    let architecture = Architecture::Cnn(spec);
    let mut flat = vec![0.0; architecture.num_params()];
    let layout = architecture.layout();
    let offset = |name: &str| layout.iter().find(|t| t.name == name).unwrap().offset;
    // weight[o=0][i=0][k]: index (o * cin + i) * 2 + k.
    flat[offset("conv1.filter.weight") + 1] = 0.1;
    flat[offset("conv2.filter.weight")] = 1.0;
    flat[offset("conv3.filter.weight")] = 1.0;
    let params = PolicyParams::new(architecture, flat, Normalizer::identity()).unwrap();
    let mut policy = Policy::new(&params);
    let mut actions = Vec::new();
    for t in 0..10 {
        let mut observation = [0.0; OBS_LEN];
        observation[0] = t as f32;
        actions.push(policy.act(&observation).unwrap());
    }
    for (t, action) in actions.iter().enumerate() {
        // At the episode's start the history holds observation 0 (value 0).
        let source = t.saturating_sub(6) as f32;
        let expected = (0.1f64 * source as f64).tanh().tanh().tanh();
        // The network's tanh is a vectorizable approximation (within ~1e-7 of
        // the exact value), not libm's, so compare with a tolerance.
        assert!(
            (action[0] as f64 - expected).abs() < 1e-6,
            "step {t}: {} vs {expected}",
            action[0]
        );
        assert!(action[1..].iter().all(|&a| a == 0.0));
    }
    assert_eq!(actions[6][0], 0.0);
    assert!(actions[7][0] > 0.0);
}

/// All weights zero: each action is tanh of its conv3 bias (here 0.5 * joint).
#[test]
fn zero_weights_give_tanh_of_the_last_bias() {
    let architecture = Architecture::Cnn(CnnSpec::ES);
    let mut flat = vec![0.0; 976];
    let bias = architecture
        .layout()
        .into_iter()
        .find(|t| t.name == "conv3.filter.bias")
        .unwrap();
    for joint in 0..JOINT_COUNT {
        flat[bias.offset + joint] = 0.5 * joint as f32 - 1.0;
    }
    let params = PolicyParams::new(architecture, flat, Normalizer::identity()).unwrap();
    let actions = Policy::new(&params).act(&[3.0; OBS_LEN]).unwrap();
    for (joint, action) in actions.iter().enumerate() {
        let expected = (0.5 * joint as f64 - 1.0).tanh();
        assert!(
            (*action as f64 - expected).abs() < 3e-7,
            "{action} vs {expected}"
        );
    }
}

/// New weights or a new normalizer mid-episode: from then on the actions are
/// bit-identical to those of a policy that had them from the episode's start,
/// because the receptive field is the 8-step window the policy keeps.
#[test]
fn mid_episode_swaps_equal_a_policy_that_had_the_new_parameters_all_along() {
    let architectures = [
        Architecture::Cnn(CnnSpec::ES),
        Architecture::Cnn(CnnSpec::new(&[16, 32, 16], &[true; 3]).unwrap()),
        Architecture::Mlp(MlpSpec::baseline()),
    ];
    for (index, architecture) in architectures.into_iter().enumerate() {
        let mut rng = ChaCha8Rng::seed_from_u64(50 + index as u64);
        let old = PolicyParams::initialize(architecture.clone(), 1);
        let mut new = PolicyParams::initialize(architecture.clone(), 2);
        new.set_normalizer(random_normalizer(&mut rng));
        let episode: Vec<_> = (0..40).map(|_| random_observation(&mut rng)).collect();
        for evaluation in [Evaluation::Incremental, Evaluation::FullWindow] {
            let mut reference = Policy::with_evaluation(&new, evaluation);
            let expected: Vec<_> = episode.iter().map(|o| reference.act(o).unwrap()).collect();
            // Swap after 3 steps (window still padded with the first observation) and after 20.
            for swap_at in [3, 20] {
                let swaps: [&dyn Fn(&mut Policy); 2] = [
                    &|p: &mut Policy| p.set_params(&new).unwrap(),
                    &|p: &mut Policy| {
                        p.set_flat(new.flat()).unwrap();
                        p.set_normalizer(*new.normalizer());
                    },
                ];
                for swap in swaps {
                    let mut policy = Policy::with_evaluation(&old, evaluation);
                    for (step, observation) in episode.iter().enumerate() {
                        if step == swap_at {
                            swap(&mut policy);
                        }
                        let action = policy.act(observation).unwrap();
                        if step >= swap_at {
                            assert_eq!(
                                action.map(f32::to_bits),
                                expected[step].map(f32::to_bits),
                                "{} {evaluation:?} swap at {swap_at}, step {step}",
                                architecture.describe()
                            );
                        } else {
                            assert_ne!(action, expected[step]);
                        }
                    }
                }
            }
        }
    }
}

#[test]
fn swapping_another_architecture_is_refused() {
    let mut policy = Policy::new(&PolicyParams::initialize(Architecture::Cnn(CnnSpec::ES), 1));
    let mlp = PolicyParams::initialize(Architecture::Mlp(MlpSpec::baseline()), 1);
    let error = policy.set_params(&mlp).unwrap_err();
    assert!(matches!(error, SwapError::ArchitectureMismatch { .. }));
    assert_eq!(
        error.to_string(),
        "parameters are for mlp hidden 50,10, the running policy is cnn channels 8,12,8 gating 1,1,0"
    );
    assert_eq!(
        policy.set_flat(&mlp.flat()[..976 - 1]),
        Err(rally_policy::FlatError::WrongLength {
            expected: 976,
            found: 975
        })
    );
}

#[test]
fn action_filter_runs_after_the_network() {
    let mut params = PolicyParams::initialize(Architecture::Cnn(CnnSpec::ES), 5);
    params.set_action_filter_hz(Some(3.0)).unwrap();
    let mut filtered = Policy::new(&params);
    let mut raw = Policy::new(&params);
    raw.set_action_filter(None);
    let mut filter = ActionFilter::new(3.0).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    for _ in 0..40 {
        let observation = random_observation(&mut rng);
        let expected = filter.apply(&raw.act(&observation).unwrap());
        assert_eq!(filtered.act(&observation).unwrap(), expected);
    }
}

#[test]
fn same_seed_same_actions() {
    let run = || {
        let params = PolicyParams::initialize(Architecture::Mlp(MlpSpec::baseline()), 11);
        let mut policy = Policy::new(&params);
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        (0..100)
            .map(|_| policy.act(&random_observation(&mut rng)).unwrap())
            .collect::<Vec<_>>()
    };
    assert_eq!(run(), run());
}

#[test]
fn non_finite_observations_are_reported_not_propagated() {
    let params = PolicyParams::initialize(Architecture::Cnn(CnnSpec::ES), 5);
    let mut policy = Policy::new(&params);
    let good = [0.1; OBS_LEN];
    let before = policy.act(&good).unwrap();
    let mut bad = good;
    bad[9] = f32::NAN;
    assert!(matches!(
        policy.act(&bad),
        Err(ActError::NonFiniteObservation { feature: 9, .. })
    ));
    bad[9] = f32::NEG_INFINITY;
    assert!(matches!(
        policy.act(&bad),
        Err(ActError::NonFiniteObservation { feature: 9, .. })
    ));
    // The refused observations did not enter the history.
    assert_eq!(policy.act(&good).unwrap(), before);

    // Finite but overflowing after normalization.
    let mut tiny_std = [1.0; OBS_LEN];
    tiny_std[2] = 1e-30;
    let mut overflowing = params.clone();
    overflowing.set_normalizer(Normalizer::new([0.0; OBS_LEN], tiny_std, None).unwrap());
    let mut huge = good;
    huge[2] = 1e30;
    assert_eq!(
        Policy::new(&overflowing).act(&huge),
        Err(ActError::NonFiniteNormalized { feature: 2 })
    );
}

#[test]
fn actions_scale_to_velocity_limits() {
    let velocities =
        rally_policy::actions_to_velocities(&[1.0, -1.0, 0.5, 0.0, 0.0, 0.0, 0.0, 1.0]);
    let limits = rally_policy::robot::VELOCITY_LIMITS;
    assert_eq!(velocities[0], limits[0]);
    assert_eq!(velocities[1], -limits[1]);
    assert_eq!(velocities[2], 0.5 * limits[2]);
    assert_eq!(velocities[7], limits[7]);
}

/// Bits of an act result, so that equal means bit-identical; errors by their Debug text
/// (a refused NaN is not equal to itself).
fn result_bits(result: Result<[f32; JOINT_COUNT], ActError>) -> Result<[u32; JOINT_COUNT], String> {
    result
        .map(|actions| actions.map(f32::to_bits))
        .map_err(|error| format!("{error:?}"))
}

#[test]
fn act_pair_equals_two_separate_acts_bit_for_bit() {
    let mut rng = ChaCha8Rng::seed_from_u64(77);
    for architecture in architectures() {
        // Two weight vectors, normalizers and (for one) an action filter: a pair of ES
        // perturbations. Every architecture is tried, including pairs that cannot be
        // evaluated together (the MLP, a full-window CNN), which fall back.
        let mut first = PolicyParams::initialize(architecture.clone(), 1);
        let mut second = PolicyParams::initialize(architecture.clone(), 2);
        first.set_normalizer(random_normalizer(&mut rng));
        second.set_normalizer(random_normalizer(&mut rng));
        second.set_action_filter_hz(Some(12.0)).unwrap();
        for evaluation in [Evaluation::Incremental, Evaluation::FullWindow] {
            let (mut paired_a, mut paired_b) = (
                Policy::new(&first),
                Policy::with_evaluation(&second, evaluation),
            );
            let (mut alone_a, mut alone_b) = (paired_a.clone(), paired_b.clone());
            for step in 0..400 {
                // Episodes of different lengths, starting at different steps.
                if step % 97 == 0 {
                    paired_a.reset();
                    alone_a.reset();
                }
                if step % 41 == 13 {
                    paired_b.reset();
                    alone_b.reset();
                }
                let mut observations = [random_observation(&mut rng), random_observation(&mut rng)];
                // Now and then a refused observation in one of the two.
                if step % 53 == 7 {
                    observations[step % 2][3] = f32::NAN;
                }
                let [a, b] = Policy::act_pair(
                    &mut paired_a,
                    &mut paired_b,
                    [&observations[0], &observations[1]],
                );
                assert_eq!(
                    result_bits(a),
                    result_bits(alone_a.act(&observations[0])),
                    "{architecture:?} {evaluation:?} step {step}, first"
                );
                assert_eq!(
                    result_bits(b),
                    result_bits(alone_b.act(&observations[1])),
                    "{architecture:?} {evaluation:?} step {step}, second"
                );
            }
        }
    }
}
