//! The kernels on 256-bit vectors (AVX2 + FMA): 8 lanes, 16 registers.

super::x86_ops!(
    "avx2,fma",
    __m256,
    8,
    _mm256_setzero_ps,
    _mm256_set1_ps,
    _mm256_loadu_ps,
    _mm256_storeu_ps,
    _mm256_fmadd_ps,
    _mm256_add_ps,
    _mm256_max_ps
);

crate::matvec::matvec_kernel!(#[target_feature(enable = "avx2,fma")]);
// 2 × 6 accumulators, 2 weight vectors and the broadcast: 15 of the 16 registers
crate::panel::panel_kernel!(6; [1, 2, 3, 4, 5]; #[target_feature(enable = "avx2,fma")]);
crate::peak::peak_kernel!(#[target_feature(enable = "avx2,fma")]);
crate::elementwise::elementwise_kernel!(#[target_feature(enable = "avx2,fma")]);
crate::gemm::thin_kernel!(#[target_feature(enable = "avx2,fma")]);
