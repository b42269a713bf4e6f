//! Ports over real iceoryx2 shared memory: delivery in order, validation on receive, isolation by
//! run id. Each test uses its own run id.

use std::time::Duration;

use bus::msg::{ActuatorCmd, Header};
use bus::port::Node;
use bus::topic::ACTUATOR_CMD;

fn run_id(tag: &str) -> String {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().subsec_nanos();
    format!("test-{tag}-{}-{nanos}", std::process::id())
}

fn cmd(cycle: u64, throttle: f64) -> ActuatorCmd {
    ActuatorCmd { header: Header { cycle, ..Default::default() }, throttle, ..Default::default() }
}

#[test]
fn messages_arrive_in_order_with_increasing_sequence_numbers() {
    let id = run_id("order");
    let a = Node::new("inner", &id).unwrap();
    let b = Node::new("plant", &id).unwrap();
    let sub = b.subscriber(&ACTUATOR_CMD).unwrap();
    let mut publ = a.publisher(&ACTUATOR_CMD).unwrap();
    assert_eq!(publ.subscribers(), 1);
    let mut got = Vec::new();
    for k in 0..200u64 {
        assert_eq!(publ.send(cmd(k, 0.5)).unwrap(), 1);
        sub.wait(Duration::from_secs(1)).unwrap();
        sub.drain(|m| got.push((m.header.cycle, m.header.seq))).unwrap();
    }
    assert_eq!(got.len(), 200);
    for (k, (cycle, seq)) in got.iter().enumerate() {
        assert_eq!((*cycle, *seq), (k as u64, k as u64 + 1));
    }
    assert_eq!(sub.rejects(), Default::default());
}

#[test]
fn nan_and_out_of_range_payloads_are_rejected_and_counted() {
    let id = run_id("reject");
    let n = Node::new("both", &id).unwrap();
    let sub = n.subscriber(&ACTUATOR_CMD).unwrap();
    let mut publ = n.publisher(&ACTUATOR_CMD).unwrap();
    let mut accepted = Vec::new();
    for m in [cmd(0, 0.5), cmd(1, f64::NAN), cmd(2, 1.7), cmd(3, 0.6)] {
        publ.send(m).unwrap();
        sub.drain(|m| accepted.push(m.header.cycle)).unwrap();
    }
    assert_eq!(accepted, vec![0, 3]);
    let r = sub.rejects();
    assert_eq!((r.not_finite, r.out_of_range, r.gaps), (1, 1, 0));
}

#[test]
fn two_stacks_with_different_run_ids_do_not_see_each_other() {
    let (id1, id2) = (run_id("iso1"), run_id("iso2"));
    let n1 = Node::new("a", &id1).unwrap();
    let n2 = Node::new("a", &id2).unwrap();
    let sub1 = n1.subscriber(&ACTUATOR_CMD).unwrap();
    let sub2 = n2.subscriber(&ACTUATOR_CMD).unwrap();
    let mut pub1 = n1.publisher(&ACTUATOR_CMD).unwrap();
    assert_eq!(pub1.send(cmd(7, 0.4)).unwrap(), 1);
    let mut seen1 = 0;
    let mut seen2 = 0;
    sub1.drain(|_| seen1 += 1).unwrap();
    sub2.drain(|_| seen2 += 1).unwrap();
    assert_eq!((seen1, seen2), (1, 0));
}

#[test]
fn a_bad_run_id_is_refused_by_name() {
    let e = Node::new("x", "a/b").err().expect("refused").to_string();
    assert!(e.contains("a/b") && e.contains("A-Za-z0-9"), "{e}");
}

#[test]
fn a_publishers_warm_up_is_absorbed_unread_and_anything_else_flagged_so_is_refused() {
    use bus::msg::flags::WARMUP;
    let id = run_id("warmup");
    let n = Node::new("both", &id).unwrap();
    let sub = n.subscriber(&ACTUATOR_CMD).unwrap();
    let mut publ = n.publisher(&ACTUATOR_CMD).unwrap();
    let mut got = Vec::new();
    // The warm-up starts the publisher's sequence unread: no gap before its first message.
    assert_eq!(publ.warm_up(5).unwrap(), 1);
    assert_eq!(sub.drain(|m| got.push(m.header.cycle)).unwrap(), 0);
    publ.send(cmd(0, 0.5)).unwrap();
    sub.drain(|m| got.push(m.header.cycle)).unwrap();
    assert_eq!(got, vec![0]);
    let r = sub.rejects();
    assert_eq!((r.warmups, r.gaps, r.out_of_range, r.restarts), (1, 0, 0, 0));
    // A second warm-up from the same publisher is refused, and so is a message of the stream
    // with the flag.
    publ.warm_up(5).unwrap();
    let mut flagged = cmd(1, 0.5);
    flagged.header.flags = WARMUP;
    publ.send(flagged).unwrap();
    publ.send(cmd(2, 0.5)).unwrap();
    sub.drain(|m| got.push(m.header.cycle)).unwrap();
    assert_eq!(got, vec![0, 2]);
    let r = sub.rejects();
    assert_eq!((r.warmups, r.out_of_range, r.gaps), (1, 2, 0));
    // A new publisher's first message flagged so but not the plain default (a payload) is refused.
    let mut other = n.publisher(&ACTUATOR_CMD).unwrap();
    let mut forged = cmd(3, 0.7);
    forged.header.flags = WARMUP;
    other.send(forged).unwrap();
    sub.drain(|m| got.push(m.header.cycle)).unwrap();
    assert_eq!(got, vec![0, 2]);
    assert_eq!((sub.rejects().warmups, sub.rejects().out_of_range), (1, 3));
}

#[test]
fn a_waiter_tells_each_attached_subscriber_whether_it_was_woken() {
    use bus::port::{Waiter, Wake};
    use bus::topic::GROUND_TRUTH;
    let id = run_id("watch");
    let n = Node::new("both", &id).unwrap();
    let (sub, other) = (n.subscriber(&ACTUATOR_CMD).unwrap(), n.subscriber(&GROUND_TRUTH).unwrap());
    let (mut publ, mut poke) = (n.publisher(&ACTUATOR_CMD).unwrap(), n.publisher(&GROUND_TRUTH).unwrap());
    let waiter = Waiter::new().unwrap();
    let attached = (waiter.attach(&sub).unwrap(), waiter.attach(&other).unwrap());
    let (short, long) = (Duration::from_millis(5), Duration::from_secs(1));
    let mut got = Vec::new();
    let take = |got: &mut Vec<u64>| sub.drain(|m| got.push(m.header.cycle)).unwrap();
    // A wake for the other subscriber, then one for this one: each drain takes what woke it.
    poke.send(Default::default()).unwrap();
    assert_eq!(waiter.wait(long).unwrap(), Wake::Notified);
    assert_eq!(take(&mut got), 0);
    other.drain(|_| {}).unwrap();
    publ.send(cmd(0, 0.5)).unwrap();
    assert_eq!(waiter.wait(long).unwrap(), Wake::Notified);
    assert_eq!(take(&mut got), 1);
    other.drain(|_| {}).unwrap();
    // Sent with no wait since the last drain: the next drain takes them.
    publ.send(cmd(1, 0.5)).unwrap();
    publ.send(cmd(2, 0.5)).unwrap();
    assert_eq!(take(&mut got), 2);
    // Their notification went with them: the next wait times out.
    assert_eq!(waiter.wait(short).unwrap(), Wake::Timeout);
    // Sent after a wake that did not report it (its notification came after the wait): the
    // drain takes it and its notification with it, so it wakes nobody again.
    poke.send(Default::default()).unwrap();
    assert_eq!(waiter.wait(long).unwrap(), Wake::Notified);
    publ.send(cmd(3, 0.5)).unwrap();
    assert_eq!(take(&mut got), 1);
    other.drain(|_| {}).unwrap();
    assert_eq!(waiter.wait(short).unwrap(), Wake::Timeout);
    // After a wait that timed out a drain takes everything there (the safety net).
    assert_eq!(waiter.wait(short).unwrap(), Wake::Timeout);
    publ.send(cmd(4, 0.5)).unwrap();
    assert_eq!(take(&mut got), 1);
    // Detached, a drain takes everything there whatever the waits saw.
    poke.send(Default::default()).unwrap();
    assert_eq!(waiter.wait(long).unwrap(), Wake::Notified);
    drop(attached);
    publ.send(cmd(5, 0.5)).unwrap();
    assert_eq!(take(&mut got), 1);
    assert_eq!(got, [0, 1, 2, 3, 4, 5]);
    assert_eq!(sub.rejects(), Default::default());
}
