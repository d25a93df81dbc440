//! The `drivemeta` binary: everything lives in the library.

fn main() -> std::process::ExitCode {
    drivemeta::commands::main()
}
