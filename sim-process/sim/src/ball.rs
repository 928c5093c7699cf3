//! Ball flight between contacts: closed form without drag (the paper's
//! model), RK4 with substeps when quadratic drag is on. Events are found as
//! crossings of a level within one flight segment: exactly (quadratic roots)
//! without drag, by bisection inside a substep with drag.

use glam::DVec3;
use serde::{Deserialize, Serialize};

/// Ball centre position and velocity.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct BallState {
    /// Ball centre (m, table frame).
    pub position: DVec3,
    /// Ball velocity (m/s, table frame).
    pub velocity: DVec3,
}

impl BallState {
    /// Whether every coordinate of position and velocity is finite.
    pub fn is_finite(&self) -> bool {
        self.position.is_finite() && self.velocity.is_finite()
    }
}

/// How the ball moves between contacts.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Flight {
    /// Gravity alone, in closed form.
    Vacuum {
        /// Gravitational acceleration (m/s^2, pointing down -z).
        gravity: f64,
    },
    /// Gravity and quadratic drag, a = g - k |v| v, integrated by RK4.
    Drag {
        /// Gravitational acceleration (m/s^2, pointing down -z).
        gravity: f64,
        /// Drag constant k (1/m), > 0.
        k: f64,
        /// RK4 substep (s).
        substep: f64,
    },
}

const BISECTION_ITERATIONS: usize = 48;

impl Flight {
    /// Drag flight when `drag_constant` > 0 (integrated in `substeps` RK4 substeps per control step
    /// of `control_dt` s), vacuum flight otherwise.
    pub fn new(gravity: f64, drag_constant: f64, control_dt: f64, substeps: usize) -> Flight {
        if drag_constant > 0.0 {
            Flight::Drag {
                gravity,
                k: drag_constant,
                substep: control_dt / substeps as f64,
            }
        } else {
            Flight::Vacuum { gravity }
        }
    }

    fn gravity(&self) -> f64 {
        match *self {
            Flight::Vacuum { gravity } | Flight::Drag { gravity, .. } => gravity,
        }
    }

    /// Longest interval over which `advance` is accurate.
    pub fn segment(&self, remaining: f64) -> f64 {
        match *self {
            Flight::Vacuum { .. } => remaining,
            Flight::Drag { substep, .. } => remaining.min(substep),
        }
    }

    /// State after `tau` seconds (tau no longer than one segment).
    pub fn advance(&self, state: BallState, tau: f64) -> BallState {
        match *self {
            Flight::Vacuum { gravity } => {
                let g = DVec3::new(0.0, 0.0, -gravity);
                BallState {
                    position: state.position + state.velocity * tau + 0.5 * g * tau * tau,
                    velocity: state.velocity + g * tau,
                }
            }
            Flight::Drag { gravity, k, .. } => {
                let acceleration = |v: DVec3| DVec3::new(0.0, 0.0, -gravity) - k * v.length() * v;
                let (p, v) = (state.position, state.velocity);
                let (k1p, k1v) = (v, acceleration(v));
                let v2 = v + 0.5 * tau * k1v;
                let (k2p, k2v) = (v2, acceleration(v2));
                let v3 = v + 0.5 * tau * k2v;
                let (k3p, k3v) = (v3, acceleration(v3));
                let v4 = v + tau * k3v;
                let (k4p, k4v) = (v4, acceleration(v4));
                BallState {
                    position: p + tau / 6.0 * (k1p + 2.0 * k2p + 2.0 * k3p + k4p),
                    velocity: v + tau / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v),
                }
            }
        }
    }

    /// Upper bound of the ball speed during the next `tau` seconds: drag
    /// only slows the ball, gravity adds at most g per second.
    pub fn speed_bound(&self, state: BallState, tau: f64) -> f64 {
        state.velocity.length() + self.gravity() * tau
    }

    /// Earliest time in (0, horizon] at which z falls through `level`.
    pub fn descending_crossing(&self, state: BallState, horizon: f64, level: f64) -> Option<f64> {
        match *self {
            Flight::Vacuum { gravity } => {
                let vz = state.velocity.z;
                let discriminant = vz * vz - 2.0 * gravity * (level - state.position.z);
                if discriminant < 0.0 {
                    return None;
                }
                // The larger root is the one where the ball moves down.
                let tau = (vz + discriminant.sqrt()) / gravity;
                (tau > 0.0 && tau <= horizon).then_some(tau)
            }
            Flight::Drag { .. } => {
                let above = |tau: f64| self.advance(state, tau).position.z - level;
                if state.position.z < level {
                    return None;
                }
                self.bisect(above, horizon)
            }
        }
    }

    /// Earliest time in (0, horizon] at which y crosses `level` moving
    /// toward it from the side the ball starts on.
    pub fn y_crossing(&self, state: BallState, horizon: f64, level: f64) -> Option<f64> {
        let side = state.position.y - level;
        if side == 0.0 {
            return None;
        }
        match *self {
            Flight::Vacuum { .. } => {
                let vy = state.velocity.y;
                if vy == 0.0 || side.signum() == vy.signum() {
                    return None;
                }
                let tau = -side / vy;
                (tau > 0.0 && tau <= horizon).then_some(tau)
            }
            Flight::Drag { .. } => {
                let sign = side.signum();
                let ahead = |tau: f64| sign * (self.advance(state, tau).position.y - level);
                self.bisect(ahead, horizon)
            }
        }
    }

    /// Root of f in (0, horizon] given f(0) > 0, if f(horizon) <= 0.
    fn bisect(&self, f: impl Fn(f64) -> f64, horizon: f64) -> Option<f64> {
        if f(horizon) > 0.0 {
            return None;
        }
        let (mut low, mut high) = (0.0, horizon);
        for _ in 0..BISECTION_ITERATIONS {
            let middle = 0.5 * (low + high);
            if f(middle) > 0.0 {
                low = middle;
            } else {
                high = middle;
            }
        }
        Some(high)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vacuum_crossing_is_the_descending_root() {
        let flight = Flight::Vacuum { gravity: 9.81 };
        let state = BallState {
            position: DVec3::new(0.0, 0.0, 0.02),
            velocity: DVec3::new(0.0, 0.0, 2.0),
        };
        let tau = flight.descending_crossing(state, 1.0, 0.02).unwrap();
        assert!((tau - 4.0 / 9.81).abs() < 1e-12);
        assert!(flight.descending_crossing(state, 0.3, 0.02).is_none());
    }

    #[test]
    fn drag_converges_to_vacuum_as_drag_vanishes_and_slows_the_ball() {
        let state = BallState {
            position: DVec3::new(0.1, 1.4, 0.3),
            velocity: DVec3::new(-0.5, -6.0, 1.0),
        };
        let vacuum = Flight::Vacuum { gravity: 9.81 };
        let tiny = Flight::Drag {
            gravity: 9.81,
            k: 1e-9,
            substep: 0.001,
        };
        let real = Flight::Drag {
            gravity: 9.81,
            k: 0.13,
            substep: 0.001,
        };
        let (mut a, mut b, mut c) = (state, state, state);
        for _ in 0..300 {
            a = vacuum.advance(a, 0.001);
            b = tiny.advance(b, 0.001);
            c = real.advance(c, 0.001);
        }
        assert!((a.position - b.position).length() < 1e-6);
        assert!(c.velocity.length() < a.velocity.length());
        let y_crossing = real.y_crossing(state, 0.001, 1.3995).unwrap();
        assert!((real.advance(state, y_crossing).position.y - 1.3995).abs() < 1e-9);
    }
}
