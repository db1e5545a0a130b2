//! Engineering tools: reproduce and extend the paper's figures and tables.
pub mod efficiency;
pub mod optimize;
pub mod simulate;
