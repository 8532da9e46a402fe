// The first release's 1 kHz profile, shared by the tests and the
// control-design bench that compare against it (textually included).

/// The old 1 kHz profile: the printed law with c3 = 10 and the soft start,
/// no observer (what issue 10 measured).
fn old_profile() -> rt_controller::config::Config {
    let mut cfg = rt_controller::config::Config::parse(rt_controller::config::DEFAULT_TOML, "default.toml").unwrap();
    let g = &mut cfg.controller.gains;
    g.c1 = 100.0;
    g.c2 = 100.0;
    g.c3 = 10.0;
    g.filter_step = shield_control::FilterStep::Euler;
    g.theta2_max = f64::INFINITY;
    g.estimate_prior = shield_control::EstimatePrior::Zero;
    cfg.controller.load = shield_control::LoadObserverConfig::OFF;
    cfg
}

