//! The cases of the contract. Each starts its plant(s) in a domain of its own, plays the
//! controller's end, and checks every measurement it received against the invariants of
//! [`check_stream`] on top of what the case itself asserts.

use std::time::{Duration, Instant};

use shield_protocol::{
    CommandMode, ProcessState, SCHEMA_VERSION, ThrustCommand, measurement_status as st,
};

use shield_plant_contract::ensure;
use shield_plant_contract::rules::{
    self, BAD, Check, bad_kind_reuses_seq, check_stream, ms, near, rejected, safe, show, spoil,
    thrusts,
};

use super::{
    Case, CaseDomain, Contract, ControllerEnd, Observer, PlantUnderTest, Received, RunningPlant,
    Violation, mono_ns,
};
use crate::end::Pacing;

/// Scheduling slack the suite allows on top of the contract's own figures (timeout, a
/// period or two): the suite runs on shared, loaded test machines.
const SLACK: Duration = Duration::from_millis(150);
/// How long a plant may take to publish its first measurement after it was started.
const START: Duration = Duration::from_secs(5);

/// How long one step waits for the next measurement.
fn step_wait(c: &Contract) -> Duration {
    Duration::from_nanos(2 * c.period_ns) + Duration::from_millis(20)
}

fn timeout(c: &Contract) -> Duration {
    Duration::from_nanos(c.command_timeout_ns)
}

/// The longest a plant may take to show its safe behaviour after the last command: the
/// timeout, checked once per period, published the period after, plus [`SLACK`].
fn safe_within(c: &Contract) -> Duration {
    timeout(c) + Duration::from_nanos(2 * c.period_ns) + SLACK
}

fn show_last(o: &Observer) -> String {
    rules::show_last(&o.received)
}

/// Start an instance and keep it for the end of the case (stop, log).
fn start<P: PlantUnderTest>(imp: &P, domain: &CaseDomain, plants: &mut Vec<P::Running>) -> Check {
    plants.push(imp.start(domain.tag())?);
    Ok(())
}

/// The controller's end, connected: one of its commands has been applied.
fn connect(c: &Contract, domain: &CaseDomain) -> Result<ControllerEnd, Violation> {
    let mut ctrl = ControllerEnd::open(domain.config(), c.role, Duration::from_secs(2))?;
    let applied = ctrl.drive_until(
        START,
        c.safe_thrust_n,
        CommandMode::Normal,
        step_wait(c),
        |r, _| r.m.cmd_seq_applied > 0 && !safe(r) && !rejected(r),
    )?;
    ensure!(
        applied.is_some(),
        "no measurement applied any of the controller's commands within {START:?} of start; last: {}",
        show_last(&ctrl.obs)
    );
    Ok(ctrl)
}

/// Command `f` until a measurement shows a command of at least `from_seq` applied with `f`.
fn applied(
    c: &Contract,
    ctrl: &mut ControllerEnd,
    f: f64,
    mode: CommandMode,
    within: Duration,
    what: &str,
) -> Result<Received, Violation> {
    let from_seq = ctrl.seq + 1;
    let r = ctrl.drive_until(within, f, mode, step_wait(c), |r, _| {
        r.m.cmd_seq_applied >= from_seq && near(c, r.m.f_u_applied_n, f) && !safe(r) && !rejected(r)
    })?;
    r.ok_or_else(|| {
        Violation(format!(
            "{what}: {mode} {f} N not applied within {within:?}; last: {}",
            show_last(&ctrl.obs)
        ))
    })
}

pub(super) fn run_case<P: PlantUnderTest>(
    imp: &P,
    c: &Contract,
    case: Case,
    log: &mut String,
) -> Check {
    let domain = CaseDomain::new(&imp.prefix_tag(case))?;
    let mut plants: Vec<P::Running> = Vec::new();
    let result = match case {
        Case::HeartbeatAndSchema => heartbeat_and_schema(imp, c, &domain, &mut plants),
        Case::SeqAndTimeOfValidity => seq_and_time_of_validity(imp, c, &domain, &mut plants),
        Case::ValidCommandsAreApplied => valid_commands_are_applied(imp, c, &domain, &mut plants),
        Case::InvalidCommandsAreRejected => {
            invalid_commands_are_rejected(imp, c, &domain, &mut plants)
        }
        Case::SafeThrustWithoutController => {
            safe_thrust_without_controller(imp, c, &domain, &mut plants)
        }
        Case::TimeoutGivesSafeBehaviour => {
            timeout_gives_safe_behaviour(imp, c, &domain, &mut plants)
        }
        Case::RestartedControllerIsTakenBack => {
            restarted_controller_is_taken_back(imp, c, &domain, &mut plants)
        }
        Case::RestartedPlantStartsAnew => restarted_plant_starts_anew(imp, c, &domain, &mut plants),
        Case::SchemaMismatchIsRefused => schema_mismatch_is_refused(imp, c, &domain, &mut plants),
        Case::SecondSourceIsRefused => second_source_is_refused(imp, c, &domain, &mut plants),
    };
    for p in &mut plants {
        if p.exit().is_none() {
            let _ = p.stop();
        }
        log.push_str(&p.log());
    }
    drop(plants);
    drop(domain);
    result
}

fn heartbeat_and_schema<P: PlantUnderTest>(
    imp: &P,
    c: &Contract,
    domain: &CaseDomain,
    plants: &mut Vec<P::Running>,
) -> Check {
    let mut obs = Observer::open(domain.config(), "conformance-observer", c.role)?;
    start(imp, domain, plants)?;
    let first = obs.watch(START, |_| true)?;
    ensure!(first.is_some(), "no measurement within {START:?} of start");
    let end = Instant::now() + Duration::from_secs(1);
    while obs.heartbeats_seen.is_empty() && Instant::now() < end {
        obs.watch_for(Duration::from_millis(10))?;
    }
    let Some((hb, _)) = obs.heartbeats_seen.first().copied() else {
        return Err(Violation(format!(
            "no heartbeat on the {} service within 1 s of the first measurement",
            c.role
        )));
    };
    ensure!(
        hb.schema_version == SCHEMA_VERSION && hb.role == c.role.as_u32() && hb.pid != 0,
        "heartbeat {hb:?}: expected schema {SCHEMA_VERSION}, role {} and a pid",
        c.role
    );
    ensure!(
        ProcessState::try_from(hb.state).is_ok(),
        "heartbeat state {} is not a ProcessState",
        hb.state
    );
    ensure!(
        obs.received.iter().all(|r| r.m.status & st::SENSOR_OK != 0),
        "a healthy plant reports SENSOR_OK: {}",
        show_last(&obs)
    );
    let mut ctrl = connect(c, domain)?;
    let (fa, _) = thrusts(c);
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_millis(400) {
        ctrl.step(fa, CommandMode::Normal, step_wait(c))?;
    }
    let seen = &ctrl.obs.heartbeats_seen;
    ensure!(
        seen.len() >= 2,
        "{} heartbeat(s) in 400 ms while commanded (at least one per 200 ms expected)",
        seen.len()
    );
    ensure!(
        seen.iter()
            .any(|(h, _)| h.state == ProcessState::Running.as_u32()),
        "no heartbeat says running while commanded: {seen:?}"
    );
    ensure!(
        seen.windows(2).all(|w| w[1].0.seq > w[0].0.seq),
        "heartbeat seq not increasing: {seen:?}"
    );
    obs.poll()?;
    check_stream(c, &obs.received)?;
    check_stream(c, &ctrl.obs.received)
}

fn seq_and_time_of_validity<P: PlantUnderTest>(
    imp: &P,
    c: &Contract,
    domain: &CaseDomain,
    plants: &mut Vec<P::Running>,
) -> Check {
    start(imp, domain, plants)?;
    let mut ctrl = connect(c, domain)?;
    let (fa, _) = thrusts(c);
    let from = ctrl.obs.received.len();
    match c.pacing {
        Pacing::Lockstep => {
            for k in 0..300 {
                let before = ctrl.obs.received.len();
                let prev = ctrl.obs.last();
                let answer = ctrl.step(fa, CommandMode::Normal, step_wait(c))?;
                let Some(a) = answer else {
                    return Err(Violation(format!(
                        "lockstep: no answer to command {} ({k} of 300) within {:?}",
                        ctrl.seq,
                        step_wait(c)
                    )));
                };
                ensure!(
                    ctrl.obs.received.len() == before + 1,
                    "lockstep: command {} answered by {} measurements",
                    ctrl.seq,
                    ctrl.obs.received.len() - before
                );
                ensure!(
                    a.m.cmd_seq_applied == ctrl.seq && near(c, a.m.f_u_applied_n, fa),
                    "lockstep: the answer to command {} ({fa} N) does not apply it: {}",
                    ctrl.seq,
                    show(&a)
                );
                if let Some(p) = prev {
                    ensure!(
                        a.m.seq == p.m.seq + 1,
                        "lockstep: seq must grow by one per answer: {} then {}",
                        show(&p),
                        show(&a)
                    );
                }
            }
        }
        Pacing::Periodic => {
            let t0 = Instant::now();
            while t0.elapsed() < Duration::from_millis(300) {
                ctrl.step(fa, CommandMode::Normal, step_wait(c))?;
            }
            let got = &ctrl.obs.received[from..];
            let (Some(a), Some(b)) = (got.first(), got.last()) else {
                return Err(Violation("no measurements in 300 ms".into()));
            };
            let periods = (b.m.t_valid_ns - a.m.t_valid_ns) as f64 / c.period_ns as f64;
            let seqs = (b.m.seq - a.m.seq) as f64;
            ensure!(
                periods > 50.0 && seqs <= periods * 1.02 + 1.0 && seqs >= 0.5 * periods,
                "periodic: {seqs} seqs over {periods:.1} periods of validity time (one measurement per period expected)"
            );
            ensure!(
                near(c, b.m.f_u_applied_n, fa) && b.m.cmd_seq_applied + 5 >= ctrl.seq,
                "periodic: the newest measurement does not apply the newest commands (seq {}): {}",
                ctrl.seq,
                show(b)
            );
            ensure!(
                got.windows(2)
                    .all(|w| w[1].m.cmd_seq_applied >= w[0].m.cmd_seq_applied),
                "periodic: cmd_seq_applied went backwards while commanded"
            );
        }
    }
    check_stream(c, &ctrl.obs.received)
}

fn valid_commands_are_applied<P: PlantUnderTest>(
    imp: &P,
    c: &Contract,
    domain: &CaseDomain,
    plants: &mut Vec<P::Running>,
) -> Check {
    start(imp, domain, plants)?;
    let mut ctrl = connect(c, domain)?;
    let (fa, fb) = thrusts(c);
    for (f, mode) in [
        (c.p_max_n, CommandMode::Normal),
        (0.01 * c.p_max_n, CommandMode::SafeHold),
        (c.safe_thrust_n, CommandMode::SafeRamp),
        (fa, CommandMode::Stopping),
        (fb, CommandMode::Normal),
    ] {
        applied(
            c,
            &mut ctrl,
            f,
            mode,
            Duration::from_secs(1),
            "valid command",
        )?;
    }
    check_stream(c, &ctrl.obs.received)
}

fn bad_command(
    c: &Contract,
    ctrl: &mut ControllerEnd,
    kind: &str,
    applied_seq: u64,
    other_f: f64,
) -> ThrustCommand {
    let now = mono_ns();
    let mut cmd = if bad_kind_reuses_seq(kind) {
        ThrustCommand {
            seq: applied_seq,
            t_valid_ns: now,
            answers_measurement_seq: ctrl.obs.last().map_or(0, |r| r.m.seq),
            f_u_n: other_f,
            schema_version: SCHEMA_VERSION,
            mode: CommandMode::Normal.as_u32(),
        }
    } else {
        ctrl.command(other_f, CommandMode::Normal)
    };
    spoil(c, kind, &mut cmd, applied_seq, now);
    cmd
}

fn invalid_commands_are_rejected<P: PlantUnderTest>(
    imp: &P,
    c: &Contract,
    domain: &CaseDomain,
    plants: &mut Vec<P::Running>,
) -> Check {
    start(imp, domain, plants)?;
    let mut ctrl = connect(c, domain)?;
    let (fa, fb) = thrusts(c);
    // A rejected command does not restart the plant's timeout: the flag must come well
    // before it runs out.
    let flag_within = (timeout(c) / 2).max(Duration::from_nanos(3 * c.period_ns));
    for (i, kind) in BAD.iter().enumerate() {
        let (good, other) = if i % 2 == 0 { (fa, fb) } else { (fb, fa) };
        let g = applied(
            c,
            &mut ctrl,
            good,
            CommandMode::Normal,
            Duration::from_secs(1),
            &format!("before the {kind} command"),
        )?;
        // The plant must have read the newest write before the bad one replaces it (a
        // periodic plant may lag one write), or a "stale" seq would not be stale to it.
        let gseq = ctrl.seq;
        if g.m.cmd_seq_applied != gseq {
            let seen = ctrl
                .obs
                .watch(2 * step_wait(c), |r| r.m.cmd_seq_applied == gseq)?;
            ensure!(
                seen.is_some(),
                "command {gseq} not applied within {:?} of writing it; last: {}",
                2 * step_wait(c),
                show_last(&ctrl.obs)
            );
        }
        ensure!(gseq >= 2, "seq {gseq} too small to go back from");
        let bad = bad_command(c, &mut ctrl, kind, gseq, other);
        ctrl.send(bad);
        let sent_at = mono_ns();
        let from = ctrl.obs.received.len();
        let flagged = ctrl
            .obs
            .watch(flag_within, |r| r.at_ns >= sent_at && rejected(r))?;
        ensure!(
            flagged.is_some(),
            "{kind} command (seq {}, {} N, mode {}, t_valid {}) not flagged COMMAND_REJECTED within {flag_within:?}; last: {}",
            bad.seq,
            bad.f_u_n,
            bad.mode,
            bad.t_valid_ns,
            show_last(&ctrl.obs)
        );
        for r in &ctrl.obs.received[from..] {
            ensure!(
                r.m.cmd_seq_applied == gseq && near(c, r.m.f_u_applied_n, good) && !safe(r),
                "{kind} command (seq {}, {} N) applied or the thrust changed from command {gseq} at {good} N: {}",
                bad.seq,
                bad.f_u_n,
                show(r)
            );
        }
    }
    let last = applied(
        c,
        &mut ctrl,
        fa,
        CommandMode::Normal,
        Duration::from_secs(1),
        "after the rejections",
    )?;
    ensure!(
        !rejected(&last),
        "COMMAND_REJECTED not cleared by a good command"
    );
    // A controller whose every command is rejected is not in control: rejected commands
    // do not restart the timeout, the safe behaviour follows.
    let last_good = ctrl.last_sent.map_or(0, |(_, at)| at);
    let end = Instant::now() + safe_within(c);
    let mut went_safe = None;
    while went_safe.is_none() && Instant::now() < end {
        let cmd = ctrl.command(f64::NAN, CommandMode::Normal);
        ctrl.send(cmd);
        went_safe = ctrl.obs.watch(step_wait(c), safe)?;
    }
    let Some(s) = went_safe else {
        return Err(Violation(format!(
            "commands all rejected for {:?}: no SAFE_BEHAVIOUR (a rejected command must not restart the timeout); last: {}",
            safe_within(c),
            show_last(&ctrl.obs)
        )));
    };
    ensure!(
        // (the newest good write may have been overwritten unread: one period earlier)
        s.at_ns + 2 * c.period_ns >= last_good + c.command_timeout_ns,
        "SAFE_BEHAVIOUR {:.1} ms after the last good command, before the timeout",
        ms(s.at_ns - last_good)
    );
    check_stream(c, &ctrl.obs.received)
}

fn safe_thrust_without_controller<P: PlantUnderTest>(
    imp: &P,
    c: &Contract,
    domain: &CaseDomain,
    plants: &mut Vec<P::Running>,
) -> Check {
    let mut obs = Observer::open(domain.config(), "conformance-observer", c.role)?;
    start(imp, domain, plants)?;
    let Some(first) = obs.watch(START, |_| true)? else {
        return Err(Violation(format!(
            "no measurement within {START:?} of start"
        )));
    };
    match c.pacing {
        Pacing::Periodic => {
            let s = obs.watch(safe_within(c), safe)?;
            ensure!(
                s.is_some(),
                "no SAFE_BEHAVIOUR within {:?} of the first measurement without a controller; last: {}",
                safe_within(c),
                show_last(&obs)
            );
            let n0 = obs.received.len();
            obs.watch_for(Duration::from_millis(200))?;
            let n = obs.received.len() - n0;
            let expected = 200e6 / c.period_ns as f64;
            ensure!(
                n as f64 >= 0.3 * expected,
                "{n} measurements in 200 ms of safe behaviour (about {expected:.0} expected): a plant keeps publishing"
            );
            ensure!(
                obs.received[n0..].iter().all(safe),
                "left the safe behaviour without a controller"
            );
        }
        Pacing::Lockstep => {
            obs.watch_for(timeout(c) + Duration::from_millis(200))?;
            for r in &obs.received {
                ensure!(
                    r.m.x1_m == first.m.x1_m && r.m.x2_mps == first.m.x2_mps,
                    "a lockstep plant without commands is frozen, but moved: {} then {}",
                    show(&first),
                    show(r)
                );
            }
        }
    }
    for r in &obs.received {
        ensure!(
            near(c, r.m.f_u_applied_n, c.safe_thrust_n) && r.m.cmd_seq_applied == 0,
            "without a controller the plant applies its safe thrust {} N: {}",
            c.safe_thrust_n,
            show(r)
        );
    }
    check_stream(c, &obs.received)
}

fn timeout_gives_safe_behaviour<P: PlantUnderTest>(
    imp: &P,
    c: &Contract,
    domain: &CaseDomain,
    plants: &mut Vec<P::Running>,
) -> Check {
    start(imp, domain, plants)?;
    let mut ctrl = connect(c, domain)?;
    let (fa, fb) = thrusts(c);
    applied(
        c,
        &mut ctrl,
        fa,
        CommandMode::Normal,
        Duration::from_secs(1),
        "before the silence",
    )?;
    for _ in 0..30 {
        ctrl.step(fa, CommandMode::Normal, step_wait(c))?;
    }
    let Some((_, last_write)) = ctrl.last_sent else {
        return Err(Violation("nothing sent".into()));
    };
    let from = ctrl.obs.received.len();
    let Some(s) = ctrl.obs.watch(safe_within(c), safe)? else {
        return Err(Violation(format!(
            "no SAFE_BEHAVIOUR within {:?} after the last command; last: {}",
            safe_within(c),
            show_last(&ctrl.obs)
        )));
    };
    let after = s.at_ns.saturating_sub(last_write);
    ensure!(
        after >= c.command_timeout_ns,
        "SAFE_BEHAVIOUR {:.1} ms after the last command, before the timeout of {:.1} ms",
        ms(after),
        ms(c.command_timeout_ns)
    );
    for r in ctrl.obs.received[from..].iter().take_while(|r| !safe(r)) {
        ensure!(
            near(c, r.m.f_u_applied_n, fa),
            "before the timeout the plant holds the last command's {fa} N: {}",
            show(r)
        );
    }
    // The safe behaviour lasts while the controller is silent, across the board
    // re-open probes (the silent controller's last command is not new), and the plant
    // keeps publishing.
    let n0 = ctrl.obs.received.len();
    ctrl.obs.watch_for(Duration::from_millis(350))?;
    let tail = &ctrl.obs.received[n0..];
    let expected = 350e6 / c.period_ns as f64;
    ensure!(
        tail.len() as f64 >= 0.3 * expected,
        "{} measurements in 350 ms of safe behaviour (about {expected:.0} expected): a plant keeps publishing",
        tail.len()
    );
    if let Some(r) = tail.iter().find(|r| !safe(r)) {
        return Err(Violation(format!(
            "left the safe behaviour while the controller was silent (its stale command taken again?): {}",
            show(r)
        )));
    }
    // The same controller speaks again: taken back.
    applied(
        c,
        &mut ctrl,
        fb,
        CommandMode::Normal,
        Duration::from_millis(1500),
        "the silent controller speaking again",
    )?;
    check_stream(c, &ctrl.obs.received)
}

fn restarted_controller_is_taken_back<P: PlantUnderTest>(
    imp: &P,
    c: &Contract,
    domain: &CaseDomain,
    plants: &mut Vec<P::Running>,
) -> Check {
    start(imp, domain, plants)?;
    let mut obs = Observer::open(domain.config(), "conformance-observer", c.role)?;
    let mut ctrl = connect(c, domain)?;
    let (fa, fb) = thrusts(c);
    applied(
        c,
        &mut ctrl,
        fa,
        CommandMode::Normal,
        Duration::from_secs(1),
        "first controller",
    )?;
    let old_seq = ctrl.seq;
    check_stream(c, &ctrl.obs.received)?;
    drop(ctrl);
    obs.poll()?;
    let s = obs.watch(safe_within(c), safe)?;
    ensure!(
        s.is_some(),
        "no SAFE_BEHAVIOUR within {:?} after the controller ended; last: {}",
        safe_within(c),
        show_last(&obs)
    );
    let board_within = timeout(c) + Duration::from_secs(1);
    let mut ctrl = ControllerEnd::open(domain.config(), c.role, board_within).map_err(|e| {
        Violation(format!(
            "a restarted controller could not create its command board within {board_within:?} (the plant must release the old one): {e}"
        ))
    })?;
    let back = applied(
        c,
        &mut ctrl,
        fb,
        CommandMode::Normal,
        Duration::from_millis(1500),
        "the restarted controller",
    )?;
    ensure!(
        back.m.cmd_seq_applied < old_seq || old_seq < 20,
        "the restarted controller's seq starts at 1: {}",
        show(&back)
    );
    for _ in 0..20 {
        ctrl.step(fb, CommandMode::Normal, step_wait(c))?;
    }
    applied(
        c,
        &mut ctrl,
        fa,
        CommandMode::Normal,
        Duration::from_secs(1),
        "the restarted controller, later",
    )?;
    obs.poll()?;
    check_stream(c, &obs.received)?;
    check_stream(c, &ctrl.obs.received)
}

fn restarted_plant_starts_anew<P: PlantUnderTest>(
    imp: &P,
    c: &Contract,
    domain: &CaseDomain,
    plants: &mut Vec<P::Running>,
) -> Check {
    start(imp, domain, plants)?;
    let mut ctrl = connect(c, domain)?;
    let (fa, fb) = thrusts(c);
    let steps = match c.pacing {
        Pacing::Lockstep => 100,
        Pacing::Periodic => 250,
    };
    for _ in 0..steps {
        ctrl.step(fa, CommandMode::Normal, step_wait(c))?;
    }
    let Some(before) = ctrl.obs.last() else {
        return Err(Violation("nothing received before the restart".into()));
    };
    ensure!(
        before.m.seq >= 50,
        "only {} measurements before the restart",
        before.m.seq
    );
    if let Some(p) = plants.last_mut() {
        p.kill();
    }
    ctrl.obs.poll()?;
    ctrl.obs.next_life();
    start(imp, domain, plants)?;
    let r = ctrl.drive_until(START, fb, CommandMode::Normal, step_wait(c), |r, _| {
        r.life == 1
            && !safe(r)
            && r.m.cmd_seq_applied > before.m.cmd_seq_applied
            && near(c, r.m.f_u_applied_n, fb)
    })?;
    ensure!(
        r.is_some(),
        "the restarted plant did not take the controller's commands within {START:?}; last: {}",
        show_last(&ctrl.obs)
    );
    let first_after = ctrl.obs.received.iter().find(|r| r.life == 1).copied();
    if let Some(f) = first_after {
        ensure!(
            f.m.seq < before.m.seq,
            "a restarted plant starts its seq anew: {} after {}",
            show(&f),
            show(&before)
        );
    }
    check_stream(c, &ctrl.obs.received)
}

fn schema_mismatch_is_refused<P: PlantUnderTest>(
    imp: &P,
    c: &Contract,
    domain: &CaseDomain,
    plants: &mut Vec<P::Running>,
) -> Check {
    start(imp, domain, plants)?;
    let mut ctrl = connect(c, domain)?;
    let (fa, fb) = thrusts(c);
    applied(
        c,
        &mut ctrl,
        fa,
        CommandMode::Normal,
        Duration::from_secs(1),
        "before the other schema",
    )?;
    let mut bad = ctrl.command(fb, CommandMode::Normal);
    bad.schema_version = SCHEMA_VERSION + 98;
    ctrl.send(bad);
    let sent_at = mono_ns();
    let end = Instant::now() + Duration::from_secs(2);
    let mut exit = None;
    while exit.is_none() && Instant::now() < end {
        ctrl.obs.watch_for(Duration::from_millis(10))?;
        exit = plants.last_mut().and_then(RunningPlant::exit);
    }
    match exit {
        None => {
            return Err(Violation(format!(
                "a controller of schema {} was not refused: the plant still runs 2 s later; last: {}",
                bad.schema_version,
                show_last(&ctrl.obs)
            )));
        }
        Some(super::Exit::Success) => {
            return Err(Violation(
                "a refused link must end with a failure, the plant ended with success".into(),
            ));
        }
        Some(super::Exit::Failure(_)) => {}
    }
    for r in ctrl.obs.received.iter().filter(|r| r.at_ns >= sent_at) {
        ensure!(
            r.m.cmd_seq_applied != bad.seq && near(c, r.m.f_u_applied_n, fa) || safe(r),
            "the command of schema {} was applied: {}",
            bad.schema_version,
            show(r)
        );
    }
    check_stream(c, &ctrl.obs.received)
}

fn second_source_is_refused<P: PlantUnderTest>(
    imp: &P,
    c: &Contract,
    domain: &CaseDomain,
    plants: &mut Vec<P::Running>,
) -> Check {
    start(imp, domain, plants)?;
    let mut ctrl = connect(c, domain)?;
    let (fa, fb) = thrusts(c);
    start(imp, domain, plants)?;
    let end = Instant::now() + Duration::from_secs(3);
    let mut exit = None;
    while exit.is_none() && Instant::now() < end {
        ctrl.step(fa, CommandMode::Normal, step_wait(c))?;
        exit = plants.last_mut().and_then(RunningPlant::exit);
    }
    match exit {
        Some(super::Exit::Failure(_)) => {}
        None => {
            return Err(Violation(
                "a second plant source under the same prefix still runs after 3 s".into(),
            ));
        }
        Some(super::Exit::Success) => {
            return Err(Violation(
                "a second plant source must be refused with a failure, it ended with success"
                    .into(),
            ));
        }
    }
    ensure!(
        plants.first_mut().and_then(RunningPlant::exit).is_none(),
        "the first plant ended when a second one was refused"
    );
    applied(
        c,
        &mut ctrl,
        fb,
        CommandMode::Normal,
        Duration::from_secs(1),
        "the first plant, after the second was refused",
    )?;
    check_stream(c, &ctrl.obs.received)
}
