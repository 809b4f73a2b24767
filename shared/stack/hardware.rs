// Long file: one RT loop, the hardware driver's, with its phasing, outage and guard rules, which must be read as one.
//! `fin-hw`: the hardware driver — the plant emulator's place taken by a real device
//! ([`crate::device`]) behind the same two topics, for every fin the device serves
//! (one `fin-hw` per device: [`finstack_config::HardwareConfig::devices`]).
//!
//! - **Writes**: on the valve samples of a wake-up it writes, in one call for the device's
//!   fins, what each fin's valve driver applied (each fin's newest; a fin without a new sample
//!   keeps its channels). A pair outside `[0, valve.max_v]` or not finite never reaches the
//!   device: that fin's channels get 0 V instead, counted by reason. When a fin's valve driver
//!   falls silent for [`VALVE_SILENT_PERIODS`] periods the driver writes 0 V to it once. The
//!   loop waits on the last fin's valve event: the valve driver publishes its fins in order.
//! - **Reads**: on its own absolute-time clock, one read call per period for every fin,
//!   released `timeout_ms` + [`HARDWARE_WAKE_MARGIN_NS`] before each controller release (the
//!   read lead; the phase is taken from the valve samples' release times), so that even a read
//!   that needs its whole time-out has its states there for the release. Each completed read
//!   publishes one [`StateSample`] per fin with `z_mm = NaN`, `[hardware] source_id`, and
//!   `sample_time_ns` = when the **request left** (the device sampled its input after that, so
//!   the controller's `state_age` never understates the measurement's age); a read that timed
//!   out publishes nothing (the controllers then hold). A write that is still going on when a
//!   read is due delays that read (counted as `reads_delayed_by_write`); a read answered after
//!   its release is counted as `late_reads` (its release used the previous state). Once the
//!   valve samples of the release before a read are written, the loop sleeps to the read with
//!   an absolute-time `clock_nanosleep`: the listener's time-out is kernel-tick coarse.
//! - **Faults**: a link the device backend reports [`Health::Down`] (a closed connection, a
//!   socket error, time-outs in a row) is handed to the reconnect thread — SCHED_OTHER, off the
//!   real-time path — which reconnects with bounded exponential back-off, writes 0 V to every
//!   fin's channels first, and hands the link back; each outage is logged with its cause and
//!   length. SIGUSR1 "unplugs" the device (the link is dropped and not reconnected) until
//!   SIGUSR2: the fault plan's `unplug:hardware/<fin>@S` / `replug:hardware/<fin>@S`, which
//!   act on the device of that fin and so on every fin it serves.
//!
//! The loop allocates nothing, takes no lock and formats nothing: the link travels between the
//! loop and the reconnect thread through two one-slot channels, used with `try_send` /
//! `try_recv` only (the reconnect thread sleeps between looks, so the loop never wakes a
//! waiter), the fins' buffers are allocated in [`HardwareDriver::new`], and every call's round
//! trip goes into the preallocated `device_read` or `device_write` histogram.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TryRecvError};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::device::{check_channels, Device, DeviceError, Health, Position, ValueRejected};
use crate::origin::{Origins, Sender};
use finstack_config::{Config, HARDWARE_WAKE_MARGIN_NS};
use finstack_data::summary::{DeviceOutage, HardwareCounters};
use finstack_rt::latency::{LatencyFigures, LatencyHistogram};
use finstack_rt::{now_ns, termination_requested, RtReport};
use finstack_wire::ipc::{Ipc, IpcError, TopicPublisher, TopicSubscriber};
use finstack_wire::samples::{valve_flags, StateSample, ValveSample};

/// Valve samples the driver's subscriber holds unread.
pub const VALVE_BUFFER: usize = 64;
/// Without a valve sample for this many periods the driver writes 0 V (once).
pub const VALVE_SILENT_PERIODS: u64 = 3;
/// The reconnect thread's first back-off; it doubles after every failed attempt …
pub const RECONNECT_BACKOFF_MIN: Duration = Duration::from_millis(50);
/// … up to this.
pub const RECONNECT_BACKOFF_MAX: Duration = Duration::from_secs(1);
/// How often the reconnect thread looks for a link to mend (it never blocks on the loop).
pub const RECONNECT_POLL: Duration = Duration::from_millis(10);
/// Outages kept with their times; more are only counted.
pub const OUTAGE_LOG_CAPACITY: usize = 256;
/// A valve sample whose release lies this far off the read clock's phase re-phases it, ns.
pub const REPHASE_TOLERANCE_NS: u64 = 50_000;

static UNPLUGGED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_unplug(_sig: libc::c_int) {
    UNPLUGGED.store(true, Ordering::SeqCst);
}

extern "C" fn on_replug(_sig: libc::c_int) {
    UNPLUGGED.store(false, Ordering::SeqCst);
}

/// Installs the fault plan's handlers: SIGUSR1 unplugs the device, SIGUSR2 plugs it back in.
pub fn install_unplug_handlers() {
    for (sig, handler) in [(libc::SIGUSR1, on_unplug as extern "C" fn(libc::c_int)), (libc::SIGUSR2, on_replug)] {
        // Stays libc, as rt's termination handler. SAFETY: the handlers only store to an atomic,
        // which is async-signal-safe.
        unsafe {
            let mut action: libc::sigaction = std::mem::zeroed();
            action.sa_sigaction = handler as *const () as usize;
            libc::sigemptyset(&mut action.sa_mask);
            action.sa_flags = 0;
            libc::sigaction(sig, &action, std::ptr::null_mut());
        }
    }
}

/// Whether the device is unplugged by the fault plan (SIGUSR1 until SIGUSR2).
pub fn unplugged() -> bool {
    UNPLUGGED.load(Ordering::Relaxed)
}

/// Requests [`bring_up`] tries before a time-out counts as no answer (a device's first answer
/// after a connect may be slow).
pub const BRING_UP_TRIES: u32 = 3;

/// Brings a device up before the loop: connect, 0 V to both channels, one read (each request
/// tried [`BRING_UP_TRIES`] times when it times out). The error names what failed; the caller
/// names the device.
pub fn bring_up(device: &mut dyn Device) -> Result<Vec<Position>, DeviceError> {
    device.connect()?;
    let zeros = vec![[0.0; 2]; device.fins()];
    retry_timeouts(|| device.write_valves(&zeros))?;
    let mut positions = vec![Position::default(); device.fins()];
    retry_timeouts(|| device.read_positions(&mut positions))?;
    Ok(positions)
}

fn retry_timeouts<T>(mut request: impl FnMut() -> Result<T, DeviceError>) -> Result<T, DeviceError> {
    let mut tries = 1;
    loop {
        match request() {
            Err(DeviceError::Timeout) if tries < BRING_UP_TRIES => tries += 1,
            other => return other,
        }
    }
}

/// One loss of the link, as the loop logs it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Outage {
    lost_ns: u64,
    restored_ns: Option<u64>,
    cause: OutageCause,
}

/// Why an outage began.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutageCause {
    /// The fault plan unplugged the device.
    Unplugged,
    /// A request failed and the link was down.
    Request(DeviceError),
}

impl std::fmt::Display for OutageCause {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            OutageCause::Unplugged => write!(f, "unplugged (fault plan)"),
            OutageCause::Request(e) => write!(f, "{e}"),
        }
    }
}

/// What `fin-hw` writes to `hardware.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HardwareReport {
    /// Scheduling obtained.
    pub rt: RtReport,
    /// The device: backend, address, unit.
    pub device: String,
    /// The fins it served, in the device's order.
    #[serde(default)]
    pub fins: Vec<u32>,
    /// `source_id` stamped on the states.
    pub source_id: u32,
    /// Read lead before each release, ns (`timeout_ms` + the wake-up margin).
    pub read_lead_ns: u64,
    /// Counters.
    pub counters: HardwareCounters,
    /// `device_read` and `device_write`: the round trip of every completed read call and
    /// write call (all the device's fins), ns.
    pub latency_ns: std::collections::BTreeMap<String, LatencyFigures>,
    /// Every loss of the link, in order (at most [`OUTAGE_LOG_CAPACITY`]).
    pub outages: Vec<DeviceOutage>,
    /// Whether 0 V was written to both channels when the driver stopped.
    pub zeroed_on_exit: bool,
    /// Allocator activity in the loop (`None` when `RtAllocator` is not installed).
    pub loop_allocations: Option<finstack_rt::alloc::RtAllocStats>,
}

impl HardwareReport {
    /// The summary's view of this device.
    pub fn into_device(self) -> finstack_data::summary::HardwareDevice {
        finstack_data::summary::HardwareDevice {
            device: self.device,
            fins: self.fins,
            source_id: self.source_id,
            read_lead_ns: self.read_lead_ns,
            counters: self.counters,
            outages: self.outages,
            zeroed_on_exit: self.zeroed_on_exit,
            loop_allocations: self.loop_allocations,
        }
    }
}

/// Runs one iceoryx2 call and adds the system-allocator calls and frees it made on this thread
/// to the counters: iceoryx2 0.10 connects a peer that joined since the last call inside that
/// call (the controller and the logger subscribe after the driver started), which is where the
/// loop's only allocations are.
fn in_ipc<R>(counters: &mut HardwareCounters, call: impl FnOnce() -> R) -> R {
    let (a, f) = (finstack_rt::alloc::rt_system_allocations(), finstack_rt::alloc::rt_system_frees());
    let result = call();
    counters.ipc_allocations += finstack_rt::alloc::rt_system_allocations() - a;
    counters.ipc_frees += finstack_rt::alloc::rt_system_frees() - f;
    result
}

/// What the loop and the reconnect thread share: atomics only.
#[derive(Debug, Default)]
struct Shared {
    stop: AtomicBool,
    attempts: AtomicU64,
}

/// The reconnect thread: takes a broken link, reconnects it with bounded exponential back-off
/// (not while unplugged), writes 0 V to both channels first, and hands it back.
fn reconnect_thread(from_loop: Receiver<Box<dyn Device>>, to_loop: SyncSender<Box<dyn Device>>, shared: Arc<Shared>) {
    // It inherited the loop's SCHED_FIFO: a blocking connect must never compete with the loop.
    finstack_rt::become_normal_thread();
    while !shared.stop.load(Ordering::Relaxed) {
        let mut device = match from_loop.try_recv() {
            Ok(d) => d,
            Err(TryRecvError::Empty) => {
                std::thread::sleep(RECONNECT_POLL);
                continue;
            }
            Err(TryRecvError::Disconnected) => return,
        };
        device.disconnect();
        let mut backoff = RECONNECT_BACKOFF_MIN;
        loop {
            if shared.stop.load(Ordering::Relaxed) {
                return;
            }
            if unplugged() {
                std::thread::sleep(RECONNECT_POLL);
                continue;
            }
            shared.attempts.fetch_add(1, Ordering::Relaxed);
            let zeros = vec![[0.0; 2]; device.fins()];
            let mended = device.connect().and_then(|()| device.write_valves(&zeros));
            if mended.is_ok() {
                break;
            }
            device.disconnect();
            std::thread::sleep(backoff);
            backoff = (backoff * 2).min(RECONNECT_BACKOFF_MAX);
        }
        // The loop sent its only link: the slot back is free.
        if to_loop.try_send(device).is_err() {
            return;
        }
    }
}

/// One fin the driver serves: its two topics and what the loop knows of its valve driver.
struct FinLink {
    id: u32,
    valve: TopicSubscriber<ValveSample>,
    /// Who may drive this fin's channels: its valve driver only.
    valve_drivers: Origins,
    state: TopicPublisher<StateSample>,
    seq: u64,
    /// When its newest valve sample arrived, and whether the silence vent was written since.
    last_valve_ns: Option<u64>,
    silence_vented: bool,
}

/// The hardware driver: one device and the fins it serves.
pub struct HardwareDriver {
    device: Option<Box<dyn Device>>,
    description: String,
    to_mend: SyncSender<Box<dyn Device>>,
    mended: Receiver<Box<dyn Device>>,
    shared: Arc<Shared>,
    helper: Option<JoinHandle<()>>,
    /// The fins, in the device's order; the loop waits on the last one's valve event.
    fins: Vec<FinLink>,
    source_id: u32,
    max_v: f64,
    period_ns: u64,
    lead_ns: u64,
    silent_ns: u64,
    next_read_ns: u64,
    read_index: u64,
    first_read_ns: Option<u64>,
    /// Each fin's channels as the next write sends them, and as last written successfully.
    volts: Vec<[f64; 2]>,
    written: Vec<[f64; 2]>,
    positions: Vec<Position>,
    /// When the last write call ended (for reads it delayed).
    write_ended_ns: u64,
    /// The newest controller release whose valve samples were taken.
    last_release_ns: u64,
    device_read: LatencyHistogram,
    device_write: LatencyHistogram,
    outages: Vec<Outage>,
    counters: HardwareCounters,
}

impl std::fmt::Debug for HardwareDriver {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("HardwareDriver").field("device", &self.description).field("counters", &self.counters).finish()
    }
}

impl HardwareDriver {
    /// Opens the ports of `fins` (the device's fins, in its order: fin `fins[i]` is the
    /// device's fin `i`) on `ipc` around a device that is up ([`bring_up`]), and starts the
    /// reconnect thread.
    pub fn new(cfg: &Config, ipc: &Ipc, device: Box<dyn Device>, fins: &[u32]) -> Result<Self, IpcError> {
        assert_eq!(fins.len(), device.fins(), "one fin id per fin of the device");
        let period_ns = cfg.loop_.period_ns();
        let (to_mend, from_loop) = sync_channel(1);
        let (to_loop, mended) = sync_channel(1);
        let shared = Arc::new(Shared::default());
        let thread_shared = Arc::clone(&shared);
        let helper = std::thread::Builder::new()
            .name("fin-hw-reconnect".into())
            .spawn(move || reconnect_thread(from_loop, to_loop, thread_shared))
            .expect("spawning the reconnect thread");
        let last = fins.len() - 1;
        let links = fins
            .iter()
            .enumerate()
            .map(|(i, &id)| {
                // The valve driver publishes its fins in order: the last fin's event means the
                // wake-up's samples are all there.
                let valve = if i == last {
                    ipc.subscriber_at::<ValveSample>(id, VALVE_BUFFER)?
                } else {
                    ipc.quiet_subscriber_at::<ValveSample>(id, VALVE_BUFFER)?
                };
                // The valve driver starts first: it is identified now, before the loop.
                let mut valve_drivers = Origins::new(id, Sender::of::<ValveSample>(&cfg.controller));
                valve_drivers.prime(&valve);
                Ok(FinLink {
                    id,
                    valve,
                    valve_drivers,
                    state: ipc.publisher_at::<StateSample>(id)?,
                    seq: 0,
                    last_valve_ns: None,
                    silence_vented: true,
                })
            })
            .collect::<Result<Vec<_>, IpcError>>()?;
        let n = fins.len();
        Ok(Self {
            description: device.describe().to_string(),
            device: Some(device),
            to_mend,
            mended,
            shared,
            helper: Some(helper),
            fins: links,
            source_id: cfg.hardware.source_id,
            max_v: cfg.valve.max_v,
            period_ns,
            lead_ns: cfg.hardware.timeout_ns() + HARDWARE_WAKE_MARGIN_NS,
            silent_ns: VALVE_SILENT_PERIODS * period_ns,
            next_read_ns: now_ns() + period_ns,
            read_index: 0,
            first_read_ns: None,
            volts: vec![[0.0; 2]; n],
            written: vec![[0.0; 2]; n],
            positions: vec![Position::default(); n],
            write_ended_ns: 0,
            last_release_ns: 0,
            device_read: LatencyHistogram::new(),
            device_write: LatencyHistogram::new(),
            outages: Vec::with_capacity(OUTAGE_LOG_CAPACITY),
            counters: HardwareCounters::default(),
        })
    }

    /// The fins it serves, in the device's order.
    pub fn fin_ids(&self) -> Vec<u32> {
        self.fins.iter().map(|f| f.id).collect()
    }

    /// Runs until SIGINT/SIGTERM, then writes 0 V (when the link is up) and stops the reconnect
    /// thread.
    pub fn run(&mut self) -> Result<(), IpcError> {
        while !termination_requested() {
            self.step()?;
        }
        Ok(())
    }

    /// One pass of the loop: take a mended link back, wait for the valve samples or the next
    /// read release, write, read.
    pub fn step(&mut self) -> Result<(), IpcError> {
        self.take_mended();
        if unplugged() && self.device.is_some() {
            self.lose(OutageCause::Unplugged);
        }
        let now = now_ns();
        if now < self.next_read_ns {
            // The read's release X is next_read + lead; the valve samples of the release before
            // it (X − period) come before the read, those of X after it. Once the earlier ones
            // are written nothing is due before the read: sleep to it on the absolute clock.
            // Otherwise wait for them — an event wakes the listener at once, but its time-out is
            // a socket receive time-out, rounded up to the kernel's tick (4 ms at HZ=250): a
            // read released by it started up to ~6.5 ms late (measured), after its release.
            let previous_release = (self.next_read_ns + self.lead_ns).saturating_sub(self.period_ns);
            if self.last_release_ns >= previous_release {
                finstack_rt::sleep_until_ns(self.next_read_ns);
            } else {
                let last = self.fins.len() - 1;
                self.fins[last].valve.wait(Duration::from_nanos(self.next_read_ns - now))?;
            }
        }
        self.take_valves()?;
        let now = now_ns();
        if now >= self.next_read_ns {
            self.read_and_publish();
            self.schedule_next_read(now_ns());
        }
        Ok(())
    }

    /// Each fin's newest pending valve sample is written (one write call for the device's
    /// fins); the read clock follows the controller's releases; a silent valve driver's fin
    /// gets 0 V. The one place the driver drains `fin/<id>/valve`.
    fn take_valves(&mut self) -> Result<(), IpcError> {
        let mut changed = false;
        let mut release = None;
        for i in 0..self.fins.len() {
            let mut newest = None;
            let mut foreign = 0;
            let FinLink { valve, valve_drivers, .. } = &mut self.fins[i];
            let n = in_ipc(&mut self.counters, || {
                valve.drain_with_origin(|origin, v| {
                    if valve_drivers.admits(origin, valve) {
                        newest = Some(v);
                    } else {
                        foreign += 1;
                    }
                })
            })?;
            self.counters.valve_samples += n as u64;
            self.counters.foreign_publisher += foreign;
            let now = now_ns();
            let fin = &mut self.fins[i];
            match newest {
                Some(v) => {
                    fin.last_valve_ns = Some(now);
                    fin.silence_vented = false;
                    if v.flags & valve_flags::FROM_COMMAND != 0 && release.is_none() {
                        // A release time from beyond the next period is no release to phase to.
                        if v.release_ns <= now.saturating_add(self.period_ns) {
                            release = Some(v.release_ns);
                        } else {
                            self.counters.invalid_release += 1;
                        }
                    }
                    self.volts[i] = match check_channels(v.lower_v, v.upper_v, self.max_v) {
                        Ok(()) => [v.lower_v, v.upper_v],
                        Err(ValueRejected::NonFinite) => {
                            self.counters.rejected_non_finite += 1;
                            [0.0, 0.0]
                        }
                        Err(ValueRejected::OutOfRange) => {
                            self.counters.rejected_out_of_range += 1;
                            [0.0, 0.0]
                        }
                    };
                    if self.device.is_none() {
                        self.counters.writes_while_down += 1;
                    } else {
                        changed = true;
                    }
                }
                None => {
                    let silent = fin.last_valve_ns.is_some_and(|t| now.saturating_sub(t) > self.silent_ns);
                    if silent && !fin.silence_vented && self.device.is_some() {
                        self.counters.silent_valve_vents += 1;
                        fin.silence_vented = true;
                        self.volts[i] = [0.0, 0.0];
                        changed = true;
                    }
                }
            }
        }
        if let Some(r) = release {
            self.follow_release(r, now_ns());
            self.last_release_ns = self.last_release_ns.max(r);
        }
        if changed {
            self.write();
        }
        Ok(())
    }

    /// Re-phases the read clock so that reads complete before each release: the next read is
    /// at a release (`release_ns` + m·period) less the lead.
    fn follow_release(&mut self, release_ns: u64, now: u64) {
        let p = self.period_ns;
        // The lead is below one period (`HardwareConfig::check_fits_loop`).
        let want = (release_ns % p + p - self.lead_ns) % p;
        let have = self.next_read_ns % p;
        if want.abs_diff(have).min(p - want.abs_diff(have)) <= REPHASE_TOLERANCE_NS {
            return;
        }
        let mut next = self.next_read_ns - have + want;
        while next <= now {
            next += p;
        }
        while next > now + p {
            next -= p;
        }
        self.next_read_ns = next;
        self.counters.rephased += 1;
    }

    fn schedule_next_read(&mut self, now: u64) {
        self.next_read_ns += self.period_ns;
        self.read_index += 1;
        while self.next_read_ns <= now {
            self.next_read_ns += self.period_ns;
            self.read_index += 1;
            self.counters.skipped_reads += 1;
        }
    }

    /// Writes `volts` (every fin's channels) in one call.
    fn write(&mut self) {
        let Some(device) = self.device.as_mut() else { return };
        self.counters.writes += 1;
        let t = now_ns();
        let result = device.write_valves(&self.volts);
        let end = now_ns();
        self.write_ended_ns = end;
        match result {
            Ok(()) => {
                self.device_write.record(end - t);
                self.written.copy_from_slice(&self.volts);
            }
            Err(e) => {
                if e == DeviceError::Timeout {
                    self.counters.timed_out_writes += 1;
                } else {
                    self.counters.failed_writes += 1;
                }
                if device.health() == Health::Down {
                    self.lose(OutageCause::Request(e));
                }
            }
        }
    }

    /// The read of the release at `next_read_ns + lead_ns`: one call for every fin, one state
    /// per fin stamped when the request left.
    fn read_and_publish(&mut self) {
        let Some(device) = self.device.as_mut() else {
            self.counters.reads_while_down += 1;
            return;
        };
        self.counters.reads += 1;
        let scheduled = self.next_read_ns;
        let release = scheduled + self.lead_ns;
        if self.write_ended_ns > scheduled + HARDWARE_WAKE_MARGIN_NS {
            // A write that was still going on when this read was due pushed it back.
            self.counters.reads_delayed_by_write += 1;
        }
        match device.read_positions(&mut self.positions) {
            Ok(()) => {
                // One request for the device's fins when their registers are contiguous: the
                // call's round trip is the slowest span's.
                let sent = self.positions.iter().map(|p| p.sent_ns).min().unwrap_or(0);
                let answered = self.positions.iter().map(|p| p.answered_ns).max().unwrap_or(0);
                self.device_read.record(answered.saturating_sub(sent));
                if answered > release {
                    self.counters.late_reads += 1;
                }
                let first = *self.first_read_ns.get_or_insert(sent);
                for (i, p) in self.positions.iter().enumerate() {
                    let fin = &mut self.fins[i];
                    let sample = StateSample {
                        seq: fin.seq,
                        k: self.read_index,
                        sample_time_ns: p.sent_ns,
                        t_s: p.sent_ns.saturating_sub(first) as f64 / 1e9,
                        y_mm: p.y_mm,
                        z_mm: f64::NAN,
                        u_eff_v: self.written[i][0] - self.written[i][1],
                        source_id: self.source_id,
                        flags: 0,
                    };
                    fin.seq += 1;
                    let state = &fin.state;
                    let sent = in_ipc(&mut self.counters, || state.publish(sample));
                    match sent {
                        Ok(_) => self.counters.states += 1,
                        Err(_) => self.counters.publish_errors += 1,
                    }
                }
            }
            Err(e) => {
                if e == DeviceError::Timeout {
                    self.counters.timed_out_reads += 1;
                } else {
                    self.counters.failed_reads += 1;
                }
                if device.health() == Health::Down {
                    self.lose(OutageCause::Request(e));
                }
            }
        }
    }

    /// The link is down: log the outage and hand the device to the reconnect thread.
    fn lose(&mut self, cause: OutageCause) {
        let Some(device) = self.device.take() else { return };
        self.counters.outages += 1;
        if self.outages.len() < self.outages.capacity() {
            self.outages.push(Outage { lost_ns: now_ns(), restored_ns: None, cause });
        }
        // The slot is free: the loop holds the only link. Were the thread gone, the device would
        // come back here and be dropped; it never is before `finish`.
        let _ = self.to_mend.try_send(device);
    }

    fn take_mended(&mut self) {
        if self.device.is_some() {
            return;
        }
        if let Ok(device) = self.mended.try_recv() {
            self.device = Some(device);
            self.counters.reconnects += 1;
            let now = now_ns();
            if let Some(o) = self.outages.last_mut().filter(|o| o.restored_ns.is_none()) {
                o.restored_ns = Some(now);
            }
            // 0 V is what the mended link carries: the next valve samples are written as usual.
            self.written.fill([0.0, 0.0]);
            self.volts.fill([0.0, 0.0]);
        }
    }

    /// After the loop: 0 V to every fin's channels when the link is up, the reconnect thread
    /// stopped. Returns whether 0 V was written.
    pub fn finish(&mut self) -> bool {
        self.shared.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.helper.take() {
            let _ = h.join();
        }
        self.take_mended();
        match self.device.as_mut() {
            Some(d) if d.health() != Health::Down => d.write_valves(&vec![[0.0; 2]; d.fins()]).is_ok(),
            _ => false,
        }
    }

    /// The histograms: `device_read` (one per completed read call, all the device's fins) and
    /// `device_write` (one per completed write call).
    pub fn histograms(&self) -> [(&'static str, LatencyHistogram); 2] {
        [("device_read", self.device_read.clone()), ("device_write", self.device_write.clone())]
    }

    /// The counters so far.
    pub fn counters(&self) -> HardwareCounters {
        HardwareCounters { reconnect_attempts: self.shared.attempts.load(Ordering::Relaxed), ..self.counters }
    }

    /// The report of the run so far.
    pub fn report(
        &self,
        rt: RtReport,
        zeroed_on_exit: bool,
        loop_allocations: Option<finstack_rt::alloc::RtAllocStats>,
    ) -> HardwareReport {
        let latency_ns = self.histograms().iter().map(|(name, h)| (name.to_string(), h.figures())).collect();
        HardwareReport {
            rt,
            device: self.description.clone(),
            fins: self.fin_ids(),
            source_id: self.source_id,
            read_lead_ns: self.lead_ns,
            counters: self.counters(),
            latency_ns,
            outages: self
                .outages
                .iter()
                .map(|o| DeviceOutage {
                    lost_ns: o.lost_ns,
                    restored_ns: o.restored_ns,
                    outage_ms: o.restored_ns.map(|r| r.saturating_sub(o.lost_ns) as f64 / 1e6),
                    cause: o.cause.to_string(),
                    device: self.description.clone(),
                    fins: self.fin_ids(),
                })
                .collect(),
            zeroed_on_exit,
            loop_allocations,
        }
    }
}
