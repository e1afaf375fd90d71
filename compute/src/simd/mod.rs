//! The vector operations of each instruction set, defined once, and every kernel of the crate
//! instantiated over them: one module per [`Kernel`](crate::Kernel), each a set of
//! `unsafe fn`s (`zero`, `splat`, `load`, `store`, `fma`, `add`, `max0` on the vector type `V`
//! of `W` lanes) followed by the kernel macros of [`matvec`](crate::matvec),
//! [`panel`](crate::panel) and [`peak`](crate::peak); the x86 modules also compile the
//! [`elementwise`](crate::elementwise) loops with their features (the portable build calls
//! them directly).

#[cfg(target_arch = "x86_64")]
pub(crate) mod avx2;
#[cfg(target_arch = "x86_64")]
pub(crate) mod avx512;
pub(crate) mod portable;

/// The vector operations of one x86 instruction set, compiled with `$features` enabled.
#[cfg(target_arch = "x86_64")]
macro_rules! x86_ops {
    ($features:literal, $V:ident, $W:literal, $setzero:ident, $set1:ident, $loadu:ident,
     $storeu:ident, $fmadd:ident, $add:ident, $max:ident) => {
        use std::arch::x86_64::*;

        type V = $V;
        const W: usize = $W;

        #[inline]
        #[target_feature(enable = $features)]
        unsafe fn zero() -> V {
            $setzero()
        }
        #[inline]
        #[target_feature(enable = $features)]
        unsafe fn splat(x: f32) -> V {
            $set1(x)
        }
        /// # Safety
        /// `p` is valid for reading `W` floats.
        #[inline]
        #[target_feature(enable = $features)]
        unsafe fn load(p: *const f32) -> V {
            // SAFETY: caller guarantees `W` readable floats; the load is unaligned.
            unsafe { $loadu(p) }
        }
        /// # Safety
        /// `p` is valid for writing `W` floats.
        #[inline]
        #[target_feature(enable = $features)]
        unsafe fn store(p: *mut f32, v: V) {
            // SAFETY: caller guarantees `W` writable floats; the store is unaligned.
            unsafe { $storeu(p, v) }
        }
        #[inline]
        #[target_feature(enable = $features)]
        unsafe fn fma(a: V, b: V, c: V) -> V {
            $fmadd(a, b, c)
        }
        #[inline]
        #[target_feature(enable = $features)]
        unsafe fn add(a: V, b: V) -> V {
            $add(a, b)
        }
        #[inline]
        #[target_feature(enable = $features)]
        unsafe fn max0(a: V) -> V {
            $max(a, $setzero())
        }
    };
}
#[cfg(target_arch = "x86_64")]
pub(crate) use x86_ops;
