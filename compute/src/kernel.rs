//! Which instruction set the kernels run on, chosen once at run time for the CPU they meet.

use std::fmt;

/// An instruction set every kernel of this crate is instantiated for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Kernel {
    /// 512-bit vectors (x86-64 with AVX-512F).
    Avx512,
    /// 256-bit vectors with FMA (x86-64 with AVX2 and FMA).
    Avx2Fma,
    /// Plain Rust arrays for any target (vectorised for the baseline instruction set).
    Portable,
}

/// The requested kernel needs CPU features this machine lacks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("kernel `{0}` is not supported by this CPU")]
pub struct KernelUnavailable(pub Kernel);

impl Kernel {
    /// Every kernel, fastest first.
    pub const ALL: [Kernel; 3] = [Kernel::Avx512, Kernel::Avx2Fma, Kernel::Portable];

    /// The fastest kernel this CPU runs (`cpuid`, cached by std).
    pub fn best() -> Kernel {
        Kernel::ALL
            .into_iter()
            .find(|k| k.is_available())
            .unwrap_or(Kernel::Portable)
    }

    /// The kernels this CPU runs, fastest first.
    pub fn available() -> Vec<Kernel> {
        Kernel::ALL
            .into_iter()
            .filter(|k| k.is_available())
            .collect()
    }

    /// Whether this CPU has the features the kernel needs.
    pub fn is_available(self) -> bool {
        match self {
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2Fma => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            Kernel::Portable => true,
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// `self` if this CPU runs it.
    pub fn checked(self) -> Result<Kernel, KernelUnavailable> {
        if self.is_available() {
            Ok(self)
        } else {
            Err(KernelUnavailable(self))
        }
    }

    /// The name used on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            Kernel::Avx512 => "avx512",
            Kernel::Avx2Fma => "avx2",
            Kernel::Portable => "portable",
        }
    }

    /// Parses a name from [`Kernel::name`].
    pub fn from_name(name: &str) -> Option<Kernel> {
        Kernel::ALL.into_iter().find(|k| k.name() == name)
    }

    /// f32 lanes per vector.
    pub fn lanes(self) -> usize {
        match self {
            Kernel::Avx512 => 16,
            Kernel::Avx2Fma | Kernel::Portable => 8,
        }
    }
}

impl fmt::Display for Kernel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A kernel as a user picks it: `auto` (the fastest this CPU runs) or one by name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KernelChoice {
    /// [`Kernel::best`].
    Auto,
    /// This kernel (refused where the CPU lacks it).
    Named(Kernel),
}

impl KernelChoice {
    /// Every choice, `auto` first.
    pub const ALL: [KernelChoice; 4] = [
        KernelChoice::Auto,
        KernelChoice::Named(Kernel::ALL[0]),
        KernelChoice::Named(Kernel::ALL[1]),
        KernelChoice::Named(Kernel::ALL[2]),
    ];

    /// `auto` or the kernel's name.
    pub fn name(self) -> &'static str {
        match self {
            KernelChoice::Auto => "auto",
            KernelChoice::Named(k) => k.name(),
        }
    }

    /// The named kernel; `None` for `auto`.
    pub fn kernel(self) -> Option<Kernel> {
        match self {
            KernelChoice::Auto => None,
            KernelChoice::Named(k) => Some(k),
        }
    }
}

#[cfg(feature = "clap")]
impl clap::ValueEnum for KernelChoice {
    fn value_variants<'a>() -> &'a [Self] {
        &KernelChoice::ALL
    }
    fn to_possible_value(&self) -> Option<clap::builder::PossibleValue> {
        Some(clap::builder::PossibleValue::new(self.name()))
    }
}
