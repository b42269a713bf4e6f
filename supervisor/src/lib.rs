//! # supervisor: the multi-process stack's runtime
//!
//! - `stack`: `stack::run`, the supervisor's side of a run (children, start-up, the lockstep and
//!   realtime cycle), and the pin plan;
//! - `roles`: the four process loops, started as `dfuav-stack role <name>`;
//! - `recovery`: miss → hold → fallback → restart → release; `fallback`: the LQR hold;
//! - `attribution`: why each deadline was missed (machine, compute, transport, fault), with the
//!   machine's witness on every core;
//! - `latency`: latency.json (`LatencyReport`), written and read back by one type;
//! - `bench`: the stack against raw iceoryx2 and `sim`; `matrix`: the fault matrix.
//!
//! Used by the binary (`dfuav-stack`: `run`, `role`, `bench`, `faults`) and the end-to-end tests.
#![warn(missing_docs)]

pub mod attribution;
pub mod bench;
pub mod fallback;
pub mod latency;
pub mod matrix;
pub mod recovery;
pub mod roles;
pub mod stack;
