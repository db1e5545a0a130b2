//! Engineering tools: reproduce and extend the paper's figures and tables.
//!
//! - [`simulate`]: integrate the forward dynamics from an initial state under a constant
//!   drive torque (the paper's Sec. 4 drive case by default) and report the crank's and
//!   the platform's motion (Figs. 2, 4-8) as a table, JSON, CSV and SVG figures.
//! - [`efficiency`]: the global energy transfer efficiency f_p of a mass set (Eq. 19).
//! - [`optimize`]: the paper's Sec. 5 mass optimization by differential evolution,
//!   printed as Table 3 with the convergence history (Fig. 9).
//! - [`identify`]: fit the model's masses, rotor inertia and friction to a capture of the
//!   machine as built (energy-form regression), with the residual thresholds that follow.
//! - [`plot`]: the SVG line-chart helper every figure in the project goes through.
//! - [`docs`]: man pages and shell completions from the clap definitions (for the package).
//! - [`progress`]: the progress bar of long commands (on a terminal only).
//!
//! These are edges: they parse and validate the command line, load the configuration,
//! call the pure model in [`crate::model`] and format its results. Grams, degrees and
//! N*mm appear only here, at the human boundary; everything passed to the model is SI.
mod common;
pub mod docs;
pub mod efficiency;
pub mod identify;
pub mod optimize;
pub mod plot;
pub mod progress;
pub mod simulate;
