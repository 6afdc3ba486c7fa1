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

/* MKL's VML single-precision square root, Fortran interface (what torch.sqrt calls where torch is built
 * with MKL): n elements of a into r, under a VML mode. */
typedef void (*vml_sqrt_t)(const int *n, const float *a, float *r, const long long *mode);

#define BLOCK 2048 /* elements per block: a block's moments and square roots stay in L1/L2 between loops */

void fsbench_adam_step(float *restrict param, const float *restrict grad, float *restrict exp_avg,
                       float *restrict exp_avg_sq, size_t n, float weight_decay, float lerp_weight,
                       float beta2, float one_minus_beta2, float bias_correction2_sqrt, float eps,
                       float neg_step_size, vml_sqrt_t vml_sqrt, long long vml_mode) {
    float root[BLOCK];
    const int small = fabsf(lerp_weight) < 0.5f; /* torch's lerp picks its formula by the weight */
    const float coeff = small ? lerp_weight : lerp_weight - 1.0f;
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
        if (vml_sqrt) {
            vml_sqrt(&k, v, root, &vml_mode);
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
