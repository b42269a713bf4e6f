//! A process of the stack: its ports to the supervisor, the wiring every publisher waits for, the
//! announcement, and the event loop every process runs.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Result, bail};
use bus::msg::{self, Source};
use bus::port::{BusError, Message, Node, Publisher, Subscriber, Waiter, Wake};
use bus::topic::{self, Topic};

use crate::faults::Injector;
use crate::inject::Inject;
use crate::record::Rec;
use crate::role::{Role, fifo_priority};
use crate::rt::{lock_memory, request_fifo};

/// Subscribers each topic has in a complete stack (the supervisor's included): every publisher
/// waits for them before its first send, since the services keep no history.
pub fn expected_subscribers(name: &str) -> usize {
    match name {
        "tick" | "reference" | "actuator_cmd" => 4,
        "state_estimate" | "ground_truth" => 3,
        "measurement" | "attitude_setpoint" => 2,
        _ => 1,
    }
}

/// [s] how long a process waits for its peers to connect.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(60);

/// Waits until `p` has every subscriber of a complete stack.
pub fn connect<T: Message>(node: &Node, p: &Publisher<T>, t: &Topic<T>) -> Result<()> {
    let want = expected_subscribers(t.name);
    let start = Instant::now();
    while p.subscribers() < want {
        if !node.sleep(Duration::from_millis(1)) {
            bail!("terminated while waiting for the subscribers of `{}`", t.name);
        }
        if start.elapsed() > CONNECT_TIMEOUT {
            bail!(
                "`{}` has {} of its {want} subscribers after {} s: a process of the stack did not start",
                t.name,
                p.subscribers(),
                CONNECT_TIMEOUT.as_secs()
            );
        }
    }
    Ok(())
}

/// Waits until `p` has every subscriber of a complete stack ([`connect`]), then sends its
/// warm-up under `source` ([`Publisher::warm_up`]): the subscribers absorb it before the flight
/// (the supervisor's warm-up tick, [`say_warmed`]), so the first delivery on each
/// connection is not paid in cycle 0.
pub fn connect_and_warm_up<T: Message>(node: &Node, p: &mut Publisher<T>, t: &Topic<T>, source: Source) -> Result<()> {
    connect(node, p, t)?;
    p.warm_up(source as u32)?;
    Ok(())
}

/// After a wake that drained every subscriber the process flies with: once the supervisor's
/// warm-up tick has been absorbed from `ticks` (so every warm-up sent to the process before it
/// was, too), says so on `status` once (Status state Starting, flag WARMED; `said` remembers).
/// A restarted process never gets the tick (the tick's publisher warmed up before it existed)
/// and never says it.
pub fn say_warmed(
    ticks: &Subscriber<msg::Tick>,
    status: &mut Publisher<msg::Status>,
    role: Role,
    said: &mut bool,
) -> Result<()> {
    if *said || ticks.rejects().warmups == 0 {
        return Ok(());
    }
    *said = true;
    let header = msg::Header { source: role.source() as u32, flags: msg::flags::WARMED, ..Default::default() };
    status.send(msg::Status::announcement(header))?;
    Ok(())
}

/// The supervisor of pid `parent` is still this process's parent.
pub fn parent_alive(parent: u32) -> bool {
    nix::unistd::getppid().as_raw() as u32 == parent
}

/// Remembers the first error of a send made inside a drain callback.
#[derive(Default)]
pub struct FirstError(Option<BusError>);

impl FirstError {
    /// Keeps `r`'s error if it is the first.
    pub fn keep(&mut self, r: Result<usize, BusError>) {
        if let (None, Err(e)) = (&self.0, r) {
            self.0 = Some(e);
        }
    }
    /// The first error since the last check, if any.
    pub fn check(&mut self) -> Result<()> {
        match self.0.take() {
            Some(e) => Err(e.into()),
            None => Ok(()),
        }
    }
}

/// The event loop shared by every process: wait, then `on_wake`; returns when `on_wake` says the
/// shutdown tick came, on SIGTERM/SIGINT, or when the supervisor is gone.
pub fn event_loop(waiter: &Waiter, parent: u32, mut on_wake: impl FnMut() -> Result<bool>) -> Result<()> {
    loop {
        match waiter.wait(Duration::from_millis(50))? {
            Wake::Terminate => return Ok(()),
            Wake::Timeout if !parent_alive(parent) => bail!("the supervisor (pid {parent}) is gone"),
            Wake::Timeout | Wake::Notified => {}
        }
        if on_wake()? {
            return Ok(());
        }
    }
}

/// Drains `ticks`; true when the shutdown tick was among them.
pub fn shutdown_requested(ticks: &Subscriber<msg::Tick>) -> Result<bool> {
    let mut stop = false;
    ticks.drain(|t| stop |= t.shutdown == 1)?;
    Ok(stop)
}

/// A command of the supervisor's fallback.
pub fn is_fallback(c: &msg::ActuatorCmd) -> bool {
    c.header.flags & msg::flags::FALLBACK != 0 && c.header.source == Source::Supervisor as u32
}

/// What every process of the stack holds: its node, the supervisor's ticks, its status
/// publisher, its supervisor's pid, the schedule, and what the run file injects into it.
pub struct Process<'a> {
    /// The process's node.
    pub node: &'a Node,
    /// Which process.
    pub role: Role,
    /// The supervisor's ticks (the shutdown tick ends the process).
    pub ticks: Subscriber<msg::Tick>,
    /// Status: the announcement, and a stage's status each cycle.
    pub status: Publisher<msg::Status>,
    /// Pid of the supervisor: the process exits when it is gone.
    pub parent: u32,
    /// Realtime schedule (a stage does not wait for the fed-back command).
    pub realtime: bool,
    /// Ask for SCHED_FIFO and lock memory when announcing (realtime schedule).
    pub fifo: bool,
    /// [s] control period.
    pub ts_s: f64,
    /// Injected delays and stalls.
    pub inject: &'a Inject,
    /// The faults this process injects on its own output.
    pub faults: Injector,
    /// Its flight recorder (`--record`).
    pub rec: Rec,
    /// When its tick and status ports were opened (the start of its set-up, logged at the
    /// announcement: a restart's time to fly is the supervisor's outage).
    opened: std::time::Instant,
}

/// Whether SCHED_FIFO was asked for (for a process that announces more than once).
static FIFO_GRANTED: AtomicBool = AtomicBool::new(false);

impl<'a> Process<'a> {
    /// The process `role` on `node`: its tick subscriber and status publisher.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        node: &'a Node,
        role: Role,
        parent: u32,
        realtime: bool,
        fifo: bool,
        ts_s: f64,
        inject: &'a Inject,
        faults: Injector,
        rec: Rec,
    ) -> Result<Self> {
        let ticks = node.subscriber(&topic::TICK)?;
        let status = node.publisher(&topic::STATUS)?;
        let opened = std::time::Instant::now();
        Ok(Self { node, role, ticks, status, parent, realtime, fifo, ts_s, inject, faults, rec, opened })
    }

    /// Announces that every port is connected (Status, state 0). SCHED_FIFO is asked for here,
    /// after the stage is built: a restarted process designing its models must not take a core
    /// from the processes flying. Flags FIFO when it runs SCHED_FIFO, MLOCKED when its memory
    /// is locked.
    pub fn announce(&mut self) -> Result<()> {
        connect(self.node, &self.status, &topic::STATUS)?;
        if self.fifo {
            FIFO_GRANTED.store(request_fifo(self.role.name(), fifo_priority(self.role)), Ordering::Relaxed);
            if FIFO_GRANTED.load(Ordering::Relaxed) {
                self.rec.writer_fifo(&format!("{} recorder", self.role.name()));
            }
        }
        let fifo = if FIFO_GRANTED.load(Ordering::Relaxed) { msg::flags::FIFO } else { 0 };
        // Realtime: every page mapped by now (code, heap, the ports' shared memory) stays in RAM.
        let before_lock = std::time::Instant::now();
        let locked = if self.fifo && lock_memory(self.role.name()) { msg::flags::MLOCKED } else { 0 };
        let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
        tracing::info!(
            "{}: ready {:.1} ms after opening its ports (memory lock {:.1} ms)",
            self.role.name(),
            ms(self.opened.elapsed()),
            ms(before_lock.elapsed())
        );
        let header = msg::Header { source: self.role.source() as u32, flags: fifo | locked, ..Default::default() };
        self.status.send(msg::Status::announcement(header))?;
        Ok(())
    }

    /// The shutdown tick came.
    pub fn shutdown_requested(&self) -> Result<bool> {
        shutdown_requested(&self.ticks)
    }
}
