//! The controller's global allocator: proves that the real-time cycle never calls the system
//! allocator, and serves the one allocation iceoryx2 0.10 makes per loaned sample from a
//! fixed, preallocated pool.
//!
//! iceoryx2 0.10's `Publisher::loan_uninit` boxes a small reference-counted state per sample
//! (`ChunkMutSharedState::new`, freed again on `send`), so every publish allocates about
//! 50 bytes. On a thread that has called [`enter_rt`], allocations of at most
//! [`POOL_BLOCK_BYTES`] bytes come from a static pool of [`POOL_BLOCKS`] blocks claimed and
//! released with one atomic operation each — no lock, no syscall, no page fault (the pool is
//! in `.bss`, locked by `mlockall`). Anything else that an RT thread allocates goes to the
//! system allocator and is counted ([`rt_system_allocations`]), and so is every block of
//! system memory an RT thread frees ([`rt_system_frees`]: `free` takes the allocator's lock
//! and may return pages to the kernel, as bad in the loop as `malloc`): the loop's claim is
//! that both counts stay 0. [`pool_blocks_in_use`] tells whether the pool's blocks all came
//! back (every loaned sample was sent or dropped).
//!
//! A binary installs it with `#[global_allocator] static ALLOC: RtAllocator = RtAllocator;`.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::{Cell, UnsafeCell};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

/// Size of one pool block.
pub const POOL_BLOCK_BYTES: usize = 256;
/// Number of pool blocks (a 64-bit occupancy bitmap).
pub const POOL_BLOCKS: usize = 64;
const POOL_ALIGN: usize = 64;

#[repr(C, align(64))]
struct Pool(UnsafeCell<[[u8; POOL_BLOCK_BYTES]; POOL_BLOCKS]>);
// SAFETY: blocks are handed out exclusively through the atomic bitmap below.
unsafe impl Sync for Pool {}

static POOL: Pool = Pool(UnsafeCell::new([[0; POOL_BLOCK_BYTES]; POOL_BLOCKS]));
static POOL_USED: AtomicU64 = AtomicU64::new(0);
static POOL_ALLOCATIONS: AtomicU64 = AtomicU64::new(0);
static POOL_HIGH_WATER: AtomicU64 = AtomicU64::new(0);
static POOL_EXHAUSTED: AtomicU64 = AtomicU64::new(0);
static RT_SYSTEM_ALLOCATIONS: AtomicU64 = AtomicU64::new(0);
static RT_SYSTEM_FREES: AtomicU64 = AtomicU64::new(0);
static INSTALLED: AtomicBool = AtomicBool::new(false);

thread_local! {
    static IN_RT: Cell<bool> = const { Cell::new(false) };
}

/// The allocator. Zero-sized; non-RT threads go straight to [`System`].
pub struct RtAllocator;

fn in_rt() -> bool {
    // try_with: thread-locals may be gone during thread teardown.
    IN_RT.try_with(Cell::get).unwrap_or(false)
}

fn pool_base() -> usize {
    POOL.0.get() as usize
}

fn pool_owns(ptr: *mut u8) -> bool {
    let p = ptr as usize;
    p >= pool_base() && p < pool_base() + POOL_BLOCKS * POOL_BLOCK_BYTES
}

fn pool_alloc(layout: Layout) -> Option<*mut u8> {
    if layout.size() > POOL_BLOCK_BYTES || layout.align() > POOL_ALIGN {
        return None;
    }
    let mut used = POOL_USED.load(Ordering::Relaxed);
    loop {
        if used == u64::MAX {
            POOL_EXHAUSTED.fetch_add(1, Ordering::Relaxed);
            return None;
        }
        let bit = (!used).trailing_zeros() as usize;
        match POOL_USED.compare_exchange_weak(used, used | 1 << bit, Ordering::Acquire, Ordering::Relaxed) {
            Ok(_) => {
                POOL_ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
                POOL_HIGH_WATER.fetch_max(u64::from((used | 1 << bit).count_ones()), Ordering::Relaxed);
                return Some((pool_base() + bit * POOL_BLOCK_BYTES) as *mut u8);
            }
            Err(now) => used = now,
        }
    }
}

fn pool_free(ptr: *mut u8) {
    let bit = (ptr as usize - pool_base()) / POOL_BLOCK_BYTES;
    POOL_USED.fetch_and(!(1u64 << bit), Ordering::Release);
}

// SAFETY: every pointer handed out is either a system allocation or an exclusively claimed
// pool block of sufficient size and alignment; each is returned to where it came from.
unsafe impl GlobalAlloc for RtAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        INSTALLED.store(true, Ordering::Relaxed);
        if in_rt() {
            if let Some(p) = pool_alloc(layout) {
                return p;
            }
            RT_SYSTEM_ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { self.alloc(layout) };
        if !p.is_null() {
            unsafe { std::ptr::write_bytes(p, 0, layout.size()) };
        }
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        if pool_owns(ptr) {
            pool_free(ptr);
        } else {
            if in_rt() {
                RT_SYSTEM_FREES.fetch_add(1, Ordering::Relaxed);
            }
            unsafe { System.dealloc(ptr, layout) }
        }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if !pool_owns(ptr) && !in_rt() {
            return unsafe { System.realloc(ptr, layout, new_size) };
        }
        let new_layout = unsafe { Layout::from_size_align_unchecked(new_size, layout.align()) };
        let new = unsafe { self.alloc(new_layout) };
        if !new.is_null() {
            unsafe { std::ptr::copy_nonoverlapping(ptr, new, layout.size().min(new_size)) };
            unsafe { self.dealloc(ptr, layout) };
        }
        new
    }
}

/// Marks the calling thread as real-time: from now on its small allocations come from the
/// pool and its system allocations are counted.
pub fn enter_rt() {
    IN_RT.with(|f| f.set(true));
}

/// Ends [`enter_rt`] on the calling thread.
pub fn leave_rt() {
    IN_RT.with(|f| f.set(false));
}

/// What the allocator saw, for the controller's report.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct RtAllocStats {
    /// System-allocator calls made by RT threads. The loop's claim: 0.
    pub rt_system_allocations: u64,
    /// Blocks of system memory freed by RT threads (whoever allocated them). The loop's
    /// claim: 0. Absent from reports written before it was counted.
    #[serde(default)]
    pub rt_system_frees: u64,
    /// Blocks served from the fixed pool.
    pub pool_allocations: u64,
    /// Most pool blocks in use at once.
    pub pool_high_water: u64,
    /// Pool requests that found it full (each then counted as a system allocation).
    pub pool_exhausted: u64,
    /// Pool blocks in use when the figures were taken.
    #[serde(default)]
    pub pool_in_use: u64,
}

/// The counters so far, or `None` when [`RtAllocator`] is not the global allocator.
pub fn stats() -> Option<RtAllocStats> {
    INSTALLED.load(Ordering::Relaxed).then(|| RtAllocStats {
        rt_system_allocations: RT_SYSTEM_ALLOCATIONS.load(Ordering::Relaxed),
        rt_system_frees: RT_SYSTEM_FREES.load(Ordering::Relaxed),
        pool_allocations: POOL_ALLOCATIONS.load(Ordering::Relaxed),
        pool_high_water: POOL_HIGH_WATER.load(Ordering::Relaxed),
        pool_exhausted: POOL_EXHAUSTED.load(Ordering::Relaxed),
        pool_in_use: pool_blocks_in_use(),
    })
}

/// System-allocator calls made by RT threads so far.
pub fn rt_system_allocations() -> u64 {
    RT_SYSTEM_ALLOCATIONS.load(Ordering::Relaxed)
}

/// Allocations RT threads made so far, from the system allocator and from the pool.
pub fn rt_allocations() -> u64 {
    RT_SYSTEM_ALLOCATIONS.load(Ordering::Relaxed) + POOL_ALLOCATIONS.load(Ordering::Relaxed)
}

/// Blocks of system memory freed by RT threads so far.
pub fn rt_system_frees() -> u64 {
    RT_SYSTEM_FREES.load(Ordering::Relaxed)
}

/// Pool blocks in use right now (0 when every pool allocation has been freed).
pub fn pool_blocks_in_use() -> u64 {
    u64::from(POOL_USED.load(Ordering::Relaxed).count_ones())
}

/// System-allocator calls (and frees) made by an RT thread during some piece of work.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct SystemCalls {
    /// `malloc`-side calls.
    pub allocations: u64,
    /// `free`-side calls.
    pub frees: u64,
}

impl SystemCalls {
    /// Adds `other` to these.
    pub fn add(&mut self, other: SystemCalls) {
        self.allocations += other.allocations;
        self.frees += other.frees;
    }

    /// Whether nothing was called.
    pub fn is_zero(&self) -> bool {
        self.allocations == 0 && self.frees == 0
    }
}

/// Runs `work` and returns what it cost the calling thread in system-allocator calls (two
/// relaxed atomic loads on each side; 0 on a thread that has not called [`enter_rt`]).
pub fn count_system_calls<R>(work: impl FnOnce() -> R) -> (R, SystemCalls) {
    let (a, f) = (rt_system_allocations(), rt_system_frees());
    let result = work();
    (result, SystemCalls { allocations: rt_system_allocations() - a, frees: rt_system_frees() - f })
}
