//! Sampled-data analysis of the linearised thrust loop (docs/CONTROL.md):
//! the spectral radius of the closed loop at period h with a zero-order
//! hold and d samples of transport delay, for the printed law sampled and
//! for the 1 kHz design. Pure arithmetic, used by the docs and the tests.
//!
//! Both loops are written as their linear recursions and the spectral
//! radius is measured as the asymptotic growth rate of an impulse response
//! (renormalised every step, so any radius is representable): rho < 1 is
//! stability. Units: velocity in m/s, forces divided by the plant's J2.

/// The printed law sampled (SPEC §4): input filter u' = -kappa (u - alpha2),
/// alpha2 = -L J2 eta2 with L the static loop gain of eq. 26 (about 39 at
/// the paper's equilibrium), plant velocity pole p = exp(-J2 h / M).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PrintedLoop {
    /// Period h [s].
    pub h: f64,
    /// Filter rate kappa (= c3 for the printed gains) [1/s].
    pub kappa: f64,
    /// Static loop gain L = K / J2 of alpha2 = -K eta2.
    pub loop_gain: f64,
    /// Transport delay [samples].
    pub delay: u32,
    /// J2 / M [1/s] (about 1e4 for the paper's shield).
    pub plant_rate: f64,
    /// Step the filter exactly instead of by forward Euler.
    pub exact_filter: bool,
}

/// The 1 kHz design (docs/CONTROL.md §3): load observer, eq. 26 with the
/// observer's d_hat and the nominal friction terms, exact filter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DesignLoop {
    /// Period h [s].
    pub h: f64,
    /// True transport delay [samples].
    pub delay: u32,
    /// Delay the observer assumes [samples].
    pub observer_delay: u32,
    /// Observer bandwidth [rad/s].
    pub observer_bw: f64,
    /// Filter rate kappa ~ c3 [1/s].
    pub kappa: f64,
    /// Velocity gain of eq. 26 over the nominal J2n: K / J2n (c2 / J2n
    /// plus the barrier and RBF terms at eta2 = 0).
    pub k_over_j2n: f64,
    /// c1' = c1 + theta1 S1/(2a^2) + 1/(2b^2) [1/s].
    pub c1_eff: f64,
    /// Model scale J2n / J2 (the controller's viscous friction is wrong by it).
    pub model_scale: f64,
    /// J2 / M [1/s].
    pub plant_rate: f64,
}

/// Growth rate of a linear recursion `step` over `n` steps from `x0`.
fn growth<const N: usize>(
    mut x: [f64; N],
    n: usize,
    mut step: impl FnMut(&[f64; N]) -> [f64; N],
) -> f64 {
    let norm = |v: &[f64; N]| v.iter().map(|a| a * a).sum::<f64>().sqrt();
    let mut log_sum = 0.0;
    let warm = n / 2;
    for k in 0..n {
        x = step(&x);
        let s = norm(&x);
        if s == 0.0 || !s.is_finite() {
            return if s == 0.0 { 0.0 } else { f64::INFINITY };
        }
        for v in &mut x {
            *v /= s;
        }
        if k >= warm {
            log_sum += s.ln();
        }
    }
    (log_sum / (n - warm) as f64).exp()
}

/// Ring-buffer length for the delay lines.
const LINE: usize = 8;

impl PrintedLoop {
    /// Spectral radius of the loop (< 1: stable).
    pub fn radius(&self) -> f64 {
        let p = (-self.plant_rate * self.h).exp();
        let a = if self.exact_filter {
            -(-self.kappa * self.h).exp_m1()
        } else {
            self.kappa * self.h
        };
        let d = (self.delay as usize).min(LINE - 1);
        let l = self.loop_gain;
        // state: [y, u, sent[0..LINE]] with y = J2 x2 [N], u the filter state.
        let mut x0 = [0.0; LINE + 2];
        x0[0] = 1.0;
        x0[1] = 0.3;
        growth(x0, 6000, |s| {
            let y = s[0];
            let u = s[1];
            // sent[k] = u[k]; the plant sees sent[k - d].
            let mut n = *s;
            for i in (1..LINE).rev() {
                n[2 + i] = s[2 + i - 1];
            }
            n[2] = u;
            let applied = n[2 + d];
            n[0] = p * y + (1.0 - p) * applied;
            n[1] = u - a * (u + l * y);
            n
        })
    }
}

impl DesignLoop {
    /// Spectral radius of the loop (< 1: stable).
    pub fn radius(&self) -> f64 {
        let p = (-self.plant_rate * self.h).exp();
        let beta = -(-self.observer_bw * self.h).exp_m1();
        let q = (-self.kappa * self.h).exp();
        let s_n = self.model_scale;
        let k = self.k_over_j2n * s_n;
        let d = (self.delay as usize).min(LINE - 2);
        let da = (self.observer_delay as usize).min(LINE - 2);
        let h = self.h;
        let c1 = self.c1_eff;
        // state: [x2, e1, w_hat, u, sent[0..LINE]]
        let mut x0 = [0.0; LINE + 4];
        x0[0] = 1e-3;
        x0[1] = 1e-5;
        x0[2] = 0.2;
        x0[3] = -0.1;
        growth(x0, 8000, |s| {
            let (x2, e1, w_hat, u) = (s[0], s[1], s[2], s[3]);
            let sent = |i: usize| s[4 + i]; // sent(i) = command of i ticks ago
            // Tick k: the observer sees the thrust that acted over the last
            // period as it assumes it (sent da+1 ticks ago, before this tick's).
            let w_raw = sent(da) - s_n * x2;
            let w_hat_n = w_hat + beta * (w_raw - w_hat);
            let alpha2 = w_hat_n + s_n * x2 - k * (x2 + c1 * e1);
            let out = u; // strictly proper: this tick's command is the filter state
            let u_n = alpha2 + (u - alpha2) * q;
            let mut n = *s;
            for i in (1..LINE).rev() {
                n[4 + i] = s[4 + i - 1];
            }
            n[4] = out;
            let applied = n[4 + d];
            // plant over the period (velocity pole p, exact for the hold)
            let x2_n = p * x2 + (1.0 - p) * applied;
            let x2_mean = applied + (x2 - applied) * (1.0 - p) / (self.plant_rate * h).max(1e-300);
            n[0] = x2_n;
            n[1] = e1 + h * x2_mean;
            n[2] = w_hat_n;
            n[3] = u_n;
            n
        })
    }
}

/// Largest period [s] at which the printed loop is stable, by bisection
/// over h in [h_lo, h_hi] (the loop is assumed stable at h_lo).
pub fn printed_period_limit(mut l: PrintedLoop, h_lo: f64, h_hi: f64) -> f64 {
    let (mut lo, mut hi) = (h_lo, h_hi);
    for _ in 0..50 {
        let mid = (lo * hi).sqrt();
        l.h = mid;
        if l.radius() < 1.0 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    lo
}

#[cfg(test)]
mod tests {
    use super::*;

    const PAPER_RATE: f64 = 4.1e9 / 4.0e5;

    fn printed(h: f64, kappa: f64, delay: u32) -> PrintedLoop {
        PrintedLoop {
            h,
            kappa,
            loop_gain: 39.4,
            delay,
            plant_rate: PAPER_RATE,
            exact_filter: false,
        }
    }

    #[test]
    fn static_plant_limit_is_kappa_h_l_below_one() {
        // p = 0 (h >> M/J2), no delay: z^2 - (1 - a) z + a L = 0, stable iff a L < 1.
        let mut l = printed(1e-3, 0.0, 0);
        l.plant_rate = 1e9;
        l.kappa = 0.99 / 39.4 / 1e-3;
        assert!(l.radius() < 1.0);
        l.kappa = 1.01 / 39.4 / 1e-3;
        assert!(l.radius() > 1.0);
    }

    #[test]
    fn design_loop_is_stable_over_the_envelope() {
        for delay in 1..=3 {
            for s in [0.7, 1.0, 1.3] {
                let l = DesignLoop {
                    h: 1e-3,
                    delay,
                    observer_delay: 1,
                    observer_bw: 100.0,
                    kappa: 100.0,
                    k_over_j2n: 1.0,
                    c1_eff: 20.56,
                    model_scale: s,
                    plant_rate: PAPER_RATE,
                };
                let r = l.radius();
                assert!(r < 0.99, "delay {delay} scale {s}: {r}");
            }
        }
    }
}

#[cfg(test)]
mod predictions {
    use super::*;

    const PAPER_RATE: f64 = 4.1e9 / 4.0e5;

    /// The numbers quoted in docs/CONTROL.md (run with --nocapture).
    #[test]
    fn print_predictions() {
        for (exact, name) in [(false, "euler"), (true, "exact")] {
            for delay in 0..=1 {
                let l = PrintedLoop {
                    h: 1e-6,
                    kappa: 500.0,
                    loop_gain: 39.4,
                    delay,
                    plant_rate: PAPER_RATE,
                    exact_filter: exact,
                };
                let hmax = printed_period_limit(l, 1e-6, 1e-2);
                eprintln!(
                    "printed c3=500 L=39.4 {name} delay {delay}: h_max {:.1} us",
                    hmax * 1e6
                );
            }
        }
        for delay in 0..=3 {
            // at 1 ms: largest kappa h
            let (mut lo, mut hi) = (1e-4f64, 1.0f64);
            for _ in 0..50 {
                let mid = (lo * hi).sqrt();
                let l = PrintedLoop {
                    h: 1e-3,
                    kappa: mid / 1e-3,
                    loop_gain: 39.4,
                    delay,
                    plant_rate: PAPER_RATE,
                    exact_filter: false,
                };
                if l.radius() < 1.0 {
                    lo = mid;
                } else {
                    hi = mid;
                }
            }
            eprintln!("printed L=39.4 at 1 ms delay {delay}: c3 h limit {lo:.4}");
        }
        let base = DesignLoop {
            h: 1e-3,
            delay: 1,
            observer_delay: 1,
            observer_bw: 100.0,
            kappa: 100.0,
            k_over_j2n: 1.0,
            c1_eff: 20.56,
            model_scale: 1.0,
            plant_rate: PAPER_RATE,
        };
        for delay in 1..=8 {
            for s in [0.7, 1.0, 1.3] {
                let r = DesignLoop {
                    delay,
                    model_scale: s,
                    ..base
                }
                .radius();
                eprintln!("design delay {delay} scale {s}: rho {r:.4}");
            }
        }
        for k in [0.5, 1.0, 1.5, 1.9, 2.0, 2.1] {
            for delay in [1, 3] {
                let r = DesignLoop {
                    k_over_j2n: k,
                    delay,
                    ..base
                }
                .radius();
                eprintln!("design K/J2n {k} delay {delay}: rho {r:.4}");
            }
        }
        for c1 in [
            20.56, 50.0, 100.0, 105.56, 150.0, 200.0, 210.0, 220.0, 230.0, 240.0, 250.0, 300.0,
        ] {
            for delay in [1, 3] {
                let r = DesignLoop {
                    c1_eff: c1,
                    delay,
                    ..base
                }
                .radius();
                eprintln!("design c1' {c1} delay {delay}: rho {r:.4}");
            }
        }
        for bw in [100.0, 300.0, 1000.0, 3000.0] {
            for delay in [1, 3] {
                let r = DesignLoop {
                    observer_bw: bw,
                    delay,
                    ..base
                }
                .radius();
                eprintln!("design observer {bw} delay {delay}: rho {r:.4}");
            }
        }
    }
}
