//! The proportional-valve mapping (DESIGN.md §2, paper §IV: u > 0 inflates the lower chamber,
//! u < 0 the upper, |u| is the valve voltage) and the valve driver's watchdog.
//!
//! ```
//! use finstack::ValveChannels;
//! let v = ValveChannels::from_command(-2.5, 10.0);
//! assert_eq!((v.lower_v, v.upper_v), (0.0, 2.5));
//! assert_eq!(v.u_eff_v(), -2.5); // what the fin sees: lower − upper
//! ```

/// Voltages applied to the two valve channels.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ValveChannels {
    /// Lower-chamber valve, V in [0, max_v].
    pub lower_v: f64,
    /// Upper-chamber valve, V in [0, max_v].
    pub upper_v: f64,
}

impl ValveChannels {
    /// Both channels at 0 V: both chambers vented, the safe state.
    pub const VENTED: Self = Self { lower_v: 0.0, upper_v: 0.0 };

    /// Maps a command to the channels, clamping each to `[0, max_v]`. A non-finite command
    /// vents.
    pub fn from_command(u_v: f64, max_v: f64) -> Self {
        if !u_v.is_finite() {
            return Self::VENTED;
        }
        if u_v > 0.0 {
            Self { lower_v: u_v.min(max_v), upper_v: 0.0 }
        } else if u_v < 0.0 {
            Self { lower_v: 0.0, upper_v: (-u_v).min(max_v) }
        } else {
            Self::VENTED
        }
    }

    /// The effective input the fin model is driven by: `lower − upper`. Exact for a
    /// single active channel, so `u_eff == u` whenever |u| ≤ max_v.
    pub fn u_eff_v(&self) -> f64 {
        self.lower_v - self.upper_v
    }
}

/// Counts periods without a fresh command; trips after `limit` of them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Watchdog {
    limit: u32,
    silent: u32,
}

impl Watchdog {
    /// Trips after `limit` consecutive silent periods.
    pub fn new(limit: u32) -> Self {
        Self { limit, silent: 0 }
    }

    /// A fresh command arrived: re-arm.
    pub fn feed(&mut self) {
        self.silent = 0;
    }

    /// One more period passed without a command; returns whether the watchdog is now tripped.
    pub fn tick_silent(&mut self) -> bool {
        self.silent = self.silent.saturating_add(1);
        self.tripped()
    }

    /// Whether `limit` periods passed without a command.
    pub fn tripped(&self) -> bool {
        self.silent >= self.limit
    }
}
