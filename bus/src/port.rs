//! Typed, event-driven ports: publisher + notifier, subscriber + listener.

use std::cell::{Cell, RefCell};
use std::fmt::Debug;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher as IoxPublisher;
use iceoryx2::port::subscriber::Subscriber as IoxSubscriber;
use iceoryx2::prelude::*;

use crate::msg::{
    ActuatorCmd, AttitudeSetpoint, GroundTruth, Header, Measurement, Reference, Reject, StateEstimate, Status, Tick,
    Validate,
};
use crate::qos;
use crate::topic::{Topic, check_run_id};

type PubSubFactory<T> = iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()>;
type EventFactory = iceoryx2::service::port_factory::event::PortFactory<ipc::Service>;

/// A payload that can travel on the bus.
pub trait Message: Validate + Copy + Debug + Default + PartialEq + ZeroCopySend + 'static {
    /// The header, for the port to stamp.
    fn header_mut(&mut self) -> &mut Header;
}

macro_rules! message {
    ($($t:ty),*) => {$(
        impl Message for $t {
            fn header_mut(&mut self) -> &mut Header {
                &mut self.header
            }
        }
    )*};
}
message!(Tick, Reference, Measurement, GroundTruth, StateEstimate, AttitudeSetpoint, ActuatorCmd, Status);

/// A bus operation that failed: what was attempted, on which topic, and iceoryx2's reason.
#[derive(Debug, thiserror::Error)]
#[error("{what} `{topic}`: {reason}")]
pub struct BusError {
    /// The operation.
    pub what: &'static str,
    /// The service (or node) name.
    pub topic: String,
    /// The underlying error.
    pub reason: String,
}

fn bus_err(what: &'static str, topic: &str, e: impl Debug) -> BusError {
    BusError { what, topic: topic.to_owned(), reason: format!("{e:?}") }
}

/// A process's handle on one stack: an iceoryx2 node and the run id.
pub struct Node {
    node: iceoryx2::node::Node<ipc::Service>,
    run_id: String,
}

impl Node {
    /// A node named `name` in stack `run_id`.
    pub fn new(name: &str, run_id: &str) -> Result<Self, BusError> {
        check_run_id(run_id).map_err(|reason| BusError { what: "run id", topic: run_id.to_owned(), reason })?;
        let full = format!("dfuav-{run_id}-{name}");
        let node_name: NodeName = full.as_str().try_into().map_err(|e| bus_err("node name", &full, e))?;
        // No implicit dead-node clean-up: when a stack stops, its processes drop their nodes at the
        // same moment and would each "clean" siblings that are half-way through their own drop,
        // leaving half-removed nodes nobody can remove (measured: 2 per SIGKILL of the supervisor).
        // The supervisor cleans dead nodes once, at start-up, alone ([`cleanup_dead_nodes`]).
        let mut config = Config::global_config().clone();
        config.global.node.cleanup_dead_nodes_on_creation = false;
        config.global.node.cleanup_dead_nodes_on_destruction = false;
        config.global.service.cleanup_dead_nodes_on_open = false;
        let node = NodeBuilder::new()
            .name(&node_name)
            .config(&config)
            .create::<ipc::Service>()
            .map_err(|e| bus_err("create node", &full, e))?;
        Ok(Self { node, run_id: run_id.to_owned() })
    }

    /// Sleeps for `d` (not busy); false when SIGTERM or SIGINT arrived: shut down cleanly.
    pub fn sleep(&self, d: Duration) -> bool {
        !matches!(self.node.wait(d), Err(iceoryx2::node::NodeWaitFailure::TerminationRequest))
    }

    /// The run id.
    pub fn run_id(&self) -> &str {
        &self.run_id
    }

    fn services<T: Message>(&self, topic: &Topic<T>) -> Result<(PubSubFactory<T>, EventFactory, String), BusError> {
        let name = topic.service_name(&self.run_id);
        let service_name: ServiceName = name.as_str().try_into().map_err(|e| bus_err("service name", &name, e))?;
        let ps = self
            .node
            .service_builder(&service_name)
            .publish_subscribe::<T>()
            .max_publishers(qos::MAX_PUBLISHERS)
            .max_subscribers(qos::MAX_SUBSCRIBERS)
            .max_nodes(qos::MAX_NODES)
            .history_size(0)
            .subscriber_max_buffer_size(qos::SUBSCRIBER_BUFFER)
            .subscriber_max_borrowed_samples(1)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(|e| bus_err("open publish-subscribe service", &name, e))?;
        let ev = self
            .node
            .service_builder(&service_name)
            .event()
            .max_notifiers(qos::MAX_EVENT_PORTS)
            .max_listeners(qos::MAX_EVENT_PORTS)
            .max_nodes(qos::MAX_NODES)
            .open_or_create()
            .map_err(|e| bus_err("open event service", &name, e))?;
        Ok((ps, ev, name))
    }

    /// A publisher (with its notifier) on `topic`.
    pub fn publisher<T: Message>(&self, topic: &Topic<T>) -> Result<Publisher<T>, BusError> {
        let (ps, ev, name) = self.services(topic)?;
        let publisher = ps.publisher_builder().create().map_err(|e| bus_err("create publisher", &name, e))?;
        let notifier = ev.notifier_builder().create().map_err(|e| bus_err("create notifier", &name, e))?;
        Ok(Publisher { publisher, notifier, ps, seq: 0, name })
    }

    /// A subscriber (with its listener) on `topic`.
    pub fn subscriber<T: Message>(&self, topic: &Topic<T>) -> Result<Subscriber<T>, BusError> {
        self.subscriber_with(topic, true)
    }

    /// A subscriber without a listener: it never wakes its process (and costs the publisher no
    /// notification); it is drained when the process wakes for another input that follows it.
    pub fn quiet_subscriber<T: Message>(&self, topic: &Topic<T>) -> Result<Subscriber<T>, BusError> {
        self.subscriber_with(topic, false)
    }

    fn subscriber_with<T: Message>(&self, topic: &Topic<T>, listen: bool) -> Result<Subscriber<T>, BusError> {
        let (ps, ev, name) = self.services(topic)?;
        // The listener first: every message the subscriber can ever receive is then notified to it.
        let listener = if listen {
            Some(ev.listener_builder().create().map_err(|e| bus_err("create listener", &name, e))?)
        } else {
            None
        };
        let subscriber = ps.subscriber_builder().create().map_err(|e| bus_err("create subscriber", &name, e))?;
        Ok(Subscriber {
            subscriber,
            listener,
            last_seq: Cell::new([SeqSlot::default(); SEQ_SLOTS]),
            received: Cell::new(0),
            rejects: Cell::new(Rejects::default()),
            watch: Arc::new(Watch::default()),
            name,
        })
    }
}

/// Sends `T` zero-copy and wakes the listeners.
pub struct Publisher<T: Message> {
    publisher: IoxPublisher<ipc::Service, T, ()>,
    notifier: Notifier<ipc::Service>,
    ps: PubSubFactory<T>,
    seq: u64,
    name: String,
}

impl<T: Message> Publisher<T> {
    /// Subscribers connected now (wait for them before the first send: history is 0).
    pub fn subscribers(&self) -> usize {
        self.ps.dynamic_config().number_of_subscribers()
    }

    /// Uses up a sequence number without sending (a message lost on the way: fault injection), so
    /// that subscribers count the gap.
    pub fn skip(&mut self) {
        self.seq += 1;
    }

    /// Stamps the sequence number and the publish time, writes `msg` into a loaned sample, sends it and notifies.
    /// Returns how many subscribers received it.
    pub fn send(&mut self, mut msg: T) -> Result<usize, BusError> {
        self.seq += 1;
        msg.header_mut().seq = self.seq;
        msg.header_mut().publish_ns = crate::msg::monotonic_ns();
        self.send_as_is(msg)
    }

    /// Sends the warm-up ([`flags::WARMUP`](crate::msg::flags::WARMUP)): the default message
    /// with only `source` and the flag, stamped like any other. Once, after the subscribers are
    /// connected and before the first real message: they absorb it unread, and the first delivery
    /// on each connection (the subscriber maps the publisher's data segment then) is paid before
    /// the flight.
    pub fn warm_up(&mut self, source: u32) -> Result<usize, BusError> {
        let mut m = T::default();
        *m.header_mut() = Header { source, flags: crate::msg::flags::WARMUP, ..Header::default() };
        self.send(m)
    }

    /// Sends `msg` with its header as it is (sequence number and publish time not stamped) and
    /// notifies: what a misbehaving publisher does, for the tests of every subscriber's checks.
    pub fn send_as_is(&mut self, msg: T) -> Result<usize, BusError> {
        let sample = self.publisher.loan_uninit().map_err(|e| bus_err("loan", &self.name, e))?;
        let delivered = sample.write_payload(msg).send().map_err(|e| bus_err("send", &self.name, e))?;
        self.notifier.notify().map_err(|e| bus_err("notify", &self.name, e))?;
        Ok(delivered)
    }
}

/// Counts of refused messages, by reason.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Rejects {
    /// NaN or infinite fields.
    pub not_finite: u64,
    /// Out-of-range fields.
    pub out_of_range: u64,
    /// Sequence numbers that did not increase (each publisher port against its own).
    pub sequence: u64,
    /// Sequence gaps seen (messages lost or overwritten), whatever the payload of the message after.
    pub gaps: u64,
    /// New publisher ports of a source already seen (a restarted process; or anybody else
    /// publishing under its source): its sequence is checked from its first message on.
    pub restarts: u64,
    /// Warm-ups absorbed (not refusals: a publisher's first message, [`Publisher::warm_up`]).
    pub warmups: u64,
}

/// `msg` is a warm-up ([`Publisher::warm_up`]): the default message with only the publisher's
/// stamps, a source and [`flags::WARMUP`](crate::msg::flags::WARMUP).
fn is_warm_up<T: Message>(msg: &T) -> bool {
    let h = *msg.header();
    if h.flags != crate::msg::flags::WARMUP {
        return false;
    }
    let mut w = T::default();
    *w.header_mut() =
        Header { seq: h.seq, publish_ns: h.publish_ns, source: h.source, flags: h.flags, ..Header::default() };
    w == *msg
}

/// Receives `T`, validates it and counts what it refuses.
pub struct Subscriber<T: Message> {
    subscriber: IoxSubscriber<ipc::Service, T, ()>,
    listener: Option<Listener<ipc::Service>>,
    /// The sequence of each publisher port seen (iceoryx2's unique publisher id).
    last_seq: Cell<[SeqSlot; SEQ_SLOTS]>,
    /// Messages received so far (the age of a slot).
    received: Cell<u64>,
    rejects: Cell<Rejects>,
    /// What the [`Waiter`]s it is attached to saw of its listener.
    watch: Arc<Watch>,
    name: String,
}

/// What the waits of a [`Waiter`] saw of one attached subscriber's listener since its last drain:
/// whether a wait returned notified, and whether it reported this listener. A drain after a wake
/// that did not report it skips the listener's notifications, two system calls even when there
/// are none (iceoryx2 0.10's `Listener::try_wait`; about 3 µs per subscriber on these VMs, on every
/// wake of every process of the chain), unless it finds a message (see [`Subscriber::drain`]). A
/// wait that times out marks nothing: the drains after it take everything.
#[derive(Debug, Default)]
struct Watch {
    waited: AtomicBool,
    fired: AtomicBool,
}

/// The sequence of one publisher port: each is checked against its own numbers, so that a
/// publisher (a restarted process, or anybody on the topic) can spoil only its own sequence, never
/// another's: a forged huge sequence number does not lock the real publisher out.
#[derive(Debug, Clone, Copy, Default)]
struct SeqSlot {
    /// iceoryx2's unique id of the publisher port.
    id: u128,
    /// `header.source` of its first message.
    source: u32,
    /// Its last sequence number.
    last: u64,
    /// When it was last seen (`received` then; 0: the slot is free).
    seen: u64,
}

/// Publisher ports a subscriber tracks at once (the topic's maximum; the one seen least recently
/// makes room for a new one).
const SEQ_SLOTS: usize = crate::qos::MAX_PUBLISHERS;

/// What the sequence check says of a message from publisher `id` with `source` and sequence number
/// `seq`: `Err` when the number did not increase; otherwise the gap before it, and whether the
/// publisher is new for a source already seen (a restarted process). Updates the slots.
fn sequence(
    slots: &mut [SeqSlot; SEQ_SLOTS],
    now: u64,
    id: u128,
    source: u32,
    seq: u64,
) -> Result<(u64, bool), Reject> {
    if let Some(s) = slots.iter_mut().find(|s| s.seen > 0 && s.id == id) {
        s.seen = now;
        if seq <= s.last {
            return Err(Reject::Sequence { seq, last: s.last });
        }
        let gap = seq - s.last - 1;
        s.last = seq;
        return Ok((gap, false));
    }
    // A new publisher: its first number is where it starts (a subscriber that joins a stream
    // late sees no gap), a source seen before means the process started over.
    let restarted = slots.iter().any(|s| s.seen > 0 && s.source == source);
    let free = slots.iter().position(|s| s.seen == 0);
    let oldest = slots.iter().enumerate().min_by_key(|(_, s)| s.seen).map_or(0, |(i, _)| i);
    slots[free.unwrap_or(oldest)] = SeqSlot { id, source, last: seq, seen: now };
    Ok((0, restarted))
}

impl<T: Message> Subscriber<T> {
    /// Refusals so far.
    pub fn rejects(&self) -> Rejects {
        self.rejects.get()
    }

    /// The service name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Drops its listener: from now on it wakes nobody and costs its publishers no notification
    /// (a [`Node::quiet_subscriber`] from here on; one the process needed to wake on only for a
    /// while, as the supervisor on the announcements at start-up).
    pub fn silence(&mut self) {
        self.listener = None;
    }

    /// Blocks until a notification arrives or `timeout` passes (no busy-polling).
    pub fn wait(&self, timeout: Duration) -> Result<(), BusError> {
        match &self.listener {
            Some(l) => {
                l.timed_wait(|_| {}, timeout).map_err(|e| bus_err("wait", &self.name, e))?;
            }
            None => std::thread::sleep(timeout),
        }
        Ok(())
    }

    /// Drains pending notifications and samples; calls `f` with each valid message, in order.
    /// Returns the number accepted. (Takes `&self` so that the subscriber can stay attached to a
    /// [`Waiter`] while it is drained.)
    ///
    /// A subscriber attached to a [`Waiter`] whose wake since the last drain did not report its
    /// listener skips the listener's notifications and only receives (usually nothing); when it
    /// finds a message all the same, it takes the notifications after it. So a message whose
    /// notification is still on its way costs no spurious wake. A listener iceoryx2 left marked
    /// notified with nothing to wake it (a notification that raced its last drain) wakes nobody
    /// for later messages; they are taken, and the listener reset, at the process's next wake
    /// for anything (or its next timeout), as when every wake took every listener's.
    pub fn drain(&self, mut f: impl FnMut(&T)) -> Result<usize, BusError> {
        let mut skipped = false;
        if let Some(l) = &self.listener {
            let (waited, fired) =
                (self.watch.waited.swap(false, Ordering::Relaxed), self.watch.fired.swap(false, Ordering::Relaxed));
            skipped = waited && !fired;
            if !skipped {
                l.try_wait(|_| {}).map_err(|e| bus_err("drain listener", &self.name, e))?;
            }
        }
        let before = self.received.get();
        let mut accepted = 0;
        let mut rejects = self.rejects.get();
        let mut seqs = self.last_seq.get();
        let mut received = self.received.get();
        while let Some(sample) = self.subscriber.receive().map_err(|e| bus_err("receive", &self.name, e))? {
            let id = sample.header().publisher_id().value();
            let msg: T = *sample;
            drop(sample); // return the chunk to the publisher at once
            received += 1;
            let h = msg.header();
            // A publisher's first message may be its warm-up: it starts the publisher's sequence
            // and is absorbed unread. Flagged so later, or not the plain default, it is refused.
            if is_warm_up(&msg) && !seqs.iter().any(|s| s.seen > 0 && s.id == id) {
                if let Ok((_, restarted)) = sequence(&mut seqs, received, id, h.source, h.seq) {
                    rejects.restarts += u64::from(restarted);
                }
                rejects.warmups += 1;
                continue;
            }
            // The sequence first (a payload refused still uses up its number), then the payload.
            let verdict = sequence(&mut seqs, received, id, h.source, h.seq).and_then(|(gap, restarted)| {
                rejects.gaps = rejects.gaps.saturating_add(gap);
                rejects.restarts += u64::from(restarted);
                if h.flags & crate::msg::flags::WARMUP != 0 {
                    return Err(Reject::OutOfRange("header.flags (a warm-up after the publisher's first message)"));
                }
                msg.check()
            });
            match verdict {
                Ok(()) => {
                    accepted += 1;
                    f(&msg);
                }
                Err(Reject::NotFinite(_)) => rejects.not_finite += 1,
                Err(Reject::OutOfRange(_)) => rejects.out_of_range += 1,
                Err(Reject::Sequence { .. }) => rejects.sequence += 1,
            }
        }
        self.rejects.set(rejects);
        self.last_seq.set(seqs);
        self.received.set(received);
        if let (true, Some(l)) = (skipped && received > before, &self.listener) {
            l.try_wait(|_| {}).map_err(|e| bus_err("drain listener", &self.name, e))?;
        }
        Ok(accepted)
    }
}

/// Why [`Waiter::wait`] returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wake {
    /// At least one attached subscriber was notified.
    Notified,
    /// The timeout passed without a notification.
    Timeout,
    /// SIGTERM or SIGINT arrived: shut down cleanly.
    Terminate,
}

/// Event-driven waiting on several subscribers at once (an iceoryx2 WaitSet: epoll, no polling).
/// Each wait tells the attached subscribers whether it reported them (see [`Subscriber::drain`]).
pub struct Waiter {
    ws: WaitSet<ipc::Service>,
    watched: RefCell<Vec<(WaitSetAttachmentId<ipc::Service>, Arc<Watch>)>>,
}

/// Keeps a subscriber attached to a [`Waiter`]; detaches on drop.
pub struct Attachment<'w, 'a> {
    guard: iceoryx2::waitset::WaitSetGuard<'w, 'a, ipc::Service>,
    waiter: &'w Waiter,
    watch: Arc<Watch>,
}

impl Drop for Attachment<'_, '_> {
    fn drop(&mut self) {
        let id = WaitSetAttachmentId::from_guard(&self.guard);
        self.waiter.watched.borrow_mut().retain(|(a, _)| *a != id);
        // Detached, its next drain takes everything again.
        self.watch.waited.store(false, Ordering::Relaxed);
    }
}

/// Attachments a [`Waiter`] holds without allocating (a process attaches three or four).
const WATCHED: usize = 8;

impl Waiter {
    /// An empty waiter.
    pub fn new() -> Result<Self, BusError> {
        let ws = WaitSetBuilder::new().create::<ipc::Service>().map_err(|e| bus_err("create waitset", "-", e))?;
        Ok(Self { ws, watched: RefCell::new(Vec::with_capacity(WATCHED)) })
    }

    /// Wakes this waiter when `sub` is notified.
    pub fn attach<'w, 'a, T: Message>(&'w self, sub: &'a Subscriber<T>) -> Result<Attachment<'w, 'a>, BusError> {
        let Some(l) = &sub.listener else {
            return Err(BusError {
                what: "attach to waitset",
                topic: sub.name.clone(),
                reason: "a quiet subscriber has no listener: create it with Node::subscriber".into(),
            });
        };
        let guard = self.ws.attach_notification(l).map_err(|e| bus_err("attach to waitset", &sub.name, e))?;
        self.watched.borrow_mut().push((WaitSetAttachmentId::from_guard(&guard), sub.watch.clone()));
        Ok(Attachment { guard, waiter: self, watch: sub.watch.clone() })
    }

    /// Blocks until a notification, `timeout`, or a termination signal. The caller then drains its
    /// subscribers (which also clears their notifications: the WaitSet is level-triggered).
    pub fn wait(&self, timeout: Duration) -> Result<Wake, BusError> {
        let mut notified = false;
        let watched = self.watched.borrow();
        let r = self
            .ws
            .wait_and_process_once_with_timeout(
                |id| {
                    notified = true;
                    if let Some((_, w)) = watched.iter().find(|(a, _)| *a == id) {
                        w.fired.store(true, Ordering::Relaxed);
                    }
                    CallbackProgression::Continue
                },
                timeout,
            )
            .map_err(|e| bus_err("wait on waitset", "-", e))?;
        if notified {
            for (_, w) in watched.iter() {
                w.waited.store(true, Ordering::Relaxed);
            }
        }
        // A signal interrupts the wait (`Interrupt`); the next wait reports the termination request.
        Ok(match r {
            iceoryx2::waitset::WaitSetRunResult::TerminationRequest => Wake::Terminate,
            _ if notified => Wake::Notified,
            _ => Wake::Timeout,
        })
    }
}

/// Nodes of stack `run_id` alive now (every node a [`Node`] of that run id opened and has not
/// dropped, in any process).
pub fn live_nodes(run_id: &str) -> Result<usize, BusError> {
    Ok(live_node_ids(run_id)?.len())
}

/// The ids of the live nodes of stack `run_id` (as [`cleanup_dead_nodes`] names a node it could
/// not clean).
pub fn live_node_ids(run_id: &str) -> Result<Vec<String>, BusError> {
    use iceoryx2::node::NodeView;
    let prefix = format!("dfuav-{run_id}-");
    let mut ids = Vec::new();
    iceoryx2::node::Node::<ipc::Service>::list(Config::global_config(), |s| {
        if let NodeState::Alive(v) = s {
            if v.details().as_ref().is_some_and(|d| d.name().as_str().starts_with(&prefix)) {
                ids.push(format!("{:?}", v.id()));
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| bus_err("list nodes", &format!("{prefix}*"), e))?;
    Ok(ids)
}

/// Removes what dead nodes of any stack left in shared memory (a crashed or killed process), and
/// dead nodes whose details are no longer readable (a process killed while it created its node).
/// Returns how many dead nodes were cleaned, and why the others could not be.
pub fn cleanup_dead_nodes() -> Result<(usize, Vec<String>), BusError> {
    use iceoryx2::node::NodeView;
    let mut cleaned = 0;
    let mut failed = Vec::new();
    iceoryx2::node::Node::<ipc::Service>::list(Config::global_config(), |state| {
        if let NodeState::Dead(view) = state {
            let ours = view.details().as_ref().is_none_or(|d| d.name().as_str().starts_with("dfuav-"));
            if ours {
                let id = format!("{:?}", view.id());
                match view.try_remove_stale_resources() {
                    Ok(()) => cleaned += 1,
                    Err(e) => failed.push(format!("node {id}: {e:?}")),
                }
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| bus_err("list nodes", "dfuav-*", e))?;
    Ok((cleaned, failed))
}

/// One published topic of a running stack.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LiveTopic {
    /// The stack's run id.
    pub run_id: String,
    /// The topic's short name.
    pub topic: String,
    /// Layout version in the service name.
    pub version: u32,
    /// Nodes attached to the service now (when readable).
    pub nodes: usize,
}

/// The topics of every stack visible on this machine (iceoryx2 publish-subscribe services named
/// `dfuav/<run-id>/<topic>/v<version>`), sorted.
pub fn list_live() -> Result<Vec<LiveTopic>, BusError> {
    use iceoryx2::prelude::*;
    use iceoryx2::service::static_config::messaging_pattern::MessagingPattern;
    let mut out = Vec::new();
    ipc::Service::list(Config::global_config(), |s| {
        if matches!(s.static_details.messaging_pattern(), MessagingPattern::PublishSubscribe(_)) {
            let name = s.static_details.name().as_str();
            let parts: Vec<&str> = name.split('/').collect();
            if let ["dfuav", run, topic, v] = parts.as_slice() {
                if let Some(version) = v.strip_prefix('v').and_then(|x| x.parse().ok()) {
                    let nodes = s.dynamic_details.as_ref().map_or(0, |d| d.nodes.len());
                    out.push(LiveTopic { run_id: (*run).to_owned(), topic: (*topic).to_owned(), version, nodes });
                }
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| BusError { what: "list services", topic: "dfuav/*".into(), reason: format!("{e:?}") })?;
    out.sort_by(|a, b| (&a.run_id, &a.topic).cmp(&(&b.run_id, &b.topic)));
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_publisher_is_checked_against_its_own_sequence_numbers() {
        let mut slots = [SeqSlot::default(); SEQ_SLOTS];
        let (real, forger) = (11u128, 22u128);
        assert_eq!(sequence(&mut slots, 1, real, 1, 1), Ok((0, false)));
        assert_eq!(sequence(&mut slots, 2, real, 1, 2), Ok((0, false)));
        // Another port under the same source with a huge number: its own sequence, counted as a
        // new publisher of that source; the real one goes on.
        assert_eq!(sequence(&mut slots, 3, forger, 1, u64::MAX - 1), Ok((0, true)));
        assert_eq!(sequence(&mut slots, 4, real, 1, 3), Ok((0, false)));
        assert_eq!(sequence(&mut slots, 5, forger, 1, 7), Err(Reject::Sequence { seq: 7, last: u64::MAX - 1 }));
        assert_eq!(sequence(&mut slots, 6, forger, 1, u64::MAX), Ok((0, false)));
        // A gap, and a repeat.
        assert_eq!(sequence(&mut slots, 7, real, 1, 6), Ok((2, false)));
        assert_eq!(sequence(&mut slots, 8, real, 1, 6), Err(Reject::Sequence { seq: 6, last: 6 }));
        // A subscriber that joins late sees no gap before a publisher's first message.
        assert_eq!(sequence(&mut slots, 9, 33, 2, 500), Ok((0, false)));
    }

    #[test]
    fn past_the_topics_publishers_the_one_seen_least_recently_makes_room() {
        let mut slots = [SeqSlot::default(); SEQ_SLOTS];
        for id in 1..=SEQ_SLOTS as u128 {
            sequence(&mut slots, id as u64, id, id as u32, 1).unwrap();
        }
        sequence(&mut slots, 100, 1, 1, 2).unwrap(); // publisher 1 is recent again
        sequence(&mut slots, 101, 99, 99, 1).unwrap(); // evicts publisher 2
        assert!(slots.iter().all(|s| s.id != 2) && slots.iter().any(|s| s.id == 1 && s.last == 2));
    }
}
