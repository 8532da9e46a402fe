//! Time stepping of the plant over a zero-order-hold thrust interval.
//!
//! The plant is stiff (J2/M ~ 1e4 1/s): explicit RK4 needs substeps of at
//! most ~100 us and diverges beyond ~270 us. [`ExponentialStep`] solves the
//! velocity equation exactly for coefficients frozen over a substep and the
//! bristle equation exponentially, so it is A-stable and accurate at one
//! substep per millisecond. [`Rk4`] is kept as the independent cross-check.
//!
//! One [`ExponentialStep`] substep: a predictor with the friction of the
//! start state gives the mean velocity; the bristle rate k = sigma0 |v| / g(v)
//! at that velocity is frozen over the substep (one `exp` of the Stribeck
//! curve and one of k h / 2 per substep); the corrector takes the friction
//! at mid-step; the next substep's predictor starts from the same k. The
//! errors against RK4 at 2 us substeps are in the tests below (SPEC §1).

use crate::load::LoadProfile;
use crate::model::{PlantParams, PlantState};

/// Advances the plant over `dt` seconds from time `t` with thrust `f_u` held.
pub trait Integrator {
    /// Step `state` from `t` to `t + dt` under constant thrust `f_u` [N],
    /// against the constant load `p.earth_pressure_n`.
    fn advance(&self, p: &PlantParams, t: f64, state: &mut PlantState, f_u: f64, dt: f64);

    /// Same against the time-varying load F(t) of `load` (evaluated at the
    /// middle of each substep; `p.earth_pressure_n` is not used).
    fn advance_loaded(
        &self,
        p: &PlantParams,
        load: &LoadProfile,
        t: f64,
        state: &mut PlantState,
        f_u: f64,
        dt: f64,
    );
}

/// Exponential (exponential-Euler, predictor-corrector) stepping with a
/// fixed number of equal substeps per call.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExponentialStep {
    /// Substeps per `advance` call (>= 1).
    pub substeps: u32,
}

impl Default for ExponentialStep {
    fn default() -> Self {
        Self { substeps: 1 }
    }
}

/// Below this [`decay_and_phi`] takes (1 - exp(-y))/y from its series.
const PHI_SERIES_BELOW: f64 = 1e-2;

/// exp(-y) and phi(y) = (1 - exp(-y)) / y for y >= 0, from one `exp`.
///
/// Above [`PHI_SERIES_BELOW`] phi is formed from the exponential: 1 - exp(-y)
/// loses at most half an ulp of 1 (1.1e-16) to cancellation, so phi's
/// relative error stays below 1.2e-14 (the integrator's own error is 1e-8
/// of the state, the tests below). Below it the series to y^5 is used
/// (truncation y^6/5040 < 2e-16, within 6e-16 with its roundings). `expm1`
/// would give phi to an ulp, but costs about twice an `exp` in glibc, and
/// the plant's substeps make most of a simulated tick's cost.
#[inline]
fn decay_and_phi(y: f64) -> (f64, f64) {
    let decay = (-y).exp();
    let phi = if y < PHI_SERIES_BELOW {
        // 1 - y/2 + y^2/6 - y^3/24 + y^4/120 - y^5/720, in Horner form.
        1.0 - y / 2.0 * (1.0 - y / 3.0 * (1.0 - y / 4.0 * (1.0 - y / 5.0 * (1.0 - y / 6.0))))
    } else {
        (1.0 - decay) / y
    };
    (decay, phi)
}

/// The coefficients of the velocity equation x2' = (a - j2 x2)/m over one
/// substep of length h that depend on time only (through m(t)): the
/// predictor and the corrector of a substep share them, so their
/// exponentials are evaluated once per substep, not once per update.
#[derive(Debug, Clone, Copy)]
struct VelocityDecay {
    /// 1 / j2.
    inv_j2: f64,
    h: f64,
    /// 1 / h.
    inv_h: f64,
    /// exp(-y), y = j2 h / m.
    decay: f64,
    /// (1 - exp(-y)) / y.
    phi: f64,
}

impl VelocityDecay {
    #[inline]
    fn new(j2: f64, m: f64, h: f64) -> Self {
        let (decay, phi) = decay_and_phi(j2 / m * h);
        Self {
            inv_j2: 1.0 / j2,
            h,
            inv_h: 1.0 / h,
            decay,
            phi,
        }
    }

    /// Exact solution of x2' = (a - j2 x2)/m over h: returns (delta x1, x2(h)).
    #[inline]
    fn update(&self, x2_0: f64, a: f64) -> (f64, f64) {
        let x_inf = a * self.inv_j2;
        let x2_end = x_inf + (x2_0 - x_inf) * self.decay;
        // integral of x2 over the step: x_inf h + (x2_0 - x_inf) (1 - e^-y)/lambda
        let dx1 = x_inf * self.h + (x2_0 - x_inf) * self.h * self.phi;
        (dx1, x2_end)
    }
}

/// The bristle rate k = sigma0 |x̄| / g(x̄) of z' = x2 - k z at the mean
/// velocity x̄ (J1 = sigma0 - sigma1 k shares it).
#[inline]
fn bristle_rate(p: &PlantParams, xbar: f64) -> f64 {
    p.sigma0_n_per_m * xbar.abs() / p.g(xbar)
}

/// Longest stretch of plant time over which [`ExponentialStep`] holds the
/// mass M(t) at its value in the stretch's middle [s]. M only sets how fast
/// the velocity relaxes to (F_u - F - J1 z)/J2, not where to, and it changes
/// by |amplitude * omega| at most (the paper's: 5e4 kg/s, 1.25e-4 of M per
/// ms): evaluating it, and the exponential of J2 h / M, once per 1 ms
/// instead of once per substep leaves the error against a fine RK4
/// reference unchanged (the tests below) and takes a `cos` and an `exp`
/// out of every substep but one per millisecond.
pub const MASS_HOLD_S: f64 = 1e-3;

impl ExponentialStep {
    #[inline]
    fn substep(
        p: &PlantParams,
        v: &VelocityDecay,
        s: &mut PlantState,
        f_u: f64,
        f_load: f64,
        j1_start: f64,
    ) -> f64 {
        let h = v.h;
        let drive = f_u - f_load;
        // Predictor: the friction at the start gives the mean velocity over
        // the substep.
        let (dx1_p, _) = v.update(s.x2, drive - j1_start * s.z);
        // The bristle rate at that mean velocity is frozen over the whole
        // substep: it gives the bristle state at mid-step, the corrector's
        // J1 = sigma0 - sigma1 k, the bristle state at the end, and the next
        // substep's predictor J1. (The half step's mean velocity
        // (0.5 dx1_p)/(0.5 h) is the whole step's.)
        let k = bristle_rate(p, dx1_p * v.inv_h);
        let (decay_half, phi_half) = decay_and_phi(0.5 * k * h);
        let z_mid = s.z * decay_half + 0.5 * dx1_p * phi_half;
        let j1 = p.sigma0_n_per_m - p.sigma1_n_s_per_m * k;
        // Corrector: the friction at mid-step.
        let (dx1, x2_end) = v.update(s.x2, drive - j1 * z_mid);
        // The whole step with the same rate, from the half step's
        // exponential: exp(-y) = exp(-y/2)^2 and
        // phi(y) = phi(y/2) (1 + exp(-y/2)) / 2, exactly.
        let phi = phi_half * 0.5 * (1.0 + decay_half);
        s.z = s.z * (decay_half * decay_half) + dx1 * phi;
        s.x1 += dx1;
        s.x2 = x2_end;
        j1
    }

    /// `advance` against the load `f_load(t)`, evaluated once per substep at
    /// its middle: the one loop behind both trait methods, and what a caller
    /// with its own [`crate::LoadSampler`] uses.
    #[inline]
    pub fn advance_with(
        &self,
        p: &PlantParams,
        t: f64,
        state: &mut PlantState,
        f_u: f64,
        dt: f64,
        f_load: impl FnMut(f64) -> f64,
    ) {
        self.advance_with_mass(p, t, state, f_u, dt, f_load, |t| p.mass(t));
    }

    /// [`Self::advance_with`] with the mass M(t) taken from `mass` (the
    /// plant's own, or a probe of the times it is asked at).
    #[inline]
    #[allow(clippy::too_many_arguments)]
    fn advance_with_mass(
        &self,
        p: &PlantParams,
        t: f64,
        state: &mut PlantState,
        f_u: f64,
        dt: f64,
        mut f_load: impl FnMut(f64) -> f64,
        mut mass: impl FnMut(f64) -> f64,
    ) {
        let n = self.substeps.max(1);
        let h = dt / f64::from(n);
        // Substeps that share one mass: those within MASS_HOLD_S (the
        // small tolerance keeps 1 ms / 0.25 ms at 4 where the quotient
        // rounds below it).
        let per_mass = ((MASS_HOLD_S / h + 1e-9) as u32).clamp(1, n);
        let mut j1 = p.j1(state.x2);
        for first in (0..n).step_by(per_mass as usize) {
            let group = per_mass.min(n - first);
            let mid = t + (f64::from(first) + 0.5 * f64::from(group)) * h;
            let v = VelocityDecay::new(p.j2(), mass(mid), h);
            for i in first..first + group {
                let ts = t + f64::from(i) * h;
                j1 = Self::substep(p, &v, state, f_u, f_load(ts + 0.5 * h), j1);
            }
        }
    }
}

impl Integrator for ExponentialStep {
    fn advance(&self, p: &PlantParams, t: f64, state: &mut PlantState, f_u: f64, dt: f64) {
        self.advance_with(p, t, state, f_u, dt, |_| p.earth_pressure_n);
    }

    fn advance_loaded(
        &self,
        p: &PlantParams,
        load: &LoadProfile,
        t: f64,
        state: &mut PlantState,
        f_u: f64,
        dt: f64,
    ) {
        self.advance_with(p, t, state, f_u, dt, |t| load.at(t));
    }
}

/// Classic fourth-order Runge-Kutta with substeps no longer than
/// `max_substep_s` (keep it <= 1e-4 s: the plant is stiff).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rk4 {
    /// Longest substep [s].
    pub max_substep_s: f64,
}

impl Rk4 {
    #[inline]
    fn substep(
        p: &PlantParams,
        load: Option<&LoadProfile>,
        t: f64,
        s: &mut PlantState,
        f_u: f64,
        h: f64,
    ) {
        let f = |t: f64| load.map_or(p.earth_pressure_n, |l| l.at(t));
        let add = |a: &PlantState, k: &PlantState, c: f64| PlantState {
            x1: a.x1 + c * k.x1,
            x2: a.x2 + c * k.x2,
            z: a.z + c * k.z,
        };
        // k2 and k3 share their time, so M and F are evaluated once for
        // both. (k4's t + h is not reused for the next substep's k1: that
        // one starts at t0 + (i + 1) h, which rounds differently.)
        let t_mid = t + 0.5 * h;
        let (m_mid, f_mid) = (p.mass(t_mid), f(t_mid));
        let k1 = p.derivative_loaded(t, s, f_u, f(t));
        let k2 = p.derivative_with_mass(m_mid, &add(s, &k1, 0.5 * h), f_u, f_mid);
        let k3 = p.derivative_with_mass(m_mid, &add(s, &k2, 0.5 * h), f_u, f_mid);
        let k4 = p.derivative_loaded(t + h, &add(s, &k3, h), f_u, f(t + h));
        s.x1 += h / 6.0 * (k1.x1 + 2.0 * k2.x1 + 2.0 * k3.x1 + k4.x1);
        s.x2 += h / 6.0 * (k1.x2 + 2.0 * k2.x2 + 2.0 * k3.x2 + k4.x2);
        s.z += h / 6.0 * (k1.z + 2.0 * k2.z + 2.0 * k3.z + k4.z);
    }
}

impl Integrator for Rk4 {
    fn advance(&self, p: &PlantParams, t: f64, state: &mut PlantState, f_u: f64, dt: f64) {
        let n = (dt / self.max_substep_s).ceil().max(1.0) as u64;
        let h = dt / n as f64;
        for i in 0..n {
            Self::substep(p, None, t + i as f64 * h, state, f_u, h);
        }
    }

    fn advance_loaded(
        &self,
        p: &PlantParams,
        load: &LoadProfile,
        t: f64,
        state: &mut PlantState,
        f_u: f64,
        dt: f64,
    ) {
        let n = (dt / self.max_substep_s).ceil().max(1.0) as u64;
        let h = dt / n as f64;
        for i in 0..n {
            Self::substep(p, Some(load), t + i as f64 * h, state, f_u, h);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const P: PlantParams = PlantParams::PAPER;

    /// A thrust schedule that visits start-up, steady advance, the Stribeck
    /// region, a push-back (x2 < 0) and a stop, held piecewise constant.
    fn thrust_profile(t: f64) -> f64 {
        let steady = P.steady_thrust(1e-3);
        match t {
            t if t < 0.5 => 7.77e6, // start from rest: stiction holds
            t if t < 3.0 => steady, // break away, advance at ~1 mm/s
            t if t < 4.0 => P.earth_pressure_n + P.fc_n + P.sigma2_n_s_per_m * 2e-4, // Stribeck region
            t if t < 5.0 => 6.0e6,              // earth pressure pushes back
            t if t < 6.0 => P.earth_pressure_n, // balanced: the shield stops
            t if t < 7.0 => 1.28e7,             // full thrust
            _ => 0.0,                           // thrust removed
        }
    }

    fn run(
        integ: &dyn Integrator,
        dt: f64,
        t_end: f64,
        mut on_tick: impl FnMut(usize, &PlantState),
    ) {
        let mut s = PlantState::default();
        let n = (t_end / dt).round() as usize;
        for k in 0..n {
            let t = k as f64 * dt;
            integ.advance(&P, t, &mut s, thrust_profile(t), dt);
            on_tick(k, &s);
        }
    }

    /// Reference: RK4 at 2 us substeps, sampled every 1 ms.
    fn reference(t_end: f64) -> Vec<PlantState> {
        let mut out = Vec::new();
        run(
            &Rk4 {
                max_substep_s: 2e-6,
            },
            1e-3,
            t_end,
            |_, s| out.push(*s),
        );
        out
    }

    fn max_errors(integ: &dyn Integrator, reference: &[PlantState]) -> (f64, f64, f64) {
        let (mut e1, mut e2, mut ez) = (0.0f64, 0.0f64, 0.0f64);
        run(integ, 1e-3, reference.len() as f64 * 1e-3, |k, s| {
            let r = reference[k];
            e1 = e1.max((s.x1 - r.x1).abs());
            e2 = e2.max((s.x2 - r.x2).abs());
            ez = ez.max((s.z - r.z).abs());
        });
        (e1, e2, ez)
    }

    #[test]
    fn exponential_step_matches_fine_reference_at_one_step_per_ms() {
        let reference = reference(8.0);
        // The profile must really visit the regimes it claims to.
        assert!(reference.iter().any(|s| s.x2 > 9e-4));
        assert!(reference.iter().any(|s| s.x2 < -1e-4), "no push-back");
        assert!(
            reference
                .iter()
                .any(|s| s.x2.abs() < 3e-4 && s.x2.abs() > 1e-4)
        );
        let (e1, e2, ez) = max_errors(&ExponentialStep { substeps: 1 }, &reference);
        eprintln!("exponential 1/ms: max |dx1| {e1:.3e} m, |dx2| {e2:.3e} m/s, |dz| {ez:.3e} m");
        // SPEC §1: about 3e-7 m/s worst at one step per ms, 2e-8 m/s at
        // 250 us (measured here: 1.7e-7 m/s, 3.0e-8 m, 2.3e-8 m/s).
        assert!(e2 < 3e-7, "velocity error {e2:.3e} m/s");
        assert!(e1 < 6e-8, "displacement error {e1:.3e} m");
        let (_, e2_4, _) = max_errors(&ExponentialStep { substeps: 4 }, &reference);
        eprintln!("exponential 4/ms: max |dx2| {e2_4:.3e} m/s");
        assert!(e2_4 < 4e-8, "velocity error at 4 substeps {e2_4:.3e} m/s");
        assert!(e2_4 < e2, "refinement must reduce the error");
    }

    #[test]
    fn rk4_converges_to_the_same_reference() {
        let reference = reference(2.0);
        let (_, e2, _) = max_errors(
            &Rk4 {
                max_substep_s: 2e-5,
            },
            &reference,
        );
        assert!(e2 < 1e-8, "{e2:.3e}");
    }

    #[test]
    fn rk4_is_unstable_at_one_step_per_ms_but_exponential_is_not() {
        let mut s = PlantState::default();
        Rk4 {
            max_substep_s: 1e-3,
        }
        .advance(&P, 0.0, &mut s, 1.2e7, 0.02);
        assert!(
            !s.is_finite() || s.x2.abs() > 1.0,
            "RK4 at 1 ms should blow up: {s:?}"
        );
        let mut s = PlantState::default();
        for k in 0..20_000 {
            ExponentialStep::default().advance(&P, k as f64 * 1e-3, &mut s, 1.2e7, 1e-3);
            assert!(s.is_finite() && s.x2.abs() < 0.01);
        }
    }

    #[test]
    fn loaded_stepping_matches_a_fine_reference_and_the_constant_case() {
        use crate::load::{LoadRamp, LoadStep};
        let load = LoadProfile::new(
            7.0e6,
            &[LoadStep {
                t_s: 0.3,
                delta_n: 1.5e6,
            }],
            &[LoadRamp {
                t_s: 0.6,
                duration_s: 0.5,
                delta_n: -2e6,
            }],
            2e5,
            3,
        )
        .unwrap();
        let f = P.steady_thrust(1e-3);
        let (mut a, mut b) = (PlantState::default(), PlantState::default());
        let fine = Rk4 {
            max_substep_s: 2e-6,
        };
        let mut worst = 0.0f64;
        for k in 0..1500 {
            let t = k as f64 * 1e-3;
            ExponentialStep { substeps: 4 }.advance_loaded(&P, &load, t, &mut a, f, 1e-3);
            fine.advance_loaded(&P, &load, t, &mut b, f, 1e-3);
            worst = worst.max((a.x2 - b.x2).abs());
        }
        // The break-away at t = 0 dominates (as in the unloaded test).
        assert!(worst < 3e-6, "{worst:.3e}");
        // A constant profile reproduces `advance` bit for bit.
        let c = LoadProfile::constant(P.earth_pressure_n);
        let (mut a, mut b) = (PlantState::default(), PlantState::default());
        for k in 0..100 {
            let t = k as f64 * 1e-3;
            ExponentialStep::default().advance(&P, t, &mut a, f, 1e-3);
            ExponentialStep::default().advance_loaded(&P, &c, t, &mut b, f, 1e-3);
        }
        assert_eq!(a, b);
    }

    #[test]
    fn steady_state_velocity_is_reached() {
        let s = PlantState {
            x1: 0.0,
            x2: 1e-3,
            z: P.g(1e-3) / P.sigma0_n_per_m,
        };
        let f = P.steady_thrust(1e-3);
        let start = s;
        for substeps in [1, 4] {
            let mut s = start;
            for k in 0..1000 {
                ExponentialStep { substeps }.advance(&P, k as f64 * 1e-3, &mut s, f, 1e-3);
            }
            // The exact steady state of the scheme (z' = 0 and x2' = 0 make
            // J1 z + J2 x2 = g + sigma2 x2 whatever the substep): only
            // rounding is left.
            assert!((s.x2 - 1e-3).abs() < 1e-15, "{substeps}: {}", s.x2);
            let z = P.g(1e-3) / P.sigma0_n_per_m;
            assert!((s.z - z).abs() < 1e-15, "{substeps}: {}", s.z);
        }
    }

    #[test]
    fn decay_and_phi_are_exp_and_the_expm1_quotient() {
        assert_eq!(decay_and_phi(0.0), (1.0, 1.0));
        // From the bound on, phi is the quotient of the exponential.
        let y = PHI_SERIES_BELOW;
        assert_eq!(
            decay_and_phi(y).1.to_bits(),
            ((1.0 - (-y).exp()) / y).to_bits()
        );
        for y in [
            1e-300, 1e-12, 1e-9, 1e-8, 1e-6, 1e-4, 1e-3, 3e-3, 0.005, 0.0099, 0.01, 0.0101, 0.02,
            0.1, 0.18, 1.0, 2.56, 10.0, 40.0, 800.0,
        ] {
            let (decay, phi) = decay_and_phi(y);
            assert_eq!(decay.to_bits(), (-y).exp().to_bits(), "exp(-{y})");
            let want = -(-y).exp_m1() / y;
            // The series to y^5 below 0.01, the cancellation of 1 - e^-y
            // (at most 1.1e-16 / y relative) above.
            let tol = if y < PHI_SERIES_BELOW { 6e-16 } else { 1.2e-14 };
            assert!(
                (phi - want).abs() <= tol * want,
                "phi({y}) = {phi}, expm1 gives {want}"
            );
        }
    }

    #[test]
    fn the_mass_is_taken_once_per_millisecond_at_the_middle_of_its_substeps() {
        // (substeps, dt [s], times the mass is asked at, after t).
        let cases: [(u32, f64, &[f64]); 6] = [
            (4, 1e-3, &[0.5e-3]),
            (1, 1e-3, &[0.5e-3]),
            (6, 1.5e-3, &[0.5e-3, 1.25e-3]),
            (5, 1.02e-3, &[0.408e-3, 0.918e-3]),
            (8, 2e-3, &[0.5e-3, 1.5e-3]),
            (3, 1e-2, &[1e-2 / 6.0, 0.5e-2, 2.5e-2 / 3.0]),
        ];
        let t0 = 3.25;
        for (substeps, dt, want) in cases {
            let mut asked = Vec::new();
            let mut loads = Vec::new();
            let mut s = PlantState {
                x1: 0.0,
                x2: 1e-3,
                z: P.g(1e-3) / P.sigma0_n_per_m,
            };
            ExponentialStep { substeps }.advance_with_mass(
                &P,
                t0,
                &mut s,
                P.steady_thrust(1e-3),
                dt,
                |t| {
                    loads.push(t - t0);
                    P.earth_pressure_n
                },
                |t| {
                    asked.push(t - t0);
                    P.mass(t)
                },
            );
            // The load at the middle of every substep.
            let h = dt / f64::from(substeps);
            assert_eq!(loads.len(), substeps as usize, "{substeps} over {dt}");
            for (i, l) in loads.iter().enumerate() {
                assert!((l - (i as f64 + 0.5) * h).abs() < 1e-12, "{loads:?}");
            }
            assert_eq!(asked.len(), want.len(), "{substeps} over {dt}: {asked:?}");
            for (a, w) in asked.iter().zip(want) {
                assert!((a - w).abs() < 1e-12, "{substeps} over {dt}: {asked:?}");
            }
            assert!(s.is_finite());
        }
    }
}
