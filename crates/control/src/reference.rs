//! Displacement and velocity reference: constant advance speed with an
//! optional first-order soft start, re-anchorable without a jump, and a
//! governor that lowers the target speed to what the ground allows (the
//! operator's setpoint is kept and returns when the ground softens).

/// Reference shape.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct ReferenceConfig {
    /// Advance speed setpoint v [m/s].
    pub velocity_mps: f64,
    /// Soft-start time constant tau [s]; 0 = step (the paper's x2d = v).
    pub soft_start_tau_s: f64,
    /// Time constant used when the setpoint changes or the reference is
    /// re-anchored after a fault [s]; must be > 0 so no change is a step.
    pub retarget_tau_s: f64,
}

/// Smallest change of the governed target that re-anchors the reference
/// [m/s] (keeps estimate noise out of x2d).
pub const GOVERNOR_DEADBAND_MPS: f64 = 1e-5;

/// x2d(t) = v + (v0 - v) exp(-(t - ta)/tau), x1d its integral from xa.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Reference {
    cfg: ReferenceConfig,
    /// Operator setpoint [m/s].
    v_set: f64,
    /// Largest speed the governor allows [m/s].
    v_limit: f64,
    /// Target the reference converges to, min(v_set, v_limit) [m/s].
    v: f64,
    v0: f64,
    tau: f64,
    t_anchor: f64,
    x1_anchor: f64,
}

impl Reference {
    /// Reference starting at t = 0 from x1d = x1_0, x2d = v0 (0 with a soft
    /// start, v without).
    pub fn new(cfg: ReferenceConfig, x1_0: f64) -> Self {
        let soft = cfg.soft_start_tau_s > 0.0;
        Self {
            cfg,
            v_set: cfg.velocity_mps,
            v_limit: f64::INFINITY,
            v: cfg.velocity_mps,
            v0: if soft { 0.0 } else { cfg.velocity_mps },
            tau: cfg.soft_start_tau_s,
            t_anchor: 0.0,
            x1_anchor: x1_0,
        }
    }

    /// Reference (x1d [m], x2d [m/s]) at time t [s].
    #[inline]
    pub fn at(&self, t: f64) -> (f64, f64) {
        let s = t - self.t_anchor;
        if self.tau > 0.0 {
            let e = (-s / self.tau).exp();
            let dv = self.v0 - self.v;
            (
                self.x1_anchor + self.v * s - dv * self.tau * (-s / self.tau).exp_m1(),
                self.v + dv * e,
            )
        } else {
            (self.x1_anchor + self.v * s, self.v)
        }
    }

    /// Current operator setpoint [m/s].
    pub fn setpoint(&self) -> f64 {
        self.v_set
    }

    /// Speed the reference is heading for, min(setpoint, governor limit) [m/s].
    pub fn target(&self) -> f64 {
        self.v
    }

    /// True while the governor holds the target below the setpoint.
    pub fn is_governed(&self) -> bool {
        self.v < self.v_set - GOVERNOR_DEADBAND_MPS
    }

    fn move_target(&mut self, t: f64, v_new: f64, tau: f64) {
        let (x1d, x2d) = self.at(t);
        self.x1_anchor = x1d;
        self.v0 = x2d;
        self.t_anchor = t;
        self.v = v_new;
        self.tau = tau;
    }

    /// Change the setpoint at time t, continuing smoothly from the current
    /// reference (no jump in x1d or x2d).
    pub fn retarget(&mut self, t: f64, v_new: f64) {
        self.v_set = v_new;
        let target = v_new.min(self.v_limit.max(0.0));
        self.move_target(t, target, self.cfg.retarget_tau_s);
    }

    /// Governor: the ground allows at most `v_limit` [m/s] now. Where the
    /// reference speed is above it the target drops towards it with time
    /// constant `tau_down_s` (the machine is already slower: the reference
    /// must not run away from it); a reference still accelerating towards a
    /// target that is lowered, but not below where the reference is (after a
    /// start or a re-anchor at standstill), keeps the smooth retarget time
    /// constant, as does the rise back to the setpoint.
    pub fn govern(&mut self, t: f64, v_limit: f64, tau_down_s: f64) {
        self.v_limit = if v_limit.is_nan() {
            f64::INFINITY
        } else {
            v_limit
        };
        let target = self.v_set.min(self.v_limit.max(0.0));
        if target < self.v - GOVERNOR_DEADBAND_MPS {
            let ahead = self.at(t).1 > target;
            let tau = if ahead {
                tau_down_s
            } else {
                self.cfg.retarget_tau_s
            };
            self.move_target(t, target, tau);
        } else if target > self.v + GOVERNOR_DEADBAND_MPS
            || (target > self.v && target == self.v_set)
        {
            self.move_target(t, target, self.cfg.retarget_tau_s);
        }
    }

    /// The machine cannot follow (thrust at its bound): move x1d to the
    /// measured x1 at time t, keeping x2d continuous, so the distance lost
    /// is never caught up later.
    pub fn slip_to(&mut self, t: f64, x1: f64) {
        let (_, x2d) = self.at(t);
        self.x1_anchor = x1;
        self.t_anchor = t;
        // Without a time constant x2d is the target itself.
        self.v0 = x2d;
    }

    /// Start the reference at time t from the measured displacement x1 and
    /// velocity x2, with the configured soft start (a controller that takes
    /// over a machine that is already advancing starts from where it is).
    /// The operator's setpoint is kept: one set before the take-over or
    /// during the start capture is the speed the start heads for.
    pub fn start_at(&mut self, t: f64, x1: f64, x2: f64) {
        self.x1_anchor = x1;
        self.t_anchor = t;
        self.v = self.v_set.min(self.v_limit.max(0.0));
        // With no soft start (tau 0) the reference is the ramp at the
        // target from here, and v0 is not used.
        self.v0 = x2;
        self.tau = self.cfg.soft_start_tau_s;
    }

    /// Restart the reference from the measured state (x1, x2) at time t:
    /// after a fault the machine is not asked to catch up a lost distance.
    pub fn reanchor(&mut self, t: f64, x1: f64, x2: f64) {
        self.x1_anchor = x1;
        self.v0 = x2;
        self.t_anchor = t;
        self.tau = self.cfg.retarget_tau_s;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const CFG: ReferenceConfig = ReferenceConfig {
        velocity_mps: 1e-3,
        soft_start_tau_s: 1.0,
        retarget_tau_s: 0.5,
    };

    #[test]
    fn paper_reference_is_a_ramp() {
        let r = Reference::new(
            ReferenceConfig {
                soft_start_tau_s: 0.0,
                ..CFG
            },
            0.0,
        );
        assert_eq!(r.at(2.0), (0.002, 0.001));
    }

    #[test]
    fn soft_start_integrates_to_x1d() {
        let r = Reference::new(CFG, 0.0);
        assert_eq!(r.at(0.0), (0.0, 0.0));
        let (mut x, dt) = (0.0, 1e-5);
        for k in 0..300_000 {
            x += r.at((k as f64 + 0.5) * dt).1 * dt;
        }
        let (x1d, x2d) = r.at(3.0);
        assert!((x - x1d).abs() < 1e-12, "{x} {x1d}");
        assert!((x2d - 1e-3 * (1.0 - (-3.0f64).exp())).abs() < 1e-15);
    }

    #[test]
    fn retarget_and_reanchor_are_continuous() {
        let mut r = Reference::new(CFG, 0.0);
        let before = r.at(2.0);
        r.retarget(2.0, 2e-3);
        assert_eq!(r.at(2.0), before);
        assert!((r.at(20.0).1 - 2e-3).abs() < 1e-12);
        r.reanchor(20.0, 0.5, 1.5e-3);
        assert_eq!(r.at(20.0), (0.5, 1.5e-3));
    }

    #[test]
    fn governor_lowers_the_target_and_gives_the_setpoint_back() {
        let mut r = Reference::new(CFG, 0.0);
        r.govern(10.0, 6e-4, 0.05);
        assert!(r.is_governed());
        assert_eq!(r.setpoint(), 1e-3);
        let before = r.at(10.0);
        assert_eq!(r.at(10.0), before);
        assert!((r.at(11.0).1 - 6e-4).abs() < 1e-12);
        // small changes inside the deadband leave it alone
        let snapshot = r;
        r.govern(11.0, 6e-4 + 0.5 * GOVERNOR_DEADBAND_MPS, 0.05);
        assert_eq!(r.at(12.0), snapshot.at(12.0));
        assert_eq!(r.target(), snapshot.target());
        r.govern(11.0, f64::INFINITY, 0.05);
        assert!(!r.is_governed());
        assert!((r.at(30.0).1 - 1e-3).abs() < 1e-9);
        // slip keeps x2d, moves x1d
        let (_, v) = r.at(30.0);
        r.slip_to(30.0, 0.25);
        assert_eq!(r.at(30.0), (0.25, v));
    }

    /// A re-anchor at standstill (the end of an operator hold) heads for the
    /// setpoint with the retarget time constant; a governor limit below the
    /// setpoint but above where the reference is must not turn that
    /// acceleration into the fast governed reduction.
    #[test]
    fn a_lowered_target_above_the_reference_speed_is_approached_smoothly() {
        let mut r = Reference::new(CFG, 0.0);
        r.reanchor(10.0, 0.1, 0.0);
        r.govern(10.0, 8e-4, 0.05);
        assert_eq!(r.target(), 8e-4);
        let expected = 8e-4 * (1.0 - (-0.1f64 / CFG.retarget_tau_s).exp());
        assert!((r.at(10.1).1 - expected).abs() < 1e-12, "{:?}", r.at(10.1));
        // Below the reference speed the governor acts fast.
        r.govern(20.0, 5e-4, 0.05);
        let fast = 5e-4 + (r.at(20.0).1 - 5e-4) * (-1.0f64).exp();
        assert!((r.at(20.05).1 - fast).abs() < 1e-12, "{:?}", r.at(20.05));
    }
}
