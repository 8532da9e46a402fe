//! The real `plant-emulator` binary over iceoryx2, with this test playing the controller
//! (`shield_plant_link::conformance::ControllerEnd`): its plant against an independent
//! reference, the hold over skipped deadlines, its exit line, bad config and usage.
//!
//! The contract every plant end shares (timeout and safe behaviour, rejections, seq and
//! time of validity, schema refusal, restarts, a second source) is checked by
//! `conformance.rs` against this binary in both modes.
//!
//! The reference is written here from SPEC §1, not taken from `shield-plant`: the plant's
//! right-hand side with the SPEC table's values, integrated by classical RK4 at 5 us (and
//! at 10 us to show it has converged). The emulator integrates with its own
//! `ExponentialStep` at `simulate.plant_max_substep_s`; SPEC §1 gives that integrator
//! about 3e-7 m/s worst velocity error at one step per ms (2e-8 m/s at 250 us), so
//! 3e-7 m/s is the tolerance here whatever the substep.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::time::Duration;

use iceoryx2::prelude::*;
use shield_plant_link::conformance::{ControllerEnd, Received, mono_ns};
use shield_protocol::{
    CommandMode, Role, SCHEMA_VERSION, ThrustCommand, measurement_status as st,
    node_config_with_prefix,
};
use system_tests::{Proc, bin, exclusive, scratch, unique_prefix, wait_for};

/// SPEC §1: the plant's parameters, SI units (the reference is built from these).
mod spec {
    /// Coulomb friction Fc [N].
    pub const FC: f64 = 6.99e5;
    /// Stiction level Fs [N].
    pub const FS: f64 = 7.77e6;
    /// Bristle stiffness sigma0 [N/m].
    pub const SIGMA0: f64 = 5e8;
    /// Bristle damping sigma1 [N s/m].
    pub const SIGMA1: f64 = 200.0;
    /// Viscous friction sigma2 [N s/m].
    pub const SIGMA2: f64 = 4.1e9;
    /// Stribeck velocity vs [m/s].
    pub const VS: f64 = 3e-4;
    /// Earth pressure F [N].
    pub const F: f64 = 7.77e6;
    /// M(t) = M0 + M1 (1 - cos(W t)) [kg], [kg], [rad/s].
    pub const M0: f64 = 4e5;
    pub const M1: f64 = 5e4;
    pub const W: f64 = 1.0;
    /// The keys of config/default.toml [plant] and the values SPEC §1 prints for them.
    pub const TABLE: [(&str, f64); 13] = [
        ("fc_n", FC),
        ("fs_n", FS),
        ("sigma0_n_per_m", SIGMA0),
        ("sigma1_n_s_per_m", SIGMA1),
        ("sigma2_n_s_per_m", SIGMA2),
        ("vs_mps", VS),
        ("earth_pressure_n", F),
        ("mass_base_kg", M0),
        ("mass_amplitude_kg", M1),
        ("mass_omega_rad_per_s", W),
        ("x1_0_m", 0.0),
        ("x2_0_mps", 0.0),
        ("z0_m", 0.0),
    ];
}

/// Worst velocity error the emulator may show against the reference [m/s] (SPEC §1).
const TOL_X2_MPS: f64 = 3e-7;

/// The reference plant: state (x1 [m], x2 [m/s], z [m]) at plant time t [s].
#[derive(Debug, Clone, Copy, PartialEq)]
struct Reference {
    x: [f64; 3],
    t: f64,
    h: f64,
}

impl Reference {
    fn new(h: f64) -> Self {
        Self {
            x: [0.0; 3],
            t: 0.0,
            h,
        }
    }

    /// SPEC §1, written out: x1' = x2; x2' = (F_u - F - J1 z - J2 x2) / M(t);
    /// z' = x2 - sigma0 |x2| z / g(x2).
    fn rhs(t: f64, x: [f64; 3], f_u: f64) -> [f64; 3] {
        use spec::*;
        let [_, v, z] = x;
        let g = FC + (FS - FC) * (-(v / VS).powi(2)).exp();
        let j1 = SIGMA0 - SIGMA0 * SIGMA1 * v.abs() / g;
        let j2 = SIGMA1 + SIGMA2;
        let m = M0 + M1 * (1.0 - (W * t).cos());
        [
            v,
            (f_u - F - j1 * z - j2 * v) / m,
            v - SIGMA0 * v.abs() * z / g,
        ]
    }

    /// Classical RK4 over `dt` [s] with thrust `f_u` held, steps of at most `h`.
    fn advance(&mut self, f_u: f64, dt: f64) {
        let n = (dt / self.h).round().max(1.0) as u64;
        let h = dt / n as f64;
        for _ in 0..n {
            let (t, x) = (self.t, self.x);
            let add = |a: [f64; 3], k: [f64; 3], s: f64| {
                [a[0] + s * k[0], a[1] + s * k[1], a[2] + s * k[2]]
            };
            let k1 = Self::rhs(t, x, f_u);
            let k2 = Self::rhs(t + h / 2.0, add(x, k1, h / 2.0), f_u);
            let k3 = Self::rhs(t + h / 2.0, add(x, k2, h / 2.0), f_u);
            let k4 = Self::rhs(t + h, add(x, k3, h), f_u);
            for i in 0..3 {
                self.x[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
            }
            self.t += h;
        }
    }
}

/// A number from config/default.toml: `key = value  # comment`, the first such line.
fn default_toml_value(key: &str) -> f64 {
    let text = std::fs::read_to_string(system_tests::workspace_root().join("config/default.toml"))
        .unwrap();
    let line = text
        .lines()
        .find(|l| l.starts_with(&format!("{key} = ")))
        .unwrap_or_else(|| panic!("{key} missing in default.toml"));
    let v = line[key.len() + 3..].split('#').next().unwrap().trim();
    v.parse()
        .unwrap_or_else(|_| panic!("{key} = {v:?} is not a number"))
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

/// Write command `seq`-next with thrust `f` valid at `t_valid_ns` (waiting until then: a
/// command from the future is rejected) and return the lockstep answer.
fn exchange(c: &mut ControllerEnd, f: f64, t_valid_ns: u64) -> Received {
    while mono_ns() < t_valid_ns {
        std::thread::sleep(Duration::from_nanos((t_valid_ns - mono_ns()).min(200_000)));
    }
    let mut cmd = c.command(f, CommandMode::Normal);
    cmd.t_valid_ns = t_valid_ns;
    c.send(cmd);
    let a = c
        .obs
        .watch(Duration::from_secs(2), |_| true)
        .unwrap()
        .unwrap_or_else(|| panic!("no answer to command {}", cmd.seq));
    assert_eq!(
        (a.m.cmd_seq_applied, a.m.f_u_applied_n),
        (cmd.seq, f),
        "one command, one measurement applying it"
    );
    a
}

const BASE: u32 = st::SENSOR_OK | st::EMULATED;

#[test]
fn the_default_plant_is_the_spec_plant() {
    for (key, v) in spec::TABLE {
        assert_eq!(
            default_toml_value(key),
            v,
            "[plant] {key} differs from SPEC §1"
        );
    }
}

#[test]
fn the_reference_has_converged() {
    // RK4 at 5 us against 10 us over a thrust step from rest: the reference's own error is
    // far below the tolerance it checks the emulator to.
    let (mut a, mut b) = (Reference::new(5e-6), Reference::new(1e-5));
    let mut worst = 0.0f64;
    for k in 0..400 {
        let f = if k < 200 { 1.28e7 } else { 8.0e6 };
        a.advance(f, 1e-3);
        b.advance(f, 1e-3);
        worst = worst.max((a.x[1] - b.x[1]).abs());
    }
    eprintln!("reference: RK4 5 us vs 10 us, worst velocity difference {worst:.2e} m/s");
    assert!(worst < TOL_X2_MPS / 100.0, "{worst:e}");
    assert!(a.x[1] > 0.0 && a.x[0] > 1e-4, "{:?}", a.x);
}

#[test]
fn lockstep_plant_matches_an_independent_rk4_reference() {
    let _x = exclusive();
    let domain = Domain::new("lockstep-physics");
    let dir = scratch("emulator-lockstep-physics");
    // A long timeout: a descheduled test must not push the plant into its safe behaviour.
    let cfg_path = config_with(&dir, "emu.toml", &[("command_timeout_s", "5.0")]);
    let period_s = default_toml_value("period_s");
    let period_ns = (period_s * 1e9).round() as u64;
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
    let mut c =
        ControllerEnd::open(&domain.config, Role::Emulator, Duration::from_secs(2)).unwrap();
    let first = c
        .obs
        .watch(Duration::from_secs(2), |_| true)
        .unwrap()
        .expect("initial measurement (history) for a late controller");
    let m = first.m;
    assert_eq!(
        (m.seq, m.cmd_seq_applied, m.schema_version, m.truth_valid),
        (1, 0, SCHEMA_VERSION, 1)
    );
    assert_eq!(m.status, BASE | st::LOCKSTEP);
    assert_eq!((m.x1_m, m.x2_mps, m.truth_z_m), (0.0, 0.0, 0.0));

    // Deadlines exactly one period apart from the initial measurement on: one period of
    // plant time each; the thrust steps every 200 ms through advance, coast, stick and
    // break-away.
    let profile = [
        1.28e7, 1.0e7, 8.0e6, 1.2569e7, 9.5e6, 1.28e7, 7.0e6, 1.1e7, 1.28e7, 1.0e7,
    ];
    let n = 200 * profile.len() as u64;
    let t0 = m.t_valid_ns;
    let mut reference = Reference::new(5e-6);
    let (mut worst_x2, mut worst_x1, mut worst_z) = (0.0f64, 0.0f64, 0.0f64);
    let mut worst_at = 0;
    for k in 1..=n {
        let f = profile[((k - 1) / 200) as usize];
        let a = exchange(&mut c, f, t0 + k * period_ns);
        reference.advance(f, period_s);
        assert_eq!(a.m.status, BASE | st::LOCKSTEP);
        assert_eq!(
            a.m.t_valid_ns,
            t0 + (k + 1) * period_ns,
            "valid at the next deadline"
        );
        let e2 = (a.m.x2_mps - reference.x[1]).abs();
        if e2 > worst_x2 {
            (worst_x2, worst_at) = (e2, k);
        }
        worst_x1 = worst_x1.max((a.m.x1_m - reference.x[0]).abs());
        worst_z = worst_z.max((a.m.truth_z_m - reference.x[2]).abs());
    }
    let t_end = n as f64 * period_s;
    eprintln!(
        "lockstep vs RK4 at 5 us over {t_end} s: worst |x2 error| {worst_x2:.2e} m/s (at {worst_at} ms; tolerance {TOL_X2_MPS:e}), |x1 error| {worst_x1:.2e} m, |z error| {worst_z:.2e} m; final x1 {:.6e} m, x2 {:.6e} m/s",
        reference.x[0], reference.x[1]
    );
    assert!(worst_x2 <= TOL_X2_MPS, "{worst_x2:e} m/s");
    // x1 and z integrate the velocity error at most over the run.
    assert!(worst_x1 <= TOL_X2_MPS * t_end, "{worst_x1:e} m");
    assert!(worst_z <= TOL_X2_MPS * t_end, "{worst_z:e} m");
    assert!(reference.x[0] > 1e-4, "the shield moved: {:?}", reference.x);

    // The controller skipped three deadlines: the plant holds the previous thrust over
    // them, then applies the new command for one period.
    let (f1, f2) = (profile[profile.len() - 1], 1.2e7);
    let a = exchange(&mut c, f2, t0 + (n + 4) * period_ns);
    assert_eq!(
        a.m.t_valid_ns,
        t0 + (n + 5) * period_ns,
        "valid at the next deadline"
    );
    reference.advance(f1, 3.0 * period_s);
    reference.advance(f2, period_s);
    let e2 = (a.m.x2_mps - reference.x[1]).abs();
    assert!(e2 <= TOL_X2_MPS, "after skipped deadlines: {e2:e} m/s");
    // No extra measurement without a command.
    assert!(
        c.obs
            .watch(Duration::from_millis(30), |_| true)
            .unwrap()
            .is_none()
    );

    // One rejected command (answered, counted), then a good one.
    let mut bad = c.command(f64::NAN, CommandMode::Normal);
    bad.t_valid_ns = mono_ns();
    c.send(bad);
    let a = c
        .obs
        .watch(Duration::from_secs(2), |_| true)
        .unwrap()
        .unwrap();
    assert_eq!(a.m.status, BASE | st::LOCKSTEP | st::COMMAND_REJECTED);
    let good = exchange(&mut c, 1.0e7, mono_ns());
    assert_eq!(good.m.status, BASE | st::LOCKSTEP);

    drop(c);
    let log = stop(&mut emu, &dir);
    assert!(
        log.contains(&format!(
            "{} measurements published, {} commands applied, 1 rejected, 0 safe-behaviour entries",
            n + 4,
            n + 2
        )),
        "{log}"
    );
    assert!(log.contains("SCHED_FIFO"), "{log}");
}

#[test]
fn bad_config_and_usage_exit_2_with_one_line() {
    let domain = Domain::new("badcfg");
    let dir = scratch("emulator-badcfg");
    for (name, key, value) in [
        ("bad-timeout", "command_timeout_s", "-1.0"),
        ("bad-safe", "safe_thrust_n", "0.0"),
    ] {
        let path = config_with(&dir, &format!("{name}.toml"), &[(key, value)]);
        let mut emu = start_emulator(&domain, &dir, name, &["--config", path.to_str().unwrap()]);
        let status = emu.wait_timeout(Duration::from_secs(5)).expect("exits");
        let log = stderr_of(&dir, name);
        assert_eq!(status.code(), Some(2), "{log}");
        assert_eq!(log.trim_end().lines().count(), 1, "{log}");
        assert!(
            log.contains(&format!("emulator.{key}")) && log.contains(&format!("{name}.toml")),
            "{log}"
        );
    }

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

/// `--scenario`: the start-up line states the scenario's ground and the sensors in effect,
/// the controller's sections are logged as ignored (not an error), and a measurement delay
/// the plant end cannot honour is refused with exit 2 naming the file and the key. No
/// controller joins: the lockstep plant waits frozen, nothing here is timed.
#[test]
fn a_scenario_is_stated_at_start_and_a_measurement_delay_is_refused() {
    let domain = Domain::new("scenario");
    let dir = scratch("emulator-scenario");
    let scenario = dir.join("harder.toml");
    std::fs::write(
        &scenario,
        "duration_s = 60.0\n\
         [load]\nearth_pressure_n = 9.0e6\nsteps = [ { t_s = 20.0, delta_n = 1.5e6 } ]\n\
         ramps = [ { t_s = 40.0, duration_s = 10.0, delta_n = -2.0e6 } ]\n\
         [start]\nf_u0_n = 7.77e6\n[model]\nscale = { fc = 1.1 }\n\
         [sensors]\nnoise_x1_m = 3e-7\nseed = 5\n",
    )
    .unwrap();
    let sc = scenario.to_str().unwrap();
    let mut emu = start_emulator(
        &domain,
        &dir,
        "emu",
        &["--scenario", sc, "--duration", "0.3"],
    );
    let status = emu.wait_timeout(Duration::from_secs(10)).expect("exits");
    let log = stderr_of(&dir, "emu");
    assert_eq!(status.code(), Some(0), "{log}");
    let start = log
        .lines()
        .find(|l| l.contains("plant emulator "))
        .unwrap_or_else(|| panic!("no start-up line: {log}"));
    for needle in [
        &format!("scenario {sc}: F(0) = 9000000 N"),
        "1 step(s), 1 ramp(s), no random walk",
        &format!("sensors ([emulator] + [sensors] of {sc}): noise x1 0.0000003 m"),
        "noise seed 5",
    ] {
        assert!(start.contains(needle), "{needle:?} not in {start}");
    }
    for section in ["duration_s = 60", "[start] f_u0_n", "[model]"] {
        assert!(
            log.lines()
                .any(|l| l.contains("ignored by the emulator") && l.contains(section)),
            "{section}: {log}"
        );
    }

    std::fs::write(&scenario, "[sensors]\ndelay_samples = 2\n").unwrap();
    let mut emu = start_emulator(&domain, &dir, "delay", &["--scenario", sc]);
    let status = emu.wait_timeout(Duration::from_secs(5)).expect("exits");
    let log = stderr_of(&dir, "delay");
    assert_eq!(
        (status.code(), log.trim_end().lines().count()),
        (Some(2), 1),
        "{log}"
    );
    assert!(
        log.contains(&format!("{sc}: sensors.delay_samples = 2")),
        "{log}"
    );
}

#[test]
fn a_schema_99_controller_ends_the_run_with_exit_1_naming_both_versions() {
    let _x = exclusive();
    let domain = Domain::new("schema");
    let dir = scratch("emulator-schema");
    let mut c =
        ControllerEnd::open(&domain.config, Role::Emulator, Duration::from_secs(2)).unwrap();
    let mut emu = start_emulator(&domain, &dir, "emu", &[]);
    c.obs
        .watch(Duration::from_secs(10), |_| true)
        .unwrap()
        .expect("initial measurement");
    c.send(ThrustCommand {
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
}
