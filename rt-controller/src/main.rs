//! `rt-controller`: see the library for everything; this only hands over.

fn main() -> std::process::ExitCode {
    rt_controller::cli::main()
}
