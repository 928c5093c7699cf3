//! When the simulator rehearses the exchange before a realtime deadline
//! (`--rehearsal-lead-us`, e.g. `200,20`): a rehearsal frame goes out that long before each
//! deadline, the policy answers it at once without acting, and both sides' transport paths
//! (and, after the early one, the policy's network) are in cache when the observation goes
//! out. Why two: the first exchange after a sleep is cold on both sides and takes tens of
//! microseconds, so the early rehearsal must come well ahead; the late one re-runs the hot
//! exchange just before the deadline, after whatever the host did in between.

use std::fmt;

/// At most this many rehearsals per tick.
pub const MAX_REHEARSALS: usize = 4;

/// The leads (microseconds before the deadline), longest first, without zeros or repeats.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RehearsalLeads {
    leads_us: [u64; MAX_REHEARSALS],
    len: usize,
}

impl RehearsalLeads {
    /// No rehearsal.
    pub const NONE: Self = Self {
        leads_us: [0; MAX_REHEARSALS],
        len: 0,
    };

    /// The default: 200 us and 20 us before each deadline.
    pub const DEFAULT: Self = Self {
        leads_us: [200, 20, 0, 0],
        len: 2,
    };

    /// The leads, longest first.
    pub fn as_slice(&self) -> &[u64] {
        &self.leads_us[..self.len]
    }

    /// The longest lead (0 when there is none).
    pub fn longest_us(&self) -> u64 {
        self.as_slice().first().copied().unwrap_or(0)
    }

    /// Parses `--rehearsal-lead-us`: comma-separated microseconds, in any order; `0` alone
    /// (or zeros only) turns rehearsals off.
    pub fn parse(text: &str) -> Result<Self, RehearsalLeadsError> {
        let mut leads = Self::NONE;
        for part in text.split(',') {
            let part = part.trim();
            let lead: u64 = part
                .parse()
                .map_err(|_| RehearsalLeadsError::NotALead(part.to_owned()))?;
            if lead == 0 || leads.as_slice().contains(&lead) {
                continue;
            }
            if leads.len == MAX_REHEARSALS {
                return Err(RehearsalLeadsError::TooMany(text.to_owned()));
            }
            leads.leads_us[leads.len] = lead;
            leads.len += 1;
        }
        leads.leads_us[..leads.len].sort_unstable_by(|a, b| b.cmp(a));
        Ok(leads)
    }

    /// A rehearsal is sent while the simulator spins, so every lead must be shorter than the
    /// spin window. `spin_flag` names the window's option in the message.
    pub fn check_fits(
        &self,
        spin_window_us: u64,
        spin_flag: &'static str,
    ) -> Result<(), RehearsalFitError> {
        let longest = self.longest_us();
        if longest >= spin_window_us && longest > 0 {
            return Err(RehearsalFitError {
                lead_us: longest,
                spin_flag,
                spin_window_us,
            });
        }
        Ok(())
    }
}

/// Why `--rehearsal-lead-us` was refused ([`RehearsalLeads::parse`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RehearsalLeadsError {
    /// This part is not a number of microseconds.
    NotALead(String),
    /// The text (given whole) asks for more than [`MAX_REHEARSALS`] leads.
    TooMany(String),
}

impl fmt::Display for RehearsalLeadsError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::NotALead(part) => write!(
                f,
                "`{part}` is not a lead in microseconds (e.g. 200,20, or 0 for none)"
            ),
            Self::TooMany(text) => {
                write!(
                    f,
                    "at most {MAX_REHEARSALS} rehearsals per tick, got `{text}`"
                )
            }
        }
    }
}

impl std::error::Error for RehearsalLeadsError {}

/// A rehearsal lead that does not fit in the spin window ([`RehearsalLeads::check_fits`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RehearsalFitError {
    /// The longest lead, microseconds.
    pub lead_us: u64,
    /// The spin window's option.
    pub spin_flag: &'static str,
    /// The spin window, microseconds.
    pub spin_window_us: u64,
}

impl fmt::Display for RehearsalFitError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "--rehearsal-lead-us {} must be shorter than {} {} (the rehearsal is sent while spinning) or 0",
            self.lead_us, self.spin_flag, self.spin_window_us
        )
    }
}

impl std::error::Error for RehearsalFitError {}

impl Default for RehearsalLeads {
    fn default() -> Self {
        Self::DEFAULT
    }
}

/// As `--rehearsal-lead-us` takes it: `200,20`, or `0` for none.
impl fmt::Display for RehearsalLeads {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.len == 0 {
            return write!(f, "0");
        }
        for (i, lead) in self.as_slice().iter().enumerate() {
            if i > 0 {
                write!(f, ",")?;
            }
            write!(f, "{lead}")?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn leads_are_sorted_longest_first_without_zeros_or_repeats() {
        let leads = RehearsalLeads::parse("20, 200,20,0").unwrap();
        assert_eq!(leads.as_slice(), [200, 20]);
        assert_eq!(leads.longest_us(), 200);
        assert_eq!(leads.to_string(), "200,20");
        assert_eq!(RehearsalLeads::parse("0").unwrap(), RehearsalLeads::NONE);
        assert_eq!(RehearsalLeads::parse("0,0").unwrap().to_string(), "0");
        assert_eq!(RehearsalLeads::parse("30").unwrap().as_slice(), [30]);
        let default = RehearsalLeads::parse(&RehearsalLeads::DEFAULT.to_string()).unwrap();
        assert_eq!(default, RehearsalLeads::DEFAULT);
    }

    #[test]
    fn bad_leads_are_refused_with_the_reason() {
        let err = RehearsalLeads::parse("200,x").unwrap_err().to_string();
        assert!(err.contains("`x` is not a lead"), "{err}");
        assert!(
            RehearsalLeads::parse("")
                .unwrap_err()
                .to_string()
                .contains("`` is not a lead")
        );
        assert!(RehearsalLeads::parse("-5").is_err());
        let err = RehearsalLeads::parse("1,2,3,4,5").unwrap_err();
        assert_eq!(err, RehearsalLeadsError::TooMany("1,2,3,4,5".into()));
        let err = err.to_string();
        assert!(err.contains("at most 4 rehearsals"), "{err}");
        assert!(RehearsalLeads::parse("1,2,3,4,4,0").is_ok());
    }

    #[test]
    fn every_lead_must_fit_in_the_spin_window() {
        let leads = RehearsalLeads::parse("300,20").unwrap();
        let err = leads.check_fits(300, "--sim-spin-window-us").unwrap_err();
        assert_eq!(
            err.to_string(),
            "--rehearsal-lead-us 300 must be shorter than --sim-spin-window-us 300 (the rehearsal is sent while spinning) or 0"
        );
        assert!(leads.check_fits(301, "--spin-window-us").is_ok());
        assert!(
            RehearsalLeads::NONE
                .check_fits(0, "--spin-window-us")
                .is_ok()
        );
    }
}
