//! Evaluation of any blob (`eval::evaluate_policy`, what `trainer eval` runs for the
//! hierarchical baseline) on the real simulator: a single network gives the report of the
//! training pool's evaluation; a hierarchical policy whose two sub-networks are that same
//! network gives it too (the rule only picks which identical network acts); one with a
//! network that cannot play on the backhand side loses exactly the throws the rule sends
//! there; and the report does not depend on the thread count.

use rally_policy::{AnyPolicy, HierarchicalParams, PolicyBlob, PolicyParams, SelectionRule};
use rally_sim::{BallDistribution, SimConfig};
use rally_trainer::eval::{self, EvalReport};
use rally_trainer::rollout::{Worker, WorkerPool};
use rally_trainer::sim_env::SimEnvironment;

const EPISODES: usize = 300;
const SEED: u64 = 11;

fn config() -> SimConfig {
    SimConfig {
        // The shipped network's own distribution (and its start pose), where it returns most
        // throws on both sides of the centre line.
        distribution: BallDistribution::Forehand,
        ..SimConfig::default()
    }
}

fn shipped() -> PolicyParams {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../policies/default.safetensors"
    );
    rally_policy::load(path).unwrap()
}

fn environments(threads: usize) -> Vec<SimEnvironment> {
    (0..threads)
        .map(|_| SimEnvironment::new(config()).unwrap())
        .collect()
}

fn evaluate(blob: &PolicyBlob, threads: usize) -> EvalReport {
    eval::evaluate_policy(environments(threads), &AnyPolicy::new(blob), EPISODES, SEED).unwrap()
}

#[test]
fn hierarchical_evaluation_agrees_with_the_single_networks_it_is_made_of() {
    let forehand = shipped();
    let single = PolicyBlob::Single(forehand.clone());
    // The training pool's evaluation of the same network.
    let workers = vec![Worker::paired(
        SimEnvironment::new(config()).unwrap(),
        SimEnvironment::new(config()).unwrap(),
        &forehand,
    )];
    let pooled = eval::evaluate(&mut WorkerPool::new(workers), &forehand, EPISODES, SEED).unwrap();
    let by_any = evaluate(&single, 1);
    assert_eq!(by_any, pooled);
    assert_eq!(
        evaluate(&single, 3),
        pooled,
        "thread count changed the report"
    );

    let twins = PolicyBlob::Hierarchical(Box::new(HierarchicalParams {
        forehand: forehand.clone(),
        backhand: forehand.clone(),
        rule: SelectionRule::default(),
    }));
    assert_eq!(evaluate(&twins, 2), pooled);

    // A backhand sub-network that never moves the arm returns nothing: every throw the
    // rule sends to it (x < 0, the report's backhand side; the drag-free prediction is
    // exact) is lost, and the forehand side, played by the same network as alone, is
    // returned exactly as often.
    let mut still = PolicyParams::initialize(forehand.architecture().clone(), 1);
    still.set_flat(&vec![0.0; still.num_params()]).unwrap();
    let split = PolicyBlob::Hierarchical(Box::new(HierarchicalParams {
        forehand: forehand.clone(),
        backhand: still,
        rule: SelectionRule::default(),
    }));
    let report = evaluate(&split, 2);
    assert_eq!(report.episodes, EPISODES);
    assert!(pooled.success_backhand.unwrap() > 0.5, "{pooled:?}");
    assert_eq!(report.success_backhand, Some(0.0), "{report:?}");
    assert_eq!(report.success_forehand, pooled.success_forehand);
    assert_eq!(report.hit_forehand, pooled.hit_forehand);
}

/// The world is symmetric in the centre line: the shipped forehand network, mirrored, plays
/// the backhand half from the backhand pose as well as the original plays the forehand half
/// (different throws, so within sampling noise), every hit a backhand stroke.
#[test]
fn the_mirrored_forehand_policy_plays_the_backhand_half_as_well_with_backhand_strokes() {
    const THROWS: usize = 600;
    let forehand = shipped();
    let backhand = rally_policy::mirror::mirrored(&forehand);
    let on = |dist: BallDistribution, params: &PolicyParams| {
        let config = SimConfig {
            distribution: dist,
            ..SimConfig::default()
        };
        let environments = (0..2)
            .map(|_| SimEnvironment::new(config.clone()).unwrap())
            .collect();
        let policy = AnyPolicy::new(&PolicyBlob::Single(params.clone()));
        eval::evaluate_policy(environments, &policy, THROWS, SEED).unwrap()
    };
    let original = on(BallDistribution::Forehand, &forehand);
    let mirror = on(BallDistribution::Backhand, &backhand);
    eprintln!(
        "forehand half S {:.3} H {:.3}; mirrored on the backhand half S {:.3} H {:.3}",
        original.success, original.hit, mirror.success, mirror.hit
    );
    assert!(original.success > 0.7, "{original:?}");
    // Two binomial samples of 600 at ~85%: a standard error of ~2 points for the difference.
    assert!(
        (original.success - mirror.success).abs() < 0.08,
        "{mirror:?}"
    );
    assert!((original.hit - mirror.hit).abs() < 0.08, "{mirror:?}");
    assert_eq!(original.backhand_stroke_hits, 0);
    assert_eq!(mirror.forehand_stroke_hits, 0);
    assert!(mirror.backhand_stroke_hits > THROWS / 2);
}
