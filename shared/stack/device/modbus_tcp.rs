//! The Modbus/TCP backend: analog I/O modules of the Advantech ADAM-6024 and WAGO 750 class,
//! one module (address and unit id) serving one or more fins.
//!
//! - positions: input registers (function 0x04), signed 16-bit counts;
//!   `y_mm = counts · position_mm_per_count + position_offset_mm`;
//! - valves: two adjacent holding registers per fin, written with write multiple (0x10);
//!   `register = round(volts · valve_counts_per_volt)`, clamped to `0..=65535`.
//!
//! **Requests.** The fins' registers are grouped, once at construction, into runs of adjacent
//! addresses ([`Span`]); each run is one request: all fins in one read and one write when
//! their registers are contiguous (the base map plus a stride of 1 for positions and 2 for
//! valves), one request per fin when they lie apart. A run never covers a register that no fin
//! maps: a gap written would overwrite an output that is not ours, and a gap read may be an
//! address the module does not implement (exception 0x02). A run is at most
//! [`MAX_READ_REGISTERS`] / [`MAX_WRITE_REGISTERS`] long (the protocol's limits), longer ones
//! are split. All requests of one call share one deadline, one time-out from its start.
//!
//! Frames are built and parsed by `rmodbus` into buffers allocated once; the socket is a
//! blocking `std::net::TcpStream` whose read and write time-outs bound every request (no async
//! runtime). Each request gets a new transaction id, and an answer with another id — the late
//! answer of a request that timed out — is skipped. A request that timed out with part of an
//! answer read, a closed connection or a socket error break the link ([`Health::Down`]); so do
//! [`LOST_AFTER_TIMEOUTS`](super::LOST_AFTER_TIMEOUTS) calls in a row that timed out.

use std::io::{ErrorKind, Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::time::Duration;

use rmodbus::client::ModbusRequest;
use rmodbus::{guess_response_frame_len, ModbusProto};

use super::{volts_to_register, Device, DeviceError, FinChannels, Health, Position};
use finstack_config::HardwareConfig;
use finstack_rt::now_ns;

/// The longest Modbus/TCP frame (MBAP header + 253-byte PDU).
pub const MAX_FRAME: usize = 260;
/// A TCP connect may take this long at least (the request time-out may be shorter).
pub const MIN_CONNECT_TIMEOUT: Duration = Duration::from_millis(200);
/// The most input registers one read (0x04) may ask for.
pub const MAX_READ_REGISTERS: u16 = 125;
/// The most holding registers one write multiple (0x10) may carry.
pub const MAX_WRITE_REGISTERS: u16 = 123;

/// Adjacent registers fetched or written in one request: `count` registers from `start`,
/// words `first..first + count` of the call's word buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Span {
    /// The first register address.
    pub start: u16,
    /// How many registers.
    pub count: u16,
    /// Index of the first one's word in the word buffer.
    pub first: usize,
}

/// The runs of adjacent addresses in `registers` (each address once), in address order, each
/// at most `max` long, and for every entry of `registers` the index of its word.
pub fn spans(registers: &[u16], max: u16) -> (Vec<Span>, Vec<usize>) {
    let mut sorted: Vec<u16> = registers.to_vec();
    sorted.sort_unstable();
    sorted.dedup();
    let mut out: Vec<Span> = Vec::new();
    for (i, &r) in sorted.iter().enumerate() {
        match out.last_mut() {
            Some(s) if u32::from(s.start) + u32::from(s.count) == u32::from(r) && s.count < max => s.count += 1,
            _ => out.push(Span { start: r, count: 1, first: i }),
        }
    }
    let index = registers.iter().map(|r| sorted.binary_search(r).expect("every register is in the list")).collect();
    (out, index)
}

/// A Modbus/TCP analog I/O module serving one or more fins.
#[derive(Debug)]
pub struct ModbusTcp {
    address: String,
    description: String,
    timeout: Duration,
    mm_per_count: f64,
    offset_mm: f64,
    counts_per_volt: f64,
    fins: usize,
    /// The read requests, and each fin's word in `read_words`.
    read_spans: Vec<Span>,
    position_word: Vec<usize>,
    read_words: Vec<i16>,
    /// When each read span's request left and its answer was complete.
    read_times: Vec<(u64, u64)>,
    /// The write requests, and each fin's lower and upper word in `write_words`.
    write_spans: Vec<Span>,
    valve_words: Vec<[usize; 2]>,
    write_words: Vec<u16>,
    stream: Option<TcpStream>,
    broken: bool,
    consecutive_timeouts: u32,
    request: ModbusRequest,
    frame: Vec<u8>,
    answer: [u8; MAX_FRAME],
}

impl ModbusTcp {
    /// The module at `address`, unit `unit_id`, serving `fins` (their channels, validated: no
    /// register of one fin is another's), with the scaling and time-out of `[hardware]`; not
    /// yet connected.
    pub fn new(h: &HardwareConfig, address: &str, unit_id: u8, fins: &[FinChannels]) -> Self {
        let positions: Vec<u16> = fins.iter().map(|f| f.position_register).collect();
        let valves: Vec<u16> = fins.iter().flat_map(|f| f.valve_registers).collect();
        let (read_spans, position_word) = spans(&positions, MAX_READ_REGISTERS);
        let (write_spans, valve_index) = spans(&valves, MAX_WRITE_REGISTERS);
        let valve_words = valve_index.chunks_exact(2).map(|w| [w[0], w[1]]).collect();
        let read_count = read_spans.iter().map(|s| usize::from(s.count)).sum();
        let write_count = write_spans.iter().map(|s| usize::from(s.count)).sum();
        Self {
            address: address.to_string(),
            description: format!("{} {address} unit {unit_id}", h.backend.word()),
            timeout: Duration::from_millis(h.timeout_ms),
            mm_per_count: h.position_mm_per_count,
            offset_mm: h.position_offset_mm,
            counts_per_volt: h.valve_counts_per_volt,
            fins: fins.len(),
            read_times: vec![(0, 0); read_spans.len()],
            read_spans,
            position_word,
            read_words: vec![0; read_count],
            write_spans,
            valve_words,
            write_words: vec![0; write_count],
            stream: None,
            broken: false,
            consecutive_timeouts: 0,
            request: ModbusRequest::new(unit_id, ModbusProto::TcpUdp),
            frame: Vec::with_capacity(MAX_FRAME),
            answer: [0; MAX_FRAME],
        }
    }

    /// The read requests one [`Device::read_positions`] makes.
    pub fn read_spans(&self) -> &[Span] {
        &self.read_spans
    }

    /// The write requests one [`Device::write_valves`] makes.
    pub fn write_spans(&self) -> &[Span] {
        &self.write_spans
    }

    /// Fills the write buffer for `volts` (one `[lower_v, upper_v]` per fin) and returns it:
    /// the registers of the write spans, in address order.
    pub fn valve_words(&mut self, volts: &[[f64; 2]]) -> &[u16] {
        for (fin, [lower_v, upper_v]) in volts.iter().enumerate().take(self.fins) {
            let [lower, upper] = self.valve_words[fin];
            self.write_words[lower] = volts_to_register(*lower_v, self.counts_per_volt);
            self.write_words[upper] = volts_to_register(*upper_v, self.counts_per_volt);
        }
        &self.write_words
    }

    fn next_transaction(&mut self) {
        self.request.tr_id = self.request.tr_id.wrapping_add(1);
    }

    /// The deadline of a call that starts now: one time-out from now.
    fn deadline(&self) -> u64 {
        now_ns() + self.timeout.as_nanos() as u64
    }

    /// Counts the outcome of one call (all its requests) towards the link's health.
    fn account<T>(&mut self, result: Result<T, DeviceError>) -> Result<T, DeviceError> {
        match &result {
            Ok(_) => self.consecutive_timeouts = 0,
            Err(DeviceError::Timeout) => self.consecutive_timeouts += 1,
            Err(DeviceError::Exception(_) | DeviceError::NotConnected) => {}
            Err(_) => self.broken = true,
        }
        result
    }

    fn read_all(&mut self, deadline_ns: u64) -> Result<(), DeviceError> {
        for i in 0..self.read_spans.len() {
            let span = self.read_spans[i];
            self.next_transaction();
            self.request
                .generate_get_inputs(span.start, span.count, &mut self.frame)
                .map_err(|_| DeviceError::Malformed)?;
            let sent = now_ns();
            let len = self.exchange(deadline_ns)?;
            let answered = now_ns();
            let n = usize::from(span.count);
            let data = self.answer_data(len)?;
            if data.len() < 2 * n {
                return Err(DeviceError::Malformed);
            }
            let mut words = [0i16; MAX_READ_REGISTERS as usize];
            for (w, b) in words.iter_mut().zip(data.chunks_exact(2)).take(n) {
                *w = i16::from_be_bytes([b[0], b[1]]);
            }
            self.read_words[span.first..span.first + n].copy_from_slice(&words[..n]);
            self.read_times[i] = (sent, answered);
        }
        Ok(())
    }

    fn write_all(&mut self, deadline_ns: u64) -> Result<(), DeviceError> {
        for i in 0..self.write_spans.len() {
            let span = self.write_spans[i];
            self.next_transaction();
            let words = &self.write_words[span.first..span.first + usize::from(span.count)];
            self.request
                .generate_set_holdings_bulk(span.start, words, &mut self.frame)
                .map_err(|_| DeviceError::Malformed)?;
            let len = self.exchange(deadline_ns)?;
            let frame = &self.answer[..len];
            if frame[7] & 0x80 != 0 {
                return Err(DeviceError::Exception(frame[8]));
            }
            self.request.parse_ok(frame).map_err(|_| DeviceError::Malformed)?;
        }
        Ok(())
    }

    /// Sends the built frame and reads the answer with the same transaction id, all before
    /// `deadline_ns`. Returns the answer's length.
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

    fn fins(&self) -> usize {
        self.fins
    }

    fn read_positions(&mut self, out: &mut [Position]) -> Result<(), DeviceError> {
        let deadline = self.deadline();
        let result = self.read_all(deadline);
        self.account(result)?;
        for (fin, p) in out.iter_mut().enumerate().take(self.fins) {
            let word = self.position_word[fin];
            let span = self.read_spans.iter().rposition(|s| s.first <= word).expect("every word is in a span");
            let (sent_ns, answered_ns) = self.read_times[span];
            let counts = self.read_words[word];
            *p = Position {
                y_mm: f64::from(counts) * self.mm_per_count + self.offset_mm,
                raw: i32::from(counts),
                sent_ns,
                answered_ns,
            };
        }
        Ok(())
    }

    fn write_valves(&mut self, volts: &[[f64; 2]]) -> Result<(), DeviceError> {
        self.valve_words(volts);
        let deadline = self.deadline();
        let result = self.write_all(deadline);
        self.account(result)
    }

    fn health(&self) -> Health {
        Health::of_link(self.stream.is_some(), self.broken, self.consecutive_timeouts)
    }

    fn describe(&self) -> &str {
        &self.description
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adjacent_registers_make_one_request_and_gaps_split_them() {
        // Twelve fins on a stride of 2 from register 0: one write of 24 registers.
        let valves: Vec<u16> = (0..24).collect();
        let (s, index) = spans(&valves, MAX_WRITE_REGISTERS);
        assert_eq!(s, vec![Span { start: 0, count: 24, first: 0 }]);
        assert_eq!(index, (0..24).collect::<Vec<usize>>());
        // Two fins apart, the second's channels in reverse order: one request each, no gap.
        let (s, index) = spans(&[0, 1, 17, 16], MAX_WRITE_REGISTERS);
        assert_eq!(s, vec![Span { start: 0, count: 2, first: 0 }, Span { start: 16, count: 2, first: 2 }]);
        assert_eq!(index, vec![0, 1, 3, 2]);
        // A run longer than the protocol allows is split.
        let many: Vec<u16> = (0..130).collect();
        let (s, _) = spans(&many, MAX_READ_REGISTERS);
        assert_eq!(s, vec![Span { start: 0, count: 125, first: 0 }, Span { start: 125, count: 5, first: 125 }]);
        // The top of the address space does not wrap.
        let (s, _) = spans(&[65535, 0], MAX_READ_REGISTERS);
        assert_eq!(s.len(), 2);
    }
}
