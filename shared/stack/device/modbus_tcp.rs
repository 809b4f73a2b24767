//! The Modbus/TCP backend: analog I/O modules of the Advantech ADAM-6024 and WAGO 750 class.
//!
//! - position: one input register (function 0x04), signed 16-bit counts;
//!   `y_mm = counts · position_mm_per_count + position_offset_mm`;
//! - valves: two adjacent holding registers written in one request (write multiple, 0x10);
//!   `register = round(volts · valve_counts_per_volt)`, clamped to `0..=65535`.
//!
//! Frames are built and parsed by `rmodbus` into buffers allocated once; the socket is a
//! blocking `std::net::TcpStream` whose read and write time-outs bound every request (no async
//! runtime). Each request gets a new transaction id, and an answer with another id — the late
//! answer of a request that timed out — is skipped. A request that timed out with part of an
//! answer read, a closed connection or a socket error break the link ([`Health::Down`]); so do
//! [`LOST_AFTER_TIMEOUTS`] time-outs in a row.

use std::io::{ErrorKind, Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::time::Duration;

use rmodbus::client::ModbusRequest;
use rmodbus::{guess_response_frame_len, ModbusProto};

use super::{volts_to_register, Device, DeviceError, Health, Position};
use crate::config::HardwareConfig;
use crate::rt::now_ns;

/// Time-outs in a row after which the link counts as lost.
pub const LOST_AFTER_TIMEOUTS: u32 = 3;
/// The longest Modbus/TCP frame (MBAP header + 253-byte PDU).
pub const MAX_FRAME: usize = 260;
/// A TCP connect may take this long at least (the request time-out may be shorter).
pub const MIN_CONNECT_TIMEOUT: Duration = Duration::from_millis(200);

/// A Modbus/TCP analog I/O module.
#[derive(Debug)]
pub struct ModbusTcp {
    address: String,
    description: String,
    timeout: Duration,
    position_register: u16,
    mm_per_count: f64,
    offset_mm: f64,
    /// The lower of the two valve registers, and whether it is the lower chamber's.
    valve_start: u16,
    lower_first: bool,
    counts_per_volt: f64,
    stream: Option<TcpStream>,
    broken: bool,
    consecutive_timeouts: u32,
    request: ModbusRequest,
    frame: Vec<u8>,
    answer: [u8; MAX_FRAME],
}

impl ModbusTcp {
    /// The device of `[hardware]` (validated), not yet connected.
    pub fn new(h: &HardwareConfig) -> Self {
        let [lower, upper] = h.valve_registers;
        Self {
            address: h.address.clone(),
            description: format!("{} {} unit {}", h.backend.word(), h.address, h.unit_id),
            timeout: Duration::from_millis(h.timeout_ms),
            position_register: h.position_register as u16,
            mm_per_count: h.position_mm_per_count,
            offset_mm: h.position_offset_mm,
            valve_start: lower.min(upper) as u16,
            lower_first: lower < upper,
            counts_per_volt: h.valve_counts_per_volt,
            stream: None,
            broken: false,
            consecutive_timeouts: 0,
            request: ModbusRequest::new(h.unit_id as u8, ModbusProto::TcpUdp),
            frame: Vec::with_capacity(MAX_FRAME),
            answer: [0; MAX_FRAME],
        }
    }

    /// The registers written for a pair of channel voltages, in register order.
    pub fn valve_words(&self, lower_v: f64, upper_v: f64) -> [u16; 2] {
        let (lower, upper) =
            (volts_to_register(lower_v, self.counts_per_volt), volts_to_register(upper_v, self.counts_per_volt));
        if self.lower_first {
            [lower, upper]
        } else {
            [upper, lower]
        }
    }

    fn next_transaction(&mut self) {
        self.request.tr_id = self.request.tr_id.wrapping_add(1);
    }

    /// Sends the built frame and reads the answer with the same transaction id, all before
    /// the time-out. Returns the answer's length.
    fn transact(&mut self) -> Result<usize, DeviceError> {
        let deadline = now_ns() + self.timeout.as_nanos() as u64;
        let result = self.exchange(deadline);
        match result {
            Ok(_) => self.consecutive_timeouts = 0,
            Err(DeviceError::Timeout) => self.consecutive_timeouts += 1,
            Err(DeviceError::Exception(_) | DeviceError::NotConnected) => {}
            Err(_) => self.broken = true,
        }
        result
    }

    fn exchange(&mut self, deadline_ns: u64) -> Result<usize, DeviceError> {
        if self.broken {
            return Err(DeviceError::NotConnected);
        }
        let stream = self.stream.as_mut().ok_or(DeviceError::NotConnected)?;
        if let Err(e) = stream.write_all(&self.frame) {
            // Part of a frame may have gone out: the connection is no longer usable.
            self.broken = true;
            return Err(io_error(e.kind()));
        }
        loop {
            read_by(stream, deadline_ns, &mut self.answer[..6], &mut self.broken)?;
            let len = match guess_response_frame_len(&self.answer[..6], ModbusProto::TcpUdp) {
                Ok(n) if (9..=MAX_FRAME).contains(&usize::from(n)) => usize::from(n),
                _ => {
                    self.broken = true;
                    return Err(DeviceError::Malformed);
                }
            };
            // The header is consumed: a time-out now leaves the rest of this answer in the
            // stream, so the link is no longer aligned to frames.
            if let Err(e) = read_by(stream, deadline_ns, &mut self.answer[6..len], &mut self.broken) {
                self.broken = true;
                return Err(e);
            }
            if u16::from_be_bytes([self.answer[0], self.answer[1]]) == self.request.tr_id {
                return Ok(len);
            }
            // The late answer of a request that timed out: skip it.
        }
    }

    /// The data of a read answer, or the device's exception.
    fn answer_data(&self, len: usize) -> Result<&[u8], DeviceError> {
        let frame = &self.answer[..len];
        if frame[7] & 0x80 != 0 {
            return Err(DeviceError::Exception(frame[8]));
        }
        self.request.parse_slice(frame).map_err(|_| DeviceError::Malformed)
    }
}

fn io_error(kind: ErrorKind) -> DeviceError {
    match kind {
        ErrorKind::WouldBlock | ErrorKind::TimedOut => DeviceError::Timeout,
        ErrorKind::UnexpectedEof | ErrorKind::ConnectionReset | ErrorKind::BrokenPipe => DeviceError::Closed,
        other => DeviceError::Io(other),
    }
}

/// Fills `buf` from `stream` before `deadline_ns`. A time-out with part of `buf` read, a closed
/// connection or a socket error set `broken`.
fn read_by(stream: &mut TcpStream, deadline_ns: u64, buf: &mut [u8], broken: &mut bool) -> Result<(), DeviceError> {
    let mut filled = 0;
    while filled < buf.len() {
        let left = deadline_ns.saturating_sub(now_ns());
        if left < 1_000 {
            *broken |= filled > 0;
            return Err(DeviceError::Timeout);
        }
        if let Err(e) = stream.set_read_timeout(Some(Duration::from_nanos(left))) {
            *broken = true;
            return Err(io_error(e.kind()));
        }
        match stream.read(&mut buf[filled..]) {
            Ok(0) => {
                *broken = true;
                return Err(DeviceError::Closed);
            }
            Ok(n) => filled += n,
            Err(e) if e.kind() == ErrorKind::Interrupted => {}
            Err(e) => {
                let err = io_error(e.kind());
                *broken |= err != DeviceError::Timeout || filled > 0;
                return Err(err);
            }
        }
    }
    Ok(())
}

impl Device for ModbusTcp {
    fn connect(&mut self) -> Result<(), DeviceError> {
        self.disconnect();
        let addrs = self.address.to_socket_addrs().map_err(|_| DeviceError::Unresolved)?;
        let mut last = DeviceError::Unresolved;
        for addr in addrs {
            match TcpStream::connect_timeout(&addr, self.timeout.max(MIN_CONNECT_TIMEOUT)) {
                Ok(stream) => {
                    let setup = stream.set_nodelay(true).and_then(|()| stream.set_write_timeout(Some(self.timeout)));
                    if let Err(e) = setup {
                        last = io_error(e.kind());
                        continue;
                    }
                    self.stream = Some(stream);
                    self.broken = false;
                    self.consecutive_timeouts = 0;
                    return Ok(());
                }
                Err(e) => last = io_error(e.kind()),
            }
        }
        Err(last)
    }

    fn disconnect(&mut self) {
        self.stream = None;
        self.broken = false;
        self.consecutive_timeouts = 0;
    }

    fn read_position(&mut self) -> Result<Position, DeviceError> {
        self.next_transaction();
        self.request
            .generate_get_inputs(self.position_register, 1, &mut self.frame)
            .map_err(|_| DeviceError::Malformed)?;
        let len = self.transact()?;
        let taken_ns = now_ns();
        let data = self.answer_data(len)?;
        if data.len() < 2 {
            return Err(DeviceError::Malformed);
        }
        let counts = i16::from_be_bytes([data[0], data[1]]);
        Ok(Position { y_mm: f64::from(counts) * self.mm_per_count + self.offset_mm, raw: i32::from(counts), taken_ns })
    }

    fn write_valves(&mut self, lower_v: f64, upper_v: f64) -> Result<(), DeviceError> {
        let words = self.valve_words(lower_v, upper_v);
        self.next_transaction();
        self.request
            .generate_set_holdings_bulk(self.valve_start, &words, &mut self.frame)
            .map_err(|_| DeviceError::Malformed)?;
        let len = self.transact()?;
        let frame = &self.answer[..len];
        if frame[7] & 0x80 != 0 {
            return Err(DeviceError::Exception(frame[8]));
        }
        self.request.parse_ok(frame).map_err(|_| DeviceError::Malformed)
    }

    fn health(&self) -> Health {
        match (&self.stream, self.consecutive_timeouts) {
            (None, _) => Health::Down,
            _ if self.broken || self.consecutive_timeouts >= LOST_AFTER_TIMEOUTS => Health::Down,
            (Some(_), 0) => Health::Up,
            (Some(_), n) => Health::Degraded { consecutive_timeouts: n },
        }
    }

    fn describe(&self) -> &str {
        &self.description
    }
}
