//! Files a run leaves behind: `run.csv`, `summary.json` and the figures.

use std::fs;
use std::io::Write as _;
use std::path::Path;

use rt_controller::json::{metrics_json, num};
use rt_controller::sim::{CSV_HEADER, Row, SimResult, SimSpec};
use serde_json::{Value, json};
use shield_program::codes::LawName;

use crate::error::OutputError;
use crate::plot::{Chart, Series, colors, render};

/// `summary.json` of a simulation.
pub fn summary_json(r: &SimResult, spec: &SimSpec, config_source: &str) -> Value {
    let mut o = metrics_json(&r.metrics);
    o.insert("config".into(), json!(config_source));
    o.insert("law".into(), json!(spec.law.name()));
    o.insert("period_s".into(), num(spec.period_s));
    o.insert("delay_samples".into(), json!(spec.delay_samples));
    o.insert("duration_s".into(), num(spec.duration_s));
    o.insert("ticks".into(), json!(r.ticks));
    o.insert("max_abs_e1_settled".into(), num(r.max_abs_e1_settled));
    o.insert(
        "first_fault".into(),
        r.first_fault.map_or(
            Value::Null,
            |(t, f)| json!({ "t_s": num(t), "reason": f.describe() }),
        ),
    );
    o.insert("refused_setpoints".into(), json!(r.refused_setpoints));
    Value::Object(o)
}

/// Write `run.csv`.
pub fn write_csv(path: &Path, rows: &[Row]) -> std::io::Result<()> {
    // Formatting the numbers is the cost (about 0.3 us a field): the rows
    // are formatted in as many slices as there are CPUs, written in order.
    let jobs = std::thread::available_parallelism().map_or(1, |n| n.get());
    let per = rows.len().div_ceil(jobs).max(4096);
    let format = |chunk: &[Row]| {
        let mut s = String::with_capacity(chunk.len() * 448);
        for r in chunk {
            r.write_csv(&mut s);
            s.push('\n');
        }
        s
    };
    let texts: Vec<String> = std::thread::scope(|scope| {
        let handles: Vec<_> = rows
            .chunks(per)
            .map(|chunk| scope.spawn(move || format(chunk)))
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
            .collect()
    });
    let mut w = std::io::BufWriter::new(fs::File::create(path)?);
    w.write_all(CSV_HEADER.as_bytes())?;
    w.write_all(b"\n")?;
    for t in &texts {
        w.write_all(t.as_bytes())?;
    }
    w.flush()
}

/// Write `run.csv`, `summary.json` and the PNG figures into `dir`.
pub fn write_run(
    dir: &Path,
    r: &SimResult,
    spec: &SimSpec,
    config_source: &str,
    p_max: f64,
) -> Result<(), OutputError> {
    fs::create_dir_all(dir).map_err(OutputError::io(dir))?;
    let csv = dir.join("run.csv");
    // The CSV and the figures are independent: written side by side.
    std::thread::scope(|scope| {
        let csv_done = scope.spawn(|| write_csv(&csv, &r.rows));
        let summary = serde_json::to_string_pretty(&summary_json(r, spec, config_source))?;
        let json = dir.join("summary.json");
        fs::write(&json, summary + "\n").map_err(OutputError::io(&json))?;
        let figures = write_figures(
            dir,
            &r.rows,
            &format!("{} at {} s period", spec.law.name(), spec.period_s),
            p_max,
        );
        match csv_done.join() {
            Ok(written) => written.map_err(OutputError::io(&csv))?,
            Err(panic) => std::panic::resume_unwind(panic),
        }
        figures
    })
}

/// Displacement, tracking error, velocity and thrust figures.
pub fn write_figures(dir: &Path, rows: &[Row], what: &str, p_max: f64) -> Result<(), OutputError> {
    let pts = |f: &dyn Fn(&Row) -> f64| rows.iter().map(|r| (r.t, f(r))).collect::<Vec<_>>();
    let line = |label: &str, color, points| Series {
        label: label.to_string(),
        color,
        points,
    };
    let charts = [
        (
            "displacement.png",
            Chart {
                title: &format!("Displacement: {what}"),
                x_label: "t [s]",
                y_label: "x1 [m]",
                series: vec![
                    line("x1 (measured)", colors::ACTUAL, pts(&|r| r.plant.x1)),
                    line("x1d (reference)", colors::REFERENCE, pts(&|r| r.out.x1d)),
                ],
                band: None,
                y_range: None,
            },
        ),
        (
            "tracking_error.png",
            Chart {
                title: &format!("Tracking error e1 = x1 - x1d: {what}"),
                x_label: "t [s]",
                y_label: "e1 [m]",
                series: vec![line("e1", colors::ACTUAL, pts(&|r| r.plant.x1 - r.out.x1d))],
                band: None,
                y_range: None,
            },
        ),
        (
            "velocity.png",
            Chart {
                title: &format!("Advance velocity: {what}"),
                x_label: "t [s]",
                y_label: "x2 [m/s]",
                series: vec![
                    line("x2 (measured)", colors::ACTUAL, pts(&|r| r.plant.x2)),
                    line("x2d (reference)", colors::REFERENCE, pts(&|r| r.out.x2d)),
                ],
                band: None,
                y_range: None,
            },
        ),
        (
            "thrust.png",
            Chart {
                title: &format!("Thrust: {what}"),
                x_label: "t [s]",
                y_label: "F_u [N]",
                series: vec![
                    line(
                        "F_u law demand",
                        colors::SECONDARY,
                        pts(&|r| r.out.f_u_law_n),
                    ),
                    line("F_u actuated", colors::ACTUAL, pts(&|r| r.out.f_u_n)),
                ],
                band: Some((0.0, p_max, "allowed (0, P_max]")),
                y_range: Some((-0.1 * p_max, 1.25 * p_max)),
            },
        ),
    ];
    for (name, chart) in &charts {
        render(&dir.join(name), chart)?;
    }
    Ok(())
}
