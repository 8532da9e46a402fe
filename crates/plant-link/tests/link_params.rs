//! The connect check lives in the plant end every adapter uses: `serve` refuses a
//! controller whose link parameters differ from the plant end's, and runs on with one
//! whose parameters agree.

#![allow(clippy::unwrap_used)] // a panic in a test is a failed test

use std::convert::Infallible;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use shield_plant_link::{
    GateSettings, Pacing, PlantEndSettings, PlantIo, RunError, RunOptions, Sample, serve,
};
use shield_protocol::{IsolatedDomain, LinkParams, LinkParamsPublisher, Role, create_node};

struct Rig(f64);

impl PlantIo for Rig {
    type Error = Infallible;
    fn write_thrust(&mut self, f_u_n: f64) -> Result<(), Self::Error> {
        self.0 = f_u_n;
        Ok(())
    }
    fn read_sensors(&mut self) -> Result<Sample, Self::Error> {
        Ok(Sample::new(0.0, 0.0, self.0))
    }
}

const PERIOD_NS: u64 = 1_000_000;
const P_MAX_N: f64 = 1.28e7;
const V_MAX_MPS: f64 = 5e-3;

fn ours() -> LinkParams {
    LinkParams::ours(PERIOD_NS, P_MAX_N, V_MAX_MPS, "tbm-1")
}

/// Serve a rig against a controller publishing `theirs` for up to `for_ms`.
fn serve_against(theirs: LinkParams, for_ms: u64) -> Result<(), RunError<Infallible>> {
    let domain = IsolatedDomain::new("plink-params").unwrap();
    let node = create_node(domain.config(), "controller").unwrap();
    let mut publisher = LinkParamsPublisher::open(&node, theirs).unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let iox = domain.config().clone();
    let stop2 = Arc::clone(&stop);
    let plant = std::thread::spawn(move || {
        let settings = PlantEndSettings {
            node_name: "adapter-test".into(),
            role: Role::Adapter,
            gate: GateSettings::new(P_MAX_N, 0.05, 8.5e6).unwrap(),
            pacing: Pacing::Periodic,
            emulated: false,
            link: Some(ours()),
        };
        let options = RunOptions {
            period_ns: PERIOD_NS,
            duration_ns: None,
        };
        serve(&iox, settings, &mut Rig(0.0), &options, &stop2).map(|_| ())
    });
    let end = Instant::now() + Duration::from_millis(for_ms);
    // As the controller does: before the link and again with every heartbeat.
    let mut t = 1;
    publisher.publish(t);
    while !plant.is_finished() && Instant::now() < end {
        std::thread::sleep(Duration::from_millis(5));
        t += 1;
        publisher.publish(t);
    }
    stop.store(true, Ordering::Relaxed);
    let r = plant.join().unwrap();
    drop(publisher);
    drop(node);
    drop(domain);
    r
}

#[test]
fn a_controller_with_other_link_parameters_is_refused_naming_the_keys() {
    let theirs = LinkParams::ours(PERIOD_NS, 1.5e7, V_MAX_MPS, "tbm-1");
    let e = match serve_against(theirs, 3000) {
        Err(RunError::LinkParams(m)) => m.to_string(),
        other => panic!("refused as a link-parameter mismatch, not {other:?}"),
    };
    assert!(e.contains("p_max"), "{e}");
    assert!(e.contains("15000000") && e.contains("12800000"), "{e}");
}

#[test]
fn a_controller_with_the_same_link_parameters_is_served() {
    let r = serve_against(ours(), 300);
    assert!(r.is_ok(), "{r:?}");
}
