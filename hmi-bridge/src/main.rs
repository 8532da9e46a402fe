//! `hmi-bridge` binary: see the library for what it does.

fn main() -> std::process::ExitCode {
    hmi_bridge::main_entry()
}
