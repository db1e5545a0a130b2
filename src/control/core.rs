//! The control step: one tick's decisions as a pure function of the state kept
//! here, the measurements handed in and the active profile.
//!
//! [`ControlCore`] knows no bus and no clock: the daemon feeds it the drive's
//! messages as they arrive ([`ControlCore::on_encoder`], [`ControlCore::on_heartbeat`],
//! [`ControlCore::on_bus_fault`]), then calls [`ControlCore::step`] once per tick
//! with the time, and turns the returned [`StepOutput`] into frames. Each step:
//!
//! 1. estimates the crank state from the newest encoder sample (age-compensated);
//! 2. applies an operator command to the state machine ([`SafetyState`]);
//! 3. computes the torque from the profile (or zero) with all limits;
//! 4. predicts with the model: the crank acceleration under that torque and the
//!    platform's motion, and updates the residual monitor;
//! 5. checks every fault condition; a fault zeroes this tick's torque and asks
//!    for the axis to be idled, then latches.
//!
//! Every function here is on the hot path: bounded time, no allocation.

use super::dynamics::{CrankDynamics, PlatformMotion};
use super::estimator::{
    CountError, CrankEstimator, CrankState, EncoderCountSample, EncoderSample, EstimateError,
};
use super::fault::{FaultCode, FaultHistory, LimitFlags};
use super::law::{LawInput, TorqueLaw};
use super::params::ControlParams;
use super::profile::{ProfileError, TorqueProfile};
use super::residual::{ResidualMonitor, ResidualSettings, ResidualVerdict};
use super::safety::SafetyState;

/// An operator command taken at a tick boundary.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Command {
    /// Idle -> Arming -> Running (or Stopping -> Running).
    Start,
    /// Running -> Stopping -> Idle (or Arming -> Idle).
    Stop,
    /// Fault -> Idle, clearing the drive's errors.
    FaultReset,
}

/// The drive's axis state as far as the loop cares.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DriveState {
    /// Axis idle (no torque).
    Idle,
    /// Closed-loop control (applies torque commands).
    ClosedLoop,
    /// Anything else (calibration, startup sequence...), with the raw state number.
    Other(u8),
}

/// The drive's heartbeat.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Heartbeat {
    /// Axis state.
    pub state: DriveState,
    /// Axis error bits (0: none).
    pub axis_error: u32,
    /// True if `axis_error` is the watchdog's bit alone (WATCHDOG_TIMER_EXPIRED:
    /// 0x800 on 0.5.x, 0x100_0000 on 0.6.x): what a drive shows when no master was
    /// talking to it, e.g. after its boot or a daemon restart. See [`ControlCore::step`]'s
    /// pre-arm policy.
    pub watchdog_only: bool,
    /// When it arrived, loop clock ns.
    pub rx_ns: u64,
}

/// Requests to the drive this tick, sent after the torque command in this order:
/// clear errors, configure (torque control mode and limits), closed loop, idle.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DriveActions {
    /// Clear the drive's errors.
    pub clear_errors: bool,
    /// Set torque control mode (passthrough input) and the drive's limits.
    pub configure: bool,
    /// Request closed-loop control.
    pub closed_loop: bool,
    /// Request axis idle.
    pub idle: bool,
}

/// Whether the drive confirmed the last axis-idle request.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum IdleConfirmation {
    /// No heartbeat since the request says IDLE yet, and the wait is not over.
    Pending,
    /// A heartbeat received after the request reported IDLE.
    Confirmed {
        /// From the request to that heartbeat, ns.
        after_ns: u64,
    },
    /// `stop.confirm_timeout_s` passed without such a heartbeat.
    NotConfirmed,
}

/// What one step decided.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepOutput {
    /// State after the step.
    pub state: SafetyState,
    /// Torque to command at R1 (crank), N*m. Zero unless Running or Stopping.
    pub torque_nm: f64,
    /// Drive requests.
    pub actions: DriveActions,
    /// A fault latched during this step.
    pub new_fault: Option<FaultCode>,
    /// The reply to the command given to this step (accepted, message).
    pub reply: Option<(bool, &'static str)>,
    /// Limits that acted.
    pub limits: LimitFlags,
    /// Crank state estimate (zero until a sample arrived).
    pub crank: CrankState,
    /// Model's crank acceleration under the commanded torque, rad/s^2.
    pub qdd_pred_rad_s2: f64,
    /// Model's platform motion at the estimated crank state.
    pub platform: PlatformMotion,
    /// Measured minus predicted crank speed, rad/s.
    pub residual_rad_s: f64,
    /// Load torque the model does not know, as the observer estimates it, N*m.
    pub load_nm: f64,
    /// The drive's watchdog-only error was cleared this step (pre-arm policy): its bits.
    pub watchdog_cleared: Option<u32>,
    /// Speed reference, rad/s (NaN when not in a speed mode).
    pub speed_ref_rad_s: f64,
    /// Feedforward torque (speed modes), N*m.
    pub feedforward_nm: f64,
}

/// The control step's whole state.
#[derive(Clone, Debug)]
pub struct ControlCore<D> {
    params: ControlParams,
    model: D,
    estimator: CrankEstimator,
    law: TorqueLaw,
    residual: ResidualMonitor,
    state: SafetyState,
    state_since_ns: u64,
    fault: Option<FaultCode>,
    history: FaultHistory,
    heartbeat: Option<Heartbeat>,
    pending_bus_fault: Option<FaultCode>,
    watch_start_ns: Option<u64>,
    reset_ns: Option<u64>,
    last_step_ns: Option<u64>,
    last_idle_request_ns: u64,
    watchdog_clears: u64,
    prev_torque_nm: f64,
    /// Torques commanded 1, 2, 3, 4 ticks ago, N*m (the residual's delay model).
    torque_hist_nm: [f64; 4],
    prev_qdd_pred_rad_s2: f64,
    last_crank: Option<CrankState>,
    inertia_kg_m2: f64,
}

/// Mean crank inertia of `model` over a turn, kg*m^2 (from the inverse model:
/// the torque per unit acceleration). Start-up only.
fn mean_inertia<D: CrankDynamics>(model: &D) -> f64 {
    let n = 36;
    let mut sum = 0.0;
    let mut k = 0;
    for i in 0..n {
        let q = core::f64::consts::TAU * i as f64 / n as f64;
        if let (Ok(a), Ok(b)) = (model.inverse(q, 1.0, 1.0), model.inverse(q, 1.0, 0.0)) {
            if (a - b).is_finite() && a - b > 0.0 {
                sum += a - b;
                k += 1;
            }
        }
    }
    if k == 0 {
        1e-3
    } else {
        sum / k as f64
    }
}

/// Hot path: the mean torque in force over the coming loop period when each
/// command acts `delay_periods` = `n + f` loop periods after its send: the command
/// of `n + 1` ticks ago for the first fraction `f` of the period, then that of `n`
/// ticks ago. `tau_now_nm` is the command about to be sent, `hist_nm[j]` the one of
/// `j + 1` ticks ago; the delay is clamped to the history kept.
pub fn torque_in_force_nm(delay_periods: f64, tau_now_nm: f64, hist_nm: &[f64; 4]) -> f64 {
    let d = delay_periods.clamp(0.0, super::params::MAX_TORQUE_DELAY_PERIODS);
    if d == 0.0 {
        return tau_now_nm;
    }
    let n = d.floor() as usize;
    let f = d - n as f64;
    // tau(j) = the command of j ticks ago (0: now)
    let tau = |j: usize| {
        if j == 0 {
            tau_now_nm
        } else {
            hist_nm[(j - 1).min(3)]
        }
    };
    f * tau(n + 1) + (1.0 - f) * tau(n)
}

impl<D: CrankDynamics> ControlCore<D> {
    /// Hot path: the mean torque in force over the coming loop period
    /// ([`torque_in_force_nm`] with this core's delay and history).
    fn torque_in_force_nm(&self, tau_now_nm: f64) -> f64 {
        torque_in_force_nm(
            self.params.torque_delay_s / self.params.period_s,
            tau_now_nm,
            &self.torque_hist_nm,
        )
    }

    /// A core in Idle with no profile. `params` must have passed [`ControlParams::validate`].
    pub fn new(params: ControlParams, model: D) -> ControlCore<D> {
        let inertia_kg_m2 = mean_inertia(&model);
        ControlCore {
            estimator: CrankEstimator::new(params.encoder),
            params,
            model,
            law: TorqueLaw::new(),
            residual: ResidualMonitor::new(),
            state: SafetyState::Idle,
            state_since_ns: 0,
            fault: None,
            history: FaultHistory::default(),
            heartbeat: None,
            pending_bus_fault: None,
            watch_start_ns: None,
            reset_ns: None,
            last_step_ns: None,
            last_idle_request_ns: 0,
            watchdog_clears: 0,
            prev_torque_nm: 0.0,
            torque_hist_nm: [0.0; 4],
            prev_qdd_pred_rad_s2: 0.0,
            last_crank: None,
            inertia_kg_m2,
        }
    }

    /// Parameters in use.
    pub fn params(&self) -> &ControlParams {
        &self.params
    }
    /// The model in use.
    pub fn model(&self) -> &D {
        &self.model
    }
    /// Current state.
    pub fn state(&self) -> SafetyState {
        self.state
    }
    /// The latched fault, if any.
    pub fn fault(&self) -> Option<FaultCode> {
        self.fault
    }
    /// Fault history.
    pub fn history(&self) -> &FaultHistory {
        &self.history
    }
    /// The active (or stored) profile.
    pub fn profile(&self) -> Option<&TorqueProfile> {
        self.law.profile()
    }
    /// Clear_Errors sent under the pre-arm policy (the drive's watchdog error alone,
    /// while Idle or Arming).
    pub fn watchdog_clears(&self) -> u64 {
        self.watchdog_clears
    }
    /// Whether the drive's heartbeat has confirmed the last axis-idle request (the
    /// end of a stop, or a fault), bounded by `stop.confirm_timeout_s`.
    pub fn idle_confirmation(&self, now_ns: u64) -> IdleConfirmation {
        let asked = self.last_idle_request_ns;
        match self.heartbeat {
            Some(hb) if hb.rx_ns > asked && hb.state == DriveState::Idle => {
                IdleConfirmation::Confirmed {
                    after_ns: hb.rx_ns - asked,
                }
            }
            _ if now_ns.saturating_sub(asked) as f64 * 1e-9
                > self.params.stop.confirm_timeout_s =>
            {
                IdleConfirmation::NotConfirmed
            }
            _ => IdleConfirmation::Pending,
        }
    }
    /// The newest heartbeat.
    pub fn heartbeat(&self) -> Option<Heartbeat> {
        self.heartbeat
    }
    /// The torque commanded last step, N*m.
    pub fn torque_nm(&self) -> f64 {
        self.prev_torque_nm
    }

    /// Hot path: an encoder estimate arrived (0.6.x: position and velocity).
    pub fn on_encoder(&mut self, s: EncoderSample) {
        self.estimator.on_sample(s);
    }

    /// Hot path (0.5.x): a Get_Encoder_Count arrived; the crank angle comes from it
    /// (see [`crate::control::estimator`]).
    pub fn on_encoder_count(&mut self, c: EncoderCountSample) -> Result<(), CountError> {
        self.estimator.on_count(c)
    }

    /// Hot path (0.5.x): a Get_Encoder_Estimates arrived; only its velocity is used.
    pub fn on_encoder_velocity(&mut self, vel_turns_s: f64, rx_ns: u64) {
        self.estimator.on_velocity(vel_turns_s, rx_ns);
    }

    /// The crank estimator (which streams arrived, when).
    pub fn estimator(&self) -> &CrankEstimator {
        &self.estimator
    }

    /// Hot path: a heartbeat arrived.
    pub fn on_heartbeat(&mut self, hb: Heartbeat) {
        match self.heartbeat {
            Some(prev) if prev.rx_ns > hb.rx_ns => {}
            _ => self.heartbeat = Some(hb),
        }
    }

    /// Hot path: the bus reported a condition that is a fault (bus-off, errors).
    /// It latches at the next step.
    pub fn on_bus_fault(&mut self, f: FaultCode) {
        if self.pending_bus_fault.is_none() {
            self.pending_bus_fault = Some(f);
        }
    }

    /// Hot path: switch to `profile` at this tick boundary, bumplessly if running.
    /// A refused profile leaves the active one untouched.
    pub fn apply_profile(
        &mut self,
        profile: TorqueProfile,
        now_ns: u64,
    ) -> Result<&'static str, ProfileError> {
        profile.validate(&self.params.limits)?;
        match self.state {
            SafetyState::Running => {
                let c = self.last_crank.unwrap_or_default();
                self.law.engage(
                    Some(profile),
                    now_ns,
                    c.q_rad,
                    c.qd_rad_s,
                    self.prev_torque_nm,
                    &self.model,
                );
                Ok("profile switched bumplessly while running")
            }
            _ => {
                self.law.set_profile(profile);
                Ok("profile stored; it runs at the next start")
            }
        }
    }

    fn set_state(&mut self, s: SafetyState, now_ns: u64) {
        if s != self.state {
            self.state = s;
            self.state_since_ns = now_ns;
        }
    }

    fn enter_idle(&mut self, now_ns: u64, out: &mut StepOutput) {
        self.law.halt();
        self.residual.reset();
        out.actions.idle = true;
        self.last_idle_request_ns = now_ns;
        self.set_state(SafetyState::Idle, now_ns);
    }

    fn handle_command(
        &mut self,
        cmd: Command,
        now_ns: u64,
        est: Option<CrankState>,
        out: &mut StepOutput,
    ) {
        use SafetyState::*;
        out.reply = Some(match (cmd, self.state) {
            (Command::Start, Idle) => {
                if self.law.profile().is_none() {
                    (false, "no profile loaded: apply one first")
                } else {
                    out.actions.configure = true;
                    out.actions.closed_loop = true;
                    self.set_state(Arming, now_ns);
                    (true, "arming: drive asked for closed-loop torque control")
                }
            }
            (Command::Start, Stopping) => {
                let c = est.unwrap_or_default();
                self.law.engage(
                    None,
                    now_ns,
                    c.q_rad,
                    c.qd_rad_s,
                    self.prev_torque_nm,
                    &self.model,
                );
                self.set_state(Running, now_ns);
                (true, "resumed running from stopping")
            }
            (Command::Start, Arming | Running) => (true, "already started"),
            (Command::Start, Fault) => (false, "fault latched: reset it first"),
            (Command::Stop, Running) => {
                let c = est.unwrap_or_default();
                self.law.begin_stop(
                    now_ns,
                    c.q_rad,
                    c.qd_rad_s,
                    self.prev_torque_nm,
                    &self.params.stop,
                    &self.model,
                );
                self.set_state(Stopping, now_ns);
                (true, "stopping: ramping to rest")
            }
            (Command::Stop, Arming) => {
                self.enter_idle(now_ns, out);
                (true, "arming cancelled; idle")
            }
            (Command::Stop, Stopping) => (true, "already stopping"),
            (Command::Stop, Idle) => (true, "already idle"),
            (Command::Stop, Fault) => (true, "fault latched; axis is idle"),
            (Command::FaultReset, Fault) => {
                self.fault = None;
                self.pending_bus_fault = None;
                self.reset_ns = Some(now_ns);
                out.actions.clear_errors = true;
                self.enter_idle(now_ns, out);
                (true, "fault reset; drive errors cleared; idle")
            }
            (Command::FaultReset, _) => (true, "no fault latched"),
        });
    }

    /// The first fault condition that holds now, if any.
    fn detect_fault(
        &self,
        now_ns: u64,
        est: &Result<CrankState, EstimateError>,
    ) -> Option<FaultCode> {
        if let Some(f) = self.pending_bus_fault {
            return Some(f);
        }
        let p = &self.params;
        let f = &p.faults;
        let watch = self.watch_start_ns.unwrap_or(now_ns);
        let hb_timeout_ns = (f.heartbeat_timeout_s * 1e9) as u64;
        // Encoder: from its last sample, or (none yet) from start-up plus one heartbeat
        // timeout of grace while the drive boots.
        let enc_since = self.estimator.last_rx_ns().unwrap_or(watch + hb_timeout_ns);
        let silent_ns = (f.encoder_silent_periods as f64 * p.period_s * 1e9) as u64;
        if now_ns > enc_since + silent_ns {
            return Some(FaultCode::EncoderSilent);
        }
        let hb_since = self.heartbeat.map(|h| h.rx_ns).unwrap_or(watch);
        if now_ns > hb_since + hb_timeout_ns {
            return Some(FaultCode::HeartbeatLost);
        }
        if let Some(hb) = self.heartbeat {
            let grace_ns = (f.clear_errors_grace_s * 1e9) as u64;
            let fresh = self.reset_ns.is_none_or(|r| hb.rx_ns > r + grace_ns);
            if hb.axis_error != 0 && fresh && !self.watchdog_clearable(hb) {
                return Some(FaultCode::AxisError(hb.axis_error));
            }
            // While driving torque, a heartbeat sent after Running began must say closed loop.
            if self.state.drives_torque()
                && hb.rx_ns > self.state_since_ns
                && hb.state != DriveState::ClosedLoop
            {
                return Some(FaultCode::DriveLeftClosedLoop);
            }
        }
        match est {
            Err(EstimateError::NonFinite) => return Some(FaultCode::NonFinite),
            Ok(c) if c.qd_rad_s.abs() > p.limits.speed_rad_s => return Some(FaultCode::Overspeed),
            _ => {}
        }
        None
    }

    /// The pre-arm policy. A drive nobody talked to for its watchdog timeout latches
    /// WATCHDOG_TIMER_EXPIRED: fw-v0.5.6 checks the watchdog in every state
    /// (`Firmware/MotorControl/main.cpp:416`, `axis.cpp:171-181`), so a 0.5.x drive
    /// shows it after every boot and every daemon restart, before our first frame.
    /// That error alone, while we are Idle or Arming and the drive is not in closed
    /// loop, is cleared with Clear_Errors (logged and counted), not latched as a
    /// fault. Any other error, the watchdog's with another, or any error while
    /// Running or Stopping still latches.
    fn watchdog_clearable(&self, hb: Heartbeat) -> bool {
        hb.watchdog_only
            && matches!(self.state, SafetyState::Idle | SafetyState::Arming)
            && hb.state != DriveState::ClosedLoop
    }

    fn latch(&mut self, f: FaultCode, now_ns: u64, out: &mut StepOutput) {
        self.fault = Some(f);
        self.history.push(f, now_ns);
        self.pending_bus_fault = None;
        out.new_fault = Some(f);
        out.torque_nm = 0.0;
        self.enter_idle(now_ns, out);
        self.set_state(SafetyState::Fault, now_ns);
    }

    /// Hot path: one tick's decisions at `now_ns`, with an optional operator command.
    ///
    /// In order: the crank's state from the encoder; the operator's command; the
    /// pre-arm watchdog policy; the drive's state supervised (arming confirmed or
    /// timed out, a stray closed loop idled); the torque law; the model's prediction
    /// and the residual; the faults, which zero the torque this very tick.
    pub fn step(&mut self, now_ns: u64, cmd: Option<Command>) -> StepOutput {
        let dt_s = self.interval_s(now_ns);
        let mut out = StepOutput::at_rest(self.state);

        let est = self.estimator.estimate(now_ns, self.prev_qdd_pred_rad_s2);
        let crank = est.ok();
        if let Some(c) = crank {
            out.crank = c;
            self.last_crank = Some(c);
        }
        if let Some(c) = cmd {
            self.handle_command(c, now_ns, crank, &mut out);
        }
        self.clear_watchdog_before_arming(now_ns, &mut out);
        self.supervise_drive_state(now_ns, crank, &mut out);
        let law_failed = self.drive_torque(now_ns, dt_s, crank, &mut out);
        let (prediction_failed, residual_fault) = self.predict_and_judge(dt_s, crank, &mut out);
        self.judge_faults(
            now_ns,
            &est,
            law_failed || prediction_failed,
            residual_fault,
            &mut out,
        );

        if !self.state.drives_torque() {
            out.torque_nm = 0.0;
        }
        self.prev_torque_nm = out.torque_nm;
        self.torque_hist_nm.rotate_right(1);
        self.torque_hist_nm[0] = out.torque_nm;
        // The prediction was made under the torque before a fault zeroed it; under zero
        // torque it is not known without another evaluation, and one tick of age
        // compensation with a stale acceleration is harmless.
        self.prev_qdd_pred_rad_s2 = out.qdd_pred_rad_s2;
        out.state = self.state;
        out
    }

    /// The time since the last step, s: the true interval up to 100 ms (a stall shows
    /// as such); beyond that the loop was not running and the integrators must not jump.
    fn interval_s(&mut self, now_ns: u64) -> f64 {
        let dt_s = match self.last_step_ns {
            Some(t) => (now_ns.saturating_sub(t) as f64 * 1e-9).clamp(0.0, 0.1),
            None => self.params.period_s,
        };
        self.last_step_ns = Some(now_ns);
        if self.watch_start_ns.is_none() {
            self.watch_start_ns = Some(now_ns);
        }
        dt_s
    }

    /// Pre-arm policy: the drive's watchdog error alone is cleared, not latched (see
    /// `watchdog_clearable`); once per grace period, as the heartbeats sent before the
    /// drive saw Clear_Errors still carry it.
    fn clear_watchdog_before_arming(&mut self, now_ns: u64, out: &mut StepOutput) {
        let Some(hb) = self.heartbeat else {
            return;
        };
        let grace_ns = (self.params.faults.clear_errors_grace_s * 1e9) as u64;
        let fresh = self.reset_ns.is_none_or(|r| hb.rx_ns > r + grace_ns);
        if hb.axis_error != 0 && fresh && self.watchdog_clearable(hb) {
            out.actions.clear_errors = true;
            out.watchdog_cleared = Some(hb.axis_error);
            self.reset_ns = Some(now_ns);
            self.watchdog_clears += 1;
            if self.state == SafetyState::Arming {
                // The drive refused (or dropped) closed loop while the error was
                // latched: ask again, after the Clear_Errors of this tick.
                out.actions.configure = true;
                out.actions.closed_loop = true;
            }
        }
    }

    /// The drive's state against ours: Arming ends when a heartbeat sent after the
    /// request confirms closed loop (or latches a timeout); at rest, a drive still in
    /// closed loop is asked again to idle (at most every 100 ms).
    fn supervise_drive_state(
        &mut self,
        now_ns: u64,
        crank: Option<CrankState>,
        out: &mut StepOutput,
    ) {
        match self.state {
            SafetyState::Idle | SafetyState::Fault => {
                if let Some(hb) = self.heartbeat {
                    if hb.state == DriveState::ClosedLoop
                        && hb.rx_ns > self.last_idle_request_ns
                        && now_ns > self.last_idle_request_ns + 100_000_000
                    {
                        out.actions.idle = true;
                        self.last_idle_request_ns = now_ns;
                    }
                }
            }
            SafetyState::Arming => {
                let confirmed = self.heartbeat.is_some_and(|hb| {
                    hb.state == DriveState::ClosedLoop && hb.rx_ns >= self.state_since_ns
                });
                if confirmed {
                    let c = crank.unwrap_or_default();
                    self.law
                        .engage(None, now_ns, c.q_rad, c.qd_rad_s, 0.0, &self.model);
                    self.residual.reset();
                    self.set_state(SafetyState::Running, now_ns);
                } else if now_ns.saturating_sub(self.state_since_ns) as f64 * 1e-9
                    > self.params.faults.arming_timeout_s
                {
                    self.latch(FaultCode::ArmingTimeout, now_ns, out);
                }
            }
            SafetyState::Running | SafetyState::Stopping => {}
        }
    }

    /// The torque law while Running or Stopping (and the end of a stop: ramp done and
    /// at rest, or timed out). Returns true when the law's model evaluation failed.
    fn drive_torque(
        &mut self,
        now_ns: u64,
        dt_s: f64,
        crank: Option<CrankState>,
        out: &mut StepOutput,
    ) -> bool {
        let Some(c) = crank.filter(|_| self.state.drives_torque()) else {
            return false;
        };
        let law = self.law.evaluate(
            &LawInput {
                now_ns,
                dt_s,
                // the torque acts where the crank will be when it arrives
                q_rad: c.q_rad + c.qd_rad_s * self.params.torque_delay_s,
                qd_rad_s: c.qd_rad_s,
                prev_torque_nm: self.prev_torque_nm,
            },
            &self.params.limits,
            &self.params.stop,
            &self.model,
        );
        out.torque_nm = law.torque_nm;
        out.limits = law.limits;
        out.speed_ref_rad_s = law.speed_ref_rad_s;
        out.feedforward_nm = law.feedforward_nm;
        if self.state == SafetyState::Stopping {
            let at_rest = law.ramp_done && c.qd_rad_s.abs() < self.params.stop.rest_speed_rad_s;
            let timed_out = now_ns.saturating_sub(self.state_since_ns) as f64 * 1e-9
                > self.params.stop.timeout_s;
            if at_rest || timed_out {
                out.torque_nm = 0.0;
                self.enter_idle(now_ns, out);
            }
        }
        law.model_failed
    }

    /// The model's prediction under the torque in force (the command's delay) plus the
    /// learned load, and, while the
    /// torque is ours, the residual judged on it. Returns (the model failed, the
    /// residual's fault if any).
    fn predict_and_judge(
        &mut self,
        dt_s: f64,
        crank: Option<CrankState>,
        out: &mut StepOutput,
    ) -> (bool, Option<FaultCode>) {
        let Some(c) = crank else {
            return (false, None);
        };
        let load = if self.state.drives_torque() {
            self.residual.load_nm()
        } else {
            0.0
        };
        let tau_in_force = self.torque_in_force_nm(out.torque_nm);
        let (qdd, platform) = match self.model.forward(c.q_rad, c.qd_rad_s, tau_in_force + load) {
            Ok((qdd, platform)) if qdd.is_finite() => (qdd, platform),
            _ => return (true, None),
        };
        out.qdd_pred_rad_s2 = qdd;
        out.platform = platform;
        if !self.state.drives_torque() {
            return (false, None);
        }
        let period_s = self.params.period_s;
        let f = &self.params.faults;
        let settings = ResidualSettings {
            time_constant_s: f.residual_time_constant_s,
            load_time_constant_s: f.load_time_constant_s,
            inertia_kg_m2: self.inertia_kg_m2,
            bound_rad_s: f
                .residual_bound_by_speed
                .at(c.qd_rad_s)
                .unwrap_or(f.residual_bound_rad_s + f.residual_bound_per_rad_s * c.qd_rad_s.abs()),
            mean_bound_rad_s: f
                .residual_mean_bound_by_speed
                .at(c.qd_rad_s)
                .unwrap_or(f64::INFINITY),
            load_bound_nm: f.load_bound_nm,
            persistence_s: f.residual_persistence_s,
        };
        // Judge the residual on fresh data on schedule only: after a stall of the loop
        // (more than 3 periods since the last tick) or of the encoder stream (a sample
        // older than half the silence allowed) resynchronize; the silent-encoder fault
        // covers the latter.
        let stale = c.age_ns as f64 * 1e-9 > 0.5 * f.encoder_silent_periods as f64 * period_s;
        let verdict = if dt_s > 3.0 * period_s || stale {
            self.residual.resync(c.qd_rad_s);
            ResidualVerdict::Ok
        } else {
            self.residual.update(c.qd_rad_s, qdd, dt_s, &settings)
        };
        out.residual_rad_s = self.residual.residual_rad_s();
        out.load_nm = self.residual.load_nm();
        let fault = match verdict {
            ResidualVerdict::Ok => None,
            ResidualVerdict::Residual => Some(FaultCode::ModelResidual),
            ResidualVerdict::Overload => Some(FaultCode::Overload),
        };
        (false, fault)
    }

    /// Faults, in order of precedence: what the drive and the encoder show, a model or
    /// torque that is not finite, then the residual's. A latch zeroes the torque now.
    fn judge_faults(
        &mut self,
        now_ns: u64,
        est: &Result<CrankState, EstimateError>,
        model_failed: bool,
        residual_fault: Option<FaultCode>,
        out: &mut StepOutput,
    ) {
        if self.state == SafetyState::Fault {
            self.pending_bus_fault = None;
            return;
        }
        let fault = self
            .detect_fault(now_ns, est)
            .or(if model_failed || !out.torque_nm.is_finite() {
                Some(FaultCode::NonFinite)
            } else {
                None
            })
            .or(residual_fault);
        if let Some(f) = fault {
            self.latch(f, now_ns, out);
        }
    }
}

impl StepOutput {
    /// A step's output before anything is decided: zero torque, no actions.
    fn at_rest(state: SafetyState) -> StepOutput {
        StepOutput {
            state,
            torque_nm: 0.0,
            actions: DriveActions::default(),
            new_fault: None,
            reply: None,
            limits: LimitFlags::none(),
            crank: CrankState::default(),
            qdd_pred_rad_s2: 0.0,
            platform: PlatformMotion::default(),
            residual_rad_s: 0.0,
            load_nm: 0.0,
            watchdog_cleared: None,
            speed_ref_rad_s: f64::NAN,
            feedforward_nm: 0.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::dynamics::ConstantInertia;
    use crate::control::profile::ProfileLimits;

    const J: ConstantInertia = ConstantInertia {
        inertia_kg_m2: 2e-3,
        load_nm: 0.0,
    };
    const MS: u64 = 1_000_000;
    /// fw-v0.5.6 `Axis::ERROR_WATCHDOG_TIMER_EXPIRED` (odrive-interface.yaml, Axis.Error).
    const WATCHDOG_V05: u32 = 0x800;

    /// A drive that follows requests at once, on a crank with inertia J and friction.
    struct Rig {
        core: ControlCore<ConstantInertia>,
        t_ns: u64,
        q: f64,
        qd: f64,
        drive: DriveState,
        axis_error: u32,
        encoder_on: bool,
        extra_load_nm: f64,
    }

    impl Rig {
        fn new() -> Rig {
            let mut core = ControlCore::new(ControlParams::at_rate_hz(1000.0), J);
            let p = TorqueProfile::speed_hold(
                "t",
                2.0,
                0.5,
                ProfileLimits {
                    torque_nm: 0.5,
                    speed_rad_s: 60.0,
                },
            );
            core.apply_profile(p, 0).unwrap();
            Rig {
                core,
                t_ns: 0,
                q: 0.0,
                qd: 0.0,
                drive: DriveState::Idle,
                axis_error: 0,
                encoder_on: true,
                extra_load_nm: 0.0,
            }
        }
        fn tick(&mut self, cmd: Option<Command>) -> StepOutput {
            if self.encoder_on {
                self.core.on_encoder(EncoderSample {
                    pos_turns: self.q / core::f64::consts::TAU,
                    vel_turns_s: self.qd / core::f64::consts::TAU,
                    rx_ns: self.t_ns,
                });
            }
            if self.t_ns.is_multiple_of(10 * MS) {
                self.core.on_heartbeat(Heartbeat {
                    state: self.drive,
                    axis_error: self.axis_error,
                    watchdog_only: self.axis_error == WATCHDOG_V05,
                    rx_ns: self.t_ns,
                });
            }
            let out = self.core.step(self.t_ns, cmd);
            if out.actions.clear_errors {
                self.axis_error = 0;
            }
            if out.actions.closed_loop && self.axis_error == 0 {
                self.drive = DriveState::ClosedLoop;
            }
            if out.actions.idle {
                self.drive = DriveState::Idle;
            }
            let tau = if self.drive == DriveState::ClosedLoop {
                out.torque_nm
            } else {
                0.0
            };
            let qdd =
                (tau - 0.001 * self.qd - self.extra_load_nm * self.qd.signum()) / J.inertia_kg_m2;
            self.qd += qdd * 1e-3;
            self.q += self.qd * 1e-3;
            self.t_ns += MS;
            out
        }
        fn run(&mut self, ms: u64) -> StepOutput {
            let mut last = self.tick(None);
            for _ in 1..ms {
                last = self.tick(None);
            }
            last
        }
    }

    #[test]
    fn start_arms_runs_and_stops_enter_idle() {
        let mut r = Rig::new();
        r.run(50);
        assert_eq!(r.core.state(), SafetyState::Idle);
        let o = r.tick(Some(Command::Start));
        assert!(o.reply.unwrap().0);
        assert!(o.actions.configure && o.actions.closed_loop);
        assert_eq!(o.state, SafetyState::Arming);
        r.run(20);
        assert_eq!(r.core.state(), SafetyState::Running);
        r.run(2000);
        assert!(
            (r.qd - 2.0 * core::f64::consts::TAU).abs() < 0.1,
            "qd {}",
            r.qd
        );
        r.tick(Some(Command::Stop));
        assert_eq!(r.core.state(), SafetyState::Stopping);
        r.run(3000);
        assert_eq!(r.core.state(), SafetyState::Idle);
        assert_eq!(r.drive, DriveState::Idle);
        assert!(r.qd.abs() < 0.5);
    }

    #[test]
    fn fault_zeroes_torque_same_tick_and_latches_until_reset() {
        let mut r = Rig::new();
        r.run(10);
        r.tick(Some(Command::Start));
        r.run(1000);
        assert_eq!(
            r.core.state(),
            SafetyState::Running,
            "{:?} {:?}",
            r.core.fault(),
            r.core.history().last()
        );
        r.axis_error = 0x100;
        // The next heartbeat (within 10 ms) carries the error.
        let mut faulted_at = None;
        for k in 0..20 {
            let o = r.tick(None);
            if let Some(f) = o.new_fault {
                assert_eq!(f, FaultCode::AxisError(0x100));
                assert_eq!(o.torque_nm, 0.0);
                assert!(o.actions.idle);
                faulted_at = Some(k);
                break;
            }
            assert!(o.torque_nm != 0.0);
        }
        assert!(faulted_at.is_some());
        let o = r.run(500);
        assert_eq!(o.state, SafetyState::Fault);
        assert_eq!(o.torque_nm, 0.0);
        assert!(!r.tick(Some(Command::Start)).reply.unwrap().0);
        let o = r.tick(Some(Command::FaultReset));
        assert!(o.actions.clear_errors);
        assert_eq!(o.state, SafetyState::Idle);
        r.run(100);
        assert_eq!(r.core.state(), SafetyState::Idle, "{:?}", r.core.fault());
        assert_eq!(r.core.history().total(), 1);
    }

    #[test]
    fn encoder_silence_faults_after_configured_periods() {
        let mut r = Rig::new();
        r.run(10);
        r.tick(Some(Command::Start));
        r.run(500);
        r.encoder_on = false;
        let mut n = 0;
        loop {
            n += 1;
            let o = r.tick(None);
            if o.new_fault.is_some() {
                assert_eq!(o.new_fault, Some(FaultCode::EncoderSilent));
                assert_eq!(o.torque_nm, 0.0);
                break;
            }
            assert!(n < 10);
        }
        // Last sample at t0 (the last tick with the encoder on): the tick at t0 + 5 ms
        // is exactly 5 periods of silence, the one at t0 + 6 ms is more than 5.
        assert_eq!(n, 6);
    }

    /// The torque in force over a period, by hand: commands 4 (now), 3, 2, 1, 0.
    #[test]
    fn the_torque_in_force_follows_the_delay() {
        let hist = [3.0, 2.0, 1.0, 0.0];
        assert_eq!(torque_in_force_nm(0.0, 4.0, &hist), 4.0);
        assert_eq!(torque_in_force_nm(1.0, 4.0, &hist), 3.0);
        // 0.25 period late: the previous command for the first quarter
        assert!((torque_in_force_nm(0.25, 4.0, &hist) - (0.25 * 3.0 + 0.75 * 4.0)).abs() < 1e-12);
        assert!((torque_in_force_nm(1.75, 4.0, &hist) - (0.75 * 2.0 + 0.25 * 3.0)).abs() < 1e-12);
        assert_eq!(torque_in_force_nm(3.0, 4.0, &hist), 1.0);
        // beyond the history: clamped to 3 periods
        assert_eq!(torque_in_force_nm(9.0, 4.0, &hist), 1.0);
        // and the config refuses more than 3 periods, naming the field
        let mut p = ControlParams::at_rate_hz(1000.0);
        p.torque_delay_s = 0.0031;
        let e = p.validate().unwrap_err().to_string();
        assert!(e.contains("model.torque_delay_s"), "{e}");
        p.torque_delay_s = 0.003;
        p.validate().unwrap();
    }

    #[test]
    fn jam_is_a_residual_fault() {
        let mut r = Rig::new();
        r.run(10);
        r.tick(Some(Command::Start));
        r.run(1500);
        assert_eq!(r.core.state(), SafetyState::Running);
        r.extra_load_nm = 0.4; // friction rises toward a stall
        let o = r.run(600);
        assert!(
            matches!(
                r.core.fault(),
                Some(FaultCode::ModelResidual | FaultCode::Overload)
            ),
            "{o:?}"
        );
        assert_eq!(o.torque_nm, 0.0);
    }

    /// A 0.5.x drive comes up with its watchdog error latched (nobody talked to it
    /// since boot): cleared before arming, counted, never a fault; then it runs.
    #[test]
    fn watchdog_error_alone_is_cleared_before_arming() {
        let mut r = Rig::new();
        r.axis_error = WATCHDOG_V05;
        let mut cleared = 0;
        for _ in 0..30 {
            let o = r.tick(None);
            cleared += o.actions.clear_errors as u32;
            assert_eq!(o.new_fault, None);
        }
        assert_eq!(cleared, 1, "one Clear_Errors for one latched error");
        assert_eq!(r.core.watchdog_clears(), 1);
        assert_eq!(r.core.state(), SafetyState::Idle);
        // It comes back (the daemon restarted, say) while Arming: cleared, closed loop asked again.
        r.axis_error = WATCHDOG_V05;
        r.tick(Some(Command::Start));
        r.run(100);
        assert_eq!(r.core.fault(), None);
        assert_eq!(r.core.state(), SafetyState::Running);
        assert_eq!(r.core.watchdog_clears(), 2);
    }

    #[test]
    fn watchdog_error_with_another_or_while_running_latches() {
        let mut r = Rig::new();
        r.axis_error = WATCHDOG_V05 | 0x40; // + MOTOR_FAILED
        r.run(30);
        assert_eq!(
            r.core.fault(),
            Some(FaultCode::AxisError(WATCHDOG_V05 | 0x40))
        );
        assert_eq!(r.core.watchdog_clears(), 0);

        let mut r = Rig::new();
        r.tick(Some(Command::Start));
        r.run(100);
        assert_eq!(r.core.state(), SafetyState::Running);
        r.axis_error = WATCHDOG_V05;
        r.drive = DriveState::Idle; // the drive disarmed on it
        r.run(30);
        assert_eq!(r.core.fault(), Some(FaultCode::AxisError(WATCHDOG_V05)));
        assert_eq!(r.core.watchdog_clears(), 0);
    }

    /// A stop is confirmed by a heartbeat that reports IDLE after the idle request,
    /// and said not to be when none comes within `stop.confirm_timeout_s`.
    #[test]
    fn idle_request_is_confirmed_by_the_heartbeat_or_not_within_the_bound() {
        let mut r = Rig::new();
        r.tick(Some(Command::Start));
        r.run(200);
        assert_eq!(r.core.state(), SafetyState::Running);
        let asked = r.t_ns;
        let o = r.tick(Some(Command::Stop)); // stopping; the rig follows requests at once
        assert_eq!(o.state, SafetyState::Stopping);
        let mut confirmed_at = None;
        for _ in 0..5000 {
            r.tick(None);
            if let IdleConfirmation::Confirmed { after_ns } = r.core.idle_confirmation(r.t_ns) {
                confirmed_at = Some(after_ns);
                break;
            }
        }
        let after = confirmed_at.expect("no confirmation");
        // The rig sends a heartbeat every 10 ms: confirmed within one period.
        assert!(after <= 10 * MS, "{after}");
        assert!(r.t_ns > asked);

        // A drive that stays in closed loop (its heartbeat says so) is not confirmed.
        let mut core = ControlCore::new(ControlParams::at_rate_hz(1000.0), J);
        core.on_heartbeat(Heartbeat {
            state: DriveState::ClosedLoop,
            axis_error: 0,
            watchdog_only: false,
            rx_ns: 0,
        });
        let mut o = core.step(MS, Some(Command::FaultReset)); // no fault: a no-op reply
        assert_eq!(o.reply.map(|r| r.0), Some(true));
        o = core.step(2 * MS, Some(Command::Stop));
        assert_eq!(o.state, SafetyState::Idle);
        // The idle request time is the last enter_idle (here: none since start, t = 0).
        assert_eq!(core.idle_confirmation(50 * MS), IdleConfirmation::Pending);
        core.on_heartbeat(Heartbeat {
            state: DriveState::ClosedLoop,
            axis_error: 0,
            watchdog_only: false,
            rx_ns: 60 * MS,
        });
        assert_eq!(core.idle_confirmation(99 * MS), IdleConfirmation::Pending);
        assert_eq!(
            core.idle_confirmation(101 * MS),
            IdleConfirmation::NotConfirmed
        );
    }

    #[test]
    fn arming_times_out_when_drive_refuses() {
        let mut r = Rig::new();
        r.axis_error = 0; // closed loop will be refused because we keep it erroring below
        r.run(10);
        r.tick(Some(Command::Start));
        r.drive = DriveState::Idle;
        // Make the rig ignore the closed-loop request.
        for _ in 0..1100 {
            let o = r.core.step(r.t_ns, None);
            r.core.on_encoder(EncoderSample {
                pos_turns: 0.0,
                vel_turns_s: 0.0,
                rx_ns: r.t_ns,
            });
            r.core.on_heartbeat(Heartbeat {
                state: DriveState::Idle,
                axis_error: 0,
                watchdog_only: false,
                rx_ns: r.t_ns,
            });
            r.t_ns += MS;
            if o.new_fault.is_some() {
                assert_eq!(o.new_fault, Some(FaultCode::ArmingTimeout));
                return;
            }
        }
        panic!("no arming timeout");
    }

    #[test]
    fn refused_profile_leaves_active_one() {
        let mut r = Rig::new();
        let bad = TorqueProfile::speed_hold(
            "bad",
            20.0,
            0.5,
            ProfileLimits {
                torque_nm: 0.5,
                speed_rad_s: 60.0,
            },
        );
        assert_eq!(
            r.core.apply_profile(bad, 0),
            Err(ProfileError::SpeedAboveLimit)
        );
        assert_eq!(r.core.profile().unwrap().name.as_str(), "t");
    }
}
