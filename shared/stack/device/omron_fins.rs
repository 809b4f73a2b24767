// Long file: one backend, the FINS/UDP frames of a CJ1 PLC in fixed buffers, with the unit tests of its frames.
//! The OMRON FINS/UDP backend: a CJ1-series PLC with an Ethernet Unit (CJ1W-ETN21, UDP port
//! 9600), its analog output unit CJ1W-DA08V driving the two valves (as on the paper's rig) and an
//! analog input unit CJ1W-AD081-V1 reading the position. No PLC program is needed: the driver
//! reads and writes the special I/O units' words in the CIO area with FINS MEMORY AREA READ
//! (`01 01`) and MEMORY AREA WRITE (`01 02`), and the CPU Unit refreshes them to and from the
//! units every cycle. README "Connecting real valves" cites the manuals (W342, W421, W345).
//!
//! - **Words**: a special I/O unit with unit number N owns CIO `2000 + 10·N` to `2009 + 10·N`
//!   (n = its first word). The DA08V's output k (1..=8) is set in word n + k, and bits 00–07 of
//!   word n are its outputs' conversion enable bits; the AD081-V1's input k is in word n + k.
//!   The map is a table, fin → words ([`FinWords`]): one row, one fin per device, as
//!   `[hardware.omron_fins]` maps one fin (the multi-fin `Device` calls loop over the table).
//! - **Counts**: `counts = round((V − V0) · R / span)` for a range of `span` volts and resolution
//!   R (4000 or 8000), V0 the range's lower end (0–10 V, 0–5 V, 1–5 V) or 0 (−10–10 V): 0–10 V at
//!   1/4000 is 0000–0FA0 hex, −10–10 V is F830–07D0 hex (two's complement). A set value is
//!   clamped to the units' −5 %…+105 % of full scale.
//! - **Position**: `y_mm = volts(counts) · position_mm_per_volt + position_offset_mm`.
//! - **Frames**: the 10-byte FINS header (ICF RSV GCT DNA DA1 DA2 SNA SA1 SA2 SID), the command
//!   code (MRC SRC) and its parameters; the answer repeats the header with source and destination
//!   swapped, the command code, and a 2-byte end code (MRES SRES) before the data.
//!
//! The frames are written by hand into fixed buffers rather than with the crates.io
//! `omron-fins` crate (0.6): its commands serialise into a new `Vec<u8>` (`to_bytes`), its UDP
//! transport allocates a 2 KiB receive buffer per request and its answers copy their data into
//! a `Vec` — several allocations per frame, which the driver's loop must not make. Only its
//! 10-byte header type is allocation-free, too little to be worth the dependency.
//!
//! The socket is a non-blocking `std::net::UdpSocket`, bound to `local_port` and connected to
//! the PLC (so that only its datagrams arrive, and an ICMP "port unreachable" surfaces as an
//! error); `ppoll` with the time left before each `recv` bounds every request by the configured
//! time-out (a socket read time-out would be rounded up to whole jiffies). Each request
//! gets a new service id (SID), and an answer with another SID — the late answer of a request
//! that timed out — is skipped. UDP keeps frames apart, so a time-out does not break the link;
//! [`LOST_AFTER_TIMEOUTS`](super::LOST_AFTER_TIMEOUTS) in a row, or a socket error, do ([`Health::Down`]). [`Device::connect`]
//! sets the DA08V's conversion enable bits of the fin's two outputs (a bit write, `01 02` on the
//! CIO bit area) — a FINS request, so connecting proves the PLC answers.

use std::io::ErrorKind;
use std::net::{SocketAddr, ToSocketAddrs, UdpSocket};
use std::os::fd::AsRawFd;
use std::time::Duration;

use super::{Device, DeviceError, Health, Position};
use finstack_config::{AnalogRange, HardwareConfig, OmronFinsConfig};
use finstack_rt::now_ns;

/// A connect (its conversion-enable write) may take this long at least.
pub const MIN_CONNECT_TIMEOUT: Duration = Duration::from_millis(200);
/// The FINS header: ICF RSV GCT DNA DA1 DA2 SNA SA1 SA2 SID.
pub const HEADER_LEN: usize = 10;
/// The longest frame the driver sends or accepts; longer datagrams are not answers of ours.
pub const MAX_FRAME: usize = 64;
/// ICF of a command that wants an answer: bit 7 set (W421 §7-2 shows it 1), bit 6 0 (command),
/// bit 0 0 (response required).
pub const ICF_COMMAND: u8 = 0x80;
/// ICF bit 6: the frame is a response.
pub const ICF_RESPONSE: u8 = 0x40;
/// GCT, the permissible number of gateways: "set to 02 (Hex)" (W421).
pub const GCT: u8 = 0x02;
/// MEMORY AREA READ (W342 §5-3-2).
pub const MEMORY_AREA_READ: [u8; 2] = [0x01, 0x01];
/// MEMORY AREA WRITE (W342 §5-3-3).
pub const MEMORY_AREA_WRITE: [u8; 2] = [0x01, 0x02];
/// I/O memory area code of CIO words (W342 §5-2-2, CS/CJ mode).
pub const AREA_CIO_WORD: u8 = 0xB0;
/// I/O memory area code of CIO bits.
pub const AREA_CIO_BIT: u8 = 0x30;
/// The first word of the special I/O units' area (unit 0).
pub const SPECIAL_IO_FIRST_WORD: u16 = 2000;
/// Words per special I/O unit.
pub const WORDS_PER_UNIT: u16 = 10;
/// Outputs of a CJ1W-DA08V, inputs of a CJ1W-AD081-V1.
pub use finstack_config::OMRON_CHANNELS_PER_UNIT as CHANNELS_PER_UNIT;
/// The highest special I/O unit number of a CJ1 (a config rule, so it lives in the config).
pub use finstack_config::OMRON_MAX_UNIT as MAX_UNIT;
/// Response length before the data: header, command code, end code.
const RESPONSE_DATA_AT: usize = HEADER_LEN + 4;

/// A FINS address: network, node, unit (the unit is 0, the CPU Unit, for the PLC).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FinsAddress {
    /// Network address, 0 = the local network.
    pub network: u8,
    /// Node address.
    pub node: u8,
    /// Unit address, 0 = CPU Unit.
    pub unit: u8,
}

/// The CIO word of a special I/O unit's channel: `2000 + 10·unit + channel` (channel 0 is the
/// unit's first word n).
pub fn unit_word(unit: u32, channel: u32) -> u16 {
    SPECIAL_IO_FIRST_WORD + WORDS_PER_UNIT * unit as u16 + channel as u16
}

/// One fin's words: where its two valves' set values and its position are.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FinWords {
    /// The fin's index on its device.
    pub fin: u32,
    /// The lower of the two DA output words, and whether it carries the lower chamber.
    pub valve_first_word: u16,
    /// Whether `valve_first_word` is the lower chamber's channel.
    pub lower_first: bool,
    /// The DA unit's first word n (its conversion enable bits), and the first output's bit.
    pub enable_word: u16,
    /// Bit of the first of the two outputs in `enable_word` (output k is bit k − 1).
    pub enable_first_bit: u8,
    /// The AD input word of the position.
    pub position_word: u16,
}

impl FinWords {
    /// The words of `[hardware.omron_fins]` (validated) for the device's fin `fin`.
    pub fn of(fin: u32, c: &OmronFinsConfig) -> Self {
        let [lower, upper] = c.valve_outputs;
        let first = lower.min(upper);
        Self {
            fin,
            valve_first_word: unit_word(c.da_unit, first),
            lower_first: lower < upper,
            enable_word: unit_word(c.da_unit, 0),
            enable_first_bit: (first - 1) as u8,
            position_word: unit_word(c.ad_unit, c.position_input),
        }
    }
}

/// The conversion between volts and an analog unit's counts (W345): a range and a resolution.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AnalogScale {
    /// Volts of count 0.
    pub zero_v: f64,
    /// Counts per volt, `resolution / span`.
    pub counts_per_volt: f64,
    /// The set values a unit takes: −5 %…+105 % of full scale.
    pub min_counts: i32,
    /// See `min_counts`.
    pub max_counts: i32,
}

impl AnalogScale {
    /// The scale of `range` at `resolution` counts over its span.
    pub fn new(range: AnalogRange, resolution: u32) -> Self {
        let (lo, hi) = range.volts();
        let r = f64::from(resolution);
        let zero_v = if lo < 0.0 { 0.0 } else { lo };
        let counts_per_volt = r / (hi - lo);
        let (lo_counts, hi_counts) = ((lo - zero_v) * counts_per_volt, (hi - zero_v) * counts_per_volt);
        let margin = 0.05 * r;
        Self {
            zero_v,
            counts_per_volt,
            min_counts: (lo_counts - margin).round() as i32,
            max_counts: (hi_counts + margin).round() as i32,
        }
    }

    /// The set value of `volts`: rounded, clamped to the unit's range (a non-finite value gives
    /// the count of 0 V), as the 16-bit word (two's complement).
    pub fn counts(&self, volts: f64) -> u16 {
        let c = ((volts - self.zero_v) * self.counts_per_volt).round();
        let c = if c.is_finite() { c.clamp(f64::from(self.min_counts), f64::from(self.max_counts)) } else { 0.0 };
        c as i32 as i16 as u16
    }

    /// The volts of a word the unit converted.
    pub fn volts(&self, word: u16) -> f64 {
        f64::from(word as i16) / self.counts_per_volt + self.zero_v
    }
}

/// Writes the header of a command from `src` to `dst` with service id `sid` and the command code;
/// returns the length so far.
fn put_header(buf: &mut [u8; MAX_FRAME], dst: FinsAddress, src: FinsAddress, sid: u8, command: [u8; 2]) -> usize {
    buf[..HEADER_LEN + 2].copy_from_slice(&[
        ICF_COMMAND,
        0x00,
        GCT,
        dst.network,
        dst.node,
        dst.unit,
        src.network,
        src.node,
        src.unit,
        sid,
        command[0],
        command[1],
    ]);
    HEADER_LEN + 2
}

/// Writes the area code, the beginning address (word, bit) and the number of items.
fn put_address(buf: &mut [u8; MAX_FRAME], at: usize, area: u8, word: u16, bit: u8, items: u16) -> usize {
    let [w0, w1] = word.to_be_bytes();
    let [n0, n1] = items.to_be_bytes();
    buf[at..at + 6].copy_from_slice(&[area, w0, w1, bit, n0, n1]);
    at + 6
}

/// MEMORY AREA READ of `count` CIO words from `word`; returns the frame's length.
pub fn read_words_frame(
    buf: &mut [u8; MAX_FRAME],
    dst: FinsAddress,
    src: FinsAddress,
    sid: u8,
    word: u16,
    count: u16,
) -> usize {
    let at = put_header(buf, dst, src, sid, MEMORY_AREA_READ);
    put_address(buf, at, AREA_CIO_WORD, word, 0, count)
}

/// MEMORY AREA WRITE of `words` (at most 2) to CIO words from `word`; returns the frame's length.
pub fn write_words_frame(
    buf: &mut [u8; MAX_FRAME],
    dst: FinsAddress,
    src: FinsAddress,
    sid: u8,
    word: u16,
    words: &[u16; 2],
) -> usize {
    let at = put_header(buf, dst, src, sid, MEMORY_AREA_WRITE);
    let mut at = put_address(buf, at, AREA_CIO_WORD, word, 0, words.len() as u16);
    for w in words {
        buf[at..at + 2].copy_from_slice(&w.to_be_bytes());
        at += 2;
    }
    at
}

/// MEMORY AREA WRITE of two consecutive CIO bits from `word`.`bit`, each set (01) or reset
/// (00); returns the frame's length.
pub fn write_bits_frame(
    buf: &mut [u8; MAX_FRAME],
    dst: FinsAddress,
    src: FinsAddress,
    sid: u8,
    word: u16,
    bit: u8,
    values: [bool; 2],
) -> usize {
    let at = put_header(buf, dst, src, sid, MEMORY_AREA_WRITE);
    let at = put_address(buf, at, AREA_CIO_BIT, word, bit, 2);
    buf[at] = u8::from(values[0]);
    buf[at + 1] = u8::from(values[1]);
    at + 2
}

/// Why a datagram is not the answer to a request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AnswerError {
    /// An answer, but to another request (another SID): skip it.
    Stale,
    /// Not a FINS response to this request (too short, not a response, from or to another node,
    /// another command).
    Malformed,
    /// The PLC's end code (MRES SRES, without the relay and CPU error flags), not 0000.
    EndCode(u16),
}

/// The data of `frame`, if it is the answer to `request`: a response (ICF bit 6), from the
/// request's destination to its source, the same SID and command code, end code 0000 once the
/// network relay error flag (MRES bit 7) and the CPU Unit error flags (SRES bits 6, 7) are
/// masked (W342 §5-1-3).
pub fn answer_data<'a>(request: &[u8], frame: &'a [u8]) -> Result<&'a [u8], AnswerError> {
    if frame.len() < RESPONSE_DATA_AT || frame[0] & ICF_RESPONSE == 0 {
        return Err(AnswerError::Malformed);
    }
    // DNA DA1 DA2 of the answer are SNA SA1 SA2 of the request, and the other way round.
    if frame[3..6] != request[6..9] || frame[6..9] != request[3..6] {
        return Err(AnswerError::Malformed);
    }
    if frame[9] != request[9] {
        return Err(AnswerError::Stale);
    }
    if frame[10..12] != request[10..12] {
        return Err(AnswerError::Malformed);
    }
    let end = u16::from_be_bytes([frame[12] & 0x7F, frame[13] & 0x3F]);
    if end != 0 {
        return Err(AnswerError::EndCode(end));
    }
    Ok(&frame[RESPONSE_DATA_AT..])
}

/// A CJ1 PLC's analog units over FINS/UDP.
#[derive(Debug)]
pub struct OmronFins {
    address: String,
    description: String,
    timeout: Duration,
    local_port: u16,
    plc: FinsAddress,
    pc: FinsAddress,
    /// Fin → words; the current `Device` trait drives the first.
    fins: Vec<FinWords>,
    enable_outputs: bool,
    da: AnalogScale,
    ad: AnalogScale,
    mm_per_volt: f64,
    offset_mm: f64,
    socket: Option<UdpSocket>,
    broken: bool,
    consecutive_timeouts: u32,
    sid: u8,
    request: [u8; MAX_FRAME],
    request_len: usize,
    answer: [u8; MAX_FRAME],
}

impl OmronFins {
    /// The PLC at `address` with the words of `[hardware.omron_fins]` (validated), serving one
    /// fin; not yet connected.
    pub fn new(h: &HardwareConfig, address: &str) -> Self {
        let c = &h.omron_fins;
        let words = FinWords::of(0, c);
        let [lower, upper] = c.valve_outputs;
        let description = format!(
            "{} {} node {}.{} (DA unit {} outputs {lower}/{upper} CIO {}, AD unit {} input {} CIO {})",
            h.backend.word(),
            address,
            c.plc_network,
            c.plc_node,
            c.da_unit,
            words.valve_first_word,
            c.ad_unit,
            c.position_input,
            words.position_word,
        );
        Self {
            address: address.to_string(),
            description,
            timeout: Duration::from_millis(h.timeout_ms),
            local_port: c.local_port as u16,
            plc: FinsAddress { network: c.plc_network as u8, node: c.plc_node as u8, unit: 0 },
            pc: FinsAddress { network: c.pc_network as u8, node: c.pc_node as u8, unit: 0 },
            fins: vec![words],
            enable_outputs: c.da_enable_outputs,
            da: AnalogScale::new(c.da_range, c.da_resolution),
            ad: AnalogScale::new(c.ad_range, c.ad_resolution),
            mm_per_volt: c.position_mm_per_volt,
            offset_mm: c.position_offset_mm,
            socket: None,
            broken: false,
            consecutive_timeouts: 0,
            sid: 0,
            request: [0; MAX_FRAME],
            request_len: 0,
            answer: [0; MAX_FRAME],
        }
    }

    /// The word map, fin → words.
    pub fn words(&self) -> &[FinWords] {
        &self.fins
    }

    /// The DA words written for a pair of channel voltages, in word order.
    pub fn valve_words(&self, fin: &FinWords, lower_v: f64, upper_v: f64) -> [u16; 2] {
        let (lower, upper) = (self.da.counts(lower_v), self.da.counts(upper_v));
        if fin.lower_first {
            [lower, upper]
        } else {
            [upper, lower]
        }
    }

    fn next_sid(&mut self) -> u8 {
        self.sid = self.sid.wrapping_add(1);
        self.sid
    }

    /// Sends the built request and waits for its answer until `deadline_ns`; returns where the
    /// answer's data are in `self.answer`.
    fn transact(&mut self, deadline_ns: u64) -> Result<std::ops::Range<usize>, DeviceError> {
        let result = self.exchange(deadline_ns);
        match result {
            Ok(_) => self.consecutive_timeouts = 0,
            Err(DeviceError::Timeout) => self.consecutive_timeouts += 1,
            // The PLC answered: the link is fine.
            Err(DeviceError::FinsEndCode(_) | DeviceError::Malformed | DeviceError::NotConnected) => {
                self.consecutive_timeouts = 0
            }
            Err(_) => self.broken = true,
        }
        result
    }

    fn exchange(&mut self, deadline_ns: u64) -> Result<std::ops::Range<usize>, DeviceError> {
        if self.broken {
            return Err(DeviceError::NotConnected);
        }
        let socket = self.socket.as_ref().ok_or(DeviceError::NotConnected)?;
        socket.send(&self.request[..self.request_len]).map_err(|e| io_error(e.kind()))?;
        loop {
            let left = deadline_ns.saturating_sub(now_ns());
            if left < 1_000 {
                return Err(DeviceError::Timeout);
            }
            match wait_readable(socket, left) {
                Ok(true) => {}
                Ok(false) => return Err(DeviceError::Timeout),
                Err(ErrorKind::Interrupted) => continue,
                Err(kind) => return Err(io_error(kind)),
            }
            let n = match socket.recv(&mut self.answer) {
                Ok(n) => n,
                // Readable, and then not (a datagram with a bad checksum is dropped late).
                Err(e) if matches!(e.kind(), ErrorKind::Interrupted | ErrorKind::WouldBlock) => continue,
                Err(e) => return Err(io_error(e.kind())),
            };
            match answer_data(&self.request[..self.request_len], &self.answer[..n]) {
                Ok(data) => return Ok(n - data.len()..n),
                // The late answer of a request that timed out.
                Err(AnswerError::Stale) => continue,
                Err(AnswerError::Malformed) => return Err(DeviceError::Malformed),
                Err(AnswerError::EndCode(code)) => return Err(DeviceError::FinsEndCode(code)),
            }
        }
    }

    /// Sets (or resets) the conversion enable bits of `fin`'s two outputs.
    fn enable(&mut self, fin: FinWords, on: bool, deadline_ns: u64) -> Result<(), DeviceError> {
        let sid = self.next_sid();
        self.request_len =
            write_bits_frame(&mut self.request, self.plc, self.pc, sid, fin.enable_word, fin.enable_first_bit, [on; 2]);
        self.transact(deadline_ns).map(|_| ())
    }

    fn deadline(&self) -> u64 {
        now_ns() + self.timeout.as_nanos() as u64
    }
}

fn io_error(kind: ErrorKind) -> DeviceError {
    match kind {
        ErrorKind::WouldBlock | ErrorKind::TimedOut => DeviceError::Timeout,
        other => DeviceError::Io(other),
    }
}

/// Waits until `socket` has a datagram (or an error) to receive, at most `timeout_ns`; returns
/// whether it has. `ppoll`'s high-resolution timer keeps the wait within the time-out, where the
/// socket's `SO_RCVTIMEO` is rounded up to whole jiffies (4 ms at this VM's `CONFIG_HZ=250`).
/// Allocation-free: an OS error carries only its code.
fn wait_readable(socket: &UdpSocket, timeout_ns: u64) -> Result<bool, ErrorKind> {
    let mut fd = libc::pollfd { fd: socket.as_raw_fd(), events: libc::POLLIN, revents: 0 };
    let ts = libc::timespec {
        tv_sec: (timeout_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (timeout_ns % 1_000_000_000) as libc::c_long,
    };
    // Stays libc (rustix's `event` feature is not enabled). SAFETY: one valid pollfd and a valid
    // timespec, both alive for the call; no signal mask.
    let n = unsafe { libc::ppoll(&mut fd, 1, &ts, std::ptr::null()) };
    if n < 0 {
        return Err(std::io::Error::last_os_error().kind());
    }
    Ok(n > 0)
}

fn bind_and_connect(addr: SocketAddr, local_port: u16) -> std::io::Result<UdpSocket> {
    let local: SocketAddr = if addr.is_ipv4() {
        (std::net::Ipv4Addr::UNSPECIFIED, local_port).into()
    } else {
        (std::net::Ipv6Addr::UNSPECIFIED, local_port).into()
    };
    let socket = UdpSocket::bind(local)?;
    socket.connect(addr)?;
    // Waits are `ppoll`'s (`wait_readable`); a receive never blocks.
    socket.set_nonblocking(true)?;
    Ok(socket)
}

impl Device for OmronFins {
    fn connect(&mut self) -> Result<(), DeviceError> {
        self.disconnect();
        let addrs = self.address.to_socket_addrs().map_err(|_| DeviceError::Unresolved)?;
        let mut last = DeviceError::Unresolved;
        for addr in addrs {
            match bind_and_connect(addr, self.local_port) {
                Ok(socket) => {
                    self.socket = Some(socket);
                    break;
                }
                Err(e) => last = io_error(e.kind()),
            }
        }
        if self.socket.is_none() {
            return Err(last);
        }
        if self.enable_outputs {
            let deadline = now_ns() + self.timeout.max(MIN_CONNECT_TIMEOUT).as_nanos() as u64;
            for i in 0..self.fins.len() {
                let fin = self.fins[i];
                if let Err(e) = self.enable(fin, true, deadline) {
                    self.disconnect();
                    return Err(e);
                }
            }
        }
        Ok(())
    }

    fn disconnect(&mut self) {
        self.socket = None;
        self.broken = false;
        self.consecutive_timeouts = 0;
    }

    fn fins(&self) -> usize {
        self.fins.len()
    }

    fn read_positions(&mut self, out: &mut [Position]) -> Result<(), DeviceError> {
        let deadline = self.deadline();
        for (i, slot) in out.iter_mut().enumerate().take(self.fins.len()) {
            let fin = self.fins[i];
            let sid = self.next_sid();
            self.request_len = read_words_frame(&mut self.request, self.plc, self.pc, sid, fin.position_word, 1);
            let sent_ns = now_ns();
            let data = self.transact(deadline)?;
            let answered_ns = now_ns();
            if data.len() != 2 {
                return Err(DeviceError::Malformed);
            }
            let word = u16::from_be_bytes([self.answer[data.start], self.answer[data.start + 1]]);
            let volts = self.ad.volts(word);
            *slot = Position {
                y_mm: volts * self.mm_per_volt + self.offset_mm,
                raw: i32::from(word as i16),
                sent_ns,
                answered_ns,
            };
        }
        Ok(())
    }

    fn write_valves(&mut self, volts: &[[f64; 2]]) -> Result<(), DeviceError> {
        let deadline = self.deadline();
        for (i, &[lower_v, upper_v]) in volts.iter().enumerate().take(self.fins.len()) {
            let fin = self.fins[i];
            let words = self.valve_words(&fin, lower_v, upper_v);
            let sid = self.next_sid();
            self.request_len =
                write_words_frame(&mut self.request, self.plc, self.pc, sid, fin.valve_first_word, &words);
            if !self.transact(deadline)?.is_empty() {
                return Err(DeviceError::Malformed);
            }
        }
        Ok(())
    }

    fn health(&self) -> Health {
        Health::of_link(self.socket.is_some(), self.broken, self.consecutive_timeouts)
    }

    fn describe(&self) -> &str {
        &self.description
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PLC: FinsAddress = FinsAddress { network: 0, node: 1, unit: 0 };
    const PC: FinsAddress = FinsAddress { network: 0, node: 2, unit: 0 };

    #[test]
    fn counts_follow_the_range_and_resolution() {
        let v010 = AnalogScale::new(AnalogRange::ZeroTo10V, 4000);
        assert_eq!(v010.counts(10.0), 0x0FA0);
        assert_eq!(v010.counts(0.0), 0);
        assert_eq!(v010.counts(2.5), 1000);
        assert_eq!(v010.counts(20.0), 4200, "clamped to 105 %");
        assert_eq!(v010.counts(f64::NAN), 0);
        let pm10 = AnalogScale::new(AnalogRange::PlusMinus10V, 4000);
        assert_eq!(pm10.counts(-10.0), 0xF830);
        assert_eq!(pm10.counts(10.0), 0x07D0);
        assert_eq!(pm10.volts(0xF830), -10.0);
        let pm10_8k = AnalogScale::new(AnalogRange::PlusMinus10V, 8000);
        assert_eq!(pm10_8k.counts(10.0), 4000);
        assert_eq!(pm10_8k.counts(-12.0) as i16, -4400);
        let v15 = AnalogScale::new(AnalogRange::OneTo5V, 4000);
        assert_eq!(v15.counts(1.0), 0);
        assert_eq!(v15.counts(5.0), 4000);
        assert_eq!(v15.volts(2000), 3.0);
        let v05 = AnalogScale::new(AnalogRange::ZeroTo5V, 8000);
        assert_eq!(v05.counts(5.0), 8000);
    }

    #[test]
    fn frames_are_laid_out_as_w342_gives_them() {
        let mut buf = [0u8; MAX_FRAME];
        let n = read_words_frame(&mut buf, PLC, PC, 0x17, 2011, 1);
        assert_eq!(&buf[..n], &[0x80, 0, 0x02, 0, 1, 0, 0, 2, 0, 0x17, 0x01, 0x01, 0xB0, 0x07, 0xDB, 0, 0, 1]);
        let n = write_words_frame(&mut buf, PLC, PC, 0x18, 2001, &[0x0FA0, 0]);
        assert_eq!(&buf[12..n], &[0xB0, 0x07, 0xD1, 0, 0, 2, 0x0F, 0xA0, 0, 0]);
        let n = write_bits_frame(&mut buf, PLC, PC, 0x19, 2000, 0, [true, true]);
        assert_eq!(&buf[10..n], &[0x01, 0x02, 0x30, 0x07, 0xD0, 0, 0, 2, 1, 1]);
    }

    #[test]
    fn answers_are_matched_to_their_request() {
        let mut req = [0u8; MAX_FRAME];
        let n = read_words_frame(&mut req, PLC, PC, 7, 2011, 1);
        let req = &req[..n];
        let ok = [0xC0, 0, 0x02, 0, 2, 0, 0, 1, 0, 7, 0x01, 0x01, 0, 0, 0x12, 0x34];
        assert_eq!(answer_data(req, &ok), Ok(&[0x12, 0x34][..]));
        let mut late = ok;
        late[9] = 6;
        assert_eq!(answer_data(req, &late), Err(AnswerError::Stale));
        let mut other = ok;
        other[4] = 3;
        assert_eq!(answer_data(req, &other), Err(AnswerError::Malformed), "to another node");
        let mut command = ok;
        command[0] = 0x80;
        assert_eq!(answer_data(req, &command), Err(AnswerError::Malformed), "a command, not a response");
        let mut refused = ok;
        refused[12..14].copy_from_slice(&[0x11, 0x03]);
        assert_eq!(answer_data(req, &refused), Err(AnswerError::EndCode(0x1103)));
        let mut flagged = ok;
        flagged[13] = 0x40;
        assert_eq!(answer_data(req, &flagged), Ok(&[0x12, 0x34][..]), "a non-fatal CPU error flag alone");
        assert_eq!(answer_data(req, &ok[..13]), Err(AnswerError::Malformed));
    }

    #[test]
    fn words_follow_the_unit_numbers() {
        let c =
            OmronFinsConfig { da_unit: 3, valve_outputs: [6, 5], ad_unit: 4, position_input: 8, ..Default::default() };
        let w = FinWords::of(0, &c);
        assert_eq!((w.valve_first_word, w.lower_first), (2035, false));
        assert_eq!((w.enable_word, w.enable_first_bit), (2030, 4));
        assert_eq!(w.position_word, 2048);
    }
}
