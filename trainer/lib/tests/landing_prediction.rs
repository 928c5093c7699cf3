//! The hierarchical policy's landing predictor (rally_policy::landing) against the
//! simulator's own landing points: full-table throws, with and without drag, with and
//! without the paper's observation noise and delays, the robot holding still.

use rally_contract::robot::JOINT_COUNT;
use rally_policy::landing::{FlightModel, LandingPredictor};
use rally_sim::{BallDistribution, Disturbances, SimConfig, World};

/// Observations the predictor sees before the hierarchical rule decides (its default).
const SAMPLES: usize = 8;

/// |predicted - actual landing x| of `throws` throws, sorted.
fn errors(config: SimConfig, throws: u64) -> Vec<f64> {
    let model = FlightModel {
        gravity: config.gravity,
        drag_constant: config.drag_constant(),
        ball_radius: config.ball_radius,
    };
    let mut world = World::new(config).unwrap();
    let mut predictor = LandingPredictor::new(model);
    let mut errors = Vec::new();
    for seed in 0..throws {
        let first = world.reset(seed).unwrap();
        predictor.reset();
        let ball = |o: &rally_sim::Observation| o.ball.map(|v| f64::from(v as f32));
        predictor.push(ball(&first));
        while predictor.moving_samples() < SAMPLES {
            let step = world.step(&[0.0; JOINT_COUNT]);
            assert!(
                !step.done,
                "seed {seed}: the episode ended before the prediction"
            );
            predictor.push(ball(&step.observation));
        }
        let predicted = predictor
            .predict_landing_x()
            .expect("an incoming throw lands");
        let landed = world.record().throw.target.x;
        errors.push((predicted - landed).abs());
    }
    errors.sort_by(f64::total_cmp);
    errors
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

#[test]
fn predicted_landing_points_match_the_simulators_within_the_noise() {
    let full = SimConfig {
        distribution: BallDistribution::Full,
        ..SimConfig::default()
    };
    let mut drag = full.clone();
    drag.drag.enabled = true;
    let mut disturbed = drag.clone();
    disturbed.disturbances = Disturbances::paper();
    // (configuration, bound on the median error, bound on the largest error), metres. The
    // throws themselves land within 5 mm of their target; the noise is up to 1 cm per axis
    // per observation.
    let cases = [
        ("no drag", full, 0.002, 0.005),
        ("drag", drag, 0.002, 0.005),
        ("drag, noise and delays", disturbed, 0.03, 0.12),
    ];
    for (name, config, median_bound, max_bound) in cases {
        let errors = errors(config, 400);
        let (median, p99, max) = (
            quantile(&errors, 0.5),
            quantile(&errors, 0.99),
            errors[errors.len() - 1],
        );
        eprintln!("{name}: median {median:.4} m, p99 {p99:.4} m, max {max:.4} m");
        assert!(median < median_bound, "{name}: median error {median} m");
        assert!(max < max_bound, "{name}: largest error {max} m");
    }
}
