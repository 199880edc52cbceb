/* Selective scan (Mamba S6) for the CPU: forward and analytic backward.
 *
 * Layout (all float32, contiguous): x, delta, y: (B, L, E); A: (B, E, N); Bm, Cm: (B, L, N).
 *   h_t[e,n] = exp(delta_t[e] * A[e,n]) * h_{t-1}[e,n] + delta_t[e] * x_t[e] * B_t[n]
 *   y_t[e]   = sum_n C_t[n] * h_t[e,n]
 * Work items are (sample, block of EB channels); the block's state (EB x N floats) stays in L1 for
 * the whole sequence. Each step first fills one contiguous EB*N array of exponents so the vector
 * exp runs over long loops. The backward recomputes the block's states into a scratch buffer
 * (L x EB x N floats, in L2), then scans backwards in time; gradients of B and C, which sum over
 * channels, are accumulated per block and reduced afterwards so no two threads write one place.
 * N = 16 (Mamba's default) gets a specialised copy with a constant trip count.
 */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#define EB 32      /* channels per work item */
#define NMAX 64

static inline __attribute__((always_inline)) void
fwd_block(const float *x, const float *delta, const float *A, const float *Bm, const float *Cm, float *y,
          long b, long e0, long e1, long L, long E, long N, float *hs /* L*EB*N or NULL */) {
    float h[EB * NMAX], a[EB * NMAX];
    long w = (e1 - e0) * N;
    memset(h, 0, sizeof(float) * w);
    const float *Ab = A + (b * E + e0) * N;
    for (long t = 0; t < L; t++) {
        const float *bt = Bm + (b * L + t) * N, *ct = Cm + (b * L + t) * N;
        const float *dt = delta + (b * L + t) * E + e0, *xt = x + (b * L + t) * E + e0;
        for (long e = 0; e < e1 - e0; e++)
            for (long n = 0; n < N; n++) a[e * N + n] = dt[e] * Ab[e * N + n];
        for (long i = 0; i < w; i++) a[i] = expf(a[i]);
        for (long e = 0; e < e1 - e0; e++) {
            float dx = dt[e] * xt[e];
            for (long n = 0; n < N; n++) h[e * N + n] = a[e * N + n] * h[e * N + n] + dx * bt[n];
        }
        if (y) {
            float *yt = y + (b * L + t) * E + e0;
            for (long e = 0; e < e1 - e0; e++) {
                float acc = 0.f;
                for (long n = 0; n < N; n++) acc += h[e * N + n] * ct[n];
                yt[e] = acc;
            }
        }
        if (hs) memcpy(hs + t * w, h, sizeof(float) * w);
    }
}

static inline __attribute__((always_inline)) void
bwd_block(const float *x, const float *delta, const float *A, const float *Bm, const float *Cm, const float *gy,
          float *gx, float *gdelta, float *gA, float *gBp, float *gCp,
          long b, long e0, long e1, long L, long E, long N, float *hs) {
    float gh[EB * NMAX], a[EB * NMAX], anext[EB * NMAX], gdd[EB * NMAX];
    long ne = e1 - e0, w = ne * N;
    fwd_block(x, delta, A, Bm, Cm, NULL, b, e0, e1, L, E, N, hs);
    const float *Ab = A + (b * E + e0) * N;
    float *gAb = gA + (b * E + e0) * N;
    memset(gAb, 0, sizeof(float) * w);
    memset(gh, 0, sizeof(float) * w);
    for (long i = 0; i < w; i++) anext[i] = 0.f;
    for (long t = L - 1; t >= 0; t--) {
        const float *bt = Bm + (b * L + t) * N, *ct = Cm + (b * L + t) * N;
        const float *dt = delta + (b * L + t) * E + e0, *xt = x + (b * L + t) * E + e0;
        const float *gyt = gy + (b * L + t) * E + e0;
        float *gxt = gx + (b * L + t) * E + e0, *gdt = gdelta + (b * L + t) * E + e0;
        float *gBt = gBp + t * N, *gCt = gCp + t * N;  /* this block's partial sums */
        const float *ht = hs + t * w, *hp = t ? hs + (t - 1) * w : NULL;
        for (long e = 0; e < ne; e++)
            for (long n = 0; n < N; n++) a[e * N + n] = dt[e] * Ab[e * N + n];
        for (long i = 0; i < w; i++) a[i] = expf(a[i]);
        /* dL/dh_t = dL/dh_{t+1} * a_{t+1} + gy_t * C_t */
        for (long e = 0; e < ne; e++)
            for (long n = 0; n < N; n++) gh[e * N + n] = gh[e * N + n] * anext[e * N + n] + gyt[e] * ct[n];
        for (long i = 0; i < w; i++) gdd[i] = hp ? gh[i] * hp[i] * a[i] : 0.f;  /* d/d(delta*A) */
        for (long n = 0; n < N; n++) { gBt[n] = 0.f; gCt[n] = 0.f; }
        for (long e = 0; e < ne; e++) {
            float d = dt[e], xv = xt[e], g = gyt[e], dx = d * xv;
            float s_dA = 0.f, s_hB = 0.f;
            for (long n = 0; n < N; n++) {
                s_dA += gdd[e * N + n] * Ab[e * N + n];
                s_hB += gh[e * N + n] * bt[n];
                gAb[e * N + n] += gdd[e * N + n] * d;
                gBt[n] += gh[e * N + n] * dx;
                gCt[n] += g * ht[e * N + n];
            }
            gdt[e] = s_dA + s_hB * xv;
            gxt[e] = s_hB * d;
        }
        memcpy(anext, a, sizeof(float) * w);
    }
}

void scan_forward(const float *x, const float *delta, const float *A, const float *Bm, const float *Cm,
                  float *y, long B, long L, long E, long N) {
    long nblk = (E + EB - 1) / EB;
#pragma omp parallel for schedule(static)
    for (long item = 0; item < B * nblk; item++) {
        long b = item / nblk, e0 = (item % nblk) * EB, e1 = e0 + EB < E ? e0 + EB : E;
        if (N == 16) fwd_block(x, delta, A, Bm, Cm, y, b, e0, e1, L, E, 16, NULL);
        else fwd_block(x, delta, A, Bm, Cm, y, b, e0, e1, L, E, N, NULL);
    }
}

/* gBp, gCp: scratch (B * nblk, L, N) partial sums, reduced here into gB, gC (B, L, N). */
void scan_backward(const float *x, const float *delta, const float *A, const float *Bm, const float *Cm,
                   const float *gy, float *gx, float *gdelta, float *gA, float *gB, float *gC,
                   float *gBp, float *gCp, long B, long L, long E, long N) {
    long nblk = (E + EB - 1) / EB;
#pragma omp parallel
    {
        float *hs = (float *)malloc(sizeof(float) * L * EB * N);
#pragma omp for schedule(static)
        for (long item = 0; item < B * nblk; item++) {
            long b = item / nblk, e0 = (item % nblk) * EB, e1 = e0 + EB < E ? e0 + EB : E;
            float *pb = gBp + item * L * N, *pc = gCp + item * L * N;
            if (N == 16) bwd_block(x, delta, A, Bm, Cm, gy, gx, gdelta, gA, pb, pc, b, e0, e1, L, E, 16, hs);
            else bwd_block(x, delta, A, Bm, Cm, gy, gx, gdelta, gA, pb, pc, b, e0, e1, L, E, N, hs);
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
