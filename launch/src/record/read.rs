//! A bounded reader of MCAP files (the record layouts of the MCAP specification, mcap.dev/spec).
//!
//! Every length a file declares is checked against the bytes that hold it before anything is
//! read or allocated: a record against the file (a record the file ends inside is where the
//! recording was cut short: a crash, a SIGKILL, a full disk), a record in a chunk against the
//! chunk, a field against its record. A chunk is decompressed whole into one buffer of its
//! declared size, which lz4's largest expansion and [`ReadLimits::max_chunk_bytes`] bound.
//! Message data is lent from the file or that buffer, never copied.

use std::collections::HashMap;
use std::io::Read;

pub const MAGIC: [u8; 8] = *b"\x89MCAP0\r\n";

/// Opcodes of the records this reader interprets (the others are skipped).
mod op {
    pub const FOOTER: u8 = 0x02;
    pub const SCHEMA: u8 = 0x03;
    pub const CHANNEL: u8 = 0x04;
    pub const MESSAGE: u8 = 0x05;
    pub const CHUNK: u8 = 0x06;
    pub const DATA_END: u8 = 0x0f;
}

/// A record's opcode (1 byte) and length (u64).
const RECORD_PREFIX_BYTES: usize = 9;
/// A message record's fields before its data: channel id, sequence, log and publish times.
const MESSAGE_HEADER_BYTES: usize = 2 + 4 + 8 + 8;

/// LZ4 cannot expand its input more than 255-fold: each byte of a match's length adds at most
/// 255 bytes of output (LZ4 block format), and frame headers only add input.
pub const LZ4_MAX_EXPANSION: u64 = 255;

/// Schema data longer than this is not kept (ours are a few hundred bytes): with at most 65 536
/// schema and channel ids, what a file can make the reader keep stays bounded.
const MAX_SCHEMA_DATA_BYTES: usize = 4096;
/// Channels with a longer topic are ignored (their messages skipped).
const MAX_TOPIC_BYTES: usize = 1024;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReadLimits {
    /// The largest decompressed chunk accepted (the reader holds one or two at a time).
    pub max_chunk_bytes: u64,
}

impl ReadLimits {
    pub const DEFAULT_MAX_CHUNK_BYTES: u64 = 256 << 20;
}

impl Default for ReadLimits {
    fn default() -> Self {
        ReadLimits {
            max_chunk_bytes: Self::DEFAULT_MAX_CHUNK_BYTES,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    #[error("not an MCAP file (it does not start with the MCAP magic)")]
    NotMcap,
    #[error(
        "chunk at byte {offset} declares {declared_bytes} uncompressed bytes, more than {limit_bytes} ({why})"
    )]
    ChunkTooLarge {
        offset: u64,
        declared_bytes: u64,
        limit_bytes: u64,
        why: &'static str,
    },
    #[error("chunk at byte {offset}: compression `{compression}` is not supported (only lz4 and none)")]
    UnsupportedCompression { offset: u64, compression: String },
    #[error("chunk at byte {offset}: its lz4 data does not decompress to its declared size")]
    Decompress {
        offset: u64,
        #[source]
        source: std::io::Error,
    },
    #[error("chunk at byte {offset}: cannot allocate its {bytes} uncompressed bytes")]
    OutOfMemory {
        offset: u64,
        bytes: u64,
        #[source]
        source: std::collections::TryReserveError,
    },
    #[error("{record} record at byte {offset}: {what}")]
    Malformed {
        record: &'static str,
        offset: u64,
        what: String,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Compression {
    None,
    Lz4,
}

/// A compressed chunk: where its records are in the file, and its sizes.
#[derive(Debug, Clone, Copy)]
pub struct Chunk {
    /// The chunk record's first byte in the file.
    pub record_offset: u64,
    /// Its (compressed) records' first byte in the file.
    pub data_offset: usize,
    pub compressed_bytes: usize,
    pub uncompressed_bytes: usize,
    pub compression: Compression,
}

/// `Place::chunk` of data in the file itself.
pub const IN_FILE: u32 = u32::MAX;

/// Where a message's data is: in the file, or in compressed chunk `chunk`'s (of
/// [`Scanned::chunks`]) decompressed records.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Place {
    pub offset: u64,
    pub len: u32,
    /// Index into [`Scanned::chunks`], or [`IN_FILE`].
    pub chunk: u32,
}

/// A message, with its data lent from the file or the chunk being read.
pub struct Message<'m> {
    pub channel_id: u16,
    pub topic: &'m str,
    /// Its channel's schema data (`None`: no schema, or one too long to keep).
    pub schema_data: Option<&'m [u8]>,
    pub sequence: u32,
    pub log_time_ns: u64,
    pub publish_time_ns: u64,
    pub data: &'m [u8],
    pub place: Place,
    /// The file is read up to here (the end of the record holding the message).
    pub read_to: u64,
}

/// How a file ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Ending {
    /// At its data end record or footer.
    Complete,
    /// Before its data end: a recording cut short (what came before is read).
    CutShort { offset: u64, reason: String },
}

pub struct Scanned {
    pub ending: Ending,
    pub chunks: Vec<Chunk>,
    /// Messages of a channel not defined before them, or of one ignored (topic too long).
    pub unknown_channel_messages: u64,
}

struct ChannelInfo {
    topic: String,
    schema_id: u16,
}

#[derive(Default)]
struct Tables {
    schemas: HashMap<u16, Option<Box<[u8]>>>,
    channels: HashMap<u16, ChannelInfo>,
    unknown_channel_messages: u64,
}

/// Fields of one record's body, each checked against what is left of it.
struct Fields<'b> {
    body: &'b [u8],
    pos: usize,
    record: &'static str,
    offset: u64,
}

impl<'b> Fields<'b> {
    fn new(body: &'b [u8], record: &'static str, offset: u64) -> Self {
        Fields {
            body,
            pos: 0,
            record,
            offset,
        }
    }

    fn malformed(&self, what: String) -> ReadError {
        ReadError::Malformed {
            record: self.record,
            offset: self.offset,
            what,
        }
    }

    fn take(&mut self, n: u64, field: &str) -> Result<&'b [u8], ReadError> {
        let left = self.body.len() - self.pos;
        match usize::try_from(n) {
            Ok(n) if n <= left => {
                let bytes = &self.body[self.pos..self.pos + n];
                self.pos += n;
                Ok(bytes)
            }
            _ => Err(self.malformed(format!("{field} of {n} bytes, only {left} left in the record"))),
        }
    }

    fn array<const N: usize>(&mut self, field: &str) -> Result<[u8; N], ReadError> {
        let bytes = self.take(N as u64, field)?;
        let mut a = [0; N];
        a.copy_from_slice(bytes);
        Ok(a)
    }

    fn u16(&mut self, field: &str) -> Result<u16, ReadError> {
        self.array(field).map(u16::from_le_bytes)
    }

    fn u32(&mut self, field: &str) -> Result<u32, ReadError> {
        self.array(field).map(u32::from_le_bytes)
    }

    fn u64(&mut self, field: &str) -> Result<u64, ReadError> {
        self.array(field).map(u64::from_le_bytes)
    }

    /// A u32-length-prefixed string or byte array.
    fn prefixed(&mut self, field: &str) -> Result<&'b [u8], ReadError> {
        let n = self.u32(field)?;
        self.take(u64::from(n), field)
    }

    /// A u64-length-prefixed byte array (a chunk's records).
    fn prefixed_u64(&mut self, field: &str) -> Result<&'b [u8], ReadError> {
        let n = self.u64(field)?;
        self.take(n, field)
    }

    fn rest(&mut self) -> &'b [u8] {
        let bytes = &self.body[self.pos..];
        self.pos = self.body.len();
        bytes
    }
}

/// The next record of `bytes` at `pos`: (opcode, body start, body), or why it is not whole.
fn next_record(bytes: &[u8], pos: usize) -> Result<(u8, usize, &[u8]), String> {
    let left = bytes.len() - pos;
    if left < RECORD_PREFIX_BYTES {
        return Err(format!(
            "a record's opcode and length are cut ({left} bytes left)"
        ));
    }
    let opcode = bytes[pos];
    let mut len = [0; 8];
    len.copy_from_slice(&bytes[pos + 1..pos + RECORD_PREFIX_BYTES]);
    let len = u64::from_le_bytes(len);
    let start = pos + RECORD_PREFIX_BYTES;
    let available = bytes.len() - start;
    match usize::try_from(len) {
        Ok(n) if n <= available => Ok((opcode, start, &bytes[start..start + n])),
        _ => Err(format!(
            "a record (opcode {opcode:#04x}) of {len} bytes with {available} left"
        )),
    }
}

/// Where a record's body is.
struct Located {
    /// The file offset of the record, or of the chunk record holding it (for errors).
    offset: u64,
    /// Its body's first byte as a [`Place`] gives it: in the file, or in chunk `chunk`.
    place_base: u64,
    chunk: u32,
    /// The end of the file record holding it.
    read_to: u64,
}

impl Tables {
    /// Interprets a schema, channel or message record.
    fn record(
        &mut self,
        opcode: u8,
        body: &[u8],
        at: Located,
        visit: &mut dyn FnMut(&Message<'_>),
    ) -> Result<(), ReadError> {
        let Located {
            offset,
            place_base,
            chunk,
            read_to,
        } = at;
        match opcode {
            op::SCHEMA => {
                let mut f = Fields::new(body, "schema", offset);
                let id = f.u16("id")?;
                f.prefixed("name")?;
                f.prefixed("encoding")?;
                let data = f.prefixed("data")?;
                let kept = (data.len() <= MAX_SCHEMA_DATA_BYTES).then(|| data.into());
                self.schemas.insert(id, kept);
            }
            op::CHANNEL => {
                let mut f = Fields::new(body, "channel", offset);
                let id = f.u16("id")?;
                let schema_id = f.u16("schema id")?;
                let topic = f.prefixed("topic")?;
                f.prefixed("message encoding")?;
                f.prefixed("metadata")?;
                if topic.len() <= MAX_TOPIC_BYTES {
                    let topic = String::from_utf8_lossy(topic).into_owned();
                    self.channels.insert(id, ChannelInfo { topic, schema_id });
                } else {
                    self.channels.remove(&id);
                }
            }
            op::MESSAGE => {
                let mut f = Fields::new(body, "message", offset);
                let channel_id = f.u16("channel id")?;
                let sequence = f.u32("sequence")?;
                let log_time_ns = f.u64("log time")?;
                let publish_time_ns = f.u64("publish time")?;
                let data = f.rest();
                let Some(ch) = self.channels.get(&channel_id) else {
                    self.unknown_channel_messages += 1;
                    return Ok(());
                };
                let Ok(len) = u32::try_from(data.len()) else {
                    return Err(f.malformed(format!("message of {} bytes", data.len())));
                };
                let schema_data = self.schemas.get(&ch.schema_id).and_then(|s| s.as_deref());
                visit(&Message {
                    channel_id,
                    topic: &ch.topic,
                    schema_data,
                    sequence,
                    log_time_ns,
                    publish_time_ns,
                    data,
                    place: Place {
                        offset: place_base + MESSAGE_HEADER_BYTES as u64,
                        len,
                        chunk,
                    },
                    read_to,
                });
            }
            _ => {}
        }
        Ok(())
    }
}

/// A chunk record's header, its sizes checked against the record and `limits`.
fn parse_chunk(body: &[u8], body_offset: usize, limits: ReadLimits) -> Result<Chunk, ReadError> {
    let record_offset = (body_offset - RECORD_PREFIX_BYTES) as u64;
    let mut f = Fields::new(body, "chunk", record_offset);
    f.u64("message start time")?;
    f.u64("message end time")?;
    let declared = f.u64("uncompressed size")?;
    f.u32("uncompressed crc")?;
    let compression = f.prefixed("compression")?;
    let compressed = f.prefixed_u64("records")?;
    let data_offset = body_offset + f.pos - compressed.len();
    let (compression, bound) = match compression {
        b"" => (Compression::None, compressed.len() as u64),
        b"lz4" => (
            Compression::Lz4,
            (compressed.len() as u64).saturating_mul(LZ4_MAX_EXPANSION),
        ),
        other => {
            return Err(ReadError::UnsupportedCompression {
                offset: record_offset,
                compression: String::from_utf8_lossy(other).into_owned(),
            });
        }
    };
    let too_large = |limit_bytes, why| ReadError::ChunkTooLarge {
        offset: record_offset,
        declared_bytes: declared,
        limit_bytes,
        why,
    };
    if compression == Compression::None && declared != bound {
        return Err(f.malformed(format!(
            "uncompressed, it declares {declared} bytes but holds {bound}"
        )));
    }
    if declared > bound {
        return Err(too_large(bound, "lz4 expands its input at most 255-fold"));
    }
    if declared > limits.max_chunk_bytes {
        return Err(too_large(
            limits.max_chunk_bytes,
            "the reader's limit on a chunk: tspose replay --max-chunk-mb",
        ));
    }
    Ok(Chunk {
        record_offset,
        data_offset,
        compressed_bytes: compressed.len(),
        uncompressed_bytes: usize::try_from(declared)
            .map_err(|_| too_large(usize::MAX as u64, "the address space"))?,
        compression,
    })
}

/// Decompresses lz4 chunk `chunk` of `file` into `out` (resized to its declared size).
pub fn decompress(file: &[u8], chunk: &Chunk, out: &mut Vec<u8>) -> Result<(), ReadError> {
    let offset = chunk.record_offset;
    out.clear();
    out.try_reserve_exact(chunk.uncompressed_bytes)
        .map_err(|source| ReadError::OutOfMemory {
            offset,
            bytes: chunk.uncompressed_bytes as u64,
            source,
        })?;
    let src = file
        .get(chunk.data_offset..chunk.data_offset.saturating_add(chunk.compressed_bytes))
        .ok_or_else(|| ReadError::Malformed {
            record: "chunk",
            offset,
            what: "not in this file".into(),
        })?;
    out.resize(chunk.uncompressed_bytes, 0);
    let run = |out: &mut [u8]| -> std::io::Result<()> {
        let mut decoder = lz4::Decoder::new(src)?;
        decoder.read_exact(out)?;
        let mut more = [0u8; 1];
        if decoder.read(&mut more)? != 0 {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidData,
                "more bytes than the chunk declares",
            ));
        }
        Ok(())
    };
    run(out).map_err(|source| ReadError::Decompress { offset, source })
}

/// The records of a chunk's (decompressed) data.
fn chunk_records(
    tables: &mut Tables,
    records: &[u8],
    chunk: &Chunk,
    index: u32,
    visit: &mut dyn FnMut(&Message<'_>),
) -> Result<(), ReadError> {
    let mut pos = 0;
    while pos < records.len() {
        let (opcode, start, body) = next_record(records, pos).map_err(|what| ReadError::Malformed {
            record: "chunk",
            offset: chunk.record_offset,
            what: format!("at byte {pos} of its records: {what}"),
        })?;
        if opcode == op::CHUNK {
            return Err(ReadError::Malformed {
                record: "chunk",
                offset: chunk.record_offset,
                what: "a chunk inside it".into(),
            });
        }
        // An uncompressed chunk's records are in the file: places there.
        let (place_base, place_chunk) = match chunk.compression {
            Compression::None => ((chunk.data_offset + start) as u64, IN_FILE),
            Compression::Lz4 => (start as u64, index),
        };
        let at = Located {
            offset: chunk.record_offset,
            place_base,
            chunk: place_chunk,
            read_to: (chunk.data_offset + chunk.compressed_bytes) as u64,
        };
        tables.record(opcode, body, at, visit)?;
        pos = start + body.len();
    }
    Ok(())
}

/// Reads the messages of `file` in file order, each handed to `visit`.
///
/// Malformed records are errors; the file ending inside a record, or without its data end
/// record, is [`Ending::CutShort`] (what came before is read).
pub fn scan(
    file: &[u8],
    limits: ReadLimits,
    mut visit: impl FnMut(&Message<'_>),
) -> Result<Scanned, ReadError> {
    if file.len() < MAGIC.len() {
        if MAGIC.starts_with(file) {
            return Ok(Scanned {
                ending: Ending::CutShort {
                    offset: 0,
                    reason: "the file ends inside its magic".into(),
                },
                chunks: Vec::new(),
                unknown_channel_messages: 0,
            });
        }
        return Err(ReadError::NotMcap);
    }
    if file[..MAGIC.len()] != MAGIC {
        return Err(ReadError::NotMcap);
    }
    let mut tables = Tables::default();
    let mut chunks = Vec::new();
    let mut buffer = Vec::new();
    let mut pos = MAGIC.len();
    let ending = loop {
        if pos == file.len() {
            break Ending::CutShort {
                offset: pos as u64,
                reason: "the file ends before its data end record".into(),
            };
        }
        let (opcode, start, body) = match next_record(file, pos) {
            Ok(r) => r,
            Err(reason) => {
                break Ending::CutShort {
                    offset: pos as u64,
                    reason,
                };
            }
        };
        match opcode {
            op::DATA_END | op::FOOTER => break Ending::Complete,
            op::CHUNK => {
                let chunk = parse_chunk(body, start, limits)?;
                let index = u32::try_from(chunks.len()).map_err(|_| ReadError::Malformed {
                    record: "chunk",
                    offset: chunk.record_offset,
                    what: "more than 2³² chunks".into(),
                })?;
                let records = match chunk.compression {
                    Compression::None => &file[chunk.data_offset..chunk.data_offset + chunk.compressed_bytes],
                    Compression::Lz4 => {
                        decompress(file, &chunk, &mut buffer)?;
                        &buffer[..]
                    }
                };
                chunk_records(&mut tables, records, &chunk, index, &mut visit)?;
                chunks.push(chunk);
            }
            _ => {
                let at = Located {
                    offset: pos as u64,
                    place_base: start as u64,
                    chunk: IN_FILE,
                    read_to: (start + body.len()) as u64,
                };
                tables.record(opcode, body, at, &mut visit)?;
            }
        }
        pos = start + body.len();
    };
    Ok(Scanned {
        ending,
        chunks,
        unknown_channel_messages: tables.unknown_channel_messages,
    })
}

/// The bytes of a message at `place`: in `file`, or in chunk `place.chunk`'s decompressed
/// records, which `chunk_records` gives (decompressing it when not at hand).
pub fn data<'a>(file: &'a [u8], chunk_records: Option<&'a [u8]>, place: Place) -> Option<&'a [u8]> {
    let src = if place.chunk == IN_FILE {
        file
    } else {
        chunk_records?
    };
    let start = usize::try_from(place.offset).ok()?;
    src.get(start..start.checked_add(place.len as usize)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::record::{read_acquisition_with, testing};
    use proptest::prelude::*;
    use std::alloc::{GlobalAlloc, Layout, System};
    use std::cell::Cell;

    /// Counts this thread's live and peak heap bytes (the tests' allocations only).
    struct Counting;

    std::thread_local! {
        static LIVE_BYTES: Cell<usize> = const { Cell::new(0) };
        static PEAK_BYTES: Cell<usize> = const { Cell::new(0) };
    }

    fn allocated(n: usize) {
        let _ = LIVE_BYTES.try_with(|live| {
            let v = live.get().saturating_add(n);
            live.set(v);
            let _ = PEAK_BYTES.try_with(|peak| peak.set(peak.get().max(v)));
        });
    }

    fn freed(n: usize) {
        let _ = LIVE_BYTES.try_with(|live| live.set(live.get().saturating_sub(n)));
    }

    // SAFETY: forwards to the system allocator; the counting only touches const-initialised
    // thread-locals without destructors (no allocation, no re-entry).
    unsafe impl GlobalAlloc for Counting {
        unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
            // SAFETY: the caller's contract, forwarded.
            let p = unsafe { System.alloc(layout) };
            if !p.is_null() {
                allocated(layout.size());
            }
            p
        }
        unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
            // SAFETY: the caller's contract, forwarded.
            let p = unsafe { System.alloc_zeroed(layout) };
            if !p.is_null() {
                allocated(layout.size());
            }
            p
        }
        unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
            // SAFETY: the caller's contract, forwarded.
            unsafe { System.dealloc(ptr, layout) };
            freed(layout.size());
        }
        unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
            // SAFETY: the caller's contract, forwarded.
            let p = unsafe { System.realloc(ptr, layout, new_size) };
            if !p.is_null() {
                freed(layout.size());
                allocated(new_size);
            }
            p
        }
    }

    #[global_allocator]
    static ALLOCATOR: Counting = Counting;

    /// The replay's reading of `file` (index, then every message's bytes): how many messages,
    /// and the most heap it held beyond what this thread held before.
    fn read_with_peak(file: &[u8], limits: ReadLimits) -> (Result<usize, ReadError>, usize) {
        let before = LIVE_BYTES.with(Cell::get);
        PEAK_BYTES.with(|p| p.set(before));
        let read = read_acquisition_with(file, limits).map(|m| m.len());
        (read, PEAK_BYTES.with(Cell::get) - before)
    }

    /// A file's reading may hold: lz4's largest expansion of it three times over (the scan's
    /// chunk, the two chunks at hand) and once more in copied pixels, plus the index and
    /// tables (a few hundred bytes a message, at most a message per 31 bytes), plus 64 KiB.
    fn memory_bound(file_len: usize, limits: ReadLimits) -> usize {
        let chunk = (file_len as u64 * LZ4_MAX_EXPANSION).min(limits.max_chunk_bytes) as usize;
        3 * chunk + file_len * LZ4_MAX_EXPANSION as usize + 16 * file_len + (64 << 10)
    }

    fn check(file: &[u8]) -> Result<(), TestCaseError> {
        let limits = ReadLimits {
            max_chunk_bytes: 1 << 20,
        };
        let (_, peak) = read_with_peak(file, limits);
        let bound = memory_bound(file.len(), limits);
        prop_assert!(
            peak <= bound,
            "{peak} bytes held reading {} bytes (bound {bound})",
            file.len()
        );
        Ok(())
    }

    #[derive(Debug, Clone)]
    enum Mutation {
        Byte(prop::sample::Index, u8),
        /// A length field's worth: 8 or 4 bytes (little-endian) overwritten.
        Length64(prop::sample::Index, u64),
        Length32(prop::sample::Index, u32),
        Cut(prop::sample::Index),
        Remove(prop::sample::Index, usize),
        Insert(prop::sample::Index, Vec<u8>),
    }

    fn any_mutation() -> impl Strategy<Value = Mutation> {
        use prop::sample::Index;
        let lengths = prop_oneof![
            Just(0u64),
            Just(u64::MAX),
            Just(1 << 62),
            Just(1 << 40),
            Just(1 << 32),
            Just(u64::from(u32::MAX)),
            Just(1 << 28),
            (1u64 << 16)..(1 << 30),
            0u64..4096,
            any::<u64>(),
        ];
        prop_oneof![
            (any::<Index>(), any::<u8>()).prop_map(|(i, b)| Mutation::Byte(i, b)),
            (any::<Index>(), lengths).prop_map(|(i, n)| Mutation::Length64(i, n)),
            (
                any::<Index>(),
                prop_oneof![Just(u32::MAX), 0u32..4096, any::<u32>()]
            )
                .prop_map(|(i, n)| Mutation::Length32(i, n)),
            any::<Index>().prop_map(Mutation::Cut),
            (any::<Index>(), 1usize..64).prop_map(|(i, n)| Mutation::Remove(i, n)),
            (any::<Index>(), prop::collection::vec(any::<u8>(), 1..32))
                .prop_map(|(i, b)| Mutation::Insert(i, b)),
        ]
    }

    fn mutate(file: &[u8], mutations: &[Mutation]) -> Vec<u8> {
        let mut f = file.to_vec();
        for m in mutations {
            if f.is_empty() {
                break;
            }
            let put = |f: &mut Vec<u8>, i: &prop::sample::Index, bytes: &[u8]| {
                let at = i.index(f.len()).min(f.len().saturating_sub(bytes.len()));
                let n = bytes.len().min(f.len() - at);
                f[at..at + n].copy_from_slice(&bytes[..n]);
            };
            match m {
                Mutation::Byte(i, b) => put(&mut f, i, &[*b]),
                Mutation::Length64(i, n) => put(&mut f, i, &n.to_le_bytes()),
                Mutation::Length32(i, n) => put(&mut f, i, &n.to_le_bytes()),
                Mutation::Cut(i) => f.truncate(i.index(f.len())),
                Mutation::Remove(i, n) => {
                    let at = i.index(f.len());
                    f.drain(at..(at + n).min(f.len()));
                }
                Mutation::Insert(i, bytes) => {
                    let at = i.index(f.len());
                    f.splice(at..at, bytes.iter().copied());
                }
            }
        }
        f
    }

    /// Issue 34: arbitrary bytes, with or without the magic, never panic or abort the reader,
    /// and it holds no more memory than the bytes can stand for.
    #[test]
    fn arbitrary_bytes_read_or_fail_clearly_in_bounded_memory() {
        let bytes = prop::collection::vec(any::<u8>(), 0..600);
        let strategy = (any::<bool>(), bytes);
        tspose_testkit::seeded_runner(2000, 34)
            .run(&strategy, |(magic, bytes)| {
                let file = if magic {
                    [&MAGIC[..], &bytes].concat()
                } else {
                    bytes
                };
                check(&file)
            })
            .unwrap();
    }

    /// Issue 34: random mutations of small recordings (uncompressed, and in lz4 chunks) never
    /// panic or abort the reader, and it holds no more memory than the bytes can stand for.
    #[test]
    fn mutated_recordings_read_or_fail_clearly_in_bounded_memory() {
        let files = [testing::small(false), testing::small(true)];
        for f in &files {
            assert_eq!(
                read_acquisition_with(f, ReadLimits::default()).unwrap().len(),
                6 + 6 + 3
            );
        }
        let strategy = (0..files.len(), prop::collection::vec(any_mutation(), 1..4));
        tspose_testkit::seeded_runner(4000, 34)
            .run(&strategy, |(k, mutations)| check(&mutate(&files[k], &mutations)))
            .unwrap();
    }

    /// A recording cut anywhere (a SIGKILL, a full disk) reads up to its last whole record (its
    /// last whole chunk when compressed), never fails.
    #[test]
    fn a_recording_cut_anywhere_reads_up_to_its_last_whole_record() {
        for compress in [false, true] {
            let file = testing::small(compress);
            let whole = read_acquisition_with(&file, ReadLimits::default()).unwrap().len();
            let mut last = 0;
            for cut in 0..file.len() {
                let n = read_acquisition_with(&file[..cut], ReadLimits::default())
                    .unwrap_or_else(|e| panic!("cut at {cut} of {} (compress {compress}): {e}", file.len()))
                    .len();
                assert!(n >= last && n <= whole, "cut at {cut}: {n} messages after {last}");
                last = n;
            }
            assert_eq!(
                last, whole,
                "compress {compress}: the file before its summary has every message"
            );
        }
    }
}
