/* Projected Newton on a box, in C: the same algorithm as newton.py (its reference), with the
 * objective's f/∇f/∇²f and f-only functions taken as CasADi-generated function pointers, so a
 * whole solve runs without returning to Python.  Reentrant: all state is on the stack or in
 * the caller's work arrays.  n ≤ FF_MAXN decision variables.
 *
 * With a second f/∇f/∇²f function (`fghx`, may be NULL) the first is taken to be the
 * Gauss-Newton one: once the active set holds still between two iterations and the projected
 * gradient shrinks less than 1/SWITCH-fold, the loop switches to `fghx` (the exact Hessian)
 * for good.
 *
 * The Newton step on the free variables is newton.py's, −V diag(1/max(|λ|, floor)) Vᵀ g with
 * floor = 1e-10 max(1, max |λ|), which is −H⁻¹g wherever every λ > floor.  Where a Cholesky
 * factorisation of H − shift·I succeeds, shift = 1e-10 max(1, ‖H‖∞) ≥ floor, that holds, and
 * the step is solved by Cholesky (two factorisations: ≈ 40× cheaper than the Jacobi sweeps at
 * n = 18); otherwise (an indefinite or nearly singular H) by the eigen-decomposition.
 *
 * Status: 0 optimal, 1 deadline, 2 failed.  `reason` (0..6) says which stopping rule fired;
 * newton.py's messages list the same rules.
 */
#include <math.h>
#include <string.h>
#include <time.h>

#define FF_MAXN 32
#define FF_MAXARG 256
#define ARMIJO 1e-4
#define DECREMENT 1e-13
#define MAX_BACKTRACK 30
#define SWITCH 0.25

typedef long long ff_int;
typedef int (*ff_fn)(const double** arg, double** res, ff_int* iw, double* w, int mem);

typedef struct {
  ff_fn fgh, f;
  ff_int *iw_fgh, *iw_f;
  double *w_fgh, *w_f;
  const double* p;
  int n;
} ff_problem;

static double now_s(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

/* CasADi-generated code uses arg[n_in..sz_arg) and res[n_out..sz_res) as scratch for nested
 * calls: the arrays must be as long as the function's _work() says (checked by the caller). */
static int eval_fgh(const ff_problem* P, const double* z, double* f, double* g, double* H) {
  const double* arg[FF_MAXARG] = {z, P->p};
  double* res[FF_MAXARG] = {f, g, H};
  return P->fgh(arg, res, P->iw_fgh, P->w_fgh, 0);
}

static int eval_f(const ff_problem* P, const double* z, double* f) {
  const double* arg[FF_MAXARG] = {z, P->p};
  double* res[FF_MAXARG] = {f};
  return P->f(arg, res, P->iw_f, P->w_f, 0);
}

static double clip(double v, double lo, double hi) { return v < lo ? lo : (v > hi ? hi : v); }

/* the ε-active set (ε = min(1e-3, pg)): at a bound with the gradient pushing outward */
static void active_set(int n, const double* z, const double* g, const double* lo, const double* hi,
                       double pg, int* active) {
  double eps = pg < 1e-3 ? pg : 1e-3;
  int i;
  for (i = 0; i < n; ++i)
    active[i] = (z[i] <= lo[i] + eps && g[i] > 0) || (z[i] >= hi[i] - eps && g[i] < 0);
}

/* ‖z − P(z − g)‖∞: the optimality measure */
static double proj_grad(int n, const double* z, const double* g, const double* lo, const double* hi) {
  double pg = 0;
  int i;
  for (i = 0; i < n; ++i) {
    double v = fabs(z[i] - clip(z[i] - g[i], lo[i], hi[i]));
    if (v > pg) pg = v;
  }
  return pg;
}

/* Symmetric eigen-decomposition by cyclic Jacobi rotations: A (m×m, row-major, destroyed)
 * -> eigenvalues w, eigenvectors in the columns of V. */
static void jacobi_eig(int m, double* A, double* w, double* V) {
  int i, j, k, sweep;
  for (i = 0; i < m; ++i)
    for (j = 0; j < m; ++j) V[i * m + j] = (i == j);
  for (sweep = 0; sweep < 60; ++sweep) {
    double off = 0, scale = 0;
    for (i = 0; i < m; ++i)
      for (j = 0; j < m; ++j) {
        if (i != j) off += A[i * m + j] * A[i * m + j];
        scale += A[i * m + j] * A[i * m + j];
      }
    if (off <= 1e-30 * scale || off == 0) break;
    for (i = 0; i < m; ++i)
      for (j = i + 1; j < m; ++j) {
        double apq = A[i * m + j], app, aqq, theta, t, c, s;
        if (apq == 0) continue;
        app = A[i * m + i];
        aqq = A[j * m + j];
        theta = (aqq - app) / (2 * apq);
        t = (theta >= 0 ? 1.0 : -1.0) / (fabs(theta) + sqrt(theta * theta + 1));
        c = 1 / sqrt(t * t + 1);
        s = t * c;
        for (k = 0; k < m; ++k) { /* A <- Jᵀ A J */
          double akp = A[k * m + i], akq = A[k * m + j];
          A[k * m + i] = c * akp - s * akq;
          A[k * m + j] = s * akp + c * akq;
        }
        for (k = 0; k < m; ++k) {
          double apk = A[i * m + k], aqk = A[j * m + k];
          A[i * m + k] = c * apk - s * aqk;
          A[j * m + k] = s * apk + c * aqk;
        }
        for (k = 0; k < m; ++k) {
          double vkp = V[k * m + i], vkq = V[k * m + j];
          V[k * m + i] = c * vkp - s * vkq;
          V[k * m + j] = s * vkp + c * vkq;
        }
      }
  }
  for (i = 0; i < m; ++i) w[i] = A[i * m + i];
}

/* Cholesky factorisation in place: the lower triangle of A (m×m, row-major) becomes L with
 * A = L Lᵀ; returns 0 where A is not (numerically) positive definite. */
static int cholesky(int m, double* A) {
  int i, j, k;
  for (j = 0; j < m; ++j) {
    double s = A[j * m + j];
    for (k = 0; k < j; ++k) s -= A[j * m + k] * A[j * m + k];
    if (!(s > 0)) return 0;
    s = sqrt(s);
    A[j * m + j] = s;
    for (i = j + 1; i < m; ++i) {
      double t = A[i * m + j];
      for (k = 0; k < j; ++k) t -= A[i * m + k] * A[j * m + k];
      A[i * m + j] = t / s;
    }
  }
  return 1;
}

/* Solve L Lᵀ x = b (L from cholesky) in place of b. */
static void cholesky_solve(int m, const double* L, double* b) {
  int i, k;
  for (i = 0; i < m; ++i) {
    double t = b[i];
    for (k = 0; k < i; ++k) t -= L[i * m + k] * b[k];
    b[i] = t / L[i * m + i];
  }
  for (i = m - 1; i >= 0; --i) {
    double t = b[i];
    for (k = i + 1; k < m; ++k) t -= L[k * m + i] * b[k];
    b[i] = t / L[i * m + i];
  }
}

/* H⁻¹g on the free block A (m×m, row-major, destroyed) where every eigenvalue of A is
 * certainly above newton.py's floor (see the header): into c; returns 0 otherwise. */
static int definite_solve(int m, double* A, const double* gF, double* c) {
  double shift = 0, B[FF_MAXN * FF_MAXN];
  int i, j;
  for (i = 0; i < m; ++i) {
    double r = 0;
    for (j = 0; j < m; ++j) r += fabs(A[i * m + j]);
    if (r > shift) shift = r;
  }
  shift = 1e-10 * (shift > 1 ? shift : 1);
  memcpy(B, A, sizeof(double) * m * m);
  for (i = 0; i < m; ++i) B[i * m + i] -= shift;
  if (!cholesky(m, B) || !cholesky(m, A)) return 0;
  memcpy(c, gF, sizeof(double) * m);
  cholesky_solve(m, A, c);
  return 1;
}

static int all_finite(int n, const double* v) {
  int i;
  for (i = 0; i < n; ++i)
    if (!isfinite(v[i])) return 0;
  return 1;
}

int ff_newton(ff_fn fgh, ff_int* iw_fgh, double* w_fgh, ff_fn fval, ff_int* iw_f, double* w_f,
              ff_fn fghx, ff_int* iw_fghx, double* w_fghx,
              const double* p, int n, const double* lo, const double* hi, double* z, double tol,
              int max_iter, double budget_s, double* f_out, int* iter_out, int* reason) {
  ff_problem P = {fgh, fval, iw_fgh, iw_f, w_fgh, w_f, p, n};
  double t_end = budget_s >= 0 ? now_s() + budget_s : INFINITY;
  double pg_prev = INFINITY;
  int active_prev[FF_MAXN];
  double f, fn = 0, g[FF_MAXN], H[FF_MAXN * FF_MAXN], gn[FF_MAXN], Hn[FF_MAXN * FF_MAXN];
  double d[FF_MAXN], zn[FF_MAXN], A[FF_MAXN * FF_MAXN], V[FF_MAXN * FF_MAXN], w[FF_MAXN], c[FF_MAXN];
  double gF[FF_MAXN];
  int active[FF_MAXN], fr[FF_MAXN];
  int i, j, it, m;
  *iter_out = 0;
  *reason = 0;
  if (n > FF_MAXN) { *reason = 6; return 2; }
  for (i = 0; i < n; ++i) z[i] = clip(z[i], lo[i], hi[i]);
  if (eval_fgh(&P, z, &f, g, H) || !isfinite(f) || !all_finite(n, g)) { *f_out = f; *reason = 5; return 2; }
  for (it = 1; it <= max_iter; ++it) {
    double pg = proj_grad(n, z, g, lo, hi), slope, floor, wmax = 0, dec = 0, alpha = 1;
    int convex = 1, at_bound = 1, accepted = 0, have_new = 0, bt, same = 1;
    *f_out = f;
    *iter_out = it - 1;
    if (pg <= tol) { *reason = 0; return 0; }
    if (now_s() > t_end) { *reason = 0; return 1; }
    active_set(n, z, g, lo, hi, pg, active);
    /* Gauss-Newton too slow (never at the first iteration: pg_prev = ∞) with the active set
     * held still: the exact Hessian from here */
    if (fghx != NULL && pg > SWITCH * pg_prev)
      for (i = 0; i < n && same; ++i) same = active[i] == active_prev[i];
    else
      same = 0;
    if (same) {
      P.fgh = fghx;
      P.iw_fgh = iw_fghx;
      P.w_fgh = w_fghx;
      fghx = NULL;
      if (eval_fgh(&P, z, &f, g, H) || !isfinite(f) || !all_finite(n, g)) { *f_out = f; *reason = 5; return 2; }
      pg = proj_grad(n, z, g, lo, hi);
      *f_out = f;
      if (pg <= tol) { *reason = 0; return 0; }
      active_set(n, z, g, lo, hi, pg, active);
    }
    pg_prev = pg;
    if (fghx != NULL) memcpy(active_prev, active, sizeof(int) * n);
    m = 0;
    for (i = 0; i < n; ++i) {
      d[i] = -g[i];
      if (!active[i]) fr[m++] = i;
      else if (!(z[i] == lo[i] || z[i] == hi[i])) at_bound = 0;
    }
    if (m > 0) {
      for (i = 0; i < m; ++i)
        for (j = 0; j < m; ++j) A[i * m + j] = H[fr[i] * n + fr[j]];
      if (!all_finite(m * m, A)) { *iter_out = it; *reason = 5; return 2; }
      for (i = 0; i < m; ++i) gF[i] = g[fr[i]];
      if (definite_solve(m, A, gF, c)) { /* convex: d_F = −H_F⁻¹ g_F */
        for (i = 0; i < m; ++i) {
          d[fr[i]] = -c[i];
          dec += 0.5 * gF[i] * c[i];
        }
      } else {
        for (i = 0; i < m; ++i)
          for (j = 0; j < m; ++j) A[i * m + j] = H[fr[i] * n + fr[j]];
        jacobi_eig(m, A, w, V);
        for (i = 0; i < m; ++i) if (fabs(w[i]) > wmax) wmax = fabs(w[i]);
        floor = 1e-10 * (wmax > 1 ? wmax : 1);
        for (i = 0; i < m; ++i) {
          if (!(w[i] > floor)) convex = 0;
          w[i] = fabs(w[i]) > floor ? fabs(w[i]) : floor;
        }
        for (j = 0; j < m; ++j) { /* c = Vᵀ g_F / |λ| */
          double s = 0;
          for (i = 0; i < m; ++i) s += V[i * m + j] * gF[i];
          c[j] = s / w[j];
        }
        for (i = 0; i < m; ++i) {
          double s = 0;
          for (j = 0; j < m; ++j) s += V[i * m + j] * c[j];
          d[fr[i]] = -s;
          dec += -0.5 * g[fr[i]] * d[fr[i]];
        }
      }
      if (convex && at_bound && dec <= DECREMENT * fabs(f) + 1e-24) { *reason = 1; return 0; }
    }
    for (bt = 0; bt < MAX_BACKTRACK; ++bt) {
      slope = 0;
      for (i = 0; i < n; ++i) {
        zn[i] = clip(z[i] + alpha * d[i], lo[i], hi[i]);
        slope += g[i] * (zn[i] - z[i]);
      }
      if (bt == 0) {
        have_new = eval_fgh(&P, zn, &fn, gn, Hn) == 0;
        if (!have_new) fn = NAN;
      } else {
        have_new = 0;
        if (eval_f(&P, zn, &fn)) fn = NAN;
      }
      if (isfinite(fn) && fn <= f + ARMIJO * slope) { accepted = 1; break; }
      if (now_s() > t_end) { *iter_out = it; *reason = 0; return 1; }
      alpha *= 0.5;
    }
    if (!accepted) {
      *iter_out = it;
      if (pg <= 1e3 * tol || fabs(slope) <= 1e-15 * (fabs(f) > 1 ? fabs(f) : 1)) { *reason = 2; return 0; }
      *reason = 4;
      return 2;
    }
    {
      double dz = 0, zmax = 0;
      for (i = 0; i < n; ++i) {
        if (fabs(zn[i] - z[i]) > dz) dz = fabs(zn[i] - z[i]);
        if (fabs(z[i]) > zmax) zmax = fabs(z[i]);
      }
      if (f - fn <= 4e-16 * fabs(f) && dz <= 1e-12 * (1 + zmax)) {
        memcpy(z, zn, sizeof(double) * n);
        *f_out = fn < f ? fn : f;
        *iter_out = it;
        *reason = 3;
        return 0;
      }
    }
    memcpy(z, zn, sizeof(double) * n);
    if (have_new) {
      f = fn;
      memcpy(g, gn, sizeof(double) * n);
      memcpy(H, Hn, sizeof(double) * n * n);
    } else if (eval_fgh(&P, z, &f, g, H)) {
      f = NAN;
    }
    *f_out = f;
    if (!isfinite(f) || !all_finite(n, g)) { *iter_out = it; *reason = 5; return 2; }
  }
  *iter_out = max_iter;
  *f_out = f;
  if (proj_grad(n, z, g, lo, hi) <= tol) { *reason = 0; return 0; }
  *reason = 6;
  return 2;
}
