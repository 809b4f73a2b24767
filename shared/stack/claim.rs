//! Ownership of a fin: one stack per fin, claimed once, atomically, before any of its
//! processes joins the fin's topics (DESIGN.md §8).
//!
//! The claim is an advisory `flock(LOCK_EX)` on `<tmp>/finstack/<prefix>fin<id>.claim`.
//! `finstack run` takes it before it starts anything and hands the open file to every process
//! it starts (`FINSTACK_CLAIM_FD`), so the claim lives exactly as long as any process of that
//! stack does; a hand-started controller takes it itself. The kernel drops a lock whose last
//! holder died, so a claim left by a crashed stack is dead by construction and the next stack
//! simply takes it over — no pid files to judge, no clean-up.
//!
//! ```no_run
//! use finstack_stack::claim::FinClaim;
//! let claim = FinClaim::acquire("iox2_", 0, "finstack run")?; // refused while another stack owns fin 0
//! # Ok::<(), finstack_stack::claim::ClaimError>(())
//! ```

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, Write};
use std::os::fd::{AsRawFd, BorrowedFd, FromRawFd, RawFd};
use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::PathBuf;

/// The environment variable through which `finstack run` hands its claim to its processes.
pub const CLAIM_FD_ENV: &str = "FINSTACK_CLAIM_FD";

/// Why a fin could not be claimed.
#[derive(Debug, thiserror::Error)]
pub enum ClaimError {
    /// Another live stack owns the fin.
    #[error("fin {fin} on ipc prefix {prefix:?} is owned by another stack ({holder}); stop it first, or use another --ipc-prefix or fin")]
    Owned {
        /// The iceoryx2 prefix.
        prefix: String,
        /// The fin.
        fin: u32,
        /// Who holds it, as the holder wrote it (`pid 1234 finstack run`).
        holder: String,
    },
    /// The claim file could not be opened or locked.
    #[error("claim file {path}: {source}")]
    Io {
        /// The claim file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

/// A held claim on one fin; dropping it (or the death of every process holding it) releases
/// the fin.
#[derive(Debug)]
pub struct FinClaim {
    file: File,
    path: PathBuf,
}

/// The claim file of fin `fin` under iceoryx2 prefix `prefix`.
pub fn claim_path(prefix: &str, fin: u32) -> PathBuf {
    finstack_rt::runtime_dir().join(format!("{prefix}fin{fin}.claim"))
}

fn io_err(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> ClaimError + '_ {
    move |source| ClaimError::Io { path: path.to_path_buf(), source }
}

fn open_claim_file(path: &std::path::Path) -> Result<File, ClaimError> {
    let dir = finstack_rt::runtime_dir();
    if std::fs::create_dir(&dir).is_ok() {
        let _ = std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o1777));
    }
    // Write access lets the holder say who it is; read access is enough to lock.
    let rw = OpenOptions::new().read(true).write(true).create(true).truncate(false).open(path);
    match rw {
        Ok(f) => {
            let _ = f.set_permissions(std::fs::Permissions::from_mode(0o666));
            Ok(f)
        }
        Err(_) => File::open(path).map_err(io_err(path)),
    }
}

impl FinClaim {
    /// Claims fin `fin` under `prefix` for `holder` (a few words saying who, written into the
    /// file for the next one to read). Never blocks: a fin owned by a live stack is refused.
    pub fn acquire(prefix: &str, fin: u32, holder: &str) -> Result<FinClaim, ClaimError> {
        let path = claim_path(prefix, fin);
        let mut file = open_claim_file(&path)?;
        if let Err(err) = rustix::fs::flock(&file, rustix::fs::FlockOperation::NonBlockingLockExclusive) {
            if err != rustix::io::Errno::WOULDBLOCK {
                return Err(ClaimError::Io { path, source: err.into() });
            }
            let mut text = String::new();
            let _ = file.read_to_string(&mut text);
            let holder = text.trim();
            let holder = if holder.is_empty() { "holder unknown".to_string() } else { holder.to_string() };
            return Err(ClaimError::Owned { prefix: prefix.into(), fin, holder });
        }
        if file.set_len(0).is_ok() && file.rewind().is_ok() {
            let _ = writeln!(file, "pid {} {holder}", std::process::id());
        }
        Ok(FinClaim { file, path })
    }

    /// The claim of a stack process: the one its launcher handed over (`FINSTACK_CLAIM_FD`,
    /// checked to be this fin's claim file), or else — a hand-started process — its own.
    pub fn for_process(prefix: &str, fin: u32, process: &str) -> Result<FinClaim, ClaimError> {
        let path = claim_path(prefix, fin);
        // The launcher passes one descriptor per fin of the stack, comma-separated.
        let inherited = std::env::var(CLAIM_FD_ENV).unwrap_or_default();
        for fd in inherited.split(',').filter_map(|v| v.trim().parse::<RawFd>().ok()) {
            if is_same_file(fd, &path) {
                // Stays unsafe: taking ownership of an inherited fd has no safe API.
                // SAFETY: the fd was inherited open from the launcher and is ours alone now.
                let file = unsafe { File::from_raw_fd(fd) };
                return Ok(FinClaim { file, path });
            }
        }
        Self::acquire(prefix, fin, process)
    }

    /// The claims of every fin in `fins` ([`FinClaim::acquire`] each): all or none.
    pub fn acquire_all(prefix: &str, fins: &[u32], holder: &str) -> Result<Vec<FinClaim>, ClaimError> {
        fins.iter().map(|&fin| Self::acquire(prefix, fin, holder)).collect()
    }

    /// The claims of a stack process driving `fins` ([`FinClaim::for_process`] each).
    pub fn for_process_fins(prefix: &str, fins: &[u32], process: &str) -> Result<Vec<FinClaim>, ClaimError> {
        fins.iter().map(|&fin| Self::for_process(prefix, fin, process)).collect()
    }

    /// The raw fd, for handing over to a child (see [`FinClaim::keep_open_in_child`]).
    pub fn raw_fd(&self) -> RawFd {
        self.file.as_raw_fd()
    }

    /// The claim file.
    pub fn path(&self) -> &std::path::Path {
        &self.path
    }

    /// For a `pre_exec` hook: lets the child inherit `fd` across `exec` (clears
    /// `FD_CLOEXEC`). Async-signal-safe.
    pub fn keep_open_in_child(fd: RawFd) -> std::io::Result<()> {
        // Stays unsafe: a raw fd (all a 'static pre_exec hook can hold) has no safe borrow.
        // SAFETY: the caller's fd (the claim's) is open in this forked process during the call.
        let fd = unsafe { BorrowedFd::borrow_raw(fd) };
        rustix::io::fcntl_setfd(fd, rustix::io::FdFlags::empty()).map_err(std::io::Error::from)
    }
}

/// Whether the open fd `fd` is the file at `path` (same device and inode). Reads the fd's
/// file through `/proc/self/fd` (the kernel's link to the open file, even a renamed one), so
/// that a number that is not an open fd of ours is never borrowed as one; not open: false.
fn is_same_file(fd: RawFd, path: &std::path::Path) -> bool {
    let Ok(st) = std::fs::metadata(format!("/proc/self/fd/{fd}")) else { return false };
    std::fs::metadata(path).is_ok_and(|m| m.dev() == st.dev() && m.ino() == st.ino())
}
