//! The device behind the hardware driver `fin-hw`: one small trait, in the spirit of
//! ros2_control's `hardware_interface` and copper-rs's sources and sinks — read the positions,
//! write the two valve channels of each fin, say how the link is, (re)connect. One device (one
//! address and unit id) serves one or more fins, each with its own channels
//! ([`FinChannels`]), in the order the driver's fins are given. A backend is one file behind it
//! ([`modbus_tcp`], [`omron_fins`]); [`open`] picks it from `[hardware] backend`.
//!
//! The driver's loop calls [`Device::read_positions`] and [`Device::write_valves`] only: each
//! call covers all the device's fins, blocks for at most the configured time-out (the whole
//! call, however many requests it takes), allocates nothing and returns a `Copy` error.
//! [`Device::connect`] runs off the real-time path (the driver's reconnect thread, or before
//! the loop starts) and may allocate.
//!
//! Adding a backend: a file here with a type that implements [`Device`], a variant of
//! [`finstack_config::HardwareBackend`] (its config word), and its arm in [`open`].

pub mod modbus_tcp;
pub mod omron_fins;

use finstack_config::{Config, HardwareBackend};

/// One position measurement.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Position {
    /// Measured position y, mm.
    pub y_mm: f64,
    /// The raw reading (counts of the input), as the device sent it.
    pub raw: i32,
    /// CLOCK_MONOTONIC time the read request left, ns: the measurement is no older than this
    /// (the device sampled its input at some point between the request and the answer), so an
    /// age computed from it is never understated.
    pub sent_ns: u64,
    /// CLOCK_MONOTONIC time the answer was complete, ns.
    pub answered_ns: u64,
}

/// The channels of one fin on its device (part of the config's per-fin map).
pub use finstack_config::FinChannels;

/// How the link to the device is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Health {
    /// Answering.
    Up,
    /// Connected, but the last `consecutive_timeouts` requests went unanswered.
    Degraded {
        /// Requests in a row that timed out.
        consecutive_timeouts: u32,
    },
    /// Not connected (never, or given up on): [`Device::connect`] is next.
    Down,
}

/// Time-outs in a row after which a backend's link counts as lost.
pub const LOST_AFTER_TIMEOUTS: u32 = 3;

impl Health {
    /// The health of a backend's link, the same rule for every backend: down when not
    /// connected, broken (a socket error) or after [`LOST_AFTER_TIMEOUTS`] time-outs in a
    /// row; degraded after fewer; up otherwise.
    pub fn of_link(connected: bool, broken: bool, consecutive_timeouts: u32) -> Self {
        match consecutive_timeouts {
            _ if !connected || broken || consecutive_timeouts >= LOST_AFTER_TIMEOUTS => Health::Down,
            0 => Health::Up,
            n => Health::Degraded { consecutive_timeouts: n },
        }
    }
}

/// Why a device request failed. `Copy` and allocation-free: the loop counts it and goes on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum DeviceError {
    /// No complete answer within the time-out.
    #[error("no answer within the time-out")]
    Timeout,
    /// Not connected.
    #[error("not connected")]
    NotConnected,
    /// The device closed the connection.
    #[error("the device closed the connection")]
    Closed,
    /// A socket error.
    #[error("I/O error: {0}")]
    Io(std::io::ErrorKind),
    /// The device answered with a Modbus exception (its code).
    #[error("Modbus exception {0:#04x}")]
    Exception(u8),
    /// The PLC answered a FINS request with this end code (MRES SRES, W342 §5-1-3).
    #[error("FINS end code {0:04X} hex")]
    FinsEndCode(u16),
    /// The answer was not a valid frame for the request.
    #[error("malformed answer")]
    Malformed,
    /// The host name did not resolve.
    #[error("the address does not resolve")]
    Unresolved,
}

/// The position sensors and valve channels of [`Device::fins`] fins behind one link.
pub trait Device: Send {
    /// (Re)connects, bounded by the time-out of the backend (a connect may take a few
    /// time-outs). Off the real-time path: may allocate.
    fn connect(&mut self) -> Result<(), DeviceError>;
    /// Drops the link (the next request is refused until [`Device::connect`]).
    fn disconnect(&mut self);
    /// How many fins it serves; the slices of [`Device::read_positions`] and
    /// [`Device::write_valves`] have this length, fin `i` at index `i`.
    fn fins(&self) -> usize;
    /// Reads every fin's position into `out[..fins()]`; blocks at most the time-out (all of
    /// its requests together). On an error `out` may be partly written and is not to be used.
    /// Allocation-free.
    fn read_positions(&mut self, out: &mut [Position]) -> Result<(), DeviceError>;
    /// Writes both valve channels of every fin, `volts[i] = [lower_v, upper_v]` of fin `i`,
    /// volts in `[0, max]` (the caller checks). Blocks at most the time-out (all of its
    /// requests together). Allocation-free.
    fn write_valves(&mut self, volts: &[[f64; 2]]) -> Result<(), DeviceError>;
    /// How the link is.
    fn health(&self) -> Health;
    /// What and where it is, for messages: `modbus-tcp 127.0.0.1:1502 unit 1`.
    fn describe(&self) -> &str;
}

/// The device at `address`, unit `unit_id`, serving `fins` (their channels, in order) with the
/// backend and settings of `cfg.hardware`; not yet connected.
pub fn open_at(cfg: &Config, address: &str, unit_id: u8, fins: &[FinChannels]) -> Box<dyn Device> {
    match cfg.hardware.backend {
        HardwareBackend::ModbusTcp => Box::new(modbus_tcp::ModbusTcp::new(&cfg.hardware, address, unit_id, fins)),
        // One fin per device, the words of `[hardware.omron_fins]` (the channels are Modbus's).
        HardwareBackend::OmronFins => Box::new(omron_fins::OmronFins::new(&cfg.hardware, address)),
    }
}

/// The device of `map` (one of [`finstack_config::HardwareConfig::devices`]), not yet connected.
pub fn open_map(cfg: &Config, map: &finstack_config::DeviceMap) -> Box<dyn Device> {
    open_at(cfg, &map.address, map.unit_id, &map.channels)
}

/// The device of `[hardware]`'s base map (`address`, `unit_id`, one fin on
/// `position_register` and `valve_registers`), not yet connected.
pub fn open(cfg: &Config) -> Box<dyn Device> {
    let h = &cfg.hardware;
    let fin = FinChannels {
        position_register: h.position_register as u16,
        valve_registers: h.valve_registers.map(|r| r as u16),
    };
    open_at(cfg, &h.address, h.unit_id as u8, &[fin])
}

/// Why a valve value was kept from the device.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ValueRejected {
    /// NaN or ±inf.
    NonFinite,
    /// Outside `[0, max_v]`.
    OutOfRange,
}

/// Checks a pair of channel voltages against `[0, max_v]`: only a pair that passes reaches the
/// device (the driver vents instead).
pub fn check_channels(lower_v: f64, upper_v: f64, max_v: f64) -> Result<(), ValueRejected> {
    if !(lower_v.is_finite() && upper_v.is_finite()) {
        return Err(ValueRejected::NonFinite);
    }
    let ok = |v: f64| (0.0..=max_v).contains(&v);
    if ok(lower_v) && ok(upper_v) {
        Ok(())
    } else {
        Err(ValueRejected::OutOfRange)
    }
}

/// `round(volts · counts_per_volt)`, clamped to a register's `0..=65535` (a non-finite value
/// gives 0).
pub fn volts_to_register(volts: f64, counts_per_volt: f64) -> u16 {
    let counts = (volts * counts_per_volt).round();
    if counts.is_finite() {
        counts.clamp(0.0, f64::from(u16::MAX)) as u16
    } else {
        0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_link_is_down_when_unconnected_broken_or_after_the_time_outs_in_a_row() {
        assert_eq!(Health::of_link(true, false, 0), Health::Up);
        assert_eq!(Health::of_link(true, false, 1), Health::Degraded { consecutive_timeouts: 1 });
        assert_eq!(
            Health::of_link(true, false, LOST_AFTER_TIMEOUTS - 1),
            Health::Degraded { consecutive_timeouts: LOST_AFTER_TIMEOUTS - 1 }
        );
        assert_eq!(Health::of_link(true, false, LOST_AFTER_TIMEOUTS), Health::Down);
        assert_eq!(Health::of_link(true, true, 0), Health::Down);
        assert_eq!(Health::of_link(false, false, 0), Health::Down);
    }

    #[test]
    fn channels_outside_the_valve_range_are_rejected() {
        assert_eq!(check_channels(2.5, 0.0, 10.0), Ok(()));
        assert_eq!(check_channels(f64::NAN, 0.0, 10.0), Err(ValueRejected::NonFinite));
        assert_eq!(check_channels(0.0, f64::INFINITY, 10.0), Err(ValueRejected::NonFinite));
        assert_eq!(check_channels(-0.1, 0.0, 10.0), Err(ValueRejected::OutOfRange));
        assert_eq!(check_channels(0.0, 10.5, 10.0), Err(ValueRejected::OutOfRange));
    }

    #[test]
    fn registers_round_and_clamp() {
        assert_eq!(volts_to_register(2.5004, 1000.0), 2500);
        assert_eq!(volts_to_register(2.5005, 1000.0), 2501);
        assert_eq!(volts_to_register(-1.0, 1000.0), 0);
        assert_eq!(volts_to_register(100.0, 1000.0), 65535);
        assert_eq!(volts_to_register(f64::NAN, 1000.0), 0);
    }
}
