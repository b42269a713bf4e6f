//! What the supervisor collects per cycle: the topics it follows ([`Follow`]), the cycles in
//! flight ([`CycleWindow`]) and the messages of one cycle ([`Collect`]).

use std::cell::Cell;

use anyhow::Result;
use bus::msg;
use bus::port::{Message, Node, Subscriber};
use bus::topic;
use flight::cascade::CycleMsgs;

/// A topic the supervisor follows: the subscriber and what it received.
pub(super) struct Follow<T: Message> {
    pub(super) sub: Subscriber<T>,
    pub(super) received: Cell<u64>,
    /// Messages the bus passed whose header no flight can have: refused and counted.
    pub(super) implausible: Cell<u64>,
}

/// Cycles either side of the one being recorded that a message may belong to (the cycles in
/// flight never span more: [`CycleWindow::SLOTS`]).
const CYCLE_WINDOW: u64 = 512;

/// A header the supervisor may use while it records cycle `k`: its cycle within
/// [`CYCLE_WINDOW`] of `k`, its publish time not after `now_ns` (the same CLOCK_MONOTONIC) and
/// its origin not after its publish time. A forged or corrupted header (a cycle of 2⁶³, a publish
/// time in the future) would otherwise move the recovery's cycle, its faults' start or its
/// heartbeats.
/// (A process's announcement, Status state 0, belongs to no cycle: only its times are checked.)
fn plausible(h: &msg::Header, k: u64, now_ns: u64, of_a_cycle: bool) -> bool {
    (!of_a_cycle || h.cycle.abs_diff(k) < CYCLE_WINDOW) && h.publish_ns <= now_ns && h.origin_ns <= h.publish_ns
}

/// Whether a message belongs to a cycle (all but a process's announcement).
pub(super) trait OfACycle {
    /// True but for a process's announcement.
    fn of_a_cycle(&self) -> bool {
        true
    }
}
impl OfACycle for msg::Measurement {}
impl OfACycle for msg::StateEstimate {}
impl OfACycle for msg::AttitudeSetpoint {}
impl OfACycle for msg::ActuatorCmd {}
impl OfACycle for msg::GroundTruth {}
impl OfACycle for msg::Status {
    fn of_a_cycle(&self) -> bool {
        !self.is_announcement()
    }
}

impl<T: Message + OfACycle> Follow<T> {
    pub(super) fn new(node: &Node, t: &topic::Topic<T>) -> Result<Self> {
        Self::with(node.subscriber(t)?)
    }

    /// Without a listener: drained when the supervisor wakes for the cycle's measurement or truth.
    pub(super) fn quiet(node: &Node, t: &topic::Topic<T>) -> Result<Self> {
        Self::with(node.quiet_subscriber(t)?)
    }

    pub(super) fn with(sub: Subscriber<T>) -> Result<Self> {
        Ok(Self { sub, received: Cell::new(0), implausible: Cell::new(0) })
    }

    /// Drains into `f` what is [`plausible`] while cycle `k` is recorded, counting.
    pub(super) fn drain(&self, k: u64, mut f: impl FnMut(&T)) -> Result<()> {
        self.sub.drain(|m| {
            if plausible(m.header(), k, msg::monotonic_ns(), m.of_a_cycle()) {
                self.received.set(self.received.get() + 1);
                f(m);
            } else {
                self.implausible.set(self.implausible.get() + 1);
            }
        })?;
        Ok(())
    }

    /// Messages refused, every reason (the bus's validators and [`plausible`]).
    pub(super) fn refused(&self) -> u64 {
        let r = self.sub.rejects();
        r.not_finite + r.out_of_range + r.sequence + self.implausible.get()
    }

    pub(super) fn report(&self) -> super::TopicReport {
        let r = self.sub.rejects();
        super::TopicReport {
            received: self.received.get(),
            gaps: r.gaps,
            not_finite: r.not_finite,
            out_of_range: r.out_of_range,
            out_of_sequence: r.sequence,
            publisher_restarts: r.restarts,
            warm_ups: r.warmups,
            implausible_header: self.implausible.get(),
            rejected: self.refused(),
        }
    }
}

/// One slot per cycle for the cycles in flight, allocated once: the realtime loop allocates nothing
/// per cycle (a map keyed by cycle grows and frees nodes as the cycles slide by, and each fresh node
/// is a page fault). Holds [`CycleWindow::SLOTS`] cycles; a slot taken by another cycle is
/// overwritten (the supervisor keeps no more than 256 cycles in flight). The cycle of each slot is
/// kept apart from the values, so that a scan reads 4 kB, not every message.
pub(super) struct CycleWindow<T> {
    pub(super) cycles: Vec<Option<u64>>,
    pub(super) values: Vec<T>,
}

impl<T: Default> CycleWindow<T> {
    pub(super) const SLOTS: usize = 512;

    pub(super) fn new() -> Self {
        Self { cycles: vec![None; Self::SLOTS], values: (0..Self::SLOTS).map(|_| T::default()).collect() }
    }

    pub(super) fn index(c: u64) -> usize {
        (c % Self::SLOTS as u64) as usize
    }

    pub(super) fn get(&self, c: u64) -> Option<&T> {
        let i = Self::index(c);
        (self.cycles[i] == Some(c)).then(|| &self.values[i])
    }

    /// Cycle `c`'s slot, started empty if it held no or another cycle.
    pub(super) fn entry(&mut self, c: u64) -> &mut T {
        let i = Self::index(c);
        if self.cycles[i] != Some(c) {
            self.cycles[i] = Some(c);
            self.values[i] = T::default();
        }
        &mut self.values[i]
    }

    pub(super) fn insert(&mut self, c: u64, v: T) {
        let i = Self::index(c);
        self.cycles[i] = Some(c);
        self.values[i] = v;
    }

    pub(super) fn remove(&mut self, c: u64) -> Option<T> {
        let i = Self::index(c);
        (self.cycles[i] == Some(c)).then(|| {
            self.cycles[i] = None;
            std::mem::take(&mut self.values[i])
        })
    }

    /// The cycles held, in no order.
    pub(super) fn iter(&self) -> impl Iterator<Item = (u64, &T)> {
        self.cycles.iter().zip(&self.values).filter_map(|(c, v)| c.map(|c| (c, v)))
    }
}

/// The messages of the cycle being collected.
#[derive(Default)]
pub(super) struct Collect {
    pub(super) meas: Option<msg::Measurement>,
    pub(super) est: Option<msg::StateEstimate>,
    pub(super) sp: Option<msg::AttitudeSetpoint>,
    pub(super) cmd: Option<msg::ActuatorCmd>,
    pub(super) truth: Option<msg::GroundTruth>,
    pub(super) outer: Option<msg::Status>,
    pub(super) inner: Option<msg::Status>,
    /// The estimator's Status of the cycle (its hop, compute and timing).
    pub(super) est_status: Option<msg::Status>,
}

impl Collect {
    pub(super) fn complete(&self) -> bool {
        self.meas.is_some()
            && self.est.is_some()
            && self.sp.is_some()
            && self.cmd.is_some()
            && self.truth.is_some()
            && self.outer.is_some()
            && self.inner.is_some()
            && self.est_status.is_some()
    }

    /// How many of the cycle's messages are in (progress, without building strings per wake).
    pub(super) fn have(&self) -> usize {
        [
            self.meas.is_some(),
            self.est.is_some(),
            self.sp.is_some(),
            self.cmd.is_some(),
            self.truth.is_some(),
            self.outer.is_some(),
            self.inner.is_some(),
            self.est_status.is_some(),
        ]
        .into_iter()
        .filter(|h| *h)
        .count()
    }

    pub(super) fn missing(&self) -> String {
        let mut m = Vec::new();
        for (name, have) in [
            ("measurement", self.meas.is_some()),
            ("state_estimate", self.est.is_some()),
            ("attitude_setpoint", self.sp.is_some()),
            ("actuator_cmd", self.cmd.is_some()),
            ("ground_truth", self.truth.is_some()),
            ("status of mpc-outer", self.outer.is_some()),
            ("status of mpc-inner", self.inner.is_some()),
            ("status of the estimator", self.est_status.is_some()),
        ] {
            if !have {
                m.push(name);
            }
        }
        m.join(", ")
    }
}

/// Gaps and rejects seen so far on a process's output topic.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct Seen {
    pub(super) gaps: u64,
    pub(super) rejects: u64,
}

/// Messages for a cycle whose plant state was refused (only the reference is used then).
pub(super) fn placeholder(c: &Collect) -> CycleMsgs {
    CycleMsgs {
        estimate: c.est.unwrap_or_default(),
        setpoint: c.sp.unwrap_or_default(),
        cmd: c.cmd.unwrap_or_default(),
        outer: c.outer.unwrap_or_default(),
        inner: c.inner.unwrap_or_default(),
    }
}
