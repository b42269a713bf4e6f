//! # node: what a process of the stack runs on, over `bus`
//!
//! - `role`: the four processes (`Role`), their names, sources and SCHED_FIFO priorities;
//! - `process`: `Process` (node, ticks, status, the run's injections), the wiring every publisher
//!   waits for (`connect`), the announcement and the event loop;
//! - `stage`: the one loop the three stages run (`Stage`, `stage::run`);
//! - `faults`: fault plans (`[[fault]]`, `--fault`) and the `Injector` each process applies to
//!   its own output, the fault's target a `Role`; `inject`: injected delays and stalls
//!   (`[inject]`: delays keyed by the `inject::Topic` enum, stalls naming their stage as a `Role`);
//!   `keys`: the serde helpers of those typed keys (a `Role` as its name, errors naming their entry);
//! - `rt`: SCHED_FIFO, locked memory, absolute sleeps; `pin`: the `--pin` plan and affinity;
//! - `record`: the process's flight recorder (`Rec`, over `flightrec`);
//! - `clock`: a cycle's flight time and the `Clock` of the recovery ladder; `resume`: what a
//!   restarted process resumes from.
//!
//! Used by the process loops (`plant::process`, `estimator::process`, `mpc_outer::process`,
//! `mpc_inner::process`), by `runfile` (whose `[inject]` and `[[fault]]` sections are these types), `flight`
//! and the `supervisor`.
#![warn(missing_docs)]

pub mod clock;
pub mod faults;
pub mod inject;
pub mod keys;
pub mod pin;
pub mod process;
pub mod record;
pub mod resume;
pub mod role;
pub mod rt;
pub mod stage;
