//! `/metrics`: the daemon's status in Prometheus's text exposition format
//! (version 0.0.4), so one Prometheus and Grafana can watch every screen of a
//! plant. Pure: renders a [`Watch`].
//!
//! Names follow Prometheus's conventions: base units (seconds, not ns),
//! `_total` for counters, one gauge per state with a `state` label so that
//! `vscreen_state{state="fault"} == 1` is an alert rule.

use std::fmt::Write;

use super::watch::Watch;
use crate::protocol::LATENCY_LE_BOUNDS_NS;

/// The safety states, as the status names them.
pub const STATES: [&str; 5] = ["idle", "arming", "running", "stopping", "fault"];

/// The exposition's content type.
pub const CONTENT_TYPE: &str = "text/plain; version=0.0.4; charset=utf-8";

fn num(v: f64) -> String {
    if v.is_nan() {
        "NaN".into()
    } else if v == f64::INFINITY {
        "+Inf".into()
    } else if v == f64::NEG_INFINITY {
        "-Inf".into()
    } else {
        // Rust's shortest round-trip form: never a 300-digit decimal
        format!("{v:?}")
    }
}

fn header(out: &mut String, name: &str, kind: &str, help: &str) {
    let _ = writeln!(out, "# HELP {name} {help}");
    let _ = writeln!(out, "# TYPE {name} {kind}");
}

fn gauge(out: &mut String, name: &str, help: &str, v: f64) {
    header(out, name, "gauge", help);
    let _ = writeln!(out, "{name} {}", num(v));
}

fn counter(out: &mut String, name: &str, help: &str, v: u64) {
    header(out, name, "counter", help);
    let _ = writeln!(out, "{name} {v}");
}

/// The whole exposition for `w`. With no status yet (or the daemon down),
/// only `vscreen_up 0` and the HMI's own counters: a stale value is not
/// presented as a live one.
pub fn render(w: &Watch) -> String {
    let mut out = String::with_capacity(4096);
    gauge(
        &mut out,
        "vscreen_up",
        "1 if the daemon answered the HMI's last status request.",
        if w.up() { 1.0 } else { 0.0 },
    );
    let (ok, failed) = w.polls();
    header(
        &mut out,
        "vscreen_hmi_polls_total",
        "counter",
        "Status requests the HMI made to the daemon, by result.",
    );
    let _ = writeln!(out, "vscreen_hmi_polls_total{{result=\"ok\"}} {ok}");
    let _ = writeln!(out, "vscreen_hmi_polls_total{{result=\"failed\"}} {failed}");
    header(
        &mut out,
        "vscreen_faults_total",
        "counter",
        "Faults latched, by kind, counted from the daemon's fault history while the HMI watched.",
    );
    for (kind, n) in w.faults_total() {
        let _ = writeln!(out, "vscreen_faults_total{{kind=\"{kind}\"}} {n}");
    }
    let Some(reply) = w.latest().filter(|_| w.up()) else {
        return out;
    };
    let s = &reply.status;
    header(
        &mut out,
        "vscreen_state",
        "gauge",
        "The loop's safety state: 1 for the current one.",
    );
    for st in STATES {
        let _ = writeln!(
            out,
            "vscreen_state{{state=\"{st}\"}} {}",
            u8::from(s.state == st)
        );
    }
    gauge(
        &mut out,
        "vscreen_crank_hz",
        "Crank (= screen) frequency over the last turn, Hz.",
        s.crank_hz,
    );
    gauge(
        &mut out,
        "vscreen_crank_speed_rad_s",
        "Crank speed, rad/s.",
        s.crank_speed_rad_s,
    );
    gauge(
        &mut out,
        "vscreen_peak_acc_g",
        "Peak predicted platform acceleration over the last turn, g.",
        s.peak_acc_g,
    );
    gauge(
        &mut out,
        "vscreen_torque_nm",
        "Torque commanded at R1, N*m.",
        s.torque_nm,
    );
    gauge(
        &mut out,
        "vscreen_residual_rad_s",
        "Measured minus model-predicted crank speed, rad/s.",
        s.residual_rad_s,
    );
    counter(
        &mut out,
        "vscreen_ticks_total",
        "Control loop ticks run.",
        s.ticks,
    );
    counter(
        &mut out,
        "vscreen_overruns_total",
        "Control loop deadlines missed.",
        s.overruns,
    );
    header(
        &mut out,
        "vscreen_frames_total",
        "counter",
        "CAN frames: sent, received, and received but rejected (unknown id, malformed, another node's).",
    );
    let f = &s.frames;
    let rejected = f.rx_unknown + f.rx_malformed + f.rx_wrong_node;
    let _ = writeln!(out, "vscreen_frames_total{{dir=\"tx\"}} {}", f.tx);
    let _ = writeln!(out, "vscreen_frames_total{{dir=\"rx\"}} {}", f.rx);
    let _ = writeln!(out, "vscreen_frames_total{{dir=\"rejected\"}} {rejected}");
    header(
        &mut out,
        "vscreen_loop_jitter_seconds",
        "histogram",
        "Lateness of each loop wake-up against its absolute deadline, s (the loop's own histogram).",
    );
    let j = &s.jitter;
    for (bound, n) in LATENCY_LE_BOUNDS_NS.iter().zip(j.le_counts) {
        let le = if *bound == u64::MAX {
            "+Inf".to_string()
        } else {
            num(*bound as f64 * 1e-9)
        };
        let _ = writeln!(out, "vscreen_loop_jitter_seconds_bucket{{le=\"{le}\"}} {n}");
    }
    let _ = writeln!(
        out,
        "vscreen_loop_jitter_seconds_sum {}",
        num(j.sum_ns as f64 * 1e-9)
    );
    let _ = writeln!(out, "vscreen_loop_jitter_seconds_count {}", j.count);
    out
}

#[cfg(test)]
mod tests {
    use super::super::watch::tests::reply_at;
    use super::*;
    use crate::control::fault::FaultCode;

    fn value(text: &str, series: &str) -> Option<f64> {
        text.lines()
            .find(|l| !l.starts_with('#') && l.rsplit_once(' ').is_some_and(|(k, _)| k == series))
            .and_then(|l| l.rsplit_once(' '))
            .and_then(|(_, v)| v.parse().ok())
    }

    #[test]
    fn down_daemon_exports_only_up_zero_and_counters() {
        let mut w = Watch::new(5.0);
        w.on_error("connection refused".into());
        let t = render(&w);
        assert_eq!(value(&t, "vscreen_up"), Some(0.0));
        assert_eq!(
            value(&t, "vscreen_hmi_polls_total{result=\"failed\"}"),
            Some(1.0)
        );
        assert!(!t.contains("vscreen_crank_hz"), "{t}");
    }

    #[test]
    fn live_status_is_exported_with_every_series() {
        let mut w = Watch::new(5.0);
        w.on_status(reply_at(2_000_000_000, &[(FaultCode::BusOff, 10)]));
        let t = render(&w);
        assert_eq!(value(&t, "vscreen_up"), Some(1.0));
        assert_eq!(value(&t, "vscreen_crank_hz"), Some(5.0));
        assert_eq!(value(&t, "vscreen_state{state=\"idle\"}"), Some(1.0));
        assert_eq!(value(&t, "vscreen_state{state=\"running\"}"), Some(0.0));
        assert_eq!(
            value(&t, "vscreen_faults_total{kind=\"bus_off\"}"),
            Some(1.0)
        );
        assert_eq!(
            value(&t, "vscreen_faults_total{kind=\"overspeed\"}"),
            Some(0.0)
        );
        for name in [
            "vscreen_peak_acc_g",
            "vscreen_torque_nm",
            "vscreen_overruns_total",
            "vscreen_ticks_total",
            "vscreen_residual_rad_s",
            "vscreen_frames_total{dir=\"tx\"}",
            "vscreen_frames_total{dir=\"rx\"}",
            "vscreen_frames_total{dir=\"rejected\"}",
            "vscreen_loop_jitter_seconds_bucket{le=\"+Inf\"}",
            "vscreen_loop_jitter_seconds_sum",
            "vscreen_loop_jitter_seconds_count",
        ] {
            assert!(value(&t, name).is_some(), "{name} missing in\n{t}");
        }
        // every family declared once, each sample line is `name{labels} value`
        let types = t.lines().filter(|l| l.starts_with("# TYPE ")).count();
        let helps = t.lines().filter(|l| l.starts_with("# HELP ")).count();
        assert_eq!(types, helps);
    }

    #[test]
    fn jitter_buckets_are_cumulative_and_end_at_the_count() {
        let mut w = Watch::new(5.0);
        let mut r = reply_at(1, &[]);
        r.status.jitter.count = 7;
        r.status.jitter.sum_ns = 3_500_000;
        r.status.jitter.le_counts = [1, 2, 3, 4, 5, 6, 6, 6, 6, 7, 7, 7, 7, 7];
        w.on_status(r);
        let t = render(&w);
        assert_eq!(
            value(&t, "vscreen_loop_jitter_seconds_bucket{le=\"1e-5\"}"),
            Some(1.0)
        );
        assert_eq!(
            value(&t, "vscreen_loop_jitter_seconds_bucket{le=\"0.001\"}"),
            Some(6.0)
        );
        assert_eq!(value(&t, "vscreen_loop_jitter_seconds_count"), Some(7.0));
        assert_eq!(value(&t, "vscreen_loop_jitter_seconds_sum"), Some(0.0035));
    }

    #[test]
    fn numbers_are_short_and_special_values_spelled_as_prometheus_does() {
        assert_eq!(num(5e-324), "5e-324");
        assert_eq!(num(f64::NAN), "NaN");
        assert_eq!(num(f64::INFINITY), "+Inf");
        assert_eq!(num(0.25), "0.25");
    }
}
