//! Reading recordings back: [`RecordingSet`].

use std::{
    collections::{BTreeMap, VecDeque},
    fs::File,
    path::{Path, PathBuf},
    sync::{Arc, atomic::Ordering},
};

use crate::{
    ChannelSpec, FILE_METADATA_NAME, RecordingError,
    naming::{self, parse_file_name},
    scan::{self, ChunkInfo, Counters, FileIndex, MessageIndexes},
};

type Result<T> = std::result::Result<T, RecordingError>;

/// One message read back from a recording.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RawMessage {
    /// Topic of the message's channel (shared by all messages of that channel).
    pub topic: Arc<str>,
    /// MCAP channel id within its file.
    pub channel_id: u16,
    /// Per-channel sequence number given by the writer (continues across files of a run).
    pub sequence: u32,
    /// Log time, ns.
    pub log_time_ns: u64,
    /// Publish time, ns.
    pub publish_time_ns: u64,
    /// The message bytes as written.
    pub data: Vec<u8>,
}

/// One file of a [`RecordingSet`].
#[derive(Debug)]
pub struct RecordingFile {
    /// Path of the file.
    pub path: PathBuf,
    /// Run id, from the file name (or the `shield.file` metadata record when the name does not
    /// follow the pattern, or the file stem as a last resort).
    pub run_id: String,
    /// Index of the file within its run (0 when unknown).
    pub index: u32,
    /// Metadata records, in file order (the `shield.file` record included).
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
    /// The file has a valid summary and footer. `false`: truncated (e.g. after `kill -9` or a
    /// power loss); its complete chunks are still read.
    pub complete: bool,
    /// Why the file is not complete (`None` when it is).
    pub truncation: Option<String>,
    /// File size in bytes.
    pub size_bytes: u64,
    /// Bytes of intact records from the start of the file (`size_bytes` when complete).
    pub valid_bytes: u64,
    /// Log time of the earliest and latest readable message.
    pub time_range: Option<(u64, u64)>,
    /// Channels by MCAP channel id.
    pub channels: BTreeMap<u16, ChannelSpec>,
    scan: FileIndex,
}

impl RecordingFile {
    fn open(path: &Path, counters: &Counters) -> Result<Self> {
        let mut scan = scan::open_index(path, counters, true)?;
        let (run_id, index) = identity(path, &scan.metadata);
        Ok(RecordingFile {
            path: path.to_path_buf(),
            run_id,
            index,
            metadata: std::mem::take(&mut scan.metadata),
            complete: scan.complete,
            truncation: scan.truncation.take(),
            size_bytes: scan.size,
            valid_bytes: scan.valid_bytes,
            time_range: scan.time_range,
            channels: scan
                .channels
                .iter()
                .map(|(id, c)| (*id, c.spec.clone()))
                .collect(),
            scan,
        })
    }

    /// Number of readable chunk records.
    pub fn chunk_count(&self) -> usize {
        self.scan.chunks.len()
    }

    /// The metadata record named `name` (the first, if several).
    pub fn metadata_named(&self, name: &str) -> Option<&BTreeMap<String, String>> {
        self.metadata
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, m)| m)
    }
}

/// Run id and index of a file: from its name, else its `shield.file` record, else its stem.
fn identity(path: &Path, metadata: &[(String, BTreeMap<String, String>)]) -> (String, u32) {
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
    if let Some(parsed) = parse_file_name(name) {
        return (parsed.run_id, parsed.index);
    }
    if let Some((_, m)) = metadata.iter().find(|(n, _)| n == FILE_METADATA_NAME)
        && let Some(run) = m.get("run_id")
    {
        let index = m.get("index").and_then(|i| i.parse().ok()).unwrap_or(0);
        return (run.clone(), index);
    }
    let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("");
    (stem.to_owned(), 0)
}

/// The files of one recording run (or one file), read as one stream of messages.
///
/// Opening reads only footers and summaries of complete files, and the record headers of
/// truncated ones (plus their first chunk, for the channel definitions). A file that a writer
/// is still writing can be opened too: it reads as a truncated file holding the chunks closed
/// so far.
#[derive(Debug)]
pub struct RecordingSet {
    /// The files, sorted by (run id, index): file order is write order.
    pub files: Vec<RecordingFile>,
    counters: Counters,
}

/// Where the latest message found by a seek is.
#[derive(Debug, Clone, Copy)]
struct Hit {
    log_time: u64,
    file: usize,
    chunk: usize,
    chunk_offset: u64,
}

impl Hit {
    fn key(&self) -> (u64, usize, u64) {
        (self.log_time, self.file, self.chunk_offset)
    }
}

impl RecordingSet {
    /// Opens a single `.mcap` file, or a directory: all `*.mcap` files in it of ONE run. A
    /// directory holding several runs is refused with an error listing the run ids (see
    /// [`RecordingSet::open_run`]).
    pub fn open(path: &Path) -> Result<Self> {
        let meta = std::fs::metadata(path).map_err(|e| RecordingError::io(path, "stat", e))?;
        if meta.is_dir() {
            return Self::open_dir(path, None);
        }
        let counters = Counters::default();
        let file = RecordingFile::open(path, &counters)?;
        Ok(RecordingSet {
            files: vec![file],
            counters,
        })
    }

    /// Opens the `*.mcap` files of run `run_id` in directory `dir`.
    pub fn open_run(dir: &Path, run_id: &str) -> Result<Self> {
        Self::open_dir(dir, Some(run_id))
    }

    fn open_dir(dir: &Path, want: Option<&str>) -> Result<Self> {
        let counters = Counters::default();
        let entries = std::fs::read_dir(dir).map_err(|e| RecordingError::io(dir, "list", e))?;
        // run id -> (index, path, file already opened to learn its identity)
        let mut runs: BTreeMap<String, Vec<(u32, PathBuf, Option<RecordingFile>)>> =
            BTreeMap::new();
        for entry in entries {
            let entry = entry.map_err(|e| RecordingError::io(dir, "list", e))?;
            let path = entry.path();
            if path.extension().and_then(|e| e.to_str()) != Some(naming::EXTENSION) {
                continue;
            }
            let is_file = entry
                .file_type()
                .map_err(|e| RecordingError::io(&path, "stat", e))?
                .is_file();
            if !is_file {
                continue;
            }
            let name = entry.file_name();
            match parse_file_name(&name.to_string_lossy()) {
                Some(parsed) => {
                    runs.entry(parsed.run_id)
                        .or_default()
                        .push((parsed.index, path, None))
                }
                // Not named by a writer: its `shield.file` record (if any) says which run it
                // belongs to. One that cannot be read is not taken for part of a run.
                None => match RecordingFile::open(&path, &counters) {
                    Ok(file) => runs.entry(file.run_id.clone()).or_default().push((
                        file.index,
                        path,
                        Some(file),
                    )),
                    Err(e) => {
                        tracing::warn!(path = %path.display(), error = %e, "skipping unreadable .mcap file");
                    }
                },
            }
        }
        let run_ids: Vec<String> = runs.keys().cloned().collect();
        let chosen = match want {
            Some(run) => runs.remove(run).ok_or_else(|| RecordingError::NoSuchRun {
                path: dir.to_path_buf(),
                run_id: run.to_owned(),
                runs: run_ids.clone(),
            })?,
            None if runs.len() > 1 => {
                return Err(RecordingError::SeveralRuns {
                    path: dir.to_path_buf(),
                    runs: run_ids,
                });
            }
            None => match runs.pop_first() {
                Some((_, files)) => files,
                None => {
                    return Err(RecordingError::NoFiles {
                        path: dir.to_path_buf(),
                    });
                }
            },
        };
        let mut files = Vec::with_capacity(chosen.len());
        for (_, path, opened) in chosen {
            files.push(match opened {
                Some(f) => f,
                None => RecordingFile::open(&path, &counters)?,
            });
        }
        files.sort_by(|a, b| (&a.run_id, a.index, &a.path).cmp(&(&b.run_id, b.index, &b.path)));
        Ok(RecordingSet { files, counters })
    }

    /// True when any file is truncated (no valid summary and footer).
    pub fn truncated(&self) -> bool {
        self.files.iter().any(|f| !f.complete)
    }

    /// Paths of the truncated files.
    pub fn truncated_files(&self) -> Vec<&Path> {
        self.files
            .iter()
            .filter(|f| !f.complete)
            .map(|f| f.path.as_path())
            .collect()
    }

    /// Earliest and latest message log time over all files.
    pub fn time_range(&self) -> Option<(u64, u64)> {
        self.files
            .iter()
            .filter_map(|f| f.time_range)
            .reduce(|(s, e), (s2, e2)| (s.min(s2), e.max(e2)))
    }

    /// All messages of all files in file order (= write order). A truncated file yields the
    /// messages of all its complete chunks and then ends; [`Messages::truncated`] reports it.
    pub fn messages(&self) -> Messages<'_> {
        Messages::new(self, None)
    }

    /// All messages with `log_time >= t_ns`, in write order. Chunks (and files) whose newest
    /// message is older than `t_ns` are skipped through the indexes, not read.
    pub fn messages_from(&self, t_ns: u64) -> Messages<'_> {
        Messages::new(self, Some(t_ns))
    }

    /// Log time of the latest message on `topic` at or before `t_ns`.
    ///
    /// Uses the chunk indexes and message indexes: only the message-index records of chunks
    /// whose time range starts at or before `t_ns` and that hold `topic` are read, newest
    /// first, and nothing is decompressed. Only a chunk without message indexes (the last
    /// chunk of a truncated file) is decompressed to look.
    pub fn latest_at_or_before(&self, topic: &str, t_ns: u64) -> Result<Option<u64>> {
        Ok(self.find_latest(topic, t_ns)?.map(|h| h.log_time))
    }

    /// The latest message on `topic` at or before `t_ns` (the last written of several with
    /// the same log time). Like [`RecordingSet::latest_at_or_before`], and then decompresses
    /// the one chunk that holds it.
    pub fn latest_message_at_or_before(
        &self,
        topic: &str,
        t_ns: u64,
    ) -> Result<Option<RawMessage>> {
        let Some(hit) = self.find_latest(topic, t_ns)? else {
            return Ok(None);
        };
        let file = &self.files[hit.file];
        let chunk = &file.scan.chunks[hit.chunk];
        let ids = file.scan.ids_for_topic(topic);
        let handle = open(&file.path)?;
        let decoded = scan::decode_chunk(&handle, &file.path, chunk, &self.counters)?;
        let found = decoded
            .messages
            .into_iter()
            .rev()
            .find(|(h, _)| ids.contains(&h.channel_id) && h.log_time == hit.log_time);
        Ok(found.map(|(h, data)| RawMessage {
            topic: Arc::from(topic),
            channel_id: h.channel_id,
            sequence: h.sequence,
            log_time_ns: h.log_time,
            publish_time_ns: h.publish_time,
            data,
        }))
    }

    fn find_latest(&self, topic: &str, t: u64) -> Result<Option<Hit>> {
        let mut best: Option<Hit> = None;
        for (fi, file) in self.files.iter().enumerate().rev() {
            let Some((start, end)) = file.time_range else {
                continue;
            };
            if start > t || best.is_some_and(|b| (end.min(t), fi) < (b.log_time, b.file)) {
                continue;
            }
            let ids = file.scan.ids_for_topic(topic);
            if ids.is_empty() {
                continue;
            }
            let mut candidates: Vec<usize> = (0..file.scan.chunks.len())
                .filter(|&ci| {
                    let c = &file.scan.chunks[ci];
                    c.start <= t && c.may_have_channel(&ids)
                })
                .collect();
            // Newest first: the chunk that can hold the latest message is looked at first.
            candidates.sort_by_key(|&ci| {
                let c = &file.scan.chunks[ci];
                std::cmp::Reverse((c.end.min(t), c.offset))
            });
            let mut handle = None;
            for ci in candidates {
                let c = &file.scan.chunks[ci];
                if best.is_some_and(|b| (c.end.min(t), fi, c.offset) < b.key()) {
                    break; // no later candidate of this file can do better
                }
                let h = match &handle {
                    Some(h) => h,
                    None => handle.insert(open(&file.path)?),
                };
                let latest = match self.latest_in_chunk(file, h, c, &ids, t) {
                    Ok(l) => l,
                    // The damaged tail of a truncated file holds nothing readable.
                    Err(_) if !file.complete => None,
                    Err(e) => return Err(e),
                };
                if let Some(log_time) = latest {
                    let hit = Hit {
                        log_time,
                        file: fi,
                        chunk: ci,
                        chunk_offset: c.offset,
                    };
                    if best.is_none_or(|b| hit.key() > b.key()) {
                        best = Some(hit);
                    }
                }
            }
        }
        Ok(best)
    }

    /// Latest log time <= `t` of a message on one of `ids` in `chunk`.
    fn latest_in_chunk(
        &self,
        file: &RecordingFile,
        handle: &File,
        chunk: &ChunkInfo,
        ids: &[u16],
        t: u64,
    ) -> Result<Option<u64>> {
        let mut latest: Option<u64> = None;
        match &chunk.indexes {
            MessageIndexes::Offsets(map) => {
                for id in ids {
                    let Some(&offset) = map.get(id) else {
                        continue;
                    };
                    let index = scan::read_message_index(
                        handle,
                        &file.path,
                        file.size_bytes,
                        offset,
                        &self.counters,
                    )?;
                    for entry in index.records {
                        if entry.log_time <= t {
                            latest = latest.max(Some(entry.log_time));
                        }
                    }
                }
            }
            MessageIndexes::Missing => {
                let decoded = scan::decode_chunk(handle, &file.path, chunk, &self.counters)?;
                for (h, _) in &decoded.messages {
                    if ids.contains(&h.channel_id) && h.log_time <= t {
                        latest = latest.max(Some(h.log_time));
                    }
                }
            }
        }
        Ok(latest)
    }

    /// Chunks decompressed so far by this set (its iterators and seeks): a diagnostic, e.g. to
    /// check that a seek did not read the file from the start.
    pub fn chunks_decompressed(&self) -> u64 {
        self.counters.chunks_decompressed.load(Ordering::Relaxed)
    }

    /// Message-index records read so far by this set's seeks.
    pub fn message_indexes_read(&self) -> u64 {
        self.counters.message_indexes_read.load(Ordering::Relaxed)
    }
}

fn open(path: &Path) -> Result<File> {
    File::open(path).map_err(|e| RecordingError::io(path, "open", e))
}

/// Iterator over the messages of a [`RecordingSet`], in write order.
///
/// It reads one chunk at a time, so memory scales with the chunk size, not the file. Errors
/// (a damaged chunk of a complete file, an I/O error) are yielded as items and the iteration
/// goes on with the next chunk.
#[derive(Debug)]
pub struct Messages<'a> {
    set: &'a RecordingSet,
    from: Option<u64>,
    file_pos: usize,
    chunk_pos: usize,
    entered: bool,
    handle: Option<File>,
    topics: BTreeMap<u16, Arc<str>>,
    pending: VecDeque<Result<RawMessage>>,
    truncated: Vec<PathBuf>,
}

impl<'a> Messages<'a> {
    fn new(set: &'a RecordingSet, from: Option<u64>) -> Self {
        Messages {
            set,
            from,
            file_pos: 0,
            chunk_pos: 0,
            entered: false,
            handle: None,
            topics: BTreeMap::new(),
            pending: VecDeque::new(),
            truncated: Vec::new(),
        }
    }

    /// True once the iteration has passed the end of a truncated file (whose messages ended
    /// with its last complete chunk).
    pub fn truncated(&self) -> bool {
        !self.truncated.is_empty()
    }

    /// The truncated files passed so far.
    pub fn truncated_files(&self) -> &[PathBuf] {
        &self.truncated
    }

    fn enter(&mut self, file: &RecordingFile) {
        self.entered = true;
        self.chunk_pos = 0;
        self.handle = None;
        self.topics = file
            .scan
            .channels
            .iter()
            .map(|(id, c)| (*id, c.topic.clone()))
            .collect();
        if let Some(t) = self.from
            && file.time_range.is_none_or(|(_, end)| end < t)
        {
            self.chunk_pos = file.scan.chunks.len();
        }
    }

    fn decode(&mut self, file: &RecordingFile, chunk: &ChunkInfo) -> Result<()> {
        let handle = match &self.handle {
            Some(h) => h,
            None => self.handle.insert(open(&file.path)?),
        };
        let decoded = scan::decode_chunk(handle, &file.path, chunk, &self.set.counters)?;
        for ch in &decoded.channels {
            self.topics
                .entry(ch.id)
                .or_insert_with(|| Arc::from(ch.topic.as_str()));
        }
        for (h, data) in decoded.messages {
            if self.from.is_some_and(|t| h.log_time < t) {
                continue;
            }
            let item = match self.topics.get(&h.channel_id) {
                Some(topic) => Ok(RawMessage {
                    topic: topic.clone(),
                    channel_id: h.channel_id,
                    sequence: h.sequence,
                    log_time_ns: h.log_time,
                    publish_time_ns: h.publish_time,
                    data,
                }),
                None => Err(RecordingError::corrupt(
                    &file.path,
                    chunk.offset,
                    format!("message on undefined channel {}", h.channel_id),
                )),
            };
            self.pending.push_back(item);
        }
        Ok(())
    }
}

impl Iterator for Messages<'_> {
    type Item = Result<RawMessage>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            if let Some(item) = self.pending.pop_front() {
                return Some(item);
            }
            let set = self.set;
            let file = set.files.get(self.file_pos)?;
            if !self.entered {
                self.enter(file);
            }
            let Some(chunk) = file.scan.chunks.get(self.chunk_pos) else {
                if !file.complete {
                    self.truncated.push(file.path.clone());
                }
                self.file_pos += 1;
                self.entered = false;
                continue;
            };
            self.chunk_pos += 1;
            if !chunk.may_have_messages() || self.from.is_some_and(|t| chunk.end < t) {
                continue;
            }
            if let Err(e) = self.decode(file, chunk) {
                if file.complete {
                    return Some(Err(e));
                }
                // A truncated file's readable part ends at its first undecodable chunk.
                tracing::warn!(
                    path = %file.path.display(),
                    error = %e,
                    "truncated recording: messages end at an undecodable chunk"
                );
                self.chunk_pos = file.scan.chunks.len();
            }
        }
    }
}
