//! Behaviour tests of the recorder's file layer: round trip, crash tolerance, rotation, disk
//! budget, retention, indexed seeking, run selection.
#![allow(clippy::unwrap_used)] // a panic in a test is a failed test

use std::{
    collections::BTreeMap,
    fs,
    path::{Path, PathBuf},
};

use shield_recording::{
    ChannelSpec, Compression, FILE_METADATA_NAME, RecordingError, RecordingSet, RecordingWriter,
    WriterConfig,
};

const MS: u64 = 1_000_000;
const S: u64 = 1_000_000_000;

/// A fresh directory under the target's tmp dir, removed on drop.
struct TempDir(PathBuf);

impl TempDir {
    fn new(name: &str) -> Self {
        let p = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
            .join(format!("shield-recording-{name}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&p);
        fs::create_dir_all(&p).unwrap();
        TempDir(p)
    }

    fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = fs::remove_dir_all(&self.0);
    }
}

fn channels() -> Vec<ChannelSpec> {
    vec![
        ChannelSpec {
            topic: "/controller/command".into(),
            schema_name: "shield::ThrustCommand".into(),
            schema_encoding: "ros2msg".into(),
            schema: b"float64[6] thrust\nuint32 mode\n".to_vec(),
            message_encoding: "cdr".into(),
        },
        ChannelSpec {
            topic: "/plant/measurement".into(),
            schema_name: "shield::PlantMeasurement".into(),
            schema_encoding: "ros2msg".into(),
            schema: b"float64[6] pressure\nfloat64[6] stroke\n".to_vec(),
            message_encoding: "cdr".into(),
        },
        ChannelSpec {
            topic: "/log/text".into(),
            schema_name: String::new(),
            schema_encoding: String::new(),
            schema: Vec::new(),
            message_encoding: "json".into(),
        },
    ]
}

fn metadata() -> Vec<(String, BTreeMap<String, String>)> {
    let mut build = BTreeMap::new();
    build.insert("git".to_owned(), "abc123".to_owned());
    build.insert("profile".to_owned(), "release".to_owned());
    let mut plant = BTreeMap::new();
    plant.insert("cylinders".to_owned(), "6".to_owned());
    vec![
        ("shield.build".to_owned(), build),
        ("shield.plant".to_owned(), plant),
    ]
}

#[derive(Debug, Clone, PartialEq, Eq)]
struct Msg {
    topic: String,
    log: u64,
    publish: u64,
    data: Vec<u8>,
}

/// Deterministic payload, partly compressible, length 16..80.
fn payload(cycle: u64, ch: usize) -> Vec<u8> {
    let mut x = cycle
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add((ch as u64).wrapping_mul(0xD6E8_FEB8_6659_FD93));
    let len = 16 + (x % 64) as usize;
    (0..len)
        .map(|i| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            if i % 4 == 0 {
                (x & 0xff) as u8
            } else {
                (cycle + i as u64) as u8
            }
        })
        .collect()
}

/// Writes one control cycle: every channel in `chans`, all with the same log time.
fn write_cycle(
    w: &mut RecordingWriter,
    cycle: u64,
    log: u64,
    chans: &[usize],
    specs: &[ChannelSpec],
    out: &mut Vec<Msg>,
) {
    for &ch in chans {
        let data = payload(cycle, ch);
        let publish = log + ch as u64;
        w.write(ch, log, publish, &data).unwrap();
        out.push(Msg {
            topic: specs[ch].topic.clone(),
            log,
            publish,
            data,
        });
    }
}

fn config(dir: &Path, prefix: &str) -> WriterConfig {
    WriterConfig {
        dir: dir.to_path_buf(),
        file_prefix: prefix.to_owned(),
        compression: Compression::Zstd,
        chunk_bytes: 4096,
        chunk_max_ns: 10 * S,
        max_file_bytes: u64::MAX,
        max_file_ns: u64::MAX,
        disk_budget_bytes: u64::MAX,
        retention_ns: None,
        fsync: false,
    }
}

fn collect(
    it: impl Iterator<Item = Result<shield_recording::RawMessage, RecordingError>>,
) -> Vec<Msg> {
    it.map(|m| {
        let m = m.unwrap();
        Msg {
            topic: m.topic.to_string(),
            log: m.log_time_ns,
            publish: m.publish_time_ns,
            data: m.data,
        }
    })
    .collect()
}

fn mcap_files(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".mcap"))
        .collect();
    names.sort();
    names
}

#[test]
fn round_trip_all_compressions() {
    let specs = channels();
    for compression in [Compression::Zstd, Compression::Lz4, Compression::None] {
        let tmp = TempDir::new(&format!("roundtrip-{compression:?}"));
        let mut cfg = config(tmp.path(), "bb");
        cfg.compression = compression;
        cfg.fsync = compression == Compression::Lz4; // exercise the sync path once
        let mut w = RecordingWriter::create(cfg, &specs, &metadata(), "run1").unwrap();
        let mut expected = Vec::new();
        for cycle in 0..1500 {
            // Three messages per cycle share one log time; their order must survive.
            let chans: &[usize] = if cycle % 5 == 0 { &[0, 1, 2] } else { &[1, 0] };
            write_cycle(
                &mut w,
                cycle,
                1_000 + cycle * MS,
                chans,
                &specs,
                &mut expected,
            );
        }
        let mut end = BTreeMap::new();
        end.insert("reason".to_owned(), "operator stop".to_owned());
        w.write_metadata("shield.end", &end).unwrap();
        let stats = w.finish().unwrap();
        assert_eq!(stats.messages, expected.len() as u64);
        assert_eq!(stats.files_started, 1);
        let path = tmp.path().join("bb-run1-00000.mcap");
        assert_eq!(stats.current_file, path);
        assert_eq!(stats.bytes_written, fs::metadata(&path).unwrap().len());

        let set = RecordingSet::open(&path).unwrap();
        assert_eq!(set.files.len(), 1);
        let f = &set.files[0];
        assert!(f.complete, "{compression:?}: {:?}", f.truncation);
        assert!(!set.truncated());
        assert!(
            f.chunk_count() > 10,
            "{compression:?}: want many chunks, got {}",
            f.chunk_count()
        );
        assert_eq!((f.run_id.as_str(), f.index), ("run1", 0));
        let names: Vec<&str> = f.metadata.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(
            names,
            [
                FILE_METADATA_NAME,
                "shield.build",
                "shield.plant",
                "shield.end"
            ]
        );
        assert_eq!(f.metadata[1..3], metadata()[..]);
        assert_eq!(f.metadata_named("shield.end"), Some(&end));
        let file_md = f.metadata_named(FILE_METADATA_NAME).unwrap();
        assert_eq!(file_md["run_id"], "run1");
        assert_eq!(file_md["index"], "0");
        let got_specs: Vec<&ChannelSpec> = f.channels.values().collect();
        assert_eq!(got_specs, specs.iter().collect::<Vec<_>>());

        let mut it = set.messages();
        let got = collect(&mut it);
        assert!(!it.truncated());
        assert_eq!(got.len(), expected.len(), "{compression:?}");
        assert_eq!(got, expected, "{compression:?}");
        assert_eq!(set.time_range(), Some((1_000, 1_000 + 1499 * MS)));

        // Sequence numbers count per channel from 0.
        let seqs: Vec<u32> = set
            .messages()
            .map(|m| m.unwrap())
            .filter(|m| &*m.topic == "/log/text")
            .map(|m| m.sequence)
            .collect();
        assert_eq!(seqs, (0..300).collect::<Vec<u32>>());
    }
}

#[test]
fn open_file_copied_while_writing_yields_closed_chunks_then_drop_finishes() {
    let specs = channels();
    let tmp = TempDir::new("crash-copy");
    let copies = TempDir::new("crash-copy-out");
    let cfg = config(tmp.path(), "bb");
    let chunk_bytes = cfg.chunk_bytes;
    let mut w = RecordingWriter::create(cfg, &specs, &metadata(), "run1").unwrap();
    let path = w.stats().current_file;
    let mut expected = Vec::new();
    let mut copied_at = Vec::new();
    for cycle in 0..3000 {
        write_cycle(&mut w, cycle, cycle * MS, &[0, 1, 2], &specs, &mut expected);
        if cycle % 700 == 350 {
            // What a kill -9 would leave: the bytes the OS has for the file right now.
            let copy = copies.path().join(format!("copy{cycle}.mcap"));
            fs::copy(&path, &copy).unwrap();
            copied_at.push((copy, expected.len()));
        }
    }
    // Smallest message record is 31 + 16 bytes: a chunk holds at most this many messages.
    let max_lost = (chunk_bytes / 47 + 1) as usize;
    for (copy, written) in &copied_at {
        let set = RecordingSet::open(copy).unwrap();
        assert!(set.truncated());
        assert!(!set.files[0].complete);
        assert_eq!(
            set.files[0].metadata[1..],
            metadata()[..],
            "metadata survives"
        );
        let mut it = set.messages();
        let got = collect(&mut it);
        assert!(it.truncated(), "iterator flags the truncation");
        assert_eq!(it.truncated_files(), std::slice::from_ref(copy));
        assert_eq!(
            got[..],
            expected[..got.len()],
            "a prefix of what was written"
        );
        assert!(
            written - got.len() <= max_lost,
            "lost {} messages (more than one chunk)",
            written - got.len()
        );
        assert!(got.len() > *written / 2);
    }
    // Dropping the writer without finish still finishes the file.
    drop(w);
    let set = RecordingSet::open(&path).unwrap();
    assert!(set.files[0].complete);
    assert_eq!(collect(set.messages()), expected);
}

/// Test-side walk of a finished file: (end offset of each chunk record, messages in it).
fn chunk_ends(bytes: &[u8]) -> Vec<(usize, usize)> {
    let mut out: Vec<(usize, usize)> = Vec::new();
    let mut pos = 8;
    loop {
        let op = bytes[pos];
        let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().unwrap()) as usize;
        let end = pos + 9 + len;
        match op {
            0x06 => out.push((end, 0)),
            0x07 => {
                let entries_len = u32::from_le_bytes(bytes[pos + 11..pos + 15].try_into().unwrap());
                out.last_mut().unwrap().1 += entries_len as usize / 16;
            }
            0x0F => return out,
            _ => {}
        }
        pos = end;
    }
}

#[test]
fn truncated_at_many_offsets_yields_exactly_the_complete_chunks() {
    let specs = channels();
    let tmp = TempDir::new("truncate");
    let mut w =
        RecordingWriter::create(config(tmp.path(), "bb"), &specs, &metadata(), "run1").unwrap();
    let mut expected = Vec::new();
    for cycle in 0..300 {
        write_cycle(&mut w, cycle, cycle * MS, &[0, 1, 2], &specs, &mut expected);
    }
    let path = w.finish().unwrap().current_file;
    let bytes = fs::read(&path).unwrap();
    let chunks = chunk_ends(&bytes);
    assert!(chunks.len() > 10);
    assert_eq!(chunks.iter().map(|c| c.1).sum::<usize>(), expected.len());
    let expected_at = |cut: usize| -> usize {
        chunks
            .iter()
            .filter(|(end, _)| *end <= cut)
            .map(|(_, n)| n)
            .sum()
    };

    // Every 97 bytes from the start of the second-to-last chunk to the end of the file (this
    // covers the last two chunks, their message indexes and the summary), every 509 bytes
    // over the rest, and the first 64 offsets.
    let last_two_start = chunks[chunks.len() - 3].0;
    let mut cuts: Vec<usize> = (0..64).collect();
    cuts.extend((64..last_two_start).step_by(509));
    cuts.extend((last_two_start - 1..bytes.len()).step_by(97));
    cuts.extend(chunks.iter().flat_map(|(end, _)| [end - 1, *end, end + 1]));
    cuts.retain(|&c| c < bytes.len());

    let cut_path = tmp.path().join("cut.mcap");
    let mut previous = 0;
    cuts.sort_unstable();
    for cut in cuts {
        fs::write(&cut_path, &bytes[..cut]).unwrap();
        let set = RecordingSet::open(&cut_path)
            .unwrap_or_else(|e| panic!("cut at {cut}: open failed: {e}"));
        assert!(set.truncated(), "cut at {cut}");
        let mut it = set.messages();
        let got = collect(&mut it);
        assert!(it.truncated(), "cut at {cut}: not flagged");
        let want = expected_at(cut);
        assert_eq!(got.len(), want, "cut at {cut}");
        assert_eq!(got[..], expected[..want], "cut at {cut}");
        assert!(want >= previous);
        previous = want;
        // The seek falls back to the reconstructed index and stays consistent with the prefix.
        let t = 200 * MS;
        let brute = got
            .iter()
            .filter(|m| m.topic == "/plant/measurement" && m.log <= t)
            .map(|m| m.log)
            .max();
        assert_eq!(
            set.latest_at_or_before("/plant/measurement", t).unwrap(),
            brute,
            "cut {cut}"
        );
    }
    assert_eq!(
        previous,
        expected.len(),
        "a cut in the summary keeps every chunk"
    );
}

#[test]
fn chunk_max_ns_bounds_what_an_unfinished_file_loses() {
    let specs = channels();
    let tmp = TempDir::new("chunk-age");
    let mut cfg = config(tmp.path(), "bb");
    cfg.chunk_bytes = u64::MAX;
    cfg.chunk_max_ns = S;
    let mut w = RecordingWriter::create(cfg, &specs, &[], "run1").unwrap();
    let mut expected = Vec::new();
    // 5 s of 1 kHz cycles.
    for cycle in 0..5000 {
        write_cycle(&mut w, cycle, cycle * MS, &[0, 1], &specs, &mut expected);
    }
    let newest = 4999 * MS;
    let copy = tmp.path().join("copy.mcap");
    fs::copy(w.stats().current_file, &copy).unwrap();
    let set = RecordingSet::open(&copy).unwrap();
    assert!(set.truncated());
    let got = collect(set.messages());
    assert_eq!(got[..], expected[..got.len()]);
    let older = expected.iter().filter(|m| m.log + S <= newest).count();
    assert!(
        got.len() >= older,
        "{} messages on disk, {older} are older than 1 s",
        got.len()
    );
    assert!(got.len() < expected.len(), "the open chunk is not on disk");
    assert!(set.files[0].chunk_count() >= 4);
    w.finish().unwrap();
}

#[test]
fn rotation_by_size_gives_self_contained_files() {
    let specs = channels();
    let tmp = TempDir::new("rotate-size");
    let mut cfg = config(tmp.path(), "bb");
    cfg.compression = Compression::Lz4;
    cfg.chunk_bytes = 8192;
    cfg.max_file_bytes = 64 * 1024;
    let mut w = RecordingWriter::create(cfg, &specs, &metadata(), "run7").unwrap();
    let mut expected = Vec::new();
    for cycle in 0..12_000 {
        write_cycle(&mut w, cycle, cycle * MS, &[0, 1], &specs, &mut expected);
        if w.rotation_due() {
            w.rotate().unwrap();
            // The caller's state snapshot goes first into the new file.
            write_cycle(&mut w, cycle, cycle * MS, &[2], &specs, &mut expected);
        }
    }
    let stats = w.finish().unwrap();
    let names = mcap_files(tmp.path());
    assert!(names.len() >= 5, "{names:?}");
    assert_eq!(names.len() as u64, stats.files_started);
    for (i, name) in names.iter().enumerate() {
        assert_eq!(name, &format!("bb-run7-{i:05}.mcap"));
        let path = tmp.path().join(name);
        let size = fs::metadata(&path).unwrap().len();
        assert!(size <= 64 * 1024 + 8192 + 4096, "{name}: {size} bytes");
        // Each file alone: metadata, channels and decodable messages.
        let alone = RecordingSet::open(&path).unwrap();
        let f = &alone.files[0];
        assert!(f.complete);
        assert_eq!(f.index, i as u32);
        assert_eq!(f.metadata[1..], metadata()[..]);
        assert_eq!(
            f.metadata_named(FILE_METADATA_NAME).unwrap()["index"],
            i.to_string()
        );
        assert_eq!(f.channels.len(), 3);
        let msgs = collect(alone.messages());
        assert!(!msgs.is_empty());
        if i > 0 {
            assert_eq!(msgs[0].topic, "/log/text", "snapshot first in {name}");
        }
    }
    let set = RecordingSet::open(tmp.path()).unwrap();
    assert_eq!(set.files.len(), names.len());
    assert_eq!(collect(set.messages()), expected);

    // messages_from across files, without reading the chunks before t.
    let total_chunks: usize = set.files.iter().map(|f| f.chunk_count()).sum();
    let t = 9_000 * MS + 1;
    let before = set.chunks_decompressed();
    let from = collect(set.messages_from(t));
    let want: Vec<Msg> = expected.iter().filter(|m| m.log >= t).cloned().collect();
    assert_eq!(from, want);
    let used = (set.chunks_decompressed() - before) as usize;
    assert!(
        used * 2 < total_chunks,
        "decompressed {used} of {total_chunks} chunks"
    );
}

#[test]
fn rotation_by_time() {
    let specs = channels();
    let tmp = TempDir::new("rotate-time");
    let mut cfg = config(tmp.path(), "bb");
    cfg.max_file_ns = S;
    let mut w = RecordingWriter::create(cfg, &specs, &metadata(), "run1").unwrap();
    let mut expected = Vec::new();
    for cycle in 0..4500 {
        write_cycle(&mut w, cycle, cycle * MS, &[0], &specs, &mut expected);
        if w.rotation_due() {
            w.rotate().unwrap();
        }
    }
    w.finish().unwrap();
    let set = RecordingSet::open(tmp.path()).unwrap();
    let ranges: Vec<(u64, u64)> = set.files.iter().map(|f| f.time_range.unwrap()).collect();
    assert_eq!(
        ranges,
        [
            (0, 1000 * MS),
            (1001 * MS, 2001 * MS),
            (2002 * MS, 3002 * MS),
            (3003 * MS, 4003 * MS),
            (4004 * MS, 4499 * MS)
        ]
    );
    for f in &set.files {
        assert!(f.complete);
        assert_eq!(f.metadata[1..], metadata()[..]);
    }
    assert_eq!(set.time_range(), Some((0, 4499 * MS)));
    assert_eq!(collect(set.messages()), expected);
    let from = collect(set.messages_from(2500 * MS));
    assert_eq!(
        from,
        expected
            .iter()
            .filter(|m| m.log >= 2500 * MS)
            .cloned()
            .collect::<Vec<_>>()
    );
}

#[test]
fn disk_budget_deletes_oldest_files_of_the_prefix_only() {
    let specs = channels();
    let tmp = TempDir::new("budget");
    let dir = tmp.path();
    // Another prefix and an unrelated file: never touched.
    fs::write(dir.join("other-x-00000.mcap"), vec![7u8; 100_000]).unwrap();
    fs::write(dir.join("notes.txt"), b"keep me").unwrap();

    // An earlier run of the same prefix.
    let mut cfg = config(dir, "bb");
    cfg.compression = Compression::None;
    let mut old = RecordingWriter::create(cfg.clone(), &specs, &[], "old").unwrap();
    let mut sink = Vec::new();
    for cycle in 0..500 {
        write_cycle(&mut old, cycle, cycle * MS, &[0, 1], &specs, &mut sink);
    }
    let old_stats = old.finish().unwrap();
    let old_path = old_stats.current_file.clone();
    assert!(old_stats.bytes_written > 50_000 && old_stats.bytes_written < 100_000);

    cfg.max_file_bytes = 40_000;
    cfg.disk_budget_bytes = 150_000;
    let mut w = RecordingWriter::create(cfg.clone(), &specs, &[], "new").unwrap();
    assert_eq!(
        w.stats().files_deleted,
        0,
        "old run fits the budget at create"
    );
    let mut cycle = 0;
    while w.stats().files_started < 8 || !w.rotation_due() {
        write_cycle(&mut w, cycle, cycle * MS, &[0, 1], &specs, &mut sink);
        cycle += 1;
        if w.rotation_due() && w.stats().files_started < 8 {
            w.rotate().unwrap();
        }
    }
    let stats = w.finish().unwrap();
    assert_eq!(stats.files_started, 8);
    assert!(
        !old_path.exists(),
        "the oldest file (earlier run) goes first"
    );
    let remaining: Vec<String> = mcap_files(dir)
        .into_iter()
        .filter(|n| n.starts_with("bb-"))
        .collect();
    assert!(remaining.len() >= 2 && remaining.len() < 8, "{remaining:?}");
    // The newest files are kept, contiguous up to the last one.
    let first_kept = 8 - remaining.len();
    let want: Vec<String> = (first_kept..8)
        .map(|i| format!("bb-new-{i:05}.mcap"))
        .collect();
    assert_eq!(remaining, want);
    let deleted_files = 1 + first_kept as u64;
    assert_eq!(stats.files_deleted, deleted_files);
    let remaining_bytes: u64 = remaining
        .iter()
        .map(|n| fs::metadata(dir.join(n)).unwrap().len())
        .sum();
    assert_eq!(
        stats.bytes_deleted,
        old_stats.bytes_written + stats.bytes_written - remaining_bytes
    );
    // At the last start the total fitted; the last file grew by at most one file since.
    assert!(remaining_bytes <= cfg.disk_budget_bytes + cfg.max_file_bytes + 8192);
    assert_eq!(
        fs::read(dir.join("other-x-00000.mcap")).unwrap(),
        vec![7u8; 100_000]
    );
    assert_eq!(fs::read(dir.join("notes.txt")).unwrap(), b"keep me");

    // At create, old files count against the budget too.
    cfg.disk_budget_bytes = 1;
    let third = RecordingWriter::create(cfg, &specs, &[], "third").unwrap();
    assert_eq!(third.stats().files_deleted, remaining.len() as u64);
    assert_eq!(
        mcap_files(dir),
        ["bb-third-00000.mcap", "other-x-00000.mcap"]
    );
    third.finish().unwrap();
}

#[test]
fn retention_deletes_files_older_than_the_limit() {
    let specs = channels();
    let tmp = TempDir::new("retention");
    let dir = tmp.path();
    let mut cfg = config(dir, "rt");
    cfg.max_file_ns = S;
    cfg.retention_ns = Some(2 * S);
    let mut w = RecordingWriter::create(cfg.clone(), &specs, &[], "run1").unwrap();
    let mut sink = Vec::new();
    for cycle in 0..6000 {
        write_cycle(&mut w, cycle, cycle * MS, &[0], &specs, &mut sink);
        if w.rotation_due() {
            w.rotate().unwrap();
        }
    }
    let stats = w.finish().unwrap();
    // Files end at 1.000, 2.001, 3.002, 4.003, 5.004, 5.999 s; the last rotation (newest
    // message 5.004 s) deletes those ending before 3.004 s.
    assert_eq!(stats.files_started, 6);
    assert_eq!(stats.files_deleted, 3);
    assert_eq!(
        mcap_files(dir),
        [
            "rt-run1-00003.mcap",
            "rt-run1-00004.mcap",
            "rt-run1-00005.mcap"
        ]
    );
    assert!(stats.bytes_deleted > 0);

    // At create, the newest existing file is the reference: run "a" (ends at 0.5 s) is more
    // than 30 s older than run "b" (ends at 100.5 s) and goes; "b" stays.
    let tmp2 = TempDir::new("retention-create");
    let mut cfg2 = config(tmp2.path(), "rt");
    for (run, base) in [("a", 0), ("b", 100 * S)] {
        let mut w = RecordingWriter::create(cfg2.clone(), &specs, &[], run).unwrap();
        for cycle in 0..500 {
            write_cycle(&mut w, cycle, base + cycle * MS, &[0], &specs, &mut sink);
        }
        w.finish().unwrap();
    }
    cfg2.retention_ns = Some(30 * S);
    let c = RecordingWriter::create(cfg2, &specs, &[], "c").unwrap();
    assert_eq!(c.stats().files_deleted, 1);
    assert_eq!(
        mcap_files(tmp2.path()),
        ["rt-b-00000.mcap", "rt-c-00000.mcap"]
    );
    c.finish().unwrap();
}

#[test]
fn seek_uses_the_indexes_not_a_scan() {
    let specs = channels();
    let tmp = TempDir::new("seek");
    let mut w =
        RecordingWriter::create(config(tmp.path(), "bb"), &specs, &metadata(), "run1").unwrap();
    let mut expected = Vec::new();
    for cycle in 0..20_000 {
        let chans: &[usize] = if cycle % 10 == 3 { &[0, 1, 2] } else { &[0, 2] };
        write_cycle(&mut w, cycle, cycle * MS, chans, &specs, &mut expected);
    }
    let path = w.finish().unwrap().current_file;
    let set = RecordingSet::open(&path).unwrap();
    let chunks = set.files[0].chunk_count();
    assert!(chunks > 200, "{chunks} chunks");
    assert_eq!(
        set.chunks_decompressed(),
        0,
        "opening a complete file decompresses nothing"
    );

    let topic = "/plant/measurement";
    let brute = |t: u64| {
        expected
            .iter()
            .filter(|m| m.topic == topic && m.log <= t)
            .map(|m| m.log)
            .max()
    };
    let queries: Vec<u64> = [
        0,
        2 * MS,
        3 * MS,
        3 * MS + 1,
        12 * MS,
        9_999 * MS,
        10_013 * MS,
    ]
    .into_iter()
    .chain((0..40).map(|i| i * 517 * MS + i * 7))
    .chain([19_999 * MS, 19_993 * MS, 25_000 * MS, u64::MAX])
    .collect();
    for &t in &queries {
        assert_eq!(
            set.latest_at_or_before(topic, t).unwrap(),
            brute(t),
            "t = {t}"
        );
    }
    assert_eq!(set.chunks_decompressed(), 0, "seeks decompress no chunk");
    let indexes = set.message_indexes_read();
    assert!(
        indexes <= 2 * queries.len() as u64,
        "{indexes} message indexes read for {} seeks",
        queries.len()
    );
    assert_eq!(
        set.latest_at_or_before("/no/such/topic", 5 * S).unwrap(),
        None
    );

    // Fetching the message itself decompresses exactly one chunk.
    let m = set
        .latest_message_at_or_before(topic, 10_017 * MS)
        .unwrap()
        .unwrap();
    assert_eq!(set.chunks_decompressed(), 1);
    let want = expected
        .iter()
        .rfind(|e| e.topic == topic && e.log <= 10_017 * MS)
        .unwrap();
    assert_eq!((m.log_time_ns, &m.data), (want.log, &want.data));
    assert_eq!(
        set.latest_message_at_or_before(topic, 2 * MS).unwrap(),
        None
    );

    // messages_from starts at the first chunk that can hold t.
    let before = set.chunks_decompressed();
    let t = 15_000 * MS;
    let from = collect(set.messages_from(t));
    assert_eq!(
        from,
        expected
            .iter()
            .filter(|m| m.log >= t)
            .cloned()
            .collect::<Vec<_>>()
    );
    let used = set.chunks_decompressed() - before;
    assert!(
        used as usize <= chunks / 4 + 2,
        "{used} of {chunks} chunks decompressed"
    );
}

#[test]
fn directory_with_two_runs_is_refused_unless_one_is_chosen() {
    let specs = channels();
    let tmp = TempDir::new("two-runs");
    let mut expected = BTreeMap::new();
    for run in ["alpha", "beta"] {
        let mut w = RecordingWriter::create(config(tmp.path(), "bb"), &specs, &[], run).unwrap();
        let mut msgs = Vec::new();
        for cycle in 0..100 {
            write_cycle(&mut w, cycle, cycle * MS, &[0], &specs, &mut msgs);
        }
        w.finish().unwrap();
        expected.insert(run, msgs);
    }
    let err = RecordingSet::open(tmp.path()).unwrap_err();
    let text = err.to_string();
    assert!(matches!(err, RecordingError::SeveralRuns { .. }), "{text}");
    assert!(text.contains("alpha") && text.contains("beta"), "{text}");
    assert!(text.contains(&tmp.path().display().to_string()), "{text}");

    let beta = RecordingSet::open_run(tmp.path(), "beta").unwrap();
    assert_eq!(beta.files.len(), 1);
    assert_eq!(beta.files[0].run_id, "beta");
    assert_eq!(collect(beta.messages()), expected["beta"]);
    let err = RecordingSet::open_run(tmp.path(), "gamma").unwrap_err();
    assert!(err.to_string().contains("gamma"), "{err}");
}

#[test]
fn errors_name_the_file() {
    let specs = channels();
    let tmp = TempDir::new("errors");
    let junk = tmp.path().join("junk.mcap");
    fs::write(&junk, b"definitely not an mcap file").unwrap();
    let err = RecordingSet::open(&junk).unwrap_err();
    assert!(
        err.to_string().contains(&junk.display().to_string()),
        "{err}"
    );

    let mut w = RecordingWriter::create(config(tmp.path(), "bb"), &specs, &[], "r").unwrap();
    let err = w.write(3, 0, 0, b"x").unwrap_err();
    assert!(err.to_string().contains("bb-r-00000.mcap"), "{err}");
    // A second writer of the same run does not overwrite the first one's file.
    let err = RecordingWriter::create(config(tmp.path(), "bb"), &specs, &[], "r").unwrap_err();
    assert!(err.to_string().contains("bb-r-00000.mcap"), "{err}");
    let err = RecordingWriter::create(config(tmp.path(), "b-b"), &specs, &[], "r").unwrap_err();
    assert!(matches!(err, RecordingError::Config { .. }), "{err}");
    w.finish().unwrap();

    // An empty file (created, nothing reached the disk) is a truncated recording, not an error.
    let empty = tmp.path().join("bb-e-00000.mcap");
    fs::write(&empty, b"").unwrap();
    let set = RecordingSet::open(&empty).unwrap();
    assert!(set.truncated());
    assert_eq!(set.messages().count(), 0);
}
