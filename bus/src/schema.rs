//! The messages as a flight recorder writes them (MCAP, docs/stack.md "Flight recorder"): every
//! message has a ROS 2 `.msg` definition (schema encoding `ros2msg`) and is written as little-endian
//! CDR (message encoding `cdr`), so that a recording opens in an MCAP viewer such as Foxglove with
//! every field named and plottable.
//!
//! The CDR body of a fixed-layout message is its own bytes: every field is a `u32`, `u64` or `f64` (or
//! an array or struct of them) at an offset aligned to its size, every struct is padded explicitly,
//! and CDR aligns each primitive to its size from the start of the body. A test checks each schema
//! against the Rust layout field by field (`offset_of!`). The one exception is [`Reference`]: its
//! preview is written as a sequence of its `preview_len` valid points (the rest are zero by
//! construction), which is what keeps a recording small.
//!
//! The recorder copies a message's bytes on the realtime path ([`Recordable::raw`], no
//! allocation) and encodes them later, off it ([`Recordable::encode`]); a replay decodes them
//! ([`Recordable::decode`]) bit for bit.
// The byte view of a message is the IPC boundary's business: the two `unsafe` blocks below (and one
// in the tests) are the crate's only ones, each with its reason.
#![allow(unsafe_code)]

use crate::msg::{
    ActuatorCmd, AttitudeSetpoint, GroundTruth, MAX_PREVIEW, Measurement, PreviewPoint, Reference, StateEstimate,
    Status, Tick,
};
use crate::port::Message;

/// The CDR encapsulation header of a little-endian plain-CDR (XCDR1) stream.
pub const CDR_LE: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// The largest raw record of any message ([`Reference`] with every preview point).
pub const MAX_RAW: usize = core::mem::size_of::<Reference>();

/// Why recorded bytes are not a message.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// Not a little-endian plain-CDR stream.
    #[error("{what}: not little-endian CDR (encapsulation header {header:02x?}, expected {CDR_LE:02x?})")]
    Encapsulation {
        /// The message type.
        what: &'static str,
        /// The first bytes found.
        header: Vec<u8>,
    },
    /// The body has the wrong length.
    #[error("{what}: {found} bytes of CDR body, expected {expected}")]
    Length {
        /// The message type.
        what: &'static str,
        /// Bytes found.
        found: usize,
        /// Bytes expected.
        expected: usize,
    },
    /// A reference previews more points than the layout holds.
    #[error("Reference: the recorded preview has {0} points, the layout holds at most {MAX_PREVIEW}")]
    Preview(usize),
}

/// A message a flight recorder can write and a replay read back.
pub trait Recordable: Message {
    /// Schema name (`dfuav/msg/<Type>`).
    const SCHEMA_NAME: &'static str;
    /// The ROS 2 `.msg` definition, nested types appended as `MSG:` sections.
    const ROS2MSG: &'static str;

    /// The bytes that carry the message's content (a prefix of its layout; all of it but for the
    /// [`Reference`]). Copied on the realtime path: no allocation.
    fn raw(&self) -> &[u8] {
        bytes_of(self)
    }

    /// The CDR stream of `raw` (bytes [`Recordable::raw`] returned), appended to `out`.
    fn encode(raw: &[u8], out: &mut Vec<u8>) {
        out.extend_from_slice(&CDR_LE);
        out.extend_from_slice(raw);
    }

    /// The message of a CDR stream [`Recordable::encode`] wrote, bit for bit.
    fn decode(cdr: &[u8]) -> Result<Self, DecodeError> {
        let body = body::<Self>(cdr)?;
        from_bytes(body).ok_or(DecodeError::Length {
            what: Self::SCHEMA_NAME,
            found: body.len(),
            expected: core::mem::size_of::<Self>(),
        })
    }
}

fn body<T: Recordable>(cdr: &[u8]) -> Result<&[u8], DecodeError> {
    match cdr.split_at_checked(4) {
        Some((h, body)) if h == CDR_LE => Ok(body),
        _ => Err(DecodeError::Encapsulation { what: T::SCHEMA_NAME, header: cdr.iter().take(4).copied().collect() }),
    }
}

/// The bytes of a message.
fn bytes_of<T: Message>(m: &T) -> &[u8] {
    // SAFETY: every message is `#[repr(C)]`, `Copy`, and made of u32/u64/f64 fields with explicit
    // padding fields (the layout test below checks that the fields tile the whole size), so all of
    // its `size_of::<T>()` bytes are initialised; the slice borrows `m` and lives no longer.
    unsafe { core::slice::from_raw_parts((m as *const T).cast::<u8>(), core::mem::size_of::<T>()) }
}

/// The message whose bytes are `b`, or `None` when the length is not the message's.
fn from_bytes<T: Message>(b: &[u8]) -> Option<T> {
    (b.len() == core::mem::size_of::<T>()).then(|| {
        // SAFETY: `b` holds exactly `size_of::<T>()` bytes; every bit pattern is a valid T (its
        // fields are integers and floats only, no references, enums or bools), and
        // `read_unaligned` makes no assumption on `b`'s alignment.
        unsafe { core::ptr::read_unaligned(b.as_ptr().cast::<T>()) }
    })
}

const HEADER_MSG: &str = "================================================================================
MSG: dfuav/Header
# The common header of every message.
uint64 cycle        # control cycle
uint64 seq          # publisher's sequence number
uint64 sim_time_ns  # [ns] simulated time of the cycle
uint64 origin_ns    # [ns] CLOCK_MONOTONIC time the cycle started
uint64 publish_ns   # [ns] CLOCK_MONOTONIC time of publication
uint32 source       # 1 supervisor, 2 plant, 3 estimator, 4 mpc-outer, 5 mpc-inner
uint32 flags        # bit flags (fallback 1, held 2, armed 4, fifo 8, stage_cmd 16, mlocked 32, landing 64)
";

const PREVIEW_POINT_MSG: &str = "================================================================================
MSG: dfuav/PreviewPoint
float64[3] pos_ned_m                     # [m] NED reference position
float64[3] vel_ned_m_s                   # [m/s] NED reference velocity
float64 heading_rad                      # [rad] reference heading
float64 speed_m_s                        # [m/s] scheduling speed
float64[3] acc_ned_m_s2                  # [m/s^2] NED reference acceleration
float64[4] trim_att_wxyz                 # accelerated trim attitude body -> path (w, x, y, z)
float64[3] trim_omega_body_rad_s         # [rad/s] accelerated trim body rates
float64[3] trim_omega_dot_body_rad_s2    # [rad/s^2] accelerated trim angular acceleration
float64[4] trim_inputs                   # accelerated trim actuators (throttle, aileron, elevator, rudder [rad])
uint32 has_feedforward                   # 1 = carries the accelerated trim
uint32 pad                               # zero
";

macro_rules! recordable {
    ($t:ty, $name:literal, $body:expr) => {
        recordable!($t, $name, $body, "");
    };
    ($t:ty, $name:literal, $body:expr, $extra:expr) => {
        impl Recordable for $t {
            const SCHEMA_NAME: &'static str = concat!("dfuav/msg/", $name);
            const ROS2MSG: &'static str = const_format_concat!($body, HEADER_MSG, $extra);
        }
    };
}

/// `concat!` for `&str` constants.
macro_rules! const_format_concat {
    ($($s:expr),+ $(,)?) => {{
        const PARTS: &[&str] = &[$($s),+];
        const LEN: usize = {
            let mut n = 0;
            let mut i = 0;
            while i < PARTS.len() {
                n += PARTS[i].len();
                i += 1;
            }
            n
        };
        const BYTES: [u8; LEN] = {
            let mut out = [0u8; LEN];
            let (mut i, mut o) = (0, 0);
            while i < PARTS.len() {
                let b = PARTS[i].as_bytes();
                let mut j = 0;
                while j < b.len() {
                    out[o] = b[j];
                    o += 1;
                    j += 1;
                }
                i += 1;
            }
            out
        };
        match core::str::from_utf8(&BYTES) {
            Ok(s) => s,
            Err(_) => panic!("schema text is UTF-8"),
        }
    }};
}

recordable!(
    Tick,
    "Tick",
    "dfuav/Header header
uint32 shutdown   # 1 = shut down
uint32 _pad       # padding
"
);
recordable!(
    Measurement,
    "Measurement",
    "dfuav/Header header
float64[3] pos_ned_m               # [m] NED position
float64[3] vel_body_m_s            # [m/s] body velocity
float64[4] att_ned_from_body_wxyz  # attitude body -> NED (w, x, y, z)
float64[3] omega_body_rad_s        # [rad/s] body rates
"
);
recordable!(
    GroundTruth,
    "GroundTruth",
    "dfuav/Header header
float64[3] pos_ned_m               # [m] NED position
float64[3] vel_body_m_s            # [m/s] body velocity
float64[4] att_ned_from_body_wxyz  # attitude body -> NED (w, x, y, z)
float64[3] omega_body_rad_s        # [rad/s] body rates
uint64 cmd_received_ns             # [ns] when the applied command was received
float64[4] applied                 # command applied over the cycle (throttle, aileron, elevator, rudder [rad])
uint64 lateness_ns                 # [ns] plant wake-up lateness (realtime)
uint64 deadline_misses             # commands missed so far
float64[4] effective               # command the actuators were given (after the input delay)
uint64 deadline_ns                 # [ns] when the cycle's command was due (realtime)
uint64 step_cpu_ns                 # [ns] plant thread CPU time from its wake to this message (realtime)
"
);
recordable!(
    StateEstimate,
    "StateEstimate",
    "dfuav/Header header
float64[12] x     # estimate about the operating point: position [m], velocity [m/s], attitude error [rad], rates [rad/s]
float64[6] d      # disturbance estimate: body force [N], body torque [N m]
float64 cov_trace # trace of the prior covariance
float64 mass_kg   # [kg] the estimate of the vehicle's mass (0 while disarmed)
float64 design_mass_kg # [kg] the mass the observer in force was designed for (0 while disarmed)
"
);
recordable!(
    AttitudeSetpoint,
    "AttitudeSetpoint",
    "dfuav/Header header
float64 throttle_dev          # throttle deviation from the trim
float64[3] att_err_cmd_rad    # [rad] attitude error command about the trim attitude
float64 throttle_floor        # throttle floor of the last solve
"
);
recordable!(
    ActuatorCmd,
    "ActuatorCmd",
    "dfuav/Header header
float64 throttle                 # [0, 1]
float64 aileron_rad              # [rad]
float64 elevator_rad             # [rad]
float64 rudder_rad               # [rad]
float64[4] dev                   # the command as a deviation from the trim
float64[3] vanes_target_dev_rad  # [rad] the attitude loop's steady-state vane target about the trim
"
);
recordable!(
    Status,
    "Status",
    "dfuav/Header header
uint32 state              # 0 starting, 1 running, 2 fallback, 3 stopping
uint32 solver_status      # 0 solved, 1 almost solved, 2 failed
uint32 plan_source        # 0 QP or law, 1 shifted plan, 2 LQR
uint32 solved             # 1 = solved this cycle
uint64 compute_ns         # [ns] compute time of the solve
uint64 solver_iterations  # interior-point iterations of the last solve
uint64 solver_failures    # failed solves so far
uint64 rejects            # messages rejected so far
uint64 input_latency_ns   # [ns] latency of the input that completed the cycle
uint64 window_ns          # [ns] wall time from that input's receipt to this status
uint64 cpu_ns             # [ns] thread CPU time over the same window
uint64 held_back_ns       # [ns] injected hold-back of the output after this status
"
);

/// Bytes of a [`Reference`] up to and including `now`: what precedes the preview.
const REFERENCE_PREFIX: usize = core::mem::offset_of!(Reference, preview);
const POINT: usize = core::mem::size_of::<PreviewPoint>();

impl Recordable for Reference {
    const SCHEMA_NAME: &'static str = "dfuav/msg/Reference";
    const ROS2MSG: &'static str = const_format_concat!(
        "dfuav/Header header
uint32 flight_mode             # 0 hover, 1 transition, 2 cruise
uint32 preview_len             # valid preview points
dfuav/PreviewPoint now         # the reference now
dfuav/PreviewPoint[] preview   # preview[j]: the reference j position-loop periods ahead
",
        HEADER_MSG,
        PREVIEW_POINT_MSG
    );

    fn raw(&self) -> &[u8] {
        let n = (self.preview_len as usize).min(MAX_PREVIEW);
        &bytes_of(self)[..REFERENCE_PREFIX + n * POINT]
    }

    fn encode(raw: &[u8], out: &mut Vec<u8>) {
        let n = raw.len().saturating_sub(REFERENCE_PREFIX) / POINT;
        out.extend_from_slice(&CDR_LE);
        out.extend_from_slice(&raw[..REFERENCE_PREFIX]);
        // The sequence length (u32, at a 4-aligned offset), then 4 bytes to align the first f64.
        out.extend_from_slice(&(n as u32).to_le_bytes());
        out.extend_from_slice(&[0; 4]);
        out.extend_from_slice(&raw[REFERENCE_PREFIX..REFERENCE_PREFIX + n * POINT]);
    }

    fn decode(cdr: &[u8]) -> Result<Self, DecodeError> {
        let body = body::<Self>(cdr)?;
        let short = |found| DecodeError::Length { what: Self::SCHEMA_NAME, found, expected: REFERENCE_PREFIX + 8 };
        let (prefix, rest) = body.split_at_checked(REFERENCE_PREFIX).ok_or(short(body.len()))?;
        let (len, points) = rest.split_at_checked(8).ok_or(short(body.len()))?;
        let n = u32::from_le_bytes([len[0], len[1], len[2], len[3]]) as usize;
        if n > MAX_PREVIEW {
            return Err(DecodeError::Preview(n));
        }
        if points.len() != n * POINT {
            return Err(DecodeError::Length {
                what: Self::SCHEMA_NAME,
                found: body.len(),
                expected: REFERENCE_PREFIX + 8 + n * POINT,
            });
        }
        let mut full = [0u8; MAX_RAW];
        full[..REFERENCE_PREFIX].copy_from_slice(prefix);
        full[REFERENCE_PREFIX..REFERENCE_PREFIX + n * POINT].copy_from_slice(points);
        Ok(from_bytes(&full).expect("MAX_RAW is the size of a Reference"))
    }
}

/// A primitive field type of a schema.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Prim {
    /// `uint32`
    U32,
    /// `uint64`
    U64,
    /// `float64`
    F64,
}

impl Prim {
    fn size(self) -> usize {
        match self {
            Prim::U32 => 4,
            Prim::U64 | Prim::F64 => 8,
        }
    }

    fn show(self, b: &[u8]) -> String {
        match self {
            Prim::U32 => u32::from_le_bytes(b.try_into().expect("4 bytes")).to_string(),
            Prim::U64 => u64::from_le_bytes(b.try_into().expect("8 bytes")).to_string(),
            Prim::F64 => {
                let x = f64::from_le_bytes(b.try_into().expect("8 bytes"));
                format!("{x:e} (bits {:#018x})", x.to_bits())
            }
        }
    }
}

/// One field of a schema's fixed-size part: its path (`header.cycle`, `now.trim_inputs`), CDR
/// offset [B] from the start of the body, byte length, and primitive type (`None` for a struct,
/// listed after its fields).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Span {
    /// Dotted path.
    pub path: String,
    /// [B] offset.
    pub offset: usize,
    /// [B] length (all elements of an array).
    pub len: usize,
    /// Element type of a primitive field or array.
    pub prim: Option<Prim>,
}

/// The fields of a `.msg` schema's fixed-size part in order, and where that part ends (a sequence
/// ends the walk, as in a [`Reference`]).
pub fn spans(text: &str) -> (Vec<Span>, usize) {
    let mut sections: Vec<(String, Vec<(String, String)>)> = vec![("<root>".to_owned(), Vec::new())];
    for line in text.lines() {
        let line = line.split('#').next().unwrap_or("").trim();
        if line.is_empty() || line.starts_with("====") {
            continue;
        }
        if let Some(name) = line.strip_prefix("MSG: ") {
            sections.push((name.to_owned(), Vec::new()));
            continue;
        }
        let mut it = line.split_whitespace();
        if let (Some(ty), Some(name)) = (it.next(), it.next()) {
            sections.last_mut().expect("a root section").1.push((ty.to_owned(), name.to_owned()));
        }
    }
    fn walk(
        sections: &[(String, Vec<(String, String)>)],
        section: &str,
        prefix: &str,
        off: &mut usize,
        out: &mut Vec<Span>,
    ) -> bool {
        let Some((_, fields)) = sections.iter().find(|(n, _)| n == section) else { return false };
        for (ty, name) in fields {
            let (base, count) = match ty.split_once('[') {
                Some((_, "]")) => return false,
                Some((b, n)) => (b, n.trim_end_matches(']').parse::<usize>().unwrap_or(0)),
                None => (ty.as_str(), 1),
            };
            let path = format!("{prefix}{name}");
            let prim = match base {
                "uint32" => Some(Prim::U32),
                "uint64" => Some(Prim::U64),
                "float64" => Some(Prim::F64),
                _ => None,
            };
            match prim {
                Some(p) => {
                    *off = off.next_multiple_of(p.size());
                    out.push(Span { path, offset: *off, len: p.size() * count, prim: Some(p) });
                    *off += p.size() * count;
                }
                None => {
                    for i in 0..count {
                        let p = if count == 1 { format!("{path}.") } else { format!("{path}[{i}].") };
                        let start = *off;
                        if !walk(sections, base, &p, off, out) {
                            return false;
                        }
                        if i == 0 {
                            out.push(Span { path: path.clone(), offset: start, len: *off - start, prim: None });
                        }
                    }
                }
            }
        }
        true
    }
    let mut out = Vec::new();
    let mut off = 0;
    walk(&sections, "<root>", "", &mut off, &mut out);
    (out, off)
}

/// Where two messages of a fixed-layout type first differ.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Difference {
    /// The field (with its element index: `x[3]`).
    pub field: String,
    /// The first message's value.
    pub a: String,
    /// The second's.
    pub b: String,
}

/// The first field (in layout order) where `a` and `b` differ bit for bit, skipping the fields
/// named in `ignore` (e.g. a compute time).
pub fn first_difference<T: Recordable>(a: &T, b: &T, ignore: &[&str]) -> Option<Difference> {
    let (fields, _) = spans(T::ROS2MSG);
    let (ra, rb) = (bytes_of(a), bytes_of(b));
    for f in fields.iter().filter(|f| f.prim.is_some() && !ignore.contains(&f.path.as_str())) {
        let p = f.prim.expect("filtered");
        for i in 0..f.len / p.size() {
            let r = f.offset + i * p.size()..f.offset + (i + 1) * p.size();
            if r.end <= ra.len() && ra[r.clone()] != rb[r.clone()] {
                let field = if f.len > p.size() { format!("{}[{i}]", f.path) } else { f.path.clone() };
                return Some(Difference { field, a: p.show(&ra[r.clone()]), b: p.show(&rb[r]) });
            }
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msg::Header;
    use std::mem::offset_of;

    fn cdr_layout(text: &str) -> (Vec<(String, usize, usize)>, usize) {
        let (s, end) = spans(text);
        (s.into_iter().map(|s| (s.path, s.offset, s.len)).collect(), end)
    }

    fn offset(layout: &[(String, usize, usize)], path: &str) -> usize {
        layout.iter().find(|(p, ..)| p == path).unwrap_or_else(|| panic!("no field {path} in the schema")).1
    }

    /// Checks `T`'s schema against its Rust layout: the fields tile the message and sit at the
    /// Rust offsets `fields` gives.
    fn check<T: Recordable>(fields: &[(&str, usize)], whole: bool) {
        let (layout, size) = cdr_layout(T::ROS2MSG);
        if whole {
            assert_eq!(size, core::mem::size_of::<T>(), "{}: schema size", T::SCHEMA_NAME);
            let mut end = 0;
            for (p, o, s) in layout.iter().filter(|(p, ..)| !p.ends_with("header") && !p.ends_with("now")) {
                assert_eq!(*o, end, "{}: {p} leaves a gap", T::SCHEMA_NAME);
                end = o + s;
            }
            assert_eq!(end, size, "{}: the fields do not tile the message", T::SCHEMA_NAME);
        }
        for (path, rust) in fields {
            assert_eq!(offset(&layout, path), *rust, "{}: offset of {path}", T::SCHEMA_NAME);
        }
    }

    #[test]
    fn every_schema_matches_its_rust_layout_field_by_field() {
        let header = [
            ("header.cycle", offset_of!(Header, cycle)),
            ("header.seq", offset_of!(Header, seq)),
            ("header.sim_time_ns", offset_of!(Header, sim_time_ns)),
            ("header.origin_ns", offset_of!(Header, origin_ns)),
            ("header.publish_ns", offset_of!(Header, publish_ns)),
            ("header.source", offset_of!(Header, source)),
            ("header.flags", offset_of!(Header, flags)),
        ];
        macro_rules! fields {
            ($t:ty: $($f:ident),*) => {{
                let mut v = header.to_vec();
                $(v.push((stringify!($f), offset_of!($t, $f)));)*
                v
            }};
        }
        check::<Tick>(&fields!(Tick: shutdown, _pad), true);
        check::<Measurement>(
            &fields!(Measurement: pos_ned_m, vel_body_m_s, att_ned_from_body_wxyz, omega_body_rad_s),
            true,
        );
        check::<GroundTruth>(
            &fields!(GroundTruth: pos_ned_m, vel_body_m_s, att_ned_from_body_wxyz, omega_body_rad_s, cmd_received_ns,
                applied, lateness_ns, deadline_misses, effective, deadline_ns, step_cpu_ns),
            true,
        );
        check::<StateEstimate>(&fields!(StateEstimate: x, d, cov_trace, mass_kg, design_mass_kg), true);
        check::<AttitudeSetpoint>(&fields!(AttitudeSetpoint: throttle_dev, att_err_cmd_rad, throttle_floor), true);
        check::<ActuatorCmd>(
            &fields!(ActuatorCmd: throttle, aileron_rad, elevator_rad, rudder_rad, dev, vanes_target_dev_rad),
            true,
        );
        check::<Status>(
            &fields!(Status: state, solver_status, plan_source, solved, compute_ns, solver_iterations,
                solver_failures, rejects, input_latency_ns, window_ns, cpu_ns, held_back_ns),
            true,
        );
        // The Reference up to its preview; then the preview point's own fields.
        let mut r = fields!(Reference: flight_mode, preview_len, now);
        let now = offset_of!(Reference, now);
        for (f, o) in [
            ("pos_ned_m", offset_of!(PreviewPoint, pos_ned_m)),
            ("vel_ned_m_s", offset_of!(PreviewPoint, vel_ned_m_s)),
            ("heading_rad", offset_of!(PreviewPoint, heading_rad)),
            ("speed_m_s", offset_of!(PreviewPoint, speed_m_s)),
            ("acc_ned_m_s2", offset_of!(PreviewPoint, acc_ned_m_s2)),
            ("trim_att_wxyz", offset_of!(PreviewPoint, trim_att_wxyz)),
            ("trim_omega_body_rad_s", offset_of!(PreviewPoint, trim_omega_body_rad_s)),
            ("trim_omega_dot_body_rad_s2", offset_of!(PreviewPoint, trim_omega_dot_body_rad_s2)),
            ("trim_inputs", offset_of!(PreviewPoint, trim_inputs)),
            ("has_feedforward", offset_of!(PreviewPoint, has_feedforward)),
            ("pad", offset_of!(PreviewPoint, _pad)),
        ] {
            r.push((Box::leak(format!("now.{f}").into_boxed_str()), now + o));
        }
        check::<Reference>(&r, false);
        let (layout, end) = cdr_layout(Reference::ROS2MSG);
        assert_eq!(end, REFERENCE_PREFIX, "the sequence starts where the Rust preview does");
        // The walk lists a struct after its fields: the last primitive field is the point's padding.
        assert_eq!(layout[layout.len() - 2].0, "now.pad");
        assert_eq!(offset(&layout, "now") + POINT, REFERENCE_PREFIX);
    }

    fn pattern<T: Message + Default>() -> T {
        let mut m = T::default();
        // SAFETY: the message's bytes are integers and floats only, so any pattern is valid; the
        // slice borrows `m` mutably and ends before `m` is returned.
        let b = unsafe { core::slice::from_raw_parts_mut((&mut m as *mut T).cast::<u8>(), core::mem::size_of::<T>()) };
        for (i, x) in b.iter_mut().enumerate() {
            *x = (i * 31 % 251) as u8;
        }
        m
    }

    fn roundtrip<T: Recordable + Default + PartialEq>() {
        let m: T = pattern();
        let mut out = Vec::new();
        T::encode(m.raw(), &mut out);
        assert_eq!(out.len(), 4 + core::mem::size_of::<T>());
        let back = T::decode(&out).unwrap();
        assert_eq!(bytes_of(&back), bytes_of(&m), "{}", T::SCHEMA_NAME);
    }

    #[test]
    fn every_message_comes_back_bit_for_bit_nan_and_all() {
        roundtrip::<Tick>();
        roundtrip::<Measurement>();
        roundtrip::<GroundTruth>();
        roundtrip::<StateEstimate>();
        roundtrip::<AttitudeSetpoint>();
        roundtrip::<ActuatorCmd>();
        roundtrip::<Status>();
        let mut e = StateEstimate::default();
        e.x[3] = f64::NAN;
        e.d[0] = -0.0;
        let mut out = Vec::new();
        StateEstimate::encode(e.raw(), &mut out);
        let back = StateEstimate::decode(&out).unwrap();
        assert_eq!(back.x[3].to_bits(), f64::NAN.to_bits());
        assert_eq!(back.d[0].to_bits(), (-0.0f64).to_bits());
    }

    #[test]
    fn the_first_difference_is_named_by_field_and_element() {
        let a = StateEstimate::default();
        let mut b = a;
        assert_eq!(first_difference(&a, &b, &[]), None);
        b.d[4] = 1.5;
        b.cov_trace = 2.0;
        let d = first_difference(&a, &b, &[]).unwrap();
        assert_eq!(d.field, "d[4]");
        assert!(d.a.starts_with("0e0") && d.b.starts_with("1.5e0"), "{d:?}");
        let mut s = Status { compute_ns: 5, ..Default::default() };
        assert_eq!(first_difference(&Status::default(), &s, &["compute_ns"]), None);
        s.header.cycle = 9;
        assert_eq!(first_difference(&Status::default(), &s, &["compute_ns"]).unwrap().field, "header.cycle");
    }

    #[test]
    fn a_reference_is_written_with_its_valid_preview_only_and_read_back_whole() {
        let mut r = Reference { preview_len: 3, ..Default::default() };
        r.header.cycle = 42;
        r.now.pos_ned_m = [1.0, 2.0, -3.0];
        for (j, p) in r.preview.iter_mut().take(3).enumerate() {
            p.speed_m_s = j as f64 + 0.5;
            p.has_feedforward = 1;
        }
        assert_eq!(r.raw().len(), REFERENCE_PREFIX + 3 * POINT);
        let mut out = Vec::new();
        Reference::encode(r.raw(), &mut out);
        assert_eq!(out.len(), 4 + REFERENCE_PREFIX + 8 + 3 * POINT);
        assert_eq!(&out[4 + REFERENCE_PREFIX..8 + REFERENCE_PREFIX], &3u32.to_le_bytes());
        assert_eq!(Reference::decode(&out).unwrap(), r);
        // Damaged streams are errors, never a panic.
        assert!(matches!(Reference::decode(&out[..out.len() - 1]), Err(DecodeError::Length { .. })));
        assert!(matches!(Reference::decode(&out[..10]), Err(DecodeError::Length { .. })));
        let mut bad = out.clone();
        bad[4 + REFERENCE_PREFIX..8 + REFERENCE_PREFIX].copy_from_slice(&1000u32.to_le_bytes());
        assert_eq!(Reference::decode(&bad), Err(DecodeError::Preview(1000)));
        assert!(matches!(Status::decode(&[1, 2]), Err(DecodeError::Encapsulation { .. })));
        assert!(matches!(Status::decode(&CDR_LE), Err(DecodeError::Length { found: 0, .. })));
    }
}
