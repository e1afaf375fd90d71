//! The kernels on 512-bit vectors (AVX-512F): 16 lanes, 32 registers.

super::x86_ops!(
    "avx512f",
    __m512,
    16,
    _mm512_setzero_ps,
    _mm512_set1_ps,
    _mm512_loadu_ps,
    _mm512_storeu_ps,
    _mm512_fmadd_ps,
    _mm512_add_ps,
    _mm512_max_ps
);

crate::matvec::matvec_kernel!(#[target_feature(enable = "avx512f")]);
// 2 × 12 accumulators, 2 weight vectors and the broadcast: 27 of the 32 registers
crate::panel::panel_kernel!(12; [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11]; #[target_feature(enable = "avx512f")]);
crate::peak::peak_kernel!(#[target_feature(enable = "avx512f")]);
crate::elementwise::elementwise_kernel!(#[target_feature(enable = "avx512f")]);
crate::gemm::thin_kernel!(#[target_feature(enable = "avx512f")]);
