//! Which vector instructions the kernels use. Every routine with vector forms asks `level()`
//! at run time and takes the widest form it allows, so that one build runs, at its best, on
//! any x86-64 CPU.

/// The widest vector instructions the kernels use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Level {
    Portable,
    /// AVX2 and FMA.
    Avx2,
    /// AVX-512F, with AVX2 and FMA.
    Avx512,
}

/// The CPU's level, or a lower one if the environment variable `MAN_SIMD` names it
/// (`avx2` or `portable`): to compare the forms in one build, or to get on this CPU the
/// numbers of one without AVX-512 (their sums are in another order). Read once per process.
pub fn level() -> Level {
    static LEVEL: std::sync::OnceLock<Level> = std::sync::OnceLock::new();
    *LEVEL.get_or_init(|| {
        let cpu = cpu_level();
        match std::env::var("MAN_SIMD").as_deref() {
            Ok("portable") => Level::Portable,
            Ok("avx2") => cpu.min(Level::Avx2),
            _ => cpu,
        }
    })
}

/// The CPU's level, whatever `MAN_SIMD` says (the tests run every form it allows).
pub(crate) fn cpu_level() -> Level {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::is_x86_feature_detected as has;
        if has!("avx2") && has!("fma") {
            return if has!("avx512f") { Level::Avx512 } else { Level::Avx2 };
        }
    }
    Level::Portable
}
