//! Stage zero: what a file means once its schema version, its site file and
//! the shipped defaults are applied.
//!
//! A configuration is read in layers, each key from the first that sets it:
//!
//! 1. the process file (`controller.toml`, `emulator.toml`, `hmi.toml`, or
//!    one file for the whole stack);
//! 2. the site file it names with `site = "site.toml"` (relative to the
//!    process file): only the keys every process of a machine shares
//!    ([`SITE_KEYS`]), and a process file that sets one of them differently
//!    is refused naming both files and both values;
//! 3. the shipped default (`config/default.toml`, embedded): every key not
//!    written anywhere has the value documented there.
//!
//! Every file carries `schema_version` (absent: 0, the first release). An
//! older file is migrated in memory ([`migrate`]: the keys it left implicit
//! are written out with the values they had then, removed keys dropped) and
//! the process says so; `rt-controller config migrate FILE` prints the same
//! migration with the file's comments kept. A file newer than this build is
//! refused naming both versions.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use toml_edit::{DocumentMut, Item, Table, Value};

use crate::ConfigError;

/// The schema this build reads and writes.
pub const SCHEMA_VERSION: i64 = 1;

/// The keys a site file owns: what every process of one machine must agree
/// on (the link check compares the period, P_max, V_max and the machine id
/// again when the processes connect).
pub const SITE_KEYS: [&str; 9] = [
    "machine.id",
    "machine.manufacturer",
    "machine.model",
    "machine.serial_number",
    "cycle.period_s",
    "actuator.p_max_n",
    "reference.velocity_max_mps",
    "ipc.prefix",
    "ipc.root_dir",
];

/// Where a key's value was written: the file, the value's text as written
/// (`7.77e6`, not `7770000`), and the 1-based line and column of the key
/// and of the value.
#[derive(Debug, Clone, PartialEq)]
pub struct Origin {
    /// File name.
    pub file: String,
    /// The value as written.
    pub text: String,
    /// Line and column of the key.
    pub key_at: (usize, usize),
    /// Line and column of the value.
    pub value_at: (usize, usize),
}

/// Every key a file wrote (dotted paths; array elements as `key[i]`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Origins(BTreeMap<String, Origin>);

impl Origins {
    /// Where `key` was written, if it was.
    pub fn get(&self, key: &str) -> Option<&Origin> {
        self.0.get(key)
    }

    /// Every key written, in order.
    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.0.keys().map(String::as_str)
    }
}

/// A file read through every layer.
#[derive(Debug, Clone)]
pub struct Layered {
    /// The effective tables: every key of the schema present.
    pub table: toml::Table,
    /// Where each written key came from (the process file, the site file).
    pub origins: Origins,
    /// The file's schema version when older than this build's.
    pub migrated_from: Option<i64>,
    /// What the migration did, one line per change.
    pub notes: Vec<String>,
    /// The site file, if the process file names one.
    pub site: Option<String>,
}

/// One file after syntax, version and migration, before layering.
#[derive(Debug)]
pub struct FileLayer {
    /// The document, migrated to [`SCHEMA_VERSION`] (comments kept).
    pub doc: DocumentMut,
    /// The keys as the file wrote them.
    pub origins: Origins,
    /// The version as written, when older.
    pub migrated_from: Option<i64>,
    /// The migration's notes.
    pub notes: Vec<String>,
}

/// Syntax, schema version and migration of one file's text.
pub fn read_layer(text: &str, file: &str) -> Result<FileLayer, ConfigError> {
    let spanned = toml_edit::Document::parse(text).map_err(|e| {
        let (line, column) = e.span().map_or((0, 0), |s| line_col(text, s.start));
        ConfigError::Parse {
            file: file.to_string(),
            line,
            column,
            key: String::new(),
            message: e.message().trim().replace('\n', " "),
        }
    })?;
    let mut origins = Origins::default();
    collect(spanned.as_table(), "", text, file, &mut origins);
    let mut doc = spanned.into_mut();
    let version = match doc.get("schema_version") {
        None => 0,
        Some(item) => match item.as_integer() {
            Some(v) if v >= 0 => v,
            _ => {
                return Err(invalid(
                    file,
                    "schema_version",
                    origin_text(&origins, "schema_version", item),
                    &format!("must be an integer in [0, {SCHEMA_VERSION}]"),
                ));
            }
        },
    };
    if version > SCHEMA_VERSION {
        return Err(invalid(
            file,
            "schema_version",
            version.to_string(),
            &format!(
                "the file is written for schema {version}, newer than the {SCHEMA_VERSION} this \
                 build reads (shield-plc {}); install the newer software, or use a file for \
                 schema {SCHEMA_VERSION}",
                env!("CARGO_PKG_VERSION")
            ),
        ));
    }
    let notes = migrate(&mut doc, version);
    Ok(FileLayer {
        doc,
        origins,
        migrated_from: (version < SCHEMA_VERSION).then_some(version),
        notes,
    })
}

/// Bring `doc` from schema `from` to [`SCHEMA_VERSION`]; returns one note
/// per change. The one definition of every migration: the loader applies it
/// in memory, `config migrate` prints its result.
pub fn migrate(doc: &mut DocumentMut, from: i64) -> Vec<String> {
    let mut notes = Vec::new();
    if from < 1 {
        migrate_0_to_1(doc, &mut notes);
    }
    if from < SCHEMA_VERSION {
        let mut v = toml_edit::value(SCHEMA_VERSION);
        if let Some(d) = v.as_value_mut() {
            d.decor_mut().set_suffix(
                "  # the configuration schema (rt-controller config migrate updates older files)",
            );
        }
        // Root keys print before the first table, so it lands at the top.
        doc.insert("schema_version", v);
        notes.push(format!("schema_version: {from} -> {SCHEMA_VERSION}"));
    }
    notes
}

/// Schema 0 (the first release) to 1: the keys the first release left
/// implicit, with the values they had there (the shipped default of schema
/// 1 differs), and the shared HMI token removed (operators have accounts).
fn migrate_0_to_1(doc: &mut DocumentMut, notes: &mut Vec<String>) {
    if let Some(b) = table_mut(doc, &["law", "backstepping"]) {
        for (key, v, was) in [
            ("filter_step", Value::from("euler"), "\"euler\""),
            ("theta2_max", Value::from(f64::INFINITY), "inf"),
            ("estimate_prior", Value::from("zero"), "\"zero\""),
        ] {
            if !b.contains_key(key) {
                b.insert(key, Item::Value(v));
                notes.push(format!(
                    "law.backstepping.{key} = {was} written out (schema 0's value when absent)"
                ));
            }
        }
    }
    if let Some(law) = table_mut(doc, &["law"])
        && !law.contains_key("observer")
    {
        // Schema 0 without [law.observer]: the paper's law, no observer
        // (LoadObserverConfig::OFF).
        let mut t = Table::new();
        for (key, v) in [
            ("enabled", "false"),
            ("bandwidth_rad_per_s", "100.0"),
            ("delay_samples", "1"),
            ("mass_kg", "4.5e5"),
            ("thrust_margin", "0.98"),
            ("feed_law", "false"),
            ("capture_s", "0.0"),
            ("governor_tau_s", "0.05"),
        ] {
            let v: Value = v.parse().expect("a TOML literal");
            t.insert(key, Item::Value(v));
        }
        law.insert("observer", Item::Table(t));
        notes.push(
            "[law.observer] enabled = false written out (schema 0 without the table: no \
             load observer)"
                .to_string(),
        );
    }
    if let Some(hmi) = table_mut(doc, &["hmi"]) {
        for key in ["token_env", "token"] {
            if hmi.remove(key).is_some() {
                notes.push(format!(
                    "hmi.{key} removed: each operator has an account now \
                     (hmi-bridge user add NAME --role operator)"
                ));
            }
        }
    }
}

fn table_mut<'a>(doc: &'a mut DocumentMut, path: &[&str]) -> Option<&'a mut Table> {
    let mut t = doc.as_table_mut();
    for key in path {
        t = t.get_mut(key)?.as_table_mut()?;
    }
    Some(t)
}

/// A process file's text through every layer; `dir` resolves its `site`
/// path (the process file's directory; None: the current directory).
pub fn layered(text: &str, file: &str, dir: Option<&Path>) -> Result<Layered, ConfigError> {
    let FileLayer {
        mut doc,
        mut origins,
        migrated_from,
        mut notes,
    } = read_layer(text, file)?;
    let mut site_name = None;
    if let Some(item) = doc.remove("site") {
        let Some(rel) = item.as_str() else {
            return Err(invalid(
                file,
                "site",
                origin_text(&origins, "site", &item),
                "must be the path of the site file, e.g. \"site.toml\"",
            ));
        };
        let path = match dir {
            Some(d) if Path::new(rel).is_relative() => d.join(rel),
            _ => PathBuf::from(rel),
        };
        let (site_text, site_file) = crate::read_file(&path)?;
        let site = read_layer(&site_text, &site_file)?;
        if let Some(v) = site.migrated_from {
            notes.push(format!(
                "{site_file}: schema_version {v} migrated in memory"
            ));
        }
        notes.extend(site.notes.iter().map(|n| format!("{site_file}: {n}")));
        merge_site(&mut doc, &mut origins, file, site, &site_file)?;
        site_name = Some(site_file);
    }
    doc.remove("schema_version");
    let mut table: toml::Table = doc
        .to_string()
        .parse()
        .expect("a document toml_edit printed is valid TOML");
    fill_defaults(&mut table, shipped_defaults());
    Ok(Layered {
        table,
        origins,
        migrated_from,
        notes,
        site: site_name,
    })
}

/// The site file's keys into the process document: only [`SITE_KEYS`], and
/// a key both set must have the same value.
fn merge_site(
    doc: &mut DocumentMut,
    origins: &mut Origins,
    file: &str,
    site: FileLayer,
    site_file: &str,
) -> Result<(), ConfigError> {
    let mut leaves = Vec::new();
    leaf_keys(site.doc.as_table(), "", &mut leaves);
    for (key, value) in leaves {
        if key == "schema_version" {
            continue;
        }
        if !SITE_KEYS.contains(&key.as_str()) {
            return Err(invalid(
                site_file,
                &key,
                site.origins
                    .get(&key)
                    .map_or_else(|| value.to_string(), |o| o.text.clone()),
                &format!(
                    "not a site key (a site file holds only {}); set it in the process file",
                    SITE_KEYS.join(", ")
                ),
            ));
        }
        let path: Vec<&str> = key.split('.').collect();
        let (tables, leaf) = path.split_at(path.len() - 1);
        let mut t = doc.as_table_mut();
        for name in tables {
            if !t.contains_key(name) {
                let mut new = Table::new();
                new.set_implicit(true);
                t.insert(name, Item::Table(new));
            }
            t = match t.get_mut(name).and_then(Item::as_table_mut) {
                Some(t) => t,
                None => {
                    return Err(invalid(
                        file,
                        name,
                        "(not a table)".into(),
                        "must be a table",
                    ));
                }
            };
        }
        let site_origin = site.origins.get(&key).cloned();
        let site_text = site_origin
            .as_ref()
            .map_or_else(|| value.to_string(), |o| o.text.clone());
        match t.get(leaf[0]) {
            Some(ours) => {
                let ours_v = ours.as_value().map(scalar_of);
                if ours_v != Some(scalar_of(&value)) {
                    let ours_text = origins
                        .get(&key)
                        .map_or_else(|| ours.to_string(), |o| o.text.clone());
                    return Err(ConfigError::Conflict {
                        key: key.clone(),
                        file: file.to_string(),
                        value: ours_text,
                        site_file: site_file.to_string(),
                        site_value: site_text,
                    });
                }
            }
            None => {
                t.insert(leaf[0], Item::Value(value.clone()));
                if let Some(o) = site_origin {
                    origins.0.insert(key.clone(), o);
                }
            }
        }
    }
    Ok(())
}

/// A value without its formatting, for comparison (1e-3 and 0.001 agree).
fn scalar_of(v: &Value) -> toml::Value {
    let text = format!("x = {}", v.clone().decorated("", ""));
    let t: toml::Table = text.parse().expect("a printed value is valid TOML");
    t["x"].clone()
}

fn leaf_keys(t: &Table, prefix: &str, out: &mut Vec<(String, Value)>) {
    for (k, item) in t.iter() {
        let key = join(prefix, k);
        match item {
            Item::Table(sub) => leaf_keys(sub, &key, out),
            Item::Value(Value::InlineTable(it)) => {
                let sub = it.clone().into_table();
                leaf_keys(&sub, &key, out);
            }
            Item::Value(v) => out.push((key, v.clone())),
            Item::ArrayOfTables(_) | Item::None => {}
        }
    }
}

/// Every key `defaults` has and `t` lacks, recursively.
pub fn fill_defaults(t: &mut toml::Table, defaults: &toml::Table) {
    for (k, d) in defaults {
        match (t.get_mut(k), d) {
            (None, _) => {
                t.insert(k.clone(), d.clone());
            }
            (Some(toml::Value::Table(sub)), toml::Value::Table(dsub)) => fill_defaults(sub, dsub),
            _ => {}
        }
    }
}

/// The shipped default's tables (`config/default.toml`).
pub fn shipped_defaults() -> &'static toml::Table {
    static T: OnceLock<toml::Table> = OnceLock::new();
    T.get_or_init(|| {
        let mut t: toml::Table = crate::DEFAULT_TOML
            .parse()
            .expect("the shipped default.toml is valid TOML");
        t.remove("schema_version");
        t
    })
}

/// Where the shipped default writes each key (its values as written).
pub fn shipped_origins() -> &'static Origins {
    static O: OnceLock<Origins> = OnceLock::new();
    O.get_or_init(|| {
        read_layer(crate::DEFAULT_TOML, "<embedded default>")
            .expect("the shipped default.toml is valid")
            .origins
    })
}

fn collect(t: &Table, prefix: &str, text: &str, file: &str, out: &mut Origins) {
    for (k, item) in t.iter() {
        let key = join(prefix, k);
        let key_at = t
            .key(k)
            .and_then(toml_edit::Key::span)
            .map_or((0, 0), |s| line_col(text, s.start));
        match item {
            Item::Table(sub) => {
                // The table itself: where a key it lacks is reported.
                if key_at != (0, 0) {
                    out.0.insert(
                        key.clone(),
                        Origin {
                            file: file.to_string(),
                            text: String::new(),
                            key_at,
                            value_at: key_at,
                        },
                    );
                }
                collect(sub, &key, text, file, out);
            }
            Item::Value(v) => collect_value(v, &key, key_at, text, file, out),
            Item::ArrayOfTables(_) | Item::None => {}
        }
    }
}

fn collect_value(
    v: &Value,
    key: &str,
    key_at: (usize, usize),
    text: &str,
    file: &str,
    out: &mut Origins,
) {
    let Some(span) = v.span() else { return };
    let value_at = line_col(text, span.start);
    out.0.insert(
        key.to_string(),
        Origin {
            file: file.to_string(),
            text: text[span].to_string(),
            key_at,
            value_at,
        },
    );
    match v {
        Value::Array(a) => {
            for (i, e) in a.iter().enumerate() {
                let at = e.span().map_or(value_at, |s| line_col(text, s.start));
                collect_value(e, &format!("{key}[{i}]"), at, text, file, out);
            }
        }
        Value::InlineTable(it) => {
            for (k, e) in it.iter() {
                let at = it
                    .key(k)
                    .and_then(toml_edit::Key::span)
                    .map_or(value_at, |s| line_col(text, s.start));
                collect_value(e, &join(key, k), at, text, file, out);
            }
        }
        _ => {}
    }
}

fn join(prefix: &str, k: &str) -> String {
    if prefix.is_empty() {
        k.to_string()
    } else {
        format!("{prefix}.{k}")
    }
}

/// 1-based line and column of byte `at` of `text`.
pub fn line_col(text: &str, at: usize) -> (usize, usize) {
    let before = &text[..at.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let column = before.len() - before.rfind('\n').map_or(0, |i| i + 1) + 1;
    (line, column)
}

fn origin_text(origins: &Origins, key: &str, item: &Item) -> String {
    origins
        .get(key)
        .map_or_else(|| item.to_string().trim().to_string(), |o| o.text.clone())
}

fn invalid(file: &str, key: &str, value: String, allowed: &str) -> ConfigError {
    ConfigError::Invalid {
        file: file.to_string(),
        key: key.to_string(),
        value,
        allowed: allowed.to_string(),
    }
}

/// `config migrate`: the file's text brought to [`SCHEMA_VERSION`] with its
/// comments and layout kept, and the notes of what changed (empty: already
/// current). The site file it names is not touched (migrate it on its own).
pub fn migrate_text(text: &str, file: &str) -> Result<(String, Vec<String>), ConfigError> {
    let layer = read_layer(text, file)?;
    if layer.migrated_from.is_none() {
        return Ok((text.to_string(), Vec::new()));
    }
    Ok((layer.doc.to_string(), layer.notes))
}

/// One key of `config diff`.
#[derive(Debug, Clone, PartialEq)]
pub struct KeyDiff {
    /// Dotted key.
    pub key: String,
    /// The shipped default as written there (None: the default has no such key).
    pub default: Option<String>,
    /// The effective value, as written where it was written.
    pub value: String,
    /// The file that wrote it.
    pub file: String,
}

/// `config diff`: every key the file (through its site file) sets to a value
/// other than the shipped default's, and the keys it writes with the default
/// value (redundant: a later default would not reach them).
pub fn diff(
    text: &str,
    file: &str,
    dir: Option<&Path>,
) -> Result<(Vec<KeyDiff>, Vec<String>), ConfigError> {
    let l = layered(text, file, dir)?;
    let mut ours = Vec::new();
    flatten(&l.table, "", &mut ours);
    let mut theirs = Vec::new();
    flatten(shipped_defaults(), "", &mut theirs);
    let theirs: BTreeMap<String, toml::Value> = theirs.into_iter().collect();
    let shipped = shipped_origins();
    let mut differ = Vec::new();
    let mut same = Vec::new();
    for (key, value) in ours {
        let written = l.origins.get(&key);
        match theirs.get(&key) {
            Some(d) if *d == value => {
                if written.is_some() {
                    same.push(key);
                }
            }
            d => differ.push(KeyDiff {
                default: d.map(|d| {
                    shipped
                        .get(&key)
                        .map_or_else(|| d.to_string(), |o| o.text.clone())
                }),
                value: written.map_or_else(|| value.to_string(), |o| o.text.clone()),
                file: written.map_or_else(|| file.to_string(), |o| o.file.clone()),
                key,
            }),
        }
    }
    Ok((differ, same))
}

/// Leaves of a table as dotted keys (arrays are one value).
fn flatten(t: &toml::Table, prefix: &str, out: &mut Vec<(String, toml::Value)>) {
    for (k, v) in t {
        let key = join(prefix, k);
        match v {
            toml::Value::Table(sub) => flatten(sub, &key, out),
            v => out.push((key, v.clone())),
        }
    }
}
