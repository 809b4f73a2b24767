//! The sentinels' evidence: their stalls by core, and how much of a window they cover
//! (certainly, from a stall's release to its late wake-up; at most, from its previous wake-up).

use std::collections::BTreeMap;

use finstack_wire::samples::StallSample;

/// The sentinels' stalls, by core, in time order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CoreStalls {
    by_core: BTreeMap<u32, Vec<StallSample>>,
}

/// Sentinel stalls inside a window, summed, ns.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StallOverlap {
    /// Certainly stalled (release to late wake-up).
    pub certain_ns: u64,
    /// At most (from the previous wake-up).
    pub bound_ns: u64,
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

    /// The stalls of `core` inside `[from_ns, to_ns]`, summed. One sentinel's stalls never
    /// overlap each other (each ends at a wake-up, the next begins after it).
    pub fn overlap(&self, core: u32, from_ns: u64, to_ns: u64) -> StallOverlap {
        let stalls = self.of(core);
        // stalls that start after to_ns cannot overlap; those before may be long: scan back
        // from the first that starts after the window's end
        let end = stalls.partition_point(|s| s.release_ns <= to_ns);
        let mut o = StallOverlap::default();
        for s in stalls[..end].iter().rev().take_while(|s| s.release_ns + MAX_STALL_NS >= from_ns) {
            o.certain_ns += s.overlap_ns(from_ns, to_ns);
            o.bound_ns += s.overlap_bound_ns(from_ns, to_ns);
        }
        o
    }

    /// The stalls inside the window on the core of `cores` where they cover most, with it.
    pub(super) fn best_overlap(&self, cores: &[u32], from_ns: u64, to_ns: u64) -> (Option<u32>, StallOverlap) {
        cores
            .iter()
            .map(|&c| (Some(c), self.overlap(c, from_ns, to_ns)))
            .max_by_key(|(_, o)| (o.bound_ns, o.certain_ns))
            .filter(|(_, o)| o.bound_ns > 0)
            .unwrap_or((cores.first().copied(), StallOverlap::default()))
    }
}

/// Stalls longer than this are not looked for before a window (a minute: far beyond any
/// real one; it only bounds the backward scan).
const MAX_STALL_NS: u64 = 60_000_000_000;
