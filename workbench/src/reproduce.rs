//! `reproduce`: the paper's cases side by side with what a sampled
//! implementation does, as figures and one markdown table.

use std::fmt::Write as _;
use std::fs;
use std::path::Path;
use std::time::Instant;

use rt_controller::config::{Config, PAPER_TOML};
use shield_control::{FrictionSource, LawKind};
use shield_program::codes::LawName;

use crate::error::OutputError;
use crate::ode45::{Tolerances, solve_unfiltered};
use crate::output::{summary_json, write_figures};
use crate::plot::{Chart, Series, colors, render};
use rt_controller::sim::{SimResult, SimSpec, simulate};

/// One reproduced case.
struct Case {
    id: &'static str,
    what: &'static str,
    cfg: Config,
    spec: SimSpec,
}

fn paper() -> Config {
    // Shipped with the binary and validated by a unit test of the config crate.
    Config::parse(PAPER_TOML, "config/paper.toml").expect("paper.toml is valid")
}

fn default_cfg() -> Config {
    let mut c = Config::embedded_default();
    c.source = "config/default.toml".into();
    c
}

fn spec(cfg: &Config, duration_s: f64, period_s: f64, delay: u32, law: LawKind) -> SimSpec {
    SimSpec {
        duration_s,
        period_s,
        delay_samples: delay,
        law,
        ..SimSpec::from_config(cfg)
    }
}

fn fmt(v: f64) -> String {
    if v.is_nan() {
        "-".into()
    } else if v == 0.0 {
        "0".into()
    } else if v.abs() >= 1e4 || v.abs() < 1e-2 {
        format!("{v:.3e}")
    } else {
        format!("{v:.3}")
    }
}

const TABLE_HEAD: &str = "| case | law | period [s] | delay | T [s] | max abs e1 after 10 s [m] | max abs e2 after 10 s [m/s] | F_u final [N] | law F_u min / max [N] | F_u outside (0, P_max] [s] | TV F_u [N] | max abs eta2/kb2 | eta2 outside [s] | settle 1 % / 0.1 % [s] | safe entries |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n";

fn table_row(id: &str, spec: &SimSpec, r: &SimResult) -> String {
    let m = &r.metrics;
    format!(
        "| {id} | {} | {} | {} | {} | {} | {} | {} | {} / {} | {} | {} | {} | {} | {} / {} | {} |\n",
        spec.law.name(),
        spec.period_s,
        spec.delay_samples,
        spec.duration_s,
        fmt(m.max_abs_e1_after_10s),
        fmt(m.max_abs_e2_after_10s),
        fmt(m.f_u_final),
        fmt(m.f_u_min),
        fmt(m.f_u_max),
        fmt(m.time_f_u_outside_s),
        fmt(m.total_variation_f_u),
        fmt(m.max_abs_eta2_over_kb2),
        fmt(m.time_eta2_outside_s),
        fmt(m.settle_time_f_u_1pct_s),
        fmt(m.settle_time_f_u_0p1pct_s),
        m.safe_state_entries
    )
}

fn write_json(path: &Path, v: &serde_json::Value) -> Result<(), OutputError> {
    let s = serde_json::to_string_pretty(v)?;
    fs::write(path, s + "\n").map_err(OutputError::io(path))
}

/// Run every case into `out`; `duration` shortens the long cases.
pub fn reproduce(out: &Path, duration: Option<f64>) -> Result<(), OutputError> {
    fs::create_dir_all(out).map_err(OutputError::io(out))?;
    let long = |d: f64| duration.map_or(d, |x| x.min(d));
    let p = paper();
    let d = default_cfg();
    let cases = vec![
        Case {
            id: "paper-continuous",
            what: "Figs. 5-7: the printed law and gains at a 20 us period (the continuous-time reference)",
            cfg: p.clone(),
            spec: spec(&p, long(300.0), 2e-5, 0, LawKind::Backstepping),
        },
        Case {
            id: "paper-start-1us",
            what: "the first 20 ms of the same case at a 1 us period: the start transient converged",
            cfg: p.clone(),
            spec: SimSpec {
                record_interval_s: 1e-5,
                ..spec(&p, 0.02, 1e-6, 0, LawKind::Backstepping)
            },
        },
        Case {
            id: "paper-unfiltered-1us",
            what: "Fig. 8: the law without its input filter, solved accurately (1 us period)",
            cfg: p.clone(),
            spec: SimSpec {
                record_interval_s: 1e-4,
                ..spec(&p, long(2.0), 1e-6, 0, LawKind::BacksteppingUnfiltered)
            },
        },
        Case {
            id: "paper-printed-gains-1khz",
            what: "the printed gains at the 1 kHz service period with one sample of delay: the law fails, the interlock holds",
            cfg: p.clone(),
            spec: spec(&p, long(60.0), 1e-3, 1, LawKind::Backstepping),
        },
        Case {
            id: "profile-1khz",
            what: "the 1 kHz profile (config/default.toml: load observer, derived gains, exact filter step; docs/CONTROL.md) at 1 ms with one sample of delay",
            cfg: d.clone(),
            spec: spec(&d, long(300.0), 1e-3, 1, LawKind::Backstepping),
        },
        Case {
            id: "pi-ff-1khz",
            what: "PI + friction feed-forward baseline on the same plant, period and delay",
            cfg: d.clone(),
            spec: spec(&d, long(300.0), 1e-3, 1, LawKind::PiFf),
        },
        Case {
            id: "pi-ff-10ms",
            what: "the baseline at a 10 ms period with one sample of delay",
            cfg: d.clone(),
            spec: spec(&d, long(300.0), 1e-2, 1, LawKind::PiFf),
        },
    ];

    let mut md = String::new();
    md.push_str("# Reproduction of Hong et al. (2024): generated tables\n\n");
    md.push_str("Written by `shield-workbench reproduce`. Thrust metrics are taken on the law's demand before the interlock; the actuated thrust never leaves [f_min, P_max] by construction. `-` = not defined (no window after 10 s, or no barrier for the baseline).\n\n");
    md.push_str(TABLE_HEAD);
    let mut notes = String::new();
    for c in &cases {
        let started = Instant::now();
        let r = simulate(&c.cfg, &c.spec, crate::progress::printer(c.id));
        let dir = out.join(c.id);
        fs::create_dir_all(&dir).map_err(OutputError::io(&dir))?;
        write_json(
            &dir.join("summary.json"),
            &summary_json(&r, &c.spec, &c.cfg.source),
        )?;
        write_figures(
            &dir,
            &r.rows,
            &format!("{} ({} at {} s)", c.id, c.spec.law.name(), c.spec.period_s),
            c.cfg.controller.interlock.p_max_n,
        )?;
        md.push_str(&table_row(c.id, &c.spec, &r));
        let _ = writeln!(
            notes,
            "- **{}**: {} ({:.1} s wall). Figures: `{}/`.",
            c.id,
            c.what,
            started.elapsed().as_secs_f64(),
            c.id
        );
        eprintln!("reproduce: {} done", c.id);
    }
    md.push('\n');
    md.push_str(&notes);

    // Fig. 8 chatter: the same unfiltered loop through an explicit adaptive
    // solver at ode45's default tolerances.
    md.push_str(&ode45_case(out, &p, long(20.0))?);
    md.push_str(&friction_source_table(&p, long(20.0)));
    md.push_str(&gain_sweep(&p, long(20.0)));
    let path = out.join("README.md");
    fs::write(&path, md).map_err(OutputError::io(&path))?;
    println!("wrote {}", path.display());
    Ok(())
}

fn ode45_case(out: &Path, p: &Config, t_end: f64) -> Result<String, OutputError> {
    let started = Instant::now();
    let loose = solve_unfiltered(
        p,
        t_end,
        Tolerances {
            rtol: 1e-3,
            atol: 1e-6,
        },
    );
    let tight_end = t_end.min(5.0);
    let tight = solve_unfiltered(
        p,
        tight_end,
        Tolerances {
            rtol: 1e-9,
            atol: 1e-12,
        },
    );
    // Over the same window [1 s, tight_end]: range, and total variation per
    // second (chatter shows as variation far above the slow drift).
    let window = |run: &[(f64, f64)]| {
        let pts: Vec<f64> = run
            .iter()
            .filter(|(t, _)| *t >= 1.0 && *t <= tight_end)
            .map(|&(_, f)| f)
            .collect();
        let lo = pts.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = pts.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let tv: f64 = pts.windows(2).map(|w| (w[1] - w[0]).abs()).sum();
        (lo, hi, tv / (tight_end - 1.0).max(1e-9))
    };
    let (lo, hi, tv) = window(&loose.thrust);
    let (tlo, thi, ttv) = window(&tight.thrust);
    let dir = out.join("paper-unfiltered-ode45");
    fs::create_dir_all(&dir).map_err(OutputError::io(&dir))?;
    let pmax = p.controller.interlock.p_max_n;
    render(
        &dir.join("thrust.png"),
        &Chart {
            title: "Fig. 8 analogue: unfiltered law, explicit adaptive solver (ode45 defaults) vs accurate",
            x_label: "t [s]",
            y_label: "F_u [N]",
            series: vec![
                Series {
                    label: "ode45 rtol 1e-3, atol 1e-6".into(),
                    color: colors::REFERENCE,
                    points: loose.thrust.clone(),
                },
                Series {
                    label: "rtol 1e-9, atol 1e-12".into(),
                    color: colors::ACTUAL,
                    points: tight.thrust.clone(),
                },
            ],
            band: Some((0.0, pmax, "allowed (0, P_max]")),
            y_range: Some((0.9e7, 1.6e7)),
        },
    )?;
    write_json(
        &dir.join("summary.json"),
        &serde_json::json!({
            "t_end_s": t_end,
            "loose": {"rtol": 1e-3, "atol": 1e-6, "accepted_steps": loose.accepted, "rejected_steps": loose.rejected,
                      "f_u_min_1s_to_t": lo, "f_u_max_1s_to_t": hi, "total_variation_per_s_1s_to_t": tv},
            "tight": {"rtol": 1e-9, "atol": 1e-12, "t_end_s": tight_end, "accepted_steps": tight.accepted,
                      "rejected_steps": tight.rejected, "f_u_min_1s_to_t": tlo, "f_u_max_1s_to_t": thi, "total_variation_per_s_1s_to_t": ttv},
        }),
    )?;
    Ok(format!(
        "\n## Fig. 8: where the oscillation comes from\n\nThe unfiltered law integrated over {t_end} s by an explicit Dormand-Prince 5(4) solver with ode45's default error control (rtol 1e-3, atol 1e-6; {} accepted, {} rejected steps), and the same loop at rtol 1e-9 / atol 1e-12 ({} accepted steps over {tight_end} s). Between 1 s and {tight_end} s the loose solve's thrust spans {} .. {} N with a total variation of {} N/s; the tight solve spans {} .. {} N (the slow adaptive drift) with {} N/s. The chatter is the solver's, not the law's ({:.1} s wall). Figure: `paper-unfiltered-ode45/thrust.png`.\n",
        loose.accepted,
        loose.rejected,
        tight.accepted,
        fmt(lo),
        fmt(hi),
        fmt(tv),
        fmt(tlo),
        fmt(thi),
        fmt(ttv),
        started.elapsed().as_secs_f64()
    ))
}

fn friction_source_table(p: &Config, t: f64) -> String {
    let mut s = String::from(
        "\n## Friction state z: truth, observer or zero\n\nz is not measurable; the product runs the law on a model-copy observer. The paper's case at 20 us with each source:\n\n| z source | max abs e1 after 10 s [m] | F_u final [N] | max abs eta2/kb2 |\n|---|---|---|---|\n",
    );
    for (name, src) in [
        ("truth (emulator)", FrictionSource::Truth),
        ("observer", FrictionSource::Observer),
        ("zero", FrictionSource::Zero),
    ] {
        let mut cfg = p.clone();
        cfg.controller.friction = src;
        let r = simulate(&cfg, &spec(&cfg, t, 2e-5, 0, LawKind::Backstepping), |_| {});
        let m = r.metrics;
        let _ = writeln!(
            s,
            "| {name} | {:.6e} | {:.9e} | {:.6} |",
            m.max_abs_e1_after_10s, m.f_u_final, m.max_abs_eta2_over_kb2
        );
    }
    s
}

fn gain_sweep(p: &Config, t: f64) -> String {
    let mut s = format!(
        "\n## How the 1 kHz profile was found\n\nThe printed law at period 1 ms with one sample of delay, sweeping the input filter gain c3 with and without the soft-start reference ({t} s each, everything else as printed). A run passes when the law's demand never leaves (0, P_max], |eta2| < kb2 throughout, no safe-state entry, and max |e1| after 10 s <= 1e-6 m:\n\n| c3 [1/s] | c3 h | soft start tau [s] | max abs eta2/kb2 | F_u outside [s] | safe entries | max abs e1 after 10 s [m] | verdict |\n|---|---|---|---|---|---|---|---|\n"
    );
    for tau in [0.0, 1.0] {
        for c3 in [500.0, 100.0, 50.0, 20.0, 10.0, 5.0] {
            let mut cfg = p.clone();
            cfg.controller.gains.c3 = c3;
            cfg.controller.gains.anti_windup = true;
            cfg.controller.reference.soft_start_tau_s = tau;
            let r = simulate(&cfg, &spec(&cfg, t, 1e-3, 1, LawKind::Backstepping), |_| {});
            let m = r.metrics;
            let pass = m.time_f_u_outside_s == 0.0
                && m.time_eta2_outside_s == 0.0
                && m.max_abs_eta2_over_kb2 < 1.0
                && m.safe_state_entries == 0
                && m.max_abs_e1_after_10s <= 1e-6;
            let _ = writeln!(
                s,
                "| {c3} | {} | {tau} | {} | {} | {} | {} | {} |",
                c3 * 1e-3,
                fmt(m.max_abs_eta2_over_kb2),
                fmt(m.time_f_u_outside_s),
                m.safe_state_entries,
                fmt(m.max_abs_e1_after_10s),
                if pass { "pass" } else { "fail" }
            );
        }
    }
    s
}
