//! A process's flight recorder (`--record`): what it consumed and published, every cycle, into
//! `<dir>/<role>.<incarnation>.mcap` (the `flightrec` crate); nothing when recording is off.

use std::path::Path;

use anyhow::Result;

use crate::resume::Resume;
use crate::role::Role;

/// A process's flight recorder (`--record`), or nothing: the channels are declared while it is
/// being built, and every record is one call that does nothing when recording is off.
pub struct Rec {
    builder: Option<flightrec::RecorderBuilder>,
    rec: Option<flightrec::Recorder>,
}

impl Rec {
    /// Opens the recorder of `role` into `dir` (none: recording off).
    /// A recording that cannot be opened (a full disk, say) costs the recording, not the flight.
    pub fn open(dir: Option<&Path>, role: Role) -> Result<Self> {
        let builder = dir.and_then(|d| match flightrec::RecorderBuilder::create(d, role.name()) {
            Ok(b) => Some(b),
            Err(e) => {
                tracing::warn!("{}: flying without the flight recorder: {e}", role.name());
                None
            }
        });
        Ok(Self { builder, rec: None })
    }

    /// Declares `/<role>/<direction>/<topic>`.
    pub fn channel<T: bus::schema::Recordable>(
        &mut self,
        direction: &str,
        t: &bus::topic::Topic<T>,
    ) -> Result<Option<flightrec::Channel<T>>> {
        Ok(self.builder.as_mut().map(|b| b.channel::<T>(direction, t.name)).transpose()?)
    }

    /// Under SCHED_FIFO: moves the writer thread (created SCHED_OTHER) to SCHED_FIFO at
    /// [`crate::role::RECORDER_FIFO`], below every stage. A SCHED_OTHER writer on a core the chain
    /// keeps busy is starved; with it the stages went silent for 100 ms at 4 kHz, something running
    /// ahead of every SCHED_FIFO thread of their core, most likely the kernel's fair server (a
    /// deadline server that gives starved SCHED_OTHER threads their share), and never with the
    /// writers SCHED_FIFO or the recorder off (docs/stack.md, "The collapse at 4 kHz, found").
    /// As the lowest SCHED_FIFO thread it writes in the chain's idle time and never preempts a
    /// stage; when it falls behind, records are dropped and counted, the flight goes on.
    pub fn writer_fifo(&self, what: &str) -> bool {
        match self.rec.as_ref().and_then(|r| r.writer_thread()) {
            Some(t) => crate::rt::request_fifo_for(what, t, crate::role::RECORDER_FIFO),
            None => false,
        }
    }

    /// Writes what a restarted process resumed from.
    pub fn resumed(&mut self, resume: &Resume) -> Result<()> {
        if let Some(b) = self.builder.as_mut() {
            let entries = std::collections::BTreeMap::from([("json".to_owned(), serde_json::to_string(resume)?)]);
            b.metadata("resume", entries)?;
        }
        Ok(())
    }

    /// Starts recording (after the channels are declared).
    pub fn start(&mut self) -> Result<()> {
        if let Some(b) = self.builder.take() {
            match b.start() {
                Ok(r) => self.rec = Some(r),
                Err(e) => tracing::warn!("flying without the flight recorder: {e}"),
            }
        }
        Ok(())
    }

    /// Records `m` on `ch` (no allocation; nothing when recording is off).
    pub fn put<T: bus::schema::Recordable>(&mut self, ch: Option<flightrec::Channel<T>>, m: &T) {
        if let (Some(r), Some(c)) = (self.rec.as_mut(), ch) {
            r.record(c, m);
        }
    }

    /// Closes the file; the records it had to drop are logged.
    pub fn finish(&mut self) {
        if let Some(r) = self.rec.take() {
            match r.finish() {
                Ok(s) if s.dropped > 0 => {
                    tracing::warn!("{}: {} messages recorded, {} dropped", s.path.display(), s.messages, s.dropped)
                }
                Ok(s) => tracing::info!("{}: {} messages recorded ({} B)", s.path.display(), s.messages, s.bytes),
                Err(e) => tracing::warn!("the flight recording failed: {e}"),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// (policy, rt priority) of this process's thread named `name` (`/proc/self/task/*/stat`, fields
    /// 41 and 40; policy 1 is SCHED_FIFO, 0 SCHED_OTHER).
    fn policy_of(name: &str) -> Option<(u32, u32)> {
        for t in std::fs::read_dir("/proc/self/task").ok()?.flatten() {
            let comm = std::fs::read_to_string(t.path().join("comm")).unwrap_or_default();
            if comm.trim() != name {
                continue;
            }
            // A thread of that name may end between the listing and this read (another test's
            // recorder): look on rather than answer "none".
            let Ok(stat) = std::fs::read_to_string(t.path().join("stat")) else { continue };
            // Fields after the command's closing parenthesis, the state (field 3) first.
            let rest: Vec<&str> = stat.rsplit_once(')')?.1.split_whitespace().collect();
            return Some((rest[41 - 3].parse().ok()?, rest[40 - 3].parse().ok()?));
        }
        None
    }

    #[test]
    fn the_writer_thread_takes_the_recorders_fifo_priority_when_asked() {
        let dir = std::env::temp_dir().join(format!("dfuav-rec-fifo-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        assert!(!Rec::open(None, Role::MpcOuter).unwrap().writer_fifo("off"), "no recorder, no writer");
        let mut rec = Rec::open(Some(&dir), Role::MpcOuter).unwrap();
        let ch = rec.channel("out", &bus::topic::STATUS).unwrap();
        rec.start().unwrap();
        let name = format!("rec-{}", Role::MpcOuter.name());
        // (The new thread names itself when it first runs: on a loaded machine, a while after
        // the spawn.)
        let start = std::time::Instant::now();
        while policy_of(&name).is_none() && start.elapsed() < std::time::Duration::from_secs(20) {
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        assert_eq!(policy_of(&name), Some((0, 0)), "the writer starts SCHED_OTHER");
        // Granted where the process may use SCHED_FIFO (root, CAP_SYS_NICE), refused elsewhere.
        let granted = rec.writer_fifo("test recorder");
        let want = if granted { (1, u32::from(crate::role::RECORDER_FIFO)) } else { (0, 0) };
        assert_eq!(policy_of(&name), Some(want), "granted: {granted}");
        rec.put(ch, &bus::msg::Status::default());
        rec.finish();
        std::fs::remove_dir_all(&dir).ok();
    }
}
