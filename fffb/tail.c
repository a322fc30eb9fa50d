/* The update's element-wise tail for a batch of seeds, one pass per seed and tensor
 * (fffb/tail.py builds and calls it): the eligibility traces (fffb.traces), the step's gradient
 * (eq. 32), td-AmsProp with t-momentum's per-tensor weight (fffb.optim.BatchedTDAmsProp.step)
 * and the t-soft update of V's target (fffb.traces.BatchedTSoft.update).
 *
 * Each seed's tensors are walked one after another; a tensor (at most ~10k floats here) is read
 * from memory once, its values for t-momentum's second pass are kept in a scratch row that stays
 * in cache, and every state array is written once; a linear layer's weight's two gradients
 * are formed from their factors (the layer's output gradients and input, 1-2 rows) into a
 * scratch row as well, so they never travel to memory. Every operation is an IEEE one of float32
 * (add, multiply, divide, sqrt, compare), in the order of the torch expressions it stands for
 * (tests/test_tail.py has them), compiled without contraction of multiply-adds
 * (-ffp-contract=off), so an element's value does not depend on the vector width; the
 * per-tensor sums are taken in a fixed order (eight interleaved partial sums, combined
 * pairwise), the same on every CPU and for every batch. */

#include <math.h>
#include <stdint.h>
#include <string.h>
#ifdef __AVX__
#include <immintrin.h>
#endif

#define LANES 8

typedef float vf __attribute__((vector_size(LANES * sizeof(float))));
typedef int32_t vi __attribute__((vector_size(LANES * sizeof(float))));

static inline vf load(const float *p) {
    vf x;
    memcpy(&x, p, sizeof x);
    return x;
}

static inline void store(float *p, vf x) { memcpy(p, &x, sizeof x); }

static inline vf pick(vi mask, vf a, vf b) { return (vf)((mask & (vi)a) | (~mask & (vi)b)); }

/* torch.maximum: NaN if either is */
static inline vf maximum(vf a, vf b) { return pick((a > b) | (a != a), a, b); }

/* torch.sign: -1, 0 or 1 (a comparison's true is -1) */
static inline vf sign(vf x) {
    return __builtin_convertvector(x < 0, vf) - __builtin_convertvector(x > 0, vf);
}

static inline vf absolute(vf x) { return (vf)((vi)x & 0x7fffffff); }

static inline vf square_root(vf x) {
#ifdef __AVX__
    return _mm256_sqrt_ps(x);
#else
    vf r;
    for (int l = 0; l < LANES; l++) r[l] = sqrtf(x[l]);
    return r;
#endif
}

static inline float lanes_sum(vf acc) {
    return ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7]));
}

/* LANES elements' update up to td-AmsProp's g / denom (written to gv), and (g / denom - m)^2
 * added to the partial sums acc (lane l: the elements j with j % LANES == l). */
static inline __attribute__((always_inline)) void block(
        const float *g_pg, const float *g_model, float *e1, float *e2, float *v, float *vmax,
        const float *avg, float *gv, vf *acc, int traces, int trace_model, int use_max, int fix,
        float c1, float c2, float a_src, float a_model, float a_fix, float beta2,
        float one_beta2, float amsgrad, float bc2_sqrt, float eps) {
    vf src, gp = load(g_pg), gm = load(g_model);
    if (traces) {
        vf g = trace_model ? gp - gm : gp;
        vf t1 = load(e1) * c1 + g;
        vf s = sign(t1);
        vf t2 = maximum(load(e2) * c2 * s, absolute(t1)) * s;
        store(e1, t1);
        store(e2, t2);
        src = t2;
    } else {
        src = gp;
    }
    vf grad = gm * a_model + src * a_src;
    if (fix) grad = grad + src * a_fix;
    vf sq = load(v) * beta2 + grad * grad * one_beta2;
    store(v, sq);
    vf second = sq;
    if (use_max) {
        second = maximum(load(vmax) * amsgrad, sq);
        store(vmax, second);
    }
    vf x = grad / (square_root(second) / bc2_sqrt + eps);
    store(gv, x);
    vf d = x - load(avg);
    *acc += d * d;
}

/* One tensor's m elements through block() (g_pg, g_model: its two gradients); returns the sum
 * of (g / denom - m)^2 over them. The last m % LANES elements go through block() as a block
 * padded with zeros (whose lanes compute zeros and add +0 to the sums). Inlined into
 * first_pass_for with constant flags, so each combination is a loop without branches. */
static inline __attribute__((always_inline)) float first_pass(
        int64_t m, const float *g_pg, const float *g_model, float *e1, float *e2, float *v,
        float *vmax, const float *avg, float *gv, int traces, int trace_model, int use_max,
        int fix, float c1, float c2, float a_src, float a_model, float a_fix, float beta2,
        float one_beta2, float amsgrad, float bc2_sqrt, float eps) {
    vf acc = {0};
    int64_t j = 0;
    for (; j + LANES <= m; j += LANES)
        block(g_pg + j, g_model + j, e1 + j, e2 + j, v + j, vmax + j, avg + j, gv + j, &acc,
              traces, trace_model, use_max, fix, c1, c2, a_src, a_model, a_fix, beta2,
              one_beta2, amsgrad, bc2_sqrt, eps);
    int64_t r = m - j;
    if (r > 0) {
        float pad[8][LANES] = {{0}};
        const float *from[6] = {g_pg + j, g_model + j, e1 + j, e2 + j, v + j, vmax + j};
        for (int a = 0; a < 6; a++) memcpy(pad[a], from[a], r * sizeof(float));
        memcpy(pad[6], avg + j, r * sizeof(float));
        block(pad[0], pad[1], pad[2], pad[3], pad[4], pad[5], pad[6], pad[7], &acc, traces,
              trace_model, use_max, fix, c1, c2, a_src, a_model, a_fix, beta2, one_beta2,
              amsgrad, bc2_sqrt, eps);
        float *to[5] = {e1 + j, e2 + j, v + j, vmax + j, gv + j};
        const int back[5] = {2, 3, 4, 5, 7};
        for (int a = 0; a < 5; a++) memcpy(to[a], pad[back[a]], r * sizeof(float));
    }
    return lanes_sum(acc);
}

#define FIRST_PASS(T, TM, U, F)                                                                  \
    first_pass(m, g_pg, g_model, e1, e2, v, vmax, avg, gv, T, TM, U, F, c1, c2, a_src, a_model,  \
               a_fix, beta2, one_beta2, amsgrad, bc2_sqrt, eps)

/* first_pass for the flags' combination, each a loop of its own. */
static float first_pass_for(int64_t m, const float *g_pg, const float *g_model, float *e1,
                            float *e2, float *v, float *vmax, const float *avg, float *gv,
                            int traces, int trace_model, int use_max, int fix, float c1,
                            float c2, float a_src, float a_model, float a_fix, float beta2,
                            float one_beta2, float amsgrad, float bc2_sqrt, float eps) {
    /* the model term's trace (trace_model) only counts with traces */
    switch ((traces != 0) << 3 | (traces && trace_model) << 2 | (use_max != 0) << 1 | (fix != 0)) {
    case 0: return FIRST_PASS(0, 0, 0, 0);
    case 1: return FIRST_PASS(0, 0, 0, 1);
    case 2: return FIRST_PASS(0, 0, 1, 0);
    case 3: return FIRST_PASS(0, 0, 1, 1);
    case 8: return FIRST_PASS(1, 0, 0, 0);
    case 9: return FIRST_PASS(1, 0, 0, 1);
    case 10: return FIRST_PASS(1, 0, 1, 0);
    case 11: return FIRST_PASS(1, 0, 1, 1);
    case 12: return FIRST_PASS(1, 1, 0, 0);
    case 13: return FIRST_PASS(1, 1, 0, 1);
    case 14: return FIRST_PASS(1, 1, 1, 0);
    case 15: return FIRST_PASS(1, 1, 1, 1);
    default: return FIRST_PASS(traces, trace_model, use_max, fix); /* not reached */
    }
}

/* A linear layer's weight gradients, [out, in] each, into formed[0, m) (from the output
 * gradients r_pg [nb, out]) and formed[m, 2m) (r_model): sum over b of r[b, o] x[b, j], b in
 * order (x: the layer's input [nb, in]). */
static void outer(int64_t nb, int64_t out, int64_t in, const float *r_pg, const float *r_model,
                  const float *x, float *formed) {
    const int64_t m = out * in;
    for (int64_t o = 0; o < out; o++) {
        float *fp = formed + o * in, *fm = formed + m + o * in;
        const float p0 = r_pg[o], m0 = r_model[o];
        for (int64_t j = 0; j < in; j++) {
            fp[j] = p0 * x[j];
            fm[j] = m0 * x[j];
        }
        for (int64_t b = 1; b < nb; b++) {
            const float pb = r_pg[b * out + o], mb = r_model[b * out + o];
            const float *xb = x + b * in;
            for (int64_t j = 0; j < in; j++) {
                fp[j] = fp[j] + pb * xb[j];
                fm[j] = fm[j] + mb * xb[j];
            }
        }
    }
}

/* The whole tail for seeds 0..n-1 (row i of every [n, ...] array is seed i's).
 *
 * flat, e1, e2, v, vmax, avg: [n, p]; w_t: [n, k]; dim, dof: [k]; g_pg, g_model: [n, gsize],
 * tensor t's gradients at columns goff[t] on: its [numels[t]] gradient, or, where rows[t] > 0 (a
 * linear layer's weight [out, in] with out = outs[t]), the gradients of the layer's output,
 * [rows[t], out], with its input [rows[t], in] at columns xoff[t] of xs [n, xsize]: the
 * weight's gradient, sum_b g[b, o] x[b, i] (b in order), is formed here into formed (2
 * numels[t] floats, in cache) and never stored; per-seed coefficients c1, c2 (trace decays),
 * a_src (of e2, or of grad (V + ln pi) without traces), a_model (of grad L_model), a_fix (the
 * MSE value loss's correction of the value tensors' gradient), bc2_sqrt, step_size: [n].
 * target, sigma2: [n, nv]; weight_sum: [n, kv]; counts: [kv]: the t-soft target of the first kv
 * tensors (the value head's, nv elements); tsoft_nu < 0 for the plain soft update; one_tau
 * = 1 - tsoft_tau, nu_1 = tsoft_nu + 1 and one_beta2 = 1 - beta2 (each rounded once from the
 * double the Python code has, as its float32 arithmetic takes them).
 * scratch, formed: at least max(numels) and 2 max(numels) floats. */
void fffb_tail(int64_t n, int64_t p, int64_t k, const int64_t *numels, const float *g_pg,
               const float *g_model, int64_t gsize, const int64_t *goff, const int64_t *rows,
               const int64_t *outs, const float *xs, int64_t xsize, const int64_t *xoff,
               float *formed, float *flat, float *e1, float *e2, float *v, float *vmax,
               float *avg, float *w_t, const float *dim, const float *dof, const float *c1,
               const float *c2, const float *a_src, const float *a_model, const float *a_fix,
               const float *bc2_sqrt, const float *step_size, int traces, int trace_model,
               int use_max, int mse, float beta1, float beta2, float one_beta2, float amsgrad,
               float eps, int64_t kv, int64_t nv, float *target, float *sigma2,
               float *weight_sum, const float *counts, float tsoft_tau, float one_tau,
               float tsoft_nu, float nu_1, float tsoft_eps, float *scratch) {
    for (int64_t i = 0; i < n; i++) {
        int64_t off = 0;
        for (int64_t t = 0; t < k; t++) {
            const int64_t m = numels[t];
            const int64_t at = i * p + off;
            float *gv = scratch;
            const float *gp = g_pg + i * gsize + goff[t], *gm = g_model + i * gsize + goff[t];
            if (rows[t] > 0) {
                outer(rows[t], outs[t], m / outs[t], gp, gm, xs + i * xsize + xoff[t], formed);
                gp = formed;
                gm = formed + m;
            }
            float sq = first_pass_for(m, gp, gm, e1 + at, e2 + at,
                                      v + at, vmax + at, avg + at, gv, traces, trace_model,
                                      use_max, mse && t < kv, c1[i], c2[i], a_src[i],
                                      a_model[i], a_fix[i], beta2, one_beta2, amsgrad,
                                      bc2_sqrt[i], eps);
            /* t-momentum: wt = (dim + dof) / (sq + dof), betaw = W / (W + wt), W <- (W + wt) b1 */
            float wt = (dim[t] + dof[t]) / (sq + dof[t]);
            float w_old = w_t[i * k + t];
            float b = w_old / (w_old + wt);
            float one_b = 1.0f - b;
            w_t[i * k + t] = (w_old + wt) * beta1;
            float *pa = avg + at, *pf = flat + at;
            const float size = step_size[i];
            for (int64_t j = 0; j < m; j++) {
                float a = pa[j] * b + gv[j] * one_b;
                pa[j] = a;
                pf[j] = pf[j] + a * size;
            }
            if (t < kv) { /* t-soft update of this value tensor's target toward it */
                const int64_t vat = i * nv + off;
                float *bar = target + vat, *s2 = sigma2 + vat;
                if (tsoft_nu < 0.0f) {
                    for (int64_t j = 0; j < m; j++)
                        bar[j] = bar[j] + (pf[j] - bar[j]) * tsoft_tau;
                } else {
                    float acc[LANES] = {0};
                    int64_t j = 0; /* element j in partial sum j % LANES, as first_pass */
                    for (; j + LANES <= m; j += LANES) {
                        for (int l = 0; l < LANES; l++) {
                            float diff = pf[j + l] - bar[j + l];
                            acc[l] += diff * diff / (s2[j + l] + tsoft_eps);
                        }
                    }
                    for (int l = 0; j < m; j++, l++) {
                        float diff = pf[j] - bar[j];
                        acc[l] += diff * diff / (s2[j] + tsoft_eps);
                    }
                    float mean_ratio = (((acc[0] + acc[1]) + (acc[2] + acc[3])) +
                                        ((acc[4] + acc[5]) + (acc[6] + acc[7]))) / counts[t];
                    float wk = nu_1 / (tsoft_nu + mean_ratio);
                    float ws = weight_sum[i * kv + t];
                    float rate = wk / (ws + wk);
                    for (int64_t j = 0; j < m; j++) {
                        float diff = pf[j] - bar[j];
                        float dsq = diff * diff;
                        bar[j] = bar[j] + diff * rate;
                        s2[j] = s2[j] * one_tau + dsq * wk * tsoft_tau;
                    }
                    weight_sum[i * kv + t] = (ws + wk) * one_tau;
                }
            }
            off += m;
        }
    }
}
