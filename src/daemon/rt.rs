//! Optional real-time setup of the loop thread: SCHED_FIFO, CPU affinity, mlockall.
//!
//! Each is tried on its own and reported when refused (no privilege, no such CPU,
//! RLIMIT_MEMLOCK too small); the loop runs regardless, just with more jitter.
//! Under systemd the unit grants the scheduling (CPUSchedulingPolicy=fifo,
//! CPUSchedulingPriority, LimitMEMLOCK), so the daemon needs no root for it.

use crate::can::{DurationNs, MonotonicNs};
use crate::config::RtConfig;

/// What the setup achieved; each item `Ok` or the OS's refusal.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct RtReport {
    /// SCHED_FIFO at the given priority (None: not asked for).
    pub sched_fifo: Option<Result<u8, OsError>>,
    /// Affinity to the given CPUs (None: not asked for).
    pub affinity: Option<Result<(), OsError>>,
    /// mlockall (None: not asked for).
    pub mlockall: Option<Result<(), OsError>>,
}

/// A refused system call: its errno, shown as the OS's text. Kept as the number so
/// the report stays `Copy`-cheap and comparable (an `io::Error` is neither).
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{}", std::io::Error::from_raw_os_error(*errno))]
pub struct OsError {
    /// The errno value.
    pub errno: i32,
}

impl RtReport {
    /// Log each item (info when granted, warn when refused).
    pub fn log(&self) {
        match &self.sched_fifo {
            Some(Ok(p)) => log::info!("real-time: SCHED_FIFO priority {p}"),
            Some(Err(e)) => log::warn!(
                "real-time: SCHED_FIFO refused ({e}); running with the default scheduler"
            ),
            None => {}
        }
        match &self.affinity {
            Some(Ok(())) => log::info!("real-time: loop thread pinned"),
            Some(Err(e)) => log::warn!("real-time: CPU affinity refused ({e})"),
            None => {}
        }
        match &self.mlockall {
            Some(Ok(())) => log::info!("real-time: memory locked (mlockall)"),
            Some(Err(e)) => {
                log::warn!("real-time: mlockall refused ({e}); page faults may add jitter")
            }
            None => {}
        }
    }
}

fn os_err() -> OsError {
    OsError {
        errno: std::io::Error::last_os_error().raw_os_error().unwrap_or(0),
    }
}

/// Apply `cfg` to the calling thread (call it on the loop thread, before the loop).
pub fn apply(cfg: &RtConfig) -> RtReport {
    let mut r = RtReport::default();
    if cfg.mlockall {
        // MCL_ONFAULT, as the demo's [`lock_memory`]: every page touched stays resident,
        // without faulting in the whole binary and every stack at once (the daemon's
        // RSS was 12.8 MiB locked that way against 6.9 MiB unlocked, release, 11:37 UTC
        // 15 Dec; issue 10's target is 10 MiB). The loop's stack is pre-faulted below,
        // so a deeper call in a tick does not fault either.
        // SAFETY: plain syscall with flag arguments.
        let rc =
            unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE | libc::MCL_ONFAULT) };
        r.mlockall = Some(if rc == 0 { Ok(()) } else { Err(os_err()) });
        if rc == 0 {
            // this is the loop thread (run.rs gives it a 1 MiB stack)
            prefault_stack();
        }
    }
    if !cfg.cpu_affinity.is_empty() {
        // SAFETY: cpu_set_t is plain data; CPU_SET indexes within it (cpus < 1024 checked by the config).
        let rc = unsafe {
            let mut set: libc::cpu_set_t = core::mem::zeroed();
            for &c in &cfg.cpu_affinity {
                libc::CPU_SET(c, &mut set);
            }
            libc::sched_setaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), &set)
        };
        r.affinity = Some(if rc == 0 { Ok(()) } else { Err(os_err()) });
    }
    if cfg.sched_fifo_priority > 0 {
        let param = libc::sched_param {
            sched_priority: cfg.sched_fifo_priority as i32,
        };
        // SAFETY: valid pointer to a sched_param; 0 is the calling thread.
        let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
        r.sched_fifo = Some(if rc == 0 {
            Ok(cfg.sched_fifo_priority)
        } else {
            Err(os_err())
        });
    }
    r
}

/// The CPUs this thread may run on (`sched_getaffinity`), ascending; empty if unknown.
pub fn allowed_cpus() -> Vec<usize> {
    // SAFETY: cpu_set_t is plain data; the kernel fills at most its size.
    unsafe {
        let mut set: libc::cpu_set_t = core::mem::zeroed();
        if libc::sched_getaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), &mut set) != 0 {
            return Vec::new();
        }
        (0..libc::CPU_SETSIZE as usize)
            .filter(|&c| libc::CPU_ISSET(c, &set))
            .collect()
    }
}

/// Where two periodic threads on one machine should run so that neither delays the
/// other: the loop alone on the last allowed CPU, the plant (and everything else it
/// spawns) on the first. `None` with fewer than two CPUs (then both share one and the
/// scheduler's priorities decide).
pub fn split_cpus(allowed: &[usize]) -> Option<(usize, usize)> {
    match (allowed.first(), allowed.last()) {
        (Some(&plant), Some(&lp)) if plant != lp => Some((lp, plant)),
        _ => None,
    }
}

/// The first loop deadline at or after `not_before` that falls half a loop period
/// after a deadline of a plant serviced every `plant_period` from `plant_epoch`:
/// the two threads then never wake, lock the bus or send at the same instant. When the
/// plant's period is a multiple of the loop's, every later loop deadline keeps the
/// half-period offset from every plant deadline.
pub fn half_period_phase(
    plant_epoch: MonotonicNs,
    plant_period: DurationNs,
    loop_period: DurationNs,
    not_before: MonotonicNs,
) -> MonotonicNs {
    let plant_period = plant_period.max(DurationNs::from_ns(1));
    let base = plant_epoch + DurationNs::from_ns(loop_period.as_ns() / 2);
    let Some(after) = not_before.checked_since(base) else {
        return base;
    };
    base + plant_period * after.as_ns().div_ceil(plant_period.as_ns())
}

/// Smallest RLIMIT_MEMLOCK under which [`lock_memory`] still locks without CAP_IPC_LOCK:
/// under `MCL_FUTURE` every later allocation must fit the limit or fail, and a demo
/// process (its binary's text, its stacks, the plant) needs ~10-20 MiB.
pub const MIN_MEMLOCK_BYTES: u64 = 64 * 1024 * 1024;

/// `mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT)`: every page the process has
/// touched or will touch stays resident, so once the loop has warmed up (and its stack
/// is pre-faulted, [`prefault_stack`]) nothing it touches faults again. `cyclictest -m`
/// locks without MCL_ONFAULT, which also faults in every mapped page at once: for the
/// demo that is its whole 5.9 MB binary text and every thread stack, measured 11.0 MiB
/// RSS (12.5 MiB peak) against 6.8 MiB unlocked (10:15 UTC 2026-12-15, release, 4 s
/// real-time demo), over issue 14's 10 MiB, for pages a tick never reads.
/// Skipped (with the reason) when the process is not root and RLIMIT_MEMLOCK is below
/// [`MIN_MEMLOCK_BYTES`], because an allocation past the limit would then abort the
/// process instead of the lock failing.
pub fn lock_memory() -> Result<(), LockError> {
    // SAFETY: plain syscalls with plain-data arguments.
    unsafe {
        let mut lim = libc::rlimit {
            rlim_cur: 0,
            rlim_max: 0,
        };
        let root = libc::geteuid() == 0;
        if !root
            && libc::getrlimit(libc::RLIMIT_MEMLOCK, &mut lim) == 0
            && lim.rlim_cur != libc::RLIM_INFINITY
            && lim.rlim_cur < MIN_MEMLOCK_BYTES
        {
            return Err(LockError::LimitTooLow {
                limit_kib: lim.rlim_cur / 1024,
            });
        }
        if libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE | libc::MCL_ONFAULT) != 0 {
            return Err(LockError::Refused(os_err()));
        }
    }
    Ok(())
}

/// Why [`lock_memory`] did not lock.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum LockError {
    /// Not root and RLIMIT_MEMLOCK below [`MIN_MEMLOCK_BYTES`]: not tried.
    #[error("RLIMIT_MEMLOCK {limit_kib} KiB < {} KiB and not root", MIN_MEMLOCK_BYTES / 1024)]
    LimitTooLow {
        /// The soft limit, KiB.
        limit_kib: u64,
    },
    /// mlockall itself refused.
    #[error("mlockall refused: {0}")]
    Refused(OsError),
}

/// Undo [`lock_memory`] (after the loop: what follows may allocate freely).
pub fn unlock_memory() {
    // SAFETY: plain syscall.
    unsafe { libc::munlockall() };
}

/// Bytes of its stack the demo's loop thread touches before the loop
/// ([`prefault_stack`]): 4x the deepest the daemon's loop thread was measured to use
/// (248 KiB, `app::run::THREAD_STACK_BYTES`, is the whole daemon's; a tick uses less).
pub const PREFAULT_STACK_BYTES: usize = 256 * 1024;

/// Touch [`PREFAULT_STACK_BYTES`] of the calling thread's stack below this frame, one
/// write a page, so that a deeper call in the loop does not fault a stack page in (the
/// main thread's stack grows on demand: `mlockall` locks only what is mapped so far,
/// and later growth faults). The thread's stack must be larger than that.
#[inline(never)]
pub fn prefault_stack() {
    let mut buf = core::mem::MaybeUninit::<[u8; PREFAULT_STACK_BYTES]>::uninit();
    let p = buf.as_mut_ptr() as *mut u8;
    for off in (0..PREFAULT_STACK_BYTES).step_by(4096) {
        // SAFETY: within the buffer; a volatile write the compiler cannot drop.
        unsafe { core::ptr::write_volatile(p.add(off), 0) };
    }
    core::hint::black_box(&buf);
}

/// Page faults (minor + major) of the calling thread so far (`getrusage(RUSAGE_THREAD)`).
pub fn thread_page_faults() -> Option<u64> {
    // SAFETY: rusage is plain data; the kernel fills it.
    unsafe {
        let mut ru: libc::rusage = core::mem::zeroed();
        if libc::getrusage(libc::RUSAGE_THREAD, &mut ru) != 0 {
            return None;
        }
        Some(ru.ru_minflt as u64 + ru.ru_majflt as u64)
    }
}

/// Put the calling thread back on the default scheduler (helper threads spawned
/// by a SCHED_FIFO thread inherit its policy; a logger must not compete with the loop).
pub fn reset_to_default_scheduler() {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: valid pointer to a sched_param; 0 is the calling thread. Failure leaves it as is.
    unsafe { libc::sched_setscheduler(0, libc::SCHED_OTHER, &param) };
}

/// Resident memory of this process (VmRSS from /proc/self/status), KiB.
pub fn vm_rss_kib() -> Option<u64> {
    proc_status_kib("VmRSS:")
}

/// Peak resident memory of this process (VmHWM from /proc/self/status), KiB.
pub fn vm_hwm_kib() -> Option<u64> {
    proc_status_kib("VmHWM:")
}

fn proc_status_kib(key: &str) -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with(key))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_loop_gets_the_last_cpu_and_the_plant_the_first() {
        assert_eq!(split_cpus(&[0, 1]), Some((1, 0)));
        assert_eq!(split_cpus(&[2, 5, 7]), Some((7, 2)));
        assert_eq!(split_cpus(&[3]), None);
        assert_eq!(split_cpus(&[]), None);
        assert!(!allowed_cpus().is_empty(), "this thread runs somewhere");
    }

    /// Plant at 1 kHz from t = 1 000 000 ns, loop at 4 kHz: the loop's deadlines sit
    /// 125 us after a plant deadline, and 125 us off every later one.
    #[test]
    fn the_loop_starts_half_a_period_off_the_plant() {
        let (epoch, plant, lp) = (1_000_000, 1_000_000, 250_000);
        let phase = |not_before: u64| {
            half_period_phase(
                MonotonicNs::from_ns(epoch),
                DurationNs::from_ns(plant),
                DurationNs::from_ns(lp),
                MonotonicNs::from_ns(not_before),
            )
            .as_ns()
        };
        assert_eq!(phase(0), 1_125_000);
        assert_eq!(phase(1_125_000), 1_125_000);
        assert_eq!(phase(1_125_001), 2_125_000);
        let first = phase(7_777_777);
        assert_eq!(first, 8_125_000);
        for j in 0..100u64 {
            let d = first + j * lp;
            let off = (d - epoch) % plant;
            let to_plant = off.min(plant - off) % lp;
            assert_eq!(to_plant.min(lp - to_plant), lp / 2, "loop deadline {d}");
        }
    }

    /// Uses `bytes` of stack, one write a page.
    #[inline(never)]
    fn use_stack<const N: usize>() {
        let mut buf = [0u8; N];
        for off in (0..N).step_by(4096) {
            // SAFETY: within the buffer.
            unsafe { core::ptr::write_volatile(buf.as_mut_ptr().add(off), 1) };
        }
        core::hint::black_box(&buf);
    }

    /// After the pre-fault, a call 3/4 as deep finds every stack page present; on a
    /// fresh thread's stack without it the same call faults its pages in.
    #[test]
    fn a_prefaulted_stack_does_not_fault_in_the_loop() {
        const DEEP: usize = PREFAULT_STACK_BYTES * 3 / 4;
        let run = |prefault: bool| {
            std::thread::Builder::new()
                .stack_size(4 * PREFAULT_STACK_BYTES)
                .spawn(move || {
                    if prefault {
                        prefault_stack();
                    }
                    let before = thread_page_faults().unwrap();
                    use_stack::<DEEP>();
                    thread_page_faults().unwrap() - before
                })
                .unwrap()
                .join()
                .unwrap()
        };
        assert_eq!(run(true), 0);
        assert!(run(false) > 0, "a fresh stack faults: the check can see it");
    }

    #[test]
    fn nothing_asked_nothing_done() {
        assert_eq!(apply(&RtConfig::default()), RtReport::default());
    }

    #[test]
    fn refusals_are_reported_not_fatal() {
        // On an unprivileged test runner SCHED_FIFO is usually refused; either way
        // the result is reported, and a bad CPU is an error, not a crash.
        let r = apply(&RtConfig {
            sched_fifo_priority: 0,
            cpu_affinity: vec![1023],
            mlockall: false,
        });
        assert!(matches!(r.affinity, Some(Err(_))));
        assert!(vm_rss_kib().unwrap() > 0);
        assert!(vm_hwm_kib().unwrap() >= vm_rss_kib().unwrap());
    }
}
