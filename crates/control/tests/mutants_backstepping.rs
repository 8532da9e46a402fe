//! The backstepping law against SPEC §2 written out here, term by term: every
//! virtual control, every adaptive law's sign and factor, eq. 33's `c u`, the
//! filter steps and the anti-windup range. The reference below is computed
//! from SPEC's equations with its own RBF energy (seven exponentials), never
//! from the law's code; agreement is asked to 1e-9 relative, which leaves
//! room for a different but exact evaluation of the same formulas (round-off
//! ~1e-15) and none for a changed sign or factor.
//!
//! The gains and the model are O(1) numbers, all different, so that every
//! term is of the same size as the sum it enters (the paper's gains make
//! S3 = 0 in f64 and most friction terms < 1 N of 1e7 N); one test checks the
//! paper's own gains at the first tick of SPEC §1's start.

#![allow(clippy::unwrap_used)] // a panic in a test is a failed test

use shield_control::backstepping::BacksteppingState;
use shield_control::rbf::RbfLayout;
use shield_control::{
    Backstepping, BacksteppingGains, EstimatePrior, FilterStep, InputFilter, NominalModel,
};

const MODEL: NominalModel = NominalModel {
    fc_n: 0.6,
    fs_n: 1.1,
    sigma0_n_per_m: 1.3,
    sigma1_n_s_per_m: 0.7,
    sigma2_n_s_per_m: 0.9,
    vs_mps: 0.8,
    p_max_n: 2.4,
};

fn gains() -> BacksteppingGains {
    BacksteppingGains {
        kb2: 0.9,
        kb3: 3.0,
        a: 0.8,
        b: 1.1,
        c: 0.37,
        c1: 0.9,
        c2: 0.65,
        c3: 2.1,
        r: [0.11, 0.13, 0.17, 0.19, 0.23, 0.29, 0.31],
        leakage: 1.7,
        md_kg_per_s: 0.43,
        rbf: RbfLayout {
            centres: [-1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5],
            width: 2.3,
        },
        anti_windup: false,
        filter_step: FilterStep::Euler,
        theta2_max: f64::INFINITY,
        estimate_prior: EstimatePrior::Zero,
    }
}

const STATE: BacksteppingState = BacksteppingState {
    theta1: 0.4,
    theta2: 0.35,
    theta3: 0.6,
    d_hat: 0.21,
    sigma0_hat: 0.27,
    sigma1_hat: 0.33,
    j2_hat: 0.39,
    u: 0.15,
};

/// Measured x1, x2, friction state z, reference x1d, x2d.
const DATA: (f64, f64, f64, f64, f64) = (0.31, 0.47, 0.23, 0.12, 0.36);

/// SPEC §2: S = sum_j exp(-2 |Z - mu_j 1|^2 / nu^2).
fn energy(z: &[f64], centres: &[f64], nu: f64) -> f64 {
    centres
        .iter()
        .map(|mu| {
            let d2: f64 = z.iter().map(|zi| (zi - mu) * (zi - mu)).sum();
            (-2.0 * d2 / (nu * nu)).exp()
        })
        .sum()
}

/// SPEC §2's signals and right-hand sides.
#[derive(Debug, Clone, Copy)]
struct Spec {
    eta1: f64,
    alpha1: f64,
    eta2: f64,
    d2: f64,
    alpha2: f64,
    u: f64,
    eta3: f64,
    /// u' = -c u + v (filtered law).
    u_rate: f64,
    kappa: f64,
    rates: BacksteppingState,
}

/// `prior` is the leakage target of (sigma0h, sigma1h, J2h); `d_used` the
/// d_hat entering eq. 26; `filtered`: u is the filter state, else alpha2.
fn spec(
    gn: &BacksteppingGains,
    m: &NominalModel,
    st: &BacksteppingState,
    (x1, x2, z, x1d, x2d): (f64, f64, f64, f64, f64),
    prior: [f64; 3],
    d_used: f64,
    filtered: bool,
) -> Spec {
    let (a, b) = (gn.a, gn.b);
    let mu = &gn.rbf.centres;
    let nu = gn.rbf.width;
    let g = m.fc_n + (m.fs_n - m.fc_n) * (-(x2 / m.vs_mps).powi(2)).exp();
    let e1 = x1 - x1d;
    let e2 = x2 - x2d;
    let eta1 = e1;
    let s1 = energy(&[x1, x1d], mu, nu);
    let alpha1 = -gn.c1 * eta1 - eta1 * st.theta1 * s1 / (2.0 * a * a) - eta1 / (2.0 * b * b);
    let eta2 = e2 - alpha1;
    let d2 = gn.kb2.powi(2) - eta2.powi(2);
    let xi = eta2 / d2;
    let s2 = energy(&[x1, x1d, st.theta1, x2, x2d], mu, nu);
    let alpha2 = -gn.c2 * eta2
        - eta2 * st.theta2 * s2 / (2.0 * a * a * d2)
        - eta2 / (2.0 * b * b * d2)
        - gn.md_kg_per_s * eta2 / 2.0
        - d_used
        + st.sigma0_hat * z
        - st.sigma0_hat * st.sigma1_hat * x2.abs() * z / g
        + st.j2_hat * x2;
    let u = if filtered { st.u } else { alpha2 };
    let eta3 = u - alpha2;
    let d3 = gn.kb3.powi(2) - eta3.powi(2);
    let s3 = energy(
        &[
            x1,
            x2,
            u,
            x1d,
            x2d,
            st.theta1,
            st.theta2,
            d_used,
            st.sigma0_hat,
            st.sigma1_hat,
            st.j2_hat,
        ],
        mu,
        nu,
    );
    let v = -gn.c3 * eta3 + gn.c * u
        - eta3 * st.theta3 * s3 / (2.0 * a * a * d3)
        - eta3 / (2.0 * b * b * d3);
    let kappa = gn.c3 + st.theta3 * s3 / (2.0 * a * a * d3) + 1.0 / (2.0 * b * b * d3);
    let r = &gn.r;
    let lk = gn.leakage;
    let rates = BacksteppingState {
        theta1: r[0] * eta1 * eta1 * s1 / (2.0 * a * a) - lk * st.theta1,
        theta2: r[1] * eta2 * eta2 * s2 / (2.0 * a * a * d2 * d2) - lk * st.theta2,
        theta3: r[6] * eta3 * eta3 * s3 / (2.0 * a * a * d3 * d3) - lk * st.theta3,
        d_hat: r[2] * xi - lk * st.d_hat,
        sigma0_hat: -r[3] * xi * (z - st.sigma1_hat * x2.abs() * z / g)
            - lk * (st.sigma0_hat - prior[0]),
        sigma1_hat: r[4] * xi * x2.abs() * z / g - lk * (st.sigma1_hat - prior[1]),
        j2_hat: -r[5] * xi * x2 - lk * (st.j2_hat - prior[2]),
        u: -gn.c * u + v,
    };
    // The data must be inside both barriers, and every network's energy
    // must matter, or the comparison would not see the terms it is for.
    assert!(d2 > 0.1 && d3 > 0.1, "d2 {d2} d3 {d3}");
    assert!(s1 > 0.1 && s2 > 0.1 && s3 > 0.01, "{s1} {s2} {s3}");
    Spec {
        eta1,
        alpha1,
        eta2,
        d2,
        alpha2,
        u,
        eta3,
        u_rate: -gn.c * u + v,
        kappa,
        rates,
    }
}

#[track_caller]
fn close(what: &str, got: f64, want: f64) {
    let tol = 1e-9 * want.abs().max(1e-3);
    assert!(
        (got - want).abs() <= tol,
        "{what}: law {got:e}, SPEC {want:e} (difference {:e})",
        got - want
    );
}

fn law(gn: BacksteppingGains, filter: InputFilter) -> Backstepping {
    let mut l = Backstepping::new(gn, MODEL, filter, STATE.u + 0.5 * MODEL.p_max_n);
    l.set_state(STATE);
    l
}

fn check_rates(got: &BacksteppingState, want: &BacksteppingState) {
    close("theta1'", got.theta1, want.theta1);
    close("theta2'", got.theta2, want.theta2);
    close("theta3'", got.theta3, want.theta3);
    close("d_hat'", got.d_hat, want.d_hat);
    close("sigma0_hat'", got.sigma0_hat, want.sigma0_hat);
    close("sigma1_hat'", got.sigma1_hat, want.sigma1_hat);
    close("j2_hat'", got.j2_hat, want.j2_hat);
}

/// Every signal and right-hand side of the filtered law (eqs. 19-34).
#[test]
fn every_signal_and_adaptive_law_is_the_specs() {
    let gn = gains();
    let l = law(gn, InputFilter::Filtered);
    let want = spec(&gn, &MODEL, &STATE, DATA, [0.0; 3], STATE.d_hat, true);
    let (x1, x2, z, x1d, x2d) = DATA;
    let (s, rates) = l.evaluate(x1, x2, z, x1d, x2d);
    close("eta1", s.eta1, want.eta1);
    close("alpha1", s.alpha1, want.alpha1);
    close("eta2", s.eta2, want.eta2);
    close("d2", s.d2, want.d2);
    close("alpha2", s.alpha2, want.alpha2);
    close("u", s.u, want.u);
    close("eta3", s.eta3, want.eta3);
    close("f_u", s.f_u, want.u + 0.5 * MODEL.p_max_n);
    close("u' (eq. 33)", rates.u, want.u_rate);
    check_rates(&rates, &want.rates);
    // The barrier monitor's eta2 is the law's.
    close("eta2()", l.eta2(x1, x2, x1d, x2d), want.eta2);
}

/// SPEC: `c u` cancels, u' = -kappa eta3. With c changed the rate is the same.
#[test]
fn the_filter_constant_c_cancels() {
    let (x1, x2, z, x1d, x2d) = DATA;
    let base = law(gains(), InputFilter::Filtered)
        .evaluate(x1, x2, z, x1d, x2d)
        .1
        .u;
    let other = law(
        BacksteppingGains { c: 7.0, ..gains() },
        InputFilter::Filtered,
    )
    .evaluate(x1, x2, z, x1d, x2d)
    .1
    .u;
    let want = spec(&gains(), &MODEL, &STATE, DATA, [0.0; 3], STATE.d_hat, true);
    close("u' = -kappa eta3", base, -want.kappa * want.eta3);
    close("u' with another c", other, base);
}

/// One Euler tick: every estimate moves by dt times its SPEC rate, the
/// filter too; the output of the tick is the filter state before it.
#[test]
fn an_euler_tick_moves_every_estimate_by_its_rate() {
    let gn = gains();
    let mut l = law(gn, InputFilter::Filtered);
    let want = spec(&gn, &MODEL, &STATE, DATA, [0.0; 3], STATE.d_hat, true);
    let (x1, x2, z, x1d, x2d) = DATA;
    let dt = 0.013;
    let s = l.step(x1, x2, z, x1d, x2d, dt);
    close("f_u of the tick", s.f_u, STATE.u + 0.5 * MODEL.p_max_n);
    let st = *l.state();
    let r = want.rates;
    close("theta1", st.theta1, STATE.theta1 + dt * r.theta1);
    close("theta2", st.theta2, STATE.theta2 + dt * r.theta2);
    close("theta3", st.theta3, STATE.theta3 + dt * r.theta3);
    close("d_hat", st.d_hat, STATE.d_hat + dt * r.d_hat);
    close(
        "sigma0_hat",
        st.sigma0_hat,
        STATE.sigma0_hat + dt * r.sigma0_hat,
    );
    close(
        "sigma1_hat",
        st.sigma1_hat,
        STATE.sigma1_hat + dt * r.sigma1_hat,
    );
    close("j2_hat", st.j2_hat, STATE.j2_hat + dt * r.j2_hat);
    close("u", st.u, STATE.u + dt * want.u_rate);
}

/// The exact filter step for alpha2 held: u = alpha2 + eta3 exp(-kappa h);
/// theta2 projected onto its bound; the anti-windup clamp at the thrust
/// range given; the friction estimates leaking towards a nominal prior.
#[test]
fn exact_filter_projection_clamp_and_nominal_prior() {
    let (x1, x2, z, x1d, x2d) = DATA;
    let dt = 0.21;
    let gn = BacksteppingGains {
        filter_step: FilterStep::Exact,
        ..gains()
    };
    let mut l = law(gn, InputFilter::Filtered);
    let want = spec(&gn, &MODEL, &STATE, DATA, [0.0; 3], STATE.d_hat, true);
    l.step(x1, x2, z, x1d, x2d, dt);
    close(
        "exact u",
        l.state().u,
        want.alpha2 + want.eta3 * (-want.kappa * dt).exp(),
    );

    // Projection onto [0, theta2_max]: a bound below the free value is
    // taken, one above it is not.
    let free = STATE.theta2 + dt * want.rates.theta2;
    for (bound, expect) in [(free - 0.01, free - 0.01), (free + 0.01, free)] {
        let gp = BacksteppingGains {
            theta2_max: bound,
            ..gains()
        };
        let mut l = law(gp, InputFilter::Filtered);
        l.step(x1, x2, z, x1d, x2d, dt);
        close("projected theta2", l.state().theta2, expect);
    }

    // Anti-windup: a range that excludes the unclamped u.
    let unclamped = STATE.u + dt * want.u_rate;
    let half_p = 0.5 * MODEL.p_max_n;
    let (lo, hi) = if unclamped > STATE.u {
        (
            STATE.u - 0.5 + half_p,
            STATE.u + 0.25 * (unclamped - STATE.u) + half_p,
        )
    } else {
        (
            STATE.u - 0.25 * (STATE.u - unclamped) + half_p,
            STATE.u + 0.5 + half_p,
        )
    };
    let gw = BacksteppingGains {
        anti_windup: true,
        ..gains()
    };
    let mut l = law(gw, InputFilter::Filtered).with_thrust_range(lo, hi);
    l.set_state(STATE);
    l.step(x1, x2, z, x1d, x2d, dt);
    let u = l.state().u;
    close(
        "clamped u",
        u + half_p,
        unclamped.clamp(lo - half_p, hi - half_p) + half_p,
    );
    assert!(u + half_p >= lo && u + half_p <= hi);
    // Both bounds: a range wholly above, then wholly below, the unclamped u.
    for (lo, hi) in [
        (unclamped + half_p + 0.05, unclamped + half_p + 1.0),
        (unclamped + half_p - 1.0, unclamped + half_p - 0.05),
    ] {
        let mut l = law(gw, InputFilter::Filtered).with_thrust_range(lo, hi);
        l.set_state(STATE);
        l.step(x1, x2, z, x1d, x2d, dt);
        let want = if lo > unclamped + half_p { lo } else { hi };
        close("clamped F_u", l.state().u + half_p, want);
    }
    // Without anti-windup the same range is not applied.
    let mut l = law(gains(), InputFilter::Filtered).with_thrust_range(lo, hi);
    l.set_state(STATE);
    l.step(x1, x2, z, x1d, x2d, dt);
    close("free u", l.state().u, unclamped);

    // The nominal prior: the friction estimates leak towards the model.
    let gn = BacksteppingGains {
        estimate_prior: EstimatePrior::Nominal,
        ..gains()
    };
    let l = law(gn, InputFilter::Filtered);
    let prior = [
        MODEL.sigma0_n_per_m,
        MODEL.sigma1_n_s_per_m,
        MODEL.sigma1_n_s_per_m + MODEL.sigma2_n_s_per_m,
    ];
    let want = spec(&gn, &MODEL, &STATE, DATA, prior, STATE.d_hat, true);
    check_rates(&l.evaluate(x1, x2, z, x1d, x2d).1, &want.rates);
    // ... and start there.
    let fresh = Backstepping::new(gn, MODEL, InputFilter::Filtered, 1.0);
    assert_eq!(fresh.state().sigma0_hat, prior[0]);
    assert_eq!(fresh.state().sigma1_hat, prior[1]);
    assert_eq!(fresh.state().j2_hat, prior[2]);
    assert_eq!(fresh.state().theta2, 0.0);
    close("fresh u", fresh.state().u, 1.0 - half_p);
}

/// The unfiltered law (paper Fig. 8): u = alpha2, eta3 = 0, and the load
/// feed d_hat = d_hat_adaptive + P_max/2 - F_hat.
#[test]
fn unfiltered_law_and_the_load_feed() {
    let (x1, x2, z, x1d, x2d) = DATA;
    let gn = gains();
    let mut l = law(gn, InputFilter::Unfiltered);
    let want = spec(&gn, &MODEL, &STATE, DATA, [0.0; 3], STATE.d_hat, false);
    let s = l.step(x1, x2, z, x1d, x2d, 0.01);
    close("u = alpha2", s.u, want.alpha2);
    assert_eq!(s.eta3, 0.0);
    close(
        "F_u = alpha2 + P/2",
        s.f_u,
        want.alpha2 + 0.5 * MODEL.p_max_n,
    );
    close("state u", l.state().u, want.alpha2);

    let f_hat = 1.05;
    let mut l = law(gn, InputFilter::Filtered);
    l.set_load_feed(Some(f_hat));
    let d_used = STATE.d_hat + 0.5 * MODEL.p_max_n - f_hat;
    close("d_hat used", l.d_hat_used(), d_used);
    let want = spec(&gn, &MODEL, &STATE, DATA, [0.0; 3], d_used, true);
    let (s, rates) = l.evaluate(x1, x2, z, x1d, x2d);
    close("alpha2 with the load feed", s.alpha2, want.alpha2);
    check_rates(&rates, &want.rates);
    l.set_load_feed(Some(f64::NAN));
    close(
        "a non-finite feed is the printed law",
        l.d_hat_used(),
        STATE.d_hat,
    );
}

/// The paper's gains at SPEC §1's start (x = 0, F_u(0) = 7.77e6 N, x2d =
/// 1 mm/s), one tick of 20 us: eta2 = -x2d, xi = eta2 / (kb2^2 - eta2^2),
/// d_hat moves by dt r3 xi (negative: the machine lags), theta2 grows, and
/// u rises by dt kappa |eta3| with eta3 = u - alpha2 = 1.37e6 N - alpha2.
#[test]
fn the_papers_gains_at_the_papers_start() {
    let gp = BacksteppingGains::PAPER;
    let m = NominalModel::PAPER;
    let mut l = Backstepping::new(gp, m, InputFilter::Filtered, 7.77e6);
    let dt = 2e-5;
    let x2d = 1e-3;
    let s = l.step(0.0, 0.0, 0.0, 0.0, x2d, dt);
    let kb2: f64 = 0.0012;
    let eta2 = -x2d;
    let d2 = kb2 * kb2 - eta2 * eta2;
    let xi = eta2 / d2;
    let s2 = energy(&[0.0, 0.0, 0.0, 0.0, x2d], &gp.rbf.centres, gp.rbf.width);
    let a2 = 2.0 * 0.1 * 0.1;
    let b2 = 2.0 * 0.3 * 0.3;
    let alpha2 = -100.0 * eta2 - eta2 / (b2 * d2) - 5e4 * eta2 / 2.0; // theta2 = 0, no friction terms
    close("alpha2", s.alpha2, alpha2);
    let eta3 = 7.77e6 - 6.4e6 - alpha2;
    close("eta3", s.eta3, eta3);
    let st = l.state();
    close("d_hat", st.d_hat, dt * 0.05 * xi);
    assert!(st.d_hat < 0.0);
    close(
        "theta2",
        st.theta2,
        dt * 0.05 * eta2 * eta2 * s2 / (a2 * d2 * d2),
    );
    assert_eq!(st.theta1, 0.0, "eta1 = 0");
    assert_eq!(st.sigma0_hat, 0.0, "z = 0");
    assert_eq!(st.sigma1_hat, 0.0, "z = 0");
    assert_eq!(st.j2_hat, 0.0, "x2 = 0");
    // Eq. 33 with S3 = 0 (u ~ 1e6 inside Z3) and c u cancelling: the Euler
    // step of the printed filter is u - dt kappa eta3, kappa = c3 + 1/(2 b^2 D3).
    let d3 = 1e4f64 * 1e4 - eta3 * eta3;
    let kappa = 500.0 + 1.0 / (b2 * d3);
    close("u", st.u, 1.37e6 - dt * kappa * eta3);
}
