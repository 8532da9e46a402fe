//! `plant-emulator`: see the library; this only hands over.

fn main() -> std::process::ExitCode {
    plant_emulator::cli::main()
}
