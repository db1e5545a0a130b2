//! Optional real-time setup of the loop thread: SCHED_FIFO, CPU affinity, mlockall.
//!
//! Each is tried on its own and reported when refused (no privilege, no such CPU,
//! RLIMIT_MEMLOCK too small); the loop runs regardless, just with more jitter.
//! Under systemd the unit grants the scheduling (CPUSchedulingPolicy=fifo,
//! CPUSchedulingPriority, LimitMEMLOCK), so the daemon needs no root for it.

use crate::config::RtConfig;

/// What the setup achieved; each item `Ok` or the OS error text.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct RtReport {
    /// SCHED_FIFO at the given priority (None: not asked for).
    pub sched_fifo: Option<Result<u8, String>>,
    /// Affinity to the given CPUs (None: not asked for).
    pub affinity: Option<Result<(), String>>,
    /// mlockall (None: not asked for).
    pub mlockall: Option<Result<(), String>>,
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

fn os_err() -> String {
    std::io::Error::last_os_error().to_string()
}

/// Apply `cfg` to the calling thread (call it on the loop thread, before the loop).
pub fn apply(cfg: &RtConfig) -> RtReport {
    let mut r = RtReport::default();
    if cfg.mlockall {
        // SAFETY: plain syscall with flag arguments.
        let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
        r.mlockall = Some(if rc == 0 { Ok(()) } else { Err(os_err()) });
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

/// Put the calling thread back on the default scheduler (helper threads spawned
/// by a SCHED_FIFO thread inherit its policy; a logger must not compete with the loop).
pub fn reset_to_default_scheduler() {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: valid pointer to a sched_param; 0 is the calling thread. Failure leaves it as is.
    unsafe { libc::sched_setscheduler(0, libc::SCHED_OTHER, &param) };
}

/// Resident memory of this process (VmRSS from /proc/self/status), KiB.
pub fn vm_rss_kib() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmRSS:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

#[cfg(test)]
mod tests {
    use super::*;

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
    }
}
