/* Selective scan (Mamba S6) for the CPU: forward, analytic backward, and the fused inference kernels.
 *
 * Layout (float32): x, delta, y: (B, L, E); A: (B, E, N); Bm, Cm: (B, L, N), all contiguous for
 * scan_forward / scan_backward.
 *   h_t[e,n] = exp(delta_t[e] * A[e,n]) * h_{t-1}[e,n] + delta_t[e] * x_t[e] * B_t[n]
 *   y_t[e]   = sum_n C_t[n] * h_t[e,n]
 * Work items are (sample, block of up to EB channels). The block's state is kept transposed,
 * h[n][e], so every operation of a step (the exponent, the state update, the contraction with C)
 * is a vertical vector operation over channels: no horizontal sums in the forward. The exponent is
 * an inlined polynomial exp (relative error ~2e-7) that the compiler vectorises with the rest of the
 * step instead of calling a vector-math routine per 16 values.
 *
 * The backward recomputes the block's states into a scratch buffer (L x N x EB floats, in L2), then
 * scans backwards in time; gradients of B and C, which sum over channels, are accumulated per block
 * and reduced afterwards so no two threads write one place.
 *
 * mamba_conv_silu_fwd_train / mamba_conv_silu_bwd are the training (autograd) depthwise causal conv +
 * SiLU of the Mamba layer: x read in place from the in_proj output (float32 or bfloat16), the pre-activation
 * recomputed in the backward, the weight and bias gradients reduced over samples in a fixed order.
 * mamba_scan_train_fwd / mamba_scan_train_bwd are the training twin of mamba_scan_fused (dt_proj +
 * softplus, scan, D skip, SiLU(z) gate) with its analytic backward (at the end of this file).
 *
 * mamba_conv_silu, mamba_scan_fused and mamba_module_pre are the inference (no-grad) kernels of a
 * Mamba module, for G directions side by side ((G*B) samples, sample s in group s / B): the pre-norm
 * of the residual stream for every direction in one pass; depthwise causal conv + SiLU read straight
 * from the in_proj output; and a scan that also applies dt_proj and softplus to get delta, adds the D
 * skip and multiplies by SiLU(z), reading dt_in, B, C and z through their row strides (no copies) and
 * writing the directions side by side so one matmul does every out_proj and their sum. Groups
 * g >= reverse_from run backwards in time (a time-flipped direction without flipping any tensor):
 * their conv looks ahead instead of back and their scan starts at L-1.
 * They read and write float32 or bfloat16 (bf16 autocast), always computing in float32, and hand out
 * work items dynamically, so a thread that the OS preempts on a busy machine does not hold the
 * others up at the end of the loop.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define EB 32      /* channels per work item */
#define NMAX 64

typedef union { float f; int32_t i; } fbits;

/* 2^v = 2^k * 2^f, k = round(v), |f| <= 1/2, 2^f by a degree-5 near-minimax polynomial (relative
 * error 2e-7); v clamped to [-126, 127]. exp(x) = 2^(x log2 e) (|x| * 6e-8 more from rounding x log2 e). */
static inline __attribute__((always_inline)) float exp2_fast(float v) {
    v = v < -126.0f ? -126.0f : v;
    v = v > 127.0f ? 127.0f : v;
    float k = rintf(v), f = v - k;
    float p = 1.3264714507386088e-3f;
    p = p * f + 9.671513922512531e-3f;
    p = p * f + 5.550733953714371e-2f;
    p = p * f + 2.4022242426872253e-1f;
    p = p * f + 6.931470036506653e-1f;
    p = p * f + 1.0f;
    fbits s;
    s.i = ((int32_t)k + 127) << 23;
    return p * s.f;
}

#define LOG2E 1.44269504088896341f

static inline __attribute__((always_inline)) float exp_fast(float x) { return exp2_fast(x * LOG2E); }

/* torch's softplus (beta 1, threshold 20) as max(v, 0) + log1p(exp(-|v|)), with
 * log1p(u) = 2 atanh(u / (2 + u)) by its series (|s| <= 1/3, 8 terms: relative error < 1e-8, exact
 * for tiny u): no library call, so loops over channels vectorise. */
static inline __attribute__((always_inline)) float softplus(float v) {
    float u = exp_fast(-fabsf(v));
    float s = u / (2.0f + u), s2 = s * s;
    float p = 1.0f / 15.0f;
    p = p * s2 + 1.0f / 13.0f;
    p = p * s2 + 1.0f / 11.0f;
    p = p * s2 + 1.0f / 9.0f;
    p = p * s2 + 1.0f / 7.0f;
    p = p * s2 + 1.0f / 5.0f;
    p = p * s2 + 1.0f / 3.0f;
    p = p * s2 + 1.0f;
    float r = (v > 0.0f ? v : 0.0f) + 2.0f * s * p;
    return v > 20.0f ? v : r;
}

static inline __attribute__((always_inline)) float silu(float v) { return v / (1.0f + exp_fast(-v)); }

/* bfloat16 as stored by torch: the high half of a float32; rounding to nearest even on the way down. */
typedef uint16_t bf16;

static inline __attribute__((always_inline)) float bf2f(bf16 v) {
    fbits u;
    u.i = (int32_t)((uint32_t)v << 16);
    return u.f;
}

static inline __attribute__((always_inline)) bf16 f2bf(float f) {
    fbits u;
    u.f = f;
    uint32_t b = (uint32_t)u.i;
    return (bf16)((b + 0x7fffu + ((b >> 16) & 1u)) >> 16);
}

#define LD_F32(v) (v)
#define ST_F32(v) (v)
#define LD_BF16(v) bf2f(v)
#define ST_BF16(v) f2bf(v)

/* ------------------------------------------------------------------------------------ forward */

/* One state row of a step: h[e] = exp2(d[e] * al[e]) * h[e] + dx[e] * b; acc[e] += c * h[e] for e < n
 * (n a multiple of 16). With AVX-512 written out, because vscalefps does the 2^k scaling (and the
 * under/overflow) of the exponent in one instruction, which compilers do not derive from C. */
#if defined(__AVX512F__)
#include <immintrin.h>

static inline __attribute__((always_inline)) __m512 exp2_v(__m512 v) {
    __m512 k = _mm512_roundscale_ps(v, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    __m512 f = _mm512_sub_ps(v, k);
    __m512 p = _mm512_set1_ps(1.3264714507386088e-3f);
    p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(9.671513922512531e-3f));
    p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(5.550733953714371e-2f));
    p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(2.4022242426872253e-1f));
    p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(6.931470036506653e-1f));
    p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(1.0f));
    return _mm512_scalef_ps(p, k);
}

/* ak: where to store the step's decays exp2(d[e] * al[e]) (the training backward reuses them), or a null
 * pointer (a constant at every call site, so the store compiles away). */
#define STATE_STEP_KEEP(hn, an, d, dx, acc, b, c, n, ak)                                                        \
    do {                                                                                                      \
        float *ak_ = (ak);                                                                                    \
        __m512 bv_ = _mm512_set1_ps(b), cv_ = _mm512_set1_ps(c);                                              \
        for (long e_ = 0; e_ < (n); e_ += 16) {                                                               \
            __m512 a_ = exp2_v(_mm512_mul_ps(_mm512_loadu_ps((d) + e_), _mm512_loadu_ps((an) + e_)));         \
            __m512 h_ = _mm512_fmadd_ps(a_, _mm512_loadu_ps((hn) + e_), _mm512_mul_ps(_mm512_loadu_ps((dx) + e_), bv_)); \
            if (ak_) _mm512_storeu_ps(ak_ + e_, a_);                                                          \
            _mm512_storeu_ps((hn) + e_, h_);                                                                  \
            _mm512_storeu_ps((acc) + e_, _mm512_fmadd_ps(cv_, h_, _mm512_loadu_ps((acc) + e_)));              \
        }                                                                                                     \
    } while (0)
#else
#define STATE_STEP_KEEP(hn, an, d, dx, acc, b, c, n, ak)                                                        \
    do {                                                                                                      \
        float *hn_ = (hn), *ak_ = (ak);                                                                       \
        const float *an_ = (an);                                                                              \
        for (long e_ = 0; e_ < (n); e_++) {                                                                   \
            float a_ = exp2_fast((d)[e_] * an_[e_]);                                                          \
            float hv_ = a_ * hn_[e_] + (dx)[e_] * (b);                                                        \
            if (ak_) ak_[e_] = a_;                                                                            \
            hn_[e_] = hv_;                                                                                    \
            (acc)[e_] += (c) * hv_;                                                                           \
        }                                                                                                     \
    } while (0)
#endif
#define STATE_STEP(hn, an, d, dx, acc, b, c, n) STATE_STEP_KEEP(hn, an, d, dx, acc, b, c, n, (float *)0)

#define PF 6  /* time steps to prefetch ahead */

static inline __attribute__((always_inline)) void prefetch_row(const void *p, long bytes) {
    for (long i = 0; i < bytes; i += 64) __builtin_prefetch((const char *)p + i);
}

/* p[e] = bias[e] + sum_r dt[r] W[r * sW + e] for e < NE (dt_proj of one row; p[NE..] untouched).
 * Why not the plain loop over r with p[e] += ...: compilers keep p in memory across r, so the R
 * multiply-adds form a chain through store-to-load forwarding (measured: the hottest spot of the fused
 * scans). Here the sums stay in registers, four independent chains (two halves x even/odd r). */
#define DEFINE_DT_PROJ(NAME, T, LD)                                                                            \
static inline __attribute__((always_inline)) void                                                               \
NAME(const T *restrict dt, long R, const float *restrict W, long sW, const float *restrict bias,              \
     float *restrict p, long NE) {                                                                            \
    DT_PROJ_BODY(LD)                                                                                          \
}
#if defined(__AVX512F__)
#define DT_PROJ_BODY(LD)                                                                                       \
    for (long h0 = 0; h0 < NE; h0 += 32) {                                                                    \
        long n0 = NE - h0 < 16 ? NE - h0 : 16, n1 = NE - h0 - 16;                                             \
        n1 = n1 < 0 ? 0 : n1 > 16 ? 16 : n1;                                                                  \
        __mmask16 m0 = (__mmask16)((1u << n0) - 1u), m1 = (__mmask16)((1u << n1) - 1u);                       \
        const float *w0 = W + h0, *w1 = W + h0 + 16;                                                          \
        __m512 a0 = _mm512_maskz_loadu_ps(m0, bias + h0), a1 = _mm512_setzero_ps();                            \
        __m512 b0 = _mm512_maskz_loadu_ps(m1, bias + h0 + 16), b1 = _mm512_setzero_ps();                       \
        long r = 0;                                                                                           \
        for (; r + 1 < R; r += 2) {                                                                           \
            __m512 v = _mm512_set1_ps(LD(dt[r])), u = _mm512_set1_ps(LD(dt[r + 1]));                         \
            a0 = _mm512_fmadd_ps(v, _mm512_maskz_loadu_ps(m0, w0 + r * sW), a0);                              \
            b0 = _mm512_fmadd_ps(v, _mm512_maskz_loadu_ps(m1, w1 + r * sW), b0);                              \
            a1 = _mm512_fmadd_ps(u, _mm512_maskz_loadu_ps(m0, w0 + (r + 1) * sW), a1);                        \
            b1 = _mm512_fmadd_ps(u, _mm512_maskz_loadu_ps(m1, w1 + (r + 1) * sW), b1);                        \
        }                                                                                                     \
        if (r < R) {                                                                                          \
            __m512 v = _mm512_set1_ps(LD(dt[r]));                                                             \
            a0 = _mm512_fmadd_ps(v, _mm512_maskz_loadu_ps(m0, w0 + r * sW), a0);                              \
            b0 = _mm512_fmadd_ps(v, _mm512_maskz_loadu_ps(m1, w1 + r * sW), b0);                              \
        }                                                                                                     \
        _mm512_mask_storeu_ps(p + h0, m0, _mm512_add_ps(a0, a1));                                             \
        _mm512_mask_storeu_ps(p + h0 + 16, m1, _mm512_add_ps(b0, b1));                                        \
    }
#else
#define DT_PROJ_BODY(LD)                                                                                       \
    for (long e = 0; e < NE; e++) {                                                                           \
        float acc = bias[e];                                                                                  \
        for (long r = 0; r < R; r++) acc += LD(dt[r]) * W[r * sW + e];                                        \
        p[e] = acc;                                                                                           \
    }
#endif
DEFINE_DT_PROJ(dt_proj_f32, float, LD_F32)
DEFINE_DT_PROJ(dt_proj_bf16, bf16, LD_BF16)

/* One (sample, channel block) forward. Pointers are at the sample's first row and the block's first
 * channel; s* are row strides (values per time step). The step runs over all EBK channels; channels
 * NE..EBK-1 are padding (delta = 0, so their state stays 0) and nothing is read or written for them.
 * NE is EBK (a compile-time trip count) for full blocks, or the variable ne for a partial last one.
 * delta: with Wdt NULL, read from dt (channels of rows sd apart); else dt_proj is applied here:
 * delta = softplus(dtb[e] + sum_r dt[r] Wdt[r * sW + e]), dt pointing at the R inputs of each row. */
#define DEFINE_FWD_BLOCK(NAME, EBK, NE, T, LD, ST, DTP)                                                             \
static inline __attribute__((always_inline)) void                                                               \
NAME(const T *restrict x, long sx, const T *restrict dt, long sd, const float *restrict A, long sA,           \
     const T *restrict Bm, const T *restrict Cm, long sbc, const float *restrict D,                          \
     const T *restrict z, long sz, T *restrict y, long sy, long L, long ne, long N, int reverse,              \
     const float *restrict Wdt, const float *restrict dtb, long R, long sW, float *restrict hs) {             \
    float h[NMAX * EBK], Al[NMAX * EBK]; /* state, A * log2(e), both [n][e] */                                \
    float d[EBK], dx[EBK], xv[EBK], acc[EBK], Dv[EBK];                                                        \
    (void)ne;                                                                                                 \
    for (long n = 0; n < N; n++)                                                                              \
        for (long e = 0; e < EBK; e++) {                                                                      \
            Al[n * EBK + e] = e < NE ? A[e * sA + n] * LOG2E : 0.0f;                                           \
            h[n * EBK + e] = 0.0f;                                                                            \
        }                                                                                                     \
    for (long e = 0; e < EBK; e++) {                                                                          \
        d[e] = dx[e] = xv[e] = 0.0f;                                                                          \
        Dv[e] = D && e < NE ? D[e] : 0.0f;                                                                    \
    }                                                                                                         \
    for (long s = 0; s < L; s++) {                                                                            \
        long t = reverse ? L - 1 - s : s;                                                                     \
        const T *xt = x + t * sx, *dtt = dt + t * sd, *bt = Bm + t * sbc, *ct = Cm + t * sbc;                 \
        if (s + PF < L) { /* rows are a stride apart: the hardware prefetcher does not follow them */          \
            long tp = reverse ? t - PF : t + PF;                                                              \
            prefetch_row(x + tp * sx, NE * sizeof(T));                                                        \
            if (!Wdt) prefetch_row(dt + tp * sd, NE * sizeof(T));                                            \
            prefetch_row(Bm + tp * sbc, N * sizeof(T));                                                       \
            if (Cm + tp * sbc >= Bm + tp * sbc + 64 / sizeof(T)) prefetch_row(Cm + tp * sbc, N * sizeof(T));   \
            if (z) prefetch_row(z + tp * sz, NE * sizeof(T));                                                 \
            if (y) prefetch_row(y + tp * sy, NE * sizeof(T));                                                 \
        }                                                                                                     \
        for (long e = 0; e < NE; e++) xv[e] = LD(xt[e]);                                                      \
        if (Wdt) {                                                                                            \
            DTP(dtt, R, Wdt, sW, dtb, d, NE);                                                                 \
            for (long e = 0; e < NE; e++) d[e] = softplus(d[e]);                                              \
        } else {                                                                                              \
            for (long e = 0; e < NE; e++) d[e] = LD(dtt[e]);                                                  \
        }                                                                                                     \
        for (long e = 0; e < NE; e++) dx[e] = d[e] * xv[e];                                                   \
        for (long e = 0; e < EBK; e++) acc[e] = 0.0f;                                                        \
        for (long n = 0; n < N; n++) {                                                                        \
            float b = LD(bt[n]), c = LD(ct[n]);                                                               \
            STATE_STEP(h + n * EBK, Al + n * EBK, d, dx, acc, b, c, EBK);                                     \
        }                                                                                                     \
        if (y) {                                                                                              \
            T *yt = y + t * sy;                                                                               \
            if (z) {                                                                                          \
                const T *zt = z + t * sz;                                                                     \
                for (long e = 0; e < NE; e++) yt[e] = ST((acc[e] + Dv[e] * xv[e]) * silu(LD(zt[e])));        \
            } else {                                                                                          \
                for (long e = 0; e < NE; e++) yt[e] = ST(acc[e] + Dv[e] * xv[e]);                             \
            }                                                                                                 \
        }                                                                                                     \
        if (hs) memcpy(hs + s * N * EBK, h, sizeof(float) * N * EBK);                                         \
    }                                                                                                         \
}

DEFINE_FWD_BLOCK(fwd_block32, 32, 32, float, LD_F32, ST_F32, dt_proj_f32)
DEFINE_FWD_BLOCK(fwd_block16, 16, 16, float, LD_F32, ST_F32, dt_proj_f32)
DEFINE_FWD_BLOCK(fwd_block_part, 32, ne, float, LD_F32, ST_F32, dt_proj_f32)
DEFINE_FWD_BLOCK(fwd_block32_bf16, 32, 32, bf16, LD_BF16, ST_BF16, dt_proj_bf16)
DEFINE_FWD_BLOCK(fwd_block16_bf16, 16, 16, bf16, LD_BF16, ST_BF16, dt_proj_bf16)
DEFINE_FWD_BLOCK(fwd_block_part_bf16, 32, ne, bf16, LD_BF16, ST_BF16, dt_proj_bf16)

/* Blocks of a row of E channels: full blocks of EB, then one of 16 or EB for the rest. */
static inline long num_blocks(long E) { return (E + EB - 1) / EB; }

#define DEFINE_RUN_FWD(NAME, T, B32, B16, BPART)                                                                \
static inline void NAME(const T *x, long sx, const T *dt, long sd, const float *A, long sA, const T *Bm,       \
                        const T *Cm, long sbc, const float *D, const T *z, long sz, T *y, long sy, long L,     \
                        long e0, long E, long N, int reverse, const float *Wdt, const float *dtb, long R,      \
                        long sW, float *hs) {                                                                 \
    long ne = E - e0 < EB ? E - e0 : EB;                                                                      \
    if (ne == 32) {                                                                                           \
        if (N == 16) B32(x, sx, dt, sd, A, sA, Bm, Cm, sbc, D, z, sz, y, sy, L, ne, 16, reverse, Wdt, dtb, R, sW, hs); \
        else B32(x, sx, dt, sd, A, sA, Bm, Cm, sbc, D, z, sz, y, sy, L, ne, N, reverse, Wdt, dtb, R, sW, hs);  \
    } else if (ne == 16) {                                                                                    \
        if (N == 16) B16(x, sx, dt, sd, A, sA, Bm, Cm, sbc, D, z, sz, y, sy, L, ne, 16, reverse, Wdt, dtb, R, sW, hs); \
        else B16(x, sx, dt, sd, A, sA, Bm, Cm, sbc, D, z, sz, y, sy, L, ne, N, reverse, Wdt, dtb, R, sW, hs);  \
    } else {                                                                                                  \
        BPART(x, sx, dt, sd, A, sA, Bm, Cm, sbc, D, z, sz, y, sy, L, ne, N, reverse, Wdt, dtb, R, sW, hs);     \
    }                                                                                                         \
}

DEFINE_RUN_FWD(run_fwd, float, fwd_block32, fwd_block16, fwd_block_part)
DEFINE_RUN_FWD(run_fwd_bf16, bf16, fwd_block32_bf16, fwd_block16_bf16, fwd_block_part_bf16)

void scan_forward(const float *x, const float *delta, const float *A, const float *Bm, const float *Cm,
                  float *y, long B, long L, long E, long N) {
    long nblk = num_blocks(E);
#pragma omp parallel for schedule(static)
    for (long item = 0; item < B * nblk; item++) {
        long b = item / nblk, e0 = (item % nblk) * EB;
        run_fwd(x + b * L * E + e0, E, delta + b * L * E + e0, E, A + (b * E + e0) * N, N, Bm + b * L * N,
                Cm + b * L * N, N, NULL, NULL, 0, y + b * L * E + e0, E, L, e0, E, N, 0, NULL, NULL, 0, 0, NULL);
    }
}

/* ------------------------------------------------------------------------------------ backward */

#define DEFINE_BWD_BLOCK(NAME, FWD, EBK)                                                                       \
static inline __attribute__((always_inline)) void                                                               \
NAME(const float *restrict x, const float *restrict delta, const float *restrict A, const float *restrict Bm,  \
     const float *restrict Cm, const float *restrict gy, float *restrict gx, float *restrict gdelta,          \
     float *restrict gA, float *restrict gBp, float *restrict gCp, long L, long E, long ne, long N,          \
     float *restrict hs) {                                                                                   \
    float gh[NMAX * EBK], At[NMAX * EBK], anext[NMAX * EBK], gAt[NMAX * EBK];                                 \
    float d[EBK], xv[EBK], dx[EBK], g[EBK], sdA[EBK], shB[EBK];                                               \
    FWD(x, E, delta, E, A, N, Bm, Cm, N, NULL, NULL, 0, NULL, 0, L, ne, N, 0, NULL, NULL, 0, 0, hs);               \
    for (long n = 0; n < N; n++)                                                                              \
        for (long e = 0; e < EBK; e++) {                                                                      \
            At[n * EBK + e] = e < ne ? A[e * N + n] : 0.0f;                                                    \
            gh[n * EBK + e] = anext[n * EBK + e] = gAt[n * EBK + e] = 0.0f;                                   \
        }                                                                                                     \
    for (long e = 0; e < EBK; e++) d[e] = xv[e] = dx[e] = g[e] = 0.0f;                                       \
    for (long t = L - 1; t >= 0; t--) {                                                                       \
        const float *bt = Bm + t * N, *ct = Cm + t * N;                                                       \
        if (t >= PF) {                                                                                        \
            prefetch_row(x + (t - PF) * E, ne * 4);                                                               \
            prefetch_row(delta + (t - PF) * E, ne * 4);                                                           \
            prefetch_row(gy + (t - PF) * E, ne * 4);                                                              \
            prefetch_row(gx + (t - PF) * E, ne * 4);                                                              \
            prefetch_row(gdelta + (t - PF) * E, ne * 4);                                                          \
        }                                                                                                     \
        const float *ht = hs + t * N * EBK, *hp = t ? hs + (t - 1) * N * EBK : NULL;                          \
        for (long e = 0; e < ne; e++) {                                                                       \
            d[e] = delta[t * E + e];                                                                          \
            xv[e] = x[t * E + e];                                                                             \
            g[e] = gy[t * E + e];                                                                             \
            dx[e] = d[e] * xv[e];                                                                             \
        }                                                                                                     \
        for (long e = 0; e < EBK; e++) sdA[e] = shB[e] = 0.0f;                                               \
        for (long n = 0; n < N; n++) {                                                                        \
            float b = bt[n], c = ct[n], sb = 0.0f, sc = 0.0f;                                                 \
            float *ghn = gh + n * EBK, *ann = anext + n * EBK, *gan = gAt + n * EBK;                          \
            const float *an = At + n * EBK, *htn = ht + n * EBK;                                              \
            for (long e = 0; e < EBK; e++) {                                                                  \
                float a = exp_fast(d[e] * an[e]);                                                             \
                /* dL/dh_t = dL/dh_{t+1} * a_{t+1} + gy_t * C_t */                                            \
                float ghv = ghn[e] * ann[e] + g[e] * c;                                                        \
                float gdd = hp ? ghv * hp[n * EBK + e] * a : 0.0f; /* d/d(delta*A) */                         \
                ghn[e] = ghv;                                                                                 \
                ann[e] = a;                                                                                   \
                sdA[e] += gdd * an[e];                                                                        \
                shB[e] += ghv * b;                                                                            \
                gan[e] += gdd * d[e];                                                                         \
                sb += ghv * dx[e];                                                                            \
                sc += g[e] * htn[e];                                                                          \
            }                                                                                                 \
            gBp[t * N + n] = sb;                                                                              \
            gCp[t * N + n] = sc;                                                                              \
        }                                                                                                     \
        for (long e = 0; e < ne; e++) {                                                                       \
            gdelta[t * E + e] = sdA[e] + shB[e] * xv[e];                                                      \
            gx[t * E + e] = shB[e] * d[e];                                                                    \
        }                                                                                                     \
    }                                                                                                         \
    for (long e = 0; e < ne; e++)                                                                             \
        for (long n = 0; n < N; n++) gA[e * N + n] = gAt[n * EBK + e];                                        \
}

DEFINE_BWD_BLOCK(bwd_block32, fwd_block32, 32)
DEFINE_BWD_BLOCK(bwd_block16, fwd_block16, 16)
DEFINE_BWD_BLOCK(bwd_block_part, fwd_block_part, 32)

/* gBp, gCp: scratch (B * nblk, L, N) partial sums, reduced here into gB, gC (B, L, N). */
void scan_backward(const float *x, const float *delta, const float *A, const float *Bm, const float *Cm,
                   const float *gy, float *gx, float *gdelta, float *gA, float *gB, float *gC,
                   float *gBp, float *gCp, long B, long L, long E, long N) {
    long nblk = num_blocks(E);
#pragma omp parallel
    {
        float *hs = (float *)malloc(sizeof(float) * L * EB * N);
#pragma omp for schedule(static)
        for (long item = 0; item < B * nblk; item++) {
            long b = item / nblk, e0 = (item % nblk) * EB, ne = E - e0 < EB ? E - e0 : EB;
            long o = b * L * E + e0;
            const float *Ab = A + (b * E + e0) * N, *Bb = Bm + b * L * N, *Cb = Cm + b * L * N;
            float *pb = gBp + item * L * N, *pc = gCp + item * L * N, *gAb = gA + (b * E + e0) * N;
#define BWD_ARGS x + o, delta + o, Ab, Bb, Cb, gy + o, gx + o, gdelta + o, gAb, pb, pc, L, E, ne
            if (ne == 32) {
                if (N == 16) bwd_block32(BWD_ARGS, 16, hs);
                else bwd_block32(BWD_ARGS, N, hs);
            } else if (ne == 16) {
                if (N == 16) bwd_block16(BWD_ARGS, 16, hs);
                else bwd_block16(BWD_ARGS, N, hs);
            } else {
                bwd_block_part(BWD_ARGS, N, hs);
            }
#undef BWD_ARGS
        }
        free(hs);
#pragma omp for schedule(static)
        for (long b = 0; b < B; b++) {
            for (long i = 0; i < L * N; i++) {
                float sb = 0.f, sc = 0.f;
                for (long k = 0; k < nblk; k++) {
                    sb += gBp[(b * nblk + k) * L * N + i];
                    sc += gCp[(b * nblk + k) * L * N + i];
                }
                gB[b * L * N + i] = sb;
                gC[b * L * N + i] = sc;
            }
        }
    }
}

/* ------------------------------------------------------------------- conv + SiLU, training pair */

/* The autograd twin of mamba_conv_silu (below): float32, causal only (the training path flips the
 * time-reversed direction before the layer), with a backward:
 *   p_t[e] = bias[e] + sum_k w[e][k] x_{t-(K-1)+k}[e]    (x_{<0} = 0: F.conv1d with left pad K-1)
 *   y_t[e] = SiLU(p_t[e])
 * x: (G*B, L, E) rows sx apart (the first E channels of the in_proj output, sx = 2E: read in place,
 * no permute or pad copies); w (G*E, K), bias (G*E); y, gy: (G*B, L, E) contiguous; gx rows sgx
 * apart (the gradient of all of xz). Work items are (sample, block of up to EB channels), handed out
 * dynamically; the channel loop is outermost in a time step, so each value's taps stay in registers.
 * The backward recomputes p from x (K multiply-adds per value) instead of the forward storing it:
 * one (G, B, L, E) float32 tensor fewer kept alive per layer until backward, for less work than
 * writing and reading it back. It walks time backwards, so that
 *   gx_t = sum_k w[k] gp_{t+(K-1)-k},   gp = gy SiLU'(p), gp_{>=L} = 0
 * is complete at step t from a ring of the last K rows of gp. gw and gbias sum over samples: each
 * item writes its sums over time to part (G*B, E, K+1) (K taps, then the bias) and they are reduced
 * over b in a fixed order afterwards: the same bits for any thread count or schedule. */
#define KMAX 16  /* taps held on the stack (scan_cpu checks K <= KMAX) */

/* A block's taps transposed to wT[k][e] and its bias, e < ne. */
static inline __attribute__((always_inline)) void
conv_taps(const float *restrict w, const float *restrict bias, long K, long ne, float *restrict wT,
          float *restrict bv) {
    for (long e = 0; e < ne; e++) {
        bv[e] = bias[e];
        for (long k = 0; k < K; k++) wT[k * EB + e] = w[e * K + k];
    }
}

/* xr[k] = row t - (K-1) + k of x (rows sx apart), or the zero row before the sequence starts. */
#define CONV_ROWS(x, sx, t, K, zero, xr)                                                                      \
    for (long k = 0; k < (K); k++) {                                                                          \
        long src_ = (t) - ((K) - 1) + k;                                                                      \
        (xr)[k] = src_ >= 0 ? (x) + src_ * (sx) : (zero);                                                     \
    }

/* One (sample, channel block); x, y at the block's first channel of the sample's row 0; x of type T
 * (float32, or bfloat16: the bf16 in_proj output read as it is). y float32 and, where y16 is not NULL,
 * also rounded to bfloat16 (the x_proj matmul's input under bf16 autocast, without a cast pass). Called
 * with compile-time NE = EB and K = 4 where they apply, so that the tap loops unroll and each channel's
 * values stay in registers (one pass over the channels per time step). */
#define DEFINE_CONV_FWD(NAME, T, LD)                                                                          \
static inline __attribute__((always_inline)) void                                                               \
NAME(const T *x, long sx, const float *w, const float *bias, float *restrict y, bf16 *restrict y16, long L,    \
     long E, long NE, long K) {                                                                               \
    float wT[KMAX * EB], bv[EB];                                                                              \
    T zero[EB] = {0};                                                                                         \
    const T *xr[KMAX];                                                                                        \
    conv_taps(w, bias, K, NE, wT, bv);                                                                        \
    for (long t = 0; t < L; t++) {                                                                            \
        CONV_ROWS(x, sx, t, K, zero, xr);                                                                     \
        float *restrict yt = y + t * E;                                                                       \
        _Pragma("omp simd")                                                                                   \
        for (long e = 0; e < NE; e++) {                                                                       \
            float p = bv[e];                                                                                  \
            for (long k = 0; k < K; k++) p += wT[k * EB + e] * LD(xr[k][e]);                                  \
            yt[e] = silu(p);                                                                                  \
        }                                                                                                     \
        if (y16) {                                                                                            \
            bf16 *restrict ht = y16 + t * E;                                                                  \
            for (long e = 0; e < NE; e++) ht[e] = f2bf(yt[e]);                                                \
        }                                                                                                     \
    }                                                                                                         \
}

#define DEFINE_CONV_BWD(NAME, T, LD)                                                                          \
static inline __attribute__((always_inline)) void                                                               \
NAME(const T *x, long sx, const float *w, const float *bias, const float *restrict gy,                        \
     float *restrict gx, long sgx, float *restrict part, long L, long E, long NE, long K) {                   \
    float wT[KMAX * EB], bv[EB], gb[EB] = {0}, gw[KMAX * EB]; /* gw [k][e] */                                \
    T zero[EB] = {0};                                                                                         \
    float ring[KMAX * EB];  /* gp_t in row t % K; rows of t >= L are never written: gp_{>=L} = 0 */           \
    const T *xr[KMAX];                                                                                        \
    const float *gq[KMAX];                                                                                    \
    conv_taps(w, bias, K, NE, wT, bv);                                                                        \
    for (long i = 0; i < K * EB; i++) ring[i] = gw[i] = 0.0f;                                                 \
    for (long t = L - 1; t >= 0; t--) {                                                                       \
        CONV_ROWS(x, sx, t, K, zero, xr);                                                                     \
        float *gp = ring + (t % K) * EB;                                                                      \
        for (long k = 0; k < K - 1; k++) gq[k] = ring + ((t + K - 1 - k) % K) * EB;  /* gp_{t+(K-1)-k} */     \
        const float *restrict gyt = gy + t * E;                                                               \
        float *restrict gxt = gx + t * sgx;                                                                   \
        _Pragma("omp simd")  /* gp and the gq rows are different rows of the ring */                          \
        for (long e = 0; e < NE; e++) {                                                                       \
            float p = bv[e];                                                                                  \
            float xv[KMAX];                                                                                   \
            for (long k = 0; k < K; k++) { xv[k] = LD(xr[k][e]); p += wT[k * EB + e] * xv[k]; }               \
            float sg = 1.0f / (1.0f + exp_fast(-p));                                                          \
            float g = gyt[e] * sg * (1.0f + p * (1.0f - sg));     /* gp = gy SiLU'(p) */                      \
            gp[e] = g;                                                                                        \
            gb[e] += g;                                                                                       \
            for (long k = 0; k < K; k++) gw[k * EB + e] += g * xv[k];                                         \
            float s = wT[(K - 1) * EB + e] * g;                                                               \
            for (long k = 0; k < K - 1; k++) s += wT[k * EB + e] * gq[k][e];                                  \
            gxt[e] = s;                                                                                       \
        }                                                                                                     \
    }                                                                                                         \
    for (long e = 0; e < NE; e++) {                                                                           \
        for (long k = 0; k < K; k++) part[e * (K + 1) + k] = gw[k * EB + e];                                  \
        part[e * (K + 1) + K] = gb[e];                                                                        \
    }                                                                                                         \
}

DEFINE_CONV_FWD(conv_fwd_f32, float, LD_F32)
DEFINE_CONV_FWD(conv_fwd_bf16, bf16, LD_BF16)
DEFINE_CONV_BWD(conv_bwd_f32, float, LD_F32)
DEFINE_CONV_BWD(conv_bwd_bf16, bf16, LD_BF16)

/* BLOCK(args..., NE, K) with compile-time NE and K where the shape allows. */
#define CONV_DISPATCH(BLOCK, ne, K, ...)                                                                      \
    do {                                                                                                      \
        if ((K) == 4 && (ne) == EB) BLOCK(__VA_ARGS__, EB, 4);                                                \
        else if ((K) == 4) BLOCK(__VA_ARGS__, ne, 4);                                                         \
        else BLOCK(__VA_ARGS__, ne, K);                                                                       \
    } while (0)

/* x (G*B, L rows sx apart), float32 or bfloat16 (x_bf16) -> y (G*B, L, E) float32 and, if y16 is not
 * NULL, the same values rounded to bfloat16 (round to nearest even, as torch's cast). */
void mamba_conv_silu_fwd_train(const void *x, long sx, const float *w, const float *bias, float *y, void *y16,
                               long G, long B, long L, long E, long K, long x_bf16) {
    long nblk = num_blocks(E);
#pragma omp parallel for schedule(dynamic, 2)
    for (long item = 0; item < G * B * nblk; item++) {
        long s = item / nblk, e0 = (item % nblk) * EB, ne = E - e0 < EB ? E - e0 : EB, c = (s / B) * E + e0;
        bf16 *h = y16 ? (bf16 *)y16 + s * L * E + e0 : NULL;
        if (x_bf16) CONV_DISPATCH(conv_fwd_bf16, ne, K, (const bf16 *)x + s * L * sx + e0, sx, w + c * K, bias + c,
                                  y + s * L * E + e0, h, L, E);
        else CONV_DISPATCH(conv_fwd_f32, ne, K, (const float *)x + s * L * sx + e0, sx, w + c * K, bias + c,
                           y + s * L * E + e0, h, L, E);
    }
}

/* gy (G*B, L, E) -> gx, gw (G*E, K), gbias (G*E); part: scratch (G*B, E, K+1). gx: (G*B, L, sgx), sgx >= E,
 * its columns E.. set to 0 if zero_rest: with sgx = 2E it is the whole gradient of the in_proj output xz
 * (z's part comes separately), so autograd needs no zero-filled slice_backward for x; without zero_rest
 * they are left alone (mamba_scan_train_bwd wrote z's part there: one buffer, no sum of halves). */
void mamba_conv_silu_bwd(const void *x, long sx, const float *w, const float *bias, const float *gy, float *gx,
                         long sgx, float *gw, float *gbias, float *part, long G, long B, long L, long E, long K,
                         long zero_rest, long x_bf16) {
    long nblk = num_blocks(E);
#pragma omp parallel
    {
        if (sgx > E && zero_rest) {  /* columns apart from the items' (unless another kernel writes them) */
#pragma omp for schedule(static) nowait
            for (long r = 0; r < G * B * L; r++) memset(gx + r * sgx + E, 0, sizeof(float) * (sgx - E));
        }
#pragma omp for schedule(dynamic, 2)
        for (long item = 0; item < G * B * nblk; item++) {
            long s = item / nblk, e0 = (item % nblk) * EB, ne = E - e0 < EB ? E - e0 : EB, c = (s / B) * E + e0;
            if (x_bf16) CONV_DISPATCH(conv_bwd_bf16, ne, K, (const bf16 *)x + s * L * sx + e0, sx, w + c * K, bias + c,
                                      gy + s * L * E + e0, gx + s * L * sgx + e0, sgx, part + (s * E + e0) * (K + 1),
                                      L, E);
            else CONV_DISPATCH(conv_bwd_f32, ne, K, (const float *)x + s * L * sx + e0, sx, w + c * K, bias + c,
                               gy + s * L * E + e0, gx + s * L * sgx + e0, sgx, part + (s * E + e0) * (K + 1), L, E);
        }
#pragma omp for schedule(static)  /* after the items' barrier: every part written */
        for (long c = 0; c < G * E; c++) {  /* channel c = g * E + e: its group's samples, b = 0..B-1 */
            long g = c / E, e = c % E;
            for (long j = 0; j <= K; j++) {
                float sum = 0.0f;
                for (long b = 0; b < B; b++) sum += part[((g * B + b) * E + e) * (K + 1) + j];
                if (j < K) gw[c * K + j] = sum;
                else gbias[c] = sum;
            }
        }
    }
}

/* --------------------------------------------------------------------------- fused inference */

/* out (G*B, L, E) = SiLU(causal depthwise conv(x) + bias), x = the first E columns of xz (row stride
 * sxz); w (G*E, K) and bias (G*E) per group; groups >= reverse_from convolve over the time-reversed
 * sequence (out_t uses x_t .. x_{t+K-1}), which is flip(conv(flip(x))). xz and out are float32, or
 * bfloat16 when is_bf16 (accumulation in float32 either way). */
#define DEFINE_CONV(NAME, T, LD, ST)                                                                            \
static void NAME(const T *xz, long sxz, const float *w, const float *bias, T *out, long G, long B, long L,    \
                 long E, long K, long reverse_from) {                                                        \
    long tchunk = 32, nch = (L + tchunk - 1) / tchunk;                                                        \
    _Pragma("omp parallel")                                                                                   \
    {                                                                                                         \
        float *wT = (float *)malloc(sizeof(float) * (K + 1) * E); /* this group's taps [k][e], then a row */  \
        float *o = wT + K * E;                                                                                \
        long have = -1;                                                                                       \
        _Pragma("omp for schedule(dynamic, 2)")                                                               \
        for (long item = 0; item < G * B * nch; item++) {                                                     \
            long s = item / nch, t0 = (item % nch) * tchunk, t1 = t0 + tchunk < L ? t0 + tchunk : L;          \
            long g = s / B;                                                                                   \
            int rev = g >= reverse_from;                                                                      \
            if (g != have) {                                                                                  \
                for (long k = 0; k < K; k++)                                                                  \
                    for (long e = 0; e < E; e++) wT[k * E + e] = w[(g * E + e) * K + k];                      \
                have = g;                                                                                     \
            }                                                                                                 \
            const T *xs = xz + s * L * sxz;                                                                   \
            const float *bg = bias + g * E;                                                                   \
            T *os = out + s * L * E;                                                                          \
            for (long t = t0; t < t1; t++) {                                                                  \
                for (long e = 0; e < E; e++) o[e] = bg[e];                                                    \
                for (long k = 0; k < K; k++) {                                                                \
                    long src = rev ? t + (K - 1) - k : t - (K - 1) + k;                                       \
                    if (src < 0 || src >= L) continue;                                                        \
                    const T *restrict xr = xs + src * sxz;                                                    \
                    const float *restrict wk = wT + k * E;                                                    \
                    for (long e = 0; e < E; e++) o[e] += wk[e] * LD(xr[e]);                                   \
                }                                                                                             \
                T *restrict ot = os + t * E;                                                                  \
                for (long e = 0; e < E; e++) ot[e] = ST(silu(o[e]));                                          \
            }                                                                                                 \
        }                                                                                                     \
        free(wT);                                                                                             \
    }                                                                                                         \
}

DEFINE_CONV(conv_f32, float, LD_F32, ST_F32)
DEFINE_CONV(conv_bf16, bf16, LD_BF16, ST_BF16)

void mamba_conv_silu(const void *xz, long sxz, const float *w, const float *bias, void *out,
                     long G, long B, long L, long E, long K, long reverse_from, long is_bf16) {
    if (is_bf16) conv_bf16((const bf16 *)xz, sxz, w, bias, (bf16 *)out, G, B, L, E, K, reverse_from);
    else conv_f32((const float *)xz, sxz, w, bias, (float *)out, G, B, L, E, K, reverse_from);
}

/* y = (scan(x, delta, A, B, C) + D x) * SiLU(z), delta = softplus(dt_proj(dt_in)), for samples
 * s = g * B + b of group g. x: (G*B, L, E) contiguous; dbc: the x_proj output (G*B, L, sbc) whose rows
 * hold dt_in (R values), then B (N), then C (N); Wdt: dt_proj weights (G, R, E); dtb: its bias (G, E);
 * A: (G, E, N); D: (G, E); z: rows of sz values ((G*B, L, sz)). y of sample (g, b), time t, channel
 * e is at y[g * yg + b * yb + t * sy + e]: (G, B, L, E) contiguous is yg = B*L*E, yb = L*E, sy = E;
 * (B, L, G, E), i.e. the directions side by side in each row, is yg = E, yb = L*G*E, sy = G*E.
 * x, dbc, z and y are float32, or bfloat16 when is_bf16 (weights and all arithmetic float32). */
void mamba_scan_fused(const void *x, const void *dbc, long sbc, long R, const float *Wdt, const float *dtb,
                      const float *A, const float *D, const void *z, long sz, void *y, long yg, long yb, long sy,
                      long G, long B, long L, long E, long N, long reverse_from, long is_bf16) {
    long nblk = num_blocks(E);
#pragma omp parallel for schedule(dynamic, 1)
    for (long item = 0; item < G * B * nblk; item++) {
        long s = item / nblk, e0 = (item % nblk) * EB, g = s / B, b = s % B;
        long o = s * L * E + e0, oy = g * yg + b * yb + e0;
        const float *W = Wdt + g * R * E + e0, *bias = dtb + g * E + e0;
        if (is_bf16) {
            const bf16 *row = (const bf16 *)dbc + s * L * sbc;
            run_fwd_bf16((const bf16 *)x + o, E, row, sbc, A + (g * E + e0) * N, N, row + R, row + R + N, sbc,
                         D + g * E + e0, (const bf16 *)z + s * L * sz + e0, sz, (bf16 *)y + oy, sy,
                         L, e0, E, N, g >= reverse_from, W, bias, R, E, NULL);
        } else {
            const float *row = (const float *)dbc + s * L * sbc;
            run_fwd((const float *)x + o, E, row, sbc, A + (g * E + e0) * N, N, row + R, row + R + N, sbc,
                    D + g * E + e0, (const float *)z + s * L * sz + e0, sz, (float *)y + oy, sy,
                    L, e0, E, N, g >= reverse_from, W, bias, R, E, NULL);
        }
    }
}

/* --------------------------------------------------------------------------- MambaModule pre-norm */

/* For G directions of a (bi)directional Mamba module, one pass over the residual stream:
 *   s = h + r (r may be NULL), rg_g = s + e_g, x_g = rg_g * rsqrt(mean_c rg_g^2 + eps) * w_g,
 *   r_out = sum_g rg_g.
 * h, r: (B, L, d) read through element strides (hb, ht, hc) / (rb, rt, rc): any strides work; the
 * fast cases are token-major (hc = rc = 1) and channel-major (ht = rt = 1, the spatial modules'
 * transposed views), which is read in tiles of TOK tokens.
 * h is float32, or bfloat16 when h_bf16; e: (G, B, d) and w: (G, d) float32; x: (G, B, L, d)
 * contiguous, float32 or bfloat16 when x_bf16; r_out: (B, L, d) contiguous float32.
 * For training (mamba_module_pre_bwd): groups g >= flip_from are written time-reversed (row L-1-t:
 * the training mixer scans every group forwards), and where not NULL s_out (B, L, d) gets s and rstd
 * (G, B, L) the rsqrt factors, which is all the backward needs. */
#define TOK 16  /* tokens per tile of the channel-major path */

static inline __attribute__((always_inline)) float ld_h(const void *h, long i, long bf) {
    return bf ? bf2f(((const bf16 *)h)[i]) : ((const float *)h)[i];
}

void mamba_module_pre(const void *h, long hb, long ht, long hc, const float *r, long rb, long rt, long rc,
                      const float *e, const float *w, float eps, void *x, float *r_out, long G, long B, long L,
                      long d, long x_bf16, long h_bf16, float *s_out, float *rstd, long flip_from) {
    int channel_major = hc != 1 || (r && rc != 1);  /* else both token-major */
    long per_b = channel_major ? (L + TOK - 1) / TOK : L;
#pragma omp parallel
    {
        float *buf = (float *)malloc(sizeof(float) * d * TOK * 2);
        float *acc = buf + d * TOK;
#pragma omp for schedule(dynamic, 4)
        for (long item = 0; item < B * per_b; item++) {
            long b = item / per_b, j = item % per_b;
            if (!channel_major) {
                long t = j;
                long hp = b * hb + t * ht;
                const float *rp = r ? r + b * rb + t * rt : NULL;
                float *s = buf, *ro = r_out + (b * L + t) * d;
                if (h_bf16) for (long c = 0; c < d; c++) s[c] = bf2f(((const bf16 *)h)[hp + c]);
                else for (long c = 0; c < d; c++) s[c] = ((const float *)h)[hp + c];
                if (rp) for (long c = 0; c < d; c++) s[c] += rp[c];
                if (s_out) memcpy(s_out + (b * L + t) * d, s, sizeof(float) * d);
                for (long c = 0; c < d; c++) ro[c] = 0.0f;
                for (long g = 0; g < G; g++) {
                    const float *eg = e + (g * B + b) * d, *wg = w + g * d;
                    float ss = 0.0f;
                    for (long c = 0; c < d; c++) {
                        float v = s[c] + eg[c];
                        ss += v * v;
                        ro[c] += v;
                    }
                    float k = 1.0f / sqrtf(ss / (float)d + eps);
                    long row = g >= flip_from ? L - 1 - t : t;
                    if (rstd) rstd[(g * B + b) * L + row] = k;
                    long o = ((g * B + b) * L + row) * d;
                    if (x_bf16) {
                        bf16 *xo = (bf16 *)x + o;
                        for (long c = 0; c < d; c++) xo[c] = f2bf((s[c] + eg[c]) * k * wg[c]);
                    } else {
                        float *xo = (float *)x + o;
                        for (long c = 0; c < d; c++) xo[c] = (s[c] + eg[c]) * k * wg[c];
                    }
                }
            } else {
                long t0 = j * TOK, nt = L - t0 < TOK ? L - t0 : TOK;
                float *s = buf; /* [c][tt] */
                for (long c = 0; c < d; c++) {
                    long hp = b * hb + c * hc + t0 * ht;
                    const float *rp = r ? r + b * rb + c * rc + t0 * rt : NULL;
                    for (long tt = 0; tt < nt; tt++) s[c * TOK + tt] = ld_h(h, hp + tt * ht, h_bf16) + (rp ? rp[tt * rt] : 0.0f);
                    for (long tt = nt; tt < TOK; tt++) s[c * TOK + tt] = 0.0f;
                }
                if (s_out)
                    for (long tt = 0; tt < nt; tt++)
                        for (long c = 0; c < d; c++) s_out[(b * L + t0 + tt) * d + c] = s[c * TOK + tt];
                for (long i = 0; i < d * TOK; i++) acc[i] = 0.0f;
                for (long g = 0; g < G; g++) {
                    const float *eg = e + (g * B + b) * d, *wg = w + g * d;
                    float ss[TOK], k[TOK];
                    for (long tt = 0; tt < TOK; tt++) ss[tt] = 0.0f;
                    for (long c = 0; c < d; c++)
                        for (long tt = 0; tt < TOK; tt++) {
                            float v = s[c * TOK + tt] + eg[c];
                            ss[tt] += v * v;
                            acc[c * TOK + tt] += v;
                        }
                    for (long tt = 0; tt < TOK; tt++) k[tt] = 1.0f / sqrtf(ss[tt] / (float)d + eps);
                    for (long tt = 0; tt < nt; tt++) {
                        long row = g >= flip_from ? L - 1 - (t0 + tt) : t0 + tt;
                        if (rstd) rstd[(g * B + b) * L + row] = k[tt];
                        long o = ((g * B + b) * L + row) * d;
                        if (x_bf16) {
                            bf16 *xo = (bf16 *)x + o;
                            for (long c = 0; c < d; c++) xo[c] = f2bf((s[c * TOK + tt] + eg[c]) * k[tt] * wg[c]);
                        } else {
                            float *xo = (float *)x + o;
                            for (long c = 0; c < d; c++) xo[c] = (s[c * TOK + tt] + eg[c]) * k[tt] * wg[c];
                        }
                    }
                }
                for (long tt = 0; tt < nt; tt++) {
                    float *ro = r_out + (b * L + t0 + tt) * d;
                    for (long c = 0; c < d; c++) ro[c] = acc[c * TOK + tt];
                }
            }
        }
        free(buf);
    }
}

/* The backward of mamba_module_pre (training: s_out and rstd saved): with xh_g = (s + e_g) rstd_g and
 * q_g = gx_g w_g, the RMSNorm's input gradient is rstd_g (q_g - xh_g mean_c(q_g xh_g)), and every rg_g
 * also feeds r_out, so grg_g = that + g_rout. Then gs = sum_g grg_g (the gradient of h and of r alike),
 * ge_g = sum_t grg_g (e: (G, B, d)), gw_g = sum_{b,t} gx_g xh_g, reduced over b in a fixed order from
 * per-sample parts wpart (G, B, d). gx: (G, B, L, d) as x was written (groups >= flip_from time-reversed),
 * float32 or bfloat16 (gx_bf16); g_rout may be NULL (r_out unused). Everything else float32. */
void mamba_module_pre_bwd(const float *s, const float *e, const float *w, const float *rstd, const void *gx,
                          long gx_bf16, const float *g_rout, float *gs, float *ge, float *gw, float *wpart,
                          long G, long B, long L, long d, long flip_from) {
#pragma omp parallel
    {
        float *q = (float *)malloc(sizeof(float) * d * 2);
        float *xh = q + d;
#pragma omp for schedule(dynamic, 1)
        for (long b = 0; b < B; b++) {
            for (long g = 0; g < G; g++) {
                float *eg = ge + (g * B + b) * d, *wp = wpart + (g * B + b) * d;
                for (long c = 0; c < d; c++) eg[c] = wp[c] = 0.0f;
            }
            for (long t = 0; t < L; t++) {
                const float *st = s + (b * L + t) * d, *gr = g_rout ? g_rout + (b * L + t) * d : NULL;
                float *gst = gs + (b * L + t) * d;
                for (long c = 0; c < d; c++) gst[c] = 0.0f;
                for (long g = 0; g < G; g++) {
                    long row = g >= flip_from ? L - 1 - t : t;
                    long o = ((g * B + b) * L + row) * d;
                    const float *eg = e + (g * B + b) * d, *wg = w + g * d;
                    float k = rstd[(g * B + b) * L + row], dot = 0.0f;
                    float *geg = ge + (g * B + b) * d, *wp = wpart + (g * B + b) * d;
                    for (long c = 0; c < d; c++) {
                        float gv = gx_bf16 ? bf2f(((const bf16 *)gx)[o + c]) : ((const float *)gx)[o + c];
                        xh[c] = (st[c] + eg[c]) * k;
                        q[c] = gv * wg[c];
                        dot += q[c] * xh[c];
                        wp[c] += gv * xh[c];
                    }
                    dot /= (float)d;
                    for (long c = 0; c < d; c++) {
                        float v = k * (q[c] - xh[c] * dot) + (gr ? gr[c] : 0.0f);
                        gst[c] += v;
                        geg[c] += v;
                    }
                }
            }
        }
        free(q);
#pragma omp for schedule(static)  /* after the items' barrier: every part written */
        for (long i = 0; i < G * d; i++) {
            long g = i / d, c = i % d;
            float sum = 0.0f;
            for (long b = 0; b < B; b++) sum += wpart[(g * B + b) * d + c];
            gw[i] = sum;
        }
    }
}

/* ------------------------------------------------------- fused scan, training pair (autograd) */

/* The training twin of mamba_scan_fused, everything of a Mamba mixer between x_proj and out_proj:
 *   p_t = dtb + dt_in_t W,  delta_t = softplus(p_t),  y_t = (scan(x, delta, A, B, C)_t + D x_t) * SiLU(z_t)
 * with its backward, for S = G*B samples (sample s in group s / B), all running forwards in time (the
 * training path flips a time-reversed direction before the layer).
 * x: (S, L, E) float32 contiguous (the conv + SiLU output); dbc: x_proj output rows (S, L, sbc) holding
 * dt_in (R values), B (N), C (N); z: rows (S, L, sz) (the second half of in_proj's xz, read in place);
 * dbc and z are float32, or bfloat16 when is_bf16 (bf16 autocast), all arithmetic float32.
 * W: dt_proj weight (G, R, E); dtb, D: (G, E); A: (G, E, N), float32. y: (S, L, E) float32.
 * Why: the unfused path runs dt_proj, softplus, the D skip, SiLU(z) and the gate as separate torch ops,
 * each a pass over a (G, B, L, E) tensor forward and another one or two backward, plus the casts of
 * delta, B and C to float32 under autocast and a zero-filled gradient for the split of dbc.
 * The backward recomputes a block's states (like scan_backward) and also keeps per step its delta,
 * softplus'(p) = sigmoid(p) and C.h, so nothing beyond the inputs is saved between the passes. Sums
 * over channels (the gradients of dt_in, B, C) are per block, reduced afterwards; sums over samples
 * (W, dtb, D, A) per sample, reduced over each group's samples in a fixed order: the same bits for
 * any thread count. */
#define RMAX 32  /* dt_proj rank (ceil(d_model / 16)) held on the stack: scan_cpu checks R <= RMAX */

#define DEFINE_TRAIN_FWD(NAME, T, LD, ST, DTP)                                                                      \
static inline __attribute__((always_inline)) void                                                               \
NAME(const float *restrict x, long E, const T *restrict dbc, long sbc, long R, const float *restrict W,        \
     const float *restrict dtb, const float *restrict A, const float *restrict D, const T *restrict z, long sz, \
     T *restrict y, long L, float *restrict hs, float *restrict as, float *restrict accs,                 \
     float *restrict ds, float *restrict sps, long NE, long N) {                                              \
    float h[NMAX * EB], Al[NMAX * EB];                                                                        \
    float dx[EB], xv[EB], acc[EB], Dv[EB], bv[EB], p[EB];                                                     \
    for (long n = 0; n < N; n++)                                                                              \
        for (long e = 0; e < EB; e++) {                                                                       \
            Al[n * EB + e] = e < NE ? A[e * N + n] * LOG2E : 0.0f;                                            \
            h[n * EB + e] = 0.0f;                                                                             \
        }                                                                                                     \
    for (long e = 0; e < EB; e++) {                                                                           \
        dx[e] = xv[e] = p[e] = 0.0f;                                                                          \
        Dv[e] = e < NE ? D[e] : 0.0f;                                                                         \
        bv[e] = e < NE ? dtb[e] : 0.0f;                                                                       \
    }                                                                                                         \
    /* pass 1, every step at once: delta (and softplus'), off the scan's critical path: inside the scan  \
     * loop, the dt_proj -> exp -> divide chain of each step held up that step's state updates */          \
    for (long t = 0; t < L; t++) {                                                                            \
        DTP(dbc + t * sbc, R, W, E, bv, p, NE);                                                               \
        for (long e = 0; e < NE; e++) ds[t * EB + e] = softplus(p[e]);                                        \
        for (long e = NE; e < EB; e++) ds[t * EB + e] = 0.0f;                                                 \
        if (sps) for (long e = 0; e < EB; e++) sps[t * EB + e] = 1.0f / (1.0f + exp_fast(-p[e]));             \
    }                                                                                                         \
    for (long t = 0; t < L; t++) {                                                                            \
        const T *row = dbc + t * sbc;                                                                         \
        const float *d = ds + t * EB;                                                                         \
        if (t + PF < L) {                                                                                     \
            prefetch_row(x + (t + PF) * E, NE * 4);                                                           \
            if (y) prefetch_row(z + (t + PF) * sz, NE * sizeof(T));                                           \
        }                                                                                                     \
        for (long e = 0; e < NE; e++) { xv[e] = x[t * E + e]; dx[e] = d[e] * xv[e]; }                         \
        for (long e = 0; e < EB; e++) acc[e] = 0.0f;                                                          \
        for (long n = 0; n < N; n++) {                                                                        \
            float b = LD(row[R + n]), c = LD(row[R + N + n]);                                                 \
            STATE_STEP_KEEP(h + n * EB, Al + n * EB, d, dx, acc, b, c, EB, as ? as + (t * N + n) * EB : as);  \
        }                                                                                                     \
        if (y) {                                                                                              \
            const T *zt = z + t * sz;                                                                         \
            T *yt = y + t * E;                                                                                \
            for (long e = 0; e < NE; e++) yt[e] = ST((acc[e] + Dv[e] * xv[e]) * silu(LD(zt[e])));             \
        }                                                                                                     \
        if (hs) {                                                                                             \
            memcpy(hs + t * N * EB, h, sizeof(float) * N * EB);                                               \
            memcpy(accs + t * EB, acc, sizeof(float) * EB);                                                   \
        }                                                                                                     \
    }                                                                                                         \
}

/* The reverse-time step of the scan for one block's N state rows (EB channels each), given dL/dy_t = g:
 *   gh[n] = gh[n] * a_{t+1}[n] + g C_t[n]            (dL/dh_t; a1 holds a_{t+1}, zeros at the last step)
 *   gdd   = gh[n] * (h_t[n] - dx B_t[n])             (dL/d(delta A): h_{t-1} a_t = h_t - delta x B)
 *   sdA += gdd A[n];  shB += gh[n] B_t[n];  gA[n] += gdd delta
 *   gB[n] = sum_e gh[n] dx;  gC[n] = sum_e g h_t[n]   (sums over the block's channels)
 * sdA and shB are written (EB values), gA and gh updated in place. With AVX-512 the 2N sums over channels
 * are done 16 rows at a time by a transposing reduction (46 instructions for 16 sums instead of ~9 each). */
#if defined(__AVX512F__)
/* out[n] = sum of the 16 lanes of v[n], n < 16 */
static inline __attribute__((always_inline)) void hsum16x16(const __m512 *v, float *out) {
    __m512 w[8], x[4], y[2];
    for (int k = 0; k < 8; k++)   /* 128-bit lanes 0, 1: row 2k; 2, 3: row 2k + 1 */
        w[k] = _mm512_add_ps(_mm512_shuffle_f32x4(v[2 * k], v[2 * k + 1], 0x44),
                             _mm512_shuffle_f32x4(v[2 * k], v[2 * k + 1], 0xEE));
    for (int k = 0; k < 4; k++)   /* lane j: row 4k + j */
        x[k] = _mm512_add_ps(_mm512_shuffle_f32x4(w[2 * k], w[2 * k + 1], 0x88),
                             _mm512_shuffle_f32x4(w[2 * k], w[2 * k + 1], 0xDD));
    for (int k = 0; k < 2; k++)   /* lane j, elements 0-1: row 8k + j; 2-3: row 8k + 4 + j */
        y[k] = _mm512_add_ps(_mm512_shuffle_ps(x[2 * k], x[2 * k + 1], _MM_SHUFFLE(1, 0, 1, 0)),
                             _mm512_shuffle_ps(x[2 * k], x[2 * k + 1], _MM_SHUFFLE(3, 2, 3, 2)));
    /* element 4j + i: row 4i + j */
    __m512 z = _mm512_add_ps(_mm512_shuffle_ps(y[0], y[1], _MM_SHUFFLE(2, 0, 2, 0)),
                             _mm512_shuffle_ps(y[0], y[1], _MM_SHUFFLE(3, 1, 3, 1)));
    const __m512i idx = _mm512_setr_epi32(0, 4, 8, 12, 1, 5, 9, 13, 2, 6, 10, 14, 3, 7, 11, 15);
    _mm512_storeu_ps(out, _mm512_permutexvar_ps(idx, z));
}
#endif

static inline __attribute__((always_inline)) void
bwd_state_rows(long N, float *restrict gh, float *restrict gA, const float *restrict A, const float *restrict ht,
               const float *restrict a1, const float *restrict g, const float *restrict dx,
               const float *restrict d, const float *restrict bn, const float *restrict cn, float *restrict sdA,
               float *restrict shB, float *restrict gB, float *restrict gC) {
#if defined(__AVX512F__) && EB == 32
    __m512 sb[NMAX], sc[NMAX], tmp[16];
    __m512 sdA0 = _mm512_setzero_ps(), sdA1 = _mm512_setzero_ps(), shB0 = _mm512_setzero_ps(), shB1 = _mm512_setzero_ps();
    const __m512 g0 = _mm512_loadu_ps(g), g1 = _mm512_loadu_ps(g + 16), dx0 = _mm512_loadu_ps(dx),
                 dx1 = _mm512_loadu_ps(dx + 16), d0 = _mm512_loadu_ps(d), d1 = _mm512_loadu_ps(d + 16);
    for (long n = 0; n < N; n++) {
        const long o = n * EB;
        const __m512 bv = _mm512_set1_ps(bn[n]), cv = _mm512_set1_ps(cn[n]);
        const __m512 h0 = _mm512_loadu_ps(ht + o), h1 = _mm512_loadu_ps(ht + o + 16);
        __m512 gh0 = _mm512_fmadd_ps(_mm512_loadu_ps(gh + o), _mm512_loadu_ps(a1 + o), _mm512_mul_ps(g0, cv));
        __m512 gh1 = _mm512_fmadd_ps(_mm512_loadu_ps(gh + o + 16), _mm512_loadu_ps(a1 + o + 16), _mm512_mul_ps(g1, cv));
        _mm512_storeu_ps(gh + o, gh0);
        _mm512_storeu_ps(gh + o + 16, gh1);
        const __m512 gdd0 = _mm512_mul_ps(gh0, _mm512_fnmadd_ps(dx0, bv, h0));
        const __m512 gdd1 = _mm512_mul_ps(gh1, _mm512_fnmadd_ps(dx1, bv, h1));
        sdA0 = _mm512_fmadd_ps(gdd0, _mm512_loadu_ps(A + o), sdA0);
        sdA1 = _mm512_fmadd_ps(gdd1, _mm512_loadu_ps(A + o + 16), sdA1);
        shB0 = _mm512_fmadd_ps(gh0, bv, shB0);
        shB1 = _mm512_fmadd_ps(gh1, bv, shB1);
        _mm512_storeu_ps(gA + o, _mm512_fmadd_ps(gdd0, d0, _mm512_loadu_ps(gA + o)));
        _mm512_storeu_ps(gA + o + 16, _mm512_fmadd_ps(gdd1, d1, _mm512_loadu_ps(gA + o + 16)));
        sb[n] = _mm512_fmadd_ps(gh1, dx1, _mm512_mul_ps(gh0, dx0));
        sc[n] = _mm512_fmadd_ps(g1, h1, _mm512_mul_ps(g0, h0));
    }
    _mm512_storeu_ps(sdA, sdA0);
    _mm512_storeu_ps(sdA + 16, sdA1);
    _mm512_storeu_ps(shB, shB0);
    _mm512_storeu_ps(shB + 16, shB1);
    float out[16];
    for (long n0 = 0; n0 < N; n0 += 16) {
        long m = N - n0 < 16 ? N - n0 : 16;
        for (int which = 0; which < 2; which++) {
            const __m512 *src = which ? sc : sb;
            for (long k = 0; k < 16; k++) tmp[k] = k < m ? src[n0 + k] : _mm512_setzero_ps();
            hsum16x16(tmp, out);
            float *dst = which ? gC : gB;
            for (long k = 0; k < m; k++) dst[n0 + k] = out[k];
        }
    }
#else
    for (long e = 0; e < EB; e++) sdA[e] = shB[e] = 0.0f;
    for (long n = 0; n < N; n++) {
        float b = bn[n], c = cn[n], sb = 0.0f, sc = 0.0f;
        float *ghn = gh + n * EB, *gan = gA + n * EB;
        const float *an = A + n * EB, *htn = ht + n * EB, *a1n = a1 + n * EB;
        for (long e = 0; e < EB; e++) {
            float ghv = ghn[e] * a1n[e] + g[e] * c;
            float gdd = ghv * (htn[e] - dx[e] * b);
            ghn[e] = ghv;
            sdA[e] += gdd * an[e];
            shB[e] += ghv * b;
            gan[e] += gdd * d[e];
            sb += ghv * dx[e];
            sc += g[e] * htn[e];
        }
        gB[n] = sb;
        gC[n] = sc;
    }
#endif
}

/* One (sample, channel block) backward: gx (L, E rows), gz (rows sgz apart), part: (L, R + 2N) sums
 * over the block's channels of the gradients of dt_in, B, C; wpart: (NE, R + 2) per channel: the
 * gradients of W (R values), dtb, D; apart: (NE, N) the gradient of A. scratch: L * (2N + 3) * EB floats. */
#define DEFINE_TRAIN_BWD(NAME, FWD, T, LD)                                                                     \
static inline __attribute__((always_inline)) void                                                               \
NAME(const float *restrict x, long E, const T *restrict dbc, long sbc, long R, const float *restrict W,        \
     const float *restrict dtb, const float *restrict A, const float *restrict D, const T *restrict z, long sz, \
     const T *restrict gy, float *restrict gx, float *restrict gz, long sgz, float *restrict part,            \
     float *restrict wpart, float *restrict apart, long L, float *restrict scratch, long NE, long N) {       \
    float *hs = scratch, *as = hs + L * N * EB, *accs = as + L * N * EB, *ds = accs + L * EB,                 \
          *sps = ds + L * EB;                                                                                 \
    FWD(x, E, dbc, sbc, R, W, dtb, A, D, z, sz, NULL, L, hs, as, accs, ds, sps, NE, N);                       \
    float gh[NMAX * EB], At[NMAX * EB], gAt[NMAX * EB], gW[RMAX * EB], none[NMAX * EB];                        \
    float xv[EB], dx[EB], g[EB], sdA[EB], shB[EB], gp[EB], Dv[EB], gb[EB], gDv[EB];                           \
    long P = R + 2 * N;                                                                                       \
    for (long n = 0; n < N; n++)                                                                              \
        for (long e = 0; e < EB; e++) {                                                                       \
            At[n * EB + e] = e < NE ? A[e * N + n] : 0.0f;                                                    \
            gh[n * EB + e] = gAt[n * EB + e] = none[n * EB + e] = 0.0f;                                       \
        }                                                                                                     \
    for (long i = 0; i < R * EB; i++) gW[i] = 0.0f;                                                           \
    for (long e = 0; e < EB; e++) {                                                                           \
        xv[e] = dx[e] = g[e] = gp[e] = gb[e] = gDv[e] = 0.0f;                                                 \
        Dv[e] = e < NE ? D[e] : 0.0f;                                                                         \
    }                                                                                                         \
    for (long t = L - 1; t >= 0; t--) {                                                                       \
        const T *row = dbc + t * sbc, *zt = z + t * sz;                                                       \
        if (t >= PF) {                                                                                        \
            prefetch_row(x + (t - PF) * E, NE * 4);                                                           \
            prefetch_row(gy + (t - PF) * E, NE * sizeof(T));                                                  \
            prefetch_row(z + (t - PF) * sz, NE * sizeof(T));                                                  \
            prefetch_row(gx + (t - PF) * E, NE * 4);                                                          \
            prefetch_row(gz + (t - PF) * sgz, NE * 4);                                                        \
        }                                                                                                     \
        const float *d = ds + t * EB, *sp = sps + t * EB, *ac = accs + t * EB;                                \
        const float *ht = hs + t * N * EB, *an1 = t + 1 < L ? as + (t + 1) * N * EB : none;                   \
        const T *gyt = gy + t * E;                                                                            \
        for (long e = 0; e < NE; e++) {                                                                       \
            float zv = LD(zt[e]), sg = 1.0f / (1.0f + exp_fast(-zv)), gv = LD(gyt[e]);                        \
            xv[e] = x[t * E + e];                                                                             \
            g[e] = gv * zv * sg;                                 /* dL/d(scan y) = gy SiLU(z) */              \
            gz[t * sgz + e] = gv * (ac[e] + Dv[e] * xv[e]) * sg * (1.0f + zv * (1.0f - sg));                  \
            gDv[e] += g[e] * xv[e];                                                                           \
            dx[e] = d[e] * xv[e];                                                                             \
        }                                                                                                     \
        float *pt = part + t * P, bn[NMAX], cn[NMAX];                                                         \
        for (long n = 0; n < N; n++) { bn[n] = LD(row[R + n]); cn[n] = LD(row[R + N + n]); }                  \
        bwd_state_rows(N, gh, gAt, At, ht, an1, g, dx, d, bn, cn, sdA, shB, pt + R, pt + R + N);              \
        for (long e = 0; e < NE; e++) {                                                                       \
            gx[t * E + e] = shB[e] * d[e] + g[e] * Dv[e];                                                     \
            gp[e] = (sdA[e] + shB[e] * xv[e]) * sp[e];            /* dL/dp = dL/ddelta softplus'(p) */       \
            gb[e] += gp[e];                                                                                   \
        }                                                                                                     \
        for (long r = 0; r < R; r++) {                                                                        \
            float v = LD(row[r]), s = 0.0f;                                                                   \
            const float *wr = W + r * E;                                                                      \
            float *gwr = gW + r * EB;                                                                         \
            for (long e = 0; e < NE; e++) {                                                                   \
                gwr[e] += v * gp[e];                                                                          \
                s += gp[e] * wr[e];                                                                           \
            }                                                                                                 \
            pt[r] = s;                                                                                        \
        }                                                                                                     \
    }                                                                                                         \
    for (long e = 0; e < NE; e++) {                                                                           \
        for (long r = 0; r < R; r++) wpart[e * (R + 2) + r] = gW[r * EB + e];                                 \
        wpart[e * (R + 2) + R] = gb[e];                                                                       \
        wpart[e * (R + 2) + R + 1] = gDv[e];                                                                  \
        for (long n = 0; n < N; n++) apart[e * N + n] = gAt[n * EB + e];                                      \
    }                                                                                                         \
}

DEFINE_TRAIN_FWD(train_fwd_f32, float, LD_F32, ST_F32, dt_proj_f32)
DEFINE_TRAIN_FWD(train_fwd_bf16, bf16, LD_BF16, ST_BF16, dt_proj_bf16)
DEFINE_TRAIN_BWD(train_bwd_f32, train_fwd_f32, float, LD_F32)
DEFINE_TRAIN_BWD(train_bwd_bf16, train_fwd_bf16, bf16, LD_BF16)

/* FN(args..., NE, N) with compile-time NE = EB and N = 16 where the shape allows. */
#define TRAIN_DISPATCH(FN, ne, N, ...)                                                                        \
    do {                                                                                                      \
        if ((ne) == EB && (N) == 16) FN(__VA_ARGS__, EB, 16);                                                 \
        else if ((ne) == EB) FN(__VA_ARGS__, EB, N);                                                          \
        else FN(__VA_ARGS__, ne, N);                                                                          \
    } while (0)

/* y (S, L, E) in the dtype of dbc and z (is_bf16: bfloat16, which out_proj's bf16 matmul reads as it is). */
void mamba_scan_train_fwd(const float *x, const void *dbc, long sbc, long R, const float *W, const float *dtb,
                          const float *A, const float *D, const void *z, long sz, void *y,
                          long G, long B, long L, long E, long N, long is_bf16) {
    long nblk = num_blocks(E);
#pragma omp parallel
    {
        float *ds = (float *)malloc(sizeof(float) * L * EB);
#pragma omp for schedule(dynamic, 1)
        for (long item = 0; item < G * B * nblk; item++) {
            long s = item / nblk, e0 = (item % nblk) * EB, g = s / B, ne = E - e0 < EB ? E - e0 : EB;
            long o = s * L * E + e0;
            if (is_bf16) TRAIN_DISPATCH(train_fwd_bf16, ne, N, x + o, E, (const bf16 *)dbc + s * L * sbc, sbc, R,
                                        W + g * R * E + e0, dtb + g * E + e0, A + (g * E + e0) * N, D + g * E + e0,
                                        (const bf16 *)z + s * L * sz + e0, sz, (bf16 *)y + o, L, NULL, NULL, NULL, ds,
                                        NULL);
            else TRAIN_DISPATCH(train_fwd_f32, ne, N, x + o, E, (const float *)dbc + s * L * sbc, sbc, R,
                                W + g * R * E + e0, dtb + g * E + e0, A + (g * E + e0) * N, D + g * E + e0,
                                (const float *)z + s * L * sz + e0, sz, (float *)y + o, L, NULL, NULL, NULL, ds, NULL);
        }
        free(ds);
    }
}

/* gy (S, L, E), float32 or bfloat16 as y (is_bf16) -> gx (S, L, E); gz: rows sgz apart (the gradient of
 * xz, sgz = 2E, pointing at column E: columns 0..E-1 of each row are set to 0 here, the conv's gradient
 * comes separately); gdbc (S, L, R + 2N); gW (G, R, E); gdtb, gD (G, E); gA (G, E, N); all float32.
 * part: scratch (S * nblk, L, R + 2N); wpart: (S, E, R + 2); apart: (S, E, N). */
void mamba_scan_train_bwd(const float *x, const void *dbc, long sbc, long R, const float *W, const float *dtb,
                          const float *A, const float *D, const void *z, long sz, const void *gy, float *gx,
                          float *gz, long sgz, float *gdbc, float *gW, float *gdtb, float *gA, float *gD,
                          float *part, float *wpart, float *apart, long G, long B, long L, long E, long N,
                          long is_bf16) {
    long nblk = num_blocks(E), P = R + 2 * N, S = G * B;
#pragma omp parallel
    {
        float *scratch = (float *)malloc(sizeof(float) * L * (2 * N + 3) * EB);
        if (sgz >= 2 * E) {
#pragma omp for schedule(static) nowait
            for (long r = 0; r < S * L; r++) memset(gz + r * sgz - E, 0, sizeof(float) * E);
        }
#pragma omp for schedule(dynamic, 1)
        for (long item = 0; item < S * nblk; item++) {
            long s = item / nblk, e0 = (item % nblk) * EB, g = s / B, ne = E - e0 < EB ? E - e0 : EB;
            long o = s * L * E + e0;
            float *pp = part + item * L * P, *wp = wpart + (s * E + e0) * (R + 2), *ap = apart + (s * E + e0) * N;
            if (is_bf16) TRAIN_DISPATCH(train_bwd_bf16, ne, N, x + o, E, (const bf16 *)dbc + s * L * sbc, sbc, R,
                                        W + g * R * E + e0, dtb + g * E + e0, A + (g * E + e0) * N, D + g * E + e0,
                                        (const bf16 *)z + s * L * sz + e0, sz, (const bf16 *)gy + o, gx + o,
                                        gz + s * L * sgz + e0, sgz, pp, wp, ap, L, scratch);
            else TRAIN_DISPATCH(train_bwd_f32, ne, N, x + o, E, (const float *)dbc + s * L * sbc, sbc, R,
                                W + g * R * E + e0, dtb + g * E + e0, A + (g * E + e0) * N, D + g * E + e0,
                                (const float *)z + s * L * sz + e0, sz, (const float *)gy + o, gx + o,
                                gz + s * L * sgz + e0, sgz, pp, wp, ap, L, scratch);
        }
        free(scratch);
#pragma omp for schedule(static) nowait  /* after the items' barrier: every part written */
        for (long s = 0; s < S; s++)
            for (long i = 0; i < L * P; i++) {
                float sum = 0.0f;
                for (long k = 0; k < nblk; k++) sum += part[(s * nblk + k) * L * P + i];
                gdbc[s * L * P + i] = sum;
            }
#pragma omp for schedule(static)
        for (long c = 0; c < G * E; c++) {  /* channel c = g * E + e: its group's samples b = 0..B-1 in order */
            long g = c / E, e = c % E;
            for (long j = 0; j < R + 2; j++) {
                float sum = 0.0f;
                for (long b = 0; b < B; b++) sum += wpart[((g * B + b) * E + e) * (R + 2) + j];
                if (j < R) gW[(g * R + j) * E + e] = sum;
                else if (j == R) gdtb[c] = sum;
                else gD[c] = sum;
            }
            for (long n = 0; n < N; n++) {
                float sum = 0.0f;
                for (long b = 0; b < B; b++) sum += apart[((g * B + b) * E + e) * N + n];
                gA[c * N + n] = sum;
            }
        }
    }
}
