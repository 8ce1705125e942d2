//! Offline training (the `surgwam-train` binary): the paper's recipe over the same model module.

pub(crate) mod adamw;
pub(crate) mod batch;
pub mod checkpoint;
pub(crate) mod config;
pub(crate) mod curve;
pub mod interrupt;
pub(crate) mod losses;
pub(crate) mod objective;
pub(crate) mod schedule;
pub(crate) mod task;
pub(crate) mod trainer;
pub(crate) mod validate;

pub use config::{Stage, ToolMotion, TrainConfig};
pub use trainer::{run, Outcome, RunArgs};
