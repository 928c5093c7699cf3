//! The rollout's single-pass scoring (`score_episode`) against the per-term definitions it
//! replaces (`reward_terms`, `episode_smoothness`, `JointRange::extend`), bit for bit, on
//! simulated episodes: the shipped policy, freshly initialized ones (harsher motion), and
//! threshold sets from the defaults to ones most steps violate.

use std::path::Path;

use rally_policy::{Architecture, CnnSpec, Policy, PolicyParams, actions_to_velocities};
use rally_sim::{BallDistribution, SimConfig};
use rally_trainer::rewards::{RewardTerms, RewardThresholds, reward_terms, score_episode};
use rally_trainer::rollout::Environment;
use rally_trainer::sim_env::SimEnvironment;
use rally_trainer::smoothness::{JointRange, episode_smoothness};

fn run_episode(env: &mut SimEnvironment, policy: &mut Policy, seed: u64) {
    let mut observation = env.reset(seed).unwrap();
    policy.reset();
    loop {
        let actions = policy.act(&observation.to_f32()).unwrap();
        match env.step(&actions_to_velocities(&actions)).unwrap() {
            Some(next) => observation = next,
            None => break,
        }
    }
}

fn threshold_sets() -> Vec<RewardThresholds> {
    let default = RewardThresholds::default();
    vec![
        default.clone(),
        // Tight enough that a good share of the steps violates each per-step term.
        RewardThresholds {
            base_rotation_limit: 1.0,
            joint_limit_margin: 0.3,
            velocity_fraction: 0.2,
            acceleration_fraction: 0.05,
            jerk_per_acceleration: 1.0,
            window_half_width: [0.2; 8],
            ..default.clone()
        },
        RewardThresholds {
            base_rotation_limit: 1.3,
            joint_limit_margin: 0.15,
            velocity_fraction: 0.5,
            acceleration_fraction: 0.3,
            jerk_per_acceleration: 5.0,
            window_half_width: [0.5, 0.1, 0.6, 0.5, 0.5, 0.6, 0.6, 0.8],
            ..default
        },
    ]
}

/// Terms whose value lay strictly inside (-1, 0) in some episode: the comparison saw
/// partial violation counts, not just all-or-nothing.
#[derive(Default)]
struct Seen {
    bbr: bool,
    ja: bool,
    v: bool,
    a: bool,
    j: bool,
    jw: bool,
}

fn partial(value: f64) -> bool {
    value < 0.0 && value > -1.0
}

#[test]
fn single_pass_scores_equal_the_per_term_definitions_bit_for_bit() {
    let shipped = rally_policy::load(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../policies/default.safetensors"),
    )
    .unwrap();
    let policies = [
        shipped,
        PolicyParams::initialize(Architecture::Cnn(CnnSpec::ES), 3),
        PolicyParams::initialize(Architecture::Cnn(CnnSpec::ES), 11),
    ];
    let thresholds = threshold_sets();
    let mut seen = Seen::default();
    let mut episodes = 0;
    for distribution in [BallDistribution::Forehand, BallDistribution::Full] {
        let mut env = SimEnvironment::new(SimConfig {
            distribution,
            ..SimConfig::default()
        })
        .unwrap();
        for (p, params) in policies.iter().enumerate() {
            let mut policy = Policy::new(params);
            for seed in 0..12u64 {
                run_episode(&mut env, &mut policy, 1000 * p as u64 + seed);
                let trace = env.trace();
                episodes += 1;
                for th in &thresholds {
                    let scores = score_episode(&trace, th);
                    let terms: RewardTerms = reward_terms(&trace, th);
                    let mut range = JointRange::default();
                    range.extend(trace.joint_positions);
                    // Debug prints every f64 in its shortest round-trip form with its sign,
                    // so equal text is equal bits.
                    assert_eq!(
                        format!("{:?}", scores.terms),
                        format!("{terms:?}"),
                        "terms, seed {seed}"
                    );
                    assert_eq!(
                        format!("{:?}", scores.smoothness),
                        format!("{:?}", episode_smoothness(trace.joint_velocities)),
                        "smoothness, seed {seed}"
                    );
                    assert_eq!(
                        format!("{:?}", scores.joint_range),
                        format!("{range:?}"),
                        "joint range, seed {seed}"
                    );
                    seen.bbr |= partial(terms.bbr);
                    seen.ja |= partial(terms.ja);
                    seen.v |= partial(terms.v);
                    seen.a |= partial(terms.a);
                    seen.j |= partial(terms.j);
                    seen.jw |= partial(terms.jw);
                }
            }
        }
    }
    assert_eq!(episodes, 72);
    assert!(
        seen.bbr && seen.ja && seen.v && seen.a && seen.j && seen.jw,
        "some per-step term never had a partial count: bbr {} ja {} v {} a {} j {} jw {}",
        seen.bbr,
        seen.ja,
        seen.v,
        seen.a,
        seen.j,
        seen.jw
    );
}
