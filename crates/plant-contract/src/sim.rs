//! The conformance cases on simulated time: a plant end without a process of its own
//! (the loopback of `shield-program`) is driven tick by tick by a controller played here,
//! and held to the same [`Contract`] and the same measurement rules
//! ([`check_stream`]) as the suite over iceoryx2 (`shield_plant_link::conformance`).
//! Deterministic and fast: no clock, no threads, no slack for scheduling.
//!
//! The cases are those of the iceoryx2 suite that do not test a process: the heartbeat,
//! the command board's life (a restarted controller's new board) and a second source
//! under one prefix are the suite's over iceoryx2 only.

use shield_protocol::{
    CommandMode, PlantMeasurement, SCHEMA_VERSION, ThrustCommand, measurement_status as st,
};

use crate::Pacing;
use crate::ensure;
use crate::rules::{
    BAD, Check, Contract, Received, Violation, bad_kind_reuses_seq, check_stream, near, rejected,
    safe, show, show_last, spoil, thrusts,
};

/// A plant end on simulated time. Tick k is the controller's deadline `deadline_ns(k)`;
/// in each tick the controller first takes what has arrived ([`SimPlant::run_to`]), then
/// writes its command ([`SimPlant::write`]).
pub trait SimPlant {
    /// What it promises.
    fn contract(&self) -> Contract;
    /// The deadline of tick k [ns].
    fn deadline_ns(&self, k: u64) -> u64;
    /// Plant time runs to tick k's deadline; the newest measurement delivered by then
    /// since the last call, if any.
    fn run_to(&mut self, k: u64) -> Option<PlantMeasurement>;
    /// The controller writes `cmd` (any content) to its board at tick k.
    fn write(&mut self, k: u64, cmd: &ThrustCommand);
    /// The plant end ends abruptly and starts again at tick k.
    fn restart(&mut self, k: u64);
    /// `Some(what)` once the plant end has ended with a failure (a refused link).
    fn failure(&self) -> Option<String>;
}

macro_rules! sim_cases {
    ($( $(#[$doc:meta])* $variant:ident => $fn:ident ),+ $(,)?) => {
        /// One case on simulated time.
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        pub enum SimCase {
            $( $(#[$doc])* $variant ),+
        }

        impl SimCase {
            /// Every case, in the order [`run_all`] runs them.
            pub const ALL: &'static [SimCase] = &[$(SimCase::$variant),+];

            /// The case's name (the iceoryx2 suite's name where it is the same case).
            #[must_use]
            pub const fn name(self) -> &'static str {
                match self {
                    $( SimCase::$variant => stringify!($fn) ),+
                }
            }

            fn run<P: SimPlant>(self, h: &mut Harness<P>) -> Check {
                match self {
                    $( SimCase::$variant => $fn(h) ),+
                }
            }
        }
    };
}

sim_cases! {
    /// Measurements of our schema, `SENSOR_OK` from healthy sensors.
    Schema => schema,
    /// seq +1 per measurement, one measurement per period (lockstep: per command), time
    /// of validity strictly increasing, the newest commands applied.
    SeqAndTimeOfValidity => seq_and_time_of_validity,
    /// Every mode and the ends of (0, P_max] are accepted and applied.
    ValidCommandsAreApplied => valid_commands_are_applied,
    /// The bad commands of [`BAD`] are not applied and are flagged `COMMAND_REJECTED`; the
    /// next good one is taken; commands that are all rejected end in the safe behaviour.
    InvalidCommandsAreRejected => invalid_commands_are_rejected,
    /// Without a controller: the safe thrust, no command applied; a periodic plant enters
    /// its safe behaviour within the timeout and keeps publishing, a lockstep one is frozen.
    SafeThrustWithoutController => safe_thrust_without_controller,
    /// Commands stop: the last one held until the timeout, then the safe behaviour, said
    /// in the status bits, `cmd_seq_applied` 0, measurements continue; the same
    /// controller speaking again is taken back.
    TimeoutGivesSafeBehaviour => timeout_gives_safe_behaviour,
    /// The plant end restarts: seq anew, time still increasing, the controller's commands
    /// taken.
    RestartedPlantStartsAnew => restarted_plant_starts_anew,
    /// A command of another schema is not applied and the plant end ends with a failure.
    SchemaMismatchIsRefused => schema_mismatch_is_refused,
}

/// The controller's end on simulated time, and what it received.
#[derive(Debug)]
struct Harness<P> {
    plant: P,
    c: Contract,
    /// The current tick.
    k: u64,
    /// seq of the last command written by [`Harness::command`].
    seq: u64,
    /// Tick of the last command written.
    last_write: Option<u64>,
    received: Vec<Received>,
    life: u32,
}

impl<P: SimPlant> Harness<P> {
    fn new(plant: P) -> Self {
        let c = plant.contract();
        let mut h = Self {
            c,
            k: 0,
            seq: 0,
            last_write: None,
            received: Vec::new(),
            life: 0,
            plant,
        };
        h.take();
        h
    }

    /// Ticks of at least `ns`.
    fn ticks(&self, ns: u64) -> u64 {
        ns.div_ceil(self.c.period_ns.max(1))
    }

    fn now(&self) -> u64 {
        self.plant.deadline_ns(self.k)
    }

    fn take(&mut self) -> Option<Received> {
        let m = self.plant.run_to(self.k)?;
        let r = Received {
            m,
            at_ns: self.now(),
            life: self.life,
        };
        self.received.push(r);
        Some(r)
    }

    /// The next tick: what arrives by its deadline.
    fn tick(&mut self) -> Option<Received> {
        self.k += 1;
        self.take()
    }

    fn idle(&mut self, ticks: u64) {
        for _ in 0..ticks {
            self.tick();
        }
    }

    /// The next command as the controller writes it: seq + 1, valid at this tick's
    /// deadline, our schema, answering the newest measurement.
    fn command(&mut self, f_u_n: f64, mode: CommandMode) -> ThrustCommand {
        self.seq += 1;
        ThrustCommand {
            seq: self.seq,
            t_valid_ns: self.now(),
            answers_measurement_seq: self.received.last().map_or(0, |r| r.m.seq),
            f_u_n,
            schema_version: SCHEMA_VERSION,
            mode: mode.as_u32(),
        }
    }

    fn send(&mut self, cmd: &ThrustCommand) {
        self.plant.write(self.k, cmd);
        self.last_write = Some(self.k);
    }

    /// Write the next command, then take the next tick's measurement.
    fn step(&mut self, f_u_n: f64, mode: CommandMode) -> Option<Received> {
        let cmd = self.command(f_u_n, mode);
        self.send(&cmd);
        self.tick()
    }

    /// Command `f` every tick until a measurement satisfies `pred`, at most `ticks`.
    fn drive_until(
        &mut self,
        ticks: u64,
        f: f64,
        mode: CommandMode,
        pred: impl Fn(&Received) -> bool,
    ) -> Option<Received> {
        for _ in 0..ticks {
            if let Some(r) = self.step(f, mode)
                && pred(&r)
            {
                return Some(r);
            }
        }
        None
    }

    /// Watch without commanding until a measurement satisfies `pred`, at most `ticks`.
    fn watch(&mut self, ticks: u64, pred: impl Fn(&Received) -> bool) -> Option<Received> {
        for _ in 0..ticks {
            if let Some(r) = self.tick()
                && pred(&r)
            {
                return Some(r);
            }
        }
        None
    }

    /// Command `f` until a measurement shows a command from the next seq on applied
    /// with `f`, within `ticks`.
    fn applied(
        &mut self,
        f: f64,
        mode: CommandMode,
        ticks: u64,
        what: &str,
    ) -> Result<Received, Violation> {
        let from_seq = self.seq + 1;
        let c = self.c;
        self.drive_until(ticks, f, mode, |r| {
            r.m.cmd_seq_applied >= from_seq
                && near(&c, r.m.f_u_applied_n, f)
                && !safe(r)
                && !rejected(r)
        })
        .ok_or_else(|| {
            Violation(format!(
                "{what}: {mode} {f} N not applied within {ticks} ticks; last: {}",
                show_last(&self.received)
            ))
        })
    }

    /// Ticks a command may take to show in a measurement (a transport delay of the plant
    /// end's own, if any, included).
    fn answer_ticks(&self) -> u64 {
        self.ticks(self.c.command_timeout_ns / 2).max(5)
    }

    /// The longest a plant end may take to show its safe behaviour after the last command
    /// it accepted: the timeout, checked once per period, published the period after.
    fn safe_within(&self) -> u64 {
        self.ticks(self.c.command_timeout_ns) + 2
    }
}

/// One case failed on a plant end on simulated time.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("conformance case {case} (simulated time) failed at tick {tick}: {violation}")]
pub struct SimFailure {
    /// The case's name.
    pub case: &'static str,
    /// The tick the case had reached.
    pub tick: u64,
    /// What was violated.
    pub violation: String,
}

/// Run `case` against a plant end made by `make` (a fresh one per case).
pub fn run<P: SimPlant>(make: impl Fn() -> P, case: SimCase) -> Result<(), SimFailure> {
    let mut h = Harness::new(make());
    case.run(&mut h)
        .and_then(|()| check_stream(&h.c, &h.received))
        .map_err(|v| SimFailure {
            case: case.name(),
            tick: h.k,
            violation: v.0,
        })
}

/// Every case in order, with its failure if any.
pub fn run_all<P: SimPlant>(make: impl Fn() -> P) -> Vec<(SimCase, Result<(), SimFailure>)> {
    SimCase::ALL.iter().map(|&c| (c, run(&make, c))).collect()
}

fn connect<P: SimPlant>(h: &mut Harness<P>) -> Check {
    let safe_n = h.c.safe_thrust_n;
    let within = h.answer_ticks();
    let r = h.drive_until(within, safe_n, CommandMode::Normal, |r| {
        r.m.cmd_seq_applied > 0 && !safe(r) && !rejected(r)
    });
    ensure!(
        r.is_some(),
        "no measurement applied any of the controller's commands within {within} ticks; last: {}",
        show_last(&h.received)
    );
    Ok(())
}

fn schema<P: SimPlant>(h: &mut Harness<P>) -> Check {
    connect(h)?;
    let (fa, _) = thrusts(&h.c);
    for _ in 0..100 {
        h.step(fa, CommandMode::Normal);
    }
    ensure!(
        h.received.len() > 50,
        "{} measurements in 100 ticks",
        h.received.len()
    );
    ensure!(
        h.received.iter().all(|r| r.m.status & st::SENSOR_OK != 0),
        "a healthy plant reports SENSOR_OK: {}",
        show_last(&h.received)
    );
    Ok(())
}

fn seq_and_time_of_validity<P: SimPlant>(h: &mut Harness<P>) -> Check {
    connect(h)?;
    let (fa, _) = thrusts(&h.c);
    let from = h.received.len();
    for i in 0..300 {
        let before = h.received.len();
        let prev = h.received.last().copied();
        let got = h.step(fa, CommandMode::Normal);
        let Some(a) = got else {
            return Err(Violation(format!(
                "no measurement at tick {} ({i} of 300 commanded ticks): one per period expected",
                h.k
            )));
        };
        ensure!(
            h.received.len() == before + 1,
            "{} measurements in one tick",
            h.received.len() - before
        );
        if let Some(p) = prev {
            ensure!(
                a.m.seq == p.m.seq + 1,
                "seq must grow by one per measurement: {} then {}",
                show(&p),
                show(&a)
            );
            if h.c.pacing == Pacing::Periodic {
                ensure!(
                    a.m.t_valid_ns - p.m.t_valid_ns == h.c.period_ns,
                    "one measurement per period: {} then {}",
                    show(&p),
                    show(&a)
                );
            }
        }
    }
    let got = &h.received[from..];
    ensure!(
        got.windows(2)
            .all(|w| w[1].m.cmd_seq_applied >= w[0].m.cmd_seq_applied),
        "cmd_seq_applied went backwards while commanded"
    );
    let last = got[got.len() - 1];
    ensure!(
        near(&h.c, last.m.f_u_applied_n, fa) && last.m.cmd_seq_applied + 5 >= h.seq,
        "the newest measurement does not apply the newest commands (seq {}): {}",
        h.seq,
        show(&last)
    );
    Ok(())
}

fn valid_commands_are_applied<P: SimPlant>(h: &mut Harness<P>) -> Check {
    connect(h)?;
    let c = h.c;
    let (fa, fb) = thrusts(&c);
    let within = h.answer_ticks();
    for (f, mode) in [
        (c.p_max_n, CommandMode::Normal),
        (0.01 * c.p_max_n, CommandMode::SafeHold),
        (c.safe_thrust_n, CommandMode::SafeRamp),
        (fa, CommandMode::Stopping),
        (fb, CommandMode::Normal),
    ] {
        h.applied(f, mode, within, "valid command")?;
    }
    Ok(())
}

fn invalid_commands_are_rejected<P: SimPlant>(h: &mut Harness<P>) -> Check {
    connect(h)?;
    let c = h.c;
    let (fa, fb) = thrusts(&c);
    let within = h.answer_ticks();
    for (i, kind) in BAD.iter().enumerate() {
        let (good, other) = if i % 2 == 0 { (fa, fb) } else { (fb, fa) };
        let g = h.applied(
            good,
            CommandMode::Normal,
            within,
            &format!("before the {kind} command"),
        )?;
        // The commands written after the one that showed are still on their way (a
        // transport delay): the bad command must follow the newest good one.
        let gseq = h.seq;
        if g.m.cmd_seq_applied != gseq {
            ensure!(
                h.watch(within, |r| r.m.cmd_seq_applied == gseq).is_some(),
                "command {gseq} not applied within {within} ticks of writing it; last: {}",
                show_last(&h.received)
            );
        }
        let now = h.now();
        let mut bad = if bad_kind_reuses_seq(kind) {
            ThrustCommand {
                seq: gseq,
                t_valid_ns: now,
                answers_measurement_seq: h.received.last().map_or(0, |r| r.m.seq),
                f_u_n: other,
                schema_version: SCHEMA_VERSION,
                mode: CommandMode::Normal.as_u32(),
            }
        } else {
            h.command(other, CommandMode::Normal)
        };
        spoil(&c, kind, &mut bad, gseq, now);
        h.send(&bad);
        let from = h.received.len();
        let flagged = h.watch(within, rejected);
        ensure!(
            flagged.is_some(),
            "{kind} command (seq {}, {} N, mode {}, t_valid {}) not flagged COMMAND_REJECTED within {within} ticks; last: {}",
            bad.seq,
            bad.f_u_n,
            bad.mode,
            bad.t_valid_ns,
            show_last(&h.received)
        );
        for r in &h.received[from..] {
            ensure!(
                r.m.cmd_seq_applied == gseq && near(&c, r.m.f_u_applied_n, good) && !safe(r),
                "{kind} command (seq {}, {} N) applied or the thrust changed from command {gseq} at {good} N: {}",
                bad.seq,
                bad.f_u_n,
                show(r)
            );
        }
    }
    let last = h.applied(fa, CommandMode::Normal, within, "after the rejections")?;
    ensure!(
        !rejected(&last),
        "COMMAND_REJECTED not cleared by a good command"
    );
    // Every command rejected: not a sign of life, the safe behaviour follows.
    let last_good = h.last_write.map_or(0, |k| h.plant.deadline_ns(k));
    let within = h.safe_within() + 2;
    let s = h.drive_until(within, f64::NAN, CommandMode::Normal, safe);
    let Some(s) = s else {
        return Err(Violation(format!(
            "commands all rejected for {within} ticks: no SAFE_BEHAVIOUR (a rejected command must not restart the timeout); last: {}",
            show_last(&h.received)
        )));
    };
    ensure!(
        s.at_ns + 2 * c.period_ns >= last_good + c.command_timeout_ns,
        "SAFE_BEHAVIOUR {:.1} ms after the last good command, before the timeout",
        crate::rules::ms(s.at_ns - last_good)
    );
    Ok(())
}

fn safe_thrust_without_controller<P: SimPlant>(h: &mut Harness<P>) -> Check {
    let c = h.c;
    let Some(first) = h.received.first().copied().or_else(|| h.tick()) else {
        return Err(Violation("no measurement at start".into()));
    };
    match c.pacing {
        Pacing::Periodic => {
            let within = h.safe_within();
            ensure!(
                h.watch(within, safe).is_some(),
                "no SAFE_BEHAVIOUR within {within} ticks without a controller; last: {}",
                show_last(&h.received)
            );
            let n0 = h.received.len();
            h.idle(200);
            let tail = &h.received[n0..];
            ensure!(
                tail.len() == 200 && tail.iter().all(safe),
                "{} measurements in 200 ticks of safe behaviour, {} of them safe: a plant keeps publishing, and stays safe without a controller",
                tail.len(),
                tail.iter().filter(|r| safe(r)).count()
            );
        }
        Pacing::Lockstep => {
            h.idle(h.safe_within() + 200);
            for r in &h.received {
                ensure!(
                    r.m.x1_m == first.m.x1_m && r.m.x2_mps == first.m.x2_mps,
                    "a lockstep plant without commands is frozen, but moved: {} then {}",
                    show(&first),
                    show(r)
                );
            }
        }
    }
    for r in &h.received {
        ensure!(
            near(&c, r.m.f_u_applied_n, c.safe_thrust_n) && r.m.cmd_seq_applied == 0,
            "without a controller the plant applies its safe thrust {} N: {}",
            c.safe_thrust_n,
            show(r)
        );
    }
    Ok(())
}

fn timeout_gives_safe_behaviour<P: SimPlant>(h: &mut Harness<P>) -> Check {
    connect(h)?;
    let c = h.c;
    let (fa, fb) = thrusts(&c);
    let within = h.answer_ticks();
    h.applied(fa, CommandMode::Normal, within, "before the silence")?;
    for _ in 0..30 {
        h.step(fa, CommandMode::Normal);
    }
    let last_write = h.last_write.map_or(0, |k| h.plant.deadline_ns(k));
    let from = h.received.len();
    let safe_within = h.safe_within() + within;
    let Some(s) = h.watch(safe_within, safe) else {
        return Err(Violation(format!(
            "no SAFE_BEHAVIOUR within {safe_within} ticks after the last command; last: {}",
            show_last(&h.received)
        )));
    };
    ensure!(
        s.at_ns - last_write >= c.command_timeout_ns,
        "SAFE_BEHAVIOUR {:.1} ms after the last command, before the timeout of {:.1} ms",
        crate::rules::ms(s.at_ns - last_write),
        crate::rules::ms(c.command_timeout_ns)
    );
    for r in h.received[from..].iter().take_while(|r| !safe(r)) {
        ensure!(
            near(&c, r.m.f_u_applied_n, fa),
            "before the timeout the plant holds the last command's {fa} N: {}",
            show(r)
        );
    }
    let n0 = h.received.len();
    h.idle(350);
    let tail = &h.received[n0..];
    ensure!(
        tail.len() == 350,
        "{} measurements in 350 ticks of safe behaviour: a plant keeps publishing",
        tail.len()
    );
    if let Some(r) = tail.iter().find(|r| !safe(r)) {
        return Err(Violation(format!(
            "left the safe behaviour while the controller was silent: {}",
            show(r)
        )));
    }
    h.applied(
        fb,
        CommandMode::Normal,
        within,
        "the silent controller speaking again",
    )?;
    Ok(())
}

fn restarted_plant_starts_anew<P: SimPlant>(h: &mut Harness<P>) -> Check {
    connect(h)?;
    let c = h.c;
    let (fa, fb) = thrusts(&c);
    for _ in 0..250 {
        h.step(fa, CommandMode::Normal);
    }
    let Some(before) = h.received.last().copied() else {
        return Err(Violation("nothing received before the restart".into()));
    };
    ensure!(
        before.m.seq >= 50,
        "only {} measurements before the restart",
        before.m.seq
    );
    h.plant.restart(h.k);
    h.life += 1;
    let within = h.answer_ticks();
    let r = h.drive_until(within, fb, CommandMode::Normal, |r| {
        r.life == 1
            && !safe(r)
            && r.m.cmd_seq_applied > before.m.cmd_seq_applied
            && near(&c, r.m.f_u_applied_n, fb)
    });
    ensure!(
        r.is_some(),
        "the restarted plant did not take the controller's commands within {within} ticks; last: {}",
        show_last(&h.received)
    );
    if let Some(f) = h.received.iter().find(|r| r.life == 1) {
        ensure!(
            f.m.seq < before.m.seq,
            "a restarted plant starts its seq anew: {} after {}",
            show(f),
            show(&before)
        );
    }
    Ok(())
}

fn schema_mismatch_is_refused<P: SimPlant>(h: &mut Harness<P>) -> Check {
    connect(h)?;
    let c = h.c;
    let (fa, fb) = thrusts(&c);
    let within = h.answer_ticks();
    h.applied(fa, CommandMode::Normal, within, "before the other schema")?;
    let mut bad = h.command(fb, CommandMode::Normal);
    bad.schema_version = SCHEMA_VERSION + 98;
    h.send(&bad);
    let from = h.received.len();
    let mut ticks = 0;
    while h.plant.failure().is_none() && ticks < within {
        h.tick();
        ticks += 1;
    }
    ensure!(
        h.plant.failure().is_some(),
        "a controller of schema {} was not refused within {within} ticks; last: {}",
        bad.schema_version,
        show_last(&h.received)
    );
    for r in &h.received[from..] {
        ensure!(
            r.m.cmd_seq_applied != bad.seq && near(&c, r.m.f_u_applied_n, fa) || safe(r),
            "the command of schema {} was applied: {}",
            bad.schema_version,
            show(r)
        );
    }
    // Ended: nothing more is published.
    let n = h.received.len();
    h.idle(50);
    ensure!(
        h.received.len() == n,
        "{} measurements after the plant end refused the link and ended",
        h.received.len() - n
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gate::{CommandGate, GateSettings, Verdict};
    use crate::stamp::{Flags, Sample, Stamper};

    const P: u64 = 1_000_000;
    const T0: u64 = 1_000_000_000;

    /// One of the ways a plant end can depart from the contract.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    enum Departure {
        /// A start thrust before any command, and no timeout.
        StartThrustNoTimeout,
        /// A seq not above the last one dropped without COMMAND_REJECTED.
        SilentStaleSeq,
        /// A command from the future applied.
        AcceptsTheFuture,
        /// A command of another schema ignored, the plant running on.
        IgnoresSchema,
        /// After the timeout, the last command's seq still reported applied.
        KeepsSeqWhenSafe,
    }

    /// A periodic plant end of the gate and the stamper and nothing else (x1 is the
    /// thrust integrated, so it moves), optionally with a departure.
    #[derive(Debug)]
    struct Minimal {
        gate: CommandGate,
        stamper: Stamper,
        departure: Option<Departure>,
        tick: u64,
        x1: f64,
        ended: Option<String>,
        last_seq: u64,
        kept_seq: u64,
        start_thrust: Option<f64>,
    }

    impl Minimal {
        fn new(departure: Option<Departure>) -> Self {
            let settings = GateSettings::new(1.28e7, 0.05, 8.5e6).unwrap();
            Self {
                gate: CommandGate::new(settings, Some(T0)),
                stamper: Stamper::new(Flags {
                    emulated: true,
                    lockstep: false,
                }),
                departure,
                tick: 0,
                x1: 0.0,
                ended: None,
                last_seq: 0,
                kept_seq: 0,
                start_thrust: (departure == Some(Departure::StartThrustNoTimeout)).then_some(1.1e7),
            }
        }

        fn thrust(&self) -> f64 {
            self.start_thrust.unwrap_or(self.gate.f_u_n())
        }
    }

    impl SimPlant for Minimal {
        fn contract(&self) -> Contract {
            Contract::of_gate(
                self.gate.settings(),
                Pacing::Periodic,
                shield_protocol::Role::Emulator,
                true,
                P,
            )
        }

        fn deadline_ns(&self, k: u64) -> u64 {
            T0 + k * P
        }

        fn run_to(&mut self, k: u64) -> Option<PlantMeasurement> {
            if self.ended.is_some() {
                return None;
            }
            while self.tick < k {
                self.tick += 1;
                self.x1 += self.thrust() * 1e-12;
                if self.departure != Some(Departure::StartThrustNoTimeout) {
                    self.gate.poll_timeout(self.deadline_ns(self.tick));
                }
            }
            let mut m = self
                .stamper
                .stamp(
                    &Sample::new(self.x1, 0.0, self.thrust()),
                    self.deadline_ns(k),
                    &self.gate,
                )
                .ok()?;
            if self.departure == Some(Departure::KeepsSeqWhenSafe) && self.gate.is_safe() {
                m.cmd_seq_applied = self.kept_seq;
            }
            if self.departure == Some(Departure::SilentStaleSeq) {
                m.status &= !st::COMMAND_REJECTED;
            }
            Some(m)
        }

        fn write(&mut self, k: u64, cmd: &ThrustCommand) {
            let now = self.deadline_ns(k);
            let mut cmd = *cmd;
            match self.departure {
                Some(Departure::AcceptsTheFuture) => cmd.t_valid_ns = cmd.t_valid_ns.min(now),
                Some(Departure::IgnoresSchema) if cmd.schema_version != SCHEMA_VERSION => return,
                Some(Departure::SilentStaleSeq) if cmd.seq <= self.last_seq => return,
                _ => {}
            }
            self.last_seq = self.last_seq.max(cmd.seq);
            match self.gate.offer(&cmd, now).verdict {
                Verdict::SchemaMismatch(e) => self.ended = Some(e.to_string()),
                Verdict::Accepted => {
                    self.kept_seq = cmd.seq;
                    self.start_thrust = None;
                }
                _ => {}
            }
        }

        fn restart(&mut self, k: u64) {
            let settings = *self.gate.settings();
            self.gate = CommandGate::new(settings, Some(self.deadline_ns(k)));
            self.stamper = Stamper::new(Flags {
                emulated: true,
                lockstep: false,
            });
            self.last_seq = 0;
        }

        fn failure(&self) -> Option<String> {
            self.ended.clone()
        }
    }

    fn failed(departure: Option<Departure>) -> Vec<&'static str> {
        run_all(|| Minimal::new(departure))
            .into_iter()
            .filter_map(|(c, r)| r.err().map(|_| c.name()))
            .collect()
    }

    #[test]
    fn a_plant_end_of_the_gate_and_the_stamper_passes_every_case() {
        assert_eq!(failed(None), Vec::<&str>::new());
        assert_eq!(SimCase::ALL.len(), 8);
    }

    #[test]
    fn each_departure_from_the_contract_fails_its_case() {
        use Departure as D;
        for (d, case) in [
            (D::StartThrustNoTimeout, "safe_thrust_without_controller"),
            (D::StartThrustNoTimeout, "timeout_gives_safe_behaviour"),
            (D::SilentStaleSeq, "invalid_commands_are_rejected"),
            (D::AcceptsTheFuture, "invalid_commands_are_rejected"),
            (D::IgnoresSchema, "schema_mismatch_is_refused"),
            (D::KeepsSeqWhenSafe, "timeout_gives_safe_behaviour"),
        ] {
            assert!(failed(Some(d)).contains(&case), "{d:?} passes {case}");
        }
    }
}
