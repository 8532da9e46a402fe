//! The plant equations: LuGre friction, time-varying mass, state derivative.

/// Physical parameters of the shield thrust system (paper Table 1/4, SPEC §1).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlantParams {
    /// Coulomb friction level Fc [N].
    pub fc_n: f64,
    /// Static (stiction) friction level Fs [N].
    pub fs_n: f64,
    /// Bristle stiffness sigma0 [N/m].
    pub sigma0_n_per_m: f64,
    /// Bristle damping sigma1 [N s/m].
    pub sigma1_n_s_per_m: f64,
    /// Viscous friction sigma2 [N s/m].
    pub sigma2_n_s_per_m: f64,
    /// Stribeck velocity vs [m/s].
    pub vs_mps: f64,
    /// Earth pressure load F acting against the advance [N].
    pub earth_pressure_n: f64,
    /// Constant part of the shield mass M(t) = m0 + m1 (1 - cos(w t)) [kg].
    pub mass_base_kg: f64,
    /// Amplitude m1 of the mass variation [kg].
    pub mass_amplitude_kg: f64,
    /// Angular rate w of the mass variation [rad/s].
    pub mass_omega_rad_per_s: f64,
}

impl PlantParams {
    /// The paper's shield (SPEC §1), SI units.
    pub const PAPER: PlantParams = PlantParams {
        fc_n: 6.99e5,
        fs_n: 7.77e6,
        sigma0_n_per_m: 5e8,
        sigma1_n_s_per_m: 200.0,
        sigma2_n_s_per_m: 4.1e9,
        vs_mps: 3e-4,
        earth_pressure_n: 7.77e6,
        mass_base_kg: 4e5,
        mass_amplitude_kg: 5e4,
        mass_omega_rad_per_s: 1.0,
    };

    /// Stribeck curve g(x2) = Fc + (Fs - Fc) exp(-(x2/vs)^2) [N].
    #[inline]
    pub fn g(&self, x2: f64) -> f64 {
        let r = x2 / self.vs_mps;
        self.fc_n + (self.fs_n - self.fc_n) * (-r * r).exp()
    }

    /// J1(x2) = sigma0 - sigma0 sigma1 |x2| / g(x2) [N/m].
    #[inline]
    pub fn j1(&self, x2: f64) -> f64 {
        self.j1_with_g(x2, self.g(x2))
    }

    /// [`Self::j1`] with g(x2) already at hand (the integrator needs g at
    /// the same velocity for the bristle state).
    #[inline]
    pub fn j1_with_g(&self, x2: f64, g_x2: f64) -> f64 {
        self.sigma0_n_per_m - self.sigma0_n_per_m * self.sigma1_n_s_per_m * x2.abs() / g_x2
    }

    /// J2 = sigma1 + sigma2 [N s/m].
    #[inline]
    pub fn j2(&self) -> f64 {
        self.sigma1_n_s_per_m + self.sigma2_n_s_per_m
    }

    /// Shield mass M(t) [kg].
    #[inline]
    pub fn mass(&self, t: f64) -> f64 {
        self.mass_base_kg + self.mass_amplitude_kg * (1.0 - (self.mass_omega_rad_per_s * t).cos())
    }

    /// Largest |M'(t)| = m1 w [kg/s] (the paper's Md).
    pub fn mass_rate_bound(&self) -> f64 {
        (self.mass_amplitude_kg * self.mass_omega_rad_per_s).abs()
    }

    /// Rate of the bristle state z' = x2 - sigma0 |x2| z / g(x2) [m/s].
    #[inline]
    pub fn z_dot(&self, x2: f64, z: f64) -> f64 {
        x2 - self.sigma0_n_per_m * x2.abs() * z / self.g(x2)
    }

    /// LuGre friction force sigma0 z + sigma1 z' + sigma2 x2 = J1 z + J2 x2 [N].
    #[inline]
    pub fn friction(&self, x2: f64, z: f64) -> f64 {
        self.j1(x2) * z + self.j2() * x2
    }

    /// Steady-state thrust that holds constant velocity v:
    /// F + g(v) sign(v) + sigma2 v [N] (z at its equilibrium g(v)/sigma0).
    pub fn steady_thrust(&self, v: f64) -> f64 {
        if v == 0.0 {
            // At rest the bristles carry any load up to the stiction level.
            self.earth_pressure_n
        } else {
            self.earth_pressure_n + self.g(v) * v.signum() + self.sigma2_n_s_per_m * v
        }
    }

    /// Steady thrust F_need(v) = F + g(v) + sigma2 v at the load `f_load`
    /// (SPEC §7) [N]; a case is feasible while it lies in [f_min, 0.98 P_max].
    pub fn thrust_needed(&self, f_load: f64, v: f64) -> f64 {
        Self {
            earth_pressure_n: f_load,
            ..*self
        }
        .steady_thrust(v)
    }

    /// Full state derivative (x1', x2', z') at time t under thrust f_u.
    #[inline]
    pub fn derivative(&self, t: f64, s: &PlantState, f_u: f64) -> PlantState {
        self.derivative_loaded(t, s, f_u, self.earth_pressure_n)
    }

    /// State derivative against the load `f_load` [N] instead of
    /// `earth_pressure_n` (for a time-varying F(t)).
    #[inline]
    pub fn derivative_loaded(&self, t: f64, s: &PlantState, f_u: f64, f_load: f64) -> PlantState {
        self.derivative_with_mass(self.mass(t), s, f_u, f_load)
    }

    /// [`Self::derivative_loaded`] with the mass M(t) already evaluated
    /// (RK4's two mid-point stages share their time, hence M and F).
    #[inline]
    pub fn derivative_with_mass(
        &self,
        mass_kg: f64,
        s: &PlantState,
        f_u: f64,
        f_load: f64,
    ) -> PlantState {
        let x2_dot = (f_u - f_load - self.friction(s.x2, s.z)) / mass_kg;
        PlantState {
            x1: s.x2,
            x2: x2_dot,
            z: self.z_dot(s.x2, s.z),
        }
    }
}

/// Plant state.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PlantState {
    /// Displacement x1 [m].
    pub x1: f64,
    /// Advance velocity x2 [m/s].
    pub x2: f64,
    /// LuGre bristle deflection z [m] (not measurable on a real machine).
    pub z: f64,
}

impl PlantState {
    /// True when every component is finite.
    pub fn is_finite(&self) -> bool {
        self.x1.is_finite() && self.x2.is_finite() && self.z.is_finite()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_steady_thrust_is_the_papers_1_26e7() {
        let f = PlantParams::PAPER.steady_thrust(1e-3);
        assert!((f - 1.2569e7).abs() < 1e3, "{f}");
    }

    #[test]
    fn friction_identity_holds() {
        // J1 z + J2 x2 == sigma0 z + sigma1 z' + sigma2 x2
        let p = PlantParams::PAPER;
        for &(x2, z) in &[(1e-3, 1.4e-3), (-2e-4, -3e-4), (0.0, 1e-4), (3e-4, 0.0)] {
            let lhs = p.friction(x2, z);
            let rhs = p.sigma0_n_per_m * z
                + p.sigma1_n_s_per_m * p.z_dot(x2, z)
                + p.sigma2_n_s_per_m * x2;
            assert!(
                (lhs - rhs).abs() <= 1e-6 * rhs.abs().max(1.0),
                "{lhs} {rhs}"
            );
        }
    }

    #[test]
    fn mass_varies_between_bounds() {
        let p = PlantParams::PAPER;
        assert_eq!(p.mass(0.0), 4e5);
        assert!((p.mass(std::f64::consts::PI) - 5e5).abs() < 1e-6);
        assert_eq!(p.mass_rate_bound(), 5e4);
    }
}
