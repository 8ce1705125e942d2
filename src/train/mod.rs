//! Offline training (the `surgwam-train` binary): the paper's recipe over the same model module.

pub mod adamw;
pub mod batch;
pub mod checkpoint;
pub mod config;
pub mod curve;
pub mod interrupt;
pub mod losses;
pub mod objective;
pub mod schedule;
pub mod trainer;
pub mod validate;

pub use config::{Stage, TrainConfig};
pub use trainer::{run, Outcome, RunArgs};
