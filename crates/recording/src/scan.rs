//! Indexing one file: from its summary when it is complete, else by walking its records.
//!
//! Everything here uses positioned reads (`read_exact_at`), so opening and seeking read only
//! the bytes they need: the footer and summary of a complete file, the record headers of a
//! truncated one, and single chunks or message-index records afterwards.

use std::{
    collections::{BTreeMap, BTreeSet, HashMap},
    fs::File,
    os::unix::fs::FileExt,
    path::Path,
    sync::{
        Arc,
        atomic::{AtomicU64, Ordering},
    },
};

use mcap::records::{self, Record, op};

use crate::{ChannelSpec, RecordingError, crc::Crc32};

/// Opcode and length in front of every record.
const RECORD_PREFIX: u64 = 9;
/// Footer record (opcode, length, 20-byte body) plus end magic.
const FOOTER_TAIL: u64 = 9 + 20 + 8;
/// Largest uncompressed chunk accepted; a larger header value is damage, not data.
const MAX_UNCOMPRESSED_CHUNK: u64 = 1 << 32;

type Result<T> = std::result::Result<T, RecordingError>;

/// Diagnostic counters of a [`RecordingSet`](crate::RecordingSet).
#[derive(Debug, Default)]
pub(crate) struct Counters {
    /// Chunks read and decompressed.
    pub chunks_decompressed: AtomicU64,
    /// Message-index records read.
    pub message_indexes_read: AtomicU64,
}

/// Where the message-index records of a chunk are.
#[derive(Debug, Clone)]
pub(crate) enum MessageIndexes {
    /// Channel id -> file offset of that channel's message-index record. Empty: no messages.
    Offsets(BTreeMap<u16, u64>),
    /// Unknown (file written without indexes, or the indexes were cut off): decompress to look.
    Missing,
}

/// One chunk record of a file.
#[derive(Debug, Clone)]
pub(crate) struct ChunkInfo {
    /// File offset of the chunk record's opcode.
    pub offset: u64,
    /// Length of the whole record, opcode and length field included.
    pub length: u64,
    /// Log time of the chunk's earliest message.
    pub start: u64,
    /// Log time of the chunk's latest message.
    pub end: u64,
    /// Its message indexes.
    pub indexes: MessageIndexes,
}

impl ChunkInfo {
    /// False only when the chunk is known to hold no message.
    pub fn may_have_messages(&self) -> bool {
        match &self.indexes {
            MessageIndexes::Offsets(map) => !map.is_empty(),
            MessageIndexes::Missing => true,
        }
    }

    /// False only when the chunk is known to hold no message on any of `ids`.
    pub fn may_have_channel(&self, ids: &[u16]) -> bool {
        match &self.indexes {
            MessageIndexes::Offsets(map) => ids.iter().any(|id| map.contains_key(id)),
            MessageIndexes::Missing => true,
        }
    }
}

/// A channel of a file, with its topic shared by all messages read from it.
#[derive(Debug, Clone)]
pub(crate) struct ChannelEntry {
    pub topic: Arc<str>,
    pub spec: ChannelSpec,
}

/// What a reader needs to know about one file.
#[derive(Debug)]
pub(crate) struct FileIndex {
    /// File size when opened.
    pub size: u64,
    /// The file has a footer and a summary whose CRC checks.
    pub complete: bool,
    /// Why the file is not complete.
    pub truncation: Option<String>,
    /// Bytes of intact records from the start (the whole file when complete).
    pub valid_bytes: u64,
    /// Chunk records in file order.
    pub chunks: Vec<ChunkInfo>,
    /// Channels by id.
    pub channels: BTreeMap<u16, ChannelEntry>,
    /// Metadata records in file order.
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
    /// Earliest and latest message log time.
    pub time_range: Option<(u64, u64)>,
}

impl FileIndex {
    /// Channel ids whose topic is `topic`.
    pub fn ids_for_topic(&self, topic: &str) -> Vec<u16> {
        self.channels
            .iter()
            .filter(|(_, c)| &*c.topic == topic)
            .map(|(id, _)| *id)
            .collect()
    }

    /// Adds channel records found inside a chunk (truncated files only need this).
    pub fn learn_channels(&mut self, decoded: &Decoded) {
        learn_channels(&mut self.channels, decoded);
    }
}

fn learn_channels(channels: &mut BTreeMap<u16, ChannelEntry>, decoded: &Decoded) {
    if decoded.channels.is_empty() {
        return;
    }
    let schemas: HashMap<u16, (records::SchemaHeader, Vec<u8>)> = decoded
        .schemas
        .iter()
        .map(|(h, d)| (h.id, (h.clone(), d.clone())))
        .collect();
    for ch in &decoded.channels {
        channels
            .entry(ch.id)
            .or_insert_with(|| channel_entry(ch, &schemas));
    }
}

fn channel_entry(
    ch: &records::Channel,
    schemas: &HashMap<u16, (records::SchemaHeader, Vec<u8>)>,
) -> ChannelEntry {
    let (schema_name, schema_encoding, schema) = match schemas.get(&ch.schema_id) {
        Some((h, data)) if ch.schema_id != 0 => (h.name.clone(), h.encoding.clone(), data.clone()),
        _ => (String::new(), String::new(), Vec::new()),
    };
    ChannelEntry {
        topic: Arc::from(ch.topic.as_str()),
        spec: ChannelSpec {
            topic: ch.topic.clone(),
            schema_name,
            schema_encoding,
            schema,
            message_encoding: ch.message_encoding.clone(),
        },
    }
}

/// Reads `len` bytes at `offset`.
pub(crate) fn read_at(file: &File, path: &Path, offset: u64, len: u64) -> Result<Vec<u8>> {
    let len = usize::try_from(len)
        .map_err(|_| RecordingError::corrupt(path, offset, format!("record of {len} bytes")))?;
    let mut buf = vec![0u8; len];
    file.read_exact_at(&mut buf, offset)
        .map_err(|e| RecordingError::io(path, "read", e))?;
    Ok(buf)
}

fn le_u64(b: &[u8], at: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    u64::from_le_bytes(a)
}

fn le_u32(b: &[u8], at: usize) -> u32 {
    let mut a = [0u8; 4];
    a.copy_from_slice(&b[at..at + 4]);
    u32::from_le_bytes(a)
}

/// Opens `path` and indexes it. `recover_channels`: for a truncated file, decompress the first
/// chunk(s) to learn the channel definitions (not needed to learn the time range).
pub(crate) fn open_index(
    path: &Path,
    counters: &Counters,
    recover_channels: bool,
) -> Result<FileIndex> {
    let file = File::open(path).map_err(|e| RecordingError::io(path, "open", e))?;
    let size = file
        .metadata()
        .map_err(|e| RecordingError::io(path, "stat", e))?
        .len();
    let magic = mcap::MAGIC;
    let head = read_at(&file, path, 0, size.min(magic.len() as u64))?;
    if head[..] != magic[..head.len()] {
        return Err(RecordingError::corrupt(
            path,
            0,
            "not an MCAP file (bad magic)",
        ));
    }
    if head.len() < magic.len() {
        return Ok(FileIndex {
            size,
            complete: false,
            truncation: Some("file ends inside the start magic".into()),
            valid_bytes: 0,
            chunks: Vec::new(),
            channels: BTreeMap::new(),
            metadata: Vec::new(),
            time_range: None,
        });
    }
    match from_summary(&file, path, size)? {
        Ok(index) => Ok(index),
        Err(why) => walk(&file, path, size, &why, counters, recover_channels),
    }
}

/// Why a file's summary cannot index it: the file is then walked record by record (the
/// text starts the truncation report, [`FileIndex::truncation`]).
#[derive(Debug, thiserror::Error)]
pub(crate) enum SummaryUnusable {
    /// The file does not end in a footer record and the end magic.
    #[error("no footer")]
    NoFooter,
    /// The footer says the writer wrote no summary.
    #[error("footer without summary")]
    NoSummary,
    /// The footer's summary offset is before the data or after the footer.
    #[error("footer points outside the file")]
    FooterOutside,
    /// The summary's bytes do not match the footer's CRC.
    #[error("summary CRC mismatch")]
    CrcMismatch,
    /// A summary record's header or body runs past the summary's end.
    #[error("summary record cut short")]
    RecordCutShort,
    /// A summary record does not parse.
    #[error("unreadable summary record: {0}")]
    UnreadableRecord(#[source] mcap::McapError),
    /// A metadata index names bytes outside the data section.
    #[error("metadata index points outside the data section: {0:?}")]
    MetadataOutside(records::MetadataIndex),
    /// A metadata index names a record that is not a metadata record (its opcode).
    #[error("metadata index points at opcode {0:#04x}")]
    NotMetadata(u8),
    /// The metadata record a metadata index names does not parse.
    #[error("unreadable metadata record: {0}")]
    UnreadableMetadata(#[source] mcap::McapError),
    /// A chunk index names bytes outside the data section (the chunk's offset).
    #[error("chunk index points outside the data section (offset {0})")]
    ChunkOutside(u64),
}

/// The records of a summary that indexing uses.
#[derive(Default)]
struct SummaryRecords {
    schemas: HashMap<u16, (records::SchemaHeader, Vec<u8>)>,
    channels: Vec<records::Channel>,
    stats: Option<records::Statistics>,
    chunk_indexes: Vec<records::ChunkIndex>,
    metadata_indexes: Vec<records::MetadataIndex>,
}

/// Indexes a complete file from its summary. `Ok(Err(why))`: the file is not complete.
fn from_summary(
    file: &File,
    path: &Path,
    size: u64,
) -> Result<std::result::Result<FileIndex, SummaryUnusable>> {
    let (summary, summary_start) = match read_summary(file, path, size)? {
        Ok(s) => s,
        Err(why) => return Ok(Err(why)),
    };
    let mut records = match parse_summary(&summary) {
        Ok(r) => r,
        Err(why) => return Ok(Err(why)),
    };
    let mut channels = BTreeMap::new();
    for c in &records.channels {
        channels.insert(c.id, channel_entry(c, &records.schemas));
    }
    let metadata = match read_metadata(file, path, &mut records.metadata_indexes, summary_start)? {
        Ok(m) => m,
        Err(why) => return Ok(Err(why)),
    };
    let stats = records.stats;
    let chunks = match chunk_infos(records.chunk_indexes, stats.as_ref(), summary_start) {
        Ok(c) => c,
        Err(why) => return Ok(Err(why)),
    };
    let time_range = match &stats {
        Some(s) if s.message_count > 0 => Some((s.message_start_time, s.message_end_time)),
        Some(_) => None,
        None => chunks_time_range(&chunks),
    };
    Ok(Ok(FileIndex {
        size,
        complete: true,
        truncation: None,
        valid_bytes: size,
        chunks,
        channels,
        metadata,
        time_range,
    }))
}

/// The summary section's bytes and its file offset, checked against the footer's CRC.
fn read_summary(
    file: &File,
    path: &Path,
    size: u64,
) -> Result<std::result::Result<(Vec<u8>, u64), SummaryUnusable>> {
    if size < mcap::MAGIC.len() as u64 + FOOTER_TAIL {
        return Ok(Err(SummaryUnusable::NoFooter));
    }
    let footer_pos = size - FOOTER_TAIL;
    let tail = read_at(file, path, footer_pos, FOOTER_TAIL)?;
    if tail[29..] != *mcap::MAGIC || tail[0] != op::FOOTER || le_u64(&tail, 1) != 20 {
        return Ok(Err(SummaryUnusable::NoFooter));
    }
    let summary_start = le_u64(&tail, 9);
    let summary_crc = le_u32(&tail, 25);
    if summary_start == 0 {
        return Ok(Err(SummaryUnusable::NoSummary));
    }
    if summary_start < mcap::MAGIC.len() as u64 || summary_start > footer_pos {
        return Ok(Err(SummaryUnusable::FooterOutside));
    }
    let summary = read_at(file, path, summary_start, footer_pos - summary_start)?;
    if summary_crc != 0 {
        let mut crc = Crc32::new();
        crc.update(&summary);
        crc.update(&tail[..25]);
        if crc.finish() != summary_crc {
            return Ok(Err(SummaryUnusable::CrcMismatch));
        }
    }
    Ok(Ok((summary, summary_start)))
}

/// The schema, channel, statistics and index records of a summary section.
fn parse_summary(summary: &[u8]) -> std::result::Result<SummaryRecords, SummaryUnusable> {
    let mut records = SummaryRecords::default();
    let mut pos = 0usize;
    while pos < summary.len() {
        if summary.len() - pos < RECORD_PREFIX as usize {
            return Err(SummaryUnusable::RecordCutShort);
        }
        let opcode = summary[pos];
        let len = le_u64(summary, pos + 1);
        let body_start = pos + RECORD_PREFIX as usize;
        let Some(end) = usize::try_from(len)
            .ok()
            .and_then(|l| body_start.checked_add(l))
            .filter(|&e| e <= summary.len())
        else {
            return Err(SummaryUnusable::RecordCutShort);
        };
        let body = &summary[body_start..end];
        let parsed = match opcode {
            op::SCHEMA | op::CHANNEL | op::STATISTICS | op::CHUNK_INDEX | op::METADATA_INDEX => {
                Some(mcap::parse_record(opcode, body).map_err(SummaryUnusable::UnreadableRecord)?)
            }
            _ => None,
        };
        match parsed {
            Some(Record::Schema { header, data }) => {
                records
                    .schemas
                    .insert(header.id, (header, data.into_owned()));
            }
            Some(Record::Channel(c)) => records.channels.push(c),
            Some(Record::Statistics(s)) => records.stats = Some(s),
            Some(Record::ChunkIndex(c)) => records.chunk_indexes.push(c),
            Some(Record::MetadataIndex(m)) => records.metadata_indexes.push(m),
            _ => {}
        }
        pos = end;
    }
    Ok(records)
}

/// The metadata records the summary's metadata indexes name, in file order.
#[allow(clippy::type_complexity)] // the public shape of `FileIndex::metadata`
fn read_metadata(
    file: &File,
    path: &Path,
    indexes: &mut [records::MetadataIndex],
    summary_start: u64,
) -> Result<std::result::Result<Vec<(String, BTreeMap<String, String>)>, SummaryUnusable>> {
    indexes.sort_by_key(|m| m.offset);
    let mut metadata = Vec::with_capacity(indexes.len());
    for m in indexes.iter() {
        if m.length <= RECORD_PREFIX
            || m.offset
                .checked_add(m.length)
                .is_none_or(|e| e > summary_start)
        {
            return Ok(Err(SummaryUnusable::MetadataOutside(m.clone())));
        }
        let rec = read_at(file, path, m.offset, m.length)?;
        if rec[0] != op::METADATA {
            return Ok(Err(SummaryUnusable::NotMetadata(rec[0])));
        }
        match mcap::parse_record(op::METADATA, &rec[RECORD_PREFIX as usize..]) {
            Ok(Record::Metadata(md)) => metadata.push((md.name, md.metadata)),
            Ok(_) => {}
            Err(e) => return Ok(Err(SummaryUnusable::UnreadableMetadata(e))),
        }
    }
    Ok(Ok(metadata))
}

/// The chunks the summary's chunk indexes name, in file order; their message indexes are
/// known when the file has any (or no message at all).
fn chunk_infos(
    mut chunk_indexes: Vec<records::ChunkIndex>,
    stats: Option<&records::Statistics>,
    summary_start: u64,
) -> std::result::Result<Vec<ChunkInfo>, SummaryUnusable> {
    chunk_indexes.sort_by_key(|c| c.chunk_start_offset);
    let message_count = stats.map(|s| s.message_count);
    let indexed = message_count == Some(0)
        || chunk_indexes
            .iter()
            .any(|c| !c.message_index_offsets.is_empty());
    let mut chunks = Vec::with_capacity(chunk_indexes.len());
    for c in chunk_indexes {
        if c.chunk_length <= RECORD_PREFIX
            || c.chunk_start_offset
                .checked_add(c.chunk_length)
                .is_none_or(|e| e > summary_start)
        {
            return Err(SummaryUnusable::ChunkOutside(c.chunk_start_offset));
        }
        chunks.push(ChunkInfo {
            offset: c.chunk_start_offset,
            length: c.chunk_length,
            start: c.message_start_time,
            end: c.message_end_time,
            indexes: if indexed {
                MessageIndexes::Offsets(c.message_index_offsets)
            } else {
                MessageIndexes::Missing
            },
        });
    }
    Ok(chunks)
}

fn chunks_time_range(chunks: &[ChunkInfo]) -> Option<(u64, u64)> {
    chunks
        .iter()
        .filter(|c| c.may_have_messages())
        .fold(None, |acc, c| match acc {
            None => Some((c.start, c.end)),
            Some((s, e)) => Some((s.min(c.start), e.max(c.end))),
        })
}

/// Parses the fixed part of a chunk record body; `None` when it is not a sane chunk header.
fn chunk_header_times(body_head: &[u8], body_len: u64) -> Option<(u64, u64)> {
    if body_head.len() < 36 {
        return None;
    }
    let start = le_u64(body_head, 0);
    let end = le_u64(body_head, 8);
    let uncompressed = le_u64(body_head, 16);
    let name_len = le_u32(body_head, 28) as usize;
    if name_len > 16 || body_head.len() < 36 + name_len + 8 {
        return None;
    }
    let name = &body_head[32..32 + name_len];
    if !matches!(name, b"" | b"zstd" | b"lz4") {
        return None;
    }
    let compressed = le_u64(body_head, 32 + name_len);
    let header_len = (32 + name_len + 8) as u64;
    if compressed > body_len - header_len || uncompressed > MAX_UNCOMPRESSED_CHUNK || start > end {
        return None;
    }
    Some((start, end))
}

/// Indexes a file without a usable footer by walking its records from the start.
fn walk(
    file: &File,
    path: &Path,
    size: u64,
    no_footer: &SummaryUnusable,
    counters: &Counters,
    recover_channels: bool,
) -> Result<FileIndex> {
    let mut pos = mcap::MAGIC.len() as u64;
    let mut valid_bytes = pos;
    let mut chunks: Vec<ChunkInfo> = Vec::new();
    let mut metadata = Vec::new();
    // The chunk whose message-index records are being collected.
    let mut group: Option<BTreeMap<u16, u64>> = None;
    let stop = loop {
        if pos == size {
            break format!("{no_footer}: file ends after byte {pos} without footer");
        }
        if size - pos < RECORD_PREFIX {
            break format!("{no_footer}: record header cut short at byte {pos}");
        }
        let head = read_at(file, path, pos, RECORD_PREFIX)?;
        let opcode = head[0];
        let len = le_u64(&head, 1);
        if opcode == 0 {
            break format!("{no_footer}: zero bytes (unwritten tail) at byte {pos}");
        }
        let Some(end) = (pos + RECORD_PREFIX)
            .checked_add(len)
            .filter(|&e| e <= size)
        else {
            break format!("{no_footer}: record (opcode {opcode:#04x}) at byte {pos} cut short");
        };
        if opcode != op::MESSAGE_INDEX
            && let (Some(map), Some(last)) = (group.take(), chunks.last_mut())
        {
            last.indexes = MessageIndexes::Offsets(map);
        }
        match opcode {
            op::CHUNK => {
                let head = read_at(file, path, pos + RECORD_PREFIX, len.min(64))?;
                let Some((start, end_time)) = chunk_header_times(&head, len) else {
                    break format!("{no_footer}: unreadable chunk header at byte {pos}");
                };
                chunks.push(ChunkInfo {
                    offset: pos,
                    length: end - pos,
                    start,
                    end: end_time,
                    indexes: MessageIndexes::Missing,
                });
                group = Some(BTreeMap::new());
            }
            op::MESSAGE_INDEX => {
                if let Some(map) = group.as_mut()
                    && len >= 2
                {
                    let id = read_at(file, path, pos + RECORD_PREFIX, 2)?;
                    map.insert(u16::from_le_bytes([id[0], id[1]]), pos);
                }
            }
            op::METADATA => {
                let body = read_at(file, path, pos + RECORD_PREFIX, len)?;
                match mcap::parse_record(op::METADATA, &body) {
                    Ok(Record::Metadata(md)) => metadata.push((md.name, md.metadata)),
                    _ => break format!("{no_footer}: unreadable metadata record at byte {pos}"),
                }
            }
            op::DATA_END | op::FOOTER => {
                valid_bytes = end;
                break format!("{no_footer}: data section intact, summary unusable");
            }
            _ => {}
        }
        pos = end;
        valid_bytes = end;
    };
    // A chunk whose index group was not followed by another record keeps `Missing`: the crash
    // may have come between two of its message-index records.

    let mut index = FileIndex {
        size,
        complete: false,
        truncation: Some(stop),
        valid_bytes,
        chunks,
        channels: BTreeMap::new(),
        metadata,
        time_range: None,
    };
    if recover_channels {
        recover_channel_records(file, path, counters, &mut index);
    }
    index.time_range = chunks_time_range(&index.chunks);
    Ok(index)
}

/// Decompresses the first chunk(s) of a truncated file until every channel that the message
/// indexes mention is defined. A chunk that cannot be decoded ends the usable part of the file.
fn recover_channel_records(file: &File, path: &Path, counters: &Counters, index: &mut FileIndex) {
    let needed: BTreeSet<u16> = index
        .chunks
        .iter()
        .filter_map(|c| match &c.indexes {
            MessageIndexes::Offsets(map) => Some(map.keys().copied()),
            MessageIndexes::Missing => None,
        })
        .flatten()
        .collect();
    let mut i = 0;
    while i < index.chunks.len() {
        if i > 0 && needed.iter().all(|id| index.channels.contains_key(id)) {
            break;
        }
        match decode_chunk(file, path, &index.chunks[i], counters) {
            Ok(decoded) => {
                index.learn_channels(&decoded);
                if decoded.messages.is_empty() {
                    index.chunks[i].indexes = MessageIndexes::Offsets(BTreeMap::new());
                }
            }
            Err(e) => {
                index.valid_bytes = index.chunks[i].offset;
                index.truncation = Some(format!(
                    "chunk at byte {} unreadable: {e}",
                    index.chunks[i].offset
                ));
                index.chunks.truncate(i);
                break;
            }
        }
        i += 1;
    }
}

/// Records of one decompressed chunk.
#[derive(Debug, Default)]
pub(crate) struct Decoded {
    pub messages: Vec<(records::MessageHeader, Vec<u8>)>,
    pub channels: Vec<records::Channel>,
    pub schemas: Vec<(records::SchemaHeader, Vec<u8>)>,
}

/// Reads, checks (CRC) and decompresses one chunk.
pub(crate) fn decode_chunk(
    file: &File,
    path: &Path,
    chunk: &ChunkInfo,
    counters: &Counters,
) -> Result<Decoded> {
    let bad = |reason: String| RecordingError::corrupt(path, chunk.offset, reason);
    let record = read_at(file, path, chunk.offset, chunk.length)?;
    counters.chunks_decompressed.fetch_add(1, Ordering::Relaxed);
    if record.first() != Some(&op::CHUNK) {
        return Err(bad("index does not point at a chunk record".into()));
    }
    let parsed = mcap::parse_record(op::CHUNK, &record[RECORD_PREFIX as usize..])
        .map_err(|e| bad(format!("chunk header: {e}")))?;
    let Record::Chunk { header, data } = parsed else {
        return Err(bad("not a chunk".into()));
    };
    if header.uncompressed_size > MAX_UNCOMPRESSED_CHUNK {
        return Err(bad(format!(
            "implausible uncompressed size {}",
            header.uncompressed_size
        )));
    }
    let mut decoded = Decoded::default();
    let reader =
        mcap::read::ChunkReader::new(header, data.as_ref()).map_err(|e| bad(e.to_string()))?;
    for rec in reader {
        match rec.map_err(|e| bad(e.to_string()))? {
            Record::Message { header, data } => decoded.messages.push((header, data.into_owned())),
            Record::Channel(c) => decoded.channels.push(c),
            Record::Schema { header, data } => decoded.schemas.push((header, data.into_owned())),
            _ => {}
        }
    }
    Ok(decoded)
}

/// Reads the message-index record at `offset`.
pub(crate) fn read_message_index(
    file: &File,
    path: &Path,
    size: u64,
    offset: u64,
    counters: &Counters,
) -> Result<records::MessageIndex> {
    let bad = |reason: String| RecordingError::corrupt(path, offset, reason);
    if offset.checked_add(RECORD_PREFIX).is_none_or(|e| e > size) {
        return Err(bad("message index outside the file".into()));
    }
    let head = read_at(file, path, offset, RECORD_PREFIX)?;
    let len = le_u64(&head, 1);
    if head[0] != op::MESSAGE_INDEX
        || (offset + RECORD_PREFIX)
            .checked_add(len)
            .is_none_or(|e| e > size)
    {
        return Err(bad("index does not point at a message-index record".into()));
    }
    let body = read_at(file, path, offset + RECORD_PREFIX, len)?;
    counters
        .message_indexes_read
        .fetch_add(1, Ordering::Relaxed);
    match mcap::parse_record(op::MESSAGE_INDEX, &body) {
        Ok(Record::MessageIndex(mi)) => Ok(mi),
        Ok(_) => Err(bad("not a message index".into())),
        Err(e) => Err(bad(format!("message index: {e}"))),
    }
}

/// Log time of the newest message in `path` (without decompressing anything).
pub(crate) fn end_time(path: &Path) -> Result<Option<u64>> {
    Ok(open_index(path, &Counters::default(), false)?
        .time_range
        .map(|(_, end)| end))
}
