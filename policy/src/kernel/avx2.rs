//! The dense kernel on 256-bit vectors (AVX2 + FMA): 8 lanes, tiles of up to 8 vectors.

super::x86_kernel!(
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
