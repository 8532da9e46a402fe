//! `rt-controller config print-default | diff FILE | migrate FILE [--write]`:
//! the configuration files a site keeps across upgrades. The work is in
//! `shield_config::layers`; this prints it.

use std::path::Path;
use std::process::ExitCode;

use shield_config::layers::{self, KeyDiff};
use shield_config::{DEFAULT_TOML, SCHEMA_VERSION, read_file};

use shield_rt::{EXIT_CONFIG, EXIT_RUNTIME};

/// `config print-default`: the shipped default, every key documented.
pub fn print_default() -> ExitCode {
    print!("{DEFAULT_TOML}");
    ExitCode::SUCCESS
}

/// `config diff FILE`: key by key against the shipped default.
pub fn diff(path: &Path) -> ExitCode {
    let result = read_file(path)
        .and_then(|(text, file)| layers::diff(&text, &file, path.parent()).map(|d| (file, d)));
    let (file, (differ, same)) = match result {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(EXIT_CONFIG);
        }
    };
    println!(
        "# {file} against the shipped default (schema {SCHEMA_VERSION}): {} key(s) differ, {} \
         written with the default value",
        differ.len(),
        same.len()
    );
    let width = differ.iter().map(|d| d.key.len()).max().unwrap_or(0);
    for KeyDiff {
        key,
        default,
        value,
        file: from,
    } in &differ
    {
        let default = default.as_deref().unwrap_or("(no default)");
        let from = if *from == file {
            String::new()
        } else {
            format!("  ({from})")
        };
        println!("{key:width$}  {default} -> {value}{from}");
    }
    if !same.is_empty() {
        println!(
            "# written with the default value (a later release's default would not reach them): {}",
            same.join(", ")
        );
    }
    ExitCode::SUCCESS
}

/// `config migrate FILE [--write]`: print the file brought to this schema
/// (comments kept); with `--write`, replace it (the old text kept as
/// FILE.schema<N>.bak).
pub fn migrate(path: &Path, write: bool) -> ExitCode {
    let (text, file) = match read_file(path) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(EXIT_CONFIG);
        }
    };
    let (new, notes) = match layers::migrate_text(&text, &file) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(EXIT_CONFIG);
        }
    };
    if notes.is_empty() {
        eprintln!("{file}: already schema {SCHEMA_VERSION}; nothing to migrate");
        if !write {
            print!("{text}");
        }
        return ExitCode::SUCCESS;
    }
    for n in &notes {
        eprintln!("{file}: {n}");
    }
    // The result must load: a migration that produced a file this build
    // refuses is a defect, never written.
    if let Err(e) = shield_config::ConfigFile::parse_in(&new, &file, path.parent()) {
        eprintln!("error: the migrated {file} does not load: {e}");
        return ExitCode::from(EXIT_CONFIG);
    }
    if !write {
        print!("{new}");
        eprintln!("{file}: not changed (--write replaces it)");
        return ExitCode::SUCCESS;
    }
    let from = layers::read_layer(&text, &file)
        .ok()
        .and_then(|l| l.migrated_from)
        .unwrap_or(0);
    let backup = path.with_file_name(format!(
        "{}.schema{from}.bak",
        path.file_name()
            .map_or_else(String::new, |n| n.to_string_lossy().into_owned())
    ));
    let tmp = path.with_file_name(format!(
        ".{}.migrate",
        path.file_name()
            .map_or_else(String::new, |n| n.to_string_lossy().into_owned())
    ));
    let written = std::fs::copy(path, &backup)
        .and_then(|_| std::fs::write(&tmp, &new))
        .and_then(|()| {
            let perm = std::fs::metadata(path)?.permissions();
            std::fs::set_permissions(&tmp, perm)
        })
        .and_then(|()| std::fs::File::open(&tmp)?.sync_all())
        .and_then(|()| std::fs::rename(&tmp, path));
    match written {
        Ok(()) => {
            eprintln!(
                "{file}: migrated to schema {SCHEMA_VERSION}; the old text is in {}",
                backup.display()
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            eprintln!("error: {file}: cannot write: {e}");
            ExitCode::from(EXIT_RUNTIME)
        }
    }
}
