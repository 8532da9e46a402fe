#![allow(clippy::unwrap_used)] // a panic in a test is a failed test
//! The layers of a configuration: schema migration, the site file, the
//! shipped defaults, values quoted as written.

use std::fs;
use std::path::{Path, PathBuf};

use shield_config::layers::{diff, migrate_text};
use shield_config::{ConfigError, ConfigFile, DEFAULT_TOML, PAPER_TOML, SCHEMA_VERSION};

const V0_DEFAULT: &str = include_str!("fixtures/schema0-default.toml");
const V0_PAPER: &str = include_str!("fixtures/schema0-paper.toml");

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("shield-config-{name}-{}", std::process::id()));
    let _ = fs::remove_dir_all(&d);
    fs::create_dir_all(&d).unwrap();
    d
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    fs::write(&p, text).unwrap();
    p
}

#[test]
fn a_schema_0_file_loads_migrated_and_means_what_it_meant() {
    // The paper's file of schema 0 left filter_step, theta2_max,
    // estimate_prior and [law.observer] implicit: the first release's values
    // (Euler filter, no projection, leakage to zero, no observer), not schema
    // 1's defaults. Migrated in memory it is the shipped schema-1 paper file.
    let old = ConfigFile::parse(V0_PAPER, "paper-v0.toml").unwrap();
    assert_eq!(old.migrated_from, Some(0));
    let warning = old.migration_warning().unwrap();
    assert!(
        warning.contains("schema_version 0 is older than this build's 1")
            && warning.contains("config migrate paper-v0.toml --write"),
        "{warning}"
    );
    let b = &old.raw.law.backstepping;
    assert_eq!(
        (
            b.filter_step.as_str(),
            b.theta2_max,
            b.estimate_prior.as_str()
        ),
        ("euler", f64::INFINITY, "zero")
    );
    assert!(!old.raw.law.observer.enabled && !old.raw.law.observer.feed_law);
    assert_eq!(old.raw.law.observer.capture_s, 0.0);
    let new = ConfigFile::parse(PAPER_TOML, "paper.toml").unwrap();
    assert_eq!(new.migrated_from, None);
    assert_eq!(
        old.text, new.text,
        "the migrated file and the shipped one differ"
    );
    // The previous release's default profile wrote everything out.
    let old = ConfigFile::parse(V0_DEFAULT, "default-v0.toml").unwrap();
    assert_eq!(old.migrated_from, Some(0));
    let new = ConfigFile::embedded_default();
    assert_eq!(old.text, new.text);
}

#[test]
fn migrate_prints_the_file_with_its_comments_and_the_result_loads() {
    let (text, notes) = migrate_text(V0_PAPER, "paper-v0.toml").unwrap();
    assert!(text.contains("schema_version = 1"));
    assert!(text.contains("# The paper's case: Hong, Yuan, Zhu, Li"));
    assert!(text.contains("kb3 = 1e4                      # barrier on eta3 [N]"));
    assert!(text.contains("filter_step = \"euler\""));
    assert!(!text.contains("token"), "{text}");
    for expected in [
        "law.backstepping.filter_step",
        "[law.observer] enabled = false",
        "hmi.token removed",
        "schema_version: 0 -> 1",
    ] {
        assert!(
            notes.iter().any(|n| n.contains(expected)),
            "{expected}: {notes:?}"
        );
    }
    let f = ConfigFile::parse(&text, "migrated.toml").unwrap();
    assert_eq!(f.migrated_from, None);
    // A current file is left as it is.
    let (same, notes) = migrate_text(PAPER_TOML, "paper.toml").unwrap();
    assert_eq!((same.as_str(), notes.len()), (PAPER_TOML, 0));
}

#[test]
fn a_newer_file_is_refused_naming_both_versions() {
    let text = DEFAULT_TOML.replacen("schema_version = 1", "schema_version = 7", 1);
    let e = ConfigFile::parse(&text, "x.toml").unwrap_err().to_string();
    assert!(
        e.starts_with("x.toml: schema_version = 7: the file is written for schema 7, newer than the 1 this build reads"),
        "{e}"
    );
    let text = DEFAULT_TOML.replacen("schema_version = 1", "schema_version = \"1\"", 1);
    let e = ConfigFile::parse(&text, "x.toml").unwrap_err().to_string();
    assert_eq!(
        e,
        "x.toml: schema_version = \"1\": must be an integer in [0, 1]"
    );
    assert_eq!(SCHEMA_VERSION, 1);
}

#[test]
fn a_file_needs_only_the_keys_it_changes() {
    let f = ConfigFile::parse("schema_version = 1\n[law]\nkind = \"pi-ff\"\n", "x.toml").unwrap();
    assert_eq!(f.raw.law.kind, "pi-ff");
    assert_eq!(f.raw.law.backstepping.c1, 15.0);
    assert_eq!(f.raw.machine.id, "shield-1");
    // An empty file is the shipped default, except for its name.
    let empty = ConfigFile::parse("", "empty.toml").unwrap();
    assert_eq!(
        empty.migrated_from,
        Some(0),
        "no schema_version is schema 0"
    );
    assert_eq!(empty.text, ConfigFile::embedded_default().text);
    // Unknown keys are still refused, where they are written.
    let e = ConfigFile::parse("[law]\nkindd = \"pi-ff\"\n", "x.toml").unwrap_err();
    assert!(
        e.to_string()
            .starts_with("x.toml:2:1: law.kindd: unknown field `kindd`"),
        "{e}"
    );
}

#[test]
fn values_are_quoted_as_written() {
    let f = ConfigFile::parse(
        "schema_version = 1\n[actuator]\np_max_n = 7.77e6\nf_u0_n = 9e6\n",
        "x.toml",
    )
    .unwrap();
    let e = f.emulator().unwrap_err().to_string();
    assert_eq!(
        e,
        "x.toml: emulator.safe_thrust_n = 8.5e6 (the shipped default): must be in (0, \
         actuator.p_max_n = 7.77e6]"
    );
    let f = ConfigFile::parse("[plant]\nfs_n = 1_000.0\n", "x.toml").unwrap();
    assert_eq!(
        f.plant().unwrap_err().to_string(),
        "x.toml: plant.fs_n = 1_000.0: must be >= plant.fc_n = 6.99e5"
    );
}

#[test]
fn the_site_file_fills_its_keys_and_a_disagreement_names_both_files() {
    let d = scratch("site");
    write(
        &d,
        "site.toml",
        "schema_version = 1\n[machine]\nid = \"S-7\"\n[cycle]\nperiod_s = 2e-3\n\
         [actuator]\np_max_n = 1.5e7\n",
    );
    let ctl = write(
        &d,
        "controller.toml",
        "schema_version = 1\nsite = \"site.toml\"\n[law]\nkind = \"pi-ff\"\n",
    );
    let f = ConfigFile::load(&ctl).unwrap();
    let site = d.join("site.toml").display().to_string();
    assert_eq!(f.site.as_deref(), Some(site.as_str()));
    assert_eq!(f.machine().unwrap().id, "S-7");
    assert_eq!(f.link().unwrap().period_s, 2e-3);
    assert_eq!(f.link().unwrap().p_max_n, 1.5e7);
    assert_eq!(f.origins.get("cycle.period_s").unwrap().file, site);
    // The same value written twice is no conflict (1.5e7 == 15000000.0).
    let ctl2 = write(
        &d,
        "c2.toml",
        "site = \"site.toml\"\n[actuator]\np_max_n = 15000000.0\n",
    );
    ConfigFile::load(&ctl2).unwrap();
    // Another value is.
    let ctl3 = write(
        &d,
        "c3.toml",
        "site = \"site.toml\"\n[cycle]\nperiod_s = 1e-3\n",
    );
    let e = ConfigFile::load(&ctl3).unwrap_err();
    assert!(matches!(e, ConfigError::Conflict { .. }), "{e}");
    assert_eq!(
        e.to_string(),
        format!(
            "{}: cycle.period_s = 1e-3 disagrees with {site}: cycle.period_s = 2e-3 (the site \
             file owns it: remove it here, or change both)",
            ctl3.display()
        )
    );
    // A site file holds only site keys.
    write(&d, "bad-site.toml", "[hmi]\nlisten = \"0.0.0.0:80\"\n");
    let ctl4 = write(&d, "c4.toml", "site = \"bad-site.toml\"\n");
    let e = ConfigFile::load(&ctl4).unwrap_err().to_string();
    assert!(
        e.contains("bad-site.toml: hmi.listen = \"0.0.0.0:80\": not a site key"),
        "{e}"
    );
    // A missing site file is a read error naming it.
    let ctl5 = write(&d, "c5.toml", "site = \"nowhere.toml\"\n");
    let e = ConfigFile::load(&ctl5).unwrap_err().to_string();
    assert!(e.contains("nowhere.toml: cannot read"), "{e}");
    // An invalid value in the site file names the site file.
    write(&d, "site-bad.toml", "[cycle]\nperiod_s = 5.0\n");
    let ctl6 = write(&d, "c6.toml", "site = \"site-bad.toml\"\n");
    let e = ConfigFile::load(&ctl6)
        .unwrap()
        .cycle()
        .unwrap_err()
        .to_string();
    assert!(
        e.ends_with("site-bad.toml: cycle.period_s = 5.0: must be in [1e-6, 1]"),
        "{e}"
    );
    let _ = fs::remove_dir_all(&d);
}

#[test]
fn diff_lists_the_keys_that_differ_from_the_default() {
    let d = scratch("diff");
    write(&d, "site.toml", "[cycle]\nperiod_s = 2e-3\n");
    let text = "schema_version = 1\nsite = \"site.toml\"\n[law]\nkind = \"pi-ff\"\nfriction_state = \"observer\"\n";
    let (differ, same) = diff(text, "c.toml", Some(&d)).unwrap();
    let keys: Vec<_> = differ.iter().map(|k| k.key.as_str()).collect();
    assert_eq!(keys, ["cycle.period_s", "law.kind"]);
    assert_eq!(differ[0].default.as_deref(), Some("1e-3"));
    assert_eq!(differ[0].value, "2e-3");
    assert!(differ[0].file.ends_with("site.toml"));
    assert_eq!(differ[1].value, "\"pi-ff\"");
    assert_eq!(same, ["law.friction_state"]);
    let (differ, same) = diff(DEFAULT_TOML, "default.toml", None).unwrap();
    assert!(differ.is_empty(), "{differ:?}");
    assert!(same.len() > 80, "{}", same.len());
    let _ = fs::remove_dir_all(&d);
}

/// The files a site installs: each loads through the site file, and the
/// keys the processes compare at connect are the same in all three.
#[test]
fn the_shipped_site_and_process_files_load_and_agree() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config");
    let mut links = Vec::new();
    for name in ["controller.toml", "emulator.toml", "hmi.toml"] {
        let f = ConfigFile::load(&dir.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(f.migrated_from, None, "{name}");
        assert!(f.site.as_deref().unwrap().ends_with("site.toml"), "{name}");
        f.cycle().unwrap();
        f.emulator().unwrap();
        f.hmi().unwrap();
        f.recording().unwrap();
        assert_eq!(f.ipc_prefix().unwrap(), "plc", "{name}");
        links.push((f.link().unwrap(), f.machine().unwrap()));
    }
    assert!(links.windows(2).all(|w| w[0] == w[1]), "{links:?}");
    // The site file alone, as a process would never load it, still parses.
    let site = fs::read_to_string(dir.join("site.toml")).unwrap();
    ConfigFile::parse(&site, "site.toml").unwrap();
}
