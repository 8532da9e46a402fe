//! Baseline a user would pick instead (SPEC §5): PI on position with a
//! friction feed-forward, output clipped to the thrust range with
//! conditional-integration anti-windup and a bumpless start.

use crate::model::NominalModel;

/// PI + feed-forward tuning.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct PiFfGains {
    /// Closed-loop bandwidth wc [rad/s]; Kp = wc J2.
    pub wc_rad_per_s: f64,
    /// Ki = Kp wc / ratio (5 in SPEC §5).
    pub ki_ratio: f64,
}

/// The PI + friction feed-forward controller.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct PiFf {
    kp: f64,
    ki: f64,
    model: NominalModel,
    f_min_n: f64,
    integral: f64,
    started: bool,
    f_u0_n: f64,
    /// Lumped resistance estimate w_hat in the feed-forward [N]; None:
    /// SPEC §5's FF.
    load_feed_n: Option<f64>,
}

impl PiFf {
    /// Controller that starts bumplessly from the thrust `f_u0_n` [N] and
    /// clips to [f_min_n, P_max].
    pub fn new(gains: PiFfGains, model: NominalModel, f_min_n: f64, f_u0_n: f64) -> Self {
        let kp = gains.wc_rad_per_s * model.j2();
        let ki = kp * gains.wc_rad_per_s / gains.ki_ratio;
        Self {
            kp,
            ki,
            model,
            f_min_n,
            integral: 0.0,
            started: false,
            f_u0_n,
            load_feed_n: None,
        }
    }

    /// Feed the load observer's lumped resistance w_hat = F + J1 z +
    /// (J2 - J2n) x2 [N] into the feed-forward, FF = w_hat + J2n x2d (the
    /// thrust that balances the machine now, at the reference speed; the
    /// bristle force enters as it is, not at its steady value). None or
    /// non-finite: SPEC §5's FF = Fc + sigma2 x2d, the load then carried by
    /// the integral. The integral is shifted so the output does not jump.
    pub fn set_load_feed(&mut self, w_hat_n: Option<f64>, x2d: f64) {
        let f_hat_n = w_hat_n;
        let new = f_hat_n.filter(|f| f.is_finite());
        if self.started {
            let before = self.ff(x2d);
            let old = self.load_feed_n;
            self.load_feed_n = new;
            let after = self.ff(x2d);
            if old.is_none() != new.is_none() {
                self.integral += (before - after) / self.ki;
            }
        } else {
            self.load_feed_n = new;
        }
    }

    fn ff(&self, x2d: f64) -> f64 {
        let m = &self.model;
        match self.load_feed_n {
            Some(w) => w + m.j2() * x2d,
            None => m.fc_n + m.sigma2_n_s_per_m * x2d,
        }
    }

    /// Proportional gain Kp [N/m].
    pub fn kp(&self) -> f64 {
        self.kp
    }

    /// Integral of the position error [m s].
    pub fn integral(&self) -> f64 {
        self.integral
    }

    /// Bumpless re-start: the next output equals `f_u_actuated_n`.
    pub fn reset_bumpless(&mut self, f_u_actuated_n: f64) {
        self.f_u0_n = f_u_actuated_n;
        self.started = false;
    }

    /// One tick; returns the thrust demand [N] (already within range).
    pub fn step(&mut self, x1: f64, x1d: f64, x2d: f64, dt: f64) -> f64 {
        let e = x1d - x1;
        let ff = self.ff(x2d);
        if !self.started {
            self.integral = (self.f_u0_n - ff - self.kp * e) / self.ki;
            self.started = true;
        }
        let raw = ff + self.kp * e + self.ki * self.integral;
        let out = raw.clamp(self.f_min_n, self.model.p_max_n);
        // Integrate only when that does not drive further into saturation.
        let winding_up = (raw > self.model.p_max_n && e > 0.0) || (raw < self.f_min_n && e < 0.0);
        if !winding_up {
            self.integral += e * dt;
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pi() -> PiFf {
        PiFf::new(
            PiFfGains {
                wc_rad_per_s: 20.0,
                ki_ratio: 5.0,
            },
            NominalModel::PAPER,
            1e5,
            7.77e6,
        )
    }

    #[test]
    fn starts_bumplessly() {
        let mut c = pi();
        assert!((c.step(0.0, 0.0, 1e-3, 1e-3) - 7.77e6).abs() < 1e-6);
    }

    #[test]
    fn no_windup_while_saturated() {
        let mut c = pi();
        c.step(0.0, 0.0, 1e-3, 1e-3);
        let i0 = c.integral();
        for _ in 0..1000 {
            assert_eq!(c.step(0.0, 1.0, 1e-3, 1e-3), NominalModel::PAPER.p_max_n);
        }
        assert_eq!(c.integral(), i0, "integral must not wind up");
        // error reversed: leaves saturation immediately
        assert!(c.step(2.0, 1.0, 1e-3, 1e-3) < NominalModel::PAPER.p_max_n);
    }
}
