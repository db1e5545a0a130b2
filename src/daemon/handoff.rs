//! What crosses between the real-time loop and the other threads.
//!
//! The loop owns the bus. Other threads (the control socket server, the status
//! publisher, the logger) talk to it only through bounded crossbeam channels of
//! these fixed-size values: the loop never blocks on them and never allocates.
//!
//! A profile travels boxed ([`LoopCommand::ApplyProfile`]): a table profile is
//! about 4 KiB, and a box keeps every channel slot small. Dropping that box inside
//! the loop would free heap memory on the real-time thread, so the loop moves the
//! profile out, and hands the empty box back out over a bounded *reclaim* channel
//! to the logger thread, which drops it (see `crate::daemon::controller`).

use crate::control::profile::TorqueProfile;

/// A request to the loop, taken at a tick boundary.
#[derive(Clone, Debug, PartialEq)]
pub enum LoopCommand {
    /// Idle -> Arming -> Running.
    Start,
    /// Running -> Stopping -> Idle.
    Stop,
    /// Leave a latched fault (also clears the drive's errors).
    FaultReset,
    /// Switch profile bumplessly at the next tick.
    ApplyProfile(Box<TorqueProfile>),
}

/// A request with the id its reply will carry.
#[derive(Clone, Debug, PartialEq)]
pub struct LoopRequest {
    /// Caller-chosen id, echoed in the reply.
    pub id: u64,
    /// What to do.
    pub command: LoopCommand,
}

/// The loop's answer to a [`LoopRequest`].
#[derive(Clone, Debug, PartialEq)]
pub struct LoopReply {
    /// The request's id.
    pub id: u64,
    /// Accepted (true) or refused (false).
    pub ok: bool,
    /// What the loop did, or why it refused (static text: the loop does not format).
    pub message: &'static str,
}

/// Where the loop's status comes from, for the threads that report it (the
/// control socket server; a fake in tests). Implemented by
/// [`crate::daemon::status::StatusCell`]. Called on those threads only, never
/// on the loop's, so it may allocate.
pub trait StatusSource: Send + Sync {
    /// The loop's current status (the server turns it into the protocol's
    /// [`crate::protocol::LoopStatus`]).
    fn snapshot(&self) -> crate::daemon::status::StatusSnapshot;
}
