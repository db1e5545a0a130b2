//! The daemon's configuration file (`/etc/vscreen/vscreen.toml`) (being written).

pub use crate::control::params::Limits;
