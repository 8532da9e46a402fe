//! The plant-end conformance suite of `shield-plant-link` (docs/ADAPTER.md) against every
//! plant end of the stack:
//!
//! * `emulator_lockstep`, `emulator_free_running`: the real `plant-emulator` binary in both
//!   pacing modes (a process: the restart case kills it with SIGKILL);
//! * `in_process_adapter`: a plant built on plant-link in a thread of this test, playing a
//!   hardware adapter (role `adapter`, not `EMULATED`, sampling times from its own clock)
//!   whose "hardware" mirrors the commanded thrust.
//!
//! Every case plays the controller's end over iceoryx2 in a domain of its own and holds the
//! harness's `exclusive()` lock (cases measure time; real processes run one at a time).
//! The missing-command timeout is 0.1 s here (the shipped 0.05 s leaves a loaded 2-core
//! VM no margin in the cases that wait for a rejection flag before the timeout).

#![allow(clippy::unwrap_used)]

use std::convert::Infallible;
use std::path::PathBuf;

use shield_plant_link::conformance::{
    Case, Contract, PlantUnderTest, ProcessPlant, ThreadPlant, mono_ns,
};
use shield_plant_link::{GateSettings, Pacing, PlantEndSettings, PlantIo, RunOptions, Sample};
use shield_protocol::Role;
use system_tests::{bin, exclusive, unique_prefix, workspace_root};

const P_MAX_N: f64 = 1.28e7;
const SAFE_THRUST_N: f64 = 8.5e6;
const TIMEOUT_S: f64 = 0.1;
const PERIOD_NS: u64 = 1_000_000;

/// config/default.toml with the test's command timeout, written once per test.
fn emulator_config(tag: &str) -> PathBuf {
    let text = std::fs::read_to_string(workspace_root().join("config/default.toml")).unwrap();
    let mut n = 0;
    let out: String = text
        .lines()
        .map(|l| {
            if l.starts_with("command_timeout_s = ") {
                n += 1;
                format!("command_timeout_s = {TIMEOUT_S}\n")
            } else {
                format!("{l}\n")
            }
        })
        .collect();
    assert_eq!(n, 1, "command_timeout_s must occur once in default.toml");
    let cfg = rt_controller::config::Config::parse(&out, "conformance.toml").unwrap();
    // The contract below is what this config says.
    assert_eq!(
        (
            cfg.controller.interlock.p_max_n,
            cfg.emulator.safe_thrust_n,
            (cfg.cycle.period_s * 1e9).round() as u64
        ),
        (P_MAX_N, SAFE_THRUST_N, PERIOD_NS)
    );
    let dir = workspace_root().join("target/system-tests/conformance");
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(format!("{tag}.toml"));
    std::fs::write(&path, out).unwrap();
    path
}

/// The emulator binary with unique prefixes from the harness.
struct Emulator(ProcessPlant);

impl PlantUnderTest for Emulator {
    type Running = <ProcessPlant as PlantUnderTest>::Running;
    fn name(&self) -> String {
        self.0.name()
    }
    fn contract(&self) -> Contract {
        self.0.contract()
    }
    fn start(&self, tag: &str) -> std::io::Result<Self::Running> {
        self.0.start(tag)
    }
    fn prefix_tag(&self, case: Case) -> String {
        unique_prefix(&format!(
            "cf{}{}",
            self.0.name.replace('-', ""),
            case as u32
        ))
    }
}

fn emulator(pacing: Pacing) -> Emulator {
    let (name, mode) = match pacing {
        Pacing::Lockstep => ("emu-lockstep", "lockstep"),
        Pacing::Periodic => ("emu-free", "free-running"),
    };
    let config = emulator_config(name);
    Emulator(ProcessPlant {
        name: name.to_owned(),
        program: bin("plant-emulator"),
        args: vec![
            "--config".into(),
            config.display().to_string(),
            "--mode".into(),
            mode.into(),
        ],
        env: vec![("RUST_LOG".into(), "info".into())],
        log_dir: workspace_root().join("target/system-tests/conformance"),
        contract: Contract {
            p_max_n: P_MAX_N,
            command_timeout_ns: (TIMEOUT_S * 1e9) as u64,
            safe_thrust_n: SAFE_THRUST_N,
            thrust_tolerance_n: 0.0,
            period_ns: PERIOD_NS,
            pacing,
            role: Role::Emulator,
            emulated: true,
        },
    })
}

/// "Hardware" whose actuator applies what it is told and whose shield moves at the
/// viscous speed of the net push; sampled on its own clock, like a fieldbus adapter.
#[derive(Debug, Default)]
struct MirrorRig {
    f_u_n: f64,
    x1_m: f64,
    last_ns: Option<u64>,
}

impl PlantIo for MirrorRig {
    type Error = Infallible;

    fn write_thrust(&mut self, f_u_n: f64) -> Result<(), Infallible> {
        self.f_u_n = f_u_n;
        Ok(())
    }

    fn read_sensors(&mut self) -> Result<Sample, Infallible> {
        let now = mono_ns();
        let x2 = ((self.f_u_n - 7.77e6) / 4.1e9).max(0.0);
        if let Some(t) = self.last_ns {
            self.x1_m += x2 * (now - t) as f64 * 1e-9;
        }
        self.last_ns = Some(now);
        Ok(Sample {
            t_valid_ns: Some(now),
            ..Sample::new(self.x1_m, x2, self.f_u_n)
        })
    }
}

/// An adapter built on plant-link, in a thread of this test.
struct InProcess<F>(ThreadPlant<F>);

impl<F> PlantUnderTest for InProcess<F>
where
    F: Fn() -> MirrorRig + Send + Sync + 'static,
{
    type Running = <ThreadPlant<F> as PlantUnderTest>::Running;
    fn name(&self) -> String {
        self.0.name()
    }
    fn contract(&self) -> Contract {
        self.0.contract()
    }
    fn start(&self, tag: &str) -> std::io::Result<Self::Running> {
        self.0.start(tag)
    }
    fn prefix_tag(&self, case: Case) -> String {
        unique_prefix(&format!("cfinproc{}", case as u32))
    }
}

fn in_process() -> InProcess<impl Fn() -> MirrorRig + Send + Sync + 'static> {
    let settings = PlantEndSettings {
        node_name: "test-mirror-adapter".into(),
        role: Role::Adapter,
        gate: GateSettings::new(P_MAX_N, TIMEOUT_S, SAFE_THRUST_N).unwrap(),
        pacing: Pacing::Periodic,
        emulated: false,
        // The suite's controller end publishes no link parameters: nothing to refuse.
        link: None,
    };
    let options = RunOptions {
        period_ns: PERIOD_NS,
        duration_ns: None,
    };
    InProcess(ThreadPlant::new(
        "in-process-adapter",
        settings,
        options,
        MirrorRig::default,
    ))
}

shield_plant_link::plant_conformance_tests!(
    emulator_lockstep,
    emulator(Pacing::Lockstep),
    exclusive()
);
shield_plant_link::plant_conformance_tests!(
    emulator_free_running,
    emulator(Pacing::Periodic),
    exclusive()
);
shield_plant_link::plant_conformance_tests!(in_process_adapter, in_process(), exclusive());
