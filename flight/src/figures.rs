//! The figures of a run, drawn by whoever links a plotting library: the binary installs its
//! drawer once at start ([`install`]); without one (the processes, in-process tests) a run writes
//! its data files and no figures.

use std::path::Path;
use std::sync::OnceLock;

use anyhow::Result;
use hdrhistogram::Histogram;

use crate::row::FlightRow;

/// Draws the figures of a run.
pub trait Draw: Sync {
    /// A flight's figures into the directory `dir`, captioned `title`.
    fn flight(&self, dir: &Path, title: &str, rows: &[FlightRow]) -> Result<()>;
    /// One latency figure of the named histograms [ns] into `path`.
    fn latency(&self, path: &Path, caption: &str, hists: &[(String, &Histogram<u64>)]) -> Result<()>;
}

static DRAWER: OnceLock<&'static dyn Draw> = OnceLock::new();

/// Installs the process's drawer (the first call wins).
pub fn install(d: &'static dyn Draw) {
    let _ = DRAWER.set(d);
}

/// A flight's figures, if a drawer is installed.
pub fn flight(dir: &Path, title: &str, rows: &[FlightRow]) -> Result<()> {
    DRAWER.get().map_or(Ok(()), |d| d.flight(dir, title, rows))
}

/// A latency figure, if a drawer is installed.
pub fn latency(path: &Path, caption: &str, hists: &[(String, &Histogram<u64>)]) -> Result<()> {
    DRAWER.get().map_or(Ok(()), |d| d.latency(path, caption, hists))
}
