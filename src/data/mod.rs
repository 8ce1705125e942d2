//! SurgWMBench-layout data: reader, checker, synthetic benchmark, latent cache.

pub mod cli;
