//! The per-update costs of the distributed trainer that are not rollouts, on one core,
//! for the scaling model (docs/TRAINER.md, "Beyond one machine"): regenerating the
//! update's perturbation vectors (every rank does), the ES step (`tell`, rank 0; what
//! every rank would repeat if rank 0 broadcast the update's weights instead of the new
//! parameters), encoding an order and decoding the outcomes of an update. Prints JSON.
//!
//!     cargo run --release -p rally-benches --bin es_wire [-- EXPERIMENT.toml]

use std::borrow::Cow;
use std::path::Path;
use std::time::Instant;

use rally_policy::{Normalizer, ObsStats};
use rally_trainer::config::Experiment;
use rally_trainer::distributed::{
    Context, Detail, JobPlan, Message, Order, decode_message, decode_reply, encode_message,
    encode_reply,
};
use rally_trainer::es::{DirectionReturns, EsPipeline, EsState, ask};
use rally_trainer::rewards::RewardTerms;
use rally_trainer::rollout::EpisodeOutcome;
use rally_trainer::smoothness::{EpisodeSmoothness, JointRange};
use rally_trainer::train::initial_params;

/// Median seconds of `f` over `n` runs.
fn median(n: usize, mut f: impl FnMut()) -> f64 {
    let mut times: Vec<f64> = (0..n)
        .map(|_| {
            let started = Instant::now();
            f();
            started.elapsed().as_secs_f64()
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[n / 2]
}

fn main() {
    let path = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "experiments/forehand.toml".into());
    let experiment = Experiment::load(Path::new(&path)).expect("an experiment file");
    let es = experiment.stages[0].es_config(&experiment.es);
    let theta = initial_params(&experiment).unwrap().flat().to_vec();
    let dim = theta.len();
    let episodes = es.directions * 2 * es.repeats;

    let mut key = 0u64;
    let mut pipeline = EsPipeline::default();
    let regenerate_s = median(21, || {
        key += 1;
        std::hint::black_box(pipeline.perturbations(&es, key, dim));
    });

    let state = EsState::new(&es, theta.clone());
    let seeds = ask(&es, key);
    let returns: Vec<DirectionReturns> = (0..es.directions)
        .map(|d| DirectionReturns {
            plus: (d as f64 * 0.37).sin(),
            minus: (d as f64 * 0.11).cos(),
        })
        .collect();
    let tell_s = median(21, || {
        std::hint::black_box(
            pipeline
                .tell(&es, &state, &seeds, &returns, &ObsStats::default())
                .unwrap(),
        );
    });

    let order = Order {
        context: Context::Stage { run: 0, stage: 0 },
        plan: Cow::Owned(JobPlan::Train {
            run_seed: experiment.seed,
            update: 0,
            directions: es.directions as u32,
            repeats: es.repeats as u32,
            sigma: es.sigma,
            replays: Vec::new(),
        }),
        key: Some(key),
        theta: Cow::Borrowed(&theta),
        normalizer: Normalizer::identity(),
        detail: Detail::Training,
    };
    let message = encode_message(&Message::Batch(order.clone()));
    let encode_order_s = median(101, || {
        std::hint::black_box(encode_message(&Message::Batch(order.clone())));
    });
    let decode_order_s = median(101, || {
        std::hint::black_box(decode_message(&message).unwrap());
    });

    let mut stats = ObsStats::default();
    stats.push(&[0.25f64; rally_trainer::OBS_LEN]).unwrap();
    stats.push(&[0.5f64; rally_trainer::OBS_LEN]).unwrap();
    let outcome = EpisodeOutcome {
        episode_return: 0.5,
        hit: true,
        success: false,
        legal_success: false,
        arm_contacts: 0,
        max_acceleration_ratio: 0.9,
        steps: 150,
        landing_x: 0.3,
        landing_y: -0.6,
        throw_vy: -6.0,
        invalid_state: false,
        stroke: None,
        terms: RewardTerms::default(),
        smoothness: EpisodeSmoothness {
            velocity: 1.0,
            acceleration: 2.0,
            jerk: 3.0,
        },
        joint_range: JointRange::default(),
        obs_stats: stats,
    };
    let outcomes = vec![outcome; episodes];
    let reply = encode_reply(Ok(&outcomes), Detail::Training);
    let encode_reply_s = median(21, || {
        std::hint::black_box(encode_reply(Ok(&outcomes), Detail::Training));
    });
    let mut decoded = Vec::new();
    let decode_reply_s = median(21, || {
        decode_reply(&reply, Detail::Training, &mut decoded).unwrap();
    });
    // What rank 0 does with every outcome after the gather (the merge is in job order).
    let merge_s = median(21, || {
        let mut merged = ObsStats::default();
        for o in &outcomes {
            merged.merge(&o.obs_stats);
        }
        std::hint::black_box(merged);
    });

    println!(
        "{}",
        serde_json::json!({
            "experiment": path,
            "parameters": dim,
            "directions": es.directions,
            "top_directions": es.top_directions,
            "episodes_per_update": episodes,
            "order_bytes": message.len(),
            "outcome_bytes_per_update": reply.len(),
            "update_weights_bytes": es.top_directions * 8 + 8,
            "regenerate_perturbations_s": regenerate_s,
            "tell_s": tell_s,
            "encode_order_s": encode_order_s,
            "decode_order_s": decode_order_s,
            "encode_outcomes_s": encode_reply_s,
            "decode_outcomes_s": decode_reply_s,
            "merge_statistics_s": merge_s,
        })
    );
}
