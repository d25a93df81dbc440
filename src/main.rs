//! The `drivemeta` binary: everything lives in the library.

fn main() -> std::process::ExitCode {
    // .cargo/config.toml builds with FMA instructions; refuse clearly rather than crash on a
    // CPU without them.
    #[cfg(all(target_arch = "x86_64", target_feature = "fma"))]
    if !std::arch::is_x86_feature_detected!("fma") {
        eprintln!(
            "drivemeta: this build uses FMA instructions, which this CPU lacks; rebuild without \
             the target-feature setting in .cargo/config.toml"
        );
        return std::process::ExitCode::from(1);
    }
    drivemeta::commands::main()
}
