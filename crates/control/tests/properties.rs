//! Properties that must hold for any input: whatever the measurements, the
//! laws and the operator do, the actuated thrust is finite and inside
//! [f_min, P_max], and nothing panics.

#![allow(clippy::unwrap_used)] // a panic in a test is a failed test

use proptest::prelude::*;
use shield_control::interlock::{InterlockConfig, SafeAction};
use shield_control::{
    Controller, ControllerConfig, Fault, Input, LawKind, LoadObserverConfig, ReferenceConfig,
};

fn config(law: LawKind, action: SafeAction, latch: bool) -> ControllerConfig {
    let c = ControllerConfig::example(law);
    ControllerConfig {
        reference: ReferenceConfig {
            soft_start_tau_s: 1.0,
            ..c.reference
        },
        interlock: InterlockConfig {
            action,
            latch_law_faults: latch,
            ..c.interlock
        },
        // The load observer, capture and governor on: they must keep the
        // output in range for any input too.
        load: LoadObserverConfig {
            enabled: true,
            feed_law: true,
            capture_s: 0.05,
            ..LoadObserverConfig::OFF
        },
        ..c
    }
}

/// Any f64 at all, weighted towards the interesting ones.
fn any_value() -> impl Strategy<Value = f64> {
    prop_oneof![
        4 => -2e-3f64..2e-3,
        2 => -2.0f64..2.0,
        1 => proptest::num::f64::ANY,
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(f64::NEG_INFINITY),
        1 => Just(0.0),
    ]
}

#[derive(Debug, Clone)]
enum Event {
    Sample { x1: f64, x2: f64, z: f64, dt: f64 },
    Link(Fault),
    Hold,
    Resume,
    Acknowledge,
    SetVelocity(f64),
}

fn event() -> impl Strategy<Value = Event> {
    prop_oneof![
        20 => (any_value(), any_value(), any_value(), prop_oneof![Just(1e-3), 0.0f64..0.05, any_value()])
            .prop_map(|(x1, x2, z, dt)| Event::Sample { x1, x2, z, dt }),
        1 => prop_oneof![Just(Fault::StaleMeasurement), Just(Fault::PlantLost), Just(Fault::SequenceGapStorm), Just(Fault::OverrunBudget)]
            .prop_map(Event::Link),
        1 => Just(Event::Hold),
        1 => Just(Event::Resume),
        1 => Just(Event::Acknowledge),
        1 => any_value().prop_map(Event::SetVelocity),
    ]
}

fn law() -> impl Strategy<Value = LawKind> {
    prop_oneof![
        Just(LawKind::Backstepping),
        Just(LawKind::BacksteppingUnfiltered),
        Just(LawKind::PiFf)
    ]
}

fn action() -> impl Strategy<Value = SafeAction> {
    prop_oneof![
        (1e3f64..1e8).prop_map(|r| SafeAction::Hold { rate_n_per_s: r }),
        (1e5f64..1.28e7, 1e3f64..1e8).prop_map(|(t, r)| SafeAction::Ramp {
            target_n: t,
            rate_n_per_s: r
        })
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 400, ..ProptestConfig::default() })]

    #[test]
    fn actuated_thrust_is_always_finite_and_in_range(
        law in law(), action in action(), latch in any::<bool>(), events in proptest::collection::vec(event(), 1..300)
    ) {
        let mut c = Controller::new(config(law, action, latch));
        let mut t = 0.0;
        for e in events {
            match e {
                Event::Sample { x1, x2, z, dt } => {
                    t += if dt.is_finite() { dt.abs().min(1.0) } else { 1e-3 };
                    let out = c.step(&Input { t, dt, x1, x2, z_truth: z, link_fault: None });
                    prop_assert!(out.f_u_n.is_finite() && (1e5..=1.28e7).contains(&out.f_u_n), "thrust {}", out.f_u_n);
                    if !(x1.is_finite() && x2.is_finite()) {
                        prop_assert!(out.fault.is_some(), "a non-finite sample must put the output in the safe state");
                    }
                }
                Event::Link(f) => {
                    t += 1e-3;
                    let out = c.step(&Input { t, dt: 1e-3, x1: 0.0, x2: 0.0, z_truth: f64::NAN, link_fault: Some(f) });
                    prop_assert!(out.fault.is_some());
                    prop_assert!(out.f_u_n.is_finite() && (1e5..=1.28e7).contains(&out.f_u_n));
                }
                Event::Hold => c.hold(),
                Event::Resume => { c.resume(); }
                Event::Acknowledge => { c.acknowledge(); }
                Event::SetVelocity(v) => if v.is_finite() { c.set_velocity(t, v.clamp(0.0, 5e-3)) },
            }
        }
    }

    #[test]
    fn plausible_measurements_with_the_profile_never_leave_the_range(
        law in law(), noise in proptest::collection::vec((-1e-6f64..1e-6, -1e-5f64..1e-5), 200..400)
    ) {
        // A machine advancing at about the reference speed with sensor noise.
        let mut c = Controller::new(config(law, SafeAction::Hold { rate_n_per_s: 1e6 }, true));
        for (k, (n1, n2)) in noise.into_iter().enumerate() {
            let t = k as f64 * 1e-3;
            let out = c.step(&Input { t, dt: 1e-3, x1: 1e-3 * t + n1, x2: 1e-3 + n2, z_truth: f64::NAN, link_fault: None });
            prop_assert!(out.f_u_n.is_finite() && (1e5..=1.28e7).contains(&out.f_u_n));
            prop_assert!(out.f_u_law_n.is_finite() || out.fault.is_some());
        }
    }

    /// The same near the operating point: the controller takes over a
    /// machine already advancing at 1 mm/s with the steady thrust of SPEC §1
    /// (1.2569e7 N), the samples carry sensor noise, and the law must keep
    /// running on them (its own output path, not the interlock's hold, is
    /// what is checked): after the start capture every cycle is the law's.
    #[test]
    fn near_the_operating_point_the_law_runs_and_stays_in_range(
        law in prop_oneof![Just(LawKind::Backstepping), Just(LawKind::PiFf)],
        x1_0 in 0.0f64..10.0,
        noise in proptest::collection::vec((-1e-7f64..1e-7, -1e-6f64..1e-6), 200..400)
    ) {
        let cfg = config(law, SafeAction::Hold { rate_n_per_s: 1e6 }, true);
        let mut c = Controller::new(ControllerConfig {
            reference: ReferenceConfig { soft_start_tau_s: 0.0, ..cfg.reference },
            ..cfg
        });
        c.start_at(0.0, x1_0, 1e-3, 1.2569e7);
        let capture = cfg.load.capture_s;
        let mut active = 0;
        let n = noise.len();
        for (k, (n1, n2)) in noise.into_iter().enumerate() {
            let t = (k + 1) as f64 * 1e-3;
            let out = c.step(&Input { t, dt: 1e-3, x1: x1_0 + 1e-3 * t + n1, x2: 1e-3 + n2, z_truth: f64::NAN, link_fault: None });
            prop_assert!(out.f_u_n.is_finite() && (1e5..=1.28e7).contains(&out.f_u_n), "thrust {}", out.f_u_n);
            prop_assert!(out.fault.is_none(), "cycle {k}: {:?} (eta2/kb2 {})", out.fault, out.barrier_ratio);
            if t > capture + 2e-3 {
                prop_assert!(out.law_active, "cycle {k}");
                prop_assert!(out.f_u_law_n.is_finite());
                active += 1;
            }
        }
        prop_assert!(active + 60 >= n);
    }
}
