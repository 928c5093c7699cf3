//! Seeded timing faults (`--inject`): the policy answers late (a fixed delay, a uniform one
//! or one drawn from a log-normal of given median and p99), stalls (X ms every Y s), drops
//! its command, or the simulator wakes late for a tick.
//!
//! Every draw is a pure function of the plan's seed, the fault's place in the plan and the
//! tick (a SplitMix64 hash, no generator state), so the policy process, which injects the
//! policy's faults, and the simulator, which marks the ticks they fell on, compute the same
//! plan without exchanging a byte, in any order, and the same seed gives the same faults.
//! The plan is built before the run; asking it about a tick allocates nothing.

use std::ops::RangeInclusive;

use crate::plumbing::clock::NANOS_PER_SECOND;
use shm_schemas::seeds::mix64;

/// The period the plan counts ticks in: the contract's 10 ms (a stall "every Y s" falls on
/// every Y / 10 ms-th tick).
pub const PLAN_PERIOD_NS: u64 = 10_000_000;

/// The longest delay or stall a fault takes: 10 s.
pub const MAX_FAULT_NS: u64 = 10 * NANOS_PER_SECOND;

/// How long a fault lasts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Delay {
    /// Always this long, ns.
    Fixed(u64),
    /// Uniform between the two, ns.
    Uniform(u64, u64),
    /// Log-normal with this median and 99th percentile, ns.
    LogNormal {
        /// The median.
        median_ns: u64,
        /// The 99th percentile.
        p99_ns: u64,
    },
}

/// What a fault does.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FaultKind {
    /// The policy sends its answer this long after it received the observation.
    PolicyDelay(Delay),
    /// The policy stops for `stall_ns` on every `every_ticks`-th tick.
    PolicyStall {
        /// How long.
        stall_ns: u64,
        /// Every how many ticks.
        every_ticks: u64,
    },
    /// The policy computes its answer and does not send it.
    DropCommand,
    /// The simulator wakes this much later than the tick's deadline.
    SimLate(Delay),
}

/// One `--inject` option: a fault, on which ticks, with what probability per tick.
#[derive(Debug, Clone, PartialEq)]
pub struct FaultSpec {
    /// What it does.
    pub kind: FaultKind,
    /// Only on these ticks (inclusive); all ticks if None.
    pub ticks: Option<RangeInclusive<u64>>,
    /// The chance a tick in range gets it.
    pub probability: f64,
    /// The option as given (for the report).
    pub text: String,
}

/// The policy's faults on one tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct PolicyFault {
    /// How long after receiving the observation to hold the answer, ns (delays and stalls
    /// add up).
    pub hold_ns: u64,
    /// Whether to drop the answer.
    pub drop: bool,
}

impl PolicyFault {
    /// Whether anything is injected.
    pub fn any(&self) -> bool {
        self.hold_ns > 0 || self.drop
    }
}

/// The faults of a run.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct InjectPlan {
    /// Their seed.
    pub seed: u64,
    /// The faults, in the order given.
    pub faults: Vec<FaultSpec>,
}

/// A uniform draw in [0, 1) for (seed, fault, tick, stream).
fn unit(seed: u64, fault: usize, tick: u64, stream: u64) -> f64 {
    let h = mix64(mix64(mix64(seed ^ stream.wrapping_mul(0x5851_f42d)) ^ fault as u64) ^ tick);
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// The standard normal's 99th percentile.
const Z_P99: f64 = 2.326_347_874_040_841;

impl Delay {
    fn draw(&self, seed: u64, fault: usize, tick: u64) -> u64 {
        match *self {
            Delay::Fixed(ns) => ns,
            Delay::Uniform(low, high) => {
                low + (unit(seed, fault, tick, 1) * (high - low) as f64) as u64
            }
            Delay::LogNormal { median_ns, p99_ns } => {
                // Box-Muller: a standard normal from two uniform draws.
                let u1 = 1.0 - unit(seed, fault, tick, 1);
                let u2 = unit(seed, fault, tick, 2);
                let z = (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
                let sigma = (p99_ns as f64 / median_ns as f64).ln() / Z_P99;
                ((median_ns as f64) * (sigma * z).exp()).min(MAX_FAULT_NS as f64) as u64
            }
        }
    }
}

impl FaultSpec {
    /// Whether the fault falls on `tick` (its range and its chance).
    fn falls_on(&self, seed: u64, index: usize, tick: u64) -> bool {
        self.ticks
            .as_ref()
            .is_none_or(|range| range.contains(&tick))
            && (self.probability >= 1.0 || unit(seed, index, tick, 0) < self.probability)
    }

    /// Parses one `--inject` option:
    ///
    /// - `policy-delay=8ms` (fixed), `policy-delay=2ms..12ms` (uniform),
    ///   `policy-delay=lognormal:3ms:12ms` (median, p99);
    /// - `policy-stall=50ms/10s` (50 ms every 10 s of ticks);
    /// - `drop-command` (every tick in range; with `,p=` a chance);
    /// - `sim-late=3ms` (or a uniform or log-normal delay, as for the policy);
    ///
    /// each optionally followed by `,ticks=K..L` (inclusive) and `,p=P` (the chance per tick,
    /// 0 < P <= 1).
    pub fn parse(text: &str) -> Result<FaultSpec, String> {
        let mut parts = text.split(',');
        let head = parts.next().unwrap_or("").trim();
        let (name, value) = match head.split_once('=') {
            Some((name, value)) => (name.trim(), Some(value.trim())),
            None => (head, None),
        };
        let need = |what: &str| {
            value.ok_or_else(|| format!("--inject {text:?}: {name} needs a value ({what})"))
        };
        let kind = match name {
            "policy-delay" => FaultKind::PolicyDelay(parse_delay(text, need("e.g. 8ms")?)?),
            "sim-late" => FaultKind::SimLate(parse_delay(text, need("e.g. 3ms")?)?),
            "policy-stall" => {
                let value = need("e.g. 50ms/10s")?;
                let (stall, every) = value.split_once('/').ok_or_else(|| {
                    format!("--inject {text:?}: a stall is X/Y, X ms every Y s (e.g. 50ms/10s)")
                })?;
                let stall_ns = parse_time(text, stall)?;
                let every_ns = parse_time(text, every)?;
                if every_ns < PLAN_PERIOD_NS {
                    return Err(format!(
                        "--inject {text:?}: a stall comes at most once a tick (every 10ms or more)"
                    ));
                }
                FaultKind::PolicyStall {
                    stall_ns,
                    every_ticks: every_ns / PLAN_PERIOD_NS,
                }
            }
            "drop-command" => {
                if value.is_some() {
                    return Err(format!(
                        "--inject {text:?}: drop-command takes no value (its chance is ,p=P)"
                    ));
                }
                FaultKind::DropCommand
            }
            other => {
                return Err(format!(
                    "--inject {text:?}: unknown fault {other:?} (policy-delay, policy-stall, drop-command, sim-late)"
                ));
            }
        };
        let mut spec = FaultSpec {
            kind,
            ticks: None,
            probability: 1.0,
            text: text.to_string(),
        };
        for part in parts {
            let (key, value) = part
                .split_once('=')
                .ok_or_else(|| format!("--inject {text:?}: {part:?} is not ticks=K..L or p=P"))?;
            match key.trim() {
                "ticks" => {
                    let (low, high) = value
                        .split_once("..")
                        .ok_or_else(|| format!("--inject {text:?}: ticks are K..L (inclusive)"))?;
                    let number = |s: &str| {
                        s.trim()
                            .parse::<u64>()
                            .map_err(|_| format!("--inject {text:?}: {s:?} is not a tick number"))
                    };
                    let (low, high) = (number(low)?, number(high)?);
                    if low > high {
                        return Err(format!("--inject {text:?}: ticks {low}..{high} is empty"));
                    }
                    spec.ticks = Some(low..=high);
                }
                "p" => {
                    let p: f64 = value
                        .trim()
                        .parse()
                        .map_err(|_| format!("--inject {text:?}: p={value} is not a number"))?;
                    if !(p > 0.0 && p <= 1.0) {
                        return Err(format!(
                            "--inject {text:?}: p={value} must be above 0 and at most 1"
                        ));
                    }
                    spec.probability = p;
                }
                other => {
                    return Err(format!(
                        "--inject {text:?}: unknown modifier {other:?} (ticks=K..L, p=P)"
                    ));
                }
            }
        }
        Ok(spec)
    }
}

/// `3ms`, `250us`, `0.5s`, or a plain number of milliseconds, up to [`MAX_FAULT_NS`].
fn parse_time(text: &str, value: &str) -> Result<u64, String> {
    let value = value.trim();
    let split = value
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(value.len());
    let (number, unit) = value.split_at(split);
    let number: f64 = number
        .parse()
        .map_err(|_| format!("--inject {text:?}: {value:?} is not a time (e.g. 8ms, 250us)"))?;
    let ns = match unit {
        "ns" => number,
        "us" => number * 1e3,
        "" | "ms" => number * 1e6,
        "s" => number * 1e9,
        other => {
            return Err(format!(
                "--inject {text:?}: unknown time unit {other:?} (ns, us, ms, s)"
            ));
        }
    };
    if !(0.0..=MAX_FAULT_NS as f64).contains(&ns) {
        return Err(format!("--inject {text:?}: {value} is over 10 s"));
    }
    Ok(ns as u64)
}

fn parse_delay(text: &str, value: &str) -> Result<Delay, String> {
    if let Some(rest) = value.strip_prefix("lognormal:") {
        let (median, p99) = rest.split_once(':').ok_or_else(|| {
            format!(
                "--inject {text:?}: a log-normal is lognormal:MEDIAN:P99 (e.g. lognormal:3ms:12ms)"
            )
        })?;
        let (median_ns, p99_ns) = (parse_time(text, median)?, parse_time(text, p99)?);
        if median_ns == 0 || p99_ns < median_ns {
            return Err(format!(
                "--inject {text:?}: a log-normal needs 0 < median <= p99"
            ));
        }
        return Ok(Delay::LogNormal { median_ns, p99_ns });
    }
    if let Some((low, high)) = value.split_once("..") {
        let (low, high) = (parse_time(text, low)?, parse_time(text, high)?);
        if low > high {
            return Err(format!("--inject {text:?}: {low} ns..{high} ns is empty"));
        }
        return Ok(Delay::Uniform(low, high));
    }
    Ok(Delay::Fixed(parse_time(text, value)?))
}

impl InjectPlan {
    /// A plan of `specs` (each parsed with [`FaultSpec::parse`]) seeded with `seed`.
    pub fn parse(seed: u64, specs: &[String]) -> Result<InjectPlan, String> {
        Ok(InjectPlan {
            seed,
            faults: specs
                .iter()
                .map(|s| FaultSpec::parse(s))
                .collect::<Result<_, _>>()?,
        })
    }

    /// Whether the plan injects anything.
    pub fn is_empty(&self) -> bool {
        self.faults.is_empty()
    }

    /// The policy's faults on `tick`.
    pub fn policy_fault(&self, tick: u64) -> PolicyFault {
        let mut fault = PolicyFault::default();
        for (index, spec) in self.faults.iter().enumerate() {
            match spec.kind {
                FaultKind::PolicyDelay(delay) if spec.falls_on(self.seed, index, tick) => {
                    fault.hold_ns += delay.draw(self.seed, index, tick);
                }
                FaultKind::PolicyStall {
                    stall_ns,
                    every_ticks,
                } if tick % every_ticks == every_ticks - 1
                    && spec.falls_on(self.seed, index, tick) =>
                {
                    fault.hold_ns += stall_ns;
                }
                FaultKind::DropCommand if spec.falls_on(self.seed, index, tick) => {
                    fault.drop = true;
                }
                _ => {}
            }
        }
        fault.hold_ns = fault.hold_ns.min(MAX_FAULT_NS);
        fault
    }

    /// How late the simulator wakes for `tick`, ns.
    pub fn sim_late_ns(&self, tick: u64) -> u64 {
        let mut late = 0;
        for (index, spec) in self.faults.iter().enumerate() {
            if let FaultKind::SimLate(delay) = spec.kind
                && spec.falls_on(self.seed, index, tick)
            {
                late += delay.draw(self.seed, index, tick);
            }
        }
        late.min(MAX_FAULT_NS)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan(specs: &[&str]) -> InjectPlan {
        InjectPlan::parse(7, &specs.iter().map(|s| s.to_string()).collect::<Vec<_>>()).unwrap()
    }

    #[test]
    fn faults_fall_on_their_ticks_only() {
        let p = plan(&["policy-delay=5ms,ticks=10..12", "sim-late=1ms,ticks=3..3"]);
        let held: Vec<u64> = (0..20).filter(|&t| p.policy_fault(t).any()).collect();
        assert_eq!(held, vec![10, 11, 12]);
        assert_eq!(p.policy_fault(11).hold_ns, 5_000_000);
        assert_eq!(p.sim_late_ns(3), 1_000_000);
        assert_eq!(p.sim_late_ns(4), 0);
        let stall = plan(&["policy-stall=50ms/1s"]);
        let stalled: Vec<u64> = (0..350).filter(|&t| stall.policy_fault(t).any()).collect();
        assert_eq!(stalled, vec![99, 199, 299]);
    }

    #[test]
    fn draws_are_seeded_and_follow_their_distributions() {
        let specs = ["policy-delay=lognormal:3ms:12ms".to_string()];
        let a = InjectPlan::parse(1, &specs).unwrap();
        let b = InjectPlan::parse(1, &specs).unwrap();
        let c = InjectPlan::parse(2, &specs).unwrap();
        let mut draws: Vec<u64> = (0..100_000).map(|t| a.policy_fault(t).hold_ns).collect();
        assert!((0..1000).all(|t| a.policy_fault(t) == b.policy_fault(t)));
        assert!((0..1000).any(|t| a.policy_fault(t) != c.policy_fault(t)));
        draws.sort_unstable();
        let median = draws[50_000] as f64;
        let p99 = draws[99_000] as f64;
        assert!((median / 3e6 - 1.0).abs() < 0.03, "median {median}");
        assert!((p99 / 12e6 - 1.0).abs() < 0.05, "p99 {p99}");
        let uniform = plan(&["policy-delay=2ms..4ms"]);
        let mean = (0..100_000)
            .map(|t| uniform.policy_fault(t).hold_ns as f64)
            .sum::<f64>()
            / 1e5;
        assert!((mean / 3e6 - 1.0).abs() < 0.01, "mean {mean}");
        assert!(
            (0..10_000).all(|t| (2_000_000..=4_000_000).contains(&uniform.policy_fault(t).hold_ns))
        );
        let drops = plan(&["drop-command,p=0.25"]);
        let dropped = (0..100_000).filter(|&t| drops.policy_fault(t).drop).count();
        assert!((dropped as f64 / 25_000.0 - 1.0).abs() < 0.03, "{dropped}");
    }

    #[test]
    fn bad_options_are_refused_with_a_reason() {
        for (text, says) in [
            ("policy-delay", "needs a value"),
            ("policy-delay=8parsecs", "unknown time unit"),
            ("policy-delay=5ms..2ms", "is empty"),
            ("policy-delay=lognormal:3ms", "lognormal:MEDIAN:P99"),
            ("policy-delay=lognormal:5ms:2ms", "median <= p99"),
            ("policy-delay=20s", "over 10 s"),
            ("policy-stall=50ms", "X/Y"),
            ("policy-stall=1ms/1ms", "at most once a tick"),
            ("drop-command=3", "takes no value"),
            ("warp-drive=1", "unknown fault"),
            ("sim-late=1ms,ticks=5..2", "is empty"),
            ("sim-late=1ms,p=0", "above 0"),
            ("sim-late=1ms,q=1", "unknown modifier"),
        ] {
            let e = FaultSpec::parse(text).unwrap_err();
            assert!(e.contains(says), "{text}: {e}");
            assert!(!e.contains('\n'));
        }
    }
}
