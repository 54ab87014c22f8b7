//! A damaged length inside a log record's body must not turn into a huge allocation: the fuzzer
//! found an 8-byte body whose string length reads about 4.3 GB, which bincode allocated (zeroed,
//! so lazily on a large machine) before failing to read it. A counting allocator sees the request
//! whether or not the pages are ever touched.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

struct Counting;

static LARGEST: AtomicUsize = AtomicUsize::new(0);

// SAFETY: every call is forwarded unchanged to `System`, which upholds the contract; counting
// touches no memory it hands out.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        LARGEST.fetch_max(layout.size(), Ordering::Relaxed);
        // SAFETY: the caller's guarantees for `alloc`, passed on.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        LARGEST.fetch_max(layout.size(), Ordering::Relaxed);
        // SAFETY: as for `alloc`.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `System` through this allocator, with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        LARGEST.fetch_max(new_size, Ordering::Relaxed);
        // SAFETY: as for `dealloc`, and the caller's guarantees for `new_size`.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn a_damaged_length_inside_a_body_allocates_nothing_large() {
    // The fuzzer's input (fuzz/regressions/wal_scan/oom-b6b0...): Upsert, 2 experiences, an id
    // whose length prefix says 0xfefcfcfc bytes.
    let body = [0x00, 0x02, 0xfc, 0xfc, 0xfc, 0xfc, 0xfc, 0xfe];
    LARGEST.store(0, Ordering::Relaxed);
    let decoded = safeauto_storage::wal::decode(&body);
    let largest = LARGEST.load(Ordering::Relaxed);
    assert!(
        decoded.is_err(),
        "an 8-byte body cannot hold two experiences"
    );
    assert!(
        largest < 1 << 20,
        "decoding 8 bytes asked for a {largest}-byte allocation"
    );
}
