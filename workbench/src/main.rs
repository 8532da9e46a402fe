//! `shield-workbench`: see the library for everything; this only hands over.

fn main() -> std::process::ExitCode {
    shield_workbench::cli::main()
}
