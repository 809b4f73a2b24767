// Long file: the `[hardware]` section is one schema with its per-fin map and the rules that check them.
//! `[hardware]`: the hardware driver `fin-hw` and the devices behind it, with the per-fin map.
//!
//! Each fin of the stack has a device (an address and a Modbus unit id) and its channels on
//! it: a `[[hardware.fins]]` entry for the fin, or else the base map — `address`, `unit_id`,
//! and for the fin `fin.id + i`, `position_register + i·position_stride` and
//! `valve_registers + i·valve_stride` (so one 16-channel output module serves 8 fins with the
//! default strides 1 and 2). Fins on the same device (equal `address` and `unit_id`, as
//! written) are served by one `fin-hw` ([`HardwareConfig::devices`]).
//!
//! ```
//! use finstack_config::Config;
//! let cfg = Config::from_toml_str(
//!     "[fins]\ncount = 3\n[[hardware.fins]]\nfin = 2\naddress = \"10.0.0.7:502\"\n\
//!      position_register = 0\nvalve_registers = [0, 1]\n",
//! )
//! .unwrap();
//! let devices = cfg.hardware.devices(&cfg.fin_ids());
//! assert_eq!(devices.len(), 2); // fins 0 and 1 on the base device, fin 2 on its own
//! assert_eq!(devices[0].fins, vec![0, 1]);
//! assert_eq!(devices[0].channels[1].valve_registers, [2, 3]);
//! ```

use serde::{Deserialize, Serialize};

use crate::validator::Validator;
use crate::{FieldError, LoopConfig};

/// The channels of one fin on its device: the position input and the two valve outputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FinChannels {
    /// Input register of the position.
    pub position_register: u16,
    /// Holding registers of the lower and the upper valve channel (adjacent, either order).
    pub valve_registers: [u16; 2],
}

/// The highest special I/O unit number of a CJ1 (CIO 2950–2959).
pub const OMRON_MAX_UNIT: u32 = 95;
/// Outputs of a CJ1W-DA08V, inputs of a CJ1W-AD081-V1.
pub const OMRON_CHANNELS_PER_UNIT: u32 = 8;

/// The device backends of the hardware driver.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum HardwareBackend {
    /// Modbus/TCP analog I/O (ADAM-6024, WAGO 750 class): input registers for the positions,
    /// holding registers for the valve channels.
    #[default]
    #[serde(rename = "modbus-tcp")]
    ModbusTcp,
    /// OMRON FINS/UDP to a CJ1 PLC's Ethernet Unit (CJ1W-ETN21): the special I/O words of a
    /// CJ1W-DA08V for the valves and of a CJ1W-AD081-V1 for the position
    /// (`[hardware.omron_fins]`; one fin per device).
    #[serde(rename = "omron-fins")]
    OmronFins,
}

impl HardwareBackend {
    /// The config word.
    pub fn word(self) -> &'static str {
        match self {
            HardwareBackend::ModbusTcp => "modbus-tcp",
            HardwareBackend::OmronFins => "omron-fins",
        }
    }
}

/// `[hardware]`: the hardware driver `fin-hw` and the devices behind it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HardwareConfig {
    /// The device backend.
    pub backend: HardwareBackend,
    /// `host:port` of the base device (fins without a `[[hardware.fins]]` entry).
    pub address: String,
    /// Modbus unit id of the base device (0..=255).
    pub unit_id: u32,
    /// `source_id` stamped on the driver's state samples (the swap target), every fin's.
    pub source_id: u32,
    /// Time-out of one read or one write call (all of its requests), ms; a timed-out read
    /// publishes nothing.
    pub timeout_ms: u64,
    /// Input register (function 0x04) of the first fin's position, signed 16-bit counts.
    pub position_register: u32,
    /// `y_mm = counts · position_mm_per_count + position_offset_mm` (every fin).
    pub position_mm_per_count: f64,
    /// See `position_mm_per_count`, mm.
    pub position_offset_mm: f64,
    /// Holding registers (write multiple, 0x10) of the first fin's lower and upper channel;
    /// adjacent, in either order.
    pub valve_registers: [u32; 2],
    /// `register = round(volts · valve_counts_per_volt)`, clamped to 0..=65535.
    pub valve_counts_per_volt: f64,
    /// Registers from one fin's position input to the next fin's, in the base map.
    pub position_stride: u32,
    /// Registers from one fin's valve pair to the next fin's, in the base map.
    pub valve_stride: u32,
    /// `[[hardware.fins]]`: fins on a device or channels of their own.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub fins: Vec<HardwareFinConfig>,
    /// The `omron-fins` backend's PLC, units and words (its own table: the keys above that
    /// name registers, strides and `[[hardware.fins]]` are Modbus's).
    pub omron_fins: OmronFinsConfig,
}

/// `[[hardware.fins]]`: one fin's device and channels, instead of the base map.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HardwareFinConfig {
    /// The fin id (an entry for a fin this run does not have is unused).
    pub fin: u32,
    /// `host:port` of its device; `[hardware] address` when left out.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub address: Option<String>,
    /// Modbus unit id of its device; `[hardware] unit_id` when left out.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub unit_id: Option<u32>,
    /// Input register of its position.
    pub position_register: u32,
    /// Holding registers of its lower and upper channel; adjacent, in either order.
    pub valve_registers: [u32; 2],
}

impl Default for HardwareConfig {
    fn default() -> Self {
        Self {
            backend: HardwareBackend::ModbusTcp,
            address: "127.0.0.1:1502".into(),
            unit_id: 1,
            source_id: 2,
            timeout_ms: 5,
            position_register: 0,
            position_mm_per_count: 0.01,
            position_offset_mm: 0.0,
            valve_registers: [0, 1],
            valve_counts_per_volt: 1000.0,
            position_stride: 1,
            valve_stride: 2,
            fins: Vec::new(),
            omron_fins: OmronFinsConfig::default(),
        }
    }
}

/// The signal range of an analog unit's channel (W345: CJ1W-DA08V outputs, CJ1W-AD081-V1
/// inputs), set in the unit's DM words.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum AnalogRange {
    /// 0 to 10 V.
    #[default]
    #[serde(rename = "0-10V")]
    ZeroTo10V,
    /// 0 to 5 V.
    #[serde(rename = "0-5V")]
    ZeroTo5V,
    /// 1 to 5 V.
    #[serde(rename = "1-5V")]
    OneTo5V,
    /// −10 to 10 V (two's complement set values).
    #[serde(rename = "-10-10V")]
    PlusMinus10V,
}

impl AnalogRange {
    /// The range's ends, volts.
    pub fn volts(self) -> (f64, f64) {
        match self {
            AnalogRange::ZeroTo10V => (0.0, 10.0),
            AnalogRange::ZeroTo5V => (0.0, 5.0),
            AnalogRange::OneTo5V => (1.0, 5.0),
            AnalogRange::PlusMinus10V => (-10.0, 10.0),
        }
    }

    /// The config word.
    pub fn word(self) -> &'static str {
        match self {
            AnalogRange::ZeroTo10V => "0-10V",
            AnalogRange::ZeroTo5V => "0-5V",
            AnalogRange::OneTo5V => "1-5V",
            AnalogRange::PlusMinus10V => "-10-10V",
        }
    }
}

/// `[hardware.omron_fins]`: FINS/UDP to a CJ1 PLC (Ethernet Unit CJ1W-ETN21) and the words of
/// its analog units. `[hardware] address` is the Ethernet Unit's `ip:port` (port 9600),
/// `timeout_ms` and `source_id` apply as for Modbus.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OmronFinsConfig {
    /// UDP port this PC sends from and answers come back to; 0 picks a free one.
    pub local_port: u32,
    /// FINS network address of this PC (SNA), 0 = the local network.
    pub pc_network: u32,
    /// FINS node address of this PC (SA1), 1..=254.
    pub pc_node: u32,
    /// FINS network address of the PLC (DNA).
    pub plc_network: u32,
    /// FINS node address of the PLC's Ethernet Unit (DA1), 1..=254.
    pub plc_node: u32,
    /// Unit number of the CJ1W-DA08V (0..=95): its words are CIO 2000 + 10 · unit ….
    pub da_unit: u32,
    /// The DA08V outputs (1..=8) of the lower and the upper chamber's valve; adjacent.
    pub valve_outputs: [u32; 2],
    /// The outputs' signal range, as set in the unit; must hold `[0, valve.max_v]`.
    pub da_range: AnalogRange,
    /// The unit's resolution: 4000 or 8000 counts over the range.
    pub da_resolution: u32,
    /// Set the two outputs' conversion enable bits when connecting.
    pub da_enable_outputs: bool,
    /// Unit number of the CJ1W-AD081-V1 (0..=95).
    pub ad_unit: u32,
    /// The AD input (1..=8) of the position sensor.
    pub position_input: u32,
    /// The input's signal range, as set in the unit.
    pub ad_range: AnalogRange,
    /// The unit's resolution: 4000 or 8000.
    pub ad_resolution: u32,
    /// `y_mm = volts · position_mm_per_volt + position_offset_mm`.
    pub position_mm_per_volt: f64,
    /// See `position_mm_per_volt`, mm.
    pub position_offset_mm: f64,
}

impl Default for OmronFinsConfig {
    fn default() -> Self {
        Self {
            local_port: 9600,
            pc_network: 0,
            pc_node: 2,
            plc_network: 0,
            plc_node: 1,
            da_unit: 0,
            valve_outputs: [1, 2],
            da_range: AnalogRange::ZeroTo10V,
            da_resolution: 4000,
            da_enable_outputs: true,
            ad_unit: 1,
            position_input: 1,
            ad_range: AnalogRange::PlusMinus10V,
            ad_resolution: 8000,
            position_mm_per_volt: 20.0,
            position_offset_mm: 0.0,
        }
    }
}

/// One device and the fins it serves: what one `fin-hw` drives.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DeviceMap {
    /// `host:port`.
    pub address: String,
    /// Modbus unit id.
    pub unit_id: u8,
    /// Its fins, ascending; `fins[0]` names the device (`--fin` of its `fin-hw`).
    pub fins: Vec<u32>,
    /// Their channels, `channels[i]` of `fins[i]`.
    pub channels: Vec<FinChannels>,
}

/// One fin's place in the map, before it is checked to fit 16-bit addresses.
#[derive(Debug, Clone, PartialEq, Eq)]
struct Placed {
    fin: u32,
    address: String,
    unit_id: u32,
    position_register: u64,
    valve_registers: [u64; 2],
    /// The key that put it there: `hardware.fins[i]` or the base map.
    key: String,
}

impl HardwareConfig {
    /// The request time-out in nanoseconds.
    pub fn timeout_ns(&self) -> u64 {
        self.timeout_ms * 1_000_000
    }

    /// The rules that tie `[hardware]` to the loop: checked when the driver runs (a config
    /// for an emulator-only stack need not fit them). A read must fit in a period.
    pub fn check_fits_loop(&self, loop_: &LoopConfig) -> Result<(), FieldError> {
        let budget_ns = loop_.period_ns().saturating_sub(HARDWARE_WAKE_MARGIN_NS);
        if self.timeout_ns() >= budget_ns {
            return Err(FieldError {
                field: "hardware.timeout_ms".into(),
                value: self.timeout_ms.to_string(),
                rule: format!(
                    "must be below loop.period_s less {} ms (a read must fit in a period: {:.3} ms)",
                    HARDWARE_WAKE_MARGIN_NS as f64 / 1e6,
                    budget_ns as f64 / 1e6
                ),
            });
        }
        Ok(())
    }

    fn entry(&self, fin: u32) -> Option<(usize, &HardwareFinConfig)> {
        self.fins.iter().enumerate().find(|(_, e)| e.fin == fin)
    }

    fn place(&self, first_fin: u32, fin: u32) -> Placed {
        match self.entry(fin) {
            Some((i, e)) => Placed {
                fin,
                address: e.address.clone().unwrap_or_else(|| self.address.clone()),
                unit_id: e.unit_id.unwrap_or(self.unit_id),
                position_register: u64::from(e.position_register),
                valve_registers: e.valve_registers.map(u64::from),
                key: format!("hardware.fins[{i}]"),
            },
            None => {
                let i = u64::from(fin - first_fin);
                Placed {
                    fin,
                    address: self.address.clone(),
                    unit_id: self.unit_id,
                    position_register: u64::from(self.position_register) + i * u64::from(self.position_stride),
                    valve_registers: self.valve_registers.map(|r| u64::from(r) + i * u64::from(self.valve_stride)),
                    key: "hardware".into(),
                }
            }
        }
    }

    /// The devices of `fin_ids` (the config's fins, ascending) and the fins each serves, in
    /// the order of their first fins. The map must be valid ([`crate::Config::validate`]).
    pub fn devices(&self, fin_ids: &[u32]) -> Vec<DeviceMap> {
        let Some(&first) = fin_ids.first() else { return Vec::new() };
        let mut out: Vec<DeviceMap> = Vec::new();
        for &fin in fin_ids {
            let p = self.place(first, fin);
            let channels = FinChannels {
                position_register: p.position_register as u16,
                valve_registers: p.valve_registers.map(|r| r as u16),
            };
            let unit_id = p.unit_id as u8;
            match out.iter_mut().find(|d| d.address == p.address && d.unit_id == unit_id) {
                Some(d) => {
                    d.fins.push(fin);
                    d.channels.push(channels);
                }
                None => out.push(DeviceMap { address: p.address, unit_id, fins: vec![fin], channels: vec![channels] }),
            }
        }
        out
    }

    /// The device that serves `fin`, among [`HardwareConfig::devices`] of `fin_ids`.
    pub fn device_of(&self, fin_ids: &[u32], fin: u32) -> Option<DeviceMap> {
        self.devices(fin_ids).into_iter().find(|d| d.fins.contains(&fin))
    }
}

/// How much earlier than `timeout_ms` before a release the hardware driver starts its read,
/// ns: its own wake-up latency.
pub const HARDWARE_WAKE_MARGIN_NS: u64 = 500_000;

fn check_address(v: &mut Validator, field: &str, address: &str) {
    // Syntax only: the host is resolved when the driver connects (a config check needs no
    // network).
    let well_formed = address.rsplit_once(':').is_some_and(|(host, port)| {
        !host.is_empty() && !host.contains(char::is_whitespace) && port.parse::<u16>().is_ok_and(|p| p > 0)
    });
    if !well_formed {
        v.push(field, &format!("{address:?}"), "must be host:port with a port in 1..=65535");
    }
}

fn check_unit(v: &mut Validator, field: &str, unit_id: u32) {
    if unit_id > 255 {
        v.push(field, &unit_id.to_string(), "must be a Modbus unit id in 0..=255");
    }
}

fn check_registers(v: &mut Validator, prefix: &str, position: u32, valves: [u32; 2]) {
    if position > u32::from(u16::MAX) {
        v.push(
            &format!("{prefix}.position_register"),
            &position.to_string(),
            "must be a register address in 0..=65535",
        );
    }
    let [lower, upper] = valves;
    let text = format!("[{lower}, {upper}]");
    let field = format!("{prefix}.valve_registers");
    if lower > u32::from(u16::MAX) || upper > u32::from(u16::MAX) {
        v.push(&field, &text, "must be register addresses in 0..=65535");
    } else if lower.abs_diff(upper) != 1 {
        v.push(&field, &text, "must be two adjacent registers (one write-multiple request)");
    }
}

/// Every `[hardware]` key, and the map of `fin_ids` (empty when `[fins]` is itself invalid).
pub(crate) fn check(v: &mut Validator, h: &HardwareConfig, fin_ids: Vec<u32>) {
    check_address(v, "hardware.address", &h.address);
    check_unit(v, "hardware.unit_id", h.unit_id);
    if h.source_id == 0 {
        v.push("hardware.source_id", "0", "must be at least 1 (0 means no source)");
    }
    if h.timeout_ms == 0 {
        v.push("hardware.timeout_ms", "0", "must be at least 1 ms");
    } else if h.timeout_ms > 1000 {
        v.push("hardware.timeout_ms", &h.timeout_ms.to_string(), "must be at most 1000 ms");
    }
    check_registers(v, "hardware", h.position_register, h.valve_registers);
    if v.finite("hardware.position_mm_per_count", h.position_mm_per_count) && h.position_mm_per_count == 0.0 {
        v.push("hardware.position_mm_per_count", "0", "must not be 0");
    }
    v.finite("hardware.position_offset_mm", h.position_offset_mm);
    v.positive("hardware.valve_counts_per_volt", h.valve_counts_per_volt);
    for (name, stride) in [("hardware.position_stride", h.position_stride), ("hardware.valve_stride", h.valve_stride)] {
        if stride > u32::from(u16::MAX) {
            v.push(name, &stride.to_string(), "must be at most 65535 registers");
        }
    }
    let before = v.errors.len();
    for (i, e) in h.fins.iter().enumerate() {
        let prefix = format!("hardware.fins[{i}]");
        if let Some(j) = h.fins[..i].iter().position(|o| o.fin == e.fin) {
            v.push(
                &format!("{prefix}.fin"),
                &e.fin.to_string(),
                &format!("must be unique (hardware.fins[{j}] maps it too)"),
            );
        }
        if let Some(a) = &e.address {
            check_address(v, &format!("{prefix}.address"), a);
        }
        if let Some(u) = e.unit_id {
            check_unit(v, &format!("{prefix}.unit_id"), u);
        }
        check_registers(v, &prefix, e.position_register, e.valve_registers);
    }
    if v.errors.len() > before {
        return;
    }
    check_map(v, h, &fin_ids);
}

/// The resolved map of the run's fins: every address fits 16 bits, and no register of a
/// device is two fins'.
fn check_map(v: &mut Validator, h: &HardwareConfig, fin_ids: &[u32]) {
    let Some(&first) = fin_ids.first() else { return };
    let placed: Vec<Placed> = fin_ids.iter().map(|&fin| h.place(first, fin)).collect();
    for p in &placed {
        let max = u64::from(u16::MAX);
        if p.key == "hardware" && (p.position_register > max || p.valve_registers.iter().any(|&r| r > max)) {
            let stride = if p.position_register > max { "hardware.position_stride" } else { "hardware.valve_stride" };
            let value = if p.position_register > max { h.position_stride } else { h.valve_stride };
            v.push(
                stride,
                &value.to_string(),
                &format!(
                    "puts fin {} at position register {} / valve registers {:?}, beyond 65535 (give it a [[hardware.fins]] entry)",
                    p.fin, p.position_register, p.valve_registers
                ),
            );
            return;
        }
    }
    for (j, b) in placed.iter().enumerate() {
        for a in &placed[..j] {
            if a.address != b.address || a.unit_id != b.unit_id {
                continue;
            }
            let (field, registers) = if a.position_register == b.position_register {
                ("position_register", format!("{}", b.position_register))
            } else if a.valve_registers.iter().any(|r| b.valve_registers.contains(r)) {
                ("valve_registers", format!("{:?}", b.valve_registers))
            } else {
                continue;
            };
            let key = if b.key == "hardware" {
                if field == "position_register" {
                    "hardware.position_stride".to_string()
                } else {
                    "hardware.valve_stride".to_string()
                }
            } else {
                format!("{}.{field}", b.key)
            };
            let value = match key.as_str() {
                "hardware.position_stride" => h.position_stride.to_string(),
                "hardware.valve_stride" => h.valve_stride.to_string(),
                _ => registers.clone(),
            };
            v.push(
                &key,
                &value,
                &format!(
                    "must not give fin {} the {field} {registers} of fin {} on the same device ({} unit {})",
                    b.fin, a.fin, b.address, b.unit_id
                ),
            );
        }
    }
}

/// `[hardware.omron_fins]`'s rules; `fins` is how many fins the stack drives.
pub(crate) fn check_omron_fins(v: &mut Validator, h: &HardwareConfig, valve_max_v: f64, fins: u32) {
    const T: &str = "hardware.omron_fins";
    let c = &h.omron_fins;
    if c.local_port > u32::from(u16::MAX) {
        v.push(&format!("{T}.local_port"), &c.local_port.to_string(), "must be a UDP port in 0..=65535 (0: any)");
    }
    for (name, value) in [("pc_network", c.pc_network), ("plc_network", c.plc_network)] {
        if value > 127 {
            v.push(
                &format!("{T}.{name}"),
                &value.to_string(),
                "must be a FINS network address in 0..=127 (0: the local network)",
            );
        }
    }
    for (name, value) in [("pc_node", c.pc_node), ("plc_node", c.plc_node)] {
        if !(1..=254).contains(&value) {
            v.push(&format!("{T}.{name}"), &value.to_string(), "must be a FINS node address in 1..=254");
        }
    }
    if c.pc_node == c.plc_node && c.pc_network == c.plc_network {
        v.push(&format!("{T}.pc_node"), &c.pc_node.to_string(), "must differ from plc_node on the same network");
    }
    let max_unit = OMRON_MAX_UNIT;
    for (name, value) in [("da_unit", c.da_unit), ("ad_unit", c.ad_unit)] {
        if value > max_unit {
            v.push(
                &format!("{T}.{name}"),
                &value.to_string(),
                &format!("must be a special I/O unit number in 0..={max_unit} (words CIO 2000 + 10 x unit)"),
            );
        }
    }
    if c.da_unit == c.ad_unit {
        v.push(&format!("{T}.ad_unit"), &c.ad_unit.to_string(), "must differ from da_unit (each unit has its words)");
    }
    let channels = 1..=OMRON_CHANNELS_PER_UNIT;
    let [lower, upper] = c.valve_outputs;
    let text = format!("[{lower}, {upper}]");
    if !channels.contains(&lower) || !channels.contains(&upper) {
        v.push(&format!("{T}.valve_outputs"), &text, "must be CJ1W-DA08V outputs in 1..=8");
    } else if lower.abs_diff(upper) != 1 {
        v.push(&format!("{T}.valve_outputs"), &text, "must be two adjacent outputs (one MEMORY AREA WRITE)");
    }
    if !channels.contains(&c.position_input) {
        v.push(&format!("{T}.position_input"), &c.position_input.to_string(), "must be a CJ1W-AD081-V1 input in 1..=8");
    }
    for (name, value) in [("da_resolution", c.da_resolution), ("ad_resolution", c.ad_resolution)] {
        if value != 4000 && value != 8000 {
            v.push(&format!("{T}.{name}"), &value.to_string(), "must be 4000 or 8000 (the unit's resolution setting)");
        }
    }
    if h.backend == HardwareBackend::OmronFins && fins > 1 {
        v.push(
            "hardware.backend",
            "\"omron-fins\"",
            &format!("serves one fin ([hardware.omron_fins] maps one fin's words), not fins.count = {fins}"),
        );
    }
    let (lo, hi) = c.da_range.volts();
    if h.backend == HardwareBackend::OmronFins && valve_max_v.is_finite() && !(lo <= 0.0 && hi >= valve_max_v) {
        v.push(
            &format!("{T}.da_range"),
            &format!("{:?}", c.da_range.word()),
            &format!("must cover the valves' [0, valve.max_v] = [0, {valve_max_v}] V"),
        );
    }
    if v.finite(&format!("{T}.position_mm_per_volt"), c.position_mm_per_volt) && c.position_mm_per_volt == 0.0 {
        v.push(&format!("{T}.position_mm_per_volt"), "0", "must not be 0");
    }
    v.finite(&format!("{T}.position_offset_mm"), c.position_offset_mm);
}

#[cfg(test)]
mod tests {
    use crate::Config;

    fn errors(toml: &str) -> Vec<String> {
        match Config::from_toml_str(toml).and_then(|c| c.validate()) {
            Ok(()) => Vec::new(),
            Err(crate::ConfigError::Invalid(e)) => e.iter().map(ToString::to_string).collect(),
            Err(other) => vec![other.to_string()],
        }
    }

    #[test]
    fn the_base_map_with_strides_puts_twelve_fins_on_one_device() {
        let cfg = Config::from_toml_str("[fins]\ncount = 12\n").unwrap();
        let d = cfg.hardware.devices(&cfg.fin_ids());
        assert_eq!(d.len(), 1);
        assert_eq!(d[0].fins, cfg.fin_ids());
        assert_eq!(d[0].channels[11].position_register, 11);
        assert_eq!(d[0].channels[11].valve_registers, [22, 23]);
    }

    #[test]
    fn fins_with_an_entry_get_their_own_device_or_channels() {
        let cfg = Config::from_toml_str(
            "[fins]\ncount = 4\n[[hardware.fins]]\nfin = 3\nunit_id = 2\nposition_register = 0\nvalve_registers = [1, 0]\n\
             [[hardware.fins]]\nfin = 2\nposition_register = 40\nvalve_registers = [40, 41]\n",
        )
        .unwrap();
        let d = cfg.hardware.devices(&cfg.fin_ids());
        assert_eq!(d.len(), 2, "{d:?}");
        assert_eq!(d[0].fins, vec![0, 1, 2]);
        assert_eq!(d[0].channels[2].position_register, 40);
        assert_eq!((d[1].unit_id, d[1].fins.clone()), (2, vec![3]));
        assert_eq!(d[1].channels[0].valve_registers, [1, 0]);
        assert_eq!(cfg.hardware.device_of(&cfg.fin_ids(), 3).unwrap().fins, vec![3]);
    }

    #[test]
    fn a_bad_per_fin_map_names_field_value_and_rule() {
        let e = errors(
            "[fins]\ncount = 2\n[[hardware.fins]]\nfin = 1\naddress = \"x\"\nunit_id = 256\nposition_register = 70000\n\
             valve_registers = [3, 5]\n[[hardware.fins]]\nfin = 1\nposition_register = 0\nvalve_registers = [0, 1]\n",
        );
        for want in [
            "hardware.fins[0].address = \"x\": must be host:port",
            "hardware.fins[0].unit_id = 256: must be a Modbus unit id",
            "hardware.fins[0].position_register = 70000: must be a register address",
            "hardware.fins[0].valve_registers = [3, 5]: must be two adjacent registers",
            "hardware.fins[1].fin = 1: must be unique",
        ] {
            assert!(e.iter().any(|x| x.starts_with(want)), "{want} in {e:?}");
        }
        // Two fins on one device with one register between them.
        let e = errors("[fins]\ncount = 2\n[hardware]\nvalve_stride = 1\n");
        assert!(e.iter().any(|x| x.starts_with("hardware.valve_stride = 1: must not give fin 1")), "{e:?}");
        let e =
            errors("[fins]\ncount = 2\n[[hardware.fins]]\nfin = 1\nposition_register = 0\nvalve_registers = [4, 5]\n");
        assert!(
            e.iter().any(|x| x.starts_with("hardware.fins[0].position_register = 0: must not give fin 1")),
            "{e:?}"
        );
        // A stride that runs out of addresses.
        let e = errors("[fins]\ncount = 3\n[hardware]\nposition_register = 65000\nposition_stride = 400\n");
        assert!(e.iter().any(|x| x.starts_with("hardware.position_stride = 400: puts fin 2")), "{e:?}");
        // An entry for a fin the run does not have is unused, not an error.
        assert!(errors("[[hardware.fins]]\nfin = 9\nposition_register = 0\nvalve_registers = [0, 1]\n").is_empty());
    }
}
