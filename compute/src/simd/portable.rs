//! The kernels on plain arrays of 8 floats, for any target. Multiply and add stay separate: a
//! fused `mul_add` is a libm call where the target has no FMA instruction.

type V = [f32; 8];
const W: usize = 8;

#[inline(always)]
unsafe fn zero() -> V {
    [0.0; W]
}
#[inline(always)]
unsafe fn splat(x: f32) -> V {
    [x; W]
}
/// # Safety
/// `p` is valid for reading 8 floats.
#[inline(always)]
unsafe fn load(p: *const f32) -> V {
    // SAFETY: caller guarantees 8 readable floats; `read_unaligned` needs no alignment.
    unsafe { p.cast::<V>().read_unaligned() }
}
/// # Safety
/// `p` is valid for writing 8 floats.
#[inline(always)]
unsafe fn store(p: *mut f32, v: V) {
    // SAFETY: caller guarantees 8 writable floats.
    unsafe { p.cast::<V>().write_unaligned(v) }
}
#[inline(always)]
unsafe fn fma(a: V, b: V, c: V) -> V {
    std::array::from_fn(|k| a[k] * b[k] + c[k])
}
#[inline(always)]
unsafe fn add(a: V, b: V) -> V {
    std::array::from_fn(|k| a[k] + b[k])
}
#[inline(always)]
unsafe fn max0(a: V) -> V {
    a.map(|v| v.max(0.0))
}

crate::matvec::matvec_kernel!();
crate::panel::panel_kernel!(4; [1, 2, 3];);
crate::peak::peak_kernel!();
