//! The one loop every stage of the chain runs (estimator, mpc-outer, mpc-inner): wake on the
//! input that completes its cycle, take the side inputs and the references, step when the cycle
//! is ready, publish the status and the output (with the injected stalls, delays and faults).
//!
//! A stage says what it waits for and how it steps ([`Stage`]); the loop is the same for all.

use anyhow::Result;
use bus::msg::{self, Validate};
use bus::port::{BusError, Message, Node, Subscriber, Waiter};
use bus::topic::{self, Topic};

use crate::faults::Corrupt;
use crate::inject::pause;
use crate::process::{Process, connect_and_warm_up, event_loop, is_fallback, say_warmed};
use crate::record::Rec;

/// A stage of the chain as its process runs it.
pub trait Stage {
    /// The message that completes the stage's cycle: it wakes on it.
    type Input: Message + bus::schema::Recordable;
    /// What it publishes each cycle.
    type Output: Message + Corrupt + bus::schema::Recordable;
    /// The topic of its input.
    const INPUT: Topic<Self::Input>;
    /// The topic of its output.
    const OUTPUT: Topic<Self::Output>;
    /// Declares the recorder channels of its side inputs (before the loop's own: the input, the
    /// reference, the output, the status).
    fn declare(&mut self, rec: &mut Rec) -> Result<()>;
    /// Drains the inputs it takes besides its own and the references (the fed-back command, the
    /// estimate), each wake before the cycle's input; records what it applies at once.
    fn drain_side(&mut self, rec: &mut Rec) -> Result<(), BusError>;
    /// Records the side inputs a step consumed: after its output, before the loop's records of the
    /// cycle (a replay's order: side inputs, input, reference, output, status).
    fn record_side(&self, _rec: &mut Rec) {}
    /// Whether cycle k of `input` may be computed now, its reference k being there.
    fn ready(&self, input: &Self::Input, realtime: bool) -> bool;
    /// The step: the output and the status of cycle k (`input_latency_ns` is the loop's).
    fn step(&mut self, input: &Self::Input, r: &msg::Reference) -> Result<(Self::Output, msg::Status)>;
    /// After a step: forget what the cycle consumed besides its input.
    fn consumed(&mut self) {}
    /// Whether the stage also wakes on its references under the realtime schedule (the estimator:
    /// there a reference can come after the measurement it goes with, and a stage that woke only on
    /// its input would wait a whole period for the next one). The others get theirs a cycle ahead;
    /// in lockstep every stage does (the plant measures on the reference).
    const WAKES_ON_REFERENCE: bool = false;
    /// Whether the stage starts its next step from the command the plant applied when that was
    /// not the cascade's (the fallback's, or one held over a miss): it then takes the plant's
    /// GroundTruth (bumpless hand-back).
    const TAKES_APPLIED: bool = false;
    /// Starts the next step from `applied`, the command the plant applied (see
    /// [`Stage::TAKES_APPLIED`]).
    fn on_applied(&mut self, _applied: &[f64; 4]) {}
    /// Whether `err` of [`Stage::step`] is an input the stage refused (its state untouched): the
    /// loop skips the cycle with a warning instead of ending the process.
    fn refuses(&self, _err: &anyhow::Error) -> bool {
        false
    }
}

/// What the plant applied when it was not the cascade's command: the loops start their next
/// step from it (bumpless hand-back). The loops read only `applied` and the flags of the plant's
/// GroundTruth (the actuator feedback), never its state.
#[derive(Default)]
pub struct AppliedByOthers(Option<msg::GroundTruth>);

impl AppliedByOthers {
    /// Keeps the latest truth to arrive (by arrival, not by cycle number: a forged cycle far ahead
    /// must not hide the real ones that follow).
    pub fn offer(&mut self, t: &msg::GroundTruth) {
        self.0 = Some(*t);
    }

    /// Before a stage steps cycle `k`: the newest truth before `k`, when the plant applied the
    /// fallback's command or held one over a miss (each truth taken once). The stage starts from
    /// its `applied`; the process records it as an input (a replay feeds it again).
    pub fn take(&mut self, k: u64) -> Option<msg::GroundTruth> {
        let t = self.0.filter(|t| t.header.cycle < k)?;
        self.0 = None;
        (t.header.flags & (msg::flags::HELD | msg::flags::FALLBACK) != 0).then_some(t)
    }
}

/// The references of the cycles a stage may still step: the current one, the next (the supervisor
/// sends reference k + 1 while cycle k is still being computed) and, realtime, those it sends ahead
/// and those a supervisor that was held up sends at once when it runs again (every reference it
/// owes, in one burst: with two slots a burst of more than two lost the ones the stage was about
/// to step on).
pub struct References(Box<[Option<msg::Reference>; REFERENCE_SLOTS]>);

/// Slots of [`References`]: the references the supervisor sends ahead under the realtime schedule
/// (`supervisor::stack::reference_lookahead`: 4-29 cycles) with a burst after a supervisor held
/// up, every one the stage has not stepped yet. (8 until 2026-12-21, when references went out one
/// cycle ahead; a slot is 13.6 kB.)
pub const REFERENCE_SLOTS: usize = 32;

impl Default for References {
    fn default() -> Self {
        // (Built on the heap: 32 slots of 13.6 kB are too much for a thread's stack.)
        let slots: Box<[Option<msg::Reference>]> = vec![None; REFERENCE_SLOTS].into_boxed_slice();
        Self(slots.try_into().expect("REFERENCE_SLOTS slots"))
    }
}

impl References {
    /// Keeps `r` in its cycle's slot.
    pub fn insert(&mut self, r: &msg::Reference) {
        self.0[(r.header.cycle % REFERENCE_SLOTS as u64) as usize] = Some(*r);
    }
    /// The reference of cycle `k`, if it is there (borrowed: a reference is 13.6 kB).
    pub fn get(&self, k: u64) -> Option<&msg::Reference> {
        self.0[(k % REFERENCE_SLOTS as u64) as usize].as_ref().filter(|r| r.header.cycle == k)
    }
}

/// The fed-back command as a stage takes it: per drain, the newest, the fallback's over the
/// loop's; and the last cycle fed back (lockstep: cycle k waits for command k - 1).
pub struct Commands {
    cmds: Subscriber<msg::ActuatorCmd>,
    last: Option<u64>,
    channel: Option<flightrec::Channel<msg::ActuatorCmd>>,
}

impl Commands {
    /// Subscribes (quietly: the stage does not wake on commands) on `node`.
    pub fn new(node: &Node) -> Result<Self, BusError> {
        Ok(Self { cmds: node.quiet_subscriber(&topic::ACTUATOR_CMD)?, last: None, channel: None })
    }

    /// Declares the recorder channel of the applied commands.
    pub fn declare(&mut self, rec: &mut Rec) -> Result<()> {
        self.channel = rec.channel("in", &topic::ACTUATOR_CMD)?;
        Ok(())
    }

    /// Drains the commands; records the one the stage applies and gives it to `on`.
    pub fn drain(&mut self, rec: &mut Rec, on: impl FnOnce(&msg::ActuatorCmd)) -> Result<(), BusError> {
        let mut applied = None;
        self.cmds.drain(|c| offer(&mut applied, c))?;
        if let Some(c) = applied {
            rec.put(self.channel, &c);
            on(&c);
            self.last = Some(c.header.cycle);
        }
        Ok(())
    }

    /// Cycle `k` has its predecessor's command (or is the first).
    pub fn follows(&self, k: u64) -> bool {
        k == 0 || self.last == Some(k - 1)
    }
}

/// Offers `c` to the command a drain applies: the newest, the fallback's over the loop's.
fn offer(applied: &mut Option<msg::ActuatorCmd>, c: &msg::ActuatorCmd) {
    match applied {
        Some(a) if a.header.cycle > c.header.cycle => {}
        Some(a) if a.header.cycle == c.header.cycle && is_fallback(a) => {}
        _ => *applied = Some(*c),
    }
}

/// Runs the stage `make` builds (after the loop's ports exist) until the shutdown tick, a
/// termination signal, or the supervisor's death.
pub fn run<S: Stage>(p: &mut Process, make: impl FnOnce(&Node) -> Result<S>) -> Result<()> {
    // (Lockstep: the plant measures on the reference, so it is always there first.)
    let wake_on_refs = S::WAKES_ON_REFERENCE && p.realtime;
    let refs = match wake_on_refs {
        true => p.node.subscriber(&topic::REFERENCE)?,
        false => p.node.quiet_subscriber(&topic::REFERENCE)?,
    };
    let inputs = p.node.subscriber(&S::INPUT)?;
    let mut out = p.node.publisher(&S::OUTPUT)?;
    let mut stage = make(p.node)?;
    let truths = if S::TAKES_APPLIED { Some(p.node.quiet_subscriber(&topic::GROUND_TRUTH)?) } else { None };
    stage.declare(&mut p.rec)?;
    let (rec_in, rec_ref, rec_out, rec_status) = (
        p.rec.channel("in", &S::INPUT)?,
        p.rec.channel("in", &topic::REFERENCE)?,
        p.rec.channel("out", &S::OUTPUT)?,
        p.rec.channel("out", &topic::STATUS)?,
    );
    let rec_truth = if S::TAKES_APPLIED { p.rec.channel("in", &topic::GROUND_TRUTH)? } else { None };
    let mut others = AppliedByOthers::default();
    p.rec.start()?;
    connect_and_warm_up(p.node, &mut out, &S::OUTPUT, p.role.source())?;
    p.announce()?;
    let waiter = Waiter::new()?;
    let _attached = (
        waiter.attach(&p.ticks)?,
        waiter.attach(&inputs)?,
        if wake_on_refs { Some(waiter.attach(&refs)?) } else { None },
    );
    let (mut refs_k, mut pending) = (References::default(), None::<(S::Input, u64, u64)>);
    let role = p.role;
    // The transport delay of the output is the same every cycle.
    let hold = crate::inject::Topic::of(&S::OUTPUT).and_then(|t| p.inject.transport_delay(t));
    let (realtime, ts_s, inject) = (p.realtime, p.ts_s, p.inject);
    let (ticks, status, faults, rec) = (&p.ticks, &mut p.status, &mut p.faults, &mut p.rec);
    let mut warmed = false;
    event_loop(&waiter, p.parent, || {
        let stop = crate::process::shutdown_requested(ticks)?;
        // (The thread's CPU time, a system call each read, is the realtime attribution's evidence:
        // lockstep has no deadline to miss and leaves `cpu_ns` 0.)
        let cpu_now = || if realtime { crate::rt::thread_cpu_ns() } else { 0 };
        inputs.drain(|i| pending = Some((*i, msg::monotonic_ns(), cpu_now())))?;
        // (Usually nothing new: the side inputs were taken after the last output, off the
        // critical path; see below.)
        stage.drain_side(rec)?;
        if let Some(truths) = &truths {
            truths.drain(|t| others.offer(t))?;
        }
        // The references come ahead (the supervisor sends them at the boundary, while the chain
        // runs): with the cycle's own there and the stage about to step, the rest wait until
        // after the output. Otherwise they are taken now (a stage that waited on them must not
        // be woken again by the same notification).
        let steps_now =
            pending.as_ref().is_some_and(|(i, ..)| refs_k.get(i.header().cycle).is_some() && stage.ready(i, realtime));
        if !steps_now {
            refs.drain(|r| refs_k.insert(r))?;
        }
        say_warmed(ticks, status, role, &mut warmed)?;
        if let Some((input, received, cpu0)) = pending {
            let k = input.header().cycle;
            if let Some(r) = refs_k.get(k).filter(|_| stage.ready(&input, realtime)) {
                if let Some(t) = others.take(k) {
                    rec.put(rec_truth, &t);
                    stage.on_applied(&t.applied);
                }
                let t_s = k as f64 * ts_s;
                let stall = inject.stall(role, k);
                let injected = stall.is_some() || hold.is_some() || faults.acts_at(t_s);
                pause(stall);
                pause(faults.stall(t_s));
                crate::inject::burn(inject.busy_stall(role, k));
                let (output, mut st) = match stage.step(&input, r) {
                    Ok(out) => out,
                    // (The bus refuses non-finite inputs before they get here.)
                    Err(err) if stage.refuses(&err) => {
                        tracing::warn!("cycle {k}: {err}");
                        stage.record_side(rec);
                        rec.put(rec_in, &input);
                        rec.put(rec_ref, r);
                        pending = None;
                        stage.consumed();
                        return Ok(stop);
                    }
                    Err(err) => return Err(err.context(format!("cycle {k}"))),
                };
                st.input_latency_ns = received.saturating_sub(input.header().publish_ns);
                if injected {
                    st.header.flags |= msg::flags::INJECTED;
                }
                // The output's fate is decided before the status, which says how long the
                // output is held back after it.
                let fate = if faults.is_empty() { Default::default() } else { faults.output(t_s) };
                st.held_back_ns = (hold.unwrap_or_default() + fate.delay.unwrap_or_default()).as_nanos() as u64;
                st.window_ns = msg::monotonic_ns().saturating_sub(received);
                st.cpu_ns = cpu_now().saturating_sub(cpu0);
                // Status first: the supervisor wakes on the cycle's last message only.
                status.send(st)?;
                pause(hold);
                crate::faults::Injector::deliver(fate, output, &mut out)?;
                // Off the critical path from here: on a shared core the output's consumer, of a
                // higher priority, has run the rest of the chain before this goes on. The records
                // of the cycle in the order the stage consumed and produced them (a replay's
                // order), then the side inputs and the references that came meanwhile (the
                // command of this cycle is among them: the next step starts from it).
                stage.record_side(rec);
                rec.put(rec_in, &input);
                rec.put(rec_ref, r);
                rec.put(rec_out, &output);
                rec.put(rec_status, &st);
                pending = None;
                stage.consumed();
                stage.drain_side(rec)?;
                refs.drain(|r| refs_k.insert(r))?;
            }
        }
        Ok(stop)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use bus::msg::Source;

    fn reference(cycle: u64) -> msg::Reference {
        let mut r = msg::Reference::default();
        r.header.cycle = cycle;
        r
    }

    fn cmd(cycle: u64, fallback: bool) -> msg::ActuatorCmd {
        let mut c = msg::ActuatorCmd::default();
        c.header.cycle = cycle;
        if fallback {
            c.header.source = Source::Supervisor as u32;
            c.header.flags |= msg::flags::FALLBACK;
        } else {
            c.header.source = Source::MpcInner as u32;
        }
        c
    }

    #[test]
    fn a_stage_loop_keeps_the_references_of_a_burst_after_a_held_up_supervisor() {
        let mut refs = References::default();
        assert!(refs.get(0).is_none());
        // A supervisor held up for seven periods sends references 4 to 10 at once while the
        // stage still has cycle 4 to step (it had two slots: 4 was overwritten by 6).
        for k in 4..=10 {
            refs.insert(&reference(k));
        }
        for k in 4..=10 {
            assert_eq!(refs.get(k).map(|r| r.header.cycle), Some(k));
        }
        // Cycle 4 + REFERENCE_SLOTS takes 4's slot: 4 is gone, and a slot never answers for another cycle.
        let next = 4 + REFERENCE_SLOTS as u64;
        refs.insert(&reference(next));
        assert!(refs.get(4).is_none());
        assert_eq!(refs.get(next).map(|r| r.header.cycle), Some(next));
        assert!(refs.get(11).is_none() && refs.get(next + REFERENCE_SLOTS as u64).is_none());
    }

    #[test]
    fn a_loop_starts_from_the_newest_applied_command_only_when_it_was_not_its_own() {
        let truth = |cycle: u64, flags: u32, a: f64| {
            let mut t = msg::GroundTruth::default();
            t.header.cycle = cycle;
            t.header.flags = flags;
            t.applied = [a; 4];
            t
        };
        let mut o = AppliedByOthers::default();
        assert_eq!(o.take(5), None);
        // The loop's own command applied: nothing to start from.
        o.offer(&truth(4, msg::flags::STAGE_CMD, 0.1));
        assert_eq!(o.take(5), None);
        // The fallback's, or a held one: the step of cycle 5 starts from it, once.
        o.offer(&truth(4, msg::flags::FALLBACK | msg::flags::STAGE_CMD, 0.2));
        assert_eq!(o.take(5).map(|t| t.applied), Some([0.2; 4]));
        assert_eq!(o.take(5), None);
        // The latest to arrive wins; one not before the cycle waits.
        o.offer(&truth(u64::MAX, msg::flags::HELD, 0.4));
        o.offer(&truth(5, msg::flags::HELD, 0.3));
        assert_eq!(o.take(5), None, "truth 5 is not before cycle 5");
        assert_eq!(o.take(6).map(|t| t.applied), Some([0.3; 4]));
    }

    #[test]
    fn a_drain_applies_the_newest_command_and_the_fallbacks_over_the_loops() {
        let offer_all = |cmds: &[msg::ActuatorCmd]| {
            let mut a = None;
            cmds.iter().for_each(|c| offer(&mut a, c));
            a.map(|c| (c.header.cycle, is_fallback(&c)))
        };
        assert_eq!(offer_all(&[]), None);
        assert_eq!(offer_all(&[cmd(3, false)]), Some((3, false)));
        // Same cycle: the fallback's wins, in either order.
        assert_eq!(offer_all(&[cmd(3, false), cmd(3, true)]), Some((3, true)));
        assert_eq!(offer_all(&[cmd(3, true), cmd(3, false)]), Some((3, true)));
        // A newer cycle wins over an older one, whoever sent it; an older never replaces a newer.
        assert_eq!(offer_all(&[cmd(3, true), cmd(4, false)]), Some((4, false)));
        assert_eq!(offer_all(&[cmd(4, false), cmd(3, true)]), Some((4, false)));
        // A loop's command is not a fallback's because of the flag alone: the source counts too.
        let mut forged = cmd(5, false);
        forged.header.flags |= msg::flags::FALLBACK;
        assert!(!is_fallback(&forged));
    }
}
