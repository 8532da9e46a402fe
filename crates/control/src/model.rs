//! The controller's nominal model of the shield: what the law and the
//! observer believe about friction, load and actuator limits.

/// Nominal parameters the controller is configured with (SI units). On the
/// emulator they may equal the plant's; on a machine they are estimates.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct NominalModel {
    /// Coulomb friction Fc [N].
    pub fc_n: f64,
    /// Stiction level Fs [N].
    pub fs_n: f64,
    /// Bristle stiffness sigma0 [N/m].
    pub sigma0_n_per_m: f64,
    /// Bristle damping sigma1 [N s/m].
    pub sigma1_n_s_per_m: f64,
    /// Viscous friction sigma2 [N s/m].
    pub sigma2_n_s_per_m: f64,
    /// Stribeck velocity vs [m/s].
    pub vs_mps: f64,
    /// Largest thrust the cylinders can deliver, P_max [N].
    pub p_max_n: f64,
}

impl NominalModel {
    /// The paper's values (SPEC §1).
    pub const PAPER: NominalModel = NominalModel {
        fc_n: 6.99e5,
        fs_n: 7.77e6,
        sigma0_n_per_m: 5e8,
        sigma1_n_s_per_m: 200.0,
        sigma2_n_s_per_m: 4.1e9,
        vs_mps: 3e-4,
        p_max_n: 1.28e7,
    };

    /// Stribeck curve g(x2) [N].
    #[inline]
    pub fn g(&self, x2: f64) -> f64 {
        self.g_and_slope(x2).0
    }

    /// g(x2) [N] and its slope g'(x2) [N s/m] from one exponential (the
    /// governor's Newton solve needs both at every iterate).
    #[inline]
    pub fn g_and_slope(&self, x2: f64) -> (f64, f64) {
        let r = x2 / self.vs_mps;
        let e = (-r * r).exp();
        let g = self.fc_n + (self.fs_n - self.fc_n) * e;
        let slope = -((self.fs_n - self.fc_n) * 2.0 * r / self.vs_mps * e);
        (g, slope)
    }

    /// J1(x2) = sigma0 - sigma0 sigma1 |x2| / g(x2) [N/m]: J1 z is the
    /// bristle force (SPEC §1).
    #[inline]
    pub fn j1(&self, x2: f64) -> f64 {
        self.sigma0_n_per_m - self.sigma0_n_per_m * self.sigma1_n_s_per_m * x2.abs() / self.g(x2)
    }

    /// J2 = sigma1 + sigma2 [N s/m].
    #[inline]
    pub fn j2(&self) -> f64 {
        self.sigma1_n_s_per_m + self.sigma2_n_s_per_m
    }
}
