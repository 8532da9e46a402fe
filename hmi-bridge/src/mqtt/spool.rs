//! The store-and-forward queue of the MQTT publisher: a bounded, append-only log of
//! messages on disk, each numbered by its `message_seq`, released only when the broker
//! acknowledged it (or when the bound drops it, oldest first).
//!
//! Layout of the spool directory:
//! - `seg-<first seq, 20 digits>.log`: records `[len u32 LE][crc32 u32 LE][body]`, body
//!   `[seq u64][created_ms u64][payload]`, appended with one `write` each (so a kill -9
//!   of the process loses nothing already appended; the kernel keeps it), synced to the
//!   disk every `fsync_interval` (what a power loss may lose).
//! - `state`: `released=<seq>` (every message up to it was acknowledged or dropped) and
//!   `bdseq=<n>`, replaced atomically (write, fsync, rename) at each sync.
//!
//! Recovery reads the state, then every segment in order; a torn or corrupt record ends
//! its segment (the file is truncated there). The released mark is written lazily (at each
//! sync), so after a crash the messages acknowledged since the last sync are sent again:
//! duplicates of at most one sync interval, which a subscriber recognises by `message_seq`.
//!
//! Pure of clocks: the caller passes `created_ms` and decides when to [`Spool::sync`].

use std::collections::VecDeque;
use std::fs::{File, OpenOptions};
use std::io::{Read as _, Write as _};
use std::path::{Path, PathBuf};

/// Records per segment file before a new one is started.
pub const SEGMENT_RECORDS: u64 = 1024;
/// Largest record body accepted on recovery (a longer length is a torn record).
const MAX_RECORD: usize = 16 * 1024 * 1024;

/// One queued message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Record {
    /// Product-level message sequence (1, 2, 3, ... over the life of the spool).
    pub seq: u64,
    /// Wall-clock creation time [ms since the Unix epoch].
    pub created_ms: u64,
    /// The encoded message.
    pub payload: Vec<u8>,
}

/// Spool I/O failure.
#[derive(Debug, thiserror::Error)]
#[error("spool {path}: {source}")]
pub struct SpoolError {
    /// File or directory.
    pub path: PathBuf,
    /// OS error.
    pub source: std::io::Error,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> SpoolError + '_ {
    move |source| SpoolError {
        path: path.to_path_buf(),
        source,
    }
}

/// What [`Spool::open`] found on disk.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Recovered {
    /// Messages still to be sent.
    pub pending: usize,
    /// Records cut off as torn or corrupt.
    pub torn: u64,
    /// Messages dropped at open because the files held more than the bound.
    pub dropped: u64,
}

/// The queue.
#[derive(Debug)]
pub struct Spool {
    dir: PathBuf,
    max: usize,
    pending: VecDeque<Record>,
    /// Every seq up to this was acknowledged or dropped.
    released: u64,
    /// Acknowledged out of order, above `released`.
    acked_ahead: std::collections::BTreeSet<u64>,
    next_seq: u64,
    bdseq: u64,
    writer: Option<(u64, File)>,
    /// Segments on disk: (first seq, last seq written).
    segments: VecDeque<(u64, u64)>,
    dirty: bool,
    state_written: (u64, u64),
    dropped_total: u64,
}

/// CRC-32 (IEEE 802.3, reflected), bitwise: records are small and few per second.
#[must_use]
pub fn crc32(data: &[u8]) -> u32 {
    let mut crc = 0xFFFF_FFFFu32;
    for &b in data {
        crc ^= u32::from(b);
        for _ in 0..8 {
            let mask = (crc & 1).wrapping_neg();
            crc = (crc >> 1) ^ (0xEDB8_8320 & mask);
        }
    }
    !crc
}

fn seg_name(first: u64) -> String {
    format!("seg-{first:020}.log")
}

fn parse_state(text: &str) -> (u64, u64) {
    let mut released = 0;
    let mut bdseq = 0;
    for line in text.lines() {
        if let Some((k, v)) = line.split_once('=') {
            let v = v.trim().parse().unwrap_or(0);
            match k.trim() {
                "released" => released = v,
                "bdseq" => bdseq = v,
                _ => {}
            }
        }
    }
    (released, bdseq)
}

impl Spool {
    /// Opens (creating) the spool in `dir`, keeping at most `max` unsent messages.
    pub fn open(dir: &Path, max: usize) -> Result<(Spool, Recovered), SpoolError> {
        std::fs::create_dir_all(dir).map_err(io_err(dir))?;
        let state_path = dir.join("state");
        let (released, bdseq) = match std::fs::read_to_string(&state_path) {
            Ok(t) => parse_state(&t),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => (0, 0),
            Err(e) => return Err(io_err(&state_path)(e)),
        };
        let mut firsts: Vec<u64> = std::fs::read_dir(dir)
            .map_err(io_err(dir))?
            .filter_map(Result::ok)
            .filter_map(|e| {
                let n = e.file_name().into_string().ok()?;
                n.strip_prefix("seg-")?.strip_suffix(".log")?.parse().ok()
            })
            .collect();
        firsts.sort_unstable();
        let mut spool = Spool {
            dir: dir.to_path_buf(),
            max: max.max(1),
            pending: VecDeque::new(),
            released,
            acked_ahead: Default::default(),
            next_seq: released + 1,
            bdseq,
            writer: None,
            segments: VecDeque::new(),
            dirty: false,
            state_written: (released, bdseq),
            dropped_total: 0,
        };
        let mut rec = Recovered::default();
        for first in firsts {
            let path = dir.join(seg_name(first));
            let (records, good_len, torn) = read_segment(&path)?;
            if torn {
                rec.torn += 1;
                let f = OpenOptions::new()
                    .write(true)
                    .open(&path)
                    .map_err(io_err(&path))?;
                f.set_len(good_len).map_err(io_err(&path))?;
                f.sync_all().map_err(io_err(&path))?;
            }
            let mut last = first.saturating_sub(1);
            for r in records {
                last = last.max(r.seq);
                spool.next_seq = spool.next_seq.max(r.seq + 1);
                // Order is the seq order; a record at or below the last one kept is stale.
                if r.seq > spool.released && spool.pending.back().is_none_or(|p| p.seq < r.seq) {
                    spool.pending.push_back(r);
                }
            }
            spool.segments.push_back((first, last));
        }
        while spool.pending.len() > spool.max {
            spool.drop_oldest();
            rec.dropped += 1;
        }
        spool.remove_released_segments()?;
        rec.pending = spool.pending.len();
        Ok((spool, rec))
    }

    /// Appends a message (written to the file at once) and returns its seq. Past the bound
    /// the oldest pending message is dropped and counted ([`Spool::dropped_total`]).
    pub fn push(&mut self, created_ms: u64, payload: Vec<u8>) -> Result<u64, SpoolError> {
        let seq = self.next_seq;
        let rec = Record {
            seq,
            created_ms,
            payload,
        };
        self.append(&rec)?;
        self.next_seq += 1;
        self.pending.push_back(rec);
        while self.pending.len() > self.max {
            self.drop_oldest();
        }
        Ok(seq)
    }

    /// The seq the next [`Spool::push`] will take.
    #[must_use]
    pub fn next_seq(&self) -> u64 {
        self.next_seq
    }

    fn drop_oldest(&mut self) {
        if let Some(r) = self.pending.pop_front() {
            self.dropped_total += 1;
            self.release_through(r.seq);
        }
    }

    fn release_through(&mut self, seq: u64) {
        if seq > self.released {
            self.released = seq;
            self.dirty = true;
        }
        while self
            .acked_ahead
            .first()
            .is_some_and(|&s| s <= self.released + 1)
        {
            if let Some(s) = self.acked_ahead.pop_first() {
                self.released = self.released.max(s);
            }
        }
    }

    fn append(&mut self, rec: &Record) -> Result<(), SpoolError> {
        let rotate = match &self.writer {
            None => true,
            Some((first, _)) => rec.seq >= first + SEGMENT_RECORDS,
        };
        if rotate {
            if let Some((_, f)) = self.writer.take() {
                let _ = f.sync_data();
            }
            let path = self.dir.join(seg_name(rec.seq));
            let f = OpenOptions::new()
                .create(true)
                .append(true)
                .open(&path)
                .map_err(io_err(&path))?;
            self.writer = Some((rec.seq, f));
            self.segments
                .push_back((rec.seq, rec.seq.saturating_sub(1)));
        }
        let mut body = Vec::with_capacity(16 + rec.payload.len());
        body.extend_from_slice(&rec.seq.to_le_bytes());
        body.extend_from_slice(&rec.created_ms.to_le_bytes());
        body.extend_from_slice(&rec.payload);
        let mut buf = Vec::with_capacity(8 + body.len());
        buf.extend_from_slice(&(body.len() as u32).to_le_bytes());
        buf.extend_from_slice(&crc32(&body).to_le_bytes());
        buf.extend_from_slice(&body);
        if let Some((first, f)) = &mut self.writer {
            // One write per record: a kill -9 leaves whole records or a torn last one.
            f.write_all(&buf)
                .map_err(io_err(&self.dir.join(seg_name(*first))))?;
        }
        if let Some(s) = self.segments.back_mut() {
            s.1 = rec.seq;
        }
        self.dirty = true;
        Ok(())
    }

    /// The pending messages, oldest first.
    pub fn pending(&self) -> impl Iterator<Item = &Record> {
        self.pending.iter()
    }

    /// Pending message at `index` (0 = oldest).
    #[must_use]
    pub fn get(&self, index: usize) -> Option<&Record> {
        self.pending.get(index)
    }

    /// The oldest pending message with a seq at or above `seq`.
    #[must_use]
    pub fn first_from(&self, seq: u64) -> Option<&Record> {
        let i = self.pending.partition_point(|r| r.seq < seq);
        self.pending.get(i)
    }

    /// The `bdSeq` of the newest connection.
    #[must_use]
    pub fn bdseq(&self) -> u64 {
        self.bdseq
    }

    /// Messages not yet acknowledged.
    #[must_use]
    pub fn len(&self) -> usize {
        self.pending.len()
    }

    /// Nothing to send.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.pending.is_empty()
    }

    /// The broker acknowledged `seq`: it leaves the queue (with everything before it once
    /// they are acknowledged too).
    pub fn ack(&mut self, seq: u64) {
        if seq <= self.released {
            return;
        }
        if let Some(pos) = self.pending.iter().position(|r| r.seq == seq) {
            self.pending.remove(pos);
        }
        match self.pending.front() {
            // Everything below the oldest pending one is released.
            Some(front) => {
                let below = front.seq - 1;
                if seq <= below {
                    self.release_through(below);
                } else {
                    self.acked_ahead.insert(seq);
                }
            }
            None => self.release_through(self.next_seq - 1),
        }
    }

    /// Messages dropped past the bound since open (including at open).
    #[must_use]
    pub fn dropped_total(&self) -> u64 {
        self.dropped_total
    }

    /// The birth-death sequence: the next connection's `bdSeq` (0-255), kept in the
    /// state file so a restarted bridge does not repeat the previous one.
    pub fn next_bdseq(&mut self) -> u64 {
        self.bdseq = (self.bdseq + 1) % 256;
        self.dirty = true;
        self.bdseq
    }

    /// Syncs the segment being written and the state file (when anything changed), and
    /// deletes segments whose every message is released.
    pub fn sync(&mut self) -> Result<(), SpoolError> {
        if !self.dirty {
            return Ok(());
        }
        if let Some((first, f)) = &self.writer {
            f.sync_data()
                .map_err(io_err(&self.dir.join(seg_name(*first))))?;
        }
        if self.state_written != (self.released, self.bdseq) {
            let tmp = self.dir.join("state.tmp");
            let path = self.dir.join("state");
            let text = format!("released={}\nbdseq={}\n", self.released, self.bdseq);
            let mut f = File::create(&tmp).map_err(io_err(&tmp))?;
            f.write_all(text.as_bytes()).map_err(io_err(&tmp))?;
            f.sync_all().map_err(io_err(&tmp))?;
            std::fs::rename(&tmp, &path).map_err(io_err(&path))?;
            if let Ok(d) = File::open(&self.dir) {
                let _ = d.sync_all();
            }
            self.state_written = (self.released, self.bdseq);
        }
        self.remove_released_segments()?;
        self.dirty = false;
        Ok(())
    }

    fn remove_released_segments(&mut self) -> Result<(), SpoolError> {
        // Never the segment being written; only what the state file already says is released.
        let released = self.state_written.0.min(self.released);
        while self.segments.len() > 1
            && self
                .segments
                .front()
                .is_some_and(|&(_, last)| last <= released)
        {
            if let Some((first, _)) = self.segments.pop_front() {
                let path = self.dir.join(seg_name(first));
                match std::fs::remove_file(&path) {
                    Ok(()) => {}
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                    Err(e) => return Err(io_err(&path)(e)),
                }
            }
        }
        Ok(())
    }
}

/// Records of one segment, the length of its good prefix, and whether it was torn.
fn read_segment(path: &Path) -> Result<(Vec<Record>, u64, bool), SpoolError> {
    let mut data = Vec::new();
    File::open(path)
        .and_then(|mut f| f.read_to_end(&mut data))
        .map_err(io_err(path))?;
    let mut out = Vec::new();
    let mut at = 0usize;
    while at < data.len() {
        let Some(head) = data.get(at..at + 8) else {
            return Ok((out, at as u64, true));
        };
        let len = u32::from_le_bytes([head[0], head[1], head[2], head[3]]) as usize;
        let crc = u32::from_le_bytes([head[4], head[5], head[6], head[7]]);
        if !(16..=MAX_RECORD).contains(&len) {
            return Ok((out, at as u64, true));
        }
        let Some(body) = data.get(at + 8..at + 8 + len) else {
            return Ok((out, at as u64, true));
        };
        if crc32(body) != crc {
            return Ok((out, at as u64, true));
        }
        let mut seq = [0u8; 8];
        let mut created = [0u8; 8];
        seq.copy_from_slice(&body[..8]);
        created.copy_from_slice(&body[8..16]);
        out.push(Record {
            seq: u64::from_le_bytes(seq),
            created_ms: u64::from_le_bytes(created),
            payload: body[16..].to_vec(),
        });
        at += 8 + len;
    }
    Ok((out, at as u64, false))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn seqs(s: &Spool) -> Vec<u64> {
        s.pending().map(|r| r.seq).collect()
    }

    #[test]
    fn crc_of_check_string() {
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
    }

    #[test]
    fn order_ack_and_restart() {
        let d = tempfile::tempdir().unwrap();
        let (mut s, r) = Spool::open(d.path(), 100).unwrap();
        assert_eq!(r, Recovered::default());
        for i in 0..10u8 {
            assert_eq!(
                s.push(1000 + u64::from(i), vec![i; 5]).unwrap(),
                u64::from(i) + 1
            );
        }
        assert_eq!(seqs(&s), (1..=10).collect::<Vec<_>>());
        s.ack(1);
        s.ack(2);
        s.ack(4); // out of order: 3 still pending
        assert_eq!(seqs(&s), vec![3, 5, 6, 7, 8, 9, 10]);
        s.sync().unwrap();
        drop(s);
        let (mut s, r) = Spool::open(d.path(), 100).unwrap();
        // 4 was acknowledged above a pending 3: it is sent again (a documented duplicate).
        assert_eq!(seqs(&s), vec![3, 4, 5, 6, 7, 8, 9, 10]);
        assert_eq!(r.pending, 8);
        assert_eq!(s.get(0).unwrap().payload, vec![2u8; 5]);
        assert_eq!(s.get(0).unwrap().created_ms, 1002);
        assert_eq!(s.push(0, vec![]).unwrap(), 11);
        for q in 3..=11 {
            s.ack(q);
        }
        assert!(s.is_empty());
        s.sync().unwrap();
        drop(s);
        // Empty spool: numbering continues.
        let (mut s, _) = Spool::open(d.path(), 100).unwrap();
        assert!(s.is_empty());
        assert_eq!(s.push(0, vec![1]).unwrap(), 12);
    }

    #[test]
    fn without_sync_acks_are_repeated_not_lost() {
        let d = tempfile::tempdir().unwrap();
        let (mut s, _) = Spool::open(d.path(), 100).unwrap();
        for _ in 0..5 {
            s.push(0, vec![7]).unwrap();
        }
        s.ack(1);
        s.ack(2);
        // No sync: a kill -9 now.
        drop(s);
        let (s, _) = Spool::open(d.path(), 100).unwrap();
        assert_eq!(seqs(&s), vec![1, 2, 3, 4, 5]);
    }

    #[test]
    fn bound_drops_oldest_and_counts() {
        let d = tempfile::tempdir().unwrap();
        let (mut s, _) = Spool::open(d.path(), 3).unwrap();
        for _ in 0..10 {
            s.push(0, vec![1, 2, 3]).unwrap();
        }
        assert_eq!(seqs(&s), vec![8, 9, 10]);
        assert_eq!(s.dropped_total(), 7);
        s.sync().unwrap();
        drop(s);
        let (s, r) = Spool::open(d.path(), 3).unwrap();
        assert_eq!(seqs(&s), vec![8, 9, 10]);
        assert_eq!(r.dropped, 0);
        drop(s);
        // A smaller bound at open drops the oldest of what is on disk.
        let (s, r) = Spool::open(d.path(), 2).unwrap();
        assert_eq!(seqs(&s), vec![9, 10]);
        assert_eq!(r.dropped, 1);
        assert_eq!(s.dropped_total(), 1);
    }

    #[test]
    fn torn_last_record_is_cut_off() {
        let d = tempfile::tempdir().unwrap();
        let (mut s, _) = Spool::open(d.path(), 100).unwrap();
        for i in 0..4u8 {
            s.push(0, vec![i; 100]).unwrap();
        }
        drop(s);
        let seg = d.path().join(seg_name(1));
        let len = std::fs::metadata(&seg).unwrap().len();
        // Half of the last record written (a crash inside the write).
        let f = OpenOptions::new().write(true).open(&seg).unwrap();
        f.set_len(len - 50).unwrap();
        drop(f);
        let (mut s, r) = Spool::open(d.path(), 100).unwrap();
        assert_eq!(r.torn, 1);
        assert_eq!(seqs(&s), vec![1, 2, 3]);
        // The next message takes the seq of the lost one and the file is whole again.
        assert_eq!(s.push(0, vec![9]).unwrap(), 4);
        drop(s);
        let (s, r) = Spool::open(d.path(), 100).unwrap();
        assert_eq!(r.torn, 0);
        assert_eq!(seqs(&s), vec![1, 2, 3, 4]);
        assert_eq!(s.get(3).unwrap().payload, vec![9]);
    }

    #[test]
    fn corrupt_record_ends_the_segment() {
        let d = tempfile::tempdir().unwrap();
        let (mut s, _) = Spool::open(d.path(), 100).unwrap();
        for i in 0..3u8 {
            s.push(0, vec![i; 10]).unwrap();
        }
        drop(s);
        let seg = d.path().join(seg_name(1));
        let mut bytes = std::fs::read(&seg).unwrap();
        let n = bytes.len();
        bytes[n - 3] ^= 0xFF;
        std::fs::write(&seg, bytes).unwrap();
        let (s, r) = Spool::open(d.path(), 100).unwrap();
        assert_eq!(r.torn, 1);
        assert_eq!(seqs(&s), vec![1, 2]);
    }

    #[test]
    fn released_segments_are_deleted() {
        let d = tempfile::tempdir().unwrap();
        let (mut s, _) = Spool::open(d.path(), 10_000).unwrap();
        let n = SEGMENT_RECORDS * 3;
        for _ in 0..n {
            s.push(0, vec![0]).unwrap();
        }
        let count = |d: &Path| {
            std::fs::read_dir(d)
                .unwrap()
                .filter(|e| {
                    e.as_ref()
                        .unwrap()
                        .file_name()
                        .to_string_lossy()
                        .starts_with("seg-")
                })
                .count()
        };
        assert_eq!(count(d.path()), 3);
        for q in 1..=SEGMENT_RECORDS * 2 {
            s.ack(q);
        }
        s.sync().unwrap();
        assert_eq!(count(d.path()), 1);
        assert_eq!(s.len() as u64, SEGMENT_RECORDS);
    }

    #[test]
    fn bdseq_persists_and_wraps() {
        let d = tempfile::tempdir().unwrap();
        let (mut s, _) = Spool::open(d.path(), 10).unwrap();
        assert_eq!(s.next_bdseq(), 1);
        assert_eq!(s.next_bdseq(), 2);
        s.sync().unwrap();
        drop(s);
        let (mut s, _) = Spool::open(d.path(), 10).unwrap();
        assert_eq!(s.next_bdseq(), 3);
        for _ in 0..253 {
            s.next_bdseq();
        }
        assert_eq!(s.next_bdseq(), 1);
    }
}
