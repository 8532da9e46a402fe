//! The connect check: the emulator and the HMI refuse a controller whose
//! link parameters (period, P_max, V_max, machine id, schema) differ from
//! theirs (another machine's site file, another copy of a key), with
//! one line naming both values, and exit 2; equal parameters are accepted.

use std::time::Duration;

use system_tests::{Proc, bin, exclusive, scratch, unique_prefix, wait_for, workspace_root};

fn stderr_of(dir: &std::path::Path, name: &str) -> String {
    std::fs::read_to_string(dir.join(format!("{name}.stderr"))).unwrap_or_default()
}

#[test]
fn emulator_and_hmi_refuse_a_controller_with_other_link_parameters() {
    let _rt = exclusive();
    let dir = scratch("linkparams");
    let prefix = unique_prefix("linkparams");
    let env = [("SHIELD_IPC_PREFIX", prefix.as_str())];
    let base = std::fs::read_to_string(workspace_root().join("config/default.toml")).unwrap();
    let write = |name: &str, from: &str, to: &str| {
        assert!(base.contains(from), "{from}");
        let path = dir.join(name);
        std::fs::write(&path, base.replacen(from, to, 1)).unwrap();
        path.to_str().unwrap().to_string()
    };
    let period_2ms = write(
        "period-2ms.toml",
        "period_s = 1e-3                # controller period",
        "period_s = 2e-3                # controller period",
    );
    let vmax = write(
        "vmax.toml",
        "velocity_max_mps = 0.005 ",
        "velocity_max_mps = 0.004 ",
    );

    let mut ctl = Proc::start(
        "rt-controller",
        &bin("rt-controller"),
        &["run", "--duration", "20", "--skip-preflight"],
        &env,
        &dir,
    );

    // Another period: refused, exit 2, one line with both values.
    let mut emu = Proc::start(
        "plant-emulator-2ms",
        &bin("plant-emulator"),
        &["--config", &period_2ms],
        &env,
        &dir,
    );
    let status = emu.wait_timeout(Duration::from_secs(10));
    let err = stderr_of(&dir, "plant-emulator-2ms");
    assert_eq!(status.and_then(|s| s.code()), Some(2), "{err}");
    let line = err
        .lines()
        .find(|l| l.starts_with("error: "))
        .unwrap_or_else(|| panic!("no error line: {err}"));
    assert!(
        line.contains(&period_2ms)
            && line.contains("refusing the controller (pid ")
            && line.contains("cycle.period_s: controller 0.001 s, ours 0.002 s"),
        "{line}"
    );
    assert!(
        !line.contains("p_max") && !line.contains("velocity"),
        "{line}"
    );

    // Another V_max: the HMI refuses too.
    let mut hmi = Proc::start(
        "hmi-bridge-vmax",
        &bin("hmi-bridge"),
        &["--config", &vmax, "--listen", "127.0.0.1:0"],
        &env,
        &dir,
    );
    let status = hmi.wait_timeout(Duration::from_secs(10));
    let err = stderr_of(&dir, "hmi-bridge-vmax");
    assert_eq!(status.and_then(|s| s.code()), Some(2), "{err}");
    assert!(
        err.lines().any(|l| l.starts_with("hmi-bridge: ")
            && l.contains("reference.velocity_max_mps: controller 0.005 m/s, ours 0.004 m/s")),
        "{err}"
    );

    // Another machine's site file (the process file names it): refused, both ids named.
    std::fs::write(
        dir.join("site-b.toml"),
        "schema_version = 1\n[machine]\nid = \"shield-2\"\n",
    )
    .unwrap();
    let emu_b = dir.join("emulator-b.toml");
    std::fs::write(&emu_b, "schema_version = 1\nsite = \"site-b.toml\"\n").unwrap();
    let emu_b = emu_b.to_str().unwrap().to_string();
    let mut emu = Proc::start(
        "plant-emulator-site-b",
        &bin("plant-emulator"),
        &["--config", &emu_b],
        &env,
        &dir,
    );
    let status = emu.wait_timeout(Duration::from_secs(10));
    let err = stderr_of(&dir, "plant-emulator-site-b");
    assert_eq!(status.and_then(|s| s.code()), Some(2), "{err}");
    assert!(
        err.lines().any(|l| l.starts_with("error: ")
            && l.contains(&emu_b)
            && l.contains("machine.id: controller \"shield-1\", ours \"shield-2\"")
            && !l.contains("period")),
        "{err}"
    );

    // The same file: accepted, and the emulator keeps running.
    let mut good = Proc::start("plant-emulator", &bin("plant-emulator"), &[], &env, &dir);
    let agreed = wait_for(Duration::from_secs(10), || {
        stderr_of(&dir, "plant-emulator")
            .contains("link parameters agree")
            .then_some(())
    });
    assert!(agreed.is_some(), "{}", stderr_of(&dir, "plant-emulator"));
    assert!(good.wait_timeout(Duration::from_millis(500)).is_none());
    assert!(ctl.wait_timeout(Duration::from_millis(10)).is_none());
}
