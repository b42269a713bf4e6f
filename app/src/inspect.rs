//! `dfuav-stack topics | echo | hz`: look at the topics of running stacks from the command line.

use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use bus::msg::LAYOUT_VERSION;
use bus::port::{LiveTopic, list_live};
use bus::port::{Message, Node};
use bus::topic::{self, Topic};

/// Lists the topics of every stack on this machine.
pub fn topics() -> Result<String> {
    let live = list_live().context("listing the iceoryx2 services")?;
    if live.is_empty() {
        return Ok("no dfuav-stack topics on this machine\n".into());
    }
    let mut s = format!("{:<32} {:<20} {:>7} {:>5}\n", "run id", "topic", "layout", "nodes");
    for t in live {
        let note = if t.version == LAYOUT_VERSION { "" } else { "  (other layout version)" };
        s.push_str(&format!(
            "{:<32} {:<20} {:>7} {:>5}{note}\n",
            t.run_id,
            t.topic,
            format!("v{}", t.version),
            t.nodes
        ));
    }
    Ok(s)
}

/// The run id to inspect: the one given, or the only stack that runs.
pub fn resolve_run_id(given: Option<String>) -> Result<String> {
    if let Some(id) = given {
        topic::check_run_id(&id).map_err(anyhow::Error::msg)?;
        return Ok(id);
    }
    let live: Vec<LiveTopic> = list_live()?;
    let mut ids: Vec<String> = live.into_iter().map(|t| t.run_id).collect();
    ids.dedup();
    match ids.len() {
        1 => Ok(ids.remove(0)),
        0 => bail!("no running stack found: start one, or name it with --run-id"),
        _ => bail!("several stacks run ({}): choose one with --run-id", ids.join(", ")),
    }
}

fn follow<T: Message>(
    topic: &Topic<T>,
    run_id: &str,
    window: Duration,
    count: Option<u64>,
    mut each: impl FnMut(&T),
) -> Result<(u64, Duration)> {
    let node = Node::new(&format!("inspect-{}", std::process::id()), run_id)?;
    let sub = node.subscriber(topic)?;
    let start = Instant::now();
    let mut n = 0u64;
    while start.elapsed() < window && count.is_none_or(|c| n < c) {
        sub.wait(Duration::from_millis(100))?;
        sub.drain(|m| {
            if count.is_none_or(|c| n < c) {
                n += 1;
                each(m);
            }
        })?;
    }
    let r = sub.rejects();
    if r.not_finite + r.out_of_range + r.sequence > 0 {
        tracing::warn!(
            "rejected: {} not finite, {} out of range, {} out of sequence; {} lost in gaps",
            r.not_finite,
            r.out_of_range,
            r.sequence,
            r.gaps
        );
    }
    Ok((n, start.elapsed()))
}

macro_rules! dispatch {
    ($name:expr, $f:ident, $($args:expr),*) => {
        match $name {
            "tick" => $f(&topic::TICK, $($args),*),
            "reference" => $f(&topic::REFERENCE, $($args),*),
            "measurement" => $f(&topic::MEASUREMENT, $($args),*),
            "ground_truth" => $f(&topic::GROUND_TRUTH, $($args),*),
            "state_estimate" => $f(&topic::STATE_ESTIMATE, $($args),*),
            "attitude_setpoint" => $f(&topic::ATTITUDE_SETPOINT, $($args),*),
            "actuator_cmd" => $f(&topic::ACTUATOR_CMD, $($args),*),
            "status" => $f(&topic::STATUS, $($args),*),
            other => unreachable!("{other} passed check_name"),
        }
    };
}

fn echo_typed<T: Message>(t: &Topic<T>, run_id: &str, window: Duration, count: Option<u64>) -> Result<u64> {
    let (n, _) = follow(t, run_id, window, count, |m| println!("{m:?}"))?;
    Ok(n)
}

fn hz_typed<T: Message>(t: &Topic<T>, run_id: &str, window: Duration) -> Result<(u64, Duration)> {
    follow(t, run_id, window, None, |_| {})
}

/// Prints decoded messages of `name` until `count` arrived or `window` passed; returns how many.
pub fn echo(name: &str, run_id: &str, window: Duration, count: Option<u64>) -> Result<u64> {
    let name = topic::check_name(name).map_err(anyhow::Error::msg)?;
    dispatch!(name, echo_typed, run_id, window, count)
}

/// The message rate of `name` over `window`.
pub fn hz(name: &str, run_id: &str, window: Duration) -> Result<String> {
    let name = topic::check_name(name).map_err(anyhow::Error::msg)?;
    let (n, took) = dispatch!(name, hz_typed, run_id, window)?;
    Ok(format!(
        "{name} in {run_id}: {n} messages in {:.3} s = {:.1} Hz\n",
        took.as_secs_f64(),
        n as f64 / took.as_secs_f64()
    ))
}
