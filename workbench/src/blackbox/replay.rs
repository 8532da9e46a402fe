//! Replay: the recorded inputs, cycle by cycle, through the same
//! `ControllerProgram` (started from a recorded snapshot), and every
//! command and answer compared bit for bit with the recording; and the
//! open-loop what-if, the same inputs through a program with another
//! configuration.

use shield_program::{ControllerProgram, ProgramConfig, Tick};
use shield_protocol::FieldValue;

use rt_controller::blackbox::frame::Snapshot;
use rt_controller::blackbox::reader::{BlackBoxError, Item, RecordedCycle, Recording};
use rt_controller::blackbox::writer::encode_snapshot;

/// The first cycle where the replay differs from the recording.
#[derive(Debug, Clone, PartialEq)]
pub struct Divergence {
    /// Executed-cycle number.
    pub executed: u64,
    /// Deadline index.
    pub index: u64,
    /// Controller time [s].
    pub t_s: f64,
    /// What differs, one line per field: `command.f_u_n: recorded .. replayed ..`.
    pub fields: Vec<String>,
}

/// What a verifying replay found.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct VerifyReport {
    /// Cycles stepped and compared.
    pub cycles: u64,
    /// Operator requests among them.
    pub requests: u64,
    /// Cycles before the first usable snapshot (not replayable).
    pub before_snapshot: u64,
    /// Snapshots met after the start, whose state the replay matched.
    pub snapshots_matched: u64,
    /// Executed cycles missing from the recording (dropped by a full
    /// queue): (first missing, count).
    pub gaps: Vec<(u64, u64)>,
    /// Cycles whose messages were incomplete (the end of a truncated file).
    pub partial: u64,
    /// Cycles whose operator exchanges the recorder could not queue.
    pub missing_exchanges: u64,
    /// The first difference, if any (the replay stops there).
    pub divergence: Option<Divergence>,
    /// Controller time of the first and last cycle compared [s].
    pub span_s: Option<(f64, f64)>,
}

impl VerifyReport {
    /// Every cycle of the recording was replayed and matched.
    pub fn bit_identical(&self) -> bool {
        self.divergence.is_none() && self.cycles > 0
    }

    /// Nothing was missing.
    pub fn complete(&self) -> bool {
        self.gaps.is_empty()
            && self.partial == 0
            && self.missing_exchanges == 0
            && self.before_snapshot == 0
    }
}

fn same(a: FieldValue, b: FieldValue) -> bool {
    match (a, b) {
        (FieldValue::F64(x), FieldValue::F64(y)) => x.to_bits() == y.to_bits(),
        _ => a == b,
    }
}

fn show(v: FieldValue) -> String {
    match v {
        FieldValue::U64(x) => x.to_string(),
        FieldValue::U32(x) => x.to_string(),
        FieldValue::F64(x) => format!("{x:e} ({:#018x})", x.to_bits()),
    }
}

macro_rules! diff_fields {
    ($what:expr, $rec:expr, $rep:expr, $out:expr) => {{
        let mut rec = Vec::new();
        $rec.for_each_field(|n, v| rec.push((n, v)));
        let mut i = 0;
        $rep.for_each_field(|n, v| {
            let (_, r) = rec[i];
            if !same(r, v) {
                $out.push(format!(
                    "{}.{n}: recorded {} replayed {}",
                    $what,
                    show(r),
                    show(v)
                ));
            }
            i += 1;
        });
    }};
}

/// Step `program` through one recorded cycle; the program's outputs.
fn step(program: &mut ControllerProgram, c: &RecordedCycle) -> shield_program::StepOutput {
    let t = &c.tick;
    let out = program.step(
        &Tick {
            index: t.index,
            deadline_ns: t.deadline_ns,
            now_ns: t.now_ns,
            elapsed_ns: t.elapsed_ns,
        },
        c.measurement,
        &c.requests,
        t.stopping != 0,
    );
    if t.overrun != 0 {
        program.note_overrun(t.index);
    }
    out
}

/// Record `n` missing cycles from `first`, joined to the previous gap when
/// they continue it.
fn add_gap(gaps: &mut Vec<(u64, u64)>, first: u64, n: u64) {
    match gaps.last_mut() {
        Some((a, m)) if *a + *m == first => *m += n,
        _ => gaps.push((first, n)),
    }
}

fn state_bytes(s: &Snapshot) -> Vec<u8> {
    encode_snapshot(s, Vec::new()).unwrap_or_default()
}

/// Replay `rec` (from the snapshot at or before `from_s`, up to `to_s`)
/// and compare every command and answer bit for bit.
pub fn verify(
    rec: &Recording,
    from_s: Option<f64>,
    to_s: Option<f64>,
) -> Result<VerifyReport, BlackBoxError> {
    verify_with(rec, from_s, to_s, |_| {})
}

/// [`verify`], telling `progress` the fraction of the span replayed.
pub fn verify_with(
    rec: &Recording,
    from_s: Option<f64>,
    to_s: Option<f64>,
    mut progress: impl FnMut(f64),
) -> Result<VerifyReport, BlackBoxError> {
    let items = match from_s {
        Some(t) => rec.items_from(t)?,
        None => rec.items(),
    };
    let mut r = VerifyReport::default();
    let mut program: Option<ControllerProgram> = None;
    let mut next = 0u64;
    for item in items {
        match item? {
            Item::Snapshot(s) => match &program {
                None => {
                    next = s.after_executed + 1;
                    program = Some(s.program);
                }
                Some(p) if s.after_executed + 1 == next => {
                    let ours = Snapshot {
                        program: p.clone(),
                        ..*s.clone()
                    };
                    if state_bytes(&ours) != state_bytes(&s) {
                        r.divergence = Some(Divergence {
                            executed: s.after_executed,
                            index: s.index,
                            t_s: rec.t_of(rec.info.log_time(s.deadline_ns)),
                            fields: vec![
                                "program state after this cycle differs from the snapshot".into(),
                            ],
                        });
                        return Ok(r);
                    }
                    r.snapshots_matched += 1;
                }
                // Ahead of the replay (the cycles up to it are missing):
                // start again from this snapshot.
                Some(_) if s.after_executed + 1 > next => {
                    add_gap(&mut r.gaps, next, s.after_executed + 1 - next);
                    next = s.after_executed + 1;
                    program = Some(s.program);
                }
                // A snapshot of a cycle already passed (written late).
                Some(_) => {}
            },
            Item::Cycle(c) => {
                let t_s = rec.t_of(c.log_time_ns);
                if to_s.is_some_and(|to| t_s > to) {
                    break;
                }
                progress(rec.fraction_at(t_s, from_s, to_s));
                if from_s.is_some_and(|from| t_s < from) {
                    // Run up to the requested start without comparing.
                    if let Some(p) = program.as_mut()
                        && c.tick.executed == next
                        && c.is_whole()
                    {
                        step(p, &c);
                        next += 1;
                    }
                    continue;
                }
                let Some(p) = program.as_mut() else {
                    // Reading from a seek point starts with the cycle the
                    // first snapshot follows: not a missing one.
                    if from_s.is_none() || r.cycles > 0 {
                        r.before_snapshot += 1;
                    }
                    continue;
                };
                if c.tick.executed < next {
                    continue; // before the snapshot we started from
                }
                if c.tick.executed > next {
                    add_gap(&mut r.gaps, next, c.tick.executed - next);
                    program = None; // resynchronise at the next snapshot
                    r.before_snapshot += 1;
                    continue;
                }
                if !c.is_whole() {
                    if c.command.is_some() && c.telemetry.is_some() {
                        r.missing_exchanges += 1;
                    } else {
                        r.partial += 1;
                    }
                    program = None;
                    continue;
                }
                let out = step(p, &c);
                next += 1;
                let mut fields = Vec::new();
                if let Some(cmd) = &c.command {
                    diff_fields!("command", cmd, out.command, fields);
                }
                let answers = out.responses.as_slice();
                if answers.len() != c.responses.len() {
                    fields.push(format!(
                        "responses: recorded {} replayed {}",
                        c.responses.len(),
                        answers.len()
                    ));
                }
                for (i, (a, b)) in c.responses.iter().zip(answers).enumerate() {
                    diff_fields!(format!("response[{i}]"), a, b, fields);
                }
                r.span_s = Some((r.span_s.map_or(t_s, |s| s.0), t_s));
                r.cycles += 1;
                r.requests += c.requests.len() as u64;
                if !fields.is_empty() {
                    r.divergence = Some(Divergence {
                        executed: c.tick.executed,
                        index: c.tick.index,
                        t_s,
                        fields,
                    });
                    return Ok(r);
                }
            }
        }
    }
    Ok(r)
}

/// One cycle of an open-loop what-if.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WhatIfPoint {
    /// Controller time [s].
    pub t_s: f64,
    /// Thrust the recording sent [N].
    pub recorded_f_u_n: f64,
    /// Thrust the other configuration would have sent [N].
    pub what_if_f_u_n: f64,
    /// Its law's demand before the interlock [N] (NaN while not running).
    pub what_if_f_u_law_n: f64,
    /// Recorded position error x1 - x1d [m] (NaN without telemetry).
    pub recorded_e1_m: f64,
    /// The other program's x1 - x1d on the same measurement [m].
    pub what_if_e1_m: f64,
    /// The other program was in a safe state.
    pub what_if_safe: bool,
    /// The recording was in a safe state.
    pub recorded_safe: bool,
}

/// Run the recorded inputs through a program with `cfg` from the start of
/// the recording. Open loop: the measurements are the recorded ones, so
/// the plant does not answer the other thrust.
pub fn what_if_open_loop(
    rec: &Recording,
    cfg: ProgramConfig,
    to_s: Option<f64>,
) -> Result<Vec<WhatIfPoint>, BlackBoxError> {
    let mut program = ControllerProgram::new(cfg, rec.info.t0_ns);
    let mut points = Vec::new();
    let mut first = true;
    for item in rec.items() {
        let Item::Cycle(c) = item? else { continue };
        if first && c.tick.executed != 1 {
            return Err(BlackBoxError::Metadata {
                path: rec
                    .set
                    .files
                    .first()
                    .map(|f| f.path.display().to_string())
                    .unwrap_or_default(),
                message: format!(
                    "the recording starts at cycle {} (its first files are gone): a what-if needs the run from its start",
                    c.tick.executed
                ),
            });
        }
        first = false;
        let t_s = rec.t_of(c.log_time_ns);
        if to_s.is_some_and(|to| t_s > to) {
            break;
        }
        if !c.is_whole() {
            continue;
        }
        let out = step(&mut program, &c);
        let rec_out = c.telemetry;
        let o = out.record.out;
        let m = out.record.measurement;
        points.push(WhatIfPoint {
            t_s,
            recorded_f_u_n: c.command.map_or(f64::NAN, |x| x.f_u_n),
            what_if_f_u_n: out.command.f_u_n,
            what_if_f_u_law_n: o.map_or(f64::NAN, |o| o.f_u_law_n),
            recorded_e1_m: rec_out.map_or(f64::NAN, |x| x.x1_m - x.x1d_m),
            what_if_e1_m: o.map_or(f64::NAN, |o| m.x1_m - o.x1d),
            what_if_safe: o.is_none_or(|o| o.fault.is_some()),
            recorded_safe: rec_out.is_some_and(|x| x.safe != 0),
        });
    }
    Ok(points)
}
