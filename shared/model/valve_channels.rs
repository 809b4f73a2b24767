//! The two valve channels a command maps to (DESIGN.md §2, paper §IV: u > 0 inflates the lower chamber,
//! u < 0 the upper, |u| is the valve voltage) and the watchdog rule; the process that applies
//! them is the valve driver (`finstack_stack::valve_driver`).
//!
//! ```
//! use finstack_model::valve_channels::ValveChannels;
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

/// Trips when no fresh command arrived for `timeout_ns` (`watchdog_periods` periods). It is
/// armed by the first command: an idle driver that never saw one is vented but not tripped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Watchdog {
    timeout_ns: u64,
    last_feed_ns: Option<u64>,
}

impl Watchdog {
    /// Trips `timeout_ns` after the last feed.
    pub fn new(timeout_ns: u64) -> Self {
        Self { timeout_ns, last_feed_ns: None }
    }

    /// A fresh command arrived at `now_ns`: re-arm.
    pub fn feed(&mut self, now_ns: u64) {
        self.last_feed_ns = Some(now_ns);
    }

    /// Whether, at `now_ns`, the last command is older than the timeout.
    pub fn expired(&self, now_ns: u64) -> bool {
        self.last_feed_ns.is_some_and(|t| now_ns.saturating_sub(t) >= self.timeout_ns)
    }

    /// When the watchdog will trip if nothing arrives (`None` before the first command).
    pub fn deadline_ns(&self) -> Option<u64> {
        self.last_feed_ns.map(|t| t + self.timeout_ns)
    }
}
