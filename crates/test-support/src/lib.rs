//! Test-only helpers shared by the workspace's crates (a dev-dependency only).
//!
//! [`CountingAlloc`]: the zero-allocation tests (the controller's tick, the plant's
//! service, the codec and bus, the model's steppers) install it as the global
//! allocator of their test binary and count, on the calling thread only, what a
//! closure allocates and frees:
//!
//! ```ignore
//! #[global_allocator]
//! static GLOBAL: vscreen_test_support::CountingAlloc = vscreen_test_support::CountingAlloc;
//! let (_, n) = vscreen_test_support::counted(|| hot_path());
//! assert_eq!(n.allocs, 0);
//! ```
//!
//! Counting is per thread (thread-locals), so the test harness's own threads, a logger
//! or a bus thread allocating at the same time never pollute the count.
#![deny(missing_docs)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

/// The system allocator, counting on threads inside [`counted`].
pub struct CountingAlloc;

thread_local! {
    static WATCHING: Cell<bool> = const { Cell::new(false) };
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
    static FREES: Cell<u64> = const { Cell::new(0) };
}

fn bump(counter: &'static std::thread::LocalKey<Cell<u64>>) {
    // try_with: the thread-locals may be gone while a thread is torn down.
    let _ = WATCHING.try_with(|w| {
        if w.get() {
            let _ = counter.try_with(|c| c.set(c.get() + 1));
        }
    });
}

// SAFETY: every call is forwarded unchanged to `System`, which upholds GlobalAlloc's
// contract; the counting touches only const-initialized thread-locals (no allocation,
// no re-entry into the allocator).
unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        bump(&ALLOCS);
        // SAFETY: the caller's layout contract is passed on as is.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        bump(&ALLOCS);
        // SAFETY: as alloc.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        bump(&FREES);
        // SAFETY: ptr came from this allocator (i.e. System) with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        bump(&ALLOCS);
        // SAFETY: as dealloc, and new_size is the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// What a closure did to the heap on its thread.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Counts {
    /// Allocations and reallocations.
    pub allocs: u64,
    /// Frees.
    pub frees: u64,
}

impl Counts {
    /// Allocations plus frees (a real-time thread should do neither).
    pub fn total(self) -> u64 {
        self.allocs + self.frees
    }
}

/// Runs `f` and counts what it allocates and frees on this thread. Meaningful only in
/// a test binary whose `#[global_allocator]` is [`CountingAlloc`]; [`counting_works`]
/// says whether it is.
pub fn counted<R>(f: impl FnOnce() -> R) -> (R, Counts) {
    ALLOCS.with(|c| c.set(0));
    FREES.with(|c| c.set(0));
    WATCHING.with(|w| w.set(true));
    let r = f();
    WATCHING.with(|w| w.set(false));
    let n = Counts {
        allocs: ALLOCS.with(|c| c.get()),
        frees: FREES.with(|c| c.get()),
    };
    (r, n)
}

/// True if [`counted`] sees a heap allocation (a zero count proves nothing otherwise).
pub fn counting_works() -> bool {
    let (_, n) = counted(|| drop(std::hint::black_box(Vec::<u8>::with_capacity(16))));
    n.allocs > 0 && n.frees > 0
}
