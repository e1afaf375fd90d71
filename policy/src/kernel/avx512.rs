//! The dense kernel on 512-bit vectors (AVX-512F): 16 lanes, tiles of up to 16 vectors.

super::x86_kernel!(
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
