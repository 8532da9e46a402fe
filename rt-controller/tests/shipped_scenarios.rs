#![allow(clippy::unwrap_used)] // a panic in a test is a failed test
//! The scenario files shipped in `config/scenarios/` parse, apply to the
//! shipped 1 kHz profile and run through the controller program, for both
//! laws, as `shield-workbench simulate --scenario` runs them: never a trip,
//! settled tracking below 1 um, and the infeasible one thrust-limited.

use std::path::PathBuf;

use rt_controller::config::Config;
use rt_controller::scenario::apply;
use rt_controller::scenario::simulate_scenario;
use shield_control::LawKind;
use shield_program::codes::LawName;
use shield_scenario::Scenario;

fn shipped() -> Vec<PathBuf> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../config/scenarios");
    let mut v: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    v.sort();
    v
}

#[test]
fn every_shipped_scenario_holds_for_both_laws() {
    let files = shipped();
    assert!(files.len() >= 5, "{files:?}");
    assert!(
        files
            .iter()
            .any(|f| f.ends_with("industrial-pc-timing.toml")),
        "{files:?}"
    );
    let base = Config::embedded_default();
    for path in &files {
        let file = path.display().to_string();
        let s = Scenario::load(path).unwrap();
        let applied = apply(&base, &s, &file).unwrap();
        for law in [LawKind::Backstepping, LawKind::PiFf] {
            let spec = rt_controller::sim::SimSpec {
                law,
                ..applied.spec()
            };
            let r = simulate_scenario(&applied, &spec, |_| {});
            let m = &r.metrics;
            eprintln!(
                "{file} {}: trips {} settled |e1| {:.3e} m, limited {:.3} s, skipped {} deadlines",
                law.name(),
                m.safe_state_entries,
                r.max_abs_e1_settled,
                m.time_thrust_limited_s,
                r.skipped_deadlines
            );
            assert_eq!(m.safe_state_entries, 0, "{file} {}", law.name());
            assert!(r.max_abs_e1_settled < 1e-6, "{file} {}", law.name());
            assert_eq!(r.refused_setpoints, 0);
            if file.contains("too-hard") {
                assert!(m.time_thrust_limited_s > 10.0, "{file}");
            }
            if file.contains("stop-and-restart") {
                // Standing still needs no more than F - Fs: never limited.
                assert!(m.time_thrust_limited_s < 1.0, "{file}");
            }
            if file.contains("industrial-pc-timing") {
                // The jitter ran: wake-ups past a period skipped deadlines.
                assert!(r.skipped_deadlines > 20, "{file}");
            }
        }
    }
}
