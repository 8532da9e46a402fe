//! Velocity estimator for machines with a stroke (displacement) sensor only.
//!
//! At the millisecond scale the shield is static (J2/M ~ 1e4 1/s: the
//! velocity settles within 0.1 ms of a thrust change), so over one period
//! with the thrust F_app held the machine moves at
//!
//!   x2 = (F_app - F_fric - w) / J2n
//!
//! with F_fric the nominal bristle force J1n(x2) z_hat of the model-copy
//! friction observer and w everything else (the earth pressure and the
//! friction model's error), constant between samples. The estimator is an
//! observer on x1 with states (x1_hat, w_hat): predict x1 with that
//! velocity, correct both states with the innovation r = x1 - x1_pred
//! (alpha-beta form with the thrust as known input):
//!
//!   x1_hat <- x1_pred + alpha r,   w_hat <- w_hat - J2n (beta / h) r
//!
//! The steady gains place both poles of the error dynamics at
//! rho = exp(-omega h): alpha = 1 - rho^2, beta = (1 - rho)^2. From the
//! first sample the gains are the expanding-memory least-squares ones
//! (alpha_n = 2 (2n + 1) / ((n + 1)(n + 2)), beta_n = 6 / ((n + 1)(n + 2)),
//! the straight line through every sample so far) until beta_n falls to
//! beta: a start against an unknown load converges in a few samples, the
//! steady state filters quantisation at omega. Tuning: docs/CONTROL.md §5.
//!
//! No allocation, no clock: dt comes from the samples' times of validity.

use crate::model::NominalModel;

/// Where the controller's velocity x2 comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub enum VelocitySource {
    /// A velocity sensor: the measurement's x2 (the paper's assumption).
    #[default]
    Measured,
    /// A stroke sensor only: x2 is estimated from x1, the thrust in effect,
    /// the nominal friction and the load estimate; the measurement's x2 is
    /// ignored (it may be NaN).
    Derived,
}

/// Estimator tuning.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct VelocityEstimatorConfig {
    /// Steady-state bandwidth omega: both error poles at exp(-omega h) [rad/s].
    pub bandwidth_rad_per_s: f64,
    /// Travel the estimate may predict over bit-identical displacement
    /// samples before the stroke sensor is judged frozen [m].
    pub frozen_distance_m: f64,
}

impl VelocityEstimatorConfig {
    /// The shipped tuning (docs/CONTROL.md §5).
    pub const DEFAULT: VelocityEstimatorConfig = VelocityEstimatorConfig {
        bandwidth_rad_per_s: 30.0,
        frozen_distance_m: 2e-5,
    };
}

impl Default for VelocityEstimatorConfig {
    fn default() -> Self {
        Self::DEFAULT
    }
}

/// The estimator (pure, no allocation).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct VelocityEstimator {
    cfg: VelocityEstimatorConfig,
    j2: f64,
    /// Displacement estimate [m].
    x1_hat: f64,
    /// Resistance beyond J2n x2 and the nominal bristle force [N].
    w_hat: f64,
    /// Velocity estimate [m/s].
    x2_hat: f64,
    /// Samples since the last reset (0: none yet).
    n: u32,
    /// x1_hat is valid (false after a gap: the next sample re-anchors it).
    anchored: bool,
    /// Steady gains for the last dt seen (dt, alpha, beta).
    steady: Option<(f64, f64, f64)>,
}

impl VelocityEstimator {
    /// An estimator that knows nothing yet.
    pub fn new(cfg: VelocityEstimatorConfig, model: &NominalModel) -> Self {
        Self {
            cfg,
            j2: model.j2(),
            x1_hat: 0.0,
            w_hat: 0.0,
            x2_hat: 0.0,
            n: 0,
            anchored: false,
            steady: None,
        }
    }

    /// Settings in use.
    pub fn config(&self) -> &VelocityEstimatorConfig {
        &self.cfg
    }

    /// Forget everything: the next sample starts the estimate from rest
    /// (a take-over, or after samples that lied).
    pub fn reset(&mut self) {
        self.n = 0;
        self.anchored = false;
        self.x2_hat = 0.0;
    }

    /// A sample was rejected or missed: keep the load estimate, re-anchor
    /// the position at the next sample.
    pub fn reanchor(&mut self) {
        self.anchored = false;
    }

    /// Velocity estimate [m/s] (0 before the first sample).
    pub fn x2_hat(&self) -> f64 {
        self.x2_hat
    }

    /// Load estimate w_hat [N] (meaningless before the second sample).
    pub fn w_hat(&self) -> f64 {
        self.w_hat
    }

    /// The velocity the model predicts over the last period from the thrust
    /// that acted `f_app_n` [N] and the bristle force `f_fric_n` [N], before
    /// the new sample corrects it (the a-priori estimate; the estimate held
    /// before the second sample) [m/s].
    pub fn prior(&self, f_app_n: f64, f_fric_n: f64) -> f64 {
        if self.n < 2 {
            return self.x2_hat;
        }
        let v = (f_app_n - f_fric_n - self.w_hat) / self.j2;
        if v.is_finite() { v } else { self.x2_hat }
    }

    /// Correct with the displacement `x1` [m] measured `dt` [s] after the
    /// previous sample, the thrust that acted over that interval `f_app_n`
    /// [N] and the bristle force `f_fric_n` [N]. Returns the velocity
    /// estimate [m/s]. A non-finite input leaves the estimate unchanged.
    pub fn update(&mut self, x1: f64, dt: f64, f_app_n: f64, f_fric_n: f64) -> f64 {
        if !x1.is_finite() || !f_app_n.is_finite() || !f_fric_n.is_finite() {
            return self.x2_hat;
        }
        let v_ff = (f_app_n - f_fric_n) / self.j2;
        if self.n == 0 {
            // First sample: at rest, in balance.
            self.x1_hat = x1;
            self.w_hat = f_app_n - f_fric_n;
            self.x2_hat = 0.0;
            self.n = 1;
            self.anchored = true;
            return self.x2_hat;
        }
        if !self.anchored || dt <= 0.0 || !dt.is_finite() {
            self.x1_hat = x1;
            self.anchored = true;
            self.x2_hat = v_ff - self.w_hat / self.j2;
            return self.x2_hat;
        }
        let v_pred = v_ff - self.w_hat / self.j2;
        let x_pred = self.x1_hat + v_pred * dt;
        let r = x1 - x_pred;
        let (alpha, beta) = self.gains(dt);
        self.x1_hat = x_pred + alpha * r;
        self.w_hat -= self.j2 * beta / dt * r;
        self.n = self.n.saturating_add(1);
        self.x2_hat = v_ff - self.w_hat / self.j2;
        self.x2_hat
    }

    /// The gains of this update: expanding memory until its beta falls to
    /// the steady one, then the steady pair.
    fn gains(&mut self, dt: f64) -> (f64, f64) {
        let (a_ss, b_ss) = match self.steady {
            Some((d, a, b)) if d.to_bits() == dt.to_bits() => (a, b),
            _ => {
                let rho = (-self.cfg.bandwidth_rad_per_s * dt).exp();
                let (a, b) = (1.0 - rho * rho, (1.0 - rho) * (1.0 - rho));
                self.steady = Some((dt, a, b));
                (a, b)
            }
        };
        // n counts the samples before this one: this is measurement n.
        let n = f64::from(self.n);
        let den = (n + 1.0) * (n + 2.0);
        let b_n = 6.0 / den;
        if b_n > b_ss {
            (2.0 * (2.0 * n + 1.0) / den, b_n)
        } else {
            (a_ss, b_ss)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const H: f64 = 1e-3;
    const M: NominalModel = NominalModel::PAPER;

    fn quantise(x: f64) -> f64 {
        (x / 1e-6).round() * 1e-6
    }

    /// A machine at constant thrust and load: the estimate converges from
    /// rest and its error under 1 um quantisation is a few um/s.
    #[test]
    fn converges_and_filters_quantisation() {
        let j2 = M.j2();
        let (f_app, w) = (1.2569e7, 7.77e6 + 0.699e6);
        let v = (f_app - w) / j2;
        let mut e = VelocityEstimator::new(VelocityEstimatorConfig::DEFAULT, &M);
        let mut worst_after_1s: f64 = 0.0;
        for k in 0..5000 {
            let t = f64::from(k) * H;
            let x2 = e.update(quantise(0.1 + v * t), H, f_app, 0.0);
            if k == 20 {
                assert!((x2 - v).abs() < 1e-4, "after 20 ms: {x2} vs {v}");
            }
            if k >= 1000 {
                worst_after_1s = worst_after_1s.max((x2 - v).abs());
            }
        }
        assert!(worst_after_1s < 5e-6, "worst error {worst_after_1s}");
    }

    /// The steady gains put both poles at exp(-omega h).
    #[test]
    fn steady_gains_are_the_double_pole() {
        let mut e = VelocityEstimator::new(VelocityEstimatorConfig::DEFAULT, &M);
        e.n = 10_000;
        let (a, b) = e.gains(H);
        // z^2 - (2 - a - b) z + (1 - a): double root rho.
        let rho = (-30.0 * H).exp();
        assert!(((2.0 - a - b) - 2.0 * rho).abs() < 1e-12);
        assert!(((1.0 - a) - rho * rho).abs() < 1e-12);
    }

    #[test]
    fn non_finite_inputs_leave_the_estimate_alone() {
        let mut e = VelocityEstimator::new(VelocityEstimatorConfig::DEFAULT, &M);
        for k in 0..100 {
            e.update(1e-3 * f64::from(k) * H, H, 1.2e7, 0.0);
        }
        let before = e;
        e.update(f64::NAN, H, 1.2e7, 0.0);
        e.update(1.0, H, f64::INFINITY, 0.0);
        assert_eq!(e, before);
    }
}
