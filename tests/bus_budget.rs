//! The demo's measured bus load agrees with the configuration's worst-case budget.
//!
//! The in-process bus books every frame for its worst-case stuffed length (the same
//! Davis et al. bit count `config::bus_budget` plans with), so over a simulated demo
//! the measured load is the planned schedule plus the few one-off frames of arming
//! and stopping (a dozen frames in 20 s, ~0.01 % of the bus).

use vscreen::app::demo::{run_demo, Args};
use vscreen::config::bus_budget;
use vscreen::daemon::sim::daemon_config_for_sim;

#[test]
fn demo_bus_load_matches_the_budget_at_1_and_4_khz() {
    for (rate_hz, planned_by_hand) in [(1000, 33.35), (4000, 61.85)] {
        let s = run_demo(&Args {
            seconds: 20.0,
            simulated: true,
            rate_hz,
            ..Args::default()
        })
        .expect("simulated demo");
        assert!(s.faults.is_empty(), "{rate_hz} Hz: faults {:?}", s.faults);
        let planned = bus_budget::load_percent(&daemon_config_for_sim(rate_hz));
        assert!((planned - planned_by_hand).abs() < 1e-9, "{planned}");
        eprintln!(
            "{rate_hz} Hz: measured {:.4} %, planned {planned:.4} %",
            s.bus_load_percent
        );
        assert!(
            (s.bus_load_percent - planned).abs() < 0.05,
            "{rate_hz} Hz: demo measured {:.4} %, budget {planned:.4} %",
            s.bus_load_percent
        );
    }
}
