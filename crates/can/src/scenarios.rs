//! Protocol scenarios written against [`CanBus`] only, so the same function runs on the
//! in-process bus here (`tests/scenarios_vbus.rs`) and on SocketCAN (two sockets on `vcan0`)
//! in the VM test of the real SocketCAN path.
//!
//! Each scenario takes the endpoints and a `wait` callback called between polls: advance a
//! [`SimClock`](crate::SimClock), sleep a little, or do nothing. A scenario polls at most
//! [`MAX_POLLS`] times for each expected frame before failing with
//! [`ScenarioError::Timeout`]. Each returns `Ok(())` or a [`ScenarioError`] that says which
//! step failed and what arrived instead.
//!
//! On a real kernel, two sockets on one interface play the two nodes (a socket does not
//! receive its own frames, exactly like two virtual-bus endpoints):
//!
//! ```no_run
//! use std::time::Duration;
//! use vscreen_can::cansimple::NodeId;
//! use vscreen_can::scenarios;
//! use vscreen_can::socketcan_bus::SocketCanBus;
//!
//! let mut master = SocketCanBus::open("vcan0")?;
//! let mut drive = SocketCanBus::open("vcan0")?;
//! let mut monitor = SocketCanBus::open("vcan0")?;
//! let mut wait = || std::thread::sleep(Duration::from_micros(20));
//! let node = NodeId::new(3).unwrap();
//! scenarios::request_reply(&mut master, &mut drive, node, &mut wait)?;
//! scenarios::torque_stream(&mut master, &mut drive, node, 50, &mut wait)?;
//! scenarios::heartbeat_broadcast(&mut drive, &mut master, &mut monitor, node, &mut wait)?;
//! scenarios::telemetry_coexists(&mut master, &mut drive, &mut wait)?;
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use crate::bus::{BusError, CanBus, Received, Rx};
use crate::cansimple::{self, AxisError, AxisState, CmdId, Heartbeat, Message, NodeId};
use crate::frame::Frame;
use crate::telemetry;
use thiserror::Error;

/// Polls per expected frame before a scenario gives up.
pub const MAX_POLLS: usize = 100_000;

/// A scenario step failed.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum ScenarioError {
    /// Nothing arrived in time.
    #[error("scenario step `{step}`: nothing received after {MAX_POLLS} polls")]
    Timeout {
        /// The step.
        step: &'static str,
    },
    /// The bus reported an error.
    #[error("scenario step `{step}`: bus error: {source}")]
    Bus {
        /// The step.
        step: &'static str,
        /// The error.
        #[source]
        source: BusError,
    },
    /// Something other than what the step expected arrived.
    #[error("scenario step `{step}`: expected {expected}, got {got}")]
    Unexpected {
        /// The step.
        step: &'static str,
        /// What was expected.
        expected: String,
        /// What arrived.
        got: String,
    },
}

fn send<B: CanBus + ?Sized>(
    bus: &mut B,
    f: &Frame,
    step: &'static str,
) -> Result<(), ScenarioError> {
    bus.try_send(f)
        .map_err(|source| ScenarioError::Bus { step, source })
}

/// Wait for the next *frame* (bus events are skipped: a real bus may report error-warning
/// transitions at any time).
fn recv_frame<B: CanBus + ?Sized>(
    bus: &mut B,
    wait: &mut dyn FnMut(),
    step: &'static str,
) -> Result<Received, ScenarioError> {
    for _ in 0..MAX_POLLS {
        match bus.try_recv() {
            Ok(Some(Rx::Frame(r))) => return Ok(r),
            Ok(Some(Rx::Event(_))) => continue,
            Ok(None) => wait(),
            Err(source) => return Err(ScenarioError::Bus { step, source }),
        }
    }
    Err(ScenarioError::Timeout { step })
}

/// Poll `polls` times and fail if any frame arrives.
fn expect_silence<B: CanBus + ?Sized>(
    bus: &mut B,
    wait: &mut dyn FnMut(),
    polls: usize,
    step: &'static str,
) -> Result<(), ScenarioError> {
    for _ in 0..polls {
        match bus.try_recv() {
            Ok(Some(Rx::Frame(r))) => {
                return Err(ScenarioError::Unexpected {
                    step,
                    expected: "no frame".into(),
                    got: format!("{:?}", r.frame),
                })
            }
            Ok(_) => wait(),
            Err(source) => return Err(ScenarioError::Bus { step, source }),
        }
    }
    Ok(())
}

fn expect_msg(
    r: &Received,
    want: (NodeId, Message),
    step: &'static str,
) -> Result<(), ScenarioError> {
    let got = cansimple::decode(&r.frame, Default::default());
    if got != Ok(want) {
        return Err(ScenarioError::Unexpected {
            step,
            expected: format!("{want:?}"),
            got: format!("{got:?} from {:?}", r.frame),
        });
    }
    Ok(())
}

/// The reply [`request_reply`] expects: 1.25 rad, -30 rad/s.
fn expected_estimates() -> Message {
    Message::EncoderEstimates(cansimple::EncoderEstimates::from_rad(1.25, -30.0))
}

fn master_sends_request<M: CanBus + ?Sized>(
    master: &mut M,
    node_id: NodeId,
) -> Result<(), ScenarioError> {
    let req = Message::Request(CmdId::GetEncoderEstimates);
    send(
        master,
        &cansimple::encode(node_id, &req),
        "master sends RTR",
    )
}

fn master_receives_reply<M: CanBus + ?Sized>(
    master: &mut M,
    node_id: NodeId,
    wait: &mut dyn FnMut(),
) -> Result<(), ScenarioError> {
    let r = recv_frame(master, wait, "master receives reply")?;
    expect_msg(&r, (node_id, expected_estimates()), "master decodes reply")
}

/// Master half of [`request_reply`], for running the two sides in different threads or
/// processes: send the RTR, wait for the drive's answer.
pub fn request_reply_master_side<M: CanBus + ?Sized>(
    master: &mut M,
    node_id: NodeId,
    wait: &mut dyn FnMut(),
) -> Result<(), ScenarioError> {
    master_sends_request(master, node_id)?;
    master_receives_reply(master, node_id, wait)
}

/// Drive half of [`request_reply`]: wait for the RTR, check it, answer with the estimates.
pub fn request_reply_drive_side<D: CanBus + ?Sized>(
    drive: &mut D,
    node_id: NodeId,
    wait: &mut dyn FnMut(),
) -> Result<(), ScenarioError> {
    let r = recv_frame(drive, wait, "drive receives RTR")?;
    if !r.frame.is_remote() {
        return Err(ScenarioError::Unexpected {
            step: "drive receives RTR",
            expected: "a remote frame".into(),
            got: format!("{:?}", r.frame),
        });
    }
    expect_msg(
        &r,
        (node_id, Message::Request(CmdId::GetEncoderEstimates)),
        "drive decodes RTR",
    )?;
    send(
        drive,
        &cansimple::encode(node_id, &expected_estimates()),
        "drive replies",
    )
}

/// The master asks `node_id` for its encoder estimates with an RTR frame; the drive side
/// answers; the master decodes the answer. Also checks the drive does not hear its own reply.
pub fn request_reply<M: CanBus + ?Sized, D: CanBus + ?Sized>(
    master: &mut M,
    drive: &mut D,
    node_id: NodeId,
    wait: &mut dyn FnMut(),
) -> Result<(), ScenarioError> {
    master_sends_request(master, node_id)?;
    request_reply_drive_side(drive, node_id, wait)?;
    master_receives_reply(master, node_id, wait)?;
    expect_silence(drive, wait, 16, "drive does not hear its own reply")
}

/// The master streams `n` torque commands; the drive receives all of them, in order, with
/// the exact values (f32 on the wire), and receive timestamps never go backwards.
pub fn torque_stream<M: CanBus + ?Sized, D: CanBus + ?Sized>(
    master: &mut M,
    drive: &mut D,
    node_id: NodeId,
    n: usize,
    wait: &mut dyn FnMut(),
) -> Result<(), ScenarioError> {
    let torque = |i: usize| (i as f64 * 1e-3 - 0.05) as f32;
    for i in 0..n {
        let m = Message::SetInputTorque {
            torque_nm: torque(i),
        };
        send(
            master,
            &cansimple::encode(node_id, &m),
            "master sends torque",
        )?;
    }
    let mut last_ts = 0u64;
    for i in 0..n {
        let r = recv_frame(drive, wait, "drive receives torque")?;
        expect_msg(
            &r,
            (
                node_id,
                Message::SetInputTorque {
                    torque_nm: torque(i),
                },
            ),
            "torque in order",
        )?;
        if r.timestamp_ns < last_ts {
            return Err(ScenarioError::Unexpected {
                step: "timestamps monotonic",
                expected: format!(">= {last_ts} ns"),
                got: format!("{} ns", r.timestamp_ns),
            });
        }
        last_ts = r.timestamp_ns;
    }
    Ok(())
}

/// Discard whatever is already queued (earlier scenarios' traffic), without waiting.
fn drain<B: CanBus + ?Sized>(bus: &mut B, step: &'static str) -> Result<(), ScenarioError> {
    for _ in 0..MAX_POLLS {
        match bus.try_recv() {
            Ok(Some(_)) => continue,
            Ok(None) => return Ok(()),
            Err(source) => return Err(ScenarioError::Bus { step, source }),
        }
    }
    Ok(())
}

/// The drive's heartbeat reaches the master and a third node (a monitor). Frames already
/// queued at the master and the monitor are discarded first.
pub fn heartbeat_broadcast<D: CanBus + ?Sized, M: CanBus + ?Sized, O: CanBus + ?Sized>(
    drive: &mut D,
    master: &mut M,
    monitor: &mut O,
    node_id: NodeId,
    wait: &mut dyn FnMut(),
) -> Result<(), ScenarioError> {
    let hb = Message::Heartbeat(Heartbeat {
        axis_error: AxisError::NONE,
        axis_state: AxisState::ClosedLoopControl,
        procedure_result: 0,
        trajectory_done: false,
    });
    drain(master, "drain master")?;
    drain(monitor, "drain monitor")?;
    send(
        drive,
        &cansimple::encode(node_id, &hb),
        "drive sends heartbeat",
    )?;
    let r = recv_frame(master, wait, "master receives heartbeat")?;
    expect_msg(&r, (node_id, hb), "master decodes heartbeat")?;
    let r = recv_frame(monitor, wait, "monitor receives heartbeat")?;
    expect_msg(&r, (node_id, hb), "monitor decodes heartbeat")
}

/// The master's telemetry (29-bit ids) reaches the drive side, which rejects it with a typed
/// CANSimple error, and decodes as telemetry.
pub fn telemetry_coexists<M: CanBus + ?Sized, D: CanBus + ?Sized>(
    master: &mut M,
    drive: &mut D,
    wait: &mut dyn FnMut(),
) -> Result<(), ScenarioError> {
    let t = telemetry::TorqueTelemetry {
        torque_command_nm: 0.05,
        torque_limit_nm: 0.2,
    };
    send(
        master,
        &telemetry::encode_torque(&t),
        "master sends telemetry",
    )?;
    let r = recv_frame(drive, wait, "drive receives telemetry")?;
    match cansimple::decode(&r.frame, Default::default()) {
        Err(cansimple::DecodeError::ExtendedId(_)) => {}
        other => {
            return Err(ScenarioError::Unexpected {
                step: "CANSimple rejects telemetry",
                expected: "DecodeError::ExtendedId".into(),
                got: format!("{other:?}"),
            })
        }
    }
    match telemetry::decode(&r.frame) {
        Ok(telemetry::Telemetry::Torque(v)) if (v.torque_command_nm - 0.05).abs() < 1e-6 => Ok(()),
        other => Err(ScenarioError::Unexpected {
            step: "telemetry decodes",
            expected: "VS_Torque 0.05 N*m".into(),
            got: format!("{other:?}"),
        }),
    }
}
