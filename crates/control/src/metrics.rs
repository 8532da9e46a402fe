//! The run metrics of SPEC §6, defined once and used by `simulate`, `run`,
//! the preflight check and the reproduction report.
//!
//! Thrust metrics are taken on the law's demand before the interlock (the
//! actuated thrust is inside the range by construction, so counting it
//! would prove nothing); the actuated extremes are reported separately.

/// One control cycle as the metrics see it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// Time [s].
    pub t: f64,
    /// Cycle length [s].
    pub dt: f64,
    /// e1 = x1 - x1d [m].
    pub e1: f64,
    /// e2 = x2 - x2d [m/s].
    pub e2: f64,
    /// Law demand [N].
    pub f_u_law: f64,
    /// Actuated thrust [N].
    pub f_u: f64,
    /// |eta2| / kb2 (NaN without a barrier).
    pub barrier_ratio: f64,
    /// Upper end of the thrust range, P_max [N].
    pub p_max: f64,
    /// The controller ran thrust-limited this cycle (ground too hard for
    /// the set speed, or at a thrust bound).
    pub thrust_limited: bool,
    /// Earth-pressure estimate minus the true load [N] (NaN when either is
    /// unknown, as on a machine).
    pub load_estimate_error_n: f64,
}

/// Accumulates samples; keeps a 1 ms-decimated thrust history for the
/// settle time (not meant for the real-time thread: it allocates).
#[derive(Debug, Clone)]
pub struct MetricsAccumulator {
    after_s: f64,
    m: Metrics,
    history: Vec<(f64, f64)>,
    last_hist_t: f64,
    prev_f: Option<f64>,
}

/// The metrics of one run (SPEC §6). NaN where undefined.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Metrics {
    /// Integral of |e1| dt [m s].
    pub iae_e1: f64,
    /// max |e1| after the settling window [m].
    pub max_abs_e1_after_10s: f64,
    /// max |e2| after the settling window [m/s].
    pub max_abs_e2_after_10s: f64,
    /// Smallest law demand [N].
    pub f_u_min: f64,
    /// Largest law demand [N].
    pub f_u_max: f64,
    /// Smallest law demand after the window [N].
    pub f_u_min_after_10s: f64,
    /// Largest law demand after the window [N].
    pub f_u_max_after_10s: f64,
    /// Last law demand [N].
    pub f_u_final: f64,
    /// Time the law demand was outside (0, P_max] [s].
    pub time_f_u_outside_s: f64,
    /// sum |F_u[k+1] - F_u[k]| of the actuated thrust [N].
    pub total_variation_f_u: f64,
    /// Time with |eta2| >= kb2 [s].
    pub time_eta2_outside_s: f64,
    /// Time after which the demand stays within 1 % of its final value [s].
    pub settle_time_f_u_1pct_s: f64,
    /// Same for 0.1 % [s].
    pub settle_time_f_u_0p1pct_s: f64,
    /// Largest |eta2| / kb2.
    pub max_abs_eta2_over_kb2: f64,
    /// Smallest actuated thrust [N].
    pub f_u_actuated_min: f64,
    /// Largest actuated thrust [N].
    pub f_u_actuated_max: f64,
    /// Safe-state entries (filled in by the caller from the interlock).
    pub safe_state_entries: u64,
    /// Samples seen.
    pub samples: u64,
    /// Simulated / run time covered [s].
    pub duration_s: f64,
    /// Time spent thrust-limited [s].
    pub time_thrust_limited_s: f64,
    /// Largest |F_hat - F| where both are known [N].
    pub max_abs_load_estimate_error_n: f64,
}

impl Metrics {
    /// (key, value) pairs in a fixed order: the keys of `summary.json`.
    pub fn fields(&self) -> [(&'static str, f64); 21] {
        [
            ("iae_e1", self.iae_e1),
            ("max_abs_e1_after_10s", self.max_abs_e1_after_10s),
            ("max_abs_e2_after_10s", self.max_abs_e2_after_10s),
            ("f_u_min", self.f_u_min),
            ("f_u_max", self.f_u_max),
            ("f_u_min_after_10s", self.f_u_min_after_10s),
            ("f_u_max_after_10s", self.f_u_max_after_10s),
            ("f_u_final", self.f_u_final),
            ("time_f_u_outside_s", self.time_f_u_outside_s),
            ("total_variation_f_u", self.total_variation_f_u),
            ("time_eta2_outside_s", self.time_eta2_outside_s),
            ("settle_time_f_u_1pct_s", self.settle_time_f_u_1pct_s),
            ("settle_time_f_u_0p1pct_s", self.settle_time_f_u_0p1pct_s),
            ("max_abs_eta2_over_kb2", self.max_abs_eta2_over_kb2),
            ("f_u_actuated_min", self.f_u_actuated_min),
            ("f_u_actuated_max", self.f_u_actuated_max),
            ("safe_state_entries", self.safe_state_entries as f64),
            ("samples", self.samples as f64),
            ("duration_s", self.duration_s),
            ("time_thrust_limited_s", self.time_thrust_limited_s),
            (
                "max_abs_load_estimate_error_n",
                self.max_abs_load_estimate_error_n,
            ),
        ]
    }
}

fn nan_max(a: f64, b: f64) -> f64 {
    if a.is_nan() {
        b
    } else if b.is_nan() {
        a
    } else {
        a.max(b)
    }
}

fn nan_min(a: f64, b: f64) -> f64 {
    if a.is_nan() {
        b
    } else if b.is_nan() {
        a
    } else {
        a.min(b)
    }
}

impl MetricsAccumulator {
    /// Accumulator whose "after" metrics start at `after_s` (10 s in SPEC).
    pub fn new(after_s: f64) -> Self {
        let nan = f64::NAN;
        Self {
            after_s,
            m: Metrics {
                iae_e1: 0.0,
                max_abs_e1_after_10s: nan,
                max_abs_e2_after_10s: nan,
                f_u_min: nan,
                f_u_max: nan,
                f_u_min_after_10s: nan,
                f_u_max_after_10s: nan,
                f_u_final: nan,
                time_f_u_outside_s: 0.0,
                total_variation_f_u: 0.0,
                time_eta2_outside_s: 0.0,
                settle_time_f_u_1pct_s: nan,
                settle_time_f_u_0p1pct_s: nan,
                max_abs_eta2_over_kb2: nan,
                f_u_actuated_min: nan,
                f_u_actuated_max: nan,
                safe_state_entries: 0,
                samples: 0,
                duration_s: 0.0,
                time_thrust_limited_s: 0.0,
                max_abs_load_estimate_error_n: nan,
            },
            history: Vec::new(),
            last_hist_t: f64::NEG_INFINITY,
            prev_f: None,
        }
    }

    /// Add one cycle.
    pub fn push(&mut self, s: &Sample) {
        let m = &mut self.m;
        m.samples += 1;
        m.duration_s = s.t;
        m.iae_e1 += s.e1.abs() * s.dt;
        if s.t >= self.after_s {
            m.max_abs_e1_after_10s = nan_max(m.max_abs_e1_after_10s, s.e1.abs());
            m.max_abs_e2_after_10s = nan_max(m.max_abs_e2_after_10s, s.e2.abs());
            m.f_u_min_after_10s = nan_min(m.f_u_min_after_10s, s.f_u_law);
            m.f_u_max_after_10s = nan_max(m.f_u_max_after_10s, s.f_u_law);
        }
        m.f_u_min = nan_min(m.f_u_min, s.f_u_law);
        m.f_u_max = nan_max(m.f_u_max, s.f_u_law);
        m.f_u_final = s.f_u_law;
        let inside = s.f_u_law > 0.0 && s.f_u_law <= s.p_max;
        if !inside {
            m.time_f_u_outside_s += s.dt;
        }
        if let Some(p) = self.prev_f {
            m.total_variation_f_u += (s.f_u - p).abs();
        }
        self.prev_f = Some(s.f_u);
        m.f_u_actuated_min = nan_min(m.f_u_actuated_min, s.f_u);
        m.f_u_actuated_max = nan_max(m.f_u_actuated_max, s.f_u);
        if s.barrier_ratio >= 1.0 {
            m.time_eta2_outside_s += s.dt;
        }
        m.max_abs_eta2_over_kb2 = nan_max(m.max_abs_eta2_over_kb2, s.barrier_ratio);
        if s.thrust_limited {
            m.time_thrust_limited_s += s.dt;
        }
        m.max_abs_load_estimate_error_n = nan_max(
            m.max_abs_load_estimate_error_n,
            s.load_estimate_error_n.abs(),
        );
        if s.t - self.last_hist_t >= 1e-3 - 1e-12 {
            self.history.push((s.t, s.f_u_law));
            self.last_hist_t = s.t;
        }
    }

    /// The metrics so far, with the safe-state entry count from the caller.
    pub fn finish(&self, safe_state_entries: u64) -> Metrics {
        let mut m = self.m;
        m.safe_state_entries = safe_state_entries;
        m.settle_time_f_u_1pct_s = self.settle_time(0.01);
        m.settle_time_f_u_0p1pct_s = self.settle_time(0.001);
        m
    }

    fn settle_time(&self, band: f64) -> f64 {
        let fin = self.m.f_u_final;
        if !fin.is_finite() || self.history.is_empty() {
            return f64::NAN;
        }
        let tol = band * fin.abs();
        // First history point after the last one outside the band.
        match self
            .history
            .iter()
            .rposition(|&(_, f)| f.is_nan() || (f - fin).abs() > tol)
        {
            None => self.history[0].0,
            Some(i) => self.history.get(i + 1).map_or(f64::NAN, |&(t, _)| t),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(t: f64, e1: f64, f: f64) -> Sample {
        Sample {
            thrust_limited: false,
            load_estimate_error_n: f64::NAN,
            t,
            dt: 1e-3,
            e1,
            e2: 0.0,
            f_u_law: f,
            f_u: f.clamp(1.0, 10.0),
            barrier_ratio: 0.5,
            p_max: 10.0,
        }
    }

    #[test]
    fn counts_outside_time_and_settling() {
        let mut acc = MetricsAccumulator::new(0.005);
        for k in 0..10 {
            let t = k as f64 * 1e-3;
            let f = if k < 3 { 20.0 } else { 5.0 };
            acc.push(&sample(t, 1e-3, f));
        }
        let m = acc.finish(2);
        assert!((m.time_f_u_outside_s - 3e-3).abs() < 1e-12);
        assert!((m.iae_e1 - 1e-5).abs() < 1e-15);
        assert_eq!(m.f_u_max, 20.0);
        assert_eq!(m.f_u_actuated_max, 10.0);
        assert!((m.settle_time_f_u_1pct_s - 3e-3).abs() < 1e-12);
        assert_eq!(m.total_variation_f_u, 5.0);
        assert_eq!(m.safe_state_entries, 2);
        assert_eq!(m.max_abs_e1_after_10s, 1e-3);
    }
}
