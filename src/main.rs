//! The `drivemeta` binary: everything lives in the library.

/// mimalloc instead of glibc's allocator: the stages allocate a row per frame on one thread
/// and free it on the writer's, which glibc served with lock traffic and consolidation that
/// took a sixth of a weather run's CPU.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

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
