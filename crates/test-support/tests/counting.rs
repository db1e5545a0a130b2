//! The counter counts: allocations and frees on this thread, not on others.

use vscreen_test_support::{counted, counting_works, CountingAlloc, Counts};

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

#[test]
fn counts_this_threads_allocations_and_frees_only() {
    assert!(counting_works());
    let (v, n) = counted(|| {
        let mut v = std::hint::black_box(Vec::<u64>::with_capacity(1));
        v.extend([1, 2, 3, 4]); // grows: a realloc
        v
    });
    assert!(n.allocs >= 2, "{n:?}");
    assert_eq!(n.frees, 0, "nothing freed inside");
    let (_, n) = counted(|| drop(v));
    assert_eq!(
        n,
        Counts {
            allocs: 0,
            frees: 1
        }
    );
    // another thread's allocations are not this thread's
    let t = std::thread::spawn(|| {
        for _ in 0..1000 {
            drop(std::hint::black_box(vec![0u8; 64]));
        }
    });
    let (_, n) = counted(|| {
        let mut x = 0u64;
        for i in 0..100_000u64 {
            x = x.wrapping_add(std::hint::black_box(i));
        }
        x
    });
    t.join().unwrap();
    assert_eq!(n.total(), 0, "{n:?}");
}
