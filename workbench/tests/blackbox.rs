#![allow(clippy::unwrap_used)] // a panic in a test is a failed test
//! The black box on simulated time: a run with every kind of trouble
//! (timing jitter, a ground step, NaN and schema bursts, a plant restart, a
//! lost link, a controller stall, operator setpoints) is recorded through
//! the same writer as the service, replays bit for bit from its start and
//! from any snapshot, exports the `run --record` CSV, and a recording that
//! was altered or cut off is reported as such.

use std::path::{Path, PathBuf};

use rt_controller::blackbox::reader::{Item, Recording};
use rt_controller::blackbox::{Channel, TOPICS, channels};
use rt_controller::config::Config;
use rt_controller::scenario::apply;
use rt_controller::setup::program_config;
use rt_controller::sim::SimResult;
use shield_program::{Injected, Injection};
use shield_protocol::ThrustCommand;
use shield_recording::{RecordingSet, RecordingWriter};
use shield_scenario::Scenario;
use shield_workbench::blackbox::export::export_csv;
use shield_workbench::blackbox::replay::{verify, what_if_open_loop};
use shield_workbench::blackbox::sim::simulate_recorded;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("shield-bb-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

const SNAPSHOT_EVERY_S: f64 = 0.5;

/// 12 s of the industrial-PC scenario (jitter, a ground step) with link
/// and plant faults injected and two setpoint changes, recorded in `dir`.
fn troubled_run(dir: &Path, max_file_mb: f64) -> SimResult {
    let mut cfg = Config::embedded_default();
    cfg.recording.snapshot_every_s = SNAPSHOT_EVERY_S;
    cfg.recording.max_file_bytes = (max_file_mb * 1024.0 * 1024.0) as u64;
    cfg.recording.disk_budget_bytes = 1 << 34;
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../config/scenarios/industrial-pc-timing.toml");
    let s = Scenario::load(&path).unwrap();
    let applied = apply(&cfg, &s, &path.display().to_string()).unwrap();
    let spec = rt_controller::sim::SimSpec {
        duration_s: 12.0,
        ..applied.spec()
    };
    let h = spec.period_s;
    let tick = |t: f64| (t / h).round() as u64;
    let mut events = applied.run_events(h);
    let inj = |t: f64, n: u64, what| Injection {
        from_tick: tick(t),
        ticks: n,
        what,
    };
    events.injections.extend([
        inj(2.0, 20, Injected::NanX1),
        inj(3.0, 5, Injected::Schema { version: 99 }),
        inj(4.0, 400, Injected::PlantRestart),
        inj(6.5, 200, Injected::Lost),
        inj(8.0, 6, Injected::ControllerStall),
        inj(9.0, 3, Injected::Reordered),
    ]);
    events.injections.sort_by_key(|i| i.from_tick);
    events
        .setpoints
        .extend([(tick(5.5), 0.0008), (tick(10.0), 0.001)]);
    events.setpoints.sort_by_key(|s| s.0);
    let scenario_toml = applied.scenario.to_toml();
    let to = shield_workbench::blackbox::sim::RecordTo {
        dir,
        scenario_toml: &scenario_toml,
    };
    simulate_recorded(&applied.cfg, &spec, &events, |_| {}, Some(to)).unwrap()
}

#[test]
fn a_troubled_run_replays_bit_for_bit_from_its_start_and_from_any_snapshot() {
    let dir = tmp("replay");
    let r = troubled_run(&dir, 256.0);
    assert!(
        r.metrics.safe_state_entries >= 2,
        "the injected faults should have tripped the law: {}",
        r.metrics.safe_state_entries
    );
    let rec = Recording::open(&dir).unwrap();
    assert_eq!(rec.info.kind, "simulate");
    let end = rec.end.unwrap();
    assert!(end.complete());
    // Every cycle the loop executed is in the recording.
    assert_eq!(end.cycles, r.ticks - r.skipped_deadlines);
    let v = verify(&rec, None, None).unwrap();
    assert!(v.divergence.is_none(), "{:?}", v.divergence);
    assert_eq!(v.cycles, end.cycles);
    assert!(v.complete(), "{v:?}");
    let snapshots = (12.0 / SNAPSHOT_EVERY_S) as u64;
    assert!(
        v.snapshots_matched + 1 >= snapshots - 1,
        "{} of ~{snapshots} snapshots matched",
        v.snapshots_matched
    );
    // The requests and their answers are in it.
    let mut requests = 0;
    let mut measurements = 0;
    for item in rec.items() {
        if let Item::Cycle(c) = item.unwrap() {
            requests += c.requests.len();
            measurements += usize::from(c.measurement.is_some());
            assert!(c.is_whole());
        }
    }
    assert_eq!(requests, 2);
    assert!(measurements as u64 > end.cycles / 2);
    assert!(
        (measurements as u64) < end.cycles,
        "the lost link left no gap"
    );
    // Exactly at a snapshot's time: the cycle it follows is not "missing".
    let snap_t: Vec<f64> = rec
        .items()
        .filter_map(|i| match i.unwrap() {
            Item::Snapshot(s) if s.after_executed > 0 => {
                Some(rec.t_of(rec.info.log_time(s.deadline_ns)))
            }
            _ => None,
        })
        .collect();
    for &t in [snap_t[3], snap_t[snap_t.len() / 2]].iter() {
        let v = verify(&rec, Some(t), None).unwrap();
        assert!(v.bit_identical() && v.complete(), "from {t}: {v:?}");
    }
    // From any snapshot: the replay starts there and matches to the end.
    for from in [0.3, 4.2, 6.6, 8.001, 11.9] {
        let v = verify(&rec, Some(from), None).unwrap();
        assert!(v.bit_identical(), "from {from}: {:?}", v.divergence);
        let (a, _) = v.span_s.unwrap();
        assert!(
            a >= from - 1e-9 && a < from + 0.01,
            "from {from}: started at {a}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_directory_of_several_runs_is_opened_run_by_run() {
    let dir = tmp("runs");
    troubled_run(&dir, 256.0);
    troubled_run(&dir, 256.0);
    let e = Recording::open(&dir).unwrap_err().to_string();
    assert!(
        e.contains("several recording runs") && e.contains("--run"),
        "{e}"
    );
    let runs: std::collections::BTreeSet<String> = RecordingSet::open_run(&dir, "none")
        .err()
        .map(|_| ())
        .into_iter()
        .flat_map(|_| {
            std::fs::read_dir(&dir)
                .unwrap()
                .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
                .filter_map(|n| {
                    let n = n.strip_suffix(".mcap")?.to_string();
                    let (run, _) = n.strip_prefix("shield_sim-")?.rsplit_once('-')?;
                    Some(run.to_string())
                })
                .collect::<Vec<_>>()
        })
        .collect();
    assert_eq!(runs.len(), 2, "{runs:?}");
    for run in &runs {
        let rec = Recording::open_run(&dir, run).unwrap();
        let v = verify(&rec, None, None).unwrap();
        assert!(v.bit_identical() && v.complete(), "{run}: {v:?}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn rotated_files_each_replay_alone_and_together() {
    let dir = tmp("rotate");
    troubled_run(&dir, 1.0);
    let set = RecordingSet::open(&dir).unwrap();
    assert!(set.files.len() >= 3, "{} files", set.files.len());
    let rec = Recording::open(&dir).unwrap();
    let all = verify(&rec, None, None).unwrap();
    assert!(all.bit_identical() && all.complete(), "{all:?}");
    // A later file alone: it starts with a snapshot and replays.
    let f = &set.files[set.files.len() / 2].path;
    let one = Recording::open(f).unwrap();
    let v = verify(&one, None, None).unwrap();
    assert!(v.bit_identical(), "{}: {:?}", f.display(), v.divergence);
    assert_eq!(v.before_snapshot, 0);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Copy a recording file, changing the thrust of executed cycle `at` by
/// one unit in the last place, and leaving out the cycles in `skip`.
fn tampered_copy(src: &Path, dst_dir: &Path, at: u64, skip: std::ops::Range<u64>) {
    let set = RecordingSet::open(src).unwrap();
    let file = &set.files[0];
    let meta: Vec<_> = file
        .metadata
        .iter()
        .filter(|(n, _)| n != shield_recording::FILE_METADATA_NAME)
        .cloned()
        .collect();
    let mut cfg = rt_controller::blackbox::writer::writer_config(
        &Config::embedded_default().recording,
        dst_dir,
        "tampered",
    );
    cfg.max_file_bytes = u64::MAX / 4;
    let mut w = RecordingWriter::create(cfg, &channels(), &meta, "x").unwrap();
    let mut executed = 0;
    for m in set.messages() {
        let m = m.unwrap();
        let ch = Channel::of_topic(&m.topic).unwrap();
        let mut data = m.data.clone();
        if ch == Channel::Tick {
            executed = shield_protocol::RecordedTick::decode_cdr(&data)
                .unwrap()
                .executed;
        }
        if skip.contains(&executed) && ch != Channel::Snapshot {
            continue;
        }
        if ch == Channel::Command && executed == at {
            let mut c = ThrustCommand::decode_cdr(&data).unwrap();
            c.f_u_n = f64::from_bits(c.f_u_n.to_bits() + 1);
            data.clear();
            c.encode_cdr(&mut data);
        }
        w.write(ch as usize, m.log_time_ns, m.publish_time_ns, &data)
            .unwrap();
    }
    w.finish().unwrap();
}

#[test]
fn an_altered_command_is_the_first_divergence_and_a_cut_off_file_is_incomplete() {
    let dir = tmp("tamper");
    troubled_run(&dir, 256.0);
    let bad = tmp("tamper-out");
    tampered_copy(&dir, &bad, 7_777, 0..0);
    let rec = Recording::open(&bad).unwrap();
    let v = verify(&rec, None, None).unwrap();
    let d = v.divergence.expect("the altered command was not found");
    assert_eq!(d.executed, 7_777);
    assert_eq!(d.fields.len(), 1, "{:?}", d.fields);
    assert!(
        d.fields[0].starts_with("command.f_u_n: recorded"),
        "{:?}",
        d.fields
    );

    // Cycles the recorder lost: a gap, resynchronised at the next snapshot,
    // bit for bit elsewhere, and not complete.
    let gap = tmp("gap");
    tampered_copy(&dir, &gap, 0, 5_000..5_010);
    let v = verify(&Recording::open(&gap).unwrap(), None, None).unwrap();
    assert!(v.divergence.is_none(), "{:?}", v.divergence);
    assert_eq!(v.gaps, vec![(5_000, 10)], "{v:?}");
    assert!(v.before_snapshot > 0 && !v.complete(), "{v:?}");
    let _ = std::fs::remove_dir_all(&gap);

    // Cut the file at 60 %: what is left replays, and says it is not whole.
    let set = RecordingSet::open(&dir).unwrap();
    let src = &set.files[0].path;
    let bytes = std::fs::read(src).unwrap();
    let cut = tmp("cut");
    let cut_file = cut.join(src.file_name().unwrap());
    std::fs::write(&cut_file, &bytes[..bytes.len() * 6 / 10]).unwrap();
    let rec = Recording::open(&cut_file).unwrap();
    assert!(rec.end.is_none());
    let v = verify(&rec, None, None).unwrap();
    assert!(v.bit_identical(), "{:?}", v.divergence);
    assert!(v.cycles > 3000, "only {} cycles survived the cut", v.cycles);
    assert!(rec.set.truncated());
    for d in [dir, bad, cut] {
        let _ = std::fs::remove_dir_all(d);
    }
}

#[test]
fn export_writes_the_run_csv_columns_between_two_times() {
    let dir = tmp("export");
    troubled_run(&dir, 256.0);
    let rec = Recording::open(&dir).unwrap();
    let csv = dir.join("out.csv");
    let r = export_csv(&rec, &csv, Some(3.0), Some(5.0)).unwrap();
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    let header = lines.next().unwrap();
    assert!(header.starts_with("t,x1,x2,z,x1d,x2d,f_u,"), "{header}");
    assert!(header.ends_with(",seq,wake_latency_ns,compute_ns,overruns,valid_lag_ns"));
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len() as u64, r.rows);
    // 2 s of cycles (a few skipped by the jitter's stalls).
    assert!((1900..=2001).contains(&rows.len()), "{}", rows.len());
    let cols = header.split(',').count();
    assert!(rows.iter().all(|r| r.len() == cols));
    let t: Vec<f64> = rows.iter().map(|r| r[0].parse().unwrap()).collect();
    assert!(t[0] >= 3.0 && t[0] < 3.01 && *t.last().unwrap() <= 5.0);
    // The schema burst at 3 s put the controller in a safe state with a reason.
    let safe = header.split(',').position(|c| c == "safe").unwrap();
    assert!(
        rows.iter()
            .any(|r| r[safe] == "1" && !r[safe + 1].is_empty())
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_what_if_with_the_recorded_configuration_sends_the_recorded_thrust() {
    let dir = tmp("whatif");
    troubled_run(&dir, 256.0);
    let rec = Recording::open(&dir).unwrap();
    // The recorded configuration itself, through the what-if path: no
    // difference anywhere (the simulation's scenario set the recorded
    // configuration, so read it back from the recording).
    let cfg = Config::parse(&rec.info.config_toml, "<recorded>").unwrap();
    assert_eq!(
        program_config(&cfg, cfg.cycle.period_s).period_ns,
        rec.info.period_ns
    );
    let first = rec
        .items()
        .find_map(|i| match i.unwrap() {
            Item::Snapshot(s) => Some(s),
            Item::Cycle(_) => None,
        })
        .unwrap();
    let mut pc = *first.program.config();
    let p = what_if_open_loop(&rec, pc, None).unwrap();
    assert!(p.len() > 10_000);
    assert!(
        p.iter()
            .all(|p| p.what_if_f_u_n.to_bits() == p.recorded_f_u_n.to_bits())
    );
    // Other gains: a different thrust, still finite and in range.
    pc.controller.gains.c1 *= 1.5;
    let p = what_if_open_loop(&rec, pc, None).unwrap();
    assert!(p.iter().any(|p| p.what_if_f_u_n != p.recorded_f_u_n));
    let p_max = pc.controller.interlock.p_max_n;
    assert!(
        p.iter().all(|p| p.what_if_f_u_n.is_finite()
            && p.what_if_f_u_n > 0.0
            && p.what_if_f_u_n <= p_max)
    );
    let _ = TOPICS;
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_closed_loop_what_if_on_a_right_model_reproduces_the_recorded_thrust() {
    use shield_workbench::blackbox::whatif::{
        load_profile_of, recorded_config, recorded_series, resimulate,
    };
    // A softening ground under the shipped profile (its model right).
    let dir = tmp("closed");
    let cfg = Config::embedded_default();
    let s = Scenario::parse(
        "name = \"softening\"\nduration_s = 20.0\n[load]\nearth_pressure_n = 8.0e6\nramps = [ { t_s = 6.0, duration_s = 6.0, delta_n = -2.0e6 } ]\n",
        "<test>",
    )
    .unwrap();
    let applied = apply(&cfg, &s, "<test>").unwrap();
    let spec = applied.spec();
    let toml = applied.scenario.to_toml();
    simulate_recorded(
        &applied.cfg,
        &spec,
        &applied.run_events(spec.period_s),
        |_| {},
        Some(shield_workbench::blackbox::sim::RecordTo {
            dir: &dir,
            scenario_toml: &toml,
        }),
    )
    .unwrap();
    let rec = Recording::open(&dir).unwrap();
    let recorded = recorded_config(&rec).unwrap();
    assert_eq!(
        recorded.plant, applied.cfg.plant,
        "the scenario was not recorded"
    );
    let series = recorded_series(&rec, None).unwrap();
    let load = load_profile_of(&series).expect("the load observer is on in the shipped profile");
    let r = resimulate(&recorded, &recorded, &series, load);
    assert_eq!(r.metrics.safe_state_entries, 0);
    // After the start, the re-simulated thrust follows the recorded one.
    let mut worst: f64 = 0.0;
    for row in r.rows.iter().filter(|x| x.t > 3.0) {
        let k = series
            .points
            .partition_point(|p| p.t_s < row.t + series.t_start_s)
            .min(series.points.len() - 1);
        let rel = (row.out.f_u_n - series.points[k].f_u_n).abs() / series.points[k].f_u_n;
        worst = worst.max(rel);
    }
    eprintln!(
        "closed loop vs recording: worst thrust difference {:.2} %",
        worst * 100.0
    );
    assert!(
        worst < 0.03,
        "re-simulated thrust off by {:.1} %",
        worst * 100.0
    );
    let _ = std::fs::remove_dir_all(&dir);
}
