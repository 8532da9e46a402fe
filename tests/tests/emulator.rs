//! The real `plant-emulator` binary over iceoryx2, with this test playing the controller:
//! lockstep physics against the plant crate, the missing-command safe behaviour and a
//! restarted controller, schema refusal, bad config, a second plant source, free running.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::writer::{EntryHandleMut, Writer};
use iceoryx2::prelude::*;
use shield_plant::{ExponentialStep, Integrator, PlantState};
use shield_protocol::{
    Board, CommandMode, EVENT_COMMAND_READY, EVENT_MEASUREMENT_READY, PlantMeasurement, QOS_LATEST,
    SCHEMA_VERSION, SERVICE_COMMAND, SERVICE_MEASUREMENT, ThrustCommand, create_board, create_node,
    measurement_status as st, node_config_with_prefix, open_event, open_pubsub,
};
use system_tests::{Proc, bin, scratch, unique_prefix, wait_for};

/// CLOCK_MONOTONIC in ns (the clock of `t_valid_ns`).
fn mono_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes into the timespec we own.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Removes the domain's persistent node counter when the test ends (after the ports).
struct Domain {
    tag: String,
    config: iceoryx2::config::Config,
}

impl Domain {
    fn new(test: &str) -> Self {
        let tag = unique_prefix(test);
        let config = node_config_with_prefix(&tag).unwrap();
        Self { tag, config }
    }
}

impl Drop for Domain {
    fn drop(&mut self) {
        // SAFETY: the prefix is unique to this test and process; all nodes are gone by now.
        let _ =
            unsafe { iceoryx2::testing::remove_global_mgmt_segment::<ipc::Service>(&self.config) };
    }
}

/// The controller's side of the link, as the test plays it.
struct FakeController {
    entry: EntryHandleMut<ipc::Service, u64, ThrustCommand>,
    _writer: Writer<ipc::Service, u64>,
    _board: Board,
    subscriber: Subscriber<ipc::Service, PlantMeasurement, ()>,
    measurement_ready: Listener<ipc::Service>,
    command_ready: Notifier<ipc::Service>,
    _node: Node<ipc::Service>,
    seq: u64,
    last_seen: u64,
}

impl FakeController {
    /// Create the board; `Err` while the old one still exists.
    fn try_new(domain: &Domain) -> Result<Self, String> {
        let node = create_node(&domain.config, "fake-controller").map_err(|e| e.to_string())?;
        let board = create_board(&node, SERVICE_COMMAND, ThrustCommand::default())
            .map_err(|e| e.to_string())?;
        let writer = board
            .writer_builder()
            .create()
            .map_err(|e| format!("{e:?}"))?;
        let entry = writer
            .entry::<ThrustCommand>(&0)
            .map_err(|e| format!("{e:?}"))?;
        let svc = open_pubsub::<PlantMeasurement>(&node, SERVICE_MEASUREMENT, &QOS_LATEST)
            .map_err(|e| e.to_string())?;
        let subscriber = svc
            .subscriber_builder()
            .create()
            .map_err(|e| format!("{e:?}"))?;
        let measurement_ready = open_event(&node, EVENT_MEASUREMENT_READY)
            .map_err(|e| e.to_string())?
            .listener_builder()
            .create()
            .map_err(|e| format!("{e:?}"))?;
        let command_ready = open_event(&node, EVENT_COMMAND_READY)
            .map_err(|e| e.to_string())?
            .notifier_builder()
            .create()
            .map_err(|e| format!("{e:?}"))?;
        Ok(Self {
            entry,
            _writer: writer,
            _board: board,
            subscriber,
            measurement_ready,
            command_ready,
            _node: node,
            seq: 0,
            last_seen: 0,
        })
    }

    fn new(domain: &Domain) -> Self {
        Self::try_new(domain).unwrap()
    }

    fn send_raw(&mut self, cmd: ThrustCommand) {
        self.entry.update_with_copy(cmd);
        self.command_ready.notify().unwrap();
    }

    /// Write the next command with thrust `f_u_n`; returns its seq.
    fn send(&mut self, f_u_n: f64) -> u64 {
        self.send_at(f_u_n, mono_ns())
    }

    /// Write the next command, valid from `t_valid_ns`; returns its seq.
    fn send_at(&mut self, f_u_n: f64, t_valid_ns: u64) -> u64 {
        self.seq += 1;
        let cmd = ThrustCommand {
            seq: self.seq,
            t_valid_ns,
            answers_measurement_seq: self.last_seen,
            f_u_n,
            schema_version: SCHEMA_VERSION,
            mode: CommandMode::Normal.as_u32(),
        };
        self.send_raw(cmd);
        self.seq
    }

    /// The next measurement newer than the last one seen (the newest if several arrived).
    fn next_measurement(&mut self, timeout: Duration) -> Option<PlantMeasurement> {
        let end = Instant::now() + timeout;
        loop {
            let mut newest = None;
            while let Some(s) = self.subscriber.receive().unwrap() {
                let m = *s.payload();
                if m.seq > self.last_seen {
                    newest = Some(m);
                }
            }
            if let Some(m) = newest {
                self.last_seen = m.seq;
                return Some(m);
            }
            if Instant::now() > end {
                return None;
            }
            let _ = self
                .measurement_ready
                .timed_wait(|_| {}, Duration::from_millis(2));
        }
    }
}

/// config/default.toml with some lines replaced (each `key = ` must occur once).
fn config_with(dir: &Path, name: &str, replace: &[(&str, &str)]) -> PathBuf {
    let text = std::fs::read_to_string(system_tests::workspace_root().join("config/default.toml"))
        .unwrap();
    let mut out = String::new();
    for line in text.lines() {
        let hit = replace
            .iter()
            .find(|(k, _)| line.starts_with(&format!("{k} = ")));
        match hit {
            Some((k, v)) => out.push_str(&format!("{k} = {v}\n")),
            None => {
                out.push_str(line);
                out.push('\n');
            }
        }
    }
    for (k, _) in replace {
        let n = text
            .lines()
            .filter(|l| l.starts_with(&format!("{k} = ")))
            .count();
        assert_eq!(n, 1, "{k} must occur once in default.toml");
    }
    let path = dir.join(name);
    std::fs::write(&path, out).unwrap();
    path
}

/// The emulator process; stopped with SIGTERM when a test ends early, so that a failing
/// test does not leave a killed node's iceoryx2 resources behind.
struct Emu(Proc);

impl std::ops::Deref for Emu {
    type Target = Proc;
    fn deref(&self) -> &Proc {
        &self.0
    }
}

impl std::ops::DerefMut for Emu {
    fn deref_mut(&mut self) -> &mut Proc {
        &mut self.0
    }
}

impl Drop for Emu {
    fn drop(&mut self) {
        if let Ok(None) = self.0.child.try_wait() {
            self.0.signal(libc::SIGTERM);
            let _ = self.0.wait_timeout(Duration::from_secs(2));
        }
    }
}

fn start_emulator(domain: &Domain, dir: &Path, name: &str, args: &[&str]) -> Emu {
    Emu(Proc::start(
        name,
        &bin("plant-emulator"),
        args,
        &[
            ("SHIELD_IPC_PREFIX", domain.tag.as_str()),
            ("RUST_LOG", "info"),
        ],
        dir,
    ))
}

fn stderr_of(dir: &Path, name: &str) -> String {
    std::fs::read_to_string(dir.join(format!("{name}.stderr"))).unwrap_or_default()
}

fn wait_for_log(dir: &Path, name: &str, needle: &str, timeout: Duration) -> bool {
    wait_for(timeout, || {
        stderr_of(dir, name).contains(needle).then_some(())
    })
    .is_some()
}

fn stop(p: &mut Proc, dir: &Path) -> String {
    p.signal(libc::SIGTERM);
    let status = p
        .wait_timeout(Duration::from_secs(5))
        .expect("emulator exits on SIGTERM");
    let log = stderr_of(dir, &p.name);
    assert_eq!(status.code(), Some(0), "{log}");
    log
}

const BASE: u32 = st::SENSOR_OK | st::EMULATED;

#[test]
fn lockstep_physics_matches_the_plant_crate() {
    let domain = Domain::new("lockstep-physics");
    let dir = scratch("emulator-lockstep-physics");
    // A long timeout: a descheduled test must not push the plant into its safe behaviour.
    let cfg_path = config_with(&dir, "emu.toml", &[("command_timeout_s", "5.0")]);
    let cfg = rt_controller::config::Config::load(&cfg_path).unwrap();
    let mut emu = start_emulator(
        &domain,
        &dir,
        "emu",
        &["--config", cfg_path.to_str().unwrap()],
    );
    // The emulator starts first and waits; the controller joins late.
    assert!(
        wait_for_log(
            &dir,
            "emu",
            "waiting for the controller's command board",
            Duration::from_secs(10)
        ),
        "{}",
        stderr_of(&dir, "emu")
    );
    let mut c = FakeController::new(&domain);
    let m = c
        .next_measurement(Duration::from_secs(2))
        .expect("initial measurement (history) for a late controller");
    assert_eq!(
        (m.seq, m.cmd_seq_applied, m.schema_version, m.truth_valid),
        (1, 0, SCHEMA_VERSION, 1)
    );
    assert_eq!(m.status, BASE | st::LOCKSTEP);
    assert_eq!(
        (m.x1_m, m.x2_mps, m.truth_z_m),
        (
            cfg.plant.initial.x1,
            cfg.plant.initial.x2,
            cfg.plant.initial.z
        )
    );

    let p = cfg.plant.params;
    let period = cfg.cycle.period_s;
    let integ = ExponentialStep {
        substeps: (period / cfg.simulate.plant_max_substep_s).ceil() as u32,
    };
    let mut truth: PlantState = cfg.plant.initial;
    let f = 1.28e7;
    let n = 3000u64;
    let rel = |a: f64, b: f64| (a - b).abs() / b.abs().max(1e-15);
    let mut max_rel = 0.0f64;
    let started = Instant::now();
    // Deadlines exactly one period apart: one period of plant time each.
    let t0 = mono_ns();
    let period_ns = (period * 1e9).round() as u64;
    for k in 1..=n {
        let seq = c.send_at(f, t0 + k * period_ns);
        let m = c
            .next_measurement(Duration::from_secs(2))
            .unwrap_or_else(|| panic!("no measurement for command {k}"));
        integ.advance(&p, (k - 1) as f64 * period, &mut truth, f, period);
        assert_eq!(
            (m.seq, m.cmd_seq_applied),
            (seq + 1, seq),
            "one command, one measurement"
        );
        assert_eq!((m.status, m.f_u_applied_n), (BASE | st::LOCKSTEP, f));
        for (a, b) in [
            (m.x1_m, truth.x1),
            (m.x2_mps, truth.x2),
            (m.truth_z_m, truth.z),
        ] {
            max_rel = max_rel.max(rel(a, b));
        }
    }
    let round_trip_us = started.elapsed().as_secs_f64() / n as f64 * 1e6;
    eprintln!(
        "lockstep: {n} commands, mean round trip {round_trip_us:.1} us, final x1 {:.6e} m x2 {:.6e} m/s z {:.6e} m, max relative deviation from shield_plant {max_rel:.2e}",
        truth.x1, truth.x2, truth.z
    );
    assert!(max_rel < 1e-12, "{max_rel:e}");
    // The controller skipped three deadlines: the plant holds the previous
    // thrust over them, then applies the new command for one period.
    let f2 = 1.0e7;
    let seq = c.send_at(f2, t0 + (n + 4) * period_ns);
    let m = c.next_measurement(Duration::from_secs(2)).unwrap();
    assert_eq!(m.cmd_seq_applied, seq);
    assert_eq!(
        m.t_valid_ns,
        t0 + (n + 5) * period_ns,
        "valid at the next deadline"
    );
    let gap = 3.0 * period;
    ExponentialStep {
        substeps: (gap / cfg.simulate.plant_max_substep_s).ceil() as u32,
    }
    .advance(&p, n as f64 * period, &mut truth, f, gap);
    integ.advance(&p, n as f64 * period + gap, &mut truth, f2, period);
    assert!(
        rel(m.x1_m, truth.x1) < 1e-12 && rel(m.x2_mps, truth.x2) < 1e-12,
        "{} vs {}",
        m.x1_m,
        truth.x1
    );
    assert!(truth.x2 > 0.0 && truth.x1 > 0.0);
    // No extra measurement without a command.
    assert!(c.next_measurement(Duration::from_millis(30)).is_none());

    // A non-finite command is rejected: the previous thrust stays, the status says so.
    let bad = c.send(f64::NAN);
    let m = c.next_measurement(Duration::from_secs(2)).unwrap();
    assert_eq!((m.cmd_seq_applied, m.f_u_applied_n), (bad - 1, f2));
    assert_eq!(m.status, BASE | st::LOCKSTEP | st::COMMAND_REJECTED);
    let good = c.send(1.0e7);
    let m = c.next_measurement(Duration::from_secs(2)).unwrap();
    assert_eq!(
        (m.cmd_seq_applied, m.f_u_applied_n, m.status),
        (good, 1.0e7, BASE | st::LOCKSTEP)
    );

    let log = stop(&mut emu, &dir);
    assert!(
        log.contains(&format!(
            "{} measurements published, {} commands applied, 1 rejected, 0 safe-behaviour entries",
            n + 4,
            n + 2
        )),
        "{log}"
    );
}

#[test]
fn missing_commands_give_safe_behaviour_and_a_restarted_controller_is_taken_back() {
    let domain = Domain::new("timeout");
    let dir = scratch("emulator-timeout");
    let cfg = rt_controller::config::Config::embedded_default();
    let timeout_ns = (cfg.emulator.command_timeout_s * 1e9) as u64;
    let safe = cfg.emulator.safe_thrust_n;
    // The controller exists first this time.
    let mut c = FakeController::new(&domain);
    let mut emu = start_emulator(&domain, &dir, "emu", &["--mode", "lockstep"]);
    c.next_measurement(Duration::from_secs(10))
        .expect("initial measurement");
    for _ in 0..100 {
        c.send(1.0e7);
        assert_eq!(
            c.next_measurement(Duration::from_secs(2)).unwrap().status & st::SAFE_BEHAVIOUR,
            0
        );
    }
    let last_cmd_ns = mono_ns();

    // Silence: the emulator must fall back to its holding thrust, publishing on its own.
    let m = wait_for(Duration::from_secs(2), || {
        c.next_measurement(Duration::from_millis(10))
            .filter(|m| m.status & st::SAFE_BEHAVIOUR != 0)
    })
    .expect("SAFE_BEHAVIOUR after the command timeout");
    let detect_ms = (m.t_valid_ns.saturating_sub(last_cmd_ns)) as f64 * 1e-6;
    eprintln!(
        "timeout {} ms: first SAFE_BEHAVIOUR measurement {detect_ms:.1} ms after the last command",
        timeout_ns as f64 * 1e-6
    );
    assert!(m.t_valid_ns >= last_cmd_ns + timeout_ns, "{detect_ms} ms");
    assert!(
        detect_ms < timeout_ns as f64 * 1e-6 + 150.0,
        "{detect_ms} ms"
    );
    assert_eq!(m.f_u_applied_n, safe);
    assert_eq!(
        m.status & st::LOCKSTEP,
        0,
        "not paced by commands in the safe behaviour"
    );
    let seq0 = m.seq;
    std::thread::sleep(Duration::from_millis(200));
    let m = c.next_measurement(Duration::from_secs(1)).unwrap();
    let rate = (m.seq - seq0) as f64 / 0.2;
    eprintln!(
        "safe behaviour: {rate:.0} measurements/s, x2 {:.3e} m/s, f_u {} N",
        m.x2_mps, m.f_u_applied_n
    );
    assert!(rate > 200.0, "keeps publishing in real time: {rate}/s");
    assert_eq!(
        (m.status & st::SAFE_BEHAVIOUR, m.f_u_applied_n),
        (st::SAFE_BEHAVIOUR, safe)
    );
    assert!(
        stderr_of(&dir, "emu").contains("controller lost"),
        "{}",
        stderr_of(&dir, "emu")
    );

    // The controller restarts: the old board goes with it, the new one can be created only
    // once the emulator has released its handles.
    drop(c);
    let t0 = Instant::now();
    let mut c = wait_for(Duration::from_secs(3), || {
        FakeController::try_new(&domain).ok()
    })
    .expect("new board created");
    eprintln!(
        "restarted controller created its board after {:.0} ms",
        t0.elapsed().as_secs_f64() * 1e3
    );
    let t0 = Instant::now();
    let back = wait_for(Duration::from_secs(3), || {
        let seq = c.send(9.0e6);
        // Safe-behaviour measurements keep coming: look for the one that applied `seq`.
        let end = Instant::now() + Duration::from_millis(20);
        while let Some(m) = c.next_measurement(end.saturating_duration_since(Instant::now())) {
            if m.cmd_seq_applied == seq && m.status & st::SAFE_BEHAVIOUR == 0 {
                return Some(m);
            }
        }
        None
    })
    .expect("commands resume: SAFE_BEHAVIOUR clears");
    eprintln!(
        "commands of the restarted controller taken after {:.0} ms",
        t0.elapsed().as_secs_f64() * 1e3
    );
    assert_eq!(
        (back.f_u_applied_n, back.status),
        (9.0e6, BASE | st::LOCKSTEP)
    );
    // Lockstep again: one command, one measurement. (Quiet periods here stay
    // well below the 50 ms command timeout, or the emulator rightly declares
    // the controller lost a second time.)
    while c.next_measurement(Duration::from_millis(5)).is_some() {}
    let seq = c.send(9.0e6);
    let m = c.next_measurement(Duration::from_secs(2)).unwrap();
    assert_eq!(
        (m.seq, m.cmd_seq_applied, m.status),
        (c.last_seen, seq, BASE | st::LOCKSTEP)
    );
    assert!(c.next_measurement(Duration::from_millis(15)).is_none());

    let log = stop(&mut emu, &dir);
    assert!(
        log.contains("controller back") && log.contains("1 safe-behaviour entries"),
        "{log}"
    );
}

#[test]
fn schema_mismatch_is_refused() {
    let domain = Domain::new("schema");
    let dir = scratch("emulator-schema");
    let mut c = FakeController::new(&domain);
    let mut emu = start_emulator(&domain, &dir, "emu", &[]);
    c.next_measurement(Duration::from_secs(10))
        .expect("initial measurement");
    c.send_raw(ThrustCommand {
        seq: 1,
        t_valid_ns: mono_ns(),
        f_u_n: 1.0e7,
        schema_version: 99,
        mode: CommandMode::Normal.as_u32(),
        ..ThrustCommand::default()
    });
    let status = emu
        .wait_timeout(Duration::from_secs(5))
        .expect("emulator exits on a schema mismatch");
    let log = stderr_of(&dir, "emu");
    assert_eq!(status.code(), Some(1), "{log}");
    let needle = format!("peer speaks version 99, this build speaks version {SCHEMA_VERSION}");
    assert!(log.contains(&needle), "{log}");
    assert!(
        c.next_measurement(Duration::from_millis(50)).is_none(),
        "nothing applied"
    );
}

#[test]
fn bad_config_and_usage_exit_2_with_one_line() {
    let domain = Domain::new("badcfg");
    let dir = scratch("emulator-badcfg");
    let path = config_with(&dir, "bad.toml", &[("command_timeout_s", "-1.0")]);
    let mut emu = start_emulator(&domain, &dir, "emu", &["--config", path.to_str().unwrap()]);
    let status = emu.wait_timeout(Duration::from_secs(5)).expect("exits");
    let log = stderr_of(&dir, "emu");
    assert_eq!(status.code(), Some(2), "{log}");
    assert_eq!(log.trim_end().lines().count(), 1, "{log}");
    assert!(
        log.contains("emulator.command_timeout_s") && log.contains("bad.toml"),
        "{log}"
    );

    let mut emu = start_emulator(&domain, &dir, "usage", &["--mode", "turbo"]);
    let status = emu.wait_timeout(Duration::from_secs(5)).expect("exits");
    assert_eq!(status.code(), Some(2), "{}", stderr_of(&dir, "usage"));
    let mut emu = start_emulator(&domain, &dir, "duration", &["--duration", "0"]);
    let status = emu.wait_timeout(Duration::from_secs(5)).expect("exits");
    let log = stderr_of(&dir, "duration");
    assert_eq!(
        (status.code(), log.trim_end().lines().count()),
        (Some(2), 1),
        "{log}"
    );
}

#[test]
fn a_second_plant_source_is_refused() {
    let domain = Domain::new("second");
    let dir = scratch("emulator-second");
    let mut first = start_emulator(&domain, &dir, "first", &[]);
    assert!(wait_for_log(
        &dir,
        "first",
        "waiting for the controller's command board",
        Duration::from_secs(10)
    ));
    let mut second = start_emulator(&domain, &dir, "second", &[]);
    let status = second
        .wait_timeout(Duration::from_secs(5))
        .expect("second emulator exits");
    let log = stderr_of(&dir, "second");
    assert_eq!(status.code(), Some(1), "{log}");
    assert!(log.contains("only one plant source"), "{log}");
    stop(&mut first, &dir);
}

#[test]
fn free_running_publishes_at_the_period_and_applies_the_newest_command() {
    let domain = Domain::new("free");
    let dir = scratch("emulator-free");
    let mut c = FakeController::new(&domain);
    let mut emu = start_emulator(
        &domain,
        &dir,
        "emu",
        &["--mode", "free-running", "--duration", "30"],
    );
    let first = c
        .next_measurement(Duration::from_secs(10))
        .expect("measurements");
    let t0 = Instant::now();
    let mut last = first;
    let mut applied = 0;
    while t0.elapsed() < Duration::from_millis(500) {
        let seq = c.send(1.0e7);
        if let Some(m) = c.next_measurement(Duration::from_millis(20)) {
            assert_eq!(m.status & st::LOCKSTEP, 0);
            if m.cmd_seq_applied + 1 >= seq && m.status & st::SAFE_BEHAVIOUR == 0 {
                applied += 1;
            }
            last = m;
        }
    }
    let secs = (last.t_valid_ns - first.t_valid_ns) as f64 * 1e-9;
    let rate = (last.seq - first.seq) as f64 / secs;
    eprintln!(
        "free running: {rate:.0} measurements/s over {secs:.3} s, {applied} fresh, final f_u {} N",
        last.f_u_applied_n
    );
    assert!(rate > 800.0 && rate < 1000.5, "{rate}");
    assert!(applied > 100, "{applied}");
    assert_eq!(
        (last.f_u_applied_n, last.status & st::SAFE_BEHAVIOUR),
        (1.0e7, 0)
    );
    let log = stop(&mut emu, &dir);
    assert!(log.contains("SCHED_FIFO"), "{log}");
}
