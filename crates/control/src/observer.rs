//! Friction-state observer: a model copy of the LuGre bristle dynamics,
//! z_hat' = x2 - sigma0 |x2| z_hat / g(x2), driven by measured velocity.
//! A real machine cannot measure z; the law runs from (x1, x2) alone.

use crate::model::NominalModel;

/// Model-copy observer of the bristle deflection z [m].
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct FrictionObserver {
    z_hat: f64,
    x2_prev: Option<f64>,
}

impl FrictionObserver {
    /// Observer starting from z_hat = z0 [m].
    pub fn new(z0: f64) -> Self {
        Self {
            z_hat: z0,
            x2_prev: None,
        }
    }

    /// Current estimate z_hat [m].
    pub fn z_hat(&self) -> f64 {
        self.z_hat
    }

    /// Advance over dt with the newly measured velocity x2. The step is
    /// exponential (exact for x2 frozen at the interval's mean), so it is
    /// stable at any dt.
    pub fn update(&mut self, m: &NominalModel, x2: f64, dt: f64) -> f64 {
        let xbar = match self.x2_prev {
            Some(p) => 0.5 * (p + x2),
            None => x2,
        };
        self.x2_prev = Some(x2);
        if dt > 0.0 {
            let y = m.sigma0_n_per_m * xbar.abs() / m.g(xbar) * dt;
            let phi = if y < 1e-8 {
                1.0 - 0.5 * y
            } else {
                -(-y).exp_m1() / y
            };
            self.z_hat = self.z_hat * (-y).exp() + xbar * dt * phi;
        }
        self.z_hat
    }

    /// Forget the previous velocity sample (after a gap in the data).
    pub fn restart(&mut self) {
        self.x2_prev = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn converges_to_the_steady_bristle_state() {
        let m = NominalModel::PAPER;
        let mut o = FrictionObserver::new(0.0);
        for _ in 0..30_000 {
            o.update(&m, 1e-3, 1e-3);
        }
        let z_ss = m.g(1e-3) / m.sigma0_n_per_m;
        assert!(
            (o.z_hat() - z_ss).abs() < 1e-6 * z_ss,
            "{} {z_ss}",
            o.z_hat()
        );
    }

    #[test]
    fn stable_at_huge_steps() {
        let m = NominalModel::PAPER;
        let mut o = FrictionObserver::new(0.0);
        for _ in 0..100 {
            let z = o.update(&m, 0.5, 10.0);
            assert!(z.is_finite() && z.abs() < 1.0);
        }
    }
}
