//! Mechanism model (being written).
