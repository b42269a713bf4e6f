//! # dfuav-stack: the binary's crate
//!
//! - `cli`: the command line (clap); `main.rs` only calls `cli::main`;
//! - `compare`, `tune`, `pareto`: the paper's comparisons, the tuning sweeps and the equal-effort
//!   sweep of the shared input weight (over `flight::sim::run`);
//! - `campaign/`: Monte-Carlo campaigns (`mod.rs`: files, draws, journal, shards; `report.rs`);
//! - `figures`: every figure (plotters), installed into `flight::figures` for the runs' own;
//! - `models` (`models`, `trims`), `inspect` (`topics`, `echo`, `hz`);
//! - `role`: the stack's processes as executables (`dfuav-node`, which links none of the above).
//!
//! The only crate that links `plotters`, `indicatif` and `clap` (`dfuav-node` links `clap` alone).
#![warn(missing_docs)]

pub mod campaign;
pub mod cli;
pub mod compare;
pub mod figures;
pub mod inspect;
pub mod models;
pub mod pareto;
pub mod replay;
pub mod role;
pub mod tune;
