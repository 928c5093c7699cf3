//! Optional low-pass action filter: a 2nd-order Butterworth per joint at the
//! control rate, the paper's smoothing ablation (cutoffs 2, 3, 5, 10 Hz).

use std::fmt;

use crate::robot::{CONTROL_HZ, JOINT_COUNT};

/// Coefficients of y[n] = b0 x[n] + b1 x[n-1] + b2 x[n-2] - a1 y[n-1] - a2 y[n-2]
/// (a0 = 1), equal to `scipy.signal.butter(2, cutoff, fs=sample_rate)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ButterworthCoefficients {
    /// Feed-forward coefficients b0, b1, b2.
    pub b: [f64; 3],
    /// Feedback coefficient a1.
    pub a1: f64,
    /// Feedback coefficient a2.
    pub a2: f64,
}

/// Why a filter cannot be built.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum FilterError {
    /// The cutoff must lie strictly between 0 and the Nyquist frequency.
    CutoffOutOfRange {
        /// The cutoff given (Hz).
        cutoff_hz: f64,
        /// Half the sample rate (Hz): 50 at the 100 Hz control rate.
        nyquist_hz: f64,
    },
}

impl fmt::Display for FilterError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::CutoffOutOfRange {
                cutoff_hz,
                nyquist_hz,
            } => write!(
                f,
                "action filter cutoff {cutoff_hz} Hz is outside (0, {nyquist_hz}) Hz"
            ),
        }
    }
}

impl std::error::Error for FilterError {}

impl ButterworthCoefficients {
    /// Bilinear transform with pre-warping (the closed form scipy's design reduces to).
    pub fn low_pass(cutoff_hz: f64, sample_hz: f64) -> Result<Self, FilterError> {
        let nyquist_hz = sample_hz / 2.0;
        if !(cutoff_hz > 0.0 && cutoff_hz < nyquist_hz) {
            return Err(FilterError::CutoffOutOfRange {
                cutoff_hz,
                nyquist_hz,
            });
        }
        let k = (std::f64::consts::PI * cutoff_hz / sample_hz).tan();
        let k2 = k * k;
        let norm = 1.0 / (1.0 + std::f64::consts::SQRT_2 * k + k2);
        let b0 = k2 * norm;
        Ok(Self {
            b: [b0, 2.0 * b0, b0],
            a1: 2.0 * (k2 - 1.0) * norm,
            a2: (1.0 - std::f64::consts::SQRT_2 * k + k2) * norm,
        })
    }

    /// Output / input for a constant input.
    fn dc_gain(&self) -> f64 {
        (self.b[0] + self.b[1] + self.b[2]) / (1.0 + self.a1 + self.a2)
    }
}

/// One joint's filter in transposed direct form II: two state values.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Biquad {
    state: [f64; 2],
}

impl Biquad {
    const ZERO: Biquad = Biquad { state: [0.0; 2] };

    /// The state a constant input `x` would have settled into (scipy's
    /// `lfilter_zi(b, a) * x`), so the first output equals the first input
    /// times the DC gain instead of ramping up from zero.
    fn steady(c: &ButterworthCoefficients, x: f64) -> Self {
        let y = c.dc_gain() * x;
        Biquad {
            state: [y - c.b[0] * x, c.b[2] * x - c.a2 * y],
        }
    }

    fn step(&mut self, c: &ButterworthCoefficients, x: f64) -> f64 {
        let y = c.b[0] * x + self.state[0];
        self.state[0] = c.b[1] * x - c.a1 * y + self.state[1];
        self.state[1] = c.b[2] * x - c.a2 * y;
        y
    }
}

/// Low-pass filter over the 8 actions, causal, starting in steady state at its
/// first input after `new` or `reset`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ActionFilter {
    cutoff_hz: f64,
    coefficients: ButterworthCoefficients,
    joints: [Biquad; JOINT_COUNT],
    primed: bool,
}

impl ActionFilter {
    /// A filter at the control rate with the given cutoff.
    pub fn new(cutoff_hz: f64) -> Result<Self, FilterError> {
        Ok(Self {
            cutoff_hz,
            coefficients: ButterworthCoefficients::low_pass(cutoff_hz, f64::from(CONTROL_HZ))?,
            joints: [Biquad::ZERO; JOINT_COUNT],
            primed: false,
        })
    }

    /// Cutoff frequency (Hz).
    pub fn cutoff_hz(&self) -> f64 {
        self.cutoff_hz
    }

    /// The filter's coefficients at the control rate.
    pub fn coefficients(&self) -> &ButterworthCoefficients {
        &self.coefficients
    }

    /// Forgets the past: the next input primes the filter again.
    pub fn reset(&mut self) {
        self.primed = false;
    }

    /// Filters one step's actions; the first call after `new` or `reset` starts each joint in
    /// steady state at its input, so it is returned unchanged.
    pub fn apply(&mut self, actions: &[f32; JOINT_COUNT]) -> [f32; JOINT_COUNT] {
        if !self.primed {
            for (joint, &action) in self.joints.iter_mut().zip(actions) {
                *joint = Biquad::steady(&self.coefficients, f64::from(action));
            }
            self.primed = true;
        }
        std::array::from_fn(|i| {
            self.joints[i].step(&self.coefficients, f64::from(actions[i])) as f32
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// scipy.signal.butter(2, fc, fs=100), from shared/facts/signals.md.
    const SCIPY_TABLE: [(f64, f64, f64, f64); 4] = [
        (
            2.0,
            0.0036216815149286417,
            -1.822694925196308,
            0.8371816512560226,
        ),
        (
            3.0,
            0.007820208033497193,
            -1.734725768809275,
            0.7660066009432638,
        ),
        (
            5.0,
            0.020083365564211232,
            -1.5610180758007182,
            0.6413515380575631,
        ),
        (
            10.0,
            0.0674552738890719,
            -1.1429805025399011,
            0.41280159809618877,
        ),
    ];

    #[test]
    fn coefficients_equal_scipy_to_1e_12() {
        for (cutoff, b0, a1, a2) in SCIPY_TABLE {
            let c = ButterworthCoefficients::low_pass(cutoff, 100.0).unwrap();
            assert!((c.b[0] - b0).abs() < 1e-12, "b0 at {cutoff} Hz");
            assert!((c.b[1] - 2.0 * b0).abs() < 1e-12, "b1 at {cutoff} Hz");
            assert!((c.b[2] - b0).abs() < 1e-12, "b2 at {cutoff} Hz");
            assert!((c.a1 - a1).abs() < 1e-12, "a1 at {cutoff} Hz");
            assert!((c.a2 - a2).abs() < 1e-12, "a2 at {cutoff} Hz");
        }
    }

    #[test]
    fn step_response_from_zero_state_matches_signals_md() {
        let c = ButterworthCoefficients::low_pass(5.0, 100.0).unwrap();
        let mut biquad = Biquad::ZERO;
        let expected = [0.020083, 0.091601, 0.210443, 0.350091, 0.491864];
        for value in expected {
            assert!((biquad.step(&c, 1.0) - value).abs() < 6e-7);
        }
    }

    #[test]
    fn filter_starts_in_steady_state_and_is_causal() {
        let mut filter = ActionFilter::new(3.0).unwrap();
        let constant: [f32; JOINT_COUNT] = std::array::from_fn(|i| i as f32 * 0.1 - 0.3);
        for _ in 0..50 {
            let out = filter.apply(&constant);
            for (o, c) in out.iter().zip(&constant) {
                assert!((o - c).abs() < 1e-6, "{o} vs {c}");
            }
        }
        // A step after steady state moves the output only part of the way, then settles.
        let step = [1.0f32; JOINT_COUNT];
        let first = filter.apply(&step);
        assert!(first[0] > constant[0] && first[0] < 0.1);
        let mut last = first;
        for _ in 0..300 {
            last = filter.apply(&step);
        }
        assert!((last[0] - 1.0).abs() < 1e-5);
        // After reset the filter primes at its next input again.
        filter.reset();
        assert_eq!(filter.apply(&constant)[7], {
            let mut fresh = ActionFilter::new(3.0).unwrap();
            fresh.apply(&constant)[7]
        });
    }

    #[test]
    fn cutoff_outside_nyquist_is_refused() {
        for cutoff in [0.0, -1.0, 50.0, 80.0, f64::NAN] {
            assert!(matches!(
                ActionFilter::new(cutoff),
                Err(FilterError::CutoffOutOfRange { .. })
            ));
        }
    }
}
