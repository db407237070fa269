//! The camera frame stream's wire format: one frame split into UDP-sized fragments, each a
//! datagram with a fixed header, and the [`Reassembler`] that puts them back together. Shared by
//! the sender (`sitl`'s simulated camera) and the receiver (the companion). Pure bytes: no
//! sockets, no clock.
//!
//! # Datagram layout
//!
//! Every datagram is a 40-byte header followed by one fragment of the frame's pixels. All
//! integers are little-endian.
//!
//! | offset | size | field | meaning |
//! |---:|---:|---|---|
//! | 0 | 4 | magic | `b"LVSF"` |
//! | 4 | 1 | version | 1 |
//! | 5 | 1 | pixel format | 1 = GRAY8: one byte per pixel, rows top to bottom, each left to right |
//! | 6 | 2 | width | pixels, 1..=4096 |
//! | 8 | 2 | height | pixels, 1..=4096 |
//! | 10 | 2 | fragment index | 0..fragment count |
//! | 12 | 2 | fragment count | ceil(frame size / fragment size), >= 1 |
//! | 14 | 2 | fragment size | payload bytes of every fragment but the last (the sender's choice, >= 1) |
//! | 16 | 4 | sequence | frame number, +1 per frame (wraps) |
//! | 20 | 8 | timestamp | simulation (or capture) time of the frame, microseconds |
//! | 28 | 4 | frame size | bytes of the whole frame = width * height * bytes per pixel |
//! | 32 | 4 | fragment offset | where this payload starts in the frame = index * fragment size |
//! | 36 | 4 | CRC-32 | CRC-32 (IEEE 802.3, as zlib's `crc32`) of bytes 0..36 followed by the payload |
//! | 40 | n | payload | frame bytes offset..offset+n, n = min(fragment size, frame size - offset) |
//!
//! Every field of every datagram is checked against the others (an inconsistent datagram is
//! malformed), so a receiver never trusts a size from the wire beyond its own limits. With the
//! default fragment size of 1400 bytes a datagram is at most 1440 bytes and fits an Ethernet MTU
//! (1472 bytes of UDP payload); on loopback up to [`MAX_FRAGMENT_BYTES`] is fine.
//!
//! # Reassembly
//!
//! Fragments may arrive in any order, twice, or not at all. The [`Reassembler`] keeps a few
//! frames in flight, hands out only the newest complete frame, and drops every older frame,
//! complete or not, once a newer one completes. A frame that lost a fragment is never delivered.

use thiserror::Error;

/// The first four bytes of every datagram.
pub const MAGIC: [u8; 4] = *b"LVSF";
/// The format version this module writes and reads.
pub const VERSION: u8 = 1;
/// Bytes of the header before the payload.
pub const HEADER_BYTES: usize = 40;
/// Largest width and height a frame may have, pixels.
pub const MAX_DIMENSION_PX: u16 = 4096;
/// Default payload bytes per fragment: a 1440-byte datagram fits an Ethernet MTU.
pub const DEFAULT_FRAGMENT_BYTES: usize = 1400;
/// Largest payload per fragment: header plus payload stay within the 65,507 bytes of a UDP
/// datagram over IPv4.
pub const MAX_FRAGMENT_BYTES: usize = 65_507 - HEADER_BYTES;

/// How the pixels are laid out in the frame's bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelFormat {
    /// 8-bit grayscale, one byte per pixel, row-major from the top-left pixel.
    Gray8,
}

impl PixelFormat {
    /// The code on the wire.
    pub fn code(self) -> u8 {
        match self {
            PixelFormat::Gray8 => 1,
        }
    }

    /// The format of a wire code, if known.
    pub fn from_code(code: u8) -> Option<Self> {
        match code {
            1 => Some(PixelFormat::Gray8),
            _ => None,
        }
    }

    /// Bytes per pixel.
    pub fn bytes_per_pixel(self) -> usize {
        match self {
            PixelFormat::Gray8 => 1,
        }
    }
}

/// What a frame is, besides its pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameMeta {
    /// Frame number; the sender adds one per frame.
    pub sequence: u32,
    /// Simulation (or capture) time of the frame, microseconds.
    pub timestamp_us: u64,
    /// Width, pixels.
    pub width_px: u16,
    /// Height, pixels.
    pub height_px: u16,
    /// Pixel layout.
    pub pixel_format: PixelFormat,
}

impl FrameMeta {
    /// Bytes of the frame's pixels.
    pub fn frame_bytes(&self) -> usize {
        usize::from(self.width_px)
            * usize::from(self.height_px)
            * self.pixel_format.bytes_per_pixel()
    }
}

/// A whole frame.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    /// Sequence, time, size and format.
    pub meta: FrameMeta,
    /// `meta.frame_bytes()` bytes in `meta.pixel_format`.
    pub pixels: Vec<u8>,
}

/// Why a frame cannot be encoded.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum EncodeError {
    /// Width or height is 0 or above [`MAX_DIMENSION_PX`].
    #[error("frame size {width_px}x{height_px} is outside 1..={MAX_DIMENSION_PX} pixels per side")]
    Dimensions { width_px: u16, height_px: u16 },
    /// The pixel buffer's length does not match the frame's size.
    #[error("{got} pixel bytes for a frame of {expected} bytes")]
    PixelBytes { expected: usize, got: usize },
    /// The fragment size is 0 or above [`MAX_FRAGMENT_BYTES`].
    #[error("fragment size {0} bytes is outside 1..={MAX_FRAGMENT_BYTES}")]
    FragmentBytes(usize),
    /// The frame needs more than 65,535 fragments of this size.
    #[error("{fragments} fragments needed; at most 65535 fit the header")]
    TooManyFragments { fragments: usize },
}

/// Splits one frame into datagrams. Each call of [`Fragments::next_into`] (or the iterator)
/// yields the next datagram, fragment 0 first.
///
/// Fails if the frame or fragment size is outside the format's limits or `pixels` does not hold
/// exactly the frame.
pub fn encode<'a>(
    meta: &FrameMeta,
    pixels: &'a [u8],
    fragment_bytes: usize,
) -> Result<Fragments<'a>, EncodeError> {
    let side_ok = |side: u16| (1..=MAX_DIMENSION_PX).contains(&side);
    if !side_ok(meta.width_px) || !side_ok(meta.height_px) {
        return Err(EncodeError::Dimensions {
            width_px: meta.width_px,
            height_px: meta.height_px,
        });
    }
    let expected = meta.frame_bytes();
    if pixels.len() != expected {
        return Err(EncodeError::PixelBytes {
            expected,
            got: pixels.len(),
        });
    }
    if !(1..=MAX_FRAGMENT_BYTES).contains(&fragment_bytes) {
        return Err(EncodeError::FragmentBytes(fragment_bytes));
    }
    let fragments = expected.div_ceil(fragment_bytes);
    let count =
        u16::try_from(fragments).map_err(|_| EncodeError::TooManyFragments { fragments })?;
    Ok(Fragments {
        meta: *meta,
        pixels,
        // Fits: at most MAX_FRAGMENT_BYTES, which is below 65,536.
        fragment_bytes: fragment_bytes as u16,
        count,
        next: 0,
    })
}

/// The datagrams of one frame; see [`encode`].
#[derive(Debug, Clone)]
pub struct Fragments<'a> {
    meta: FrameMeta,
    pixels: &'a [u8],
    fragment_bytes: u16,
    count: u16,
    next: u16,
}

impl Fragments<'_> {
    /// How many datagrams the frame takes.
    pub fn fragment_count(&self) -> u16 {
        self.count
    }

    /// Writes the next datagram into `out` (cleared first, its allocation reused); false once
    /// every fragment has been written.
    pub fn next_into(&mut self, out: &mut Vec<u8>) -> bool {
        if self.next >= self.count {
            return false;
        }
        let index = self.next;
        self.next += 1;
        let offset = usize::from(index) * usize::from(self.fragment_bytes);
        let end = (offset + usize::from(self.fragment_bytes)).min(self.pixels.len());
        let payload = &self.pixels[offset..end];
        let header = Header {
            pixel_format: self.meta.pixel_format.code(),
            width_px: self.meta.width_px,
            height_px: self.meta.height_px,
            fragment_index: index,
            fragment_count: self.count,
            fragment_bytes: self.fragment_bytes,
            sequence: self.meta.sequence,
            timestamp_us: self.meta.timestamp_us,
            // The frame holds at most 4096 * 4096 bytes.
            frame_bytes: self.pixels.len() as u32,
            fragment_offset: offset as u32,
        };
        out.clear();
        out.reserve(HEADER_BYTES + payload.len());
        header.write_without_crc(out);
        let crc = crc32(out, payload);
        out.extend_from_slice(&crc.to_le_bytes());
        out.extend_from_slice(payload);
        true
    }
}

impl Iterator for Fragments<'_> {
    type Item = Vec<u8>;

    fn next(&mut self) -> Option<Vec<u8>> {
        let mut out = Vec::new();
        self.next_into(&mut out).then_some(out)
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        let left = usize::from(self.count - self.next);
        (left, Some(left))
    }
}

impl ExactSizeIterator for Fragments<'_> {}

/// The header fields after the magic and version.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Header {
    pixel_format: u8,
    width_px: u16,
    height_px: u16,
    fragment_index: u16,
    fragment_count: u16,
    fragment_bytes: u16,
    sequence: u32,
    timestamp_us: u64,
    frame_bytes: u32,
    fragment_offset: u32,
}

impl Header {
    /// Bytes 0..36 of the datagram.
    fn write_without_crc(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&MAGIC);
        out.push(VERSION);
        out.push(self.pixel_format);
        out.extend_from_slice(&self.width_px.to_le_bytes());
        out.extend_from_slice(&self.height_px.to_le_bytes());
        out.extend_from_slice(&self.fragment_index.to_le_bytes());
        out.extend_from_slice(&self.fragment_count.to_le_bytes());
        out.extend_from_slice(&self.fragment_bytes.to_le_bytes());
        out.extend_from_slice(&self.sequence.to_le_bytes());
        out.extend_from_slice(&self.timestamp_us.to_le_bytes());
        out.extend_from_slice(&self.frame_bytes.to_le_bytes());
        out.extend_from_slice(&self.fragment_offset.to_le_bytes());
    }
}

/// Why a datagram was rejected as malformed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum Malformed {
    /// Shorter than the header.
    #[error("shorter than the {HEADER_BYTES}-byte header")]
    Truncated,
    /// Does not start with [`MAGIC`].
    #[error("no LVSF magic")]
    Magic,
    /// A version this module does not read.
    #[error("unsupported version {0}")]
    Version(u8),
    /// An unknown pixel format code.
    #[error("unknown pixel format {0}")]
    PixelFormat(u8),
    /// Width or height 0 or above the receiver's limit.
    #[error("frame size {0}x{1} outside the receiver's limits")]
    Dimensions(u16, u16),
    /// Frame size, fragment size, count, index, offset and payload length disagree.
    #[error("inconsistent frame or fragment sizes")]
    Sizes,
    /// The CRC does not match.
    #[error("CRC mismatch")]
    Crc,
    /// Disagrees with earlier fragments of the same frame (size, format, time or fragmenting).
    #[error("disagrees with earlier fragments of frame {0}")]
    Conflict(u32),
}

/// A datagram parsed and checked on its own.
#[derive(Debug, Clone, Copy)]
struct Datagram<'a> {
    header: Header,
    format: PixelFormat,
    payload: &'a [u8],
}

fn le_u16(b: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([b[at], b[at + 1]])
}

fn le_u32(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

fn le_u64(b: &[u8], at: usize) -> u64 {
    let mut bytes = [0; 8];
    bytes.copy_from_slice(&b[at..at + 8]);
    u64::from_le_bytes(bytes)
}

/// Parses and checks one datagram against itself and the receiver's size limits.
fn parse(bytes: &[u8], max_width_px: u16, max_height_px: u16) -> Result<Datagram<'_>, Malformed> {
    if bytes.len() < HEADER_BYTES {
        return Err(Malformed::Truncated);
    }
    if bytes[0..4] != MAGIC {
        return Err(Malformed::Magic);
    }
    if bytes[4] != VERSION {
        return Err(Malformed::Version(bytes[4]));
    }
    let header = Header {
        pixel_format: bytes[5],
        width_px: le_u16(bytes, 6),
        height_px: le_u16(bytes, 8),
        fragment_index: le_u16(bytes, 10),
        fragment_count: le_u16(bytes, 12),
        fragment_bytes: le_u16(bytes, 14),
        sequence: le_u32(bytes, 16),
        timestamp_us: le_u64(bytes, 20),
        frame_bytes: le_u32(bytes, 28),
        fragment_offset: le_u32(bytes, 32),
    };
    let format = PixelFormat::from_code(header.pixel_format)
        .ok_or(Malformed::PixelFormat(header.pixel_format))?;
    let (w, h) = (header.width_px, header.height_px);
    if w == 0
        || h == 0
        || w > max_width_px.min(MAX_DIMENSION_PX)
        || h > max_height_px.min(MAX_DIMENSION_PX)
    {
        return Err(Malformed::Dimensions(w, h));
    }
    let payload = &bytes[HEADER_BYTES..];
    // All in usize, from at most 16-bit and checked 32-bit fields: no overflow on 64-bit
    // targets, and checked arithmetic keeps 32-bit targets honest.
    let frame_bytes = usize::from(w) * usize::from(h) * format.bytes_per_pixel();
    let fragment_bytes = usize::from(header.fragment_bytes);
    let index = usize::from(header.fragment_index);
    let sizes_ok = header.frame_bytes as usize == frame_bytes
        && fragment_bytes >= 1
        && usize::from(header.fragment_count) == frame_bytes.div_ceil(fragment_bytes)
        && index < usize::from(header.fragment_count)
        && header.fragment_offset as usize == index * fragment_bytes
        && payload.len() == fragment_bytes.min(frame_bytes - index * fragment_bytes);
    if !sizes_ok {
        return Err(Malformed::Sizes);
    }
    let crc = crc32(&bytes[..36], payload);
    if crc != le_u32(bytes, 36) {
        return Err(Malformed::Crc);
    }
    Ok(Datagram {
        header,
        format,
        payload,
    })
}

/// What [`Reassembler::push`] did with a datagram.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pushed {
    /// Stored; its frame is not complete yet.
    Fragment,
    /// It completed this frame, now [`Reassembler::latest`].
    Completed(u32),
    /// A fragment already received; ignored.
    Duplicate,
    /// Of a frame no newer than the newest complete one; ignored.
    Stale,
    /// Rejected; counted in [`ReassemblerStats::malformed`].
    Malformed(Malformed),
}

/// Counters since the reassembler was made.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ReassemblerStats {
    /// Datagrams pushed.
    pub datagrams: u64,
    /// Datagrams rejected as malformed.
    pub malformed: u64,
    /// Fragments received twice.
    pub duplicates: u64,
    /// Datagrams of frames older than the newest complete one.
    pub stale: u64,
    /// Frames completed.
    pub completed: u64,
    /// Frames dropped incomplete: overtaken by a newer complete frame, or evicted when more than
    /// [`Reassembler::IN_FLIGHT`] frames were in flight.
    pub dropped_incomplete: u64,
    /// Complete frames replaced by a newer one before [`Reassembler::take_latest`] took them.
    pub superseded: u64,
    /// Times the sequence jumped back so far that the sender was taken to have restarted.
    pub restarts: u64,
}

/// A frame being received.
#[derive(Debug)]
struct Partial {
    meta: FrameMeta,
    fragment_bytes: u16,
    fragment_count: u16,
    received_count: u16,
    received: Vec<u64>,
    pixels: Vec<u8>,
}

/// Reassembles frames from datagrams in any order; see the [module docs](self). Never panics on
/// any input, and allocates at most `IN_FLIGHT + 1` frames of the configured maximum size.
#[derive(Debug)]
pub struct Reassembler {
    max_width_px: u16,
    max_height_px: u16,
    in_flight: Vec<Partial>,
    latest: Option<Frame>,
    latest_taken: bool,
    /// Sequence of the newest frame completed (taken or not).
    newest_completed: Option<u32>,
    /// Pixel buffers of dropped frames, reused.
    spare: Vec<Vec<u8>>,
    stats: ReassemblerStats,
}

impl Default for Reassembler {
    fn default() -> Self {
        Self::new(MAX_DIMENSION_PX, MAX_DIMENSION_PX)
    }
}

/// `a` is newer than `b` in serial-number arithmetic (RFC 1982): the sequence may wrap.
fn newer(a: u32, b: u32) -> bool {
    (a.wrapping_sub(b) as i32) > 0
}

impl Reassembler {
    /// Frames received at once; a datagram of yet another frame evicts the oldest.
    pub const IN_FLIGHT: usize = 4;
    /// A frame this many sequence numbers older than the newest complete one means the sender
    /// restarted (its sequence began again): the reassembler starts afresh instead of rejecting
    /// it as stale forever.
    pub const RESTART_GAP: u32 = 256;

    /// A reassembler that accepts frames up to `max_width_px` x `max_height_px` (each capped at
    /// [`MAX_DIMENSION_PX`]); larger frames are malformed.
    pub fn new(max_width_px: u16, max_height_px: u16) -> Self {
        Self {
            max_width_px: max_width_px.min(MAX_DIMENSION_PX),
            max_height_px: max_height_px.min(MAX_DIMENSION_PX),
            in_flight: Vec::with_capacity(Self::IN_FLIGHT),
            latest: None,
            latest_taken: false,
            newest_completed: None,
            spare: Vec::new(),
            stats: ReassemblerStats::default(),
        }
    }

    /// Counters so far.
    pub fn stats(&self) -> ReassemblerStats {
        self.stats
    }

    /// The newest complete frame, if any has completed and it was not taken.
    pub fn latest(&self) -> Option<&Frame> {
        self.latest.as_ref().filter(|_| !self.latest_taken)
    }

    /// Takes the newest complete frame; `None` until a newer one completes.
    pub fn take_latest(&mut self) -> Option<Frame> {
        if self.latest_taken {
            return None;
        }
        self.latest_taken = true;
        self.latest.take()
    }

    /// Takes in one datagram.
    pub fn push(&mut self, datagram: &[u8]) -> Pushed {
        self.stats.datagrams += 1;
        let d = match parse(datagram, self.max_width_px, self.max_height_px) {
            Ok(d) => d,
            Err(why) => {
                self.stats.malformed += 1;
                return Pushed::Malformed(why);
            }
        };
        let sequence = d.header.sequence;
        if let Some(newest) = self.newest_completed {
            if !newer(sequence, newest) {
                if newest.wrapping_sub(sequence) < Self::RESTART_GAP {
                    self.stats.stale += 1;
                    return Pushed::Stale;
                }
                self.restart();
            }
        }
        let slot = match self
            .in_flight
            .iter()
            .position(|p| p.meta.sequence == sequence)
        {
            Some(slot) => slot,
            None => self.start(&d),
        };
        let partial = &mut self.in_flight[slot];
        let meta = FrameMeta {
            sequence,
            timestamp_us: d.header.timestamp_us,
            width_px: d.header.width_px,
            height_px: d.header.height_px,
            pixel_format: d.format,
        };
        if partial.meta != meta
            || partial.fragment_bytes != d.header.fragment_bytes
            || partial.fragment_count != d.header.fragment_count
        {
            self.stats.malformed += 1;
            return Pushed::Malformed(Malformed::Conflict(sequence));
        }
        let index = usize::from(d.header.fragment_index);
        let (word, bit) = (index / 64, 1u64 << (index % 64));
        if partial.received[word] & bit != 0 {
            self.stats.duplicates += 1;
            return Pushed::Duplicate;
        }
        partial.received[word] |= bit;
        partial.received_count += 1;
        let offset = d.header.fragment_offset as usize;
        partial.pixels[offset..offset + d.payload.len()].copy_from_slice(d.payload);
        if partial.received_count < partial.fragment_count {
            return Pushed::Fragment;
        }
        self.complete(slot);
        Pushed::Completed(sequence)
    }

    /// Forgets every frame: the sender's sequence started again.
    fn restart(&mut self) {
        self.stats.restarts += 1;
        for partial in self.in_flight.drain(..) {
            self.stats.dropped_incomplete += 1;
            self.spare.push(partial.pixels);
        }
        self.newest_completed = None;
    }

    /// Makes room for and starts a frame; returns its slot.
    fn start(&mut self, d: &Datagram<'_>) -> usize {
        if self.in_flight.len() >= Self::IN_FLIGHT {
            let oldest = (0..self.in_flight.len())
                .min_by(|&a, &b| {
                    let (sa, sb) = (
                        self.in_flight[a].meta.sequence,
                        self.in_flight[b].meta.sequence,
                    );
                    if newer(sa, sb) {
                        std::cmp::Ordering::Greater
                    } else if sa == sb {
                        std::cmp::Ordering::Equal
                    } else {
                        std::cmp::Ordering::Less
                    }
                })
                .unwrap_or(0);
            let evicted = self.in_flight.swap_remove(oldest);
            self.stats.dropped_incomplete += 1;
            self.spare.push(evicted.pixels);
        }
        let meta = FrameMeta {
            sequence: d.header.sequence,
            timestamp_us: d.header.timestamp_us,
            width_px: d.header.width_px,
            height_px: d.header.height_px,
            pixel_format: d.format,
        };
        let mut pixels = self.spare.pop().unwrap_or_default();
        pixels.clear();
        pixels.resize(meta.frame_bytes(), 0);
        let words = usize::from(d.header.fragment_count).div_ceil(64);
        self.in_flight.push(Partial {
            meta,
            fragment_bytes: d.header.fragment_bytes,
            fragment_count: d.header.fragment_count,
            received_count: 0,
            received: vec![0; words],
            pixels,
        });
        self.in_flight.len() - 1
    }

    /// The frame in `slot` is complete: it becomes the latest, older frames go.
    fn complete(&mut self, slot: usize) {
        let done = self.in_flight.swap_remove(slot);
        let sequence = done.meta.sequence;
        let mut i = 0;
        while i < self.in_flight.len() {
            if newer(sequence, self.in_flight[i].meta.sequence) {
                let dropped = self.in_flight.swap_remove(i);
                self.stats.dropped_incomplete += 1;
                self.spare.push(dropped.pixels);
            } else {
                i += 1;
            }
        }
        if let Some(previous) = self.latest.take() {
            if !self.latest_taken {
                self.stats.superseded += 1;
            }
            self.spare.push(previous.pixels);
        }
        // At most one spare per frame that can be alive at once.
        self.spare.truncate(Self::IN_FLIGHT + 1);
        self.stats.completed += 1;
        self.newest_completed = Some(sequence);
        self.latest = Some(Frame {
            meta: done.meta,
            pixels: done.pixels,
        });
        self.latest_taken = false;
    }
}

/// CRC-32 (IEEE 802.3, as zlib's `crc32`) of `header` followed by `payload`.
fn crc32(header: &[u8], payload: &[u8]) -> u32 {
    let mut hasher = crc32fast::Hasher::new();
    hasher.update(header);
    hasher.update(payload);
    hasher.finalize()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn meta(sequence: u32, width_px: u16, height_px: u16) -> FrameMeta {
        FrameMeta {
            sequence,
            timestamp_us: 1_000 * u64::from(sequence) + 7,
            width_px,
            height_px,
            pixel_format: PixelFormat::Gray8,
        }
    }

    fn pixels(meta: &FrameMeta) -> Vec<u8> {
        (0..meta.frame_bytes())
            .map(|i| {
                (i as u32)
                    .wrapping_mul(2_654_435_761)
                    .wrapping_add(meta.sequence) as u8
                    >> 1
            })
            .collect()
    }

    fn datagrams(meta: &FrameMeta, fragment_bytes: usize) -> Vec<Vec<u8>> {
        encode(meta, &pixels(meta), fragment_bytes)
            .expect("valid frame")
            .collect()
    }

    #[test]
    fn crc_is_zlibs_crc32() {
        assert_eq!(crc32(b"1234", b"56789"), 0xCBF4_3926);
        assert_eq!(crc32(b"", b""), 0);
        // Bytewise reference: the reflected polynomial 0xEDB88320.
        let long: Vec<u8> = (0..1000u32).map(|i| (i * 7) as u8).collect();
        let mut slow = 0xFFFF_FFFFu32;
        for &b in &long {
            slow ^= u32::from(b);
            for _ in 0..8 {
                slow = if slow & 1 != 0 {
                    0xEDB8_8320 ^ (slow >> 1)
                } else {
                    slow >> 1
                };
            }
        }
        assert_eq!(crc32(&long[..333], &long[333..]), !slow);
    }

    #[test]
    fn header_fields_sit_where_the_table_says() {
        let m = FrameMeta {
            sequence: 0x0102_0304,
            timestamp_us: 0x1122_3344_5566_7788,
            width_px: 3,
            height_px: 2,
            pixel_format: PixelFormat::Gray8,
        };
        let d = datagrams(&m, 4);
        assert_eq!(d.len(), 2);
        let second = &d[1];
        assert_eq!(&second[0..4], b"LVSF");
        assert_eq!(second[4], 1);
        assert_eq!(second[5], 1);
        assert_eq!(&second[6..8], &[3, 0]);
        assert_eq!(&second[8..10], &[2, 0]);
        assert_eq!(&second[10..12], &[1, 0], "index");
        assert_eq!(&second[12..14], &[2, 0], "count");
        assert_eq!(&second[14..16], &[4, 0], "fragment size");
        assert_eq!(&second[16..20], &[4, 3, 2, 1]);
        assert_eq!(
            &second[20..28],
            &[0x88, 0x77, 0x66, 0x55, 0x44, 0x33, 0x22, 0x11]
        );
        assert_eq!(&second[28..32], &[6, 0, 0, 0], "frame size");
        assert_eq!(&second[32..36], &[4, 0, 0, 0], "offset");
        assert_eq!(
            second.len(),
            HEADER_BYTES + 2,
            "the last fragment holds the rest"
        );
        let crc = crc32(&second[..36], &second[40..]);
        assert_eq!(&second[36..40], &crc.to_le_bytes());
    }

    #[test]
    fn round_trip_at_several_fragment_sizes() {
        for (w, h, fragment_bytes) in [
            (320, 240, DEFAULT_FRAGMENT_BYTES),
            (1, 1, 1400),
            (3, 5, 1),
            (640, 480, 60_000),
            (7, 7, 49),
            (7, 7, 48),
        ] {
            let m = meta(5, w, h);
            let d = datagrams(&m, fragment_bytes);
            assert_eq!(d.len(), m.frame_bytes().div_ceil(fragment_bytes));
            assert!(d.iter().all(|g| g.len() <= HEADER_BYTES + fragment_bytes));
            let mut r = Reassembler::default();
            for (i, g) in d.iter().enumerate() {
                let expect = if i + 1 == d.len() {
                    Pushed::Completed(5)
                } else {
                    Pushed::Fragment
                };
                assert_eq!(r.push(g), expect);
            }
            let frame = r.take_latest().expect("complete");
            assert_eq!(frame.meta, m);
            assert_eq!(frame.pixels, pixels(&m));
            assert!(r.take_latest().is_none(), "taken once");
        }
    }

    #[test]
    fn any_order_reassembles() {
        let m = meta(9, 100, 37);
        let mut d = datagrams(&m, 97);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for i in (1..d.len()).rev() {
            d.swap(i, rng.random_range(0..=i));
        }
        let mut r = Reassembler::default();
        for g in &d {
            r.push(g);
        }
        assert_eq!(r.latest().map(|f| &f.pixels), Some(&pixels(&m)));
        assert_eq!(r.stats().completed, 1);
    }

    #[test]
    fn a_lost_fragment_drops_the_frame_when_a_newer_one_completes() {
        let mut r = Reassembler::default();
        let first = datagrams(&meta(1, 64, 64), 1000);
        for g in first.iter().skip(1) {
            assert_eq!(r.push(g), Pushed::Fragment);
        }
        assert!(r.latest().is_none(), "never delivered incomplete");
        for g in datagrams(&meta(2, 64, 64), 1000) {
            r.push(&g);
        }
        assert_eq!(r.latest().map(|f| f.meta.sequence), Some(2));
        assert_eq!(r.stats().dropped_incomplete, 1);
        // The lost fragment arriving late is stale now.
        assert_eq!(r.push(&first[0]), Pushed::Stale);
        assert_eq!(r.stats().stale, 1);
    }

    #[test]
    fn duplicates_are_ignored_and_counted() {
        let m = meta(3, 50, 50);
        let d = datagrams(&m, 800);
        let mut r = Reassembler::default();
        r.push(&d[0]);
        assert_eq!(r.push(&d[0]), Pushed::Duplicate);
        for g in &d[1..] {
            r.push(g);
        }
        assert_eq!(r.latest().map(|f| &f.pixels), Some(&pixels(&m)));
        // After completion a repeat is stale, not a second frame.
        assert_eq!(r.push(&d[1]), Pushed::Stale);
        assert_eq!(r.stats().duplicates, 1);
        assert_eq!(r.stats().completed, 1);
    }

    #[test]
    fn a_newer_frame_overtakes_an_older_incomplete_one() {
        let old = datagrams(&meta(10, 40, 40), 100);
        let new = datagrams(&meta(11, 40, 40), 100);
        let mut r = Reassembler::default();
        for g in &old[..old.len() / 2] {
            r.push(g);
        }
        for g in &new {
            r.push(g);
        }
        assert_eq!(r.latest().map(|f| f.meta.sequence), Some(11));
        for g in &old[old.len() / 2..] {
            assert_eq!(r.push(g), Pushed::Stale, "the older frame is gone for good");
        }
        assert_eq!(r.stats().dropped_incomplete, 1);
        assert_eq!(r.latest().map(|f| f.meta.sequence), Some(11));
    }

    #[test]
    fn interleaved_frames_both_complete_in_order() {
        let a = datagrams(&meta(20, 30, 30), 100);
        let b = datagrams(&meta(21, 30, 30), 100);
        let mut r = Reassembler::default();
        for (x, y) in a.iter().zip(&b) {
            r.push(x);
            r.push(y);
        }
        assert_eq!(r.latest().map(|f| f.meta.sequence), Some(21));
        assert_eq!(r.stats().completed, 2);
        assert_eq!(
            r.stats().superseded,
            1,
            "20 completed first, then 21 replaced it"
        );
    }

    #[test]
    fn stale_frames_are_rejected() {
        let mut r = Reassembler::default();
        for g in datagrams(&meta(100, 8, 8), 16) {
            r.push(&g);
        }
        r.take_latest();
        for g in datagrams(&meta(99, 8, 8), 16) {
            assert_eq!(r.push(&g), Pushed::Stale);
        }
        for g in datagrams(&meta(100, 8, 8), 16) {
            assert_eq!(r.push(&g), Pushed::Stale, "the same frame again");
        }
        assert!(r.latest().is_none());
        assert_eq!(r.stats().stale, 8);
    }

    #[test]
    fn the_sequence_may_wrap_and_the_sender_may_restart() {
        let mut r = Reassembler::default();
        for s in [u32::MAX - 1, u32::MAX, 0, 1] {
            for g in datagrams(&meta(s, 4, 4), 16) {
                r.push(&g);
            }
            assert_eq!(r.take_latest().map(|f| f.meta.sequence), Some(s));
        }
        // A sender restart: sequence 0 long after 5000.
        for g in datagrams(&meta(5000, 4, 4), 16) {
            r.push(&g);
        }
        for g in datagrams(&meta(0, 4, 4), 16) {
            r.push(&g);
        }
        assert_eq!(r.take_latest().map(|f| f.meta.sequence), Some(0));
        assert_eq!(r.stats().restarts, 1);
    }

    #[test]
    fn too_many_frames_in_flight_evict_the_oldest() {
        let mut r = Reassembler::default();
        let frames: Vec<_> = (0..6).map(|s| datagrams(&meta(s, 20, 20), 100)).collect();
        for d in &frames {
            r.push(&d[0]);
        }
        assert_eq!(r.stats().dropped_incomplete, 2, "frames 0 and 1 evicted");
        for g in &frames[2][1..] {
            r.push(g);
        }
        assert_eq!(r.latest().map(|f| f.meta.sequence), Some(2));
        for g in &frames[5][1..] {
            r.push(g);
        }
        assert_eq!(r.latest().map(|f| f.meta.sequence), Some(5));
        assert_eq!(r.stats().dropped_incomplete, 4, "and 3, 4 overtaken");
    }

    #[test]
    fn garbage_truncated_and_tampered_datagrams_are_malformed() {
        let m = meta(1, 16, 16);
        let good = datagrams(&m, 100);
        let mut r = Reassembler::default();
        let mut push_bad = |bytes: &[u8], why: Malformed| {
            assert_eq!(r.push(bytes), Pushed::Malformed(why), "{bytes:?}");
        };
        push_bad(b"", Malformed::Truncated);
        push_bad(&good[0][..HEADER_BYTES - 1], Malformed::Truncated);
        push_bad(&good[0][..good[0].len() - 1], Malformed::Sizes);
        let tamper = |at: usize, value: u8| {
            let mut g = good[0].clone();
            g[at] = value;
            g
        };
        push_bad(&tamper(0, b'X'), Malformed::Magic);
        push_bad(&tamper(4, 2), Malformed::Version(2));
        push_bad(&tamper(5, 9), Malformed::PixelFormat(9));
        push_bad(&tamper(6, 0), Malformed::Dimensions(0, 16));
        push_bad(&tamper(7, 0x20), Malformed::Dimensions(16 + 0x2000, 16));
        push_bad(&tamper(10, 5), Malformed::Sizes);
        push_bad(&tamper(12, 9), Malformed::Sizes);
        push_bad(&tamper(14, 99), Malformed::Sizes);
        push_bad(&tamper(29, 2), Malformed::Sizes);
        push_bad(&tamper(32, 1), Malformed::Sizes);
        let flip = |at: usize| {
            let mut g = good[0].clone();
            g[at] ^= 1;
            g
        };
        push_bad(&flip(17), Malformed::Crc);
        push_bad(&flip(45), Malformed::Crc);
        push_bad(&flip(36), Malformed::Crc);
        assert_eq!(r.stats().malformed, 16);
        assert_eq!(r.stats().datagrams, 16);
        assert!(r.latest().is_none());
    }

    #[test]
    fn a_fragment_that_disagrees_with_its_frame_is_malformed() {
        let a = datagrams(&meta(4, 16, 16), 100);
        let mut other = meta(4, 16, 16);
        other.timestamp_us += 1;
        let b = datagrams(&other, 100);
        let mut r = Reassembler::default();
        r.push(&a[0]);
        assert_eq!(r.push(&b[1]), Pushed::Malformed(Malformed::Conflict(4)));
        let c = datagrams(&meta(4, 16, 16), 128);
        assert_eq!(r.push(&c[1]), Pushed::Malformed(Malformed::Conflict(4)));
    }

    #[test]
    fn the_receivers_limits_hold() {
        let big = datagrams(&meta(1, 640, 480), 60_000);
        let mut r = Reassembler::new(320, 240);
        assert_eq!(
            r.push(&big[0]),
            Pushed::Malformed(Malformed::Dimensions(640, 480))
        );
        let small = datagrams(&meta(2, 320, 240), 60_000);
        assert_eq!(r.push(&small[0]), Pushed::Fragment);
    }

    #[test]
    fn random_bytes_never_panic_and_count_as_malformed() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut r = Reassembler::default();
        let valid = datagrams(&meta(1, 32, 32), 200);
        let mut pushed = 0;
        for i in 0..20_000 {
            let bytes: Vec<u8> = match i % 3 {
                // Pure noise.
                0 => (0..rng.random_range(0..200))
                    .map(|_| rng.random())
                    .collect(),
                // A plausible header with random fields.
                1 => {
                    let mut g = MAGIC.to_vec();
                    g.push(VERSION);
                    g.extend((0..rng.random_range(0..120)).map(|_| rng.random::<u8>()));
                    g
                }
                // A valid datagram with a few random bytes flipped or cut.
                _ => {
                    let original = &valid[rng.random_range(0..valid.len())];
                    let mut g = original.clone();
                    while g == *original {
                        for _ in 0..rng.random_range(1..4) {
                            let at = rng.random_range(0..g.len());
                            g[at] ^= rng.random_range(1..=255u8);
                        }
                        g.truncate(rng.random_range(0..=g.len()));
                    }
                    g
                }
            };
            pushed += 1;
            assert!(matches!(r.push(&bytes), Pushed::Malformed(_)), "{bytes:?}");
        }
        assert_eq!(r.stats().malformed, pushed);
        // Still works afterwards.
        for g in &valid {
            r.push(g);
        }
        assert_eq!(r.latest().map(|f| f.meta.sequence), Some(1));
    }

    #[test]
    fn encode_refuses_what_the_format_cannot_carry() {
        let m = meta(1, 16, 16);
        let p = pixels(&m);
        assert_eq!(
            encode(&m, &p[1..], 100).err(),
            Some(EncodeError::PixelBytes {
                expected: 256,
                got: 255
            })
        );
        assert_eq!(encode(&m, &p, 0).err(), Some(EncodeError::FragmentBytes(0)));
        assert_eq!(
            encode(&m, &p, MAX_FRAGMENT_BYTES + 1).err(),
            Some(EncodeError::FragmentBytes(MAX_FRAGMENT_BYTES + 1))
        );
        let zero = meta(1, 0, 16);
        assert!(matches!(
            encode(&zero, &[], 100),
            Err(EncodeError::Dimensions { .. })
        ));
        let huge = meta(1, 4096, 4096);
        let hp = vec![0; huge.frame_bytes()];
        assert_eq!(
            encode(&huge, &hp, 16).err(),
            Some(EncodeError::TooManyFragments { fragments: 1 << 20 })
        );
        assert_eq!(
            encode(&huge, &hp, MAX_FRAGMENT_BYTES)
                .map(|f| f.fragment_count())
                .ok(),
            Some(257)
        );
    }

    #[test]
    fn next_into_reuses_one_buffer() {
        let m = meta(1, 10, 10);
        let p = pixels(&m);
        let mut fragments = encode(&m, &p, 30).expect("valid");
        let expected: Vec<Vec<u8>> = fragments.clone().collect();
        let mut buf = Vec::new();
        let mut got = Vec::new();
        while fragments.next_into(&mut buf) {
            got.push(buf.clone());
        }
        assert_eq!(got, expected);
    }
}
