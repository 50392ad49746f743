"""The located Jenkins march, and its Jacobian's sparse assembly and product, in C.

:func:`located_march` is the located march of every residual (:func:`wm_casadi.jenkins.jenkins_located_march_loop`)
as one hand-written C loop with the bits of CasADi's generated code, 3.5x faster; the rest of this
module is the Jacobian's part.

:func:`wm_casadi.jenkins.jenkins_located_jacobian_matrix` builds d f_eff / d[s; m] of every
element as a list of sparse entries (one scipy CSR construction per call), and the harmonic
balance multiplies it into the chain rule (``G @ [Ws; Wm]``). At the sizes of the drum models
(2-4 elements, N = 64-512) that is ~100 small numpy operations and a sort: on the 3D drum at
H = 1 the located part of a Jacobian took 0.66 ms, more than CasADi's part (0.4 ms).
:func:`located_product` finds the slip onsets and does the assembly and the product in two C
loops over the rows: 0.16 ms (measured with the profiler on, 2925 Jacobians of that branch).

It gives the same bits as the numpy and scipy path, so every result (continuation points,
design paths) is unchanged. The entries are made by the same floating-point operations in the
same order (no contraction to fused multiply-add); each row's entries are sorted by column
keeping their order among equal columns and summed left to right, which is what scipy's
``csr_matrix`` does to duplicates in a row of up to 16 entries (its sort is an insertion sort
there); and a row's product is accumulated from zero in column order, as ``csr_matvecs`` does.
The cubes t^3 of the Hermite basis and th^3 of the onset fraction are taken in numpy, whose
vectorised ``pow`` differs from the C library's in the last bit. A row with more than 16 entries
(slip onsets in two consecutive intervals on top of a reference at a turn) makes it return None,
and the caller takes the numpy path for that call. The library is built once per machine by the
system C compiler (:func:`wm_casadi.compiled.c_library`); without one, or with ``hb.compile =
"never"``, everything runs in numpy with the same results.
"""
from __future__ import annotations

import ctypes
from functools import lru_cache

import casadi as ca
import numpy as np


__all__ = ["located_march", "located_product"]

#: most entries of one row that the C path sorts (scipy's sort is stable up to this many)
MAX_ROW = 16

_SOURCE = r"""
#include <math.h>
#include <stdint.h>
#include <string.h>

#define MAX_ROW 16
#define MAX_ALL 24

/* the located slip onsets of jenkins_located_jacobian_matrix (wm_casadi.jenkins), in row-major order: element,
   sample j, the clipped fraction th, whether it lies inside (0, 1), and the shares a_al, b_al,
   a_be (b_be needs th^3, which numpy computes); returns their number */
int64_t located_onsets(int64_t ne, int64_t N, const double *s, const double *f, const double *trace, const double *kd,
                    const double *muN, int64_t *eo, int64_t *jo, double *th_o, signed char *inside_o,
                    double *a_al, double *b_al, double *a_be)
{
    int64_t n = 0;
    for (int64_t e = 0; e < ne; e++) {
        for (int64_t j = 0; j < N; j++) {
            int64_t i = (j - 1 + N) % N;
            const double *se = s + e * N, *fe = f + e * N;
            double pre = fe[i] + kd[e] * (se[j] - se[i]);
            if (trace[e * 6 * N + 4 * N + j] > 0.5 || !(fabs(pre) > muN[e]))
                continue;
            double lim = pre >= 0 ? muN[e] : -muN[e];
            double u = lim - fe[i], v = pre - fe[i];
            v = fabs(v) > 1e-300 ? v : 1e-300;
            double th = u / v;
            int in = (th > 0) && (th < 1);
            th = th < 0.0 ? 0.0 : (th > 1.0 ? 1.0 : th);
            eo[n] = e; jo[n] = j; th_o[n] = th; inside_o[n] = (signed char)in;
            a_al[n] = in ? ((2 - th) * (2 * th - 1) + th * (1 - th)) / 6 : 0.0;
            b_al[n] = in ? th * th * (3 - 2 * th) / 6 : 0.0;
            a_be[n] = in ? ((1 + th) * (2 * th - 1) - th * (1 - th)) / 6 : 0.0;
            n++;
        }
    }
    return n;
}

/* the entries of row (e, j) of d f_eff / d[s; m] before the onset terms (at most 5), in the
   order jenkins_located_jacobian_matrix appends them; returns their number */
static int own_entries(int64_t N, int64_t e, int64_t j, const signed char *code, const int64_t *L, const double *trace,
                       double kd, const double *t3s, double h, int64_t *col, double *val)
{
    int64_t base = 2 * N * e, n = 0;
    if (code[e * 2 * N + N + j] == 2)
        return 0;                                   /* saturated: d f_j = 0 */
    col[n] = base + j; val[n] = kd; n++;
    int64_t l = L[e * N + j];
    if (l < 0)
        return (int)n;
    signed char lc = code[e * 2 * N + l];
    int64_t lj = l % N;
    if (lc == 2) {
        col[n] = base + lj; val[n] = -kd; n++;
    } else if (lc == 1) {
        int64_t c = lj, ce = (c - 1 + N) % N;
        int te = trace[e * 6 * N + 4 * N + c] > 0.5;
        /* the Hermite basis as hermite_basis() computes it, from numpy's t^3 */
        double t = trace[e * 6 * N + 5 * N + c], t2 = t * t, t3 = t3s[e * N + c];
        double h00 = 2 * t3 - 3 * t2 + 1, h10 = t3 - 2 * t2 + t, h01 = -2 * t3 + 3 * t2, h11 = t3 - t2;
        double nk = -kd;
        col[n] = base + ce;     val[n] = nk * (te ? h00 : 1.0); n++;
        col[n] = base + N + ce; val[n] = nk * (te ? h * h10 : 0.0); n++;
        col[n] = base + c;      val[n] = nk * (te ? h01 : 0.0); n++;
        col[n] = base + N + c;  val[n] = nk * (te ? h * h11 : 0.0); n++;
    }
    return (int)n;
}

/* dF = G [Ws; Wm] (ne N x nx) and g_mean (ne x N); returns 0, or 1 if a row has more than
   MAX_ROW entries (nothing usable written then) */
int located_product(int64_t ne, int64_t N, int64_t nx, const double *trace, const double *kd, const double *t3s,
                    int64_t n_o, const int64_t *eo, const int64_t *jo, const double *a_al, const double *b_al,
                    const double *a_be, const double *th3, const signed char *inside, const double *Ws,
                    const double *Wm, double h, double *dF, double *g_mean, signed char *code, int64_t *L, int64_t *on_i,
                    int64_t *on_j, double *g_old, double *b_be)
{
    for (int64_t k = 0; k < n_o; k++)
        b_be[k] = inside[k] ? 2 * th3[k] / 6 : 0.0;
    int64_t nr = ne * N;
    for (int64_t e = 0; e < ne; e++) {
        int64_t last = -1;
        for (int64_t q = 0; q < 2 * N; q++) {
            const double *tr = trace + e * 6 * N;
            signed char c = tr[q] > 0.5 ? 2 : (tr[2 * N + q] > 0.5 ? 1 : 0);
            code[e * 2 * N + q] = c;
            if (c > 0)
                last = q;
            if (q >= N)
                L[e * N + q - N] = last;
        }
    }
    for (int64_t r = 0; r < nr; r++) {
        int64_t e = r / N, j = r % N;
        on_i[r] = -1; on_j[r] = -1;
        g_mean[r] = (code[e * 2 * N + N + j] != 2 && L[r] < 0) ? -kd[e] : 0.0;
    }
    for (int64_t k = 0; k < n_o; k++) {
        on_i[eo[k] * N + (jo[k] - 1 + N) % N] = k;
        on_j[eo[k] * N + jo[k]] = k;
    }
    if (n_o) {
        memcpy(g_old, g_mean, sizeof(double) * nr);
        for (int64_t r = 0; r < nr; r++) {
            int64_t e = r / N, j = r % N, ki = on_i[r], kj = on_j[r];
            double b1 = 0.0, b2 = 0.0;
            if (ki >= 0) b1 += a_al[ki] * g_old[r];
            if (kj >= 0) b2 += a_be[kj] * g_old[e * N + (j - 1 + N) % N];
            g_mean[r] = g_old[r] + (b1 + b2);
        }
    }
    int64_t col[MAX_ALL], ocol[5];
    double val[MAX_ALL], oval[5];
    for (int64_t r = 0; r < nr; r++) {
        int64_t e = r / N, j = r % N, ki = on_i[r], kj = on_j[r];
        double kde = kd[e];
        int n = own_entries(N, e, j, code, L, trace, kde, t3s, h, col, val);
        int n0 = n;
        if (ki >= 0)
            for (int a = 0; a < n0; a++) { col[n] = col[a]; val[n] = a_al[ki] * val[a]; n++; }
        if (kj >= 0) {
            int m = own_entries(N, e, (j - 1 + N) % N, code, L, trace, kde, t3s, h, ocol, oval);
            for (int a = 0; a < m; a++) { col[n] = ocol[a]; val[n] = a_be[kj] * oval[a]; n++; }
        }
        int64_t base = 2 * N * e;
        if (ki >= 0) {
            col[n] = base + jo[ki];               val[n] = kde * b_al[ki]; n++;
            col[n] = base + (jo[ki] - 1 + N) % N; val[n] = -kde * b_al[ki]; n++;
        }
        if (kj >= 0) {
            col[n] = base + jo[kj];               val[n] = kde * b_be[kj]; n++;
            col[n] = base + (jo[kj] - 1 + N) % N; val[n] = -kde * b_be[kj]; n++;
        }
        if (n > MAX_ROW)
            return 1;
        /* stable insertion sort by column */
        for (int a = 1; a < n; a++) {
            int64_t c = col[a]; double v = val[a]; int b = a - 1;
            while (b >= 0 && col[b] > c) { col[b + 1] = col[b]; val[b + 1] = val[b]; b--; }
            col[b + 1] = c; val[b + 1] = v;
        }
        double *y = dF + r * nx;
        for (int64_t q = 0; q < nx; q++)
            y[q] = 0.0;
        int a = 0;
        while (a < n) {
            int64_t c = col[a]; double v = val[a]; a++;
            while (a < n && col[a] == c) { v += val[a]; a++; }
            int64_t cc = c - base;
            const double *x = cc < N ? Ws + (e * N + cc) * nx : Wm + (e * N + cc - N) * nx;
            for (int64_t q = 0; q < nx; q++)
                y[q] += v * x[q];
        }
    }
    return 0;
}
"""

_lib: dict = {}
_buffers: dict = {}


_MARCH_SOURCE = r"""
/* jenkins_located_march_loop(N) of wm_casadi.jenkins as one C loop: the operations of CasADi's
   generated code of its jl_interval and jl_step, in the same order (see located_march) */
#include <math.h>
typedef double casadi_real;
typedef long long int casadi_int;
#define N @N@
#define H @H@

/* CasADi's if_else(c, x, y) as its generated code evaluates it: (c ? x : 0) + (!c ? y : 0) */
static double sel(int c, double x, double y) { return (c ? x : 0) + (!c ? y : 0); }

/* the reversal point of interval s0 -> s1 (slopes m0, m1 per radian): jl_interval */
static void interval(double s0, double s1, double m0, double m1, double *E, double *T, double *TS)
{
    double M0 = H * m0, M1 = H * m1;
    int turn = M0 * M1 < 0.;
    double M0s = sel(turn, M0, 1.), M1s = sel(turn, M1, -1.);
    double b = ((-6. * s0) - 4. * M0s) + 6. * s1;
    b = b - 2. * M1s;
    double sgn = sel(0. <= b, 1., -1.);
    double a = (((6. * s0) + 3. * M0s) - 6. * s1) + 3. * M1s;
    double disc = sqrt(fmax(b * b - (4. * a) * M0s, 0.));
    double q = -0.5 * (b + sgn * disc);
    q = sel(1e-30 < fabs(q), q, 1e-30);
    double t1 = M0s / q;
    int in1 = (0. <= t1) && (t1 <= 1.);
    double as = sel(1e-30 < fabs(a), a, 1e-30);
    double t = (in1 ? t1 : 0) + (!in1 ? q / as : 0);
    t = fmin(fmax(t, 0.), 1.);
    double v = ((2. * (t * (t * t)) - 3. * (t * t)) + 1.) * s0;
    v = v + (((t * (t * t)) - 2. * (t * t)) + t) * M0s;
    v = v + ((-2. * (t * (t * t))) + 3. * (t * t)) * s1;
    v = v + ((t * (t * t)) - (t * t)) * M1s;
    *E = sel(turn, v, s0);
    *T = turn;
    *TS = turn ? t : 0;
}

int jenkins_located_march(const casadi_real **arg, casadi_real **res, casadi_int *iw, casadi_real *w, int mem)
{
    static const double zero[N];
    const double *s = arg[0] ? arg[0] : zero, *m = arg[1] ? arg[1] : zero;
    double kd = arg[2] ? arg[2][0] : 0, mu = arg[3] ? arg[3][0] : 0;
    /* in CasADi's work vector (jenkins_located_march_work), not on the stack: N reaches 4096 and more */
    double *E = w, *T = E + N, *TS = T + N, *F = TS + N, *OUT = F + 2 * N - 1, *INN = OUT + 2 * N - 1,
           *CI = INN + 2 * N - 1, *CJ = CI + 2 * N - 1;
    for (int j = 0; j < N; j++) {
        int i = (j + N - 1) % N;
        interval(s[i], s[j], m[i], m[j], E + j, T + j, TS + j);
    }
    double sum = 0.;
    for (int k = 0; k < N; k++) sum += s[k];
    double start = kd * (s[0] - sum / N);
    double f = fmin(fmax(start, -mu), mu);
    /* a settling sweep over the intervals 1..N-1, then the kept sweep 0..N-1 (jl_step each) */
    for (int k = 0; k < 2 * N - 1; k++) {
        int j = k < N - 1 ? k + 1 : k - (N - 1);
        double s0 = s[(j + N - 1) % N], s1 = s[j], e = E[j];
        double z1 = f + kd * (e - s0);
        double z2 = fmin(fmax(z1, -mu), mu) + kd * (s1 - e);
        OUT[k] = mu < fabs(z2);
        INN[k] = mu < fabs(z1);
        double dk = kd * (s1 - s0);
        double pre = f + dk;
        int onset = !T[j] && (mu < fabs(pre));
        double lim = sel(0. <= pre, 1., -1.) * mu;
        double theta = fmin(fmax((lim - f) / sel(1e-30 < fabs(dk), dk, 1e-30), 0.), 1.);
        double d = (1. - theta) * (lim - f);
        double cen = (1. + theta) / 3.;
        CI[k] = onset ? (0.5 * d) * (1. - cen) : 0;
        CJ[k] = onset ? (0.5 * d) * cen : 0;
        f = fmin(fmax(z2, -mu), mu);
        F[k] = f;
    }
    for (int j = 0; j < N; j++) {
        double kept = F[N - 1 + j];
        if (res[0]) res[0][j] = kept;
        if (res[1]) res[1][j] = kept + (CJ[N - 1 + j] + CI[j < N - 1 ? N + j : N - 1]);
    }
    if (res[2]) {
        double *tr = res[2];
        tr[0] = mu < fabs(start);
        for (int k = 0; k < 2 * N - 1; k++) { tr[1 + k] = OUT[k]; tr[2 * N + k] = INN[k]; }
        for (int j = 0; j < N; j++) { tr[4 * N - 1 + j] = T[j]; tr[5 * N - 1 + j] = TS[j]; }
    }
    return 0;
}

static const casadi_int sp_n[3] = {N, 1, 1}, sp_1[3] = {1, 1, 1};
static casadi_int sp_trace[2 + 2 + 6 * N - 1];

int jenkins_located_march_checkout(void) { return 0; }
void jenkins_located_march_release(int mem) {}
void jenkins_located_march_incref(void) {}
void jenkins_located_march_decref(void) {}
casadi_int jenkins_located_march_n_in(void) { return 4; }
casadi_int jenkins_located_march_n_out(void) { return 3; }
casadi_real jenkins_located_march_default_in(casadi_int i) { return 0; }
const char *jenkins_located_march_name_in(casadi_int i)
{
    static const char *names[] = {"s", "m", "kd", "muN"};
    return i >= 0 && i < 4 ? names[i] : 0;
}
const char *jenkins_located_march_name_out(casadi_int i)
{
    static const char *names[] = {"f", "f_eff", "trace"};
    return i >= 0 && i < 3 ? names[i] : 0;
}
const casadi_int *jenkins_located_march_sparsity_in(casadi_int i) { return i < 2 ? sp_n : (i < 4 ? sp_1 : 0); }
const casadi_int *jenkins_located_march_sparsity_out(casadi_int i)
{
    if (i < 2) return sp_n;
    if (i > 2) return 0;
    /* trace: 6N rows, one column, every row but 2N (a structural zero) */
    sp_trace[0] = 6 * N; sp_trace[1] = 1; sp_trace[2] = 0; sp_trace[3] = 6 * N - 1;
    for (casadi_int r = 0, k = 4; r < 6 * N; r++) if (r != 2 * N) sp_trace[k++] = r;
    return sp_trace;
}
int jenkins_located_march_work(casadi_int *sz_arg, casadi_int *sz_res, casadi_int *sz_iw, casadi_int *sz_w)
{
    if (sz_arg) *sz_arg = 4;
    if (sz_res) *sz_res = 3;
    if (sz_iw) *sz_iw = 0;
    if (sz_w) *sz_w = 3 * N + 5 * (2 * N - 1);
    return 0;
}
"""



def _functions(policy: str):
    if policy not in _lib:
        from .compiled import c_library

        lib = c_library("jenkins_located_product", _SOURCE, policy)
        fns = None
        if lib is not None:
            on, prod = lib.located_onsets, lib.located_product
            L, P, D = ctypes.c_int64, ctypes.c_void_p, ctypes.c_double
            on.restype, on.argtypes = L, [L, L] + [P] * 12
            prod.restype, prod.argtypes = ctypes.c_int, [L, L, L, P, P, P, L] + [P] * 9 + [D] + [P] * 8
            fns = on, prod
        _lib[policy] = fns
    return _lib[policy]


def _work(ne: int, N: int, nx: int):
    """Output and work arrays for one shape, reused from call to call, with their addresses."""
    key = (ne, N, nx)
    if key not in _buffers:
        n = ne * N
        arrs = {"eo": np.empty(n, np.int64), "jo": np.empty(n, np.int64), "th": np.empty(n),
                "inside": np.empty(n, np.int8), "a_al": np.empty(n), "b_al": np.empty(n), "a_be": np.empty(n),
                "dF": np.empty((n, nx)), "g_mean": np.empty((ne, N)), "code": np.empty(2 * n, np.int8),
                "L": np.empty(n, np.int64), "on_i": np.empty(n, np.int64), "on_j": np.empty(n, np.int64),
                "g_old": np.empty(n), "b_be": np.empty(n)}
        _buffers[key] = arrs, {k: v.ctypes.data for k, v in arrs.items()}
    return _buffers[key]


def located_product(s, f, trace, kd, muN, Ws, Wm, policy: str = "auto"):
    """``G @ [Ws; Wm]`` and ``g_mean`` for :func:`~wm_casadi.jenkins.jenkins_located_jacobian_matrix`'s
    ``G, g_mean``, computed in C; None if the C path is off (``policy = "never"``), unavailable, or
    a row is longer than :data:`MAX_ROW`.

    Parameters
    ----------
    s, f : np.ndarray, shape (ne, N)
        Elongation samples (m) and kept force samples (N) of each element.
    trace : np.ndarray, shape (ne, 6N)
        The located march's ``trace`` output.
    kd, muN : np.ndarray, shape (ne,)
        Series stiffness (N/m) and slip load (N) of each element.
    Ws, Wm : np.ndarray, shape (ne, N, nx)
        d s_j / d X and d m_j / d X of each element (rows of the [s; m] columns of G).
    policy : str
        ``hb.compile``.

    Returns
    -------
    (dF, g_mean) : (np.ndarray (ne N, nx), np.ndarray (ne, N)) or None
        Arrays reused by the next call of the same shape (in this process; not for concurrent
        calls from threads): use or copy them before it.
    """
    fns = _functions(policy)
    if fns is None:
        return None
    on, prod = fns
    s, f, trace = (np.ascontiguousarray(np.atleast_2d(v), dtype=float) for v in (s, f, trace))
    Ws, Wm = (np.ascontiguousarray(v, dtype=float) for v in (Ws, Wm))
    kd, muN = (np.ascontiguousarray(np.atleast_1d(v), dtype=float) for v in (kd, muN))
    ne, N = s.shape
    nx = Ws.shape[2]
    arrs, ad = _work(ne, N, nx)
    n_o = on(ne, N, s.ctypes.data, f.ctypes.data, trace.ctypes.data, kd.ctypes.data, muN.ctypes.data,
             ad["eo"], ad["jo"], ad["th"], ad["inside"], ad["a_al"], ad["b_al"], ad["a_be"])
    # the powers in numpy, as jenkins_located_jacobian_matrix takes them (its vectorised pow)
    t3 = np.ascontiguousarray(trace[:, 5 * N:6 * N] ** 3)
    th3 = np.ascontiguousarray(arrs["th"][:n_o] ** 3)
    if prod(ne, N, nx, trace.ctypes.data, kd.ctypes.data, t3.ctypes.data, n_o, ad["eo"], ad["jo"], ad["a_al"],
            ad["b_al"], ad["a_be"], th3.ctypes.data, ad["inside"], Ws.ctypes.data, Wm.ctypes.data, 2 * np.pi / N,
            ad["dF"], ad["g_mean"], ad["code"], ad["L"], ad["on_i"], ad["on_j"], ad["g_old"], ad["b_be"]):
        return None
    return arrs["dF"], arrs["g_mean"]


@lru_cache(maxsize=None)
def located_march(n_points: int, policy: str = "auto") -> ca.Function:
    """:func:`~wm_casadi.jenkins.jenkins_located_march_loop` ``(n_points)`` compiled: the hand-written C
    loop of this module where it builds and gives the loop's bits, else CasADi's generated code.

    The generated code of the loop form steps through a ``map`` and a ``mapaccum`` that pass each
    step's arguments through pointer arrays: ~64 ns a step (N = 512: 67 us a march, four of them in
    every residual of the 3D drum, 45 % of it at N = 128). Here each step is inlined: 19 us at
    N = 512, 4.4 us at N = 128, and the same bits (the same operations in the same order, CasADi's
    ``if_else`` as its generated code evaluates it, (c ? x : 0) + (!c ? y : 0); checked at load
    against the loop Function on inputs that stick, slip, turn and start slipping inside an interval,
    and in the tests on 4 500 random ones).
    """
    from .compiled import c_external, compiled
    from .jenkins import jenkins_located_march_loop

    f = jenkins_located_march_loop(int(n_points))
    ext = c_external(f, _MARCH_SOURCE.replace("@N@", str(int(n_points))).replace("@H@", repr(2 * np.pi / n_points)),
                     _march_trials(int(n_points)), policy)
    return ext if ext is not None else compiled(f, "never" if policy == "never" else "always")


def _march_trials(N: int) -> list:
    """Inputs (s, m, kd, muN) of one march: a sinusoid with noise and offsets, sticking throughout,
    slipping, and slip loads between (turns and onsets inside the intervals)."""
    rng = np.random.default_rng(0)
    tau = 2 * np.pi * np.arange(N) / N
    out = []
    for mu in (1e-3, 0.05, 0.3, 0.8, 1e3):
        ph = rng.uniform(0, 2 * np.pi)
        s = np.sin(tau + ph) + 0.05 * rng.normal(size=N) + 0.2
        m = np.cos(tau + ph) + 0.05 * rng.normal(size=N)
        out.append([ca.DM(s), ca.DM(m), ca.DM(rng.uniform(0.5, 2.0)), ca.DM(mu)])
    return out
