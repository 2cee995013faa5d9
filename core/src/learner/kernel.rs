//! Which compute kernel the learner's arithmetic runs on. The kernels sum in different orders
//! (AVX-512 and AVX2 fuse multiply and add, each in its own register blocks; the portable
//! kernel does neither), so a learner's bytes depend on the kernel: the same seed on the same
//! kernel gives the same bytes on every machine, and nothing is promised across kernels beyond
//! learning alike.
//!
//! The process's kernel comes from `ABS_KERNEL` (`portable`, `avx2`, `avx512` or `auto`, the
//! default: AVX-512 where the processor has it, else AVX2 with FMA, else portable), read once;
//! a thread may run a closure on another kernel with [`with`].

use std::cell::Cell;
use std::sync::OnceLock;

/// The environment variable that picks the kernel.
pub const VARIABLE: &str = "ABS_KERNEL";

/// A compute kernel for the learner's GEMM, transposition and Adam update.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Kernel {
    /// Plain loops in a fixed order, no fused multiply-add: the same bytes on every processor
    /// the binary runs on.
    Portable,
    /// AVX-512F: 8 × 32 register blocks with fused multiply-add, and Adam's square root and
    /// division from refined estimates.
    Avx512,
    /// AVX2 with FMA: 6 × 16 register blocks with fused multiply-add, 8 × 8 register
    /// transposes, and Adam with fused multiply-add and an exact square root and division.
    Avx2,
}

/// The learner backend these kernels belong to (`tch` is another).
pub const BACKEND: &str = "native";

impl Kernel {
    /// Every kernel, by name.
    pub const ALL: [Kernel; 3] = [Kernel::Portable, Kernel::Avx2, Kernel::Avx512];

    /// Its name, as `ABS_KERNEL`, records and workers spell it.
    pub fn name(self) -> &'static str {
        match self {
            Kernel::Portable => "portable",
            Kernel::Avx512 => "avx512",
            Kernel::Avx2 => "avx2",
        }
    }

    /// Whether this processor can run it.
    pub fn available(self) -> bool {
        match self {
            Kernel::Portable => true,
            Kernel::Avx512 => avx512_present(),
            Kernel::Avx2 => avx2_present(),
        }
    }

    /// What this kernel needs of the processor, for messages.
    fn needs(self) -> &'static str {
        match self {
            Kernel::Portable => "nothing",
            Kernel::Avx512 => "AVX-512F",
            Kernel::Avx2 => "AVX2 and FMA",
        }
    }

    /// The fastest kernel this processor runs.
    pub fn fastest() -> Kernel {
        [Kernel::Avx512, Kernel::Avx2]
            .into_iter()
            .find(|kernel| kernel.available())
            .unwrap_or(Kernel::Portable)
    }

    /// The kernel a value of `ABS_KERNEL` names (`auto`, or nothing, is the fastest one here).
    pub fn parse(value: Option<&str>) -> Result<Kernel, String> {
        let value = value.map(str::trim).unwrap_or("");
        let kernel = match value.to_ascii_lowercase().as_str() {
            "" | "auto" => return Ok(Kernel::fastest()),
            "portable" => Kernel::Portable,
            "avx512" => Kernel::Avx512,
            "avx2" => Kernel::Avx2,
            other => {
                return Err(format!(
                    "{VARIABLE}={other:?} names no kernel: use portable, avx2, avx512 or auto"
                ));
            }
        };
        if !kernel.available() {
            return Err(format!(
                "{VARIABLE}={} but this processor lacks {}: use portable or auto (here: {})",
                kernel.name(),
                kernel.needs(),
                Kernel::fastest()
            ));
        }
        Ok(kernel)
    }
}

impl std::fmt::Display for Kernel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

fn avx2_present() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

fn avx512_present() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

static PROCESS: OnceLock<Result<Kernel, String>> = OnceLock::new();

thread_local! {
    static OVERRIDE: Cell<Option<Kernel>> = const { Cell::new(None) };
}

/// The process's kernel as `ABS_KERNEL` chooses it, or what is wrong with the variable. Commands
/// call this first, so that a bad value stops them with the reason before any work.
pub fn configured() -> Result<Kernel, String> {
    PROCESS.get_or_init(|| Kernel::parse(std::env::var(VARIABLE).ok().as_deref())).clone()
}

/// The kernel this thread computes on now.
///
/// # Panics
/// If `ABS_KERNEL` is invalid and no [`with`] is in force (commands check [`configured`] first).
pub fn current() -> Kernel {
    OVERRIDE.with(Cell::get).unwrap_or_else(|| match configured() {
        Ok(kernel) => kernel,
        Err(message) => panic!("{message}"),
    })
}

/// Run `work` on this thread with `kernel`, whatever the process's kernel.
///
/// # Panics
/// If this processor cannot run `kernel`.
pub fn with<T>(kernel: Kernel, work: impl FnOnce() -> T) -> T {
    assert!(kernel.available(), "this processor cannot run the {kernel} kernel");
    struct Restore(Option<Kernel>);
    impl Drop for Restore {
        fn drop(&mut self) {
            OVERRIDE.with(|cell| cell.set(self.0));
        }
    }
    let _restore = Restore(OVERRIDE.with(|cell| cell.replace(Some(kernel))));
    work()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_back_and_bad_values_say_what_is_allowed() {
        for kernel in Kernel::ALL.into_iter().filter(|k| k.available()) {
            assert_eq!(Kernel::parse(Some(kernel.name())), Ok(kernel));
            assert_eq!(Kernel::parse(Some(&kernel.name().to_uppercase())), Ok(kernel));
        }
        let auto = Kernel::parse(None).unwrap();
        assert_eq!(Kernel::parse(Some("auto")), Ok(auto));
        let expected = if avx512_present() {
            Kernel::Avx512
        } else if avx2_present() {
            Kernel::Avx2
        } else {
            Kernel::Portable
        };
        assert_eq!(auto, expected, "auto picks avx512, then avx2, then portable");
        let error = Kernel::parse(Some("sse9")).unwrap_err();
        assert!(error.contains("ABS_KERNEL=\"sse9\"") && error.contains("avx2"), "{error}");
        if !avx512_present() {
            assert!(Kernel::parse(Some("avx512")).unwrap_err().contains("lacks AVX-512F"));
        }
        if !avx2_present() {
            assert!(Kernel::parse(Some("avx2")).unwrap_err().contains("lacks AVX2 and FMA"));
        }
    }

    #[test]
    fn with_overrides_this_thread_only_and_restores() {
        let before = current();
        with(Kernel::Portable, || {
            assert_eq!(current(), Kernel::Portable);
            std::thread::spawn(move || assert_eq!(current(), before)).join().unwrap();
        });
        assert_eq!(current(), before);
    }
}
