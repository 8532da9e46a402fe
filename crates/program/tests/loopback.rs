//! What the loopback link does, pinned value by value: the delay lines, every injected
//! fault on the tick it covers and on no other, the plant end's start, timeout, restart
//! and refusal, the sensors, and the timing jitter of `ClosedLoop`. The plant runs
//! without noise unless a test asks for it, so a sample is the truth at its deadline.

#![allow(clippy::unwrap_used)] // a panic in a test is a failed test

use shield_control::{ControllerConfig, LawKind};
use shield_plant::{LoadProfile, LoadStep, PlantParams, PlantState};
use shield_program::{
    ClosedLoop, ControllerProgram, Injected, Injection, LinkLimits, LoopbackConfig, LoopbackLink,
    PREVIOUS_CONTROLLER_SEQ, PlantStart, ProgramConfig, SensorConfig, TimingJitter,
};
use shield_protocol::{
    CommandMode, PlantMeasurement, SCHEMA_VERSION, ThrustCommand, measurement_status as st,
};

const P: u64 = 1_000_000;
const T0: u64 = 1_000_000_000;
const V: f64 = 1e-3;
const LOAD: f64 = 7.77e6;
const SAFE: f64 = 8.5e6;
const TIMEOUT_TICKS: u64 = 50;

fn params() -> PlantParams {
    PlantParams {
        earth_pressure_n: LOAD,
        ..PlantParams::PAPER
    }
}

fn config() -> LoopbackConfig {
    let params = params();
    LoopbackConfig {
        params,
        load: LoadProfile::constant(LOAD),
        initial: PlantState {
            x1: 0.0,
            x2: V,
            z: params.g(V) / params.sigma0_n_per_m,
        },
        start: PlantStart::HandedOver {
            f_u_n: params.steady_thrust(V),
        },
        p_max_n: 1.28e7,
        t0_ns: T0,
        period_ns: P,
        max_substep_s: 2.5e-4,
        command_delay_samples: 0,
        measurement_delay_samples: 0,
        command_timeout_ns: TIMEOUT_TICKS * P,
        safe_thrust_n: SAFE,
        sensors: SensorConfig::default(),
        jitter: None,
    }
}

fn cmd(seq: u64, k: u64, f_u_n: f64) -> ThrustCommand {
    ThrustCommand {
        seq,
        t_valid_ns: T0 + k * P,
        answers_measurement_seq: 0,
        f_u_n,
        schema_version: SCHEMA_VERSION,
        mode: CommandMode::Normal.as_u32(),
    }
}

/// Ticks 1..=n with a command of `f` at every tick from 0 (seq k + 1) unless the
/// controller is stalled; what was received at each tick.
fn drive(link: &mut LoopbackLink, n: u64, f: f64) -> Vec<Option<PlantMeasurement>> {
    let mut got = Vec::new();
    link.send(0, &cmd(1, 0, f));
    for k in 1..=n {
        link.advance_to(k);
        got.push(link.receive(k));
        link.send(k, &cmd(k + 1, k, f));
    }
    got
}

/// The plant's truth at each tick 1..=n without injections, for comparison.
fn truth(n: u64, f: f64) -> Vec<PlantState> {
    let mut link = LoopbackLink::new(config(), &[]);
    link.send(0, &cmd(1, 0, f));
    (1..=n)
        .map(|k| {
            link.advance_to(k);
            link.send(k, &cmd(k + 1, k, f));
            link.plant()
        })
        .collect()
}

fn injected(what: Injected, from_tick: u64, ticks: u64) -> LoopbackLink {
    LoopbackLink::new(
        config(),
        &[Injection {
            from_tick,
            ticks,
            what,
        }],
    )
}

const F: f64 = 1.1e7;

#[test]
fn the_start_is_what_the_config_says_and_the_timeout_runs_from_t0() {
    // Handed over running: the previous controller's thrust, its seq (never ours).
    let link = LoopbackLink::new(config(), &[]);
    let steady = params().steady_thrust(V);
    assert_eq!(link.thrust_in_effect_n(), steady);
    assert_eq!(link.thrust_applied_n(), steady);
    assert_eq!(link.config().t0_ns, T0);
    assert_eq!(link.gate().applied_seq(), PREVIOUS_CONTROLLER_SEQ);
    let mut link = LoopbackLink::new(config(), &[]);
    let m = link.receive(0).unwrap();
    assert_eq!((m.seq, m.t_valid_ns), (1, T0));
    assert_eq!(m.cmd_seq_applied, PREVIOUS_CONTROLLER_SEQ);
    assert_eq!(m.f_u_applied_n, steady);
    assert_eq!(m.status, st::SENSOR_OK | st::EMULATED);
    assert_eq!(m.truth_valid, 1);
    // Nobody commands it: safe exactly at the timeout, no command applied.
    for k in 1..TIMEOUT_TICKS {
        link.advance_to(k);
        assert!(!link.gate().is_safe(), "tick {k}");
        assert_eq!(link.thrust_in_effect_n(), steady);
    }
    link.advance_to(TIMEOUT_TICKS);
    assert!(link.gate().is_safe());
    assert_eq!(link.thrust_in_effect_n(), SAFE);
    link.advance_to(TIMEOUT_TICKS + 1);
    let m = link.receive(TIMEOUT_TICKS + 1).unwrap();
    assert_eq!((m.cmd_seq_applied, m.f_u_applied_n), (0, SAFE));
    assert_eq!(m.status & st::SAFE_BEHAVIOUR, st::SAFE_BEHAVIOUR);
    assert_eq!(link.thrust_applied_n(), SAFE);

    // Fresh: the safe thrust until the first command, which is applied at once.
    let mut link = LoopbackLink::new(
        LoopbackConfig {
            start: PlantStart::Fresh,
            ..config()
        },
        &[],
    );
    let m = link.receive(0).unwrap();
    assert_eq!((m.cmd_seq_applied, m.f_u_applied_n), (0, SAFE));
    link.send(0, &cmd(1, 0, F));
    assert_eq!(link.thrust_in_effect_n(), F);
    assert_eq!(link.gate().applied_seq(), 1);

    // Gate settings outside the contract are refused.
    let bad = LoopbackConfig {
        safe_thrust_n: 2e7,
        ..config()
    };
    assert!(LoopbackLink::try_new(bad, &[]).is_err());
}

#[test]
fn commands_act_after_the_command_delay_and_samples_arrive_after_theirs() {
    let mut link = LoopbackLink::new(
        LoopbackConfig {
            command_delay_samples: 2,
            measurement_delay_samples: 3,
            ..config()
        },
        &[],
    );
    let steady = params().steady_thrust(V);
    assert!(
        link.receive(0).is_none(),
        "the first sample is 3 ticks away"
    );
    for k in 0..20u64 {
        link.advance_to(k);
        // The command of tick k - 2 acts from tick k on.
        let expected = if k < 2 { steady } else { 9e6 + (k - 2) as f64 };
        assert_eq!(link.thrust_in_effect_n(), expected, "tick {k}");
        if k >= 1 {
            let felt = if k < 3 { steady } else { 9e6 + (k - 3) as f64 };
            assert_eq!(link.thrust_applied_n(), felt, "tick {k}");
        }
        let m = link.receive(k);
        if k < 3 {
            assert!(m.is_none(), "tick {k}");
        } else {
            let m = m.unwrap();
            // Valid at D_{k-3}, reporting what acted from then on.
            assert_eq!((m.seq, m.t_valid_ns), (k - 2, T0 + (k - 3) * P), "tick {k}");
            // (a sample reports the thrust that acted over the period before it)
            let applied = if k < 6 { steady } else { 9e6 + (k - 6) as f64 };
            assert_eq!(m.f_u_applied_n, applied, "tick {k}");
        }
        link.send(k, &cmd(k + 1, k, 9e6 + k as f64));
    }
}

#[test]
fn the_plant_integrates_the_thrust_in_effect_against_the_load_at_each_deadline() {
    let load = LoadProfile::new(
        LOAD,
        &[LoadStep {
            t_s: 0.005,
            delta_n: 1e6,
        }],
        &[],
        0.0,
        1,
    )
    .unwrap();
    // The plant meets the step at 5 ms of plant time: identical to the constant load
    // up to the deadline of tick 5, not after it.
    let mut stepped = LoopbackLink::new(LoopbackConfig { load, ..config() }, &[]);
    let mut constant = LoopbackLink::new(config(), &[]);
    for l in [&mut stepped, &mut constant] {
        drive(l, 0, F);
    }
    for k in 1..=8 {
        stepped.advance_to(k);
        constant.advance_to(k);
        assert_eq!(stepped.plant() == constant.plant(), k <= 5, "tick {k}");
        stepped.send(k, &cmd(k + 1, k, F));
        constant.send(k, &cmd(k + 1, k, F));
    }
    let link = LoopbackLink::new(LoopbackConfig { load, ..config() }, &[]);
    assert_eq!(link.load_at(4), LOAD);
    assert_eq!(link.load_at(5), LOAD + 1e6);
    assert_eq!(link.deadline_ns(7), T0 + 7 * P);
    // Held at its steady thrust, the machine keeps its speed; more thrust speeds it up.
    let held = truth(100, params().steady_thrust(V));
    assert!((held[99].x2 - V).abs() < 1e-4, "{}", held[99].x2);
    assert!((held[99].x1 - 0.1 * V).abs() < 1e-5, "{}", held[99].x1);
    let pushed = truth(100, 1.28e7);
    assert!(pushed[99].x2 > 1.03 * V, "{}", pushed[99].x2);
    let eased = truth(100, F);
    assert!(eased[99].x2 < 0.8 * V, "{}", eased[99].x2);
    // The substeps: one per max_substep_s of the period.
    let coarse = {
        let mut l = LoopbackLink::new(
            LoopbackConfig {
                max_substep_s: 1e-3,
                ..config()
            },
            &[],
        );
        drive(&mut l, 10, F);
        l.plant()
    };
    let fine = {
        let mut l = LoopbackLink::new(config(), &[]);
        drive(&mut l, 10, F);
        l.plant()
    };
    assert_ne!(coarse.x2.to_bits(), fine.x2.to_bits());
}

#[test]
fn an_injection_covers_its_window_and_no_other_tick() {
    let mut link = injected(Injected::Lost, 5, 3);
    let got = drive(&mut link, 12, F);
    for (i, m) in got.iter().enumerate() {
        let k = i as u64 + 1;
        assert_eq!(m.is_none(), (5..8).contains(&k), "tick {k}");
        if let Some(m) = m {
            // A lost sample's seq is consumed: the receiver sees the gap.
            assert_eq!(m.seq, k + 1, "tick {k}");
        }
    }
    // An empty window covers nothing.
    let mut link = injected(Injected::Lost, 5, 0);
    assert!(drive(&mut link, 12, F).iter().all(Option::is_some));
}

#[test]
fn late_samples_arrive_late_and_the_newest_due_wins() {
    let mut link = injected(Injected::Late { ticks: 3 }, 5, 1);
    let got = drive(&mut link, 12, F);
    let at = |k: u64| got[(k - 1) as usize];
    assert!(at(5).is_none());
    assert_eq!(at(4).unwrap().t_valid_ns, T0 + 4 * P);
    assert_eq!(at(6).unwrap().t_valid_ns, T0 + 6 * P);
    // Due at 8 with the sample of 8: the newest of them is delivered.
    assert_eq!(at(8).unwrap().t_valid_ns, T0 + 8 * P);
    // Alone (the samples after it lost), it arrives exactly its ticks late.
    let mut link = LoopbackLink::new(
        config(),
        &[
            Injection {
                from_tick: 5,
                ticks: 1,
                what: Injected::Late { ticks: 3 },
            },
            Injection {
                from_tick: 6,
                ticks: 10,
                what: Injected::Lost,
            },
        ],
    );
    let got = drive(&mut link, 12, F);
    for k in 5..=12u64 {
        let m = got[(k - 1) as usize];
        assert_eq!(
            m.map(|m| m.t_valid_ns),
            (k == 8).then_some(T0 + 5 * P),
            "tick {k}"
        );
    }
    // A late sample queued behind later ones is delivered when it is due.
    let mut link = injected(Injected::Late { ticks: 2 }, 5, 1);
    link.send(0, &cmd(1, 0, F));
    for k in 1..=6 {
        link.advance_to(k);
        let m = link.receive(k);
        match k {
            5 => assert!(m.is_none()),
            6 => assert_eq!(m.unwrap().t_valid_ns, T0 + 6 * P),
            _ => assert_eq!(m.unwrap().t_valid_ns, T0 + k * P),
        }
        link.send(k, &cmd(k + 1, k, F));
    }
    link.advance_to(7);
    assert_eq!(link.receive(6), None, "nothing due before 7");
    assert_eq!(link.receive(7).unwrap().t_valid_ns, T0 + 7 * P);
}

#[test]
fn wire_faults_change_what_arrives_not_what_the_plant_end_stamped() {
    // Stale: the time of validity of the window's first sample, seq still new.
    let got = drive(&mut injected(Injected::Stale, 4, 3), 10, F);
    for k in 4..7u64 {
        let m = got[(k - 1) as usize].unwrap();
        assert_eq!((m.seq, m.t_valid_ns), (k + 1, T0 + 4 * P), "tick {k}");
    }
    assert_eq!(got[6].unwrap().t_valid_ns, T0 + 7 * P);
    // Duplicated: the previous sample again, no seq consumed.
    let got = drive(&mut injected(Injected::Duplicated, 4, 2), 10, F);
    for k in 4..6u64 {
        assert_eq!(got[(k - 1) as usize].unwrap(), got[2].unwrap(), "tick {k}");
    }
    assert_eq!(got[5].unwrap().seq, got[2].unwrap().seq + 1);
    // Reordered: the sample before the last one instead of the new one.
    let got = drive(&mut injected(Injected::Reordered, 5, 1), 10, F);
    assert_eq!(got[4].unwrap(), got[2].unwrap());
    assert_eq!(
        got[5].unwrap().seq,
        7,
        "the reordered tick's seq is consumed"
    );
    // Future-stamped and another schema.
    let got = drive(
        &mut injected(Injected::FutureStamped { ahead_ns: 777 }, 5, 1),
        10,
        F,
    );
    assert_eq!(got[4].unwrap().t_valid_ns, T0 + 5 * P + 777);
    assert_eq!(got[5].unwrap().t_valid_ns, T0 + 6 * P);
    let got = drive(&mut injected(Injected::Schema { version: 99 }, 5, 1), 10, F);
    assert_eq!(got[4].unwrap().schema_version, 99);
    assert_eq!(got[5].unwrap().schema_version, SCHEMA_VERSION);
    // None of these change the plant.
    let t = truth(10, F);
    let mut l = injected(Injected::Reordered, 5, 1);
    drive(&mut l, 10, F);
    assert_eq!(l.plant(), t[9]);
}

#[test]
fn sensor_faults_change_the_readings_on_their_window() {
    let t = truth(10, F);
    let x = |k: u64| t[(k - 1) as usize];
    let got = drive(&mut injected(Injected::NanX1, 5, 1), 10, F);
    let m5 = got[4].unwrap();
    assert!(m5.x1_m.is_nan() && m5.x2_mps == x(5).x2);
    assert_eq!(m5.status & st::SENSOR_OK, 0, "a NaN reading is not healthy");
    assert_eq!(got[5].unwrap().x1_m, x(6).x1);
    assert_eq!(got[5].unwrap().status & st::SENSOR_OK, st::SENSOR_OK);
    let got = drive(&mut injected(Injected::InfX2, 5, 1), 10, F);
    assert_eq!(got[4].unwrap().x2_mps, f64::INFINITY);
    assert_eq!(got[4].unwrap().x1_m, x(5).x1);
    let got = drive(
        &mut injected(Injected::JumpX1 { offset_m: 0.5 }, 5, 1),
        10,
        F,
    );
    assert_eq!(got[4].unwrap().x1_m, x(5).x1 + 0.5);
    assert_eq!(got[5].unwrap().x1_m, x(6).x1);
    let got = drive(&mut injected(Injected::FrozenX1, 4, 3), 10, F);
    for k in 4..7u64 {
        let m = got[(k - 1) as usize].unwrap();
        assert_eq!((m.x1_m, m.x2_mps), (x(4).x1, x(k).x2), "tick {k}");
        assert_eq!(m.t_valid_ns, T0 + k * P);
    }
    assert_eq!(got[6].unwrap().x1_m, x(7).x1);
    let got = drive(&mut injected(Injected::FrozenBoth, 4, 3), 10, F);
    for k in 4..7u64 {
        let m = got[(k - 1) as usize].unwrap();
        assert_eq!((m.x1_m, m.x2_mps), (x(4).x1, x(4).x2), "tick {k}");
    }
    assert_eq!(got[6].unwrap().x2_mps, x(7).x2);
    // The truth rides along.
    assert_eq!(got[8].unwrap().truth_z_m, x(9).z);
}

#[test]
fn the_sensors_add_noise_quantise_and_a_stroke_only_machine_sends_no_velocity() {
    let noisy = |sensors: SensorConfig| {
        let mut l = LoopbackLink::new(
            LoopbackConfig {
                sensors,
                ..config()
            },
            &[],
        );
        drive(&mut l, 50, F)
    };
    let t = truth(50, F);
    let clean = noisy(SensorConfig::default());
    assert!(
        clean
            .iter()
            .zip(&t)
            .all(|(m, s)| m.unwrap().x1_m == s.x1 && m.unwrap().x2_mps == s.x2)
    );
    let n = noisy(SensorConfig {
        noise_x1_m: 1e-5,
        noise_x2_mps: 1e-6,
        seed: 3,
        ..SensorConfig::default()
    });
    let dx1: Vec<f64> = n
        .iter()
        .zip(&t)
        .map(|(m, s)| m.unwrap().x1_m - s.x1)
        .collect();
    let dx2: Vec<f64> = n
        .iter()
        .zip(&t)
        .map(|(m, s)| m.unwrap().x2_mps - s.x2)
        .collect();
    assert!(dx1.iter().all(|d| d.abs() < 1e-4) && dx1.iter().any(|d| d.abs() > 1e-6));
    assert!(dx2.iter().all(|d| d.abs() < 1e-5) && dx2.iter().any(|d| d.abs() > 1e-7));
    let q = noisy(SensorConfig {
        quantization_x1_m: 1e-3,
        ..SensorConfig::default()
    });
    assert!(q.iter().all(|m| {
        let x = m.unwrap().x1_m / 1e-3;
        (x - x.round()).abs() < 1e-9
    }));
    let s = noisy(SensorConfig {
        stroke_only: true,
        ..SensorConfig::default()
    });
    assert!(s.iter().all(|m| m.unwrap().x2_mps.is_nan()));
}

#[test]
fn the_gate_rejects_flags_and_the_timeout_reports_no_command_applied() {
    let mut link = LoopbackLink::new(config(), &[]);
    link.send(0, &cmd(5, 0, F));
    link.advance_to(1);
    assert_eq!(link.receive(1).unwrap().cmd_seq_applied, 5);
    // A repeated seq, one going back, one from the future: rejected and flagged.
    for (i, bad) in [
        cmd(5, 1, 9e6),
        cmd(4, 1, 9e6),
        ThrustCommand {
            t_valid_ns: T0 + 2 * P + 1_000_000_000,
            ..cmd(6, 1, 9e6)
        },
    ]
    .iter()
    .enumerate()
    {
        let k = i as u64 + 1;
        link.send(k, bad);
        link.advance_to(k + 1);
        let m = link.receive(k + 1).unwrap();
        assert_eq!((m.cmd_seq_applied, m.f_u_applied_n), (5, F), "{bad:?}");
        assert_eq!(m.status & st::COMMAND_REJECTED, st::COMMAND_REJECTED);
    }
    assert_eq!(link.gate().counts().rejected, 3);
    // Silence after the last accepted command (tick 0): safe at the timeout.
    link.advance_to(TIMEOUT_TICKS - 1);
    assert!(!link.gate().is_safe());
    link.advance_to(TIMEOUT_TICKS);
    assert!(link.gate().is_safe());
    link.advance_to(TIMEOUT_TICKS + 1);
    let m = link.receive(TIMEOUT_TICKS + 1).unwrap();
    assert_eq!((m.cmd_seq_applied, m.f_u_applied_n), (0, SAFE));
}

#[test]
fn a_command_of_another_schema_ends_the_plant_end() {
    let mut link = LoopbackLink::new(config(), &[]);
    drive(&mut link, 5, F);
    assert_eq!(link.refused(), None);
    link.send(
        5,
        &ThrustCommand {
            schema_version: SCHEMA_VERSION + 1,
            ..cmd(7, 5, 9e6)
        },
    );
    let e = link.refused().unwrap();
    assert_eq!((e.peer, e.ours), (SCHEMA_VERSION + 1, SCHEMA_VERSION));
    assert_eq!(link.thrust_in_effect_n(), SAFE);
    for k in 6..20 {
        link.advance_to(k);
        assert_eq!(link.receive(k), None, "tick {k}");
        link.send(k, &cmd(k + 2, k, F));
    }
    assert_eq!(link.thrust_in_effect_n(), SAFE);
    assert_eq!(link.thrust_applied_n(), SAFE);
}

#[test]
fn a_plant_restart_is_down_for_its_window_and_comes_back_anew() {
    let mut link = injected(Injected::PlantRestart, 5, 3);
    let got = drive(&mut link, 15, F);
    for k in 5..8u64 {
        assert!(got[(k - 1) as usize].is_none(), "down at tick {k}");
    }
    // Back at tick 8 with seq 1 and its safe thrust: the commands of the window were
    // never read, the one of tick 8 is the first it takes.
    let back = got[7].unwrap();
    assert_eq!((back.seq, back.t_valid_ns), (1, T0 + 8 * P));
    assert_eq!((back.cmd_seq_applied, back.f_u_applied_n), (0, SAFE));
    assert_eq!(back.status & st::SAFE_BEHAVIOUR, 0);
    let next = got[8].unwrap();
    assert_eq!(
        (next.seq, next.cmd_seq_applied, next.f_u_applied_n),
        (2, 9, F)
    );
    // Down, the plant felt the safe thrust.
    let mut l = injected(Injected::PlantRestart, 5, 3);
    drive(&mut l, 6, F);
    assert_eq!(l.thrust_applied_n(), SAFE);
    // Its new life starts when it comes back: the timeout runs from then, however
    // long it was down.
    // (Two windows: the second life's timeout runs from the end of its own.)
    let window = |from_tick: u64, ticks: u64| Injection {
        from_tick,
        ticks,
        what: Injected::PlantRestart,
    };
    let mut l = LoopbackLink::new(config(), &[window(1, 3), window(5, 2 * TIMEOUT_TICKS)]);
    l.advance_to(5 + 2 * TIMEOUT_TICKS);
    assert!(!l.gate().is_safe());
    l.advance_to(5 + 3 * TIMEOUT_TICKS - 1);
    assert!(!l.gate().is_safe());
    l.advance_to(5 + 3 * TIMEOUT_TICKS);
    assert!(l.gate().is_safe());
    // Two restarts: each comes back at the end of its own window.
    let mut l = LoopbackLink::new(
        config(),
        &[
            Injection {
                from_tick: 5,
                ticks: 3,
                what: Injected::PlantRestart,
            },
            Injection {
                from_tick: 20,
                ticks: 2 * TIMEOUT_TICKS,
                what: Injected::PlantRestart,
            },
        ],
    );
    let got = drive(&mut l, 130, F);
    let downs: Vec<u64> = (1..=130u64)
        .filter(|k| got[(k - 1) as usize].is_none())
        .collect();
    let expected: Vec<u64> = (5..8).chain(20..20 + 2 * TIMEOUT_TICKS).collect();
    assert_eq!(downs, expected);
    let back = 20 + 2 * TIMEOUT_TICKS;
    assert_eq!(got[(back - 1) as usize].unwrap().seq, 1, "the second life");
    for k in back..=back + 5 {
        let m = got[(k - 1) as usize].unwrap();
        assert_eq!(
            m.status & st::SAFE_BEHAVIOUR,
            0,
            "tick {k}: its timeout runs from {back}"
        );
    }
    // With a command delay, what was on its way when it went down is never applied.
    let mut l = LoopbackLink::new(
        LoopbackConfig {
            command_delay_samples: 3,
            ..config()
        },
        &[Injection {
            from_tick: 5,
            ticks: 2,
            what: Injected::PlantRestart,
        }],
    );
    let got = drive(&mut l, 12, F);
    // Back at 7: the commands of ticks 2..=6 are gone; the one of 7 acts from 10.
    for k in 7..=10u64 {
        assert_eq!(
            got[(k - 1) as usize].unwrap().cmd_seq_applied,
            0,
            "tick {k}"
        );
    }
    assert_eq!(got[10].unwrap().cmd_seq_applied, 8);
    // A restart while samples are on their way forgets them.
    let mut l = LoopbackLink::new(
        LoopbackConfig {
            measurement_delay_samples: 2,
            ..config()
        },
        &[Injection {
            from_tick: 5,
            ticks: 1,
            what: Injected::PlantRestart,
        }],
    );
    let got = drive(&mut l, 10, F);
    assert!(got[4].is_none() && got[5].is_none() && got[6].is_none());
    assert_eq!(got[7].unwrap().seq, 1);
}

#[test]
fn a_stalled_controller_skips_its_window() {
    let mut cl = closed_loop(&[Injection {
        from_tick: 10,
        ticks: 5,
        what: Injected::ControllerStall,
    }]);
    for k in 0..30 {
        let t = cl.tick(&[], false);
        assert_eq!(t.index, k);
        assert_eq!(t.step.is_none(), (10..15).contains(&k), "tick {k}");
        assert_eq!(cl.link.controller_stalled(k), (10..15).contains(&k));
        if k == 15 {
            let (tick, _) = t.input.unwrap();
            assert_eq!(tick.elapsed_ns, 6 * P, "the tick after the stall spans it");
        }
        if k == 0 {
            assert_eq!(t.input.unwrap().0.elapsed_ns, P);
        }
    }
    assert_eq!((cl.executed(), cl.skipped(), cl.next_index()), (25, 5, 30));
}

fn closed_loop(injections: &[Injection]) -> ClosedLoop {
    closed_loop_with(config(), injections)
}

fn closed_loop_with(lc: LoopbackConfig, injections: &[Injection]) -> ClosedLoop {
    let f_u0_n = params().steady_thrust(V);
    let pc = ProgramConfig {
        controller: ControllerConfig {
            f_u0_n,
            ..ControllerConfig::example(LawKind::Backstepping)
        },
        limits: LinkLimits {
            stale_periods: 8,
            stale_ns: 8 * P,
            lost_ns: 50 * P,
            future_tolerance_ns: P,
            gap_storm_gaps: 20,
            gap_storm_window: 1000,
        },
        period_ns: P,
        velocity_max_mps: 5e-3,
        overrun_budget: 10,
        overrun_window: 100,
    };
    ClosedLoop::new(
        ControllerProgram::new(pc, T0),
        LoopbackLink::new(lc, injections),
    )
}

#[test]
fn a_command_sent_late_acts_from_when_it_was_sent() {
    let mut link = LoopbackLink::new(config(), &[]);
    link.send(0, &cmd(1, 0, 9e6));
    link.advance_to(1);
    // Sent a quarter period after the deadline: 9 MN for a quarter, 11 MN after.
    link.send_at(1, T0 + P + P / 4, &cmd(2, 1, F));
    link.advance_to(2);
    let felt = link.thrust_applied_n();
    assert!((felt - (0.25 * 9e6 + 0.75 * F)).abs() < 1e-6, "{felt}");
    // A late send that changes nothing, or one a whole period late, splits nothing.
    link.send_at(2, T0 + 2 * P + P / 2, &cmd(3, 2, F));
    link.advance_to(3);
    assert_eq!(link.thrust_applied_n(), F);
    link.send_at(3, T0 + 4 * P, &cmd(4, 3, 9e6));
    link.advance_to(4);
    assert_eq!(link.thrust_applied_n(), 9e6);
    // The plant moved as if the thrust had switched at the send.
    let split = {
        let mut a = LoopbackLink::new(config(), &[]);
        a.send(0, &cmd(1, 0, 9e6));
        a.advance_to(1);
        a.send_at(1, T0 + P + P / 4, &cmd(2, 1, F));
        a.advance_to(2);
        a.plant()
    };
    let at_deadline = {
        let mut a = LoopbackLink::new(config(), &[]);
        a.send(0, &cmd(1, 0, 9e6));
        a.advance_to(1);
        a.send(1, &cmd(2, 1, F));
        a.advance_to(2);
        a.plant()
    };
    assert!(split.x2 < at_deadline.x2);
}

fn jitter(j: TimingJitter, n: u64) -> (ClosedLoop, Vec<u64>, Vec<Option<u64>>) {
    let mut cl = closed_loop_with(
        LoopbackConfig {
            jitter: Some(j),
            ..config()
        },
        &[],
    );
    let mut latencies = Vec::new();
    let mut arrivals = Vec::new();
    for _ in 0..n {
        let t = cl.tick(&[], false);
        if let Some(s) = t.step {
            latencies.push(s.record.timing.wake_latency_ns);
            let (tick, m) = t.input.unwrap();
            // The cycle runs the newest deadline passed, as the run loop's schedule.
            assert!(tick.now_ns >= tick.deadline_ns && tick.now_ns < tick.deadline_ns + P);
            assert_eq!(s.record.timing.executed, cl.executed());
            assert_eq!(s.record.timing.skipped, cl.skipped());
            arrivals.push(m.map(|m| tick.deadline_ns - m.t_valid_ns));
        }
    }
    (cl, latencies, arrivals)
}

const QUIET: TimingJitter = TimingJitter {
    wake_median_ns: 0.0,
    wake_p99_ns: 0.0,
    stall_probability: 0.0,
    stall_max_ns: 0.0,
    late_probability: 0.0,
    late_max_ticks: 1,
    seed: 11,
};

#[test]
fn the_wake_latency_is_log_normal_with_the_given_median_and_p99() {
    let (cl, lat, _) = jitter(
        TimingJitter {
            wake_median_ns: 20_000.0,
            wake_p99_ns: 100_000.0,
            ..QUIET
        },
        20_000,
    );
    assert_eq!(cl.skipped(), 0, "a p99 of 0.1 periods skips nothing");
    let frac = |bound: u64| lat.iter().filter(|&&l| l <= bound).count() as f64 / lat.len() as f64;
    assert!((frac(20_000) - 0.5).abs() < 0.02, "{}", frac(20_000));
    assert!((frac(100_000) - 0.99).abs() < 0.004, "{}", frac(100_000));
    // P(L <= median / 4) = Phi(ln(1/4) / sigma), sigma = ln(5) / z99: 0.0226.
    assert!((frac(5_000) - 0.0226).abs() < 0.005, "{}", frac(5_000));
    // Without latency and stalls, every cycle wakes at its deadline.
    let (_, lat, _) = jitter(QUIET, 100);
    assert!(lat.iter().all(|&l| l == 0));
}

#[test]
fn stalls_skip_deadlines_as_the_schedule_does() {
    let (cl, lat, _) = jitter(
        TimingJitter {
            stall_probability: 0.05,
            wake_p99_ns: 100_000.0,
            stall_max_ns: 3_500_000.0,
            ..QUIET
        },
        20_000,
    );
    let stalls = lat.iter().filter(|&&l| l >= 100_000).count() as f64;
    let n = cl.executed() as f64;
    assert!(stalls / n > 0.035 && stalls / n < 0.065, "{}", stalls / n);
    assert!(lat.iter().all(|&l| l <= 3_500_000));
    // A stall of a period or more skips the deadlines it passed.
    let long = lat.iter().filter(|&&l| l >= P).count() as u64;
    assert!(cl.skipped() >= long && cl.skipped() > 0);
    assert_eq!(cl.executed() + cl.skipped(), 20_000);
    // Log-uniform in [p99, max]: about as many stalls below 0.59 ms as above.
    let below = lat
        .iter()
        .filter(|&&l| (100_000..592_000).contains(&l))
        .count() as f64;
    assert!((below / stalls - 0.5).abs() < 0.1, "{}", below / stalls);
}

#[test]
fn late_samples_arrive_up_to_the_given_periods_late_and_in_order() {
    let (_, _, arrivals) = jitter(
        TimingJitter {
            late_probability: 0.1,
            late_max_ticks: 3,
            ..QUIET
        },
        20_000,
    );
    let late = arrivals
        .iter()
        .filter(|a| matches!(a, Some(d) if *d > 0))
        .count() as f64;
    let missing = arrivals.iter().filter(|a| a.is_none()).count() as f64;
    let n = arrivals.len() as f64;
    // A late sample holds the ones behind it: the cycles it spans receive nothing,
    // and the newest due is delivered (rarely the late one itself).
    assert!(missing / n > 0.12 && missing / n < 0.22, "{}", missing / n);
    assert!(late / n > 0.008 && late / n < 0.03, "{}", late / n);
    assert!(arrivals.iter().flatten().all(|&d| d <= 3 * P));
    assert!(arrivals.iter().flatten().any(|&d| d == 3 * P));
    assert!(arrivals.iter().flatten().any(|&d| d == P));
}

#[test]
fn the_rest_of_a_period_after_a_late_command_runs_at_its_plant_time() {
    // A load step inside the period, after the send: the part after the send meets it
    // when the period without a split does (to the substeps: 0.3 % of the step here).
    let load = LoadProfile::new(
        LOAD,
        &[LoadStep {
            t_s: 0.0015,
            delta_n: 3e6,
        }],
        &[],
        0.0,
        1,
    )
    .unwrap();
    let run = |late: bool| {
        let mut l = LoopbackLink::new(LoopbackConfig { load, ..config() }, &[]);
        l.send(0, &cmd(1, 0, F));
        l.advance_to(1);
        if late {
            // One ulp more: a new thrust, so the period is split at the send.
            l.send_at(1, T0 + P + P / 4, &cmd(2, 1, F.next_up()));
        } else {
            l.send(1, &cmd(2, 1, F));
        }
        l.advance_to(2);
        l.plant()
    };
    let (split, whole) = (run(true), run(false));
    let moved = (truth(2, F)[1].x2 - whole.x2).abs();
    assert!(moved > 1e-7, "the step moves the machine: {moved}");
    assert!(
        (split.x2 - whole.x2).abs() < 0.05 * moved,
        "{} against {} (the step moves x2 by {moved})",
        split.x2,
        whole.x2
    );
}
