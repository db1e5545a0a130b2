//! Operators' side: profile files, the control socket, persistence, systemd (being written).
pub mod cli;
