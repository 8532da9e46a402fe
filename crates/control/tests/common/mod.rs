//! What the control crate's closed-loop tests share.

use shield_control::LoadObserverConfig;

/// The shipped profile's load observer, start capture and speed governor
/// (config/default.toml, `[law.observer]`).
pub const SHIPPED_LOAD_OBSERVER: LoadObserverConfig = LoadObserverConfig {
    enabled: true,
    bandwidth_rad_per_s: 100.0,
    delay_samples: 1,
    mass_kg: 4.5e5,
    thrust_margin: 0.98,
    feed_law: true,
    capture_s: 0.02,
    governor_tau_s: 0.05,
};
