//! `replay` and `export` on the command line.

use std::path::Path;
use std::process::ExitCode;
use std::time::Instant;

use super::export::export_csv_with;
use super::replay::{VerifyReport, WhatIfPoint, verify_with, what_if_open_loop};
use crate::error::OutputError;
use crate::plot::{Chart, Series, colors, render};
use rt_controller::blackbox::reader::Recording;
use rt_controller::config::Config;
use rt_controller::setup::program_config;
use shield_program::codes::LawName;
use shield_rt::{EXIT_CONFIG, EXIT_RUNTIME};

/// `replay` found the recording bit-identical but not complete (cycles
/// dropped, a truncated file, or files deleted before the start).
pub const EXIT_INCOMPLETE: u8 = 3;

fn open(path: &Path, run: Option<&str>) -> Result<Recording, ExitCode> {
    match run {
        Some(id) => Recording::open_run(path, id),
        None => Recording::open(path),
    }
    .map_err(|e| {
        eprintln!("error: {e}");
        ExitCode::from(EXIT_CONFIG)
    })
}

fn describe(rec: &Recording) {
    let i = &rec.info;
    let files = rec.set.files.len();
    let truncated = rec.set.files.iter().filter(|f| !f.complete).count();
    println!(
        "recording: {} file(s){}, {} by rt-controller {}, law {}, period {} ns, config {}",
        files,
        if truncated > 0 {
            format!(" ({truncated} without footer: cut off)")
        } else {
            String::new()
        },
        i.kind,
        i.software_version,
        i.law,
        i.period_ns,
        i.config_source
    );
    if let Some((a, b)) = rec.set.time_range() {
        println!(
            "  controller time {:.3} s to {:.3} s",
            rec.t_of(a),
            rec.t_of(b)
        );
    }
    match &rec.end {
        Some(e) => println!(
            "  ended: {} cycles, {} records dropped, {} operator exchanges dropped, {} snapshots missed",
            e.cycles, e.dropped_records, e.operator_log_dropped, e.snapshots_missed
        ),
        None => println!("  no end record: the recorder did not finish (killed, power loss)"),
    }
    if i.software_version != rt_controller::blackbox::SOFTWARE_VERSION {
        println!(
            "  note: recorded by {}, this is {}: bit-identity holds only for the same build",
            i.software_version,
            rt_controller::blackbox::SOFTWARE_VERSION
        );
    }
}

fn print_verify(r: &VerifyReport, rec: &Recording, wall_s: f64) -> ExitCode {
    if let Some((a, b)) = r.span_s {
        println!(
            "replayed {} cycles ({a:.3} s to {b:.3} s) in {wall_s:.2} s, {} snapshots matched, operator requests: {}",
            r.cycles, r.snapshots_matched, r.requests
        );
    }
    for (first, n) in &r.gaps {
        println!(
            "  gap: {n} cycles missing from cycle {first} (resynchronised at the next snapshot)"
        );
    }
    if r.partial > 0 {
        println!("  {} cycle(s) cut off at the end of a file", r.partial);
    }
    if r.missing_exchanges > 0 {
        println!(
            "  {} cycle(s) lack operator requests or answers the recorder could not queue (not replayable)",
            r.missing_exchanges
        );
    }
    if r.before_snapshot > 0 {
        println!(
            "  {} cycle(s) not replayable (before a snapshot or after a gap)",
            r.before_snapshot
        );
    }
    if let Some(d) = &r.divergence {
        println!(
            "DIVERGED at cycle {} (deadline index {}, t = {:.6} s):",
            d.executed, d.index, d.t_s
        );
        for f in &d.fields {
            println!("  {f}");
        }
        return ExitCode::from(EXIT_RUNTIME);
    }
    if !r.bit_identical() {
        println!("nothing replayed");
        return ExitCode::from(EXIT_RUNTIME);
    }
    let complete = r.complete()
        && rec.end.is_some_and(|e| e.complete())
        && rec.set.files.iter().all(|f| f.complete);
    if complete {
        println!("bit-identical: every command and answer, complete recording");
        ExitCode::SUCCESS
    } else {
        println!("bit-identical where replayed, but the recording is NOT complete");
        ExitCode::from(EXIT_INCOMPLETE)
    }
}

/// `replay REC [--from S] [--to S] [--config OTHER --out DIR]`.
pub fn replay(
    path: &Path,
    run: Option<&str>,
    from: Option<f64>,
    to: Option<f64>,
    config: Option<&Path>,
    out: Option<&Path>,
) -> ExitCode {
    let rec = match open(path, run) {
        Ok(r) => r,
        Err(c) => return c,
    };
    describe(&rec);
    let Some(config) = config else {
        let start = Instant::now();
        return match verify_with(&rec, from, to, crate::progress::printer("replay")) {
            Ok(r) => print_verify(&r, &rec, start.elapsed().as_secs_f64()),
            Err(e) => {
                eprintln!("error: {e}");
                ExitCode::from(EXIT_RUNTIME)
            }
        };
    };
    let cfg = match Config::load(config) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(EXIT_CONFIG);
        }
    };
    if cfg.cycle.period_ns() != rec.info.period_ns {
        eprintln!(
            "error: {}: cycle.period_s = {} s, the recording ran at {} ns: a what-if keeps the recorded timing",
            cfg.source, cfg.cycle.period_s, rec.info.period_ns
        );
        return ExitCode::from(EXIT_CONFIG);
    }
    let Some(out) = out else {
        eprintln!("error: --config needs --out DIR for the what-if's CSV and figures");
        return ExitCode::from(EXIT_CONFIG);
    };
    let points = match what_if_open_loop(&rec, program_config(&cfg, cfg.cycle.period_s), to) {
        Ok(p) => p,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(EXIT_RUNTIME);
        }
    };
    let points: Vec<WhatIfPoint> = points
        .into_iter()
        .filter(|p| from.is_none_or(|f| p.t_s >= f))
        .collect();
    if let Err(e) = write_what_if(out, &points, &cfg, &rec) {
        eprintln!("error: {e}");
        return ExitCode::from(EXIT_RUNTIME);
    }
    match closed_loop(out, &cfg, &rec, to) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(EXIT_RUNTIME)
        }
    }
}

/// The closed-loop what-if: both configurations on the re-simulated plant.
fn closed_loop(
    out: &Path,
    cfg: &Config,
    rec: &Recording,
    to: Option<f64>,
) -> Result<(), OutputError> {
    use super::whatif::{load_profile_of, recorded_config, recorded_series, resimulate};
    use std::io::Write;
    let recorded_cfg = match recorded_config(rec) {
        Ok(c) => c,
        Err(e) => {
            println!(
                "closed loop: skipped, the recorded configuration does not load in this build: {e}"
            );
            return Ok(());
        }
    };
    let series = recorded_series(rec, to).map_err(|e| OutputError::Plot {
        path: out.to_path_buf(),
        message: e.to_string(),
    })?;
    if series.t_start_s.is_nan() || series.points.len() < 2 {
        println!("closed loop: skipped, the recording has no measurement to start from");
        return Ok(());
    }
    let (load, load_note) = match load_profile_of(&series) {
        Some(l) => (l, "the recorded load estimate (16 ramps through its means)"),
        None => (
            recorded_cfg.plant.load,
            "the configured load: the recording has no load estimate",
        ),
    };
    let base = resimulate(&recorded_cfg, &recorded_cfg, &series, load);
    let other = resimulate(cfg, &recorded_cfg, &series, load);
    let csv = out.join("closed_loop.csv");
    let mut w =
        std::io::BufWriter::new(std::fs::File::create(&csv).map_err(OutputError::io(&csv))?);
    writeln!(w, "t,recorded_config_f_u,what_if_f_u,recorded_config_e1,what_if_e1,recorded_config_safe,what_if_safe")
        .map_err(OutputError::io(&csv))?;
    let mut line = String::new();
    for (a, b) in base.rows.iter().zip(&other.rows) {
        line.clear();
        let mut f = rt_controller::sim::CsvFloats::new(&mut line);
        for x in [
            a.t + series.t_start_s,
            a.out.f_u_n,
            b.out.f_u_n,
            a.plant.x1 - a.out.x1d,
            b.plant.x1 - b.out.x1d,
        ] {
            f.push(x);
        }
        line.push_str(&format!(
            ",{},{}\n",
            u8::from(a.out.fault.is_some()),
            u8::from(b.out.fault.is_some())
        ));
        w.write_all(line.as_bytes())
            .map_err(OutputError::io(&csv))?;
    }
    w.flush().map_err(OutputError::io(&csv))?;
    let rows = |r: &rt_controller::sim::SimResult,
                f: &dyn Fn(&rt_controller::sim::Row) -> f64|
     -> Vec<(f64, f64)> {
        r.rows
            .iter()
            .map(|x| (x.t + series.t_start_s, f(x)))
            .collect()
    };
    let recorded = |f: &dyn Fn(&super::whatif::RecordedPoint) -> f64| -> Vec<(f64, f64)> {
        series.points.iter().map(|p| (p.t_s, f(p))).collect()
    };
    let title = format!("Closed loop on the re-simulated plant ({load_note}): thrust");
    render(
        &out.join("closed_loop_thrust.png"),
        &Chart {
            title: &title,
            x_label: "t [s]",
            y_label: "F_u [N]",
            series: vec![
                Series {
                    label: "recorded (machine)".into(),
                    color: colors::SECONDARY,
                    points: recorded(&|p| p.f_u_n),
                },
                Series {
                    label: "recorded configuration, re-simulated".into(),
                    color: colors::ACTUAL,
                    points: rows(&base, &|r| r.out.f_u_n),
                },
                Series {
                    label: "what-if configuration, re-simulated".into(),
                    color: colors::REFERENCE,
                    points: rows(&other, &|r| r.out.f_u_n),
                },
            ],
            band: Some((0.0, cfg.controller.interlock.p_max_n, "(0, P_max]")),
            y_range: None,
        },
    )?;
    render(
        &out.join("closed_loop_e1.png"),
        &Chart {
            title: "Closed loop on the re-simulated plant: position error e1 = x1 - x1d",
            x_label: "t [s]",
            y_label: "e1 [m]",
            series: vec![
                Series {
                    label: "recorded (machine)".into(),
                    color: colors::SECONDARY,
                    points: recorded(&|p| p.e1_m),
                },
                Series {
                    label: "recorded configuration, re-simulated".into(),
                    color: colors::ACTUAL,
                    points: rows(&base, &|r| r.plant.x1 - r.out.x1d),
                },
                Series {
                    label: "what-if configuration, re-simulated".into(),
                    color: colors::REFERENCE,
                    points: rows(&other, &|r| r.plant.x1 - r.out.x1d),
                },
            ],
            band: None,
            y_range: None,
        },
    )?;
    println!(
        "closed loop: the plant re-simulated from t = {:.3} s (x1 {:.6e} m, x2 {:.3e} m/s) against {load_note}, {:.3} s:",
        series.t_start_s,
        series.start.x1,
        series.start.x2,
        series.t_end_s - series.t_start_s
    );
    for (name, r) in [
        ("recorded configuration", &base),
        ("what-if configuration", &other),
    ] {
        println!(
            "  {name}: {} safe-state entries, max |e1| settled {:.3e} m, thrust-limited {:.3} s",
            r.metrics.safe_state_entries, r.max_abs_e1_settled, r.metrics.time_thrust_limited_s
        );
    }
    println!(
        "wrote {}/closed_loop.csv, closed_loop_thrust.png, closed_loop_e1.png",
        out.display()
    );
    Ok(())
}

fn write_what_if(
    out: &Path,
    points: &[WhatIfPoint],
    cfg: &Config,
    rec: &Recording,
) -> Result<(), OutputError> {
    use std::io::Write;
    std::fs::create_dir_all(out).map_err(OutputError::io(out))?;
    let csv = out.join("what_if.csv");
    let mut w =
        std::io::BufWriter::new(std::fs::File::create(&csv).map_err(OutputError::io(&csv))?);
    let mut line = String::new();
    writeln!(
        w,
        "t,recorded_f_u,what_if_f_u,what_if_f_u_law,recorded_e1,what_if_e1,recorded_safe,what_if_safe"
    )
    .map_err(OutputError::io(&csv))?;
    for p in points {
        line.clear();
        let mut f = rt_controller::sim::CsvFloats::new(&mut line);
        for x in [
            p.t_s,
            p.recorded_f_u_n,
            p.what_if_f_u_n,
            p.what_if_f_u_law_n,
            p.recorded_e1_m,
            p.what_if_e1_m,
        ] {
            f.push(x);
        }
        line.push_str(&format!(
            ",{},{}\n",
            u8::from(p.recorded_safe),
            u8::from(p.what_if_safe)
        ));
        w.write_all(line.as_bytes())
            .map_err(OutputError::io(&csv))?;
    }
    w.flush().map_err(OutputError::io(&csv))?;
    let series = |label: &str, color, f: &dyn Fn(&WhatIfPoint) -> f64| Series {
        label: label.to_string(),
        color,
        points: points.iter().map(|p| (p.t_s, f(p))).collect(),
    };
    let title_f = format!(
        "Thrust: recorded vs {} ({}), open loop",
        cfg.source,
        cfg.controller.law.name()
    );
    render(
        &out.join("what_if_thrust.png"),
        &Chart {
            title: &title_f,
            x_label: "t [s]",
            y_label: "F_u [N]",
            series: vec![
                series("recorded", colors::ACTUAL, &|p| p.recorded_f_u_n),
                series("what-if", colors::REFERENCE, &|p| p.what_if_f_u_n),
            ],
            band: Some((0.0, cfg.controller.interlock.p_max_n, "(0, P_max]")),
            y_range: None,
        },
    )?;
    let title_e =
        "Position error on the recorded measurements (same samples, other reference state)";
    render(
        &out.join("what_if_e1.png"),
        &Chart {
            title: title_e,
            x_label: "t [s]",
            y_label: "e1 [m]",
            series: vec![
                series("recorded", colors::ACTUAL, &|p| p.recorded_e1_m),
                series("what-if", colors::REFERENCE, &|p| p.what_if_e1_m),
            ],
            band: None,
            y_range: None,
        },
    )?;
    let n = points.len().max(1) as f64;
    let max_diff = points
        .iter()
        .map(|p| (p.what_if_f_u_n - p.recorded_f_u_n).abs())
        .fold(0.0, f64::max);
    let period_s = rec.info.period_ns as f64 * 1e-9;
    let safe_rec = points.iter().filter(|p| p.recorded_safe).count() as f64 * period_s;
    let safe_wi = points.iter().filter(|p| p.what_if_safe).count() as f64 * period_s;
    let rms = (points
        .iter()
        .map(|p| (p.what_if_f_u_n - p.recorded_f_u_n).powi(2))
        .sum::<f64>()
        / n)
        .sqrt();
    println!(
        "what-if over {} cycles (OPEN LOOP: the plant's response is the recorded one; it ignores the feedback of the other thrust)",
        points.len()
    );
    println!("  thrust difference: max {max_diff:.4e} N, rms {rms:.4e} N");
    println!("  time in a safe state: recorded {safe_rec:.3} s, what-if {safe_wi:.3} s");
    println!(
        "wrote {}/what_if.csv, what_if_thrust.png, what_if_e1.png",
        out.display()
    );
    Ok(())
}

/// `export REC --csv OUT [--from S --to S]`.
pub fn export(
    path: &Path,
    run: Option<&str>,
    csv: &Path,
    from: Option<f64>,
    to: Option<f64>,
) -> ExitCode {
    let rec = match open(path, run) {
        Ok(r) => r,
        Err(c) => return c,
    };
    let start = Instant::now();
    match export_csv_with(&rec, csv, from, to, crate::progress::printer("export")) {
        Ok(r) => {
            println!(
                "wrote {} rows to {} in {:.2} s{}",
                r.rows,
                csv.display(),
                start.elapsed().as_secs_f64(),
                if r.partial > 0 {
                    format!(
                        " ({} cycles cut off by a truncated file left out)",
                        r.partial
                    )
                } else {
                    String::new()
                }
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(EXIT_RUNTIME)
        }
    }
}
