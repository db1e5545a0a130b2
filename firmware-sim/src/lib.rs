//! Virtual prototype (being written).
