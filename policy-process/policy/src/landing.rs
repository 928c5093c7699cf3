//! Where an incoming ball will land, predicted from its first observed positions by the
//! flight equations, as a real system with a ball tracker would: no access to the
//! simulator's throw.
//!
//! The observation carries the ball's centre (table frame: origin at the table's centre,
//! z up from the playing surface, the robot's half at y < 0) at 100 Hz, possibly delayed by
//! a few steps (a delayed start repeats the first position) and noisy. The predictor
//!
//! 1. skips the positions before the ball is seen to move (a delayed start),
//! 2. fits position and velocity at the newest sample to the moving samples by least
//!    squares, with the acceleration of the flight model at the first fit's velocity
//!    (gravity, and quadratic drag when the model has it),
//! 3. integrates the flight model forward (RK4) until the ball's centre comes down to one
//!    radius above the surface on the robot's half, and reports that x.
//!
//! Everything is in fixed arrays: pushing and predicting allocate nothing.

use crate::robot::CONTROL_HZ;

/// Samples kept for the fit; more are ignored (the prediction is made early in the flight).
pub const MAX_SAMPLES: usize = 32;
/// A position this far (m) from the first one means the ball is moving (a throw moves
/// 3.5 cm or more per step; the observation noise is a centimetre at most).
const MOVED: f64 = 0.025;
/// Integration step of the forward prediction (s).
const PREDICTION_DT: f64 = 0.002;
/// A ball that has not landed this long after the newest sample never will (s).
const MAX_PREDICTION_TIME: f64 = 3.0;

/// The ball's flight between contacts: a = (0, 0, -gravity) - drag_constant |v| v.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FlightModel {
    /// Gravitational acceleration (m/s^2), in [0.1, 100].
    pub gravity: f64,
    /// k of the quadratic drag (1/m); 0 for the paper's drag-free flight.
    pub drag_constant: f64,
    /// Ball radius (m), in [0, 0.5]: the ball lands when its centre is this high above the table
    /// surface.
    pub ball_radius: f64,
}

impl FlightModel {
    fn acceleration(&self, velocity: [f64; 3]) -> [f64; 3] {
        let speed = norm(velocity);
        let drag = self.drag_constant * speed;
        [
            -drag * velocity[0],
            -drag * velocity[1],
            -self.gravity - drag * velocity[2],
        ]
    }

    /// Why a model cannot predict, if it cannot.
    pub fn validate(&self) -> Result<(), FlightError> {
        let ok = |v: f64, low: f64, high: f64| v.is_finite() && (low..=high).contains(&v);
        if !ok(self.gravity, 0.1, 100.0) {
            return Err(FlightError::Gravity(self.gravity));
        }
        if !ok(self.drag_constant, 0.0, 10.0) {
            return Err(FlightError::DragConstant(self.drag_constant));
        }
        if !ok(self.ball_radius, 0.0, 0.5) {
            return Err(FlightError::BallRadius(self.ball_radius));
        }
        Ok(())
    }
}

/// Why a [`FlightModel`] cannot predict: the setting out of range, with its value.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum FlightError {
    /// `gravity` is not in [0.1, 100].
    Gravity(f64),
    /// `drag_constant` is not in [0, 10].
    DragConstant(f64),
    /// `ball_radius` is not in [0, 0.5].
    BallRadius(f64),
}

impl std::fmt::Display for FlightError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            FlightError::Gravity(value) => write!(f, "gravity {value} is not in [0.1, 100]"),
            FlightError::DragConstant(value) => {
                write!(f, "drag constant {value} is not in [0, 10]")
            }
            FlightError::BallRadius(value) => write!(f, "ball radius {value} is not in [0, 0.5]"),
        }
    }
}

impl std::error::Error for FlightError {}

fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

fn axpy(a: f64, x: [f64; 3], y: [f64; 3]) -> [f64; 3] {
    [a * x[0] + y[0], a * x[1] + y[1], a * x[2] + y[2]]
}

/// Position and velocity at the newest sample.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BallEstimate {
    /// Ball centre (m, table frame: origin at the table's centre, z up from the surface).
    pub position: [f64; 3],
    /// Ball velocity (m/s, table frame).
    pub velocity: [f64; 3],
}

/// The moving samples of one flight and the prediction they give.
#[derive(Clone, Debug)]
pub struct LandingPredictor {
    model: FlightModel,
    first: Option<[f64; 3]>,
    /// Steps since the first sample of the episode.
    step: u32,
    /// (step, position) of the samples since the ball was seen to move.
    samples: [(u32, [f64; 3]); MAX_SAMPLES],
    count: usize,
}

impl LandingPredictor {
    /// A predictor with no sample yet.
    pub fn new(model: FlightModel) -> Self {
        Self {
            model,
            first: None,
            step: 0,
            samples: [(0, [0.0; 3]); MAX_SAMPLES],
            count: 0,
        }
    }

    /// The flight equations the prediction integrates.
    pub fn model(&self) -> &FlightModel {
        &self.model
    }

    /// Replaces the flight model; the samples are kept.
    pub fn set_model(&mut self, model: FlightModel) {
        self.model = model;
    }

    /// Forgets the flight (a new episode).
    pub fn reset(&mut self) {
        self.first = None;
        self.step = 0;
        self.count = 0;
    }

    /// Takes the ball position of the next control step.
    pub fn push(&mut self, ball: [f64; 3]) {
        match self.first {
            None => {
                self.first = Some(ball);
                self.step = 0;
            }
            Some(_) => self.step += 1,
        }
        let first = self.first.unwrap_or(ball);
        let moving = self.count > 0 || norm(axpy(-1.0, first, ball)) > MOVED;
        if moving && self.count < MAX_SAMPLES {
            self.samples[self.count] = (self.step, ball);
            self.count += 1;
        }
    }

    /// Samples since the ball was seen to move.
    pub fn moving_samples(&self) -> usize {
        self.count
    }

    /// Least-squares position and velocity at the newest sample (two or more moving
    /// samples), with the model's acceleration at the first fit's velocity.
    pub fn estimate(&self) -> Option<BallEstimate> {
        if self.count < 2 {
            return None;
        }
        let samples = &self.samples[..self.count];
        let newest = samples[self.count - 1].0;
        let dt = 1.0 / f64::from(CONTROL_HZ);
        // t <= 0: seconds before the newest sample.
        let time = |step: u32| -(f64::from(newest - step)) * dt;
        let fit = |acceleration: [f64; 3]| {
            // Per axis: p(t) - a t^2 / 2 = p0 + v0 t, a line by least squares.
            let n = samples.len() as f64;
            let mean_t = samples.iter().map(|&(s, _)| time(s)).sum::<f64>() / n;
            let spread: f64 = samples
                .iter()
                .map(|&(s, _)| (time(s) - mean_t).powi(2))
                .sum();
            let mut estimate = BallEstimate {
                position: [0.0; 3],
                velocity: [0.0; 3],
            };
            for axis in 0..3 {
                let y = |&(s, p): &(u32, [f64; 3])| {
                    let t = time(s);
                    p[axis] - 0.5 * acceleration[axis] * t * t
                };
                let mean_y = samples.iter().map(y).sum::<f64>() / n;
                let covariance: f64 = samples
                    .iter()
                    .map(|sample| (time(sample.0) - mean_t) * (y(sample) - mean_y))
                    .sum();
                let slope = covariance / spread;
                estimate.velocity[axis] = slope;
                estimate.position[axis] = mean_y - slope * mean_t;
            }
            estimate
        };
        let gravity_only = fit([0.0, 0.0, -self.model.gravity]);
        let refined = fit(self.model.acceleration(gravity_only.velocity));
        Some(refined)
    }

    /// The x where the ball will first come down to the surface on the robot's half,
    /// `None` with fewer than two moving samples, a ball going away from the robot, or
    /// one that does not land within a few seconds.
    pub fn predict_landing_x(&self) -> Option<f64> {
        let estimate = self.estimate()?;
        let toward_robot = estimate.velocity[1];
        if !toward_robot.is_finite() || toward_robot >= 0.0 {
            return None;
        }
        let (mut p, mut v) = (estimate.position, estimate.velocity);
        let h = PREDICTION_DT;
        let steps = (MAX_PREDICTION_TIME / h) as usize;
        let level = self.model.ball_radius;
        for _ in 0..steps {
            let (p0, v0) = (p, v);
            let a = |v: [f64; 3]| self.model.acceleration(v);
            let k1v = a(v0);
            let v2 = axpy(0.5 * h, k1v, v0);
            let k2v = a(v2);
            let v3 = axpy(0.5 * h, k2v, v0);
            let k3v = a(v3);
            let v4 = axpy(h, k3v, v0);
            let k4v = a(v4);
            for axis in 0..3 {
                p[axis] =
                    p0[axis] + h / 6.0 * (v0[axis] + 2.0 * v2[axis] + 2.0 * v3[axis] + v4[axis]);
                v[axis] = v0[axis]
                    + h / 6.0 * (k1v[axis] + 2.0 * k2v[axis] + 2.0 * k3v[axis] + k4v[axis]);
            }
            if p[2] <= level && v[2] < 0.0 {
                // Linear interpolation to the level within the step.
                let fraction = (p0[2] - level) / (p0[2] - p[2]);
                let fraction = if fraction.is_finite() {
                    fraction.clamp(0.0, 1.0)
                } else {
                    1.0
                };
                let x = p0[0] + fraction * (p[0] - p0[0]);
                let y = p0[1] + fraction * (p[1] - p0[1]);
                return (y < 0.0).then_some(x);
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MODEL: FlightModel = FlightModel {
        gravity: 9.81,
        drag_constant: 0.0,
        ball_radius: 0.02,
    };

    fn vacuum_position(p0: [f64; 3], v0: [f64; 3], t: f64) -> [f64; 3] {
        [
            p0[0] + v0[0] * t,
            p0[1] + v0[1] * t,
            p0[2] + v0[2] * t - 0.5 * 9.81 * t * t,
        ]
    }

    #[test]
    fn a_drag_free_flight_is_predicted_to_its_closed_form_landing() {
        let (p0, v0) = ([0.3, 1.3, 0.3], [-0.9, -6.0, 1.0]);
        // Landing: z(t) = radius.
        let (a, b, c): (f64, f64, f64) = (-0.5 * 9.81, v0[2], p0[2] - 0.02);
        let t_land = (-b - (b * b - 4.0 * a * c).sqrt()) / (2.0 * a);
        let x_land = p0[0] + v0[0] * t_land;
        let mut predictor = LandingPredictor::new(MODEL);
        assert_eq!(predictor.predict_landing_x(), None);
        for step in 0..6 {
            predictor.push(vacuum_position(p0, v0, step as f64 * 0.01));
        }
        // The first sample is where the ball starts, the rest are moving.
        assert_eq!(predictor.moving_samples(), 5);
        let estimate = predictor.estimate().unwrap();
        // At the newest sample, 50 ms after the start.
        let expected = [v0[0], v0[1], v0[2] - 9.81 * 0.05];
        for (estimated, expected) in estimate.velocity.iter().zip(expected) {
            assert!((estimated - expected).abs() < 1e-9);
        }
        let predicted = predictor.predict_landing_x().unwrap();
        assert!((predicted - x_land).abs() < 1e-4, "{predicted} vs {x_land}");
    }

    #[test]
    fn a_delayed_start_is_skipped_and_reset_forgets_the_flight() {
        let (p0, v0) = ([-0.2, 1.2, 0.25], [0.5, -5.0, 1.5]);
        let mut delayed = LandingPredictor::new(MODEL);
        let mut prompt = LandingPredictor::new(MODEL);
        for _ in 0..3 {
            delayed.push(p0);
        }
        for step in 0..6 {
            let p = vacuum_position(p0, v0, step as f64 * 0.01);
            delayed.push(p);
            prompt.push(p);
        }
        let (a, b) = (
            delayed.predict_landing_x().unwrap(),
            prompt.predict_landing_x().unwrap(),
        );
        assert!((a - b).abs() < 1e-9, "{a} vs {b}");
        delayed.reset();
        assert_eq!(delayed.moving_samples(), 0);
        assert_eq!(delayed.predict_landing_x(), None);
    }

    #[test]
    fn a_ball_going_away_has_no_landing_on_the_robots_half() {
        let mut predictor = LandingPredictor::new(MODEL);
        for step in 0..5 {
            predictor.push(vacuum_position(
                [0.0, -1.0, 0.3],
                [0.0, 4.0, 1.0],
                step as f64 * 0.01,
            ));
        }
        assert_eq!(predictor.predict_landing_x(), None);
    }

    #[test]
    fn bad_models_are_named() {
        let bad = FlightModel {
            gravity: f64::NAN,
            ..MODEL
        };
        assert!(matches!(bad.validate(), Err(FlightError::Gravity(g)) if g.is_nan()));
        assert!(bad.validate().unwrap_err().to_string().contains("gravity"));
        let bad = FlightModel {
            drag_constant: -1.0,
            ..MODEL
        };
        assert_eq!(bad.validate(), Err(FlightError::DragConstant(-1.0)));
        assert_eq!(
            bad.validate().unwrap_err().to_string(),
            "drag constant -1 is not in [0, 10]"
        );
        let bad = FlightModel {
            ball_radius: 0.75,
            ..MODEL
        };
        assert_eq!(bad.validate(), Err(FlightError::BallRadius(0.75)));
        assert!(MODEL.validate().is_ok());
    }
}
