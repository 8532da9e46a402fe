//! The loopback is an adapter like any other: the conformance cases on simulated time
//! (`shield_plant_contract::sim`, the rules of docs/ADAPTER.md that the suite over
//! iceoryx2 checks on the emulator and on every adapter) run against `LoopbackLink`.

use shield_plant::{LoadProfile, PlantParams, PlantState};
use shield_plant_contract::sim::{self, SimCase};
use shield_program::{LoopbackConfig, LoopbackLink, PlantStart, SensorConfig};

const P: u64 = 1_000_000;

fn config(command_delay_samples: u32) -> LoopbackConfig {
    LoopbackConfig {
        params: PlantParams::PAPER,
        load: LoadProfile::constant(PlantParams::PAPER.earth_pressure_n),
        initial: PlantState::default(),
        start: PlantStart::Fresh,
        p_max_n: 1.28e7,
        t0_ns: 1_000_000_000,
        period_ns: P,
        max_substep_s: 2.5e-4,
        command_delay_samples,
        measurement_delay_samples: 0,
        command_timeout_ns: 50 * P,
        safe_thrust_n: 8.5e6,
        sensors: SensorConfig {
            noise_x1_m: 1e-6,
            noise_x2_mps: 1e-7,
            quantization_x1_m: 1e-6,
            seed: 7,
            stroke_only: false,
        },
        jitter: None,
    }
}

fn all_cases_pass(command_delay_samples: u32) {
    let results = sim::run_all(|| LoopbackLink::new(config(command_delay_samples), &[]));
    assert_eq!(results.len(), SimCase::ALL.len());
    let failures: Vec<String> = results
        .iter()
        .filter_map(|(_, r)| r.as_ref().err().map(ToString::to_string))
        .collect();
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn the_loopback_passes_every_case_without_a_transport_delay() {
    all_cases_pass(0);
}

#[test]
fn the_loopback_passes_every_case_behind_a_delay_line() {
    all_cases_pass(3);
}
