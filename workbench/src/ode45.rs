//! An explicit adaptive Dormand-Prince 5(4) solver with MATLAB ode45's
//! error control, applied to the paper's continuous-time closed loop
//! without the input filter. It exists to show where the paper's Fig. 8
//! "sharp oscillation" comes from: an explicit solver at loose tolerance on
//! a stiff plant chatters, an accurate solve does not (SPEC §3).

use rt_controller::config::Config;
use shield_control::backstepping::BacksteppingState;
use shield_control::{Backstepping, InputFilter, Reference};
use shield_plant::PlantState;

const N: usize = 10;
type Y = [f64; N];

/// Tolerances (ode45 defaults: rtol 1e-3, atol 1e-6).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tolerances {
    /// Relative tolerance.
    pub rtol: f64,
    /// Absolute tolerance.
    pub atol: f64,
}

/// Result of an adaptive solve.
#[derive(Debug, Clone, Default)]
pub struct Ode45Run {
    /// (t [s], F_u [N]) at each accepted step.
    pub thrust: Vec<(f64, f64)>,
    /// (t [s], x2 [m/s]) at each accepted step.
    pub velocity: Vec<(f64, f64)>,
    /// Accepted steps.
    pub accepted: u64,
    /// Rejected steps.
    pub rejected: u64,
}

struct ClosedLoop {
    law: Backstepping,
    reference: Reference,
    cfg: Config,
}

impl ClosedLoop {
    fn unpack(y: &Y) -> (PlantState, BacksteppingState) {
        (
            PlantState {
                x1: y[0],
                x2: y[1],
                z: y[2],
            },
            BacksteppingState {
                theta1: y[3],
                theta2: y[4],
                theta3: y[5],
                d_hat: y[6],
                sigma0_hat: y[7],
                sigma1_hat: y[8],
                j2_hat: y[9],
                u: 0.0,
            },
        )
    }

    /// Right-hand side; also returns the thrust F_u = alpha2 + P_max/2.
    fn rhs(&mut self, t: f64, y: &Y) -> (Y, f64) {
        let (p, s) = Self::unpack(y);
        self.law.set_state(s);
        let (x1d, x2d) = self.reference.at(t);
        // The continuous-time reference feeds the true z (SPEC §3).
        let (sig, r) = self.law.evaluate(p.x1, p.x2, p.z, x1d, x2d);
        let f_u = sig.f_u;
        let d = self.cfg.plant.params.derivative(t, &p, f_u);
        (
            [
                d.x1,
                d.x2,
                d.z,
                r.theta1,
                r.theta2,
                r.theta3,
                r.d_hat,
                r.sigma0_hat,
                r.sigma1_hat,
                r.j2_hat,
            ],
            f_u,
        )
    }
}

// Dormand-Prince 5(4) tableau.
const C: [f64; 7] = [0.0, 1.0 / 5.0, 3.0 / 10.0, 4.0 / 5.0, 8.0 / 9.0, 1.0, 1.0];
const A: [[f64; 6]; 7] = [
    [0.0; 6],
    [1.0 / 5.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    [3.0 / 40.0, 9.0 / 40.0, 0.0, 0.0, 0.0, 0.0],
    [44.0 / 45.0, -56.0 / 15.0, 32.0 / 9.0, 0.0, 0.0, 0.0],
    [
        19372.0 / 6561.0,
        -25360.0 / 2187.0,
        64448.0 / 6561.0,
        -212.0 / 729.0,
        0.0,
        0.0,
    ],
    [
        9017.0 / 3168.0,
        -355.0 / 33.0,
        46732.0 / 5247.0,
        49.0 / 176.0,
        -5103.0 / 18656.0,
        0.0,
    ],
    [
        35.0 / 384.0,
        0.0,
        500.0 / 1113.0,
        125.0 / 192.0,
        -2187.0 / 6784.0,
        11.0 / 84.0,
    ],
];
// Error coefficients: 5th-order weights minus 4th-order weights.
const E: [f64; 7] = [
    71.0 / 57600.0,
    0.0,
    -71.0 / 16695.0,
    71.0 / 1920.0,
    -17253.0 / 339200.0,
    22.0 / 525.0,
    -1.0 / 40.0,
];

/// Solve the unfiltered closed loop of `cfg` (the paper's case) on
/// [0, t_end] with ode45's error control.
pub fn solve_unfiltered(cfg: &Config, t_end: f64, tol: Tolerances) -> Ode45Run {
    let c = &cfg.controller;
    let mut sys = ClosedLoop {
        law: Backstepping::new(c.gains, c.model, InputFilter::Unfiltered, c.f_u0_n),
        reference: Reference::new(c.reference, c.x1_0_m),
        cfg: cfg.clone(),
    };
    let p0 = cfg.plant.initial;
    let mut y: Y = [p0.x1, p0.x2, p0.z, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    let mut t = 0.0;
    let threshold = tol.atol / tol.rtol;
    let (mut f0, mut fu) = sys.rhs(t, &y);
    // ode45's initial step: h = rtol^(1/5) / max(|f|/max(|y|, threshold)) / 0.8
    let rh = (0..N)
        .map(|i| f0[i].abs() / y[i].abs().max(threshold))
        .fold(0.0, f64::max)
        / (0.8 * tol.rtol.powf(0.2));
    let mut h = if rh > 0.0 {
        (1.0 / rh).min(t_end)
    } else {
        t_end / 10.0
    };
    let hmin = 16.0 * f64::EPSILON;
    let mut run = Ode45Run::default();
    run.thrust.push((t, fu));
    run.velocity.push((t, y[1]));
    let mut k = [[0.0; N]; 7];
    while t < t_end {
        h = h.min(t_end - t).max(hmin);
        k[0] = f0;
        for s in 1..7 {
            let mut ys = y;
            for (i, v) in ys.iter_mut().enumerate() {
                for j in 0..s {
                    *v += h * A[s][j] * k[j][i];
                }
            }
            k[s] = sys.rhs(t + C[s] * h, &ys).0;
        }
        let mut ynew = y;
        for (i, v) in ynew.iter_mut().enumerate() {
            for j in 0..6 {
                *v += h * A[6][j] * k[j][i];
            }
        }
        let mut err: f64 = 0.0;
        for i in 0..N {
            let e: f64 = (0..7).map(|j| E[j] * k[j][i]).sum::<f64>() * h;
            let scale = y[i].abs().max(ynew[i].abs()).max(threshold);
            err = err.max(e.abs() / scale);
        }
        if err.is_finite() && err <= tol.rtol {
            t += h;
            y = ynew;
            let (f, thrust) = sys.rhs(t, &y);
            f0 = f;
            fu = thrust;
            run.accepted += 1;
            run.thrust.push((t, fu));
            run.velocity.push((t, y[1]));
            let fac = if err > 0.0 {
                0.8 * (tol.rtol / err).powf(0.2)
            } else {
                5.0
            };
            h *= fac.clamp(0.1, 5.0);
        } else {
            run.rejected += 1;
            let fac = if err.is_finite() {
                0.8 * (tol.rtol / err).powf(0.2)
            } else {
                0.1
            };
            h *= fac.clamp(0.1, 0.9);
            if h <= hmin {
                break;
            }
        }
        if run.accepted > 20_000_000 {
            break;
        }
    }
    run
}
