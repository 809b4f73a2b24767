//! Whose was each miss: the stack's, or the platform's. A miss is the platform's when a
//! sentinel ([`finstack_stack::sentinel`]) — a timer loop above every stack process on the
//! same core — was itself held off for at least as long as the stack overran, at a moment
//! inside the miss: then nothing of the stack's could have run on that core either. Every
//! other miss is the stack's own, including those on a core no sentinel watched.
//!
//! ```
//! use finstack_data::attribution::{attribute, Cause, CoreStalls};
//! use finstack_rt::latency::Outlier;
//! use finstack_wire::samples::StallSample;
//! // A 14 ms response at a 10 ms deadline: overran by 4 ms.
//! let miss = Outlier { k: 7, release_ns: 1_000_000_000, value_ns: 14_000_000 };
//! let stall = StallSample { seq: 0, release_ns: 1_002_000_000, late_ns: 11_000_000, core: 1, source_id: 1 };
//! let stalls = CoreStalls::from_samples([stall]);
//! assert_eq!(attribute(&miss, 10_000_000, &[1], &stalls).cause, Cause::Platform);
//! // The same miss on core 0, which did not stall: the stack's.
//! assert_eq!(attribute(&miss, 10_000_000, &[0], &stalls).cause, Cause::Stack);
//! ```

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use finstack_rt::latency::Outlier;
use finstack_wire::samples::StallSample;

/// Whose a miss was.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Cause {
    /// Its core stalled for at least the overrun, as a higher-priority timer saw.
    Platform,
    /// No such stall: the stack's own.
    #[default]
    Stack,
}

impl Cause {
    /// `platform` or `stack`.
    pub fn name(self) -> &'static str {
        match self {
            Cause::Platform => "platform",
            Cause::Stack => "stack",
        }
    }
}

/// One miss (or skip), with its cause and the evidence.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct MissEvent {
    /// Cycle index.
    pub k: u64,
    /// Release time, CLOCK_MONOTONIC ns.
    pub release_ns: u64,
    /// The measured value (response, actuation or cycle length), ns.
    pub value_ns: u64,
    /// Whose it was.
    #[serde(default)]
    pub cause: Cause,
    /// The longest sentinel stall on the miss's cores that overlaps the miss, ns (0: none).
    #[serde(default)]
    pub core_stall_ns: u64,
    /// The core of that stall, or the late process's core when none.
    #[serde(default)]
    pub core: Option<u32>,
}

impl MissEvent {
    /// The overrun beyond `limit_ns` (the deadline, or the period for a skip).
    pub fn overrun_ns(&self, limit_ns: u64) -> u64 {
        self.value_ns.saturating_sub(limit_ns)
    }
}

/// Misses by cause; `platform + stack` is the number of misses attributed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ByCause {
    /// The platform's.
    pub platform: u64,
    /// The stack's own.
    pub stack: u64,
}

impl ByCause {
    /// Counts `events`.
    pub fn of(events: &[MissEvent]) -> Self {
        let mut b = Self::default();
        for e in events {
            b.add(e.cause, 1);
        }
        b
    }

    /// Adds `n` misses of `cause`.
    pub fn add(&mut self, cause: Cause, n: u64) {
        match cause {
            Cause::Platform => self.platform += n,
            Cause::Stack => self.stack += n,
        }
    }

    /// The sum of both.
    pub fn total(&self) -> u64 {
        self.platform + self.stack
    }

    /// Adds another count.
    pub fn merge(&mut self, other: &ByCause) {
        self.platform += other.platform;
        self.stack += other.stack;
    }
}

/// The sentinels' stalls, by core, in time order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CoreStalls {
    by_core: BTreeMap<u32, Vec<StallSample>>,
}

impl CoreStalls {
    /// Sorts `stalls` by core and time; a stall given twice (a report and a recording) counts
    /// once.
    pub fn from_samples(stalls: impl IntoIterator<Item = StallSample>) -> Self {
        let mut by_core: BTreeMap<u32, Vec<StallSample>> = BTreeMap::new();
        for s in stalls {
            by_core.entry(s.core).or_default().push(s);
        }
        for v in by_core.values_mut() {
            v.sort_by_key(|s| (s.release_ns, s.seq));
            v.dedup_by_key(|s| (s.release_ns, s.late_ns));
        }
        Self { by_core }
    }

    /// The stalls of `core`.
    pub fn of(&self, core: u32) -> &[StallSample] {
        self.by_core.get(&core).map_or(&[], Vec::as_slice)
    }

    /// The longest stall on `core` overlapping `[from_ns, to_ns]`.
    pub fn longest_overlapping(&self, core: u32, from_ns: u64, to_ns: u64) -> Option<&StallSample> {
        let stalls = self.of(core);
        // stalls that start after to_ns cannot overlap; those before may be long: scan back
        // from the first that starts after the window's end
        let end = stalls.partition_point(|s| s.release_ns <= to_ns);
        stalls[..end]
            .iter()
            .rev()
            .take_while(|s| s.release_ns + MAX_STALL_NS >= from_ns)
            .filter(|s| s.overlaps(from_ns, to_ns))
            .max_by_key(|s| s.late_ns)
    }
}

/// Stalls longer than this are not looked for before a window (a minute: far beyond any
/// real one; it only bounds the backward scan).
const MAX_STALL_NS: u64 = 60_000_000_000;

/// Attributes `miss` (over `limit_ns`: the deadline, or the period for a skip) on the cores
/// its chain ran on (the late process's first): the platform's when a stall on one of them
/// overlaps the miss and lasted at least the overrun; the stack's otherwise.
pub fn attribute(miss: &Outlier, limit_ns: u64, cores: &[u32], stalls: &CoreStalls) -> MissEvent {
    let (from, to) = (miss.release_ns, miss.release_ns + miss.value_ns);
    let overrun = miss.value_ns.saturating_sub(limit_ns);
    let longest = cores.iter().filter_map(|&c| stalls.longest_overlapping(c, from, to)).max_by_key(|s| s.late_ns);
    let platform = longest.is_some_and(|s| s.late_ns >= overrun);
    MissEvent {
        k: miss.k,
        release_ns: miss.release_ns,
        value_ns: miss.value_ns,
        cause: if platform { Cause::Platform } else { Cause::Stack },
        core_stall_ns: longest.map_or(0, |s| s.late_ns),
        core: longest.map(|s| s.core).or(cores.first().copied()),
    }
}

/// [`attribute`] for each of `misses`.
pub fn attribute_all(misses: &[Outlier], limit_ns: u64, cores: &[u32], stalls: &CoreStalls) -> Vec<MissEvent> {
    misses.iter().map(|m| attribute(m, limit_ns, cores, stalls)).collect()
}
