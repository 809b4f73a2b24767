//! Each publisher's count of the samples it sent, in memory that outlives its process: the
//! ground truth of "recorded + lost = sent" for every producer, a SIGKILLed one included.
//!
//! A process that publishes keeps one tally page per [`crate::ipc::Ipc`], a 4 KiB file in
//! tmpfs (`/dev/shm/finstack-tally/<prefix>/`), mapped shared and prefaulted. Opening a
//! publisher claims an entry (its topic, the topic's id and iceoryx2's publisher id, which is
//! what the logger records as the sample's publisher); every successful send adds one to the
//! entry's counter: one relaxed atomic add on a locked page, no system call, so the real-time
//! loops count too. tmpfs has no write-back, so the page is never made read-only behind the
//! loop's back. A killed process's counts stay in the file; after the run the launcher copies
//! every tally of its prefix into `tally.json` of the run directory ([`collect`]) and the
//! merge compares them with what the loggers recorded.
//!
//! ```no_run
//! let dir = finstack_wire::tally::dir_for("iox2_");
//! for e in finstack_wire::tally::read_dir(&dir) {
//!     println!("{} {}/{}: {} sent by {}", e.node, e.topic, e.id, e.sent, e.publisher);
//! }
//! ```

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU32, AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;

use serde::{Deserialize, Serialize};

/// The tally file's first bytes (and its layout's version).
const MAGIC: &[u8; 8] = b"FINTALY1";
/// A tally file's size: one page.
const FILE_BYTES: usize = 4096;
/// The header's size, and each entry's.
const HEADER_BYTES: usize = 128;
const ENTRY_BYTES: usize = 64;
/// Entries per file.
pub const ENTRIES: usize = (FILE_BYTES - HEADER_BYTES) / ENTRY_BYTES;
/// Within an entry: state (u32), id (u32), topic (16 bytes), publisher (32 bytes), count.
const TOPIC_AT: usize = 8;
const TOPIC_LEN: usize = 16;
const PUBLISHER_AT: usize = 24;
const PUBLISHER_LEN: usize = 32;
const COUNT_AT: usize = 56;
/// Within the header: magic, pid (u32), fin (u32), node name (32 bytes), overflow (u32), the
/// process's name (`/proc/self/comm`, 16 bytes).
const PID_AT: usize = 8;
const FIN_AT: usize = 12;
const NAME_AT: usize = 16;
const NAME_LEN: usize = 32;
const OVERFLOW_AT: usize = 48;
const COMM_AT: usize = 64;
const COMM_LEN: usize = 16;
/// An entry's state: written in full.
const READY: u32 = 1;

/// The folder of the tally files of the stack with iceoryx2 prefix `prefix`.
pub fn dir_for(prefix: &str) -> PathBuf {
    PathBuf::from("/dev/shm/finstack-tally").join(prefix)
}

/// One process's tally page, mapped.
pub struct Tally {
    /// The map's first byte, taken once from the mutable map: every write goes through it.
    base: *mut u8,
    /// Keeps the mapping alive.
    _map: memmap2::MmapMut,
    next: AtomicUsize,
}

// SAFETY: after `create`, the page is written only at entries `next` hands out once (each by
// one caller) and through atomics; `base` stays valid as long as `_map`.
unsafe impl Send for Tally {}
// SAFETY: as for Send.
unsafe impl Sync for Tally {}

impl std::fmt::Debug for Tally {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tally").field("entries", &self.next.load(Ordering::Relaxed)).finish()
    }
}

/// Tally files opened by this process so far (several [`crate::ipc::Ipc`] in one process get
/// a file each).
static OPENED: AtomicU32 = AtomicU32::new(0);

impl Tally {
    /// Creates this process's next tally file in `dir` for process `name` and fin `fin_id`,
    /// maps and prefaults it.
    pub fn create(dir: &Path, name: &str, fin_id: u32) -> std::io::Result<Arc<Self>> {
        std::fs::create_dir_all(dir)?;
        let pid = std::process::id();
        // a new file, never one a dead process with the same pid left: its counts are evidence
        let file = loop {
            let n = OPENED.fetch_add(1, Ordering::Relaxed);
            let path = dir.join(format!("{name}-{pid}-{n}.tally"));
            match std::fs::OpenOptions::new().read(true).write(true).create_new(true).open(&path) {
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
                opened => break opened?,
            }
        };
        file.set_len(FILE_BYTES as u64)?;
        // SAFETY: the file is this process's own, fresh and never truncated while mapped; other
        // processes only read it.
        let mut map = unsafe { memmap2::MmapMut::map_mut(&file)? };
        map[PID_AT..PID_AT + 4].copy_from_slice(&pid.to_ne_bytes());
        map[FIN_AT..FIN_AT + 4].copy_from_slice(&fin_id.to_ne_bytes());
        put_str(&mut map[NAME_AT..NAME_AT + NAME_LEN], name);
        let comm = std::fs::read_to_string("/proc/self/comm").unwrap_or_default();
        put_str(&mut map[COMM_AT..COMM_AT + COMM_LEN], comm.trim_end());
        // touch every byte, so the loop never takes the page's first fault
        for b in &mut map[HEADER_BYTES..] {
            *b = 0;
        }
        map[..8].copy_from_slice(MAGIC);
        let base = map.as_mut_ptr();
        Ok(Arc::new(Self { base, _map: map, next: AtomicUsize::new(0) }))
    }

    /// Claims an entry for the publisher `publisher` of `topic`/`id`: its counter, or `None`
    /// when the page is full (noted in the file's overflow count, so the reader knows some
    /// publisher went uncounted).
    pub fn entry(self: &Arc<Self>, topic: &str, id: u32, publisher: &str) -> Option<TallyCounter> {
        let i = self.next.fetch_add(1, Ordering::Relaxed);
        let base = self.base;
        if i >= ENTRIES {
            // SAFETY: in the header, aligned to 4; only this process writes the file.
            let overflow = unsafe { &*(base.add(OVERFLOW_AT) as *const AtomicU32) };
            overflow.fetch_add(1, Ordering::Relaxed);
            return None;
        }
        let at = HEADER_BYTES + i * ENTRY_BYTES;
        // SAFETY: entry `i` is this call's alone (`next` handed it out once) and lies inside
        // the map; the state is written last, with release, so a reader sees a whole entry.
        unsafe {
            let e = std::slice::from_raw_parts_mut(base.add(at), ENTRY_BYTES);
            e[4..8].copy_from_slice(&id.to_ne_bytes());
            put_str(&mut e[TOPIC_AT..TOPIC_AT + TOPIC_LEN], topic);
            put_str(&mut e[PUBLISHER_AT..PUBLISHER_AT + PUBLISHER_LEN], publisher);
            (*(base.add(at) as *const AtomicU32)).store(READY, Ordering::Release);
        }
        Some(TallyCounter { at: at + COUNT_AT, tally: Arc::clone(self) })
    }
}

/// One publisher's counter in its process's tally page.
pub struct TallyCounter {
    at: usize,
    tally: Arc<Tally>,
}

impl std::fmt::Debug for TallyCounter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TallyCounter").field("sent", &self.counter().load(Ordering::Relaxed)).finish()
    }
}

impl TallyCounter {
    fn counter(&self) -> &AtomicU64 {
        // SAFETY: `at` is 8-aligned inside the map (page-aligned base, 64-byte entries, count
        // at 56) and the map lives as long as `tally`.
        unsafe { &*(self.tally.base.add(self.at) as *const AtomicU64) }
    }

    /// One more sample sent: a relaxed atomic add, no system call.
    pub fn bump(&self) {
        self.counter().fetch_add(1, Ordering::Relaxed);
    }
}

fn put_str(dst: &mut [u8], s: &str) {
    let n = s.len().min(dst.len());
    dst[..n].copy_from_slice(&s.as_bytes()[..n]);
    dst[n..].fill(0);
}

fn get_str(src: &[u8]) -> String {
    let end = src.iter().position(|&b| b == 0).unwrap_or(src.len());
    String::from_utf8_lossy(&src[..end]).into_owned()
}

/// One publisher's count, as read back.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct TallyEntry {
    /// The publishing process's iceoryx2 node name.
    pub node: String,
    /// The process's name (`/proc/<pid>/comm` when it made the page).
    pub process: String,
    /// Its process id.
    pub pid: u32,
    /// The topic (`state`, `command`, …, `stall`).
    pub topic: String,
    /// The topic's id: the fin, or the core of a host topic.
    pub id: u32,
    /// iceoryx2's id of the publisher, as the logger records it.
    pub publisher: String,
    /// Samples it sent.
    pub sent: u64,
}

/// What a folder's tally files hold: every entry, and the publishers that found their
/// process's page full (uncounted).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct TallyFile {
    /// Every publisher counted.
    pub entries: Vec<TallyEntry>,
    /// Publishers whose process's page was full: not counted.
    #[serde(default)]
    pub uncounted_publishers: u64,
}

/// Reads one tally file's bytes; `None` when they are not a tally.
fn parse(bytes: &[u8], into: &mut TallyFile) -> Option<()> {
    if bytes.len() < FILE_BYTES || &bytes[..8] != MAGIC {
        return None;
    }
    let u32_at = |b: &[u8], at: usize| u32::from_ne_bytes(b[at..at + 4].try_into().unwrap());
    let pid = u32_at(bytes, PID_AT);
    let node = get_str(&bytes[NAME_AT..NAME_AT + NAME_LEN]);
    let process = get_str(&bytes[COMM_AT..COMM_AT + COMM_LEN]);
    into.uncounted_publishers += u64::from(u32_at(bytes, OVERFLOW_AT));
    for e in bytes[HEADER_BYTES..FILE_BYTES].chunks_exact(ENTRY_BYTES) {
        if u32_at(e, 0) != READY {
            continue;
        }
        into.entries.push(TallyEntry {
            node: node.clone(),
            process: process.clone(),
            pid,
            topic: get_str(&e[TOPIC_AT..TOPIC_AT + TOPIC_LEN]),
            id: u32_at(e, 4),
            publisher: get_str(&e[PUBLISHER_AT..PUBLISHER_AT + PUBLISHER_LEN]),
            sent: u64::from_ne_bytes(e[COUNT_AT..COUNT_AT + 8].try_into().unwrap()),
        });
    }
    Some(())
}

/// Every tally in `dir` (none when it does not exist), in file-name order.
pub fn read_dir(dir: &Path) -> Vec<TallyEntry> {
    read_all(dir).entries
}

fn read_all(dir: &Path) -> TallyFile {
    let mut out = TallyFile::default();
    let mut paths: Vec<PathBuf> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "tally"))
        .collect();
    paths.sort();
    for p in paths {
        if let Ok(bytes) = std::fs::read(&p) {
            parse(&bytes, &mut out);
        }
    }
    out
}

/// The name of the tallies' copy in a run directory.
pub const RUN_FILE: &str = "tally.json";

/// After a run: copies every tally of `prefix` into `run_dir/tally.json` and removes the
/// tally files. Returns what was copied; `None`, and no file, when the run left no tally
/// folder (no tmpfs at `/dev/shm`): the merge then falls back to the producers' reports.
pub fn collect(prefix: &str, run_dir: &Path) -> std::io::Result<Option<TallyFile>> {
    let dir = dir_for(prefix);
    if !dir.is_dir() {
        return Ok(None);
    }
    let all = read_all(&dir);
    let text = serde_json::to_string_pretty(&all).map_err(std::io::Error::other)?;
    std::fs::write(run_dir.join(RUN_FILE), text)?;
    let _ = std::fs::remove_dir_all(&dir);
    Ok(Some(all))
}

/// Before a run: removes the tallies a stack of `prefix` left (a launcher that was killed).
pub fn clear(prefix: &str) {
    let _ = std::fs::remove_dir_all(dir_for(prefix));
}

/// `run_dir/tally.json`, when the run left one.
pub fn read_run_file(run_dir: &Path) -> Option<TallyFile> {
    let text = std::fs::read_to_string(run_dir.join(RUN_FILE)).ok()?;
    serde_json::from_str(&text).ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_survive_the_process_handle_and_read_back_per_publisher() {
        let dir = tempfile::tempdir().unwrap();
        let t = Tally::create(dir.path(), "fin-plant", 3).unwrap();
        let a = t.entry("state", 3, "ab12").unwrap();
        let b = t.entry("stall", 1, "cd34").unwrap();
        for _ in 0..5 {
            a.bump();
        }
        b.bump();
        drop((a, b, t)); // as a killed process: the file keeps the counts
        let mut got = read_dir(dir.path());
        got.sort_by(|x, y| x.topic.cmp(&y.topic));
        assert_eq!(got.len(), 2);
        assert_eq!((got[0].topic.as_str(), got[0].id, got[0].publisher.as_str(), got[0].sent), ("stall", 1, "cd34", 1));
        assert_eq!((got[1].topic.as_str(), got[1].id, got[1].publisher.as_str(), got[1].sent), ("state", 3, "ab12", 5));
        assert!(got.iter().all(|e| e.node == "fin-plant" && e.pid == std::process::id()));
    }

    #[test]
    fn a_full_page_counts_the_publishers_it_could_not_hold() {
        let dir = tempfile::tempdir().unwrap();
        let t = Tally::create(dir.path(), "p", 0).unwrap();
        let held: Vec<_> = (0..ENTRIES + 2).map(|i| t.entry("command", 0, &format!("{i:x}"))).collect();
        assert_eq!(held.iter().filter(|e| e.is_some()).count(), ENTRIES);
        let all = read_all(dir.path());
        assert_eq!((all.entries.len(), all.uncounted_publishers), (ENTRIES, 2));
    }

    #[test]
    fn collect_copies_into_the_run_directory_and_clears() {
        let prefix = format!("tally_test_{}_", std::process::id());
        let t = Tally::create(&dir_for(&prefix), "fin-valve", 0).unwrap();
        t.entry("valve", 0, "ff").unwrap().bump();
        let run = tempfile::tempdir().unwrap();
        let got = collect(&prefix, run.path()).unwrap().expect("a tally folder");
        assert_eq!(got.entries.len(), 1);
        assert_eq!(read_run_file(run.path()), Some(got));
        assert!(!dir_for(&prefix).exists());
        // no folder, no file: the merge falls back instead of counting nothing as sent
        let again = tempfile::tempdir().unwrap();
        assert_eq!(collect(&prefix, again.path()).unwrap(), None);
        assert!(read_run_file(again.path()).is_none());
    }
}
