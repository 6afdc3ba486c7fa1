/* One step of torch's default (single-tensor) Adam with L2 weight decay, in one pass over memory.
 *
 * The per-element arithmetic is that of torch's CPU kernels, in their order (fsbench/adam_kernel.py
 * lists them); every scalar arrives already rounded to float32, as torch rounds a Python scalar.
 * Compiled with -ffp-contract=off: the only fused multiply-adds are the fmaf calls, where torch's
 * vectorised kernels use one. Whether this reproduces torch's bits on a given build is not assumed:
 * fsbench.adam_kernel checks it on a probe before using the kernel.
 */
#include <math.h>
#include <stddef.h>
#if defined(__x86_64__) || defined(__i386__)
#include <immintrin.h>
#endif

/* MKL's VML single-precision square root, Fortran interface (what torch.sqrt calls where torch is built
 * with MKL): n elements of a into r, under a VML mode. */
typedef void (*vml_sqrt_t)(const int *n, const float *a, float *r, const long long *mode);

#ifndef BLOCK
#define BLOCK 2048 /* elements per block: a block's moments and square roots stay in L1/L2 between loops */
#endif

/* How the block's square roots are taken (the kernel's sqrt_kind argument). */
enum { SQRT_IEEE = 0, SQRT_VML_CALL = 1, SQRT_RSQRT_NEWTON = 2, SQRT_RSQRT_NEWTON_BLOCKS = 3 };

int fsbench_has_rsqrt_newton(void) {
#if defined(__SSE__)
    return 1;
#else
    return 0;
#endif
}

#if defined(__SSE__)
/* The arithmetic of MKL's SSE high-accuracy single sqrt kernel (mkl_vml_kernel_sSqrt_EXHAynn, the one MKL
 * runs on AMD CPUs), read off its machine code: y = rsqrtps(x), s = x y, h = y / 2, e = 1/2 - s h,
 * s' = s e + s, h' = h e + h, result (x - s' s') h' + s', every operation rounded (no fused multiply-add);
 * IEEE's sqrt for the lanes it sends to its scalar path (zero, subnormal, x > 0x7f7ff000 as bits, negative,
 * inf, nan). rsqrtps is an approximation each CPU model defines for itself, so this equals MKL's result only
 * on a CPU whose MKL runs that kernel and whose rsqrtps is the one of the vector width used here: the caller
 * (fsbench/adam_kernel.py) checks it against torch.sqrt before using it. */
#if defined(__AVX__)
#define LANES 8
typedef __m256 vf;
#define VLOAD _mm256_loadu_ps
#define VSTORE _mm256_storeu_ps
#define VSET1 _mm256_set1_ps
#define VMUL _mm256_mul_ps
#define VADD _mm256_add_ps
#define VSUB _mm256_sub_ps
#define VRSQRT _mm256_rsqrt_ps
#define VSQRT _mm256_sqrt_ps
#define VNORMAL(x, lo, hi) _mm256_and_ps(_mm256_cmp_ps(x, lo, _CMP_GE_OQ), _mm256_cmp_ps(x, hi, _CMP_LE_OQ))
#define VBLEND(a, b, mask) _mm256_blendv_ps(a, b, mask)
#define VALL(mask) (_mm256_movemask_ps(mask) == 0xff)
#define VNONE(mask) (_mm256_movemask_ps(mask) == 0)
#define VPOSITIVE_BELOW(x, hi) _mm256_and_ps(_mm256_cmp_ps(x, _mm256_setzero_ps(), _CMP_GT_OQ), _mm256_cmp_ps(x, hi, _CMP_LT_OQ))
#else
#define LANES 4
typedef __m128 vf;
#define VLOAD _mm_loadu_ps
#define VSTORE _mm_storeu_ps
#define VSET1 _mm_set1_ps
#define VMUL _mm_mul_ps
#define VADD _mm_add_ps
#define VSUB _mm_sub_ps
#define VRSQRT _mm_rsqrt_ps
#define VSQRT _mm_sqrt_ps
#define VNORMAL(x, lo, hi) _mm_and_ps(_mm_cmpge_ps(x, lo), _mm_cmple_ps(x, hi))
#define VBLEND(a, b, mask) _mm_or_ps(_mm_and_ps(mask, b), _mm_andnot_ps(mask, a))
#define VALL(mask) (_mm_movemask_ps(mask) == 0xf)
#define VNONE(mask) (_mm_movemask_ps(mask) == 0)
#define VPOSITIVE_BELOW(x, hi) _mm_and_ps(_mm_cmpgt_ps(x, _mm_setzero_ps()), _mm_cmplt_ps(x, hi))
#endif

/* The refinement alone, every lane (right for x in [2^-126, 0x7f7ff000] computed without flush-to-zero). */
static inline vf rsqrt_newton_core(vf x) {
    const vf half = VSET1(0.5f);
    const vf y = VRSQRT(x);
    const vf s = VMUL(x, y), h = VMUL(y, half);
    const vf e = VSUB(half, VMUL(s, h));
    const vf s1 = VADD(VMUL(s, e), s), h1 = VADD(VMUL(h, e), h);
    return VADD(VMUL(VSUB(x, VMUL(s1, s1)), h1), s1);
}

static inline vf rsqrt_newton(vf x) {
    const vf lo = VSET1(0x1p-126f), hi = VSET1(0x1.ffe000p+127f); /* 0x00800000, 0x7f7ff000 */
    const vf r = rsqrt_newton_core(x);
    const vf normal = VNORMAL(x, lo, hi);
    if (VALL(normal)) return r; /* the common case: IEEE's sqrt (the divider's time) only where a lane needs it */
    return VBLEND(VSQRT(x), r, normal);
}

/* MXCSR without its six exception-flag bits: the default (round to nearest, all exceptions masked, subnormals
 * kept) and that with flush-to-zero and denormals-are-zero (torch.set_flush_denormal(True), which the runner
 * sets). The one-loop step below runs in either; any other mode (directed rounding, unmasked exceptions, only
 * one of FTZ and DAZ) takes the block path. */
#define CSR_DEFAULT 0x1f80u
#define CSR_FLUSH 0x9fc0u

/* rsqrt_newton computed in the thread's MXCSR (CSR_DEFAULT or CSR_FLUSH), with MKL's bits in both: for x in
 * [2^-100, 0x7f7ff000] every operand and result of the refinement is a normal float (x y, y / 2 and the
 * products with e are >= 2^-91, x - s' s' is 0 or >= x 2^-25, its product with h' >= 2^-76), so flushing
 * changes nothing there; zero, the largest floats, inf and nan take IEEE's sqrt, which flushing does not
 * change either (under flush-to-zero no subnormal x reaches here: x is a result computed in that mode). Only
 * a vector with a lane in (0, 2^-100) under CSR_FLUSH is recomputed with subnormals kept, as the block path
 * does. */
static inline vf rsqrt_newton_thread_mode(vf x, unsigned int csr, int flush) {
    const vf hi = VSET1(0x1.ffe000p+127f);
    const vf r = rsqrt_newton_core(x);
    const vf fast = VNORMAL(x, VSET1(flush ? 0x1p-100f : 0x1p-126f), hi);
    if (VALL(fast)) return r;
    if (flush) {
        const vf tiny = VPOSITIVE_BELOW(x, VSET1(0x1p-100f)); /* 0 < x < 2^-100 (no subnormal constant: DAZ) */
        if (!VNONE(tiny)) {
            /* the compiler does not know that arithmetic depends on MXCSR: the empty asm statements keep it
             * from reusing r (computed flushed) and from moving the recomputation past either switch */
            vf y = x;
            _mm_setcsr((csr & 0xffff003fu) | CSR_DEFAULT);
            __asm__ volatile("" : "+x"(y));
            vf kept = rsqrt_newton(y);
            __asm__ volatile("" : "+x"(kept));
            _mm_setcsr(csr);
            return kept;
        }
    }
    return VBLEND(VSQRT(x), r, VNORMAL(x, VSET1(0x1p-126f), hi));
}

/* n square roots of a into r, n <= BLOCK; the ragged tail goes through the same vector code. Like MKL's
 * kernel under torch's mode (VML_FTZDAZ_OFF), it computes with subnormals kept (MXCSR 0x1f80: no
 * flush-to-zero, no denormals-are-zero, round to nearest) whatever the thread's setting (the runner
 * flushes denormals: torch.set_flush_denormal), and restores the thread's MXCSR afterwards. */
static void rsqrt_newton_block(const float *a, float *r, int n) {
    const unsigned int csr = _mm_getcsr(), wanted = (csr & 0xffff003fu) | CSR_DEFAULT;
    if (wanted != csr) _mm_setcsr(wanted);
    int i = 0;
    for (; i + LANES <= n; i += LANES) VSTORE(r + i, rsqrt_newton(VLOAD(a + i)));
    if (i < n) {
        float in[LANES], out[LANES];
        for (int j = 0; j < LANES; j++) in[j] = i + j < n ? a[i + j] : 1.0f;
        VSTORE(out, rsqrt_newton(VLOAD(in)));
        for (int j = 0; i + j < n; j++) r[i + j] = out[j];
    }
    if (wanted != csr) _mm_setcsr(csr);
}

/* For the check against torch.sqrt: the emulated square root of n floats. */
void fsbench_rsqrt_newton(const float *a, float *r, size_t n) {
    for (size_t start = 0; start < n; start += BLOCK)
        rsqrt_newton_block(a + start, r + start, (int)(n - start < BLOCK ? n - start : BLOCK));
}

/* For the checks: the square root as the one-loop step computes it, in MXCSR mode CSR_FLUSH if flush, else
 * CSR_DEFAULT (set here, the thread's own restored afterwards). Under CSR_FLUSH a subnormal input is read as
 * zero, as every operation then reads it; the step never meets one there (its x is a result computed in
 * that mode). */
void fsbench_rsqrt_newton_one_loop(const float *a, float *r, size_t n, int flush) {
    const unsigned int csr = _mm_getcsr(), wanted = (csr & 0xffff003fu) | (flush ? CSR_FLUSH : CSR_DEFAULT);
    _mm_setcsr(wanted);
    size_t i = 0;
    for (; i + LANES <= n; i += LANES) VSTORE(r + i, rsqrt_newton_thread_mode(VLOAD(a + i), wanted, flush));
    if (i < n) {
        float in[LANES], out[LANES];
        for (size_t j = 0; j < LANES; j++) in[j] = i + j < n ? a[i + j] : 1.0f;
        VSTORE(out, rsqrt_newton_thread_mode(VLOAD(in), wanted, flush));
        for (size_t j = 0; i + j < n; j++) r[i + j] = out[j];
    }
    _mm_setcsr(csr);
}
#else
void fsbench_rsqrt_newton(const float *a, float *r, size_t n) {
    for (size_t i = 0; i < n; i++) r[i] = sqrtf(a[i]);
}

void fsbench_rsqrt_newton_one_loop(const float *a, float *r, size_t n, int flush) {
    (void)flush;
    fsbench_rsqrt_newton(a, r, n);
}
#endif

#if defined(__AVX__) && defined(__FMA__)
#define HAS_ONE_LOOP 1
/* The whole step for one vector of 8 weights at a time, in one loop: the moments, the square root (inline, in
 * the thread's MXCSR: rsqrt_newton_thread_mode), the update. The same operations in the same order as the
 * block path, each of the same rounding (_mm256_fmadd_ps is fmaf per lane), so the same bits, without the
 * block path's three loops, its buffer of square roots and its MXCSR switch per block: 1.1-1.4x its time per
 * weight (benchmarks/bench_minibatch.py). Handles the first n - n % 8 weights. */
static inline __attribute__((always_inline)) void one_loop(
    float *restrict p, const float *restrict g, float *restrict m, float *restrict v, size_t n,
    const int decay, const int small, float weight_decay, float coeff, float beta2, float one_minus_beta2,
    float bias_correction2_sqrt, float eps, float neg_step_size, unsigned int csr, int flush) {
    const __m256 wd = _mm256_set1_ps(weight_decay), co = _mm256_set1_ps(coeff), b2 = _mm256_set1_ps(beta2),
                 omb2 = _mm256_set1_ps(one_minus_beta2), bc2 = _mm256_set1_ps(bias_correction2_sqrt),
                 ep = _mm256_set1_ps(eps), ns = _mm256_set1_ps(neg_step_size);
    for (size_t i = 0; i + 8 <= n; i += 8) {
        const __m256 pi = _mm256_loadu_ps(p + i), gi = _mm256_loadu_ps(g + i), mi = _mm256_loadu_ps(m + i),
                     vi = _mm256_loadu_ps(v + i);
        const __m256 d = decay ? _mm256_fmadd_ps(pi, wd, gi) : gi;
        const __m256 m1 = _mm256_fmadd_ps(co, _mm256_sub_ps(d, mi), small ? mi : d);
        const __m256 v1 = _mm256_fmadd_ps(_mm256_mul_ps(omb2, d), d, _mm256_mul_ps(vi, b2));
        _mm256_storeu_ps(m + i, m1);
        _mm256_storeu_ps(v + i, v1);
        const __m256 denom = _mm256_add_ps(_mm256_div_ps(rsqrt_newton_thread_mode(v1, csr, flush), bc2), ep);
        _mm256_storeu_ps(p + i, _mm256_add_ps(pi, _mm256_div_ps(_mm256_mul_ps(ns, m1), denom)));
    }
}
#else
#define HAS_ONE_LOOP 0
#endif

int fsbench_has_one_loop(void) { return HAS_ONE_LOOP; }

void fsbench_adam_step(float *restrict param, const float *restrict grad, float *restrict exp_avg,
                       float *restrict exp_avg_sq, size_t n, float weight_decay, float lerp_weight,
                       float beta2, float one_minus_beta2, float bias_correction2_sqrt, float eps,
                       float neg_step_size, int sqrt_kind, vml_sqrt_t vml_sqrt, long long vml_mode) {
    float root[BLOCK];
    const int small = fabsf(lerp_weight) < 0.5f; /* torch's lerp picks its formula by the weight */
    const float coeff = small ? lerp_weight : lerp_weight - 1.0f;
#if HAS_ONE_LOOP
    const unsigned int csr = _mm_getcsr(), mode = csr & 0xffc0u;
    if (sqrt_kind == SQRT_RSQRT_NEWTON && (mode == CSR_DEFAULT || mode == CSR_FLUSH)) {
        const size_t done = n - n % 8;
        const int flush = mode == CSR_FLUSH, decay = weight_decay != 0.0f;
#define ONE_LOOP(DECAY, SMALL) one_loop(param, grad, exp_avg, exp_avg_sq, done, DECAY, SMALL, weight_decay, coeff, \
                                        beta2, one_minus_beta2, bias_correction2_sqrt, eps, neg_step_size, csr, flush)
        if (decay && small) ONE_LOOP(1, 1);
        else if (decay) ONE_LOOP(1, 0);
        else if (small) ONE_LOOP(0, 1);
        else ONE_LOOP(0, 0);
#undef ONE_LOOP
        param += done, grad += done, exp_avg += done, exp_avg_sq += done, n -= done; /* the ragged tail: below */
    }
#endif
    for (size_t start = 0; start < n; start += BLOCK) {
        const int k = (int)(n - start < BLOCK ? n - start : BLOCK);
        float *restrict p = param + start, *restrict m = exp_avg + start, *restrict v = exp_avg_sq + start;
        const float *restrict g = grad + start;
        /* grad.add(param, alpha=wd); exp_avg.lerp_(grad, 1 - beta1);
         * exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2) */
        if (weight_decay != 0.0f && small) {
            for (int i = 0; i < k; i++) {
                const float d = fmaf(p[i], weight_decay, g[i]);
                m[i] = fmaf(coeff, d - m[i], m[i]);
                v[i] = fmaf(one_minus_beta2 * d, d, v[i] * beta2);
            }
        } else if (weight_decay != 0.0f) {
            for (int i = 0; i < k; i++) {
                const float d = fmaf(p[i], weight_decay, g[i]);
                m[i] = fmaf(coeff, d - m[i], d);
                v[i] = fmaf(one_minus_beta2 * d, d, v[i] * beta2);
            }
        } else if (small) {
            for (int i = 0; i < k; i++) {
                const float d = g[i];
                m[i] = fmaf(coeff, d - m[i], m[i]);
                v[i] = fmaf(one_minus_beta2 * d, d, v[i] * beta2);
            }
        } else {
            for (int i = 0; i < k; i++) {
                const float d = g[i];
                m[i] = fmaf(coeff, d - m[i], d);
                v[i] = fmaf(one_minus_beta2 * d, d, v[i] * beta2);
            }
        }
        /* exp_avg_sq.sqrt() */
        if (sqrt_kind == SQRT_VML_CALL && vml_sqrt) {
            vml_sqrt(&k, v, root, &vml_mode);
#if defined(__SSE__)
        } else if (sqrt_kind == SQRT_RSQRT_NEWTON || sqrt_kind == SQRT_RSQRT_NEWTON_BLOCKS) {
            rsqrt_newton_block(v, root, k);
#endif
        } else {
            for (int i = 0; i < k; i++) root[i] = sqrtf(v[i]);
        }
        /* denom = (sqrt / bias_correction2_sqrt).add_(eps); param.addcdiv_(exp_avg, denom, value=-step_size) */
        for (int i = 0; i < k; i++) {
            const float denom = root[i] / bias_correction2_sqrt + eps;
            p[i] = p[i] + (neg_step_size * m[i]) / denom;
        }
    }
}
