//! `shield-recording`: the file layer of the black-box recorder.
//!
//! The crate writes and reads [MCAP](https://mcap.dev/spec) files. It knows nothing about the
//! controller: a message is a channel (see [`ChannelSpec`]), two timestamps and a byte slice.
//!
//! * [`RecordingWriter`] appends messages to `{prefix}-{run_id}-{index:05}.mcap` files in one
//!   directory, rotates files by size or log-time span when the caller asks
//!   ([`RecordingWriter::rotation_due`] / [`RecordingWriter::rotate`]), keeps the `*.mcap` files
//!   of its prefix under a disk budget and deletes files past a retention age.
//! * [`RecordingSet`] opens one file or the files of one run in a directory and reads them back:
//!   all messages in write order, messages from a log time on, or the latest message on a
//!   topic at or before a log time, through the MCAP indexes.
//!
//! # Crash-tolerance design
//!
//! A recorder is killed (`kill -9`, a watchdog) or loses power; what matters is how much of the
//! recording survives and that the reader recovers it without help.
//!
//! * **Append-only, whole records.** Messages are collected in an in-memory *chunk* (MCAP's
//!   buffered chunk mode). Nothing of an open chunk is in the file, so the file on disk is at
//!   every moment a sequence of complete records plus, at worst, one record cut short by the
//!   crash. No record is ever rewritten in place.
//! * **A chunk is closed on size or age.** A chunk is compressed and written (then handed to the
//!   OS with a flush) once its uncompressed size reaches [`WriterConfig::chunk_bytes`], or when a
//!   message arrives whose log time is [`WriterConfig::chunk_max_ns`] or more after the chunk's
//!   first message. A kill therefore loses at most the open chunk: at most `chunk_max_ns` of log
//!   time (plus the messages of the cycle that would have closed it). Call
//!   [`RecordingWriter::flush`] to close the chunk at a point of your choosing (e.g. when the
//!   message stream pauses).
//! * **`fsync`.** A flush hands the bytes to the kernel, which survives a killed process but not
//!   a power loss. With [`WriterConfig::fsync`] every closed chunk is followed by `sync_data()`,
//!   a finished file by `sync_all()`, and a new file by a sync of the directory, so a power loss
//!   too loses at most the open chunk.
//! * **The summary is written at finish.** [`RecordingWriter::rotate`] and
//!   [`RecordingWriter::finish`] write MCAP's summary section (schemas, channels, statistics,
//!   chunk indexes with per-chunk message-index offsets, metadata indexes), a footer and the end
//!   magic. Dropping a writer without `finish` also finishes the file (best effort, errors
//!   ignored).
//! * **Recovering a file without footer.** The reader first looks for the footer and a summary
//!   whose CRC checks; such a file is *complete* and is read through its indexes only. Otherwise
//!   it walks the records from the start, reading only record headers (positioned reads, no
//!   decompression): every chunk record that lies entirely within the file is kept, with the
//!   message-index records that follow it; the walk stops at the first record that is cut short
//!   (or at zero bytes, which is what an unwritten tail looks like after a power loss). Channel
//!   definitions are recovered by decompressing the first chunk(s). Reading such a file yields
//!   every message of every complete chunk and then stops; the truncation is reported by
//!   [`RecordingFile::complete`], [`RecordingSet::truncated`] and [`Messages::truncated`], never
//!   by an error that hides the messages before it. A chunk of a truncated file that is complete
//!   in length but fails its CRC (garbage after a power loss) also ends that file's messages.
//!
//! Within a chunk, messages keep their write order; chunks are read in file order and files in
//! index order, so messages sharing one log time (all messages of one control cycle) come back
//! in the order they were written.
//!
//! # Time
//!
//! Log times are `u64` nanoseconds. Retention compares log times of different files and runs,
//! so they should share one clock (MCAP's convention is nanoseconds since the UNIX epoch).

mod crc;
mod error;
mod naming;
mod reader;
mod scan;
mod writer;

pub use error::RecordingError;
pub use reader::{Messages, RawMessage, RecordingFile, RecordingSet};
pub use writer::{RecordingWriter, WriterConfig, WriterStats};

/// Name of the metadata record written at the start of every file, with the keys
/// `run_id`, `index` and `prefix`.
pub const FILE_METADATA_NAME: &str = "shield.file";

/// Chunk compression of a recording.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Compression {
    /// Zstandard (MCAP's default): the best ratio; single-threaded here.
    #[default]
    Zstd,
    /// LZ4: faster, larger files.
    Lz4,
    /// No compression.
    None,
}

impl Compression {
    pub(crate) fn to_mcap(self) -> Option<mcap::Compression> {
        match self {
            Compression::Zstd => Some(mcap::Compression::Zstd),
            Compression::Lz4 => Some(mcap::Compression::Lz4),
            Compression::None => None,
        }
    }
}

/// One channel: topic, its schema and message encoding (written into every file, so each file
/// is self-contained).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct ChannelSpec {
    /// Topic name, e.g. `"/controller/command"`.
    pub topic: String,
    /// Schema name, e.g. `"shield::ThrustCommand"`; `""` means no schema (MCAP schema id 0).
    pub schema_name: String,
    /// Schema encoding, e.g. `"ros2msg"`; `""` when there is no schema.
    pub schema_encoding: String,
    /// Schema text (empty when there is no schema).
    pub schema: Vec<u8>,
    /// Message encoding, e.g. `"cdr"` or `"postcard"`.
    pub message_encoding: String,
}
