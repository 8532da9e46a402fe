//! Writing recordings: [`RecordingWriter`].

use std::{
    collections::{BTreeMap, HashMap},
    fs::{File, OpenOptions},
    io::{self, BufWriter, Seek, SeekFrom, Write},
    path::{Path, PathBuf},
    sync::{
        Arc,
        atomic::{AtomicU64, Ordering},
    },
    time::SystemTime,
};

use mcap::records::{MessageHeader, Metadata};

use crate::{
    ChannelSpec, Compression, FILE_METADATA_NAME, RecordingError,
    naming::{check_prefix, check_run_id, file_name, parse_file_name},
    scan,
};

type Result<T> = std::result::Result<T, RecordingError>;

/// Bytes of a message record in a chunk besides its data: opcode, length, channel id,
/// sequence, log time, publish time.
const MESSAGE_RECORD_OVERHEAD: u64 = 9 + 2 + 4 + 8 + 8;

/// Where and how a [`RecordingWriter`] writes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WriterConfig {
    /// Directory of the files; created if missing.
    pub dir: PathBuf,
    /// File names are `{prefix}-{run_id}-{index:05}.mcap`, index from 0. ASCII letters,
    /// digits, `_` and `.`; no `-` (so names split unambiguously).
    pub file_prefix: String,
    /// Chunk compression.
    pub compression: Compression,
    /// Target uncompressed chunk size: a chunk is closed once it holds this many bytes.
    pub chunk_bytes: u64,
    /// A chunk is closed (and written to the file) when a message arrives whose log time is
    /// this much or more after the chunk's first message: bounds what a kill loses.
    pub chunk_max_ns: u64,
    /// [`RecordingWriter::rotation_due`] once the file (bytes on disk plus an estimate of the
    /// open chunk's compressed size) reaches this size.
    pub max_file_bytes: u64,
    /// [`RecordingWriter::rotation_due`] once the log-time span of the file reaches this.
    pub max_file_ns: u64,
    /// Total bytes of the `*.mcap` files with this prefix in `dir` (any run). Checked when a
    /// file is started (at create and at each rotation): the oldest files (by modification
    /// time, then run id and index) are deleted until the total fits; never the file being
    /// written. Between checks the total can grow by up to one file (`max_file_bytes`).
    pub disk_budget_bytes: u64,
    /// Delete files whose newest message is older than this, measured from the writer's newest
    /// message, at each rotation. At create (no message yet) the newest message among the
    /// existing files of this prefix is the reference. Files with no readable message are left
    /// to the budget.
    pub retention_ns: Option<u64>,
    /// `sync_data()` after each closed chunk, `sync_all()` after a finished file, and sync
    /// the directory after a new file: survive a power loss, not only a killed process.
    pub fsync: bool,
}

impl WriterConfig {
    /// A configuration with working defaults: zstd, 1 MiB / 1 s chunks, 256 MiB / 10 min files,
    /// 8 GiB budget, no retention limit, no fsync.
    pub fn new(dir: impl Into<PathBuf>, file_prefix: impl Into<String>) -> Self {
        WriterConfig {
            dir: dir.into(),
            file_prefix: file_prefix.into(),
            compression: Compression::Zstd,
            chunk_bytes: 1 << 20,
            chunk_max_ns: 1_000_000_000,
            max_file_bytes: 256 << 20,
            max_file_ns: 600_000_000_000,
            disk_budget_bytes: 8 << 30,
            retention_ns: None,
            fsync: false,
        }
    }

    fn check(&self) -> Option<String> {
        if let Some(why) = check_prefix(&self.file_prefix) {
            return Some(why);
        }
        for (name, value) in [
            ("chunk_bytes", self.chunk_bytes),
            ("chunk_max_ns", self.chunk_max_ns),
            ("max_file_bytes", self.max_file_bytes),
            ("max_file_ns", self.max_file_ns),
        ] {
            if value == 0 {
                return Some(format!("{name} must be > 0"));
            }
        }
        None
    }
}

/// Counters of a [`RecordingWriter`].
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct WriterStats {
    /// Files started (the current one included).
    pub files_started: u64,
    /// Files deleted by the disk budget or retention.
    pub files_deleted: u64,
    /// Bytes of the deleted files.
    pub bytes_deleted: u64,
    /// Deletions that failed (logged; the file stays and is tried again next time).
    pub deletion_errors: u64,
    /// Messages written.
    pub messages: u64,
    /// Bytes written: finished files plus the current file's bytes on disk.
    pub bytes_written: u64,
    /// The file being written (after `finish`: the last file written).
    pub current_file: PathBuf,
}

/// Counts the bytes handed to the file so the writer knows its size without a syscall.
struct FileSink {
    inner: BufWriter<File>,
    pos: u64,
    len: Arc<AtomicU64>,
}

impl Write for FileSink {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.pos += n as u64;
        self.len.fetch_max(self.pos, Ordering::Relaxed);
        Ok(n)
    }

    fn flush(&mut self) -> io::Result<()> {
        self.inner.flush()
    }
}

impl Seek for FileSink {
    fn seek(&mut self, to: SeekFrom) -> io::Result<u64> {
        self.pos = self.inner.seek(to)?;
        Ok(self.pos)
    }

    fn stream_position(&mut self) -> io::Result<u64> {
        Ok(self.pos)
    }
}

/// The file being written.
struct OpenFile {
    path: PathBuf,
    mcap: mcap::Writer<FileSink>,
    /// Second handle on the file, for `sync_data`.
    sync: File,
    /// Bytes handed to the file.
    disk_len: Arc<AtomicU64>,
    channel_ids: Vec<u16>,
    first_log: Option<u64>,
    last_log: Option<u64>,
    /// Log time of the open chunk's first message.
    chunk_first_log: Option<u64>,
    /// Uncompressed bytes in the open chunk (estimate).
    chunk_bytes: u64,
    /// Uncompressed and on-disk bytes of the chunks closed so far: the compression ratio.
    closed_uncompressed: u64,
    closed_disk: u64,
}

impl std::fmt::Debug for OpenFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OpenFile")
            .field("path", &self.path)
            .field("disk_len", &self.disk_len.load(Ordering::Relaxed))
            .field("first_log", &self.first_log)
            .field("last_log", &self.last_log)
            .field("chunk_bytes", &self.chunk_bytes)
            .finish_non_exhaustive()
    }
}

impl OpenFile {
    fn disk_len(&self) -> u64 {
        self.disk_len.load(Ordering::Relaxed)
    }

    /// Compressed size estimate of the open chunk, from the ratio of the closed ones.
    fn open_chunk_estimate(&self) -> u64 {
        if self.closed_uncompressed == 0 {
            return self.chunk_bytes;
        }
        (u128::from(self.chunk_bytes) * u128::from(self.closed_disk)
            / u128::from(self.closed_uncompressed)) as u64
    }
}

/// Writes a recording run as a series of MCAP files. See the crate docs for the crash-tolerance
/// design.
///
/// One writer per prefix and directory: the budget and retention treat every file of the
/// prefix except the writer's own current file as closed.
///
/// `write` does no I/O except when it closes a chunk (compress, write, flush, optional
/// `sync_data`); run the writer on a thread of its own, not in the control cycle.
///
/// Dropping the writer without [`RecordingWriter::finish`] finishes the current file too, but
/// ignores errors.
#[derive(Debug)]
pub struct RecordingWriter {
    cfg: WriterConfig,
    channels: Vec<ChannelSpec>,
    metadata: Vec<(String, BTreeMap<String, String>)>,
    run_id: String,
    index: u32,
    file: Option<OpenFile>,
    last_path: PathBuf,
    /// Next sequence number per channel (continues across files).
    sequences: Vec<u32>,
    newest_log: Option<u64>,
    /// Newest message of files already looked at (retention), by path.
    end_times: HashMap<PathBuf, Option<u64>>,
    closed_bytes: u64,
    stats: WriterStats,
}

impl RecordingWriter {
    /// Starts file 0 of run `run_id` and applies the disk budget (files of earlier runs in the
    /// same directory count against it) and retention.
    ///
    /// `metadata` (name -> key/value map) is written as MCAP Metadata records at the start of
    /// every file, after a `shield.file` record with the keys `run_id`, `index` and `prefix`,
    /// so each file is self-contained. Refuses to overwrite an existing file.
    pub fn create(
        cfg: WriterConfig,
        channels: &[ChannelSpec],
        metadata: &[(String, BTreeMap<String, String>)],
        run_id: &str,
    ) -> Result<Self> {
        if let Some(reason) = cfg.check().or_else(|| check_run_id(run_id)) {
            return Err(RecordingError::Config {
                path: cfg.dir.clone(),
                reason,
            });
        }
        if channels.len() > usize::from(u16::MAX) {
            return Err(RecordingError::Config {
                path: cfg.dir.clone(),
                reason: format!("{} channels; at most 65535", channels.len()),
            });
        }
        std::fs::create_dir_all(&cfg.dir)
            .map_err(|e| RecordingError::io(&cfg.dir, "create directory", e))?;
        let mut writer = RecordingWriter {
            last_path: cfg.dir.join(file_name(&cfg.file_prefix, run_id, 0)),
            cfg,
            channels: channels.to_vec(),
            metadata: metadata.to_vec(),
            run_id: run_id.to_owned(),
            index: 0,
            file: None,
            sequences: vec![0; channels.len()],
            newest_log: None,
            end_times: HashMap::new(),
            closed_bytes: 0,
            stats: WriterStats::default(),
        };
        writer.start_file()?;
        writer.housekeeping()?;
        Ok(writer)
    }

    /// Appends one message; `channel` indexes the `channels` given to `create`. Never rotates,
    /// but closes the chunk (writing it to the file) when `chunk_bytes` or `chunk_max_ns` says
    /// so. Sequence numbers are assigned per channel.
    pub fn write(
        &mut self,
        channel: usize,
        log_time_ns: u64,
        publish_time_ns: u64,
        data: &[u8],
    ) -> Result<()> {
        let count = self.channels.len();
        let Some(file) = self.file.as_mut() else {
            return Err(RecordingError::NoOpenFile {
                path: self.last_path.clone(),
            });
        };
        let Some(&channel_id) = file.channel_ids.get(channel) else {
            return Err(RecordingError::UnknownChannel {
                path: file.path.clone(),
                channel,
                count,
            });
        };
        if file
            .chunk_first_log
            .is_some_and(|first| log_time_ns.saturating_sub(first) >= self.cfg.chunk_max_ns)
        {
            close_chunk(file, self.cfg.fsync)?;
        }
        let sequence = self.sequences[channel];
        let header = MessageHeader {
            channel_id,
            sequence,
            log_time: log_time_ns,
            publish_time: publish_time_ns,
        };
        file.mcap
            .write_to_known_channel(&header, data)
            .map_err(|e| RecordingError::mcap(&file.path, "write message", e))?;
        self.sequences[channel] = sequence.wrapping_add(1);
        self.stats.messages += 1;
        self.newest_log = self.newest_log.max(Some(log_time_ns));
        file.first_log.get_or_insert(log_time_ns);
        file.last_log = file.last_log.max(Some(log_time_ns));
        file.chunk_first_log.get_or_insert(log_time_ns);
        file.chunk_bytes += MESSAGE_RECORD_OVERHEAD + data.len() as u64;
        if file.chunk_bytes >= self.cfg.chunk_bytes {
            close_chunk(file, self.cfg.fsync)?;
        }
        Ok(())
    }

    /// Closes the open chunk now, writing it to the file (and syncing it with `fsync`). Useful
    /// when the message stream pauses, since age alone closes a chunk only when the next
    /// message arrives.
    pub fn flush(&mut self) -> Result<()> {
        let fsync = self.cfg.fsync;
        close_chunk(self.open_file()?, fsync)
    }

    /// True when the current file has reached `max_file_bytes` (bytes on disk plus the open
    /// chunk's estimated compressed size) or spans `max_file_ns` of log time.
    pub fn rotation_due(&self) -> bool {
        let Some(file) = &self.file else {
            return false;
        };
        let bytes = file.disk_len() + file.open_chunk_estimate();
        let span = match (file.first_log, file.last_log) {
            (Some(first), Some(last)) => last.saturating_sub(first),
            _ => 0,
        };
        bytes >= self.cfg.max_file_bytes || span >= self.cfg.max_file_ns
    }

    /// Finishes the current file (summary, indexes, footer) and starts the next one, then
    /// applies retention and the disk budget. The caller chooses the moment (typically it
    /// writes a state snapshot first thing into the new file).
    ///
    /// If finishing or starting fails the writer has no open file and later writes fail with
    /// [`RecordingError::NoOpenFile`]. An error listing the directory for housekeeping comes
    /// after the new file was started: the writer goes on writing it. A failed deletion is
    /// only logged and counted ([`WriterStats::deletion_errors`]).
    pub fn rotate(&mut self) -> Result<()> {
        self.finish_file()?;
        self.index += 1;
        self.start_file()?;
        self.housekeeping()
    }

    /// Adds a metadata record to the current file (e.g. an end-of-recording record). It closes
    /// the open chunk first, and the record is on disk when this returns.
    pub fn write_metadata(&mut self, name: &str, map: &BTreeMap<String, String>) -> Result<()> {
        let fsync = self.cfg.fsync;
        let file = self.open_file()?;
        close_chunk(file, fsync)?;
        let record = Metadata {
            name: name.to_owned(),
            metadata: map.clone(),
        };
        file.mcap
            .write_metadata(&record)
            .map_err(|e| RecordingError::mcap(&file.path, "write metadata", e))?;
        // No chunk is open now, so this only pushes the record to the file.
        close_chunk(file, fsync)
    }

    /// Counters, and the file being written.
    pub fn stats(&self) -> WriterStats {
        let mut stats = self.stats.clone();
        stats.bytes_written = self.closed_bytes + self.file.as_ref().map_or(0, OpenFile::disk_len);
        stats.current_file = self.last_path.clone();
        stats
    }

    /// Finishes the current file properly and returns the final counters.
    pub fn finish(mut self) -> Result<WriterStats> {
        self.finish_file()?;
        Ok(self.stats())
    }

    fn open_file(&mut self) -> Result<&mut OpenFile> {
        match self.file.as_mut() {
            Some(f) => Ok(f),
            None => Err(RecordingError::NoOpenFile {
                path: self.last_path.clone(),
            }),
        }
    }

    fn start_file(&mut self) -> Result<()> {
        let cfg = &self.cfg;
        let path = cfg
            .dir
            .join(file_name(&cfg.file_prefix, &self.run_id, self.index));
        self.last_path = path.clone();
        let handle = OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&path)
            .map_err(|e| RecordingError::io(&path, "create", e))?;
        let sync = handle
            .try_clone()
            .map_err(|e| RecordingError::io(&path, "duplicate handle", e))?;
        let disk_len = Arc::new(AtomicU64::new(0));
        let sink = FileSink {
            inner: BufWriter::with_capacity(64 * 1024, handle),
            pos: 0,
            len: disk_len.clone(),
        };
        let options = mcap::WriteOptions::new()
            .compression(cfg.compression.to_mcap())
            .profile("")
            .library(format!(
                "shield-recording/{} {}",
                env!("CARGO_PKG_VERSION"),
                mcap::LIBRARY_IDENTIFIER
            ))
            // Chunks are closed by this writer (size or age), never by the library.
            .chunk_size(None)
            // Buffered chunks: an open chunk lives in memory, the file only gets whole records.
            .disable_seeking(true)
            // No zstd worker threads next to the control loop.
            .compression_threads(0)
            .compression_level(1);
        let mcap_err = |e| RecordingError::mcap(&path, "start file", e);
        let mut mcap = mcap::Writer::with_options(sink, options).map_err(mcap_err)?;

        let mut file_record = BTreeMap::new();
        file_record.insert("run_id".to_owned(), self.run_id.clone());
        file_record.insert("index".to_owned(), self.index.to_string());
        file_record.insert("prefix".to_owned(), cfg.file_prefix.clone());
        let records = std::iter::once((FILE_METADATA_NAME.to_owned(), file_record))
            .chain(self.metadata.iter().cloned());
        for (name, metadata) in records {
            mcap.write_metadata(&Metadata { name, metadata })
                .map_err(mcap_err)?;
        }
        // Header and metadata reach the file now; the channel records that follow go into
        // the first chunk, together with the first messages.
        mcap.flush().map_err(mcap_err)?;
        let mut channel_ids = Vec::with_capacity(self.channels.len());
        let mut chunk_bytes = 0;
        for spec in &self.channels {
            let schema_id = if spec.schema_name.is_empty() {
                0
            } else {
                mcap.add_schema(&spec.schema_name, &spec.schema_encoding, &spec.schema)
                    .map_err(mcap_err)?
            };
            let id = mcap
                .add_channel(
                    schema_id,
                    &spec.topic,
                    &spec.message_encoding,
                    &BTreeMap::new(),
                )
                .map_err(mcap_err)?;
            channel_ids.push(id);
            chunk_bytes += (64 + spec.topic.len() + spec.schema.len()) as u64;
        }
        if cfg.fsync {
            sync.sync_all()
                .map_err(|e| RecordingError::io(&path, "sync", e))?;
            sync_dir(&cfg.dir)?;
        }
        self.file = Some(OpenFile {
            path,
            mcap,
            sync,
            disk_len,
            channel_ids,
            first_log: None,
            last_log: None,
            chunk_first_log: None,
            chunk_bytes,
            closed_uncompressed: 0,
            closed_disk: 0,
        });
        self.stats.files_started += 1;
        Ok(())
    }

    fn finish_file(&mut self) -> Result<()> {
        let Some(mut file) = self.file.take() else {
            return Err(RecordingError::NoOpenFile {
                path: self.last_path.clone(),
            });
        };
        file.mcap
            .finish()
            .map_err(|e| RecordingError::mcap(&file.path, "finish file", e))?;
        if self.cfg.fsync {
            file.sync
                .sync_all()
                .map_err(|e| RecordingError::io(&file.path, "sync", e))?;
        }
        self.closed_bytes += file.disk_len();
        self.end_times.insert(file.path.clone(), file.last_log);
        Ok(())
    }

    /// Retention, then the disk budget, over the files of this prefix in the directory.
    fn housekeeping(&mut self) -> Result<()> {
        let Some(current) = self.file.as_ref() else {
            return Ok(());
        };
        let current_path = current.path.clone();
        let current_len = current.disk_len();
        let mut files: Vec<DiskFile> = list_prefix_files(&self.cfg.dir, &self.cfg.file_prefix)?
            .into_iter()
            .filter(|f| f.path != current_path)
            .collect();
        // Oldest first.
        files.sort_by(|a, b| {
            (a.modified, &a.run_id, a.index).cmp(&(b.modified, &b.run_id, b.index))
        });

        if let Some(retention) = self.cfg.retention_ns {
            let ends: Vec<Option<u64>> = files.iter().map(|f| self.end_time(&f.path)).collect();
            let reference = self
                .newest_log
                .or_else(|| ends.iter().flatten().max().copied());
            if let Some(reference) = reference {
                let mut kept = Vec::with_capacity(files.len());
                for (f, end) in files.into_iter().zip(ends) {
                    match end {
                        Some(end) if reference.saturating_sub(end) > retention => {
                            let why = format!(
                                "retention: newest message {} ns older than the reference {} ns (limit {} ns)",
                                reference - end,
                                reference,
                                retention
                            );
                            if !self.delete(&f, &why) {
                                kept.push(f);
                            }
                        }
                        _ => kept.push(f),
                    }
                }
                files = kept;
            }
        }

        let budget = self.cfg.disk_budget_bytes;
        let mut total = current_len + files.iter().map(|f| f.size).sum::<u64>();
        for f in &files {
            if total <= budget {
                break;
            }
            let why = format!("disk budget: {total} bytes of *.mcap files exceed {budget}");
            if self.delete(f, &why) {
                total -= f.size;
            }
        }
        Ok(())
    }

    /// Newest message of a closed file (cached).
    fn end_time(&mut self, path: &Path) -> Option<u64> {
        if let Some(end) = self.end_times.get(path) {
            return *end;
        }
        let end = match scan::end_time(path) {
            Ok(end) => end,
            Err(e) => {
                tracing::debug!(path = %path.display(), error = %e, "no end time for retention");
                None
            }
        };
        self.end_times.insert(path.to_path_buf(), end);
        end
    }

    /// Deletes one file; true when it is gone.
    fn delete(&mut self, f: &DiskFile, why: &str) -> bool {
        match std::fs::remove_file(&f.path) {
            Ok(()) => {
                tracing::warn!(path = %f.path.display(), bytes = f.size, reason = why, "deleted recording file");
                self.stats.files_deleted += 1;
                self.stats.bytes_deleted += f.size;
                self.end_times.remove(&f.path);
                true
            }
            Err(e) if e.kind() == io::ErrorKind::NotFound => true,
            Err(e) => {
                tracing::error!(path = %f.path.display(), error = %e, reason = why, "could not delete recording file");
                self.stats.deletion_errors += 1;
                false
            }
        }
    }
}

/// Closes the open chunk (if any): it is compressed, written and flushed to the OS.
fn close_chunk(file: &mut OpenFile, fsync: bool) -> Result<()> {
    let before = file.disk_len();
    file.mcap
        .flush()
        .map_err(|e| RecordingError::mcap(&file.path, "close chunk", e))?;
    if file.chunk_first_log.is_some() {
        file.closed_uncompressed += file.chunk_bytes;
        file.closed_disk += file.disk_len() - before;
    }
    file.chunk_first_log = None;
    file.chunk_bytes = 0;
    if fsync {
        file.sync
            .sync_data()
            .map_err(|e| RecordingError::io(&file.path, "sync", e))?;
    }
    Ok(())
}

fn sync_dir(dir: &Path) -> Result<()> {
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(|e| RecordingError::io(dir, "sync directory", e))
}

/// A `*.mcap` file of the writer's prefix.
#[derive(Debug)]
struct DiskFile {
    path: PathBuf,
    size: u64,
    modified: SystemTime,
    run_id: String,
    index: u32,
}

fn list_prefix_files(dir: &Path, prefix: &str) -> Result<Vec<DiskFile>> {
    let mut out = Vec::new();
    let entries = std::fs::read_dir(dir).map_err(|e| RecordingError::io(dir, "list", e))?;
    for entry in entries {
        let entry = entry.map_err(|e| RecordingError::io(dir, "list", e))?;
        let name = entry.file_name();
        let Some(parsed) = parse_file_name(&name.to_string_lossy()) else {
            continue;
        };
        if parsed.prefix != prefix {
            continue;
        }
        let path = entry.path();
        let meta = match entry.metadata() {
            Ok(m) if m.is_file() => m,
            Ok(_) => continue,
            // Deleted meanwhile (e.g. by another tool).
            Err(e) if e.kind() == io::ErrorKind::NotFound => continue,
            Err(e) => return Err(RecordingError::io(&path, "stat", e)),
        };
        out.push(DiskFile {
            path,
            size: meta.len(),
            modified: meta.modified().unwrap_or(SystemTime::UNIX_EPOCH),
            run_id: parsed.run_id,
            index: parsed.index,
        });
    }
    Ok(out)
}
