//! The kernel paths: one implementation of the inner loops per instruction set, chosen once
//! (when the weights are packed) and checked against the CPU.

use std::fmt;
use std::str::FromStr;

/// An instruction set the kernels have an implementation for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Isa {
    /// x86-64 AVX-512F (x86-64-v4): 32 registers of 16 lanes.
    Avx512,
    /// x86-64 AVX2 with FMA (x86-64-v3): 16 registers of 8 lanes.
    Avx2,
    /// aarch64 Advanced SIMD (NEON): 32 registers of 4 lanes.
    Neon,
    /// Plain Rust for any CPU, the reference of last resort.
    Portable,
}

impl Isa {
    /// Every instruction set, fastest first.
    pub const ALL: [Isa; 4] = [Isa::Avx512, Isa::Avx2, Isa::Neon, Isa::Portable];

    /// The name used by `RAPTR_KERNELS`, `--kernels` and the output headers.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Avx512 => "avx512",
            Isa::Avx2 => "avx2",
            Isa::Neon => "neon",
            Isa::Portable => "portable",
        }
    }

    /// What the CPU must report for this instruction set.
    fn requirement(self) -> &'static str {
        match self {
            Isa::Avx512 => "an x86-64 CPU with AVX-512F",
            Isa::Avx2 => "an x86-64 CPU with AVX2 and FMA",
            Isa::Neon => "an aarch64 CPU (NEON)",
            Isa::Portable => "any CPU",
        }
    }

    /// Whether this CPU runs the instruction set.
    pub fn runs_here(self) -> bool {
        match self {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(target_arch = "aarch64")]
            Isa::Neon => std::arch::is_aarch64_feature_detected!("neon"),
            Isa::Portable => true,
            _ => false,
        }
    }
}

impl fmt::Display for Isa {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Isa {
    type Err = PathError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Isa::ALL
            .into_iter()
            .find(|isa| isa.name() == s)
            .ok_or_else(|| PathError::Unknown(s.to_string()))
    }
}

/// Why a kernel path cannot be had.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum PathError {
    /// The name is none of [`Isa::ALL`]'s.
    Unknown(String),
    /// This CPU does not run the instruction set.
    Unsupported(Isa),
}

impl fmt::Display for PathError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let names = |isas: Vec<Isa>| isas.iter().map(|i| i.name()).collect::<Vec<_>>().join(", ");
        match self {
            PathError::Unknown(name) => write!(
                f,
                "unknown kernel path `{name}`; expected one of: {}",
                names(Isa::ALL.to_vec())
            ),
            PathError::Unsupported(isa) => write!(
                f,
                "the {isa} kernels need {}, which this CPU is not; it runs: {}",
                isa.requirement(),
                names(KernelPath::available().iter().map(|p| p.isa()).collect())
            ),
        }
    }
}

impl std::error::Error for PathError {}

/// The environment variable that names a kernel path for binaries and benchmarks.
pub const KERNELS_VAR: &str = "RAPTR_KERNELS";

/// An instruction set that this CPU runs: only [`KernelPath::best`] and [`KernelPath::new`]
/// make one, so every kernel that holds a `KernelPath` may use its instructions.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct KernelPath(Isa);

impl KernelPath {
    /// The fastest path this CPU runs.
    pub fn best() -> Self {
        Self::available()[0]
    }

    /// `isa`, when this CPU runs it.
    pub fn new(isa: Isa) -> Result<Self, PathError> {
        if isa.runs_here() {
            Ok(Self(isa))
        } else {
            Err(PathError::Unsupported(isa))
        }
    }

    /// The path named `name` (`avx512`, `avx2`, `neon`, `portable`), when this CPU runs it.
    pub fn from_name(name: &str) -> Result<Self, PathError> {
        Self::new(name.parse()?)
    }

    /// The path named by the environment variable [`KERNELS_VAR`], or the best one when it is
    /// unset or empty. For binaries and benchmarks; the library itself takes the path it is
    /// given.
    pub fn from_env() -> Result<Self, PathError> {
        match std::env::var(KERNELS_VAR) {
            Ok(name) if !name.is_empty() => Self::from_name(&name),
            _ => Ok(Self::best()),
        }
    }

    /// Every path this CPU runs, fastest first (the portable one last).
    pub fn available() -> Vec<Self> {
        Isa::ALL
            .into_iter()
            .filter(|isa| isa.runs_here())
            .map(Self)
            .collect()
    }

    /// The instruction set.
    pub fn isa(self) -> Isa {
        self.0
    }

    /// Runs `work` compiled for this path's instruction set: the loops it inlines are
    /// vectorised with its registers and fused multiply-adds (AVX-512 or AVX2+FMA; NEON is
    /// aarch64's baseline, so the NEON and portable paths run `work` as compiled, fused where
    /// that baseline has FMA).
    #[inline(always)]
    pub fn vectorize<W: Vectorized>(self, work: W) -> W::Output {
        match self.0 {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: a `KernelPath` of AVX-512 is only made where the CPU has AVX-512F (and
            // so AVX2 and FMA).
            Isa::Avx512 => unsafe { with_avx512(work) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: a `KernelPath` of AVX2 is only made where the CPU has AVX2 and FMA.
            Isa::Avx2 => unsafe { with_avx2(work) },
            _ => work.run::<BASELINE_FMA>(),
        }
    }
}

/// Whether the target's baseline has fused multiply-adds (every aarch64 CPU does; x86-64 only
/// from x86-64-v3): without them `f32::mul_add` is a slow library call.
pub const BASELINE_FMA: bool = cfg!(any(target_feature = "fma", target_arch = "aarch64"));

/// Work that [`KernelPath::vectorize`] compiles for a kernel path.
pub trait Vectorized {
    /// What the work returns.
    type Output;
    /// Does the work, with fused multiply-adds where `FMA` says. Implementations are
    /// `#[inline(always)]`, so that they are compiled into the path's instruction set.
    fn run<const FMA: bool>(self) -> Self::Output;
}

/// `a * b + c`, fused (one rounding) when `FMA`.
#[inline(always)]
pub fn mul_add<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// `work`, compiled with AVX-512 enabled.
///
/// # Safety
/// The CPU has AVX-512F, AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn with_avx512<W: Vectorized>(work: W) -> W::Output {
    work.run::<true>()
}

/// `work`, compiled with AVX2 and FMA enabled.
///
/// # Safety
/// The CPU has AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn with_avx2<W: Vectorized>(work: W) -> W::Output {
    work.run::<true>()
}

impl fmt::Display for KernelPath {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        self.0.fmt(f)
    }
}
