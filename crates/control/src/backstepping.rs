//! The paper's adaptive finite-time backstepping law (eqs. 14-34) with RBF
//! approximators, barrier Lyapunov functions on eta2/eta3 and the auxiliary
//! input filter, written out exactly as SPEC §2 (every sign re-derived).
//!
//! Discretisation: the adaptive laws are integrated by forward Euler over
//! the `dt` passed in; the input filter by forward Euler (the paper's
//! continuous law sampled, [`FilterStep::Euler`]) or exactly for alpha2
//! held over the period ([`FilterStep::Exact`], stable at any c3 h). The
//! output of a tick is the filter state at the tick (strictly proper); the
//! unfiltered variant outputs alpha2 directly (paper Fig. 8).
//!
//! Sampled-data design options (docs/CONTROL.md; all off in
//! [`BacksteppingGains::PAPER`], which reproduces the paper bit for bit):
//! a load estimate from [`crate::load_observer`] enters eq. 26 through d_hat
//! (`d_hat = d_hat_adaptive + P_max/2 - F_hat`), the friction estimates
//! leak towards the nominal model instead of towards 0, and theta2 is
//! projected onto [0, theta2_max].

use nalgebra::SVector;

use crate::model::NominalModel;
use crate::rbf::RbfLayout;

/// Whether the auxiliary input filter u' = -c u + v is used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub enum InputFilter {
    /// u is the filter state (eqs. 28-34); F_u = u + P_max/2.
    Filtered,
    /// u = alpha2 (paper Fig. 8); F_u = alpha2 + P_max/2.
    Unfiltered,
}

/// How the input filter u' = -kappa (u - alpha2) is stepped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub enum FilterStep {
    /// Forward Euler (the paper's law sampled; unstable for kappa h > 2).
    Euler,
    /// Exact for alpha2 held: u <- alpha2 + (u - alpha2) exp(-kappa h).
    Exact,
}

/// What the leakage of the friction estimates (sigma0h, sigma1h, J2h)
/// pulls them towards.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub enum EstimatePrior {
    /// "- 2 theta": towards 0 (the printed law; they then estimate nothing).
    Zero,
    /// "- 2 (theta - theta_nominal)": towards the nominal model, from which
    /// they also start.
    Nominal,
}

/// Gains and design constants (SPEC §2; the paper's values in [`Self::PAPER`]).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct BacksteppingGains {
    /// Barrier on eta2, kb2 [m/s].
    pub kb2: f64,
    /// Barrier on eta3, kb3 [N].
    pub kb3: f64,
    /// RBF approximation constant a.
    pub a: f64,
    /// Young's-inequality constant b.
    pub b: f64,
    /// Filter constant c [1/s] (cancels in the closed loop, SPEC §2).
    pub c: f64,
    /// Position error gain c1 [1/s].
    pub c1: f64,
    /// Velocity error gain c2.
    pub c2: f64,
    /// Input filter gain c3 [1/s].
    pub c3: f64,
    /// Adaptation rates r1..r7.
    pub r: [f64; 7],
    /// Leakage of every adaptive law (the printed law uses 2) [1/s].
    pub leakage: f64,
    /// Bound on |M'(t)|, Md [kg/s].
    pub md_kg_per_s: f64,
    /// RBF centres and width.
    pub rbf: RbfLayout,
    /// Clamp the filter state to the thrust range (anti-windup).
    pub anti_windup: bool,
    /// Input-filter discretisation.
    pub filter_step: FilterStep,
    /// Upper bound of theta2 (projection; infinite in the printed law).
    pub theta2_max: f64,
    /// Leakage target of the friction estimates.
    pub estimate_prior: EstimatePrior,
}

impl BacksteppingGains {
    /// The printed gains (SPEC §2).
    pub const PAPER: BacksteppingGains = BacksteppingGains {
        kb2: 0.0012,
        kb3: 1e4,
        a: 0.1,
        b: 0.3,
        c: 50.0,
        c1: 100.0,
        c2: 100.0,
        c3: 500.0,
        r: [0.05; 7],
        leakage: 2.0,
        md_kg_per_s: 5e4,
        rbf: RbfLayout::PAPER,
        anti_windup: false,
        filter_step: FilterStep::Euler,
        theta2_max: f64::INFINITY,
        estimate_prior: EstimatePrior::Zero,
    };
}

/// Adaptive state of the law (all estimates start at 0, SPEC §2).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct BacksteppingState {
    /// RBF weight-norm estimate of step 1.
    pub theta1: f64,
    /// RBF weight-norm estimate of step 2.
    pub theta2: f64,
    /// RBF weight-norm estimate of step 3.
    pub theta3: f64,
    /// Estimate of the lumped disturbance d = P_max/2 - F [N].
    pub d_hat: f64,
    /// Estimate of sigma0 [N/m].
    pub sigma0_hat: f64,
    /// Estimate of sigma1 [N s/m].
    pub sigma1_hat: f64,
    /// Estimate of J2 [N s/m].
    pub j2_hat: f64,
    /// Filter state u = F_u - P_max/2 [N].
    pub u: f64,
}

impl BacksteppingState {
    /// True when every estimate and the filter state are finite.
    pub fn is_finite(&self) -> bool {
        [
            self.theta1,
            self.theta2,
            self.theta3,
            self.d_hat,
            self.sigma0_hat,
            self.sigma1_hat,
            self.j2_hat,
            self.u,
        ]
        .iter()
        .all(|v| v.is_finite())
    }
}

/// Every internal signal of one tick, for telemetry and tests.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct BacksteppingSignals {
    /// eta1 = e1 [m].
    pub eta1: f64,
    /// eta2 = e2 - alpha1 [m/s].
    pub eta2: f64,
    /// eta3 = u - alpha2 [N].
    pub eta3: f64,
    /// Virtual control alpha1 [m/s].
    pub alpha1: f64,
    /// Virtual control alpha2 [N].
    pub alpha2: f64,
    /// kb2^2 - eta2^2 (<= 0 means the barrier was crossed).
    pub d2: f64,
    /// Symmetric input u used this tick [N].
    pub u: f64,
    /// Thrust demand F_u = u + P_max/2 before any interlock [N].
    pub f_u: f64,
}

/// The backstepping controller.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Backstepping {
    gains: BacksteppingGains,
    model: NominalModel,
    filter: InputFilter,
    state: BacksteppingState,
    // Anti-windup range of the filter state u [N] (F_u in [f_min, P_max]
    // shifted by P_max/2); [-P_max/2, P_max/2] until told the actuator's.
    u_range: (f64, f64),
    /// Earth-pressure estimate fed into d_hat [N]; None: the printed law.
    load_feed_n: Option<f64>,
    /// Leakage targets of (sigma0h, sigma1h, J2h).
    prior: [f64; 3],
}

impl Backstepping {
    /// Law with zero initial estimates and initial thrust `f_u0_n` [N].
    pub fn new(
        gains: BacksteppingGains,
        model: NominalModel,
        filter: InputFilter,
        f_u0_n: f64,
    ) -> Self {
        let prior = match gains.estimate_prior {
            EstimatePrior::Zero => [0.0; 3],
            EstimatePrior::Nominal => [model.sigma0_n_per_m, model.sigma1_n_s_per_m, model.j2()],
        };
        let state = BacksteppingState {
            u: f_u0_n - 0.5 * model.p_max_n,
            sigma0_hat: prior[0],
            sigma1_hat: prior[1],
            j2_hat: prior[2],
            ..BacksteppingState::default()
        };
        let half_p = 0.5 * model.p_max_n;
        Self {
            gains,
            model,
            filter,
            state,
            u_range: (-half_p, half_p),
            load_feed_n: None,
            prior,
        }
    }

    /// Feed an earth-pressure estimate F_hat [N] into eq. 26 from the next
    /// tick on (d_hat = d_hat_adaptive + P_max/2 - F_hat); None or a
    /// non-finite value: the printed law.
    pub fn set_load_feed(&mut self, f_hat_n: Option<f64>) {
        self.load_feed_n = f_hat_n.filter(|f| f.is_finite());
    }

    /// The d_hat that enters eq. 26 this tick [N].
    pub fn d_hat_used(&self) -> f64 {
        match self.load_feed_n {
            Some(f) => self.state.d_hat + (0.5 * self.model.p_max_n - f),
            None => self.state.d_hat,
        }
    }

    /// Clamp the filter (anti-windup, when enabled) to the thrust range
    /// [f_min_n, p_max_n] [N] the interlock actuates, so the filter never
    /// winds into thrust that is never sent.
    pub fn with_thrust_range(mut self, f_min_n: f64, p_max_n: f64) -> Self {
        let half_p = 0.5 * self.model.p_max_n;
        self.u_range = (f_min_n - half_p, p_max_n - half_p);
        self
    }

    /// Re-start from the initial estimates of [`Self::new`] (SPEC §2's
    /// zeros, the friction estimates at their configured prior) with the
    /// filter at the thrust being actuated [N]: bumpless, and without the
    /// wind-up that the law may have gathered before a fault.
    pub fn reseed(&mut self, f_u_actuated_n: f64) {
        // The initial estimates of `new`: the friction estimates start at
        // (and leak towards) their prior, the rest at 0.
        self.state = BacksteppingState {
            sigma0_hat: self.prior[0],
            sigma1_hat: self.prior[1],
            j2_hat: self.prior[2],
            ..BacksteppingState::default()
        };
        self.reset_bumpless(f_u_actuated_n);
    }

    /// Adaptive state (estimates and filter).
    pub fn state(&self) -> &BacksteppingState {
        &self.state
    }

    /// Replace the adaptive state (used to roll back to the last good one).
    pub fn set_state(&mut self, s: BacksteppingState) {
        self.state = s;
    }

    /// Gains in use.
    pub fn gains(&self) -> &BacksteppingGains {
        &self.gains
    }

    /// Bumpless re-start: the filter continues from the thrust that is
    /// being actuated, so the next demand equals it.
    pub fn reset_bumpless(&mut self, f_u_actuated_n: f64) {
        self.state.u = f_u_actuated_n - 0.5 * self.model.p_max_n;
    }

    /// eta2 = e2 - alpha1 for the given data, without changing any state
    /// (barrier monitoring while the law is suspended).
    pub fn eta2(&self, x1: f64, x2: f64, x1d: f64, x2d: f64) -> f64 {
        let g = &self.gains;
        let eta1 = x1 - x1d;
        let s1 = g.rbf.energy(&SVector::<f64, 2>::from([x1, x1d]));
        let alpha1 = -g.c1 * eta1
            - eta1 * self.state.theta1 * s1 / (2.0 * g.a * g.a)
            - eta1 / (2.0 * g.b * g.b);
        x2 - x2d - alpha1
    }

    /// The law's signals and the time derivatives of its adaptive state at
    /// the given data (the continuous-time right-hand side; `u` of the
    /// returned rates is u' for the filtered law and alpha2 otherwise).
    pub fn evaluate(
        &self,
        x1: f64,
        x2: f64,
        z: f64,
        x1d: f64,
        x2d: f64,
    ) -> (BacksteppingSignals, BacksteppingState) {
        let (signals, rates, _) = self.evaluate_with_kappa(x1, x2, z, x1d, x2d);
        (signals, rates)
    }

    /// [`Self::evaluate`] and the filter rate kappa of u' = -kappa eta3 [1/s].
    fn evaluate_with_kappa(
        &self,
        x1: f64,
        x2: f64,
        z: f64,
        x1d: f64,
        x2d: f64,
    ) -> (BacksteppingSignals, BacksteppingState, f64) {
        let g = &self.gains;
        let st = self.state;
        let two_a2 = 2.0 * g.a * g.a;
        let two_b2 = 2.0 * g.b * g.b;
        let half_p = 0.5 * self.model.p_max_n;
        let gx = self.model.g(x2);

        // Step 1 (eqs. 14-20).
        let eta1 = x1 - x1d;
        let s1 = g.rbf.energy(&SVector::<f64, 2>::from([x1, x1d]));
        let alpha1 = -g.c1 * eta1 - eta1 * st.theta1 * s1 / two_a2 - eta1 / two_b2; // (19)

        // Step 2 (eqs. 21-27).
        let e2 = x2 - x2d;
        let eta2 = e2 - alpha1;
        let d2 = g.kb2 * g.kb2 - eta2 * eta2;
        let xi = eta2 / d2;
        let s2 = g
            .rbf
            .energy(&SVector::<f64, 5>::from([x1, x1d, st.theta1, x2, x2d]));
        let friction_comp =
            st.sigma0_hat * z - st.sigma0_hat * st.sigma1_hat * x2.abs() * z / gx + st.j2_hat * x2;
        let d_hat = self.d_hat_used();
        let alpha2 = -g.c2 * eta2
            - eta2 * st.theta2 * s2 / (two_a2 * d2)
            - eta2 / (two_b2 * d2)
            - g.md_kg_per_s * eta2 / 2.0
            - d_hat
            + friction_comp; // (26)

        // Step 3 (eqs. 28-34): the input filter.
        let u = match self.filter {
            InputFilter::Filtered => st.u,
            InputFilter::Unfiltered => alpha2,
        };
        let eta3 = u - alpha2;
        let d3 = g.kb3 * g.kb3 - eta3 * eta3;
        // d is unknown to the controller; its estimate stands in for it in Z3.
        let z3 = SVector::<f64, 11>::from([
            x1,
            x2,
            u,
            x1d,
            x2d,
            st.theta1,
            st.theta2,
            d_hat,
            st.sigma0_hat,
            st.sigma1_hat,
            st.j2_hat,
        ]);
        let s3 = g.rbf.energy(&z3);
        let v =
            -g.c3 * eta3 + g.c * u - eta3 * st.theta3 * s3 / (two_a2 * d3) - eta3 / (two_b2 * d3); // (33)
        let kappa = g.c3 + st.theta3 * s3 / (two_a2 * d3) + 1.0 / (two_b2 * d3);

        // Adaptive laws.
        let lk = g.leakage;
        let r = &g.r;
        let z_over_g = x2.abs() * z / gx;
        let rates = BacksteppingState {
            theta1: r[0] * eta1 * eta1 * s1 / two_a2 - lk * st.theta1, // (20)
            theta2: r[1] * eta2 * eta2 * s2 / (two_a2 * d2 * d2) - lk * st.theta2, // (27)
            d_hat: r[2] * xi - lk * st.d_hat,
            sigma0_hat: -r[3] * xi * (z - st.sigma1_hat * z_over_g)
                - lk * (st.sigma0_hat - self.prior[0]),
            sigma1_hat: r[4] * xi * z_over_g - lk * (st.sigma1_hat - self.prior[1]),
            j2_hat: -r[5] * xi * x2 - lk * (st.j2_hat - self.prior[2]),
            theta3: r[6] * eta3 * eta3 * s3 / (two_a2 * d3 * d3) - lk * st.theta3, // (34)
            u: match self.filter {
                InputFilter::Filtered => -g.c * st.u + v, // u' = -c u + v
                InputFilter::Unfiltered => alpha2,
            },
        };
        let signals = BacksteppingSignals {
            eta1,
            eta2,
            eta3,
            alpha1,
            alpha2,
            d2,
            u,
            f_u: u + half_p,
        };
        (signals, rates, kappa)
    }

    /// One tick: measured x1 [m], x2 [m/s], friction state z [m] (observer
    /// or truth), reference x1d [m], x2d [m/s], integration step dt [s].
    /// Forward Euler on the adaptive laws and the filter.
    pub fn step(
        &mut self,
        x1: f64,
        x2: f64,
        z: f64,
        x1d: f64,
        x2d: f64,
        dt: f64,
    ) -> BacksteppingSignals {
        let (signals, rate, kappa) = self.evaluate_with_kappa(x1, x2, z, x1d, x2d);
        let st = &mut self.state;
        st.theta1 += dt * rate.theta1;
        st.theta2 += dt * rate.theta2;
        // Projection (a no-op for the printed law's infinite bound).
        st.theta2 = st.theta2.min(self.gains.theta2_max);
        st.theta3 += dt * rate.theta3;
        st.d_hat += dt * rate.d_hat;
        st.sigma0_hat += dt * rate.sigma0_hat;
        st.sigma1_hat += dt * rate.sigma1_hat;
        st.j2_hat += dt * rate.j2_hat;
        match self.filter {
            InputFilter::Filtered => {
                match self.gains.filter_step {
                    FilterStep::Euler => st.u += dt * rate.u,
                    FilterStep::Exact => {
                        // eta3 = u - alpha2 decays as exp(-kappa t) while
                        // alpha2 is held (kappa < 0 only past the eta3
                        // barrier, where the term has no meaning: hold).
                        let decay = (-kappa.max(0.0) * dt).exp();
                        st.u = signals.alpha2 + signals.eta3 * decay;
                    }
                }
                if self.gains.anti_windup {
                    st.u = st.u.clamp(self.u_range.0, self.u_range.1);
                }
            }
            InputFilter::Unfiltered => st.u = rate.u,
        }
        signals
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn law(filter: InputFilter) -> Backstepping {
        Backstepping::new(
            BacksteppingGains::PAPER,
            NominalModel::PAPER,
            filter,
            7.77e6,
        )
    }

    #[test]
    fn first_tick_matches_hand_computation() {
        let mut l = law(InputFilter::Filtered);
        let s = l.step(0.0, 0.0, 0.0, 0.0, 1e-3, 2e-5);
        // eta1 = 0 -> alpha1 = 0, eta2 = -x2d
        assert_eq!(s.alpha1, 0.0);
        assert_eq!(s.eta2, -1e-3);
        assert!((s.eta2.abs() / 0.0012 - 0.8333).abs() < 1e-3);
        // filter output is the initial thrust
        assert_eq!(s.f_u, 7.77e6);
        // eta3 = u - alpha2, u = 7.77e6 - 6.4e6 = 1.37e6
        let d2 = 0.0012f64.powi(2) - 1e-6;
        let alpha2 = 100.0 * 1e-3 + 1e-3 / (2.0 * 0.09 * d2) + 5e4 * 1e-3 / 2.0;
        assert!(
            (s.alpha2 - alpha2).abs() < 1e-9 * alpha2,
            "{} {}",
            s.alpha2,
            alpha2
        );
        assert!((s.eta3 - (1.37e6 - alpha2)).abs() < 1e-3);
    }

    /// A re-seed returns to the estimates `new` starts from, including a
    /// nominal prior of the friction estimates (re-seeding them to 0 made
    /// the law leave its barrier after a take-over at f_min against 9 MN).
    #[test]
    fn reseed_restores_the_initial_estimates_of_new() {
        let gains = BacksteppingGains {
            estimate_prior: EstimatePrior::Nominal,
            ..BacksteppingGains::PAPER
        };
        let fresh = Backstepping::new(gains, NominalModel::PAPER, InputFilter::Filtered, 7.77e6);
        let mut l = fresh;
        for _ in 0..50 {
            l.step(0.0, 0.0, 0.0, 0.0, 1e-3, 1e-3);
        }
        assert_ne!(l.state(), fresh.state());
        l.reseed(7.77e6);
        assert_eq!(l.state(), fresh.state());
        assert_eq!(l.state().sigma0_hat, NominalModel::PAPER.sigma0_n_per_m);
    }

    #[test]
    fn bumpless_reset_continues_from_actuated_thrust() {
        let mut l = law(InputFilter::Filtered);
        l.reset_bumpless(1.0e7);
        let s = l.step(0.0, 1e-3, 0.0, 0.0, 1e-3, 1e-3);
        assert_eq!(s.f_u, 1.0e7);
    }
}
