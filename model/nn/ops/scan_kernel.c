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
 * SiLU of the Mamba layer, float32: x read in place from the in_proj output, the pre-activation
 * recomputed in the backward, the weight and bias gradients reduced over samples in a fixed order.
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

#define STATE_STEP(hn, an, d, dx, acc, b, c, n)                                                                 \
    do {                                                                                                      \
        __m512 bv_ = _mm512_set1_ps(b), cv_ = _mm512_set1_ps(c);                                              \
        for (long e_ = 0; e_ < (n); e_ += 16) {                                                               \
            __m512 a_ = exp2_v(_mm512_mul_ps(_mm512_loadu_ps((d) + e_), _mm512_loadu_ps((an) + e_)));         \
            __m512 h_ = _mm512_fmadd_ps(a_, _mm512_loadu_ps((hn) + e_), _mm512_mul_ps(_mm512_loadu_ps((dx) + e_), bv_)); \
            _mm512_storeu_ps((hn) + e_, h_);                                                                  \
            _mm512_storeu_ps((acc) + e_, _mm512_fmadd_ps(cv_, h_, _mm512_loadu_ps((acc) + e_)));              \
        }                                                                                                     \
    } while (0)
#else
#define STATE_STEP(hn, an, d, dx, acc, b, c, n)                                                                 \
    do {                                                                                                      \
        float *hn_ = (hn);                                                                                    \
        const float *an_ = (an);                                                                              \
        for (long e_ = 0; e_ < (n); e_++) {                                                                   \
            float hv_ = exp2_fast((d)[e_] * an_[e_]) * hn_[e_] + (dx)[e_] * (b);                              \
            hn_[e_] = hv_;                                                                                    \
            (acc)[e_] += (c) * hv_;                                                                           \
        }                                                                                                     \
    } while (0)
#endif

#define PF 6  /* time steps to prefetch ahead */

static inline __attribute__((always_inline)) void prefetch_row(const void *p, long bytes) {
    for (long i = 0; i < bytes; i += 64) __builtin_prefetch((const char *)p + i);
}

/* One (sample, channel block) forward. Pointers are at the sample's first row and the block's first
 * channel; s* are row strides (values per time step). The step runs over all EBK channels; channels
 * NE..EBK-1 are padding (delta = 0, so their state stays 0) and nothing is read or written for them.
 * NE is EBK (a compile-time trip count) for full blocks, or the variable ne for a partial last one.
 * delta: with Wdt NULL, read from dt (channels of rows sd apart); else dt_proj is applied here:
 * delta = softplus(dtb[e] + sum_r dt[r] Wdt[r * sW + e]), dt pointing at the R inputs of each row. */
#define DEFINE_FWD_BLOCK(NAME, EBK, NE, T, LD, ST)                                                             \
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
            for (long e = 0; e < NE; e++) d[e] = dtb[e];                                                      \
            for (long r = 0; r < R; r++) {                                                                    \
                float v = LD(dtt[r]);                                                                         \
                const float *wr = Wdt + r * sW;                                                               \
                for (long e = 0; e < NE; e++) d[e] += v * wr[e];                                              \
            }                                                                                                 \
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

DEFINE_FWD_BLOCK(fwd_block32, 32, 32, float, LD_F32, ST_F32)
DEFINE_FWD_BLOCK(fwd_block16, 16, 16, float, LD_F32, ST_F32)
DEFINE_FWD_BLOCK(fwd_block_part, 32, ne, float, LD_F32, ST_F32)
DEFINE_FWD_BLOCK(fwd_block32_bf16, 32, 32, bf16, LD_BF16, ST_BF16)
DEFINE_FWD_BLOCK(fwd_block16_bf16, 16, 16, bf16, LD_BF16, ST_BF16)
DEFINE_FWD_BLOCK(fwd_block_part_bf16, 32, ne, bf16, LD_BF16, ST_BF16)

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
static inline __attribute__((always_inline)) void
conv_rows(const float *x, long sx, long t, long K, const float *zero, const float **xr) {
    for (long k = 0; k < K; k++) {
        long src = t - (K - 1) + k;
        xr[k] = src >= 0 ? x + src * sx : zero;
    }
}

/* One (sample, channel block); x, y at the block's first channel of the sample's row 0. Called with
 * compile-time NE = EB and K = 4 where they apply, so that the tap loops unroll and each channel's
 * values stay in registers (one pass over the channels per time step). */
static inline __attribute__((always_inline)) void
conv_fwd_block(const float *x, long sx, const float *w, const float *bias, float *restrict y, long L, long E,
               long NE, long K) {
    float wT[KMAX * EB], bv[EB], zero[EB] = {0};
    const float *xr[KMAX];
    conv_taps(w, bias, K, NE, wT, bv);
    for (long t = 0; t < L; t++) {
        conv_rows(x, sx, t, K, zero, xr);
        float *restrict yt = y + t * E;
#pragma omp simd
        for (long e = 0; e < NE; e++) {
            float p = bv[e];
            for (long k = 0; k < K; k++) p += wT[k * EB + e] * xr[k][e];
            yt[e] = silu(p);
        }
    }
}

static inline __attribute__((always_inline)) void
conv_bwd_block(const float *x, long sx, const float *w, const float *bias, const float *restrict gy,
               float *restrict gx, long sgx, float *restrict part, long L, long E, long NE, long K) {
    float wT[KMAX * EB], bv[EB], zero[EB] = {0}, gb[EB] = {0}, gw[KMAX * EB]; /* gw [k][e] */
    float ring[KMAX * EB];  /* gp_t in row t % K; rows of t >= L are never written: gp_{>=L} = 0 */
    const float *xr[KMAX], *gq[KMAX];
    conv_taps(w, bias, K, NE, wT, bv);
    for (long i = 0; i < K * EB; i++) ring[i] = gw[i] = 0.0f;
    for (long t = L - 1; t >= 0; t--) {
        conv_rows(x, sx, t, K, zero, xr);
        float *gp = ring + (t % K) * EB;
        for (long k = 0; k < K - 1; k++) gq[k] = ring + ((t + K - 1 - k) % K) * EB;  /* gp_{t+(K-1)-k} */
        const float *restrict gyt = gy + t * E;
        float *restrict gxt = gx + t * sgx;
#pragma omp simd  /* gp and the gq rows are different rows of the ring */
        for (long e = 0; e < NE; e++) {
            float p = bv[e];
            for (long k = 0; k < K; k++) p += wT[k * EB + e] * xr[k][e];
            float sg = 1.0f / (1.0f + exp_fast(-p));
            float g = gyt[e] * sg * (1.0f + p * (1.0f - sg));     /* gp = gy SiLU'(p) */
            gp[e] = g;
            gb[e] += g;
            for (long k = 0; k < K; k++) gw[k * EB + e] += g * xr[k][e];
            float s = wT[(K - 1) * EB + e] * g;
            for (long k = 0; k < K - 1; k++) s += wT[k * EB + e] * gq[k][e];
            gxt[e] = s;
        }
    }
    for (long e = 0; e < NE; e++) {
        for (long k = 0; k < K; k++) part[e * (K + 1) + k] = gw[k * EB + e];
        part[e * (K + 1) + K] = gb[e];
    }
}

/* BLOCK(args..., NE, K) with compile-time NE and K where the shape allows. */
#define CONV_DISPATCH(BLOCK, ne, K, ...)                                                                      \
    do {                                                                                                      \
        if ((K) == 4 && (ne) == EB) BLOCK(__VA_ARGS__, EB, 4);                                                \
        else if ((K) == 4) BLOCK(__VA_ARGS__, ne, 4);                                                         \
        else BLOCK(__VA_ARGS__, ne, K);                                                                       \
    } while (0)

void mamba_conv_silu_fwd_train(const float *x, long sx, const float *w, const float *bias, float *y,
                               long G, long B, long L, long E, long K) {
    long nblk = num_blocks(E);
#pragma omp parallel for schedule(dynamic, 2)
    for (long item = 0; item < G * B * nblk; item++) {
        long s = item / nblk, e0 = (item % nblk) * EB, ne = E - e0 < EB ? E - e0 : EB, c = (s / B) * E + e0;
        CONV_DISPATCH(conv_fwd_block, ne, K, x + s * L * sx + e0, sx, w + c * K, bias + c, y + s * L * E + e0, L, E);
    }
}

/* gy (G*B, L, E) -> gx, gw (G*E, K), gbias (G*E); part: scratch (G*B, E, K+1). gx: (G*B, L, sgx), sgx >= E,
 * its columns E.. set to 0: with sgx = 2E it is the whole gradient of the in_proj output xz (z's part
 * comes separately), so autograd needs no zero-filled slice_backward for x. */
void mamba_conv_silu_bwd(const float *x, long sx, const float *w, const float *bias, const float *gy, float *gx,
                         long sgx, float *gw, float *gbias, float *part, long G, long B, long L, long E, long K) {
    long nblk = num_blocks(E);
#pragma omp parallel
    {
        if (sgx > E) {  /* columns apart from the items' */
#pragma omp for schedule(static) nowait
            for (long r = 0; r < G * B * L; r++) memset(gx + r * sgx + E, 0, sizeof(float) * (sgx - E));
        }
#pragma omp for schedule(dynamic, 2)
        for (long item = 0; item < G * B * nblk; item++) {
            long s = item / nblk, e0 = (item % nblk) * EB, ne = E - e0 < EB ? E - e0 : EB, c = (s / B) * E + e0;
            CONV_DISPATCH(conv_bwd_block, ne, K, x + s * L * sx + e0, sx, w + c * K, bias + c, gy + s * L * E + e0,
                          gx + s * L * sgx + e0, sgx, part + (s * E + e0) * (K + 1), L, E);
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
 * contiguous, float32 or bfloat16 when x_bf16; r_out: (B, L, d) contiguous float32. */
#define TOK 16  /* tokens per tile of the channel-major path */

static inline __attribute__((always_inline)) float ld_h(const void *h, long i, long bf) {
    return bf ? bf2f(((const bf16 *)h)[i]) : ((const float *)h)[i];
}

void mamba_module_pre(const void *h, long hb, long ht, long hc, const float *r, long rb, long rt, long rc,
                      const float *e, const float *w, float eps, void *x, float *r_out, long G, long B, long L,
                      long d, long x_bf16, long h_bf16) {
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
                    long o = ((g * B + b) * L + t) * d;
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
                        long o = ((g * B + b) * L + t0 + tt) * d;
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
