//! Typed, event-driven ports: publisher + notifier, subscriber + listener.

use std::cell::Cell;
use std::fmt::Debug;
use std::time::Duration;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher as IoxPublisher;
use iceoryx2::port::subscriber::Subscriber as IoxSubscriber;
use iceoryx2::prelude::*;

use crate::msg::{
    ActuatorCmd, AttitudeSetpoint, Fault, GroundTruth, Header, Measurement, Reference, Reject, StateEstimate, Status,
    Tick, Validate,
};
use crate::qos;
use crate::topic::{Topic, check_run_id};

type PubSubFactory<T> = iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()>;
type EventFactory = iceoryx2::service::port_factory::event::PortFactory<ipc::Service>;

/// A payload that can travel on the bus.
pub trait Message: Validate + Copy + Debug + ZeroCopySend + 'static {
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
message!(Tick, Reference, Measurement, GroundTruth, StateEstimate, AttitudeSetpoint, ActuatorCmd, Status, Fault);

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
        let subscriber = ps.subscriber_builder().create().map_err(|e| bus_err("create subscriber", &name, e))?;
        let listener = if listen {
            Some(ev.listener_builder().create().map_err(|e| bus_err("create listener", &name, e))?)
        } else {
            None
        };
        Ok(Subscriber {
            subscriber,
            listener,
            last_seq: Cell::new([0; SOURCES]),
            rejects: Cell::new(Rejects::default()),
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
    /// Sequence numbers that did not increase.
    pub sequence: u64,
    /// Sequence gaps seen (messages lost or overwritten).
    pub gaps: u64,
    /// Publishers that started over (a restarted process's first message, sequence 1, after any
    /// other): accepted, and the sequence check starts again.
    pub restarts: u64,
}

/// Receives `T`, validates it and counts what it refuses.
pub struct Subscriber<T: Message> {
    subscriber: IoxSubscriber<ipc::Service, T, ()>,
    listener: Option<Listener<ipc::Service>>,
    /// Last accepted sequence number per publishing process (`header.source`, 0 for unknown).
    last_seq: Cell<[u64; SOURCES]>,
    rejects: Cell<Rejects>,
    name: String,
}

/// Distinct `header.source` values a subscriber tracks sequences for (a topic such as status has
/// one publisher per process).
const SOURCES: usize = 8;

impl<T: Message> Subscriber<T> {
    /// Refusals so far.
    pub fn rejects(&self) -> Rejects {
        self.rejects.get()
    }

    /// The service name.
    pub fn name(&self) -> &str {
        &self.name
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
    pub fn drain(&self, mut f: impl FnMut(&T)) -> Result<usize, BusError> {
        if let Some(l) = &self.listener {
            l.try_wait(|_| {}).map_err(|e| bus_err("drain listener", &self.name, e))?;
        }
        let mut accepted = 0;
        let mut rejects = self.rejects.get();
        let mut seqs = self.last_seq.get();
        while let Some(sample) = self.subscriber.receive().map_err(|e| bus_err("receive", &self.name, e))? {
            let msg: T = *sample;
            drop(sample); // return the chunk to the publisher at once
            let seq = msg.header().seq;
            let src = msg.header().source as usize;
            let last_seq = &mut seqs[if src < SOURCES { src } else { 0 }];
            let last = *last_seq;
            // A restarted process numbers from 1 again.
            let restarted = seq == 1 && last >= 1;
            let verdict = if seq <= last && !restarted { Err(Reject::Sequence { seq, last }) } else { msg.check() };
            if restarted {
                rejects.restarts += 1;
            }
            match verdict {
                Ok(()) if restarted => {
                    *last_seq = seq;
                    accepted += 1;
                    f(&msg);
                }
                Ok(()) => {
                    if seq > last + 1 {
                        rejects.gaps += seq - last - 1;
                    }
                    *last_seq = seq;
                    accepted += 1;
                    f(&msg);
                }
                Err(Reject::NotFinite(_)) => {
                    rejects.not_finite += 1;
                    *last_seq = seq;
                }
                Err(Reject::OutOfRange(_)) => {
                    rejects.out_of_range += 1;
                    *last_seq = seq;
                }
                Err(Reject::Sequence { .. }) => rejects.sequence += 1,
            }
        }
        self.rejects.set(rejects);
        self.last_seq.set(seqs);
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
pub struct Waiter {
    ws: WaitSet<ipc::Service>,
}

/// Keeps a subscriber attached to a [`Waiter`]; detaches on drop.
pub type Attachment<'w, 'a> = iceoryx2::waitset::WaitSetGuard<'w, 'a, ipc::Service>;

impl Waiter {
    /// An empty waiter.
    pub fn new() -> Result<Self, BusError> {
        let ws = WaitSetBuilder::new().create::<ipc::Service>().map_err(|e| bus_err("create waitset", "-", e))?;
        Ok(Self { ws })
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
        self.ws.attach_notification(l).map_err(|e| bus_err("attach to waitset", &sub.name, e))
    }

    /// Blocks until a notification, `timeout`, or a termination signal. The caller then drains its
    /// subscribers (which also clears their notifications: the WaitSet is level-triggered).
    pub fn wait(&self, timeout: Duration) -> Result<Wake, BusError> {
        let mut notified = false;
        let r = self
            .ws
            .wait_and_process_once_with_timeout(
                |_| {
                    notified = true;
                    CallbackProgression::Continue
                },
                timeout,
            )
            .map_err(|e| bus_err("wait on waitset", "-", e))?;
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
    use iceoryx2::node::NodeView;
    let prefix = format!("dfuav-{run_id}-");
    let mut n = 0;
    iceoryx2::node::Node::<ipc::Service>::list(Config::global_config(), |s| {
        if let NodeState::Alive(v) = s {
            if v.details().as_ref().is_some_and(|d| d.name().as_str().starts_with(&prefix)) {
                n += 1;
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| bus_err("list nodes", &format!("{prefix}*"), e))?;
    Ok(n)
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
