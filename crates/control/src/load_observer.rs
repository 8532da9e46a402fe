//! Load (disturbance) observer: estimates the earth-pressure load F from
//! measured motion and the thrust that was applied, and from it the speed
//! the ground allows at the thrust limit.
//!
//! With the nominal model M x2' = F_u - J2n x2 - w, everything that is not
//! the nominal viscous term is lumped into w = F + J1 z + (J2 - J2n) x2.
//! Over one period with the thrust held the velocity equation is linear, so
//! w follows exactly from two velocity samples and the thrust applied in
//! between (the exponential step of the plant solved for w):
//!
//!   w_raw[k] = F_app[k-1] - J2n (x2[k] - p x2[k-1]) / (1 - p),  p = exp(-J2n h / M)
//!
//! and w_hat is w_raw through a first-order low-pass of bandwidth
//! `bandwidth_rad_per_s` (exact discretisation, stable at any h). The face
//! load shown to operators is F_hat = w_hat - J1n(x2) z_hat: w_hat minus the
//! nominal bristle force of the model-copy friction observer. With a wrong
//! friction model F_hat carries the friction error (it is the load as the
//! nominal model sees it), which is exactly what the thrust feed-forward
//! needs at the operating point.
//!
//! The controller does not measure the applied thrust; it knows what it
//! sent and assumes it acts `delay_samples` periods later.

use crate::model::NominalModel;

/// Longest assumed transport delay the observer can hold [samples].
pub const MAX_OBSERVER_DELAY: usize = 15;

/// Observer settings.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct LoadObserverConfig {
    /// Estimate the load at all (the paper's law runs without it).
    pub enabled: bool,
    /// Bandwidth of the low-pass on w_raw [rad/s].
    pub bandwidth_rad_per_s: f64,
    /// Transport delay assumed between a command and its action [samples].
    pub delay_samples: u32,
    /// Nominal shield mass for the inertia term [kg].
    pub mass_kg: f64,
    /// Thrust the governor plans with, as a fraction of P_max (the
    /// feasibility bound of SPEC §7 is 0.98).
    pub thrust_margin: f64,
    /// Feed F_hat into the backstepping law's d_hat (eq. 26).
    pub feed_law: bool,
    /// Start capture: the thrust is held this long at start while the
    /// observer converges, then the reference starts from the measured
    /// state [s] (0: none).
    pub capture_s: f64,
    /// Time constant with which the governor lowers the target speed [s].
    pub governor_tau_s: f64,
}

impl LoadObserverConfig {
    /// No observer (the paper's law).
    pub const OFF: LoadObserverConfig = LoadObserverConfig {
        enabled: false,
        bandwidth_rad_per_s: 100.0,
        delay_samples: 1,
        mass_kg: 4.5e5,
        thrust_margin: 0.98,
        feed_law: false,
        capture_s: 0.0,
        governor_tau_s: 0.05,
    };
}

/// The load observer (pure, no allocation).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct LoadObserver {
    cfg: LoadObserverConfig,
    model: NominalModel,
    sent: [f64; MAX_OBSERVER_DELAY + 1],
    head: usize,
    x2_prev: Option<f64>,
    w_hat: f64,
    f_hat: f64,
    started: bool,
    /// Speed of least steady thrust on the nominal friction curve [m/s].
    v_knee: f64,
    /// The exponentials of the last period seen (they depend on dt only,
    /// which is one period cycle after cycle).
    per_dt: Option<PeriodConstants>,
}

/// The factors of one update that depend on dt alone.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
struct PeriodConstants {
    dt: f64,
    /// exp(-y) and 1 - exp(-y) (well conditioned), y = J2n dt / M.
    p: f64,
    one_minus_p: f64,
    /// Gain of the low-pass over dt.
    beta: f64,
}

impl LoadObserver {
    /// Observer that assumes `f_u0_n` [N] has been applied so far.
    pub fn new(cfg: LoadObserverConfig, model: NominalModel, f_u0_n: f64) -> Self {
        Self {
            cfg,
            model,
            sent: [f_u0_n; MAX_OBSERVER_DELAY + 1],
            head: 0,
            x2_prev: None,
            w_hat: f64::NAN,
            f_hat: f64::NAN,
            started: false,
            v_knee: knee(&model),
            per_dt: None,
        }
    }

    /// Speed of least steady thrust, where g'(v) = -sigma2 on the falling
    /// side of the Stribeck curve [m/s] (0 when the curve has no hump).
    pub fn v_knee(&self) -> f64 {
        self.v_knee
    }

    /// Settings in use.
    pub fn config(&self) -> &LoadObserverConfig {
        &self.cfg
    }

    /// Record the thrust sent this cycle [N].
    pub fn record_sent(&mut self, f_u_n: f64) {
        self.head = (self.head + 1) % self.sent.len();
        self.sent[self.head] = f_u_n;
    }

    /// The thrust that acted over the last period (sent `delay` cycles
    /// before the last one) [N]: the thrust in effect, as the controller
    /// knows it (the velocity estimator's input too).
    pub fn applied(&self) -> f64 {
        let d = (self.cfg.delay_samples as usize).min(MAX_OBSERVER_DELAY);
        let n = self.sent.len();
        self.sent[(self.head + n - d) % n]
    }

    /// Forget the previous velocity (after a rejected sample or a gap).
    pub fn restart(&mut self) {
        self.x2_prev = None;
    }

    /// Update with the velocity x2 [m/s] measured now, the friction
    /// observer's z_hat [m] and the period dt [s]. Returns F_hat [N].
    pub fn update(&mut self, x2: f64, z_hat: f64, dt: f64) -> f64 {
        let k = self.period_constants(dt);
        let m = &self.model;
        let j2 = m.j2();
        let f_app = self.applied();
        let w_raw = match self.x2_prev {
            Some(x2p) if dt > 0.0 => {
                // (x2 - p x2p)/(1 - p), well conditioned for small y.
                f_app - j2 * (x2 - k.p * x2p) / k.one_minus_p
            }
            // First sample: assume the machine is in balance at this speed.
            _ => f_app - j2 * x2,
        };
        self.x2_prev = Some(x2);
        if !w_raw.is_finite() {
            return self.f_hat;
        }
        if self.started {
            self.w_hat += k.beta * (w_raw - self.w_hat);
        } else {
            self.w_hat = w_raw;
            self.started = true;
        }
        self.f_hat = self.w_hat - m.j1(x2) * z_hat;
        self.f_hat
    }

    /// The dt-only factors of `update`, evaluated again only when dt
    /// changes (bit for bit: the same dt gives the same exponentials).
    fn period_constants(&mut self, dt: f64) -> PeriodConstants {
        if let Some(k) = self.per_dt
            && k.dt.to_bits() == dt.to_bits()
        {
            return k;
        }
        let y = self.model.j2() * dt / self.cfg.mass_kg;
        let k = PeriodConstants {
            dt,
            p: (-y).exp(),
            one_minus_p: -(-y).exp_m1(),
            beta: -(-self.cfg.bandwidth_rad_per_s * dt.max(0.0)).exp_m1(),
        };
        self.per_dt = Some(k);
        k
    }

    /// Lumped resistance w_hat = F + J1 z + (J2 - J2n) x2 [N] (NaN before
    /// the first sample).
    pub fn w_hat(&self) -> f64 {
        self.w_hat
    }

    /// Earth-pressure estimate F_hat [N] (NaN before the first sample).
    pub fn f_hat(&self) -> f64 {
        self.f_hat
    }

    /// Steady thrust the nominal model needs at speed v with the estimated
    /// load, F_hat + g(v) + sigma2 v [N].
    pub fn thrust_needed(&self, v: f64) -> f64 {
        self.f_hat + steady_friction(&self.model, v, self.model.g(v))
    }

    /// Steady thrust the nominal model needs at speed `v` [N], judged from
    /// the resistance measured now while the machine runs at `v_now`:
    /// w_hat + J2n v_now is the thrust that holds `v_now` (whatever the
    /// bristles are doing), and the nominal friction curve carries the
    /// change from `v_now` to `v`:
    ///
    ///   w_hat + J2n v_now + (g(v) + sigma2 v) - (g(v_now) + sigma2 v_now).
    ///
    /// [`Self::thrust_needed`] adds g(v) to F_hat, which holds the bristle
    /// force J1 z_hat of the moment: at low speed z_hat converges with the
    /// time constant g/(sigma0 v) (about 50 s at 0.3 mm/s), and until then
    /// F_hat + g(v) + sigma2 v misses the thrust the machine is advancing
    /// with by the bristle force still to come (measured: 13.3 MN
    /// "needed" while 9.7 MN held 0.3 mm/s under a model with 1.35 Fs).
    /// NaN before the first sample.
    pub fn thrust_needed_from(&self, v: f64, v_now: f64) -> f64 {
        let m = &self.model;
        let steady = |x: f64| steady_friction(m, x, m.g(x));
        self.w_hat + m.j2() * v_now + steady(v) - steady(v_now)
    }

    /// F_hat + g(v) sgn(v) + sigma2 v with g(v) at hand, for the governor's
    /// Newton solve, which walks the moving branch (v > 0; v = 0 is only
    /// its clamp, where this is the breakaway thrust F_hat + Fs).
    fn thrust_needed_with_g(&self, v: f64, g_v: f64) -> f64 {
        self.f_hat + g_v.copysign(v) + self.model.sigma2_n_s_per_m * v
    }

    /// Largest speed [m/s] the estimated load allows at the planning thrust
    /// `thrust_margin * P_max`; when the ground allows no steady advance,
    /// the speed of least thrust [`Self::v_knee`] (the law then pushes at
    /// the bound and the reference slips with the machine); infinite before
    /// the first estimate.
    pub fn velocity_achievable(&self) -> f64 {
        if !self.f_hat.is_finite() {
            return f64::INFINITY;
        }
        let m = &self.model;
        let limit = self.cfg.thrust_margin * m.p_max_n;
        let s2 = m.sigma2_n_s_per_m;
        let v0 = (limit - self.f_hat - m.fc_n) / s2;
        if v0 <= 0.0 {
            return self.v_knee;
        }
        // Newton on h(v) = F_hat + g(v) + sigma2 v - limit from v0, where
        // h(v0) = g(v0) - Fc >= 0: it walks down the increasing branch. A
        // non-positive slope means the Stribeck branch: no steady advance.
        let mut v = v0;
        for _ in 0..8 {
            let (g_v, dg_v) = m.g_and_slope(v);
            let h = self.thrust_needed_with_g(v, g_v) - limit;
            let slope = s2 + dg_v;
            if slope <= 0.0 {
                return self.v_knee;
            }
            let next = (v - h / slope).clamp(0.0, v0);
            if (next - v).abs() < 1e-12 {
                v = next;
                break;
            }
            v = next;
        }
        if self.thrust_needed_with_g(v, m.g(v)) > limit * (1.0 + 1e-6) {
            self.v_knee
        } else {
            v
        }
    }
}

/// Steady friction of the nominal model at speed v [N], g(v) sgn(v) +
/// sigma2 v, with `g_v` = g(v). At rest the bristles take up any force in
/// [-g(0), g(0)] = [-Fs, Fs]; the least thrust that holds the machine still
/// against the load is the one a need is judged by, so v = 0 gives -g(0)
/// (the sign of +0.0 is +: standing still would otherwise "need" F + Fs).
fn steady_friction(m: &NominalModel, v: f64, g_v: f64) -> f64 {
    if v == 0.0 {
        -g_v
    } else {
        g_v.copysign(v) + m.sigma2_n_s_per_m * v
    }
}

/// Where the steady-thrust curve g(v) + sigma2 v has its local minimum:
/// g'(v) = -sigma2 with v > vs / sqrt(2) (bisection on the falling slope).
fn knee(m: &NominalModel) -> f64 {
    let slope_g = |v: f64| {
        let r = v / m.vs_mps;
        (m.fs_n - m.fc_n) * 2.0 * r / m.vs_mps * (-r * r).exp()
    };
    let (mut lo, mut hi) = (m.vs_mps / 2f64.sqrt(), 6.0 * m.vs_mps);
    if slope_g(lo) <= m.sigma2_n_s_per_m {
        return 0.0;
    }
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if slope_g(mid) > m.sigma2_n_s_per_m {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> LoadObserverConfig {
        LoadObserverConfig {
            enabled: true,
            ..LoadObserverConfig::OFF
        }
    }

    #[test]
    fn recovers_the_load_of_a_static_balance() {
        let m = NominalModel::PAPER;
        let f = 9e6;
        let v = 5e-4;
        let thrust = f + m.g(v) + m.sigma2_n_s_per_m * v;
        let mut o = LoadObserver::new(cfg(), m, thrust);
        let z = m.g(v) / m.sigma0_n_per_m;
        for _ in 0..200 {
            o.update(v, z, 1e-3);
            o.record_sent(thrust);
        }
        // J1 z differs from g(v) by sigma1 v (0.1 N).
        assert!((o.f_hat() - f).abs() < 1.0, "{}", o.f_hat());
        assert!((o.thrust_needed(v) - thrust).abs() < 1.0);
        let va = o.velocity_achievable();
        let need = o.thrust_needed(va);
        assert!((need - 0.98 * m.p_max_n).abs() < 1e3, "{va} {need}");
    }

    #[test]
    fn the_thrust_needed_from_the_present_speed_ignores_a_bristle_transient() {
        // The machine holds v with `thrust`; the friction observer's z_hat is
        // still at half its steady value (a slow bristle transient at low
        // speed), so F_hat carries the missing half of the bristle force.
        let m = NominalModel::PAPER;
        let (f, v) = (6e6, 3e-4);
        let thrust = f + m.g(v) + m.sigma2_n_s_per_m * v;
        let mut o = LoadObserver::new(cfg(), m, thrust);
        let z_half = 0.5 * m.g(v) / m.sigma0_n_per_m;
        for _ in 0..200 {
            o.update(v, z_half, 1e-3);
            o.record_sent(thrust);
        }
        assert!(o.f_hat() > f + 0.4 * m.g(v), "{}", o.f_hat());
        // F_hat + g(v) + sigma2 v overstates the thrust by about g(v)/2 ...
        assert!(o.thrust_needed(v) > thrust + 0.4 * m.g(v));
        // ... the present balance does not: it is the thrust that holds v
        // (to sigma1 v, 0.06 N) ...
        assert!((o.thrust_needed_from(v, v) - thrust).abs() < 1.0);
        // ... and another speed adds the nominal curve's change.
        let v2 = 1e-3;
        let curve = |x: f64| m.g(x) + m.sigma2_n_s_per_m * x;
        let want = thrust + curve(v2) - curve(v);
        assert!((o.thrust_needed_from(v2, v) - want).abs() < 1.0);
    }

    #[test]
    fn standing_still_needs_the_load_less_the_stiction() {
        let m = NominalModel::PAPER;
        let f = 7e6;
        let mut o = LoadObserver::new(cfg(), m, f);
        for _ in 0..200 {
            o.update(0.0, 0.0, 1e-3);
            o.record_sent(f);
        }
        assert!((o.f_hat() - f).abs() < 1.0, "{}", o.f_hat());
        // Any thrust in [F - Fs, F + Fs] holds the machine still; the least
        // is the need (not F + Fs = 14.8 MN > P_max).
        assert!((o.thrust_needed(0.0) - (f - m.fs_n)).abs() < 1.0);
        assert!((o.thrust_needed_from(0.0, 0.0) - f).abs() < 1.0);
        // Just off rest the curve is back: F + g(v) + sigma2 v.
        let v = 1e-9;
        let want = f + m.g(v) + m.sigma2_n_s_per_m * v;
        assert!((o.thrust_needed(v) - want).abs() < 1.0);
    }

    #[test]
    fn uses_the_thrust_sent_delay_samples_ago() {
        let m = NominalModel::PAPER;
        let mut o = LoadObserver::new(
            LoadObserverConfig {
                delay_samples: 2,
                ..cfg()
            },
            m,
            1e6,
        );
        o.record_sent(2e6);
        o.record_sent(3e6);
        // sent: 1e6 (initial), 2e6, 3e6: the one two cycles before the last.
        assert_eq!(o.applied(), 1e6);
        o.record_sent(4e6);
        assert_eq!(o.applied(), 2e6);
    }

    #[test]
    fn hard_ground_allows_no_advance() {
        let m = NominalModel::PAPER;
        let mut o = LoadObserver::new(cfg(), m, 12.8e6);
        o.update(0.0, 0.0, 1e-3);
        // Push at the bound at the cheapest speed (0.5 mm/s on the paper's curve).
        let k = o.v_knee();
        assert!((4e-4..6e-4).contains(&k), "{k}");
        assert_eq!(o.velocity_achievable(), k);
        let need = |v: f64| m.g(v) + m.sigma2_n_s_per_m * v;
        assert!(need(k) < need(k * 0.9) && need(k) < need(k * 1.1));
    }
}
