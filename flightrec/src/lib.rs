//! # flightrec: the flight recorder of dfuav-stack
//!
//! Each process of the stack records what it consumed and what it published, every cycle, into an
//! MCAP file (docs/stack.md "Flight recorder"): one channel per topic and direction
//! (`/<process>/in/<topic>`, `/<process>/out/<topic>`), each message with its `ros2msg` schema and
//! its CDR bytes ([`bus::schema`]), so the file opens in an MCAP viewer such as Foxglove.
//!
//! - [`RecorderBuilder`] opens the file and declares the channels (allocates; before the flight).
//! - [`Recorder::record`] is the realtime path: it takes a preallocated slot, copies the message's
//!   bytes into it and hands it to the writer thread through a wait-free ring ([`WRITER_POLL`]).
//!   No allocation, no system call and no waiting on the writer; when every slot is in flight the
//!   record is dropped and counted.
//! - The writer thread (normal priority; under the realtime schedule the process moves it to the
//!   lowest SCHED_FIFO priority, `node::record::Rec::writer_fifo`) encodes, compresses (zstd chunks)
//!   and writes, then returns the slot; it sleeps [`WRITER_POLL`] when it finds nothing to write.
//!   [`Recorder::finish`] drains it and closes the file.
//! - [`merge`] joins the processes' files of a run into one; [`Recording::read`] reads one back for a
//!   replay.
//!
//! Used by the process loops (supervisor `roles`) and the `replay` command.
#![warn(missing_docs)]

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::marker::PhantomData;
use std::path::{Path, PathBuf};
use std::thread::JoinHandle;

use rtrb::{Consumer, Producer, RingBuffer};

use bus::schema::{MAX_RAW, Recordable};

/// Slots in flight by default: 5 s of a 2 kHz stage's five records per cycle would need 50 000;
/// the writer keeps up with far more than a cycle's worth, so 1024 (14 MB) absorbs its stalls.
pub const DEFAULT_SLOTS: usize = 1024;

/// What went wrong with a recording.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// The file could not be created, written or read.
    #[error("{what} {path}: {source}")]
    Io {
        /// The operation.
        what: &'static str,
        /// The file.
        path: PathBuf,
        /// The reason.
        source: std::io::Error,
    },
    /// The MCAP library refused.
    #[error("{what} {path}: {source}")]
    Mcap {
        /// The operation.
        what: &'static str,
        /// The file.
        path: PathBuf,
        /// The reason.
        source: mcap::McapError,
    },
    /// A bad argument.
    #[error("{0}")]
    Invalid(String),
    /// The writer thread ended early.
    #[error("the recorder's writer thread of {0} failed")]
    Writer(PathBuf),
}

type Result<T, E = RecordError> = std::result::Result<T, E>;

/// Encodes the raw bytes of one channel's messages.
type Encoder = fn(&[u8], &mut Vec<u8>);

/// A typed channel of a recorder (what [`RecorderBuilder::channel`] returns).
pub struct Channel<T> {
    id: u16,
    _t: PhantomData<fn(T)>,
}

impl<T> Clone for Channel<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for Channel<T> {}

/// One record in flight from the realtime thread to the writer.
struct Slot {
    channel: u16,
    sequence: u32,
    log_time: u64,
    publish_time: u64,
    len: usize,
    bytes: [u8; MAX_RAW],
}

/// Opens a recording and declares its channels.
pub struct RecorderBuilder {
    path: PathBuf,
    process: String,
    incarnation: u32,
    slots: usize,
    writer: mcap::Writer<BufWriter<File>>,
    encoders: BTreeMap<u16, Encoder>,
}

impl RecorderBuilder {
    /// Creates `dir/<process>.<n>.mcap` with the first `n` not yet taken (a restarted process gets
    /// the next one: its incarnation).
    pub fn create(dir: &Path, process: &str) -> Result<Self> {
        if process.is_empty() || !process.chars().all(|c| c.is_ascii_alphanumeric() || c == '-') {
            return Err(RecordError::Invalid(format!(
                "recorder process name `{process}` is invalid: use letters, digits and '-'"
            )));
        }
        std::fs::create_dir_all(dir).map_err(|source| RecordError::Io {
            what: "creating the recording directory",
            path: dir.to_owned(),
            source,
        })?;
        let (incarnation, path, file) = (0..1000u32)
            .find_map(|n| {
                let path = dir.join(format!("{process}.{n}.mcap"));
                match File::options().write(true).create_new(true).open(&path) {
                    Ok(f) => Some(Ok((n, path, f))),
                    Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => None,
                    Err(source) => Some(Err(RecordError::Io { what: "creating", path, source })),
                }
            })
            .unwrap_or_else(|| {
                Err(RecordError::Invalid(format!("{}: 1000 recordings of {process} already", dir.display())))
            })?;
        let writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .compression_level(1)
            // Compressed on the writer thread itself: mcap's default is a zstd worker per physical
            // core, two more threads in every realtime process of a 2-core machine, each with an
            // 8 MB stack that the process's memory lock then pins.
            .compression_threads(0)
            // Small chunks: a killed process loses at most its last one (about 0.1 s of a flight).
            .chunk_size(Some(128 * 1024))
            .profile("")
            .library(concat!("dfuav-stack flightrec ", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::with_capacity(64 * 1024, file))
            .map_err(|source| RecordError::Mcap { what: "starting", path: path.clone(), source })?;
        Ok(Self {
            path,
            process: process.to_owned(),
            incarnation,
            slots: DEFAULT_SLOTS,
            writer,
            encoders: BTreeMap::new(),
        })
    }

    /// Records in flight at most (1 to 65 536; [`DEFAULT_SLOTS`] by default): more are dropped and counted.
    pub fn slots(mut self, slots: usize) -> Result<Self> {
        if !(1..=65_536).contains(&slots) {
            return Err(RecordError::Invalid(format!("recorder slots = {slots} is invalid: use 1 to 65536")));
        }
        self.slots = slots;
        Ok(self)
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// This process's incarnation (0 the first start, then one more per restart).
    pub fn incarnation(&self) -> u32 {
        self.incarnation
    }

    /// Declares channel `/<process>/<direction>/<topic>` of messages `T`; `direction` is `in` (what
    /// the process consumed) or `out` (what it published).
    pub fn channel<T: Recordable>(&mut self, direction: &str, topic: &str) -> Result<Channel<T>> {
        if !matches!(direction, "in" | "out") {
            return Err(RecordError::Invalid(format!(
                "recorder direction `{direction}` is invalid: use `in` or `out`"
            )));
        }
        let mcap = |what, source| RecordError::Mcap { what, path: self.path.clone(), source };
        let schema = self
            .writer
            .add_schema(T::SCHEMA_NAME, "ros2msg", T::ROS2MSG.as_bytes())
            .map_err(|e| mcap("adding a schema", e))?;
        let meta = BTreeMap::from([
            ("process".to_owned(), self.process.clone()),
            ("incarnation".to_owned(), self.incarnation.to_string()),
        ]);
        let name = format!("/{}/{direction}/{topic}", self.process);
        let id = self.writer.add_channel(schema, &name, "cdr", &meta).map_err(|e| mcap("adding a channel", e))?;
        self.encoders.insert(id, T::encode);
        Ok(Channel { id, _t: PhantomData })
    }

    /// Writes a metadata record (e.g. the state a restarted process resumed from).
    /// The record carries the process and incarnation as entries `process` and `incarnation`.
    pub fn metadata(&mut self, name: &str, mut entries: BTreeMap<String, String>) -> Result<()> {
        entries.insert("process".to_owned(), self.process.clone());
        entries.insert("incarnation".to_owned(), self.incarnation.to_string());
        let m = mcap::records::Metadata { name: name.to_owned(), metadata: entries };
        self.writer.write_metadata(&m).map_err(|source| RecordError::Mcap {
            what: "writing metadata",
            path: self.path.clone(),
            source,
        })
    }

    /// Preallocates the slots and starts the writer thread.
    pub fn start(self) -> Result<Recorder> {
        // Both rings hold every slot: a slot taken from the free list always fits the queue.
        let (tx, rx) = RingBuffer::<Box<Slot>>::new(self.slots);
        let (mut free_tx, free_rx) = RingBuffer::<Box<Slot>>::new(self.slots);
        for _ in 0..self.slots {
            let slot =
                Box::new(Slot { channel: 0, sequence: 0, log_time: 0, publish_time: 0, len: 0, bytes: [0; MAX_RAW] });
            assert!(free_tx.push(slot).is_ok(), "the free list holds every slot");
        }
        let (path, writer, encoders) = (self.path.clone(), self.writer, self.encoders);
        let thread = std::thread::Builder::new()
            .name(format!("rec-{}", self.process))
            .spawn(move || write_loop(path, writer, encoders, rx, free_tx))
            .map_err(|source| RecordError::Io {
                what: "starting the writer thread of",
                path: self.path.clone(),
                source,
            })?;
        Ok(Recorder { tx: Some(tx), free: free_rx, thread: Some(thread), path: self.path, sequence: 0, dropped: 0 })
    }
}

/// How long the writer sleeps when it finds its queue empty. The queues are wait-free rings
/// (`rtrb`): neither side can ever wait on the other. (They were `std::sync::mpsc` channels, whose
/// array flavour spins, without yielding, on a slot the other side has claimed but not yet
/// stamped: a stage or the plant that preempted its own writer, SCHED_FIFO 1 on the same core,
/// inside that window would have spun until a thread that could not run had run. A channel's
/// blocking receive also made a record a system call whenever the writer was parked.)
pub const WRITER_POLL: std::time::Duration = std::time::Duration::from_millis(1);

fn write_loop(
    path: PathBuf,
    mut writer: mcap::Writer<BufWriter<File>>,
    encoders: BTreeMap<u16, Encoder>,
    mut rx: Consumer<Box<Slot>>,
    mut free: Producer<Box<Slot>>,
) -> Result<WriterStats> {
    let mut buf = Vec::with_capacity(MAX_RAW + 16);
    let mut stats = WriterStats::default();
    let mcap = |what, source| RecordError::Mcap { what, path: path.clone(), source };
    loop {
        let Ok(slot) = rx.pop() else {
            // The recorder gone (finish, or the process ending), what it queued before is all
            // there: take it, then close.
            match rx.is_abandoned() {
                true if rx.is_empty() => break,
                true => {}
                false => std::thread::sleep(WRITER_POLL),
            }
            continue;
        };
        buf.clear();
        (encoders[&slot.channel])(&slot.bytes[..slot.len], &mut buf);
        let header = mcap::records::MessageHeader {
            channel_id: slot.channel,
            sequence: slot.sequence,
            log_time: slot.log_time,
            publish_time: slot.publish_time,
        };
        writer.write_to_known_channel(&header, &buf).map_err(|e| mcap("writing a message", e))?;
        stats.messages += 1;
        // (Always room: the free list holds every slot.)
        let _ = free.push(slot);
    }
    writer.finish().map_err(|e| mcap("finishing", e))?;
    Ok(stats)
}

#[derive(Debug, Default)]
struct WriterStats {
    messages: u64,
}

/// What a finished recording holds.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecordStats {
    /// The file.
    pub path: PathBuf,
    /// Messages written.
    pub messages: u64,
    /// Records dropped because every slot was in flight.
    pub dropped: u64,
    /// [B] file size.
    pub bytes: u64,
}

/// A running recording (see the crate's documentation).
pub struct Recorder {
    tx: Option<Producer<Box<Slot>>>,
    free: Consumer<Box<Slot>>,
    thread: Option<JoinHandle<Result<WriterStats>>>,
    path: PathBuf,
    sequence: u32,
    dropped: u64,
}

impl Recorder {
    /// The writer thread's native handle (to give it a scheduling policy; see `node::rt`), while it runs.
    pub fn writer_thread(&self) -> Option<std::os::unix::thread::RawPthread> {
        use std::os::unix::thread::JoinHandleExt;
        self.thread.as_ref().map(|t| t.as_pthread_t())
    }

    /// Records `m` on `ch`: its bytes are copied and queued for the writer (no allocation). The log
    /// time is the message's simulated time, the publish time the monotonic clock now; the
    /// sequence numbers every record of this process in order (a replay's order), dropped ones
    /// included, so a gap shows a loss.
    pub fn record<T: Recordable>(&mut self, ch: Channel<T>, m: &T) {
        let sequence = self.sequence;
        self.sequence = self.sequence.wrapping_add(1);
        let (Some(tx), Ok(mut slot)) = (self.tx.as_mut(), self.free.pop()) else {
            self.dropped += 1;
            return;
        };
        let raw = m.raw();
        slot.bytes[..raw.len()].copy_from_slice(raw);
        slot.len = raw.len();
        slot.channel = ch.id;
        slot.sequence = sequence;
        slot.log_time = m.header().sim_time_ns;
        slot.publish_time = bus::msg::monotonic_ns();
        // (Never full: the slot came from the free list, and both rings hold every slot.)
        if tx.push(slot).is_err() {
            self.dropped += 1;
        }
    }

    /// Records dropped so far.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// Writes what is queued and closes the file.
    pub fn finish(mut self) -> Result<RecordStats> {
        self.close()
    }

    fn close(&mut self) -> Result<RecordStats> {
        drop(self.tx.take());
        let stats = match self.thread.take() {
            Some(t) => t.join().map_err(|_| RecordError::Writer(self.path.clone()))??,
            None => WriterStats::default(),
        };
        let bytes = std::fs::metadata(&self.path).map(|m| m.len()).unwrap_or(0);
        Ok(RecordStats { path: self.path.clone(), messages: stats.messages, dropped: self.dropped, bytes })
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        if self.thread.is_some() {
            // A process that ends on an error still leaves a readable file.
            let _ = self.close();
        }
    }
}

/// One recorded message.
#[derive(Debug, Clone)]
pub struct Entry {
    /// The channel (`/<process>/<direction>/<topic>`).
    pub topic: String,
    /// The process and its incarnation (channel metadata).
    pub process: String,
    /// The incarnation of the process (0 its first start).
    pub incarnation: u32,
    /// The process's record sequence number.
    pub sequence: u32,
    /// [ns] simulated time.
    pub log_time: u64,
    /// The CDR stream.
    pub data: Vec<u8>,
}

impl Entry {
    /// The message, bit for bit as recorded.
    pub fn decode<T: Recordable>(&self) -> Result<T, bus::schema::DecodeError> {
        T::decode(&self.data)
    }
}

/// The messages of a recording, in the order they were written.
#[derive(Debug, Clone, Default)]
pub struct Recording {
    /// Every message.
    pub entries: Vec<Entry>,
    /// Every metadata record: its name and entries.
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
}

/// The metadata records of an MCAP file.
fn read_metadata(bytes: &[u8], path: &Path) -> Result<Vec<mcap::records::Metadata>> {
    let mcap = |what, source| RecordError::Mcap { what, path: path.to_owned(), source };
    let Some(summary) = mcap::Summary::read(bytes).map_err(|e| mcap("reading the summary of", e))? else {
        return Ok(Vec::new());
    };
    summary
        .metadata_indexes
        .iter()
        .map(|i| mcap::read::metadata(bytes, i).map_err(|e| mcap("reading metadata of", e)))
        .collect()
}

impl Recording {
    /// Reads an MCAP file the recorder (or [`merge`]) wrote.
    pub fn read(path: &Path) -> Result<Self> {
        let bytes =
            std::fs::read(path).map_err(|source| RecordError::Io { what: "reading", path: path.to_owned(), source })?;
        let mcap = |what, source| RecordError::Mcap { what, path: path.to_owned(), source };
        let mut entries = Vec::new();
        for m in mcap::MessageStream::new(&bytes).map_err(|e| mcap("opening", e))? {
            let m = m.map_err(|e| mcap("reading a message of", e))?;
            let meta = &m.channel.metadata;
            entries.push(Entry {
                topic: m.channel.topic.clone(),
                process: meta.get("process").cloned().unwrap_or_default(),
                incarnation: meta.get("incarnation").and_then(|s| s.parse().ok()).unwrap_or(0),
                sequence: m.sequence,
                log_time: m.log_time,
                data: m.data.into_owned(),
            });
        }
        let metadata = read_metadata(&bytes, path)?.into_iter().map(|m| (m.name, m.metadata)).collect();
        Ok(Self { entries, metadata })
    }

    /// Messages per channel topic (and incarnation).
    pub fn counts(&self) -> BTreeMap<(String, u32), u64> {
        let mut c = BTreeMap::new();
        for e in &self.entries {
            *c.entry((e.topic.clone(), e.incarnation)).or_insert(0) += 1;
        }
        c
    }
}

/// What [`merge`] took from one input.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Merged {
    /// The input file.
    pub path: PathBuf,
    /// Its messages copied.
    pub messages: u64,
    /// The file ended cleanly (a process killed while recording leaves a file that ends at its
    /// last complete chunk: what it holds up to there is copied, then this is false).
    pub complete: bool,
}

/// Joins recordings (the processes' files of a run, every incarnation) into `out`: every schema,
/// channel (with its metadata), message and metadata record, each input's messages in their order.
pub fn merge(inputs: &[PathBuf], out: &Path) -> Result<Vec<Merged>> {
    let file =
        File::create(out).map_err(|source| RecordError::Io { what: "creating", path: out.to_owned(), source })?;
    let omcap = |what, source| RecordError::Mcap { what, path: out.to_owned(), source };
    let mut w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .profile("")
        .library(concat!("dfuav-stack flightrec ", env!("CARGO_PKG_VERSION")))
        .create(BufWriter::with_capacity(1 << 20, file))
        .map_err(|e| omcap("starting", e))?;
    let mut merged = Vec::new();
    for path in inputs {
        let bytes =
            std::fs::read(path).map_err(|source| RecordError::Io { what: "reading", path: path.clone(), source })?;
        let mut ids: BTreeMap<u16, u16> = BTreeMap::new();
        let (mut n, mut complete) = (0, true);
        let stream = match mcap::MessageStream::new(&bytes) {
            Ok(s) => Some(s),
            Err(_) => {
                complete = false;
                None
            }
        };
        for m in stream.into_iter().flatten() {
            let Ok(m) = m else {
                complete = false;
                break;
            };
            let id = match ids.get(&m.channel.id) {
                Some(id) => *id,
                None => {
                    let schema = match &m.channel.schema {
                        Some(s) => {
                            w.add_schema(&s.name, &s.encoding, &s.data).map_err(|e| omcap("adding a schema", e))?
                        }
                        None => 0,
                    };
                    let id = w
                        .add_channel(schema, &m.channel.topic, &m.channel.message_encoding, &m.channel.metadata)
                        .map_err(|e| omcap("adding a channel", e))?;
                    ids.insert(m.channel.id, id);
                    id
                }
            };
            let header = mcap::records::MessageHeader {
                channel_id: id,
                sequence: m.sequence,
                log_time: m.log_time,
                publish_time: m.publish_time,
            };
            w.write_to_known_channel(&header, &m.data).map_err(|e| omcap("writing a message", e))?;
            n += 1;
        }
        if complete {
            for m in read_metadata(&bytes, path)? {
                w.write_metadata(&m).map_err(|e| omcap("writing metadata", e))?;
            }
        }
        merged.push(Merged { path: path.clone(), messages: n, complete });
    }
    w.finish().map_err(|e| omcap("finishing", e))?;
    Ok(merged)
}

/// Records a recording lacks: per process incarnation, the gaps in its sequence numbers (records
/// dropped because the writer fell behind, or lost with a killed process's last chunk, show as
/// gaps only when later records made it).
pub fn gaps(r: &Recording) -> BTreeMap<(String, u32), u64> {
    let mut seen: BTreeMap<(String, u32), (u64, u32)> = BTreeMap::new();
    for e in &r.entries {
        let s = seen.entry((e.process.clone(), e.incarnation)).or_insert((0, 0));
        s.0 += 1;
        s.1 = s.1.max(e.sequence);
    }
    seen.into_iter().map(|(k, (n, max))| (k, u64::from(max) + 1 - n)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use bus::msg::{Reference, StateEstimate};

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("flightrec-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn what_is_recorded_reads_back_bit_for_bit_in_order_and_merges() {
        let d = dir("roundtrip");
        let mut b = RecorderBuilder::create(&d, "estimator").unwrap();
        assert_eq!(b.incarnation(), 0);
        let est = b.channel::<StateEstimate>("out", "state_estimate").unwrap();
        let refs = b.channel::<Reference>("in", "reference").unwrap();
        let mut rec = b.start().unwrap();
        for k in 0..500u64 {
            let mut r = Reference { preview_len: (k % 5) as u32, ..Default::default() };
            r.header.cycle = k;
            r.header.sim_time_ns = k * 10_000_000;
            r.preview[0].speed_m_s = k as f64;
            rec.record(refs, &r);
            let mut e = StateEstimate::default();
            e.header.cycle = k;
            e.x[0] = (k as f64).sqrt();
            e.d[5] = if k == 7 { f64::NAN } else { -(k as f64) };
            rec.record(est, &e);
        }
        let stats = rec.finish().unwrap();
        assert_eq!((stats.messages, stats.dropped), (1000, 0));
        // A restart records into the next incarnation.
        let mut b = RecorderBuilder::create(&d, "estimator").unwrap();
        assert_eq!(b.incarnation(), 1);
        let est1 = b.channel::<StateEstimate>("out", "state_estimate").unwrap();
        b.metadata("resume", BTreeMap::from([("cycle".to_owned(), "250".to_owned())])).unwrap();
        let mut rec = b.start().unwrap();
        rec.record(est1, &StateEstimate::default());
        rec.finish().unwrap();

        let r = Recording::read(&d.join("estimator.0.mcap")).unwrap();
        assert_eq!(r.entries.len(), 1000);
        for (i, e) in r.entries.iter().enumerate() {
            assert_eq!(e.sequence as usize, i);
            let k = (i / 2) as u64;
            if i % 2 == 0 {
                let m: Reference = e.decode().unwrap();
                assert_eq!((m.header.cycle, m.preview_len), (k, (k % 5) as u32));
                assert_eq!(m.preview[0].speed_m_s.to_bits(), if k % 5 == 0 { 0 } else { (k as f64).to_bits() });
                assert_eq!(e.log_time, k * 10_000_000);
            } else {
                let m: StateEstimate = e.decode().unwrap();
                assert_eq!(m.x[0].to_bits(), (k as f64).sqrt().to_bits());
                assert_eq!(m.d[5].is_nan(), k == 7);
            }
        }
        let out = d.join("flight.mcap");
        let m = merge(&[d.join("estimator.0.mcap"), d.join("estimator.1.mcap")], &out).unwrap();
        assert_eq!(m.iter().map(|m| (m.messages, m.complete)).collect::<Vec<_>>(), [(1000, true), (1, true)]);
        let merged = Recording::read(&out).unwrap();
        let (name, meta) = &merged.metadata[0];
        assert_eq!((name.as_str(), meta["cycle"].as_str(), meta["incarnation"].as_str()), ("resume", "250", "1"));
        let counts = merged.counts();
        assert_eq!(counts[&("/estimator/out/state_estimate".to_owned(), 0)], 500);
        assert_eq!(counts[&("/estimator/in/reference".to_owned(), 0)], 500);
        assert_eq!(counts[&("/estimator/out/state_estimate".to_owned(), 1)], 1);
        assert!(gaps(&merged).values().all(|g| *g == 0));
        // A file cut short (a killed process) gives what it holds up to its last complete chunk.
        let whole = std::fs::read(d.join("estimator.0.mcap")).unwrap();
        std::fs::write(d.join("cut.mcap"), &whole[..whole.len() * 2 / 3]).unwrap();
        let m = merge(&[d.join("cut.mcap")], &d.join("cut-merged.mcap")).unwrap();
        assert!(!m[0].complete && m[0].messages <= 1000, "{m:?}");
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn a_full_recorder_drops_and_counts_instead_of_waiting() {
        let d = dir("full");
        let mut b = RecorderBuilder::create(&d, "mpc-inner").unwrap().slots(2).unwrap();
        let ch = b.channel::<Reference>("in", "reference").unwrap();
        let mut rec = b.start().unwrap();
        let r = Reference { preview_len: 64, ..Default::default() };
        for _ in 0..20_000 {
            rec.record(ch, &r);
        }
        let stats = rec.finish().unwrap();
        assert_eq!(stats.messages + stats.dropped, 20_000);
        let r = Recording::read(&stats.path).unwrap();
        assert_eq!(
            gaps(&r).values().sum::<u64>() + r.entries.len() as u64,
            u64::from(r.entries.last().unwrap().sequence) + 1
        );
        assert!(stats.dropped > 0, "2 slots cannot keep 20 000 back-to-back records");
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn bad_arguments_are_refused_with_the_fix() {
        let d = dir("bad");
        let e = RecorderBuilder::create(&d, "bad name").err().unwrap().to_string();
        assert!(e.contains("use letters, digits and '-'"), "{e}");
        let b = RecorderBuilder::create(&d, "plant").unwrap();
        assert!(b.slots(0).err().unwrap().to_string().contains("use 1 to 65536"));
        let mut b = RecorderBuilder::create(&d, "plant").unwrap();
        let e = b.channel::<Reference>("sideways", "reference").err().unwrap().to_string();
        assert!(e.contains("use `in` or `out`"), "{e}");
        let _ = std::fs::remove_dir_all(&d);
    }
}
