//! # flight: one flight, the closed loop `sim` and the stack share
//!
//! - `mission`: the references with preview, touchdown and disarm (`Mission`), and the `Recorder`
//!   that turns each cycle's messages into the flight log and the summary;
//! - `cascade`: the three controller stages in one process (`Cascade`, `CycleMsgs`);
//! - `sim`: `sim::run`, the in-process loop;
//! - `row`: one row of the flight log (`FlightRow`) and its `Control` column;
//! - `result`: what a flight produced (`SimResult`), its summary's metrics and the files of a run
//!   (`SimResult::write`);
//! - `summary`: `summary.json` as typed structs (`Summary`), written and read back by the same types;
//! - `outcome`: the pass/fail accumulators of a flight;
//! - `latency`: histograms and their percentiles (`latency.json`, `.hgrm` files);
//! - `figures`: the hook through which the binary draws a run's figures.
//!
//! Used by the `supervisor` (the stack feeds the same `Mission` and `Recorder`), the binary
//! (`sim`, `compare`, `tune`, `campaign`) and the tests. Reads its configuration from `runfile`.
#![warn(missing_docs)]

pub mod cascade;
pub mod figures;
pub mod latency;
pub mod mission;
pub mod outcome;
pub mod result;
pub mod row;
pub mod sim;
pub mod summary;
