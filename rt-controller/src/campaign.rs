//! Campaigns, the runs: N scenarios drawn from an envelope, each law on
//! each, in parallel on all cores, reduced to one [`Outcome`] per run (its
//! metrics, no rows). The preflight's envelope check is one; the
//! workbench's `campaign` writes its files, tables and figures from them.
//!
//! The outcomes are a function of (configuration, envelope, seed, count,
//! laws) alone: the number of jobs changes only how fast they come.

use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use shield_config::ConfigError;
use shield_control::{Fault, LawKind};
use shield_scenario::Scenario;
use shield_scenario::envelope::{Envelope, Feasibility, feasibility};

use crate::config::Config;
use crate::scenario::{Applied, apply, simulate_scenario};
use crate::sim::SimSpec;

/// What a campaign runs.
#[derive(Debug, Clone)]
pub struct CampaignSpec {
    /// The ranges scenarios are drawn from.
    pub envelope: Envelope,
    /// Where the envelope came from (for reports).
    pub envelope_source: String,
    /// Scenarios.
    pub count: u64,
    /// Seed of the campaign.
    pub seed: u64,
    /// Laws, in the order of the CSV's rows.
    pub laws: Vec<LawKind>,
    /// Worker threads (>= 1).
    pub jobs: usize,
}

/// One run: a scenario under one law.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome {
    /// Scenario index in the campaign.
    pub index: u64,
    /// The law.
    pub law: LawKind,
    /// Feasibility of the scenario (SPEC §7).
    pub feasibility: Feasibility,
    /// Safe-state entries.
    pub safe_state_entries: u64,
    /// First fault and its time [s].
    pub first_fault: Option<(f64, Fault)>,
    /// Time thrust-limited [s].
    pub time_thrust_limited_s: f64,
    /// max |e1| 5 s after the start and every event [m].
    pub max_abs_e1_settled_m: f64,
    /// Integral of |e1| [m s].
    pub iae_e1: f64,
    /// Total variation of the actuated thrust [N].
    pub total_variation_f_u: f64,
    /// Largest |F_hat - F| [N].
    pub max_abs_load_estimate_error_n: f64,
    /// Largest |eta2| / kb2.
    pub max_abs_eta2_over_kb2: f64,
    /// Ticks run.
    pub ticks: u64,
    /// Wall time of the run [s] (not in the CSV: it depends on the machine).
    pub wall_s: f64,
}

impl Outcome {
    /// The run entered the safe state.
    pub fn tripped(&self) -> bool {
        self.safe_state_entries > 0
    }

    /// Order of badness: a trip on a feasible scenario, any trip, then the
    /// settled tracking error of a feasible scenario.
    pub fn badness(&self) -> (bool, bool, bool, f64) {
        let f = self.feasibility.feasible;
        let e1 = if self.max_abs_e1_settled_m.is_nan() {
            0.0
        } else {
            self.max_abs_e1_settled_m
        };
        (f && self.tripped(), self.tripped(), f, e1)
    }
}

/// A finished campaign.
#[derive(Debug, Clone)]
pub struct Campaign {
    /// Every scenario, by index.
    pub scenarios: Vec<Scenario>,
    /// Every run, ordered by scenario, then by law as given.
    pub outcomes: Vec<Outcome>,
    /// Wall time of the sweep [s].
    pub wall_s: f64,
    /// Worker threads used.
    pub jobs: usize,
}

/// The name a sampled scenario goes by in errors and files.
pub fn scenario_name(index: u64) -> String {
    format!("scenario {index:04}")
}

/// Draw scenario `index` and overlay it on `base`.
pub fn applied_scenario(
    base: &Config,
    spec: &CampaignSpec,
    index: u64,
) -> Result<Applied, ConfigError> {
    let s = spec.envelope.sample(spec.seed, index);
    let file = format!(
        "{} (seed {}, {})",
        spec.envelope_source,
        spec.seed,
        scenario_name(index)
    );
    apply(base, &s, &file)
}

/// The run a campaign makes of an applied scenario: the configuration's
/// period, the scenario's delay and duration, `law`, no rows
/// (`record_interval_s` = None) or rows that far apart.
pub fn run_spec(a: &Applied, law: LawKind, record_interval_s: Option<f64>) -> SimSpec {
    SimSpec {
        law,
        record_interval_s: record_interval_s.unwrap_or(f64::INFINITY),
        ..a.spec()
    }
}

/// Run one scenario under one law (no rows kept).
pub fn run_one(a: &Applied, index: u64, law: LawKind) -> Outcome {
    let started = Instant::now();
    let r = simulate_scenario(a, &run_spec(a, law, None), |_| {});
    let c = &a.cfg;
    let il = &c.controller.interlock;
    let feas = feasibility(
        &a.scenario,
        &c.plant.params,
        c.controller.reference.velocity_mps,
        c.simulate.duration_s,
        il.f_min_n,
        il.p_max_n,
    );
    let m = &r.metrics;
    Outcome {
        index,
        law,
        feasibility: feas,
        safe_state_entries: m.safe_state_entries,
        first_fault: r.first_fault,
        time_thrust_limited_s: m.time_thrust_limited_s,
        max_abs_e1_settled_m: r.max_abs_e1_settled,
        iae_e1: m.iae_e1,
        total_variation_f_u: m.total_variation_f_u,
        max_abs_load_estimate_error_n: m.max_abs_load_estimate_error_n,
        max_abs_eta2_over_kb2: m.max_abs_eta2_over_kb2,
        ticks: r.ticks,
        wall_s: started.elapsed().as_secs_f64(),
    }
}

/// Sample, apply and run every scenario under every law on `spec.jobs`
/// threads. `progress(done, total)` is called from one thread now and then.
/// Fails before running anything if a scenario does not fit the
/// configuration (naming the scenario and the key).
pub fn run_campaign(
    base: &Config,
    spec: &CampaignSpec,
    mut progress: impl FnMut(u64, u64),
) -> Result<Campaign, ConfigError> {
    let applied = (0..spec.count)
        .map(|i| applied_scenario(base, spec, i))
        .collect::<Result<Vec<_>, _>>()?;
    let n_laws = spec.laws.len();
    let total = applied.len() * n_laws;
    let next = AtomicUsize::new(0);
    let done = AtomicU64::new(0);
    let results: Mutex<Vec<Option<Outcome>>> = Mutex::new(vec![None; total]);
    let jobs = spec.jobs.clamp(1, total.max(1));
    let started = Instant::now();
    std::thread::scope(|scope| {
        for _ in 0..jobs {
            scope.spawn(|| {
                loop {
                    let w = next.fetch_add(1, Ordering::Relaxed);
                    if w >= total {
                        break;
                    }
                    let (i, l) = (w / n_laws, w % n_laws);
                    let o = run_one(&applied[i], i as u64, spec.laws[l]);
                    // A worker that panicked poisons the lock; the campaign
                    // then panics too (a bug, not an input error).
                    results.lock().expect("no worker panicked")[w] = Some(o);
                    done.fetch_add(1, Ordering::Relaxed);
                }
            });
        }
        loop {
            let d = done.load(Ordering::Relaxed);
            progress(d, total as u64);
            if d >= total as u64 {
                break;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    });
    let wall_s = started.elapsed().as_secs_f64();
    let outcomes = results
        .into_inner()
        .expect("no worker panicked")
        .into_iter()
        .map(|o| o.expect("every run finished"))
        .collect();
    Ok(Campaign {
        scenarios: applied.into_iter().map(|a| a.scenario).collect(),
        outcomes,
        wall_s,
        jobs,
    })
}
