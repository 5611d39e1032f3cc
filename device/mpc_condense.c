/* The MPC's condensing: the Gauss-Newton Hessian and gradient of the model's residuals in the RTI step's
 * scaled inputs, accumulated stage by stage in small dense loops.
 *
 * device/mpc_codegen.py builds the same thing in CasADi (least_squares_functions: the per-stage
 * sensitivities S_{k+1} = A_k S_k + B_k, condensed into J_m, then J_m^T J_m). There, every product is a
 * sparse CasADi operation with its own sparsity pattern and work vector: 128 KiB of patterns and 200 KiB
 * of work, fetched from memory at every solve because the solver sleeps 50 ms between two. Here the same
 * arithmetic runs on a few KiB of stack: S (nx x nu), one stage's J_k, H's upper triangle.
 * check_compiled (device/mpc_codegen.py) compares the result with CasADi's at every start.
 *
 * CasADi's external-function interface (casadi.external, and the generated RTI step calls it by name):
 *   pin_mpc_condense(x0[nx], us[nu], P[np]) -> (r_m[N ne + 2], H_m[nu x nu], g_m[nu])
 * us are the inputs scaled by their bounds (v, w interleaved), r_m the model's residuals (each stage's,
 * then the terminal one), H_m = J_m^T J_m and g_m = J_m^T r_m with J_m = d r_m / d us.
 *
 * The per-stage derivatives come from two generated functions, compiled into the same library:
 *   pin_mpc_stage_jac(x, u, P) -> (x1[nx], e[ne], head[2], D[(nx+ne+2) x (nx+2)])
 *   pin_mpc_terminal_jac(xN, headN, P) -> (t[2], T[2 x (nx+2)])
 * D is the dense Jacobian of (x1, e, head) in (x, u), T that of t in (xN, headN), both column-major.
 *
 * Compile-time sizes (-D, from device/mpc_codegen.py): PIN_NX, PIN_NE, PIN_N, PIN_NP, PIN_V_MAX,
 * PIN_W_MAX, and the generated functions' work sizes PIN_KS_ARG, PIN_KS_RES, PIN_KS_IW, PIN_KS_W
 * (the larger of the two functions').
 */
#include <stddef.h>
#include <string.h>

#if !defined(PIN_NX) || !defined(PIN_NE) || !defined(PIN_N) || !defined(PIN_NP) || !defined(PIN_V_MAX) || \
    !defined(PIN_W_MAX) || !defined(PIN_KS_ARG) || !defined(PIN_KS_RES) || !defined(PIN_KS_IW) || !defined(PIN_KS_W)
#error "device/mpc_condense.c is compiled by device/mpc_codegen.py, which defines its sizes"
#endif

typedef long long int casadi_int;

#define NX PIN_NX
#define NE PIN_NE
#define NU (2 * PIN_N)
#define NR (NX + NE + 2) /* rows of a stage's Jacobian D */
#define NM (PIN_N * NE + 2) /* model residuals */

int pin_mpc_stage_jac(const double** arg, double** res, casadi_int* iw, double* w, int mem);
int pin_mpc_terminal_jac(const double** arg, double** res, casadi_int* iw, double* w, int mem);

/* CasADi's compressed-column sparsity: rows, columns, column offsets, row indices (dense here) */
static casadi_int s_x0[2 + 1 + 1 + NX], s_us[2 + 1 + 1 + NU], s_p[2 + 1 + 1 + PIN_NP];
static casadi_int s_rm[2 + 1 + 1 + NM], s_g[2 + 1 + 1 + NU], s_h[2 + NU + 1 + NU * NU];
static int sparsity_ready = 0;

static void dense_sparsity(casadi_int* s, casadi_int rows, casadi_int cols) {
  casadi_int c, r;
  s[0] = rows;
  s[1] = cols;
  for (c = 0; c <= cols; ++c) s[2 + c] = c * rows;
  for (c = 0; c < cols; ++c)
    for (r = 0; r < rows; ++r) s[2 + cols + 1 + c * rows + r] = r;
}

static void init_sparsity(void) {
  if (sparsity_ready) return;
  dense_sparsity(s_x0, NX, 1);
  dense_sparsity(s_us, NU, 1);
  dense_sparsity(s_p, PIN_NP, 1);
  dense_sparsity(s_rm, NM, 1);
  dense_sparsity(s_h, NU, NU);
  dense_sparsity(s_g, NU, 1);
  sparsity_ready = 1;
}

casadi_int pin_mpc_condense_n_in(void) { return 3; }
casadi_int pin_mpc_condense_n_out(void) { return 3; }

const casadi_int* pin_mpc_condense_sparsity_in(casadi_int i) {
  init_sparsity();
  switch (i) {
    case 0: return s_x0;
    case 1: return s_us;
    case 2: return s_p;
    default: return NULL;
  }
}

const casadi_int* pin_mpc_condense_sparsity_out(casadi_int i) {
  init_sparsity();
  switch (i) {
    case 0: return s_rm;
    case 1: return s_h;
    case 2: return s_g;
    default: return NULL;
  }
}

int pin_mpc_condense_work(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw, casadi_int* sz_w) {
  /* everything it needs is on its own stack */
  if (sz_arg) *sz_arg = 3;
  if (sz_res) *sz_res = 3;
  if (sz_iw) *sz_iw = 0;
  if (sz_w) *sz_w = 0;
  return 0;
}

/* J (rows x cols, column-major with leading dimension ld) scaled by columns, accumulated into H's upper
 * triangle (column-major NU x NU) and, with the residuals r, into g */
static void accumulate(const double* j, int rows, int ld, int cols, const double* r, double* h, double* g) {
  int c, d, i;
  for (c = 0; c < cols; ++c) {
    const double* jc = j + c * ld;
    double gc = 0.0;
    for (i = 0; i < rows; ++i) gc += jc[i] * r[i];
    g[c] += gc;
    for (d = c; d < cols; ++d) {
      const double* jd = j + d * ld;
      double hcd = 0.0;
      for (i = 0; i < rows; ++i) hcd += jc[i] * jd[i];
      h[d * NU + c] += hcd;
    }
  }
}

/* the inputs' bounds, v and w: a physical input is its scaled one times these */
static const double scale[2] = {PIN_V_MAX, PIN_W_MAX};

/* out (rows x columns 0 .. cols-1, column-major) = D[row0 .., 0 .. NX-1] S[:, 0 .. cols-1]: a block of rows of
 * a stage's Jacobian in x, times the sensitivities; column c times scale[c & 1] if scaled */
static void rows_times_s(const double* d, int row0, int rows, const double* s, int cols, double* out, int scaled) {
  int c, i, j;
  for (c = 0; c < cols; ++c) {
    const double* sc = s + c * NX;
    for (i = 0; i < rows; ++i) {
      double v = 0.0;
      for (j = 0; j < NX; ++j) v += d[j * NR + row0 + i] * sc[j];
      out[c * rows + i] = scaled ? v * scale[c & 1] : v;
    }
  }
}

/* out's columns 2k, 2k+1 (column-major, rows high) = D[row0 .., NX .. NX+1]: the same rows in stage k's
 * inputs; times scale if scaled */
static void rows_of_inputs(const double* d, int row0, int rows, int k, double* out, int scaled) {
  int c, i;
  for (c = 0; c < 2; ++c)
    for (i = 0; i < rows; ++i) {
      double v = d[(NX + c) * NR + row0 + i];
      out[(2 * k + c) * rows + i] = scaled ? v * scale[c] : v;
    }
}

/* CasADi passes a null pointer for an input that is all zeros */
#define PIN_ZEROS (NX > NU ? (NX > PIN_NP ? NX : PIN_NP) : (NU > PIN_NP ? NU : PIN_NP))
static const double zeros[PIN_ZEROS];

int pin_mpc_condense(const double** arg, double** res, casadi_int* iw, double* w, int mem) {
  const double* x0 = arg[0] ? arg[0] : zeros;
  const double* us = arg[1] ? arg[1] : zeros;
  const double* p = arg[2] ? arg[2] : zeros;
  double s[2][NX * NU];  /* S_k = d x_k / d(physical U), columns 0 .. 2k-1 (the rest is never read) */
  double jk[NE * NU];    /* stage k's rows of J_m, scaled by columns */
  double jt[2 * NU];     /* the terminal rows */
  double hj[2 * NU];     /* d head_{N-1} / d(physical U) */
  double h[NU * NU];
  double g[NU];
  double rm[NM];
  double x[2][NX], uk[2], head[2], d[NR * (NX + 2)], t[2], tj[2 * (NX + 2)];
  const double* sarg[PIN_KS_ARG];
  double* sres[PIN_KS_RES];
  casadi_int siw[PIN_KS_IW > 0 ? PIN_KS_IW : 1];
  double sw[PIN_KS_W > 0 ? PIN_KS_W : 1];
  int k, c, i, j, cur = 0;
  (void)iw;
  (void)w;
  (void)mem;

  memset(h, 0, sizeof h);
  memset(g, 0, sizeof g);
  memcpy(x[cur], x0, sizeof x[cur]);
  for (k = 0; k < PIN_N; ++k) {
    double* e = rm + k * NE; /* the stage's residuals, in place */
    uk[0] = us[2 * k] * scale[0];
    uk[1] = us[2 * k + 1] * scale[1];
    sarg[0] = x[cur];
    sarg[1] = uk;
    sarg[2] = p;
    sres[0] = x[1 - cur];
    sres[1] = e;
    sres[2] = head;
    sres[3] = d;
    if (pin_mpc_stage_jac(sarg, sres, siw, sw, 0)) return 1;
    /* J_k = (Ex S_k + Eu at block k) diag(scale), then its products */
    rows_times_s(d, NX, NE, s[cur], 2 * k, jk, 1);
    rows_of_inputs(d, NX, NE, k, jk, 1);
    accumulate(jk, NE, NE, 2 * k + 2, e, h, g);
    if (k == PIN_N - 1) { /* the heading's sensitivity, for the terminal residual: Hx S_k + Hu at block k */
      rows_times_s(d, NX + NE, 2, s[cur], 2 * k, hj, 0);
      rows_of_inputs(d, NX + NE, 2, k, hj, 0);
    }
    /* S_{k+1} = A S_k + B at block k */
    rows_times_s(d, 0, NX, s[cur], 2 * k, s[1 - cur], 0);
    rows_of_inputs(d, 0, NX, k, s[1 - cur], 0);
    cur = 1 - cur;
  }
  /* the terminal residual: t(x_N, head_{N-1}); its rows T [tx | th] */
  sarg[0] = x[cur];
  sarg[1] = head;
  sarg[2] = p;
  sres[0] = t;
  sres[1] = tj;
  if (pin_mpc_terminal_jac(sarg, sres, siw, sw, 0)) return 1;
  rm[PIN_N * NE] = t[0];
  rm[PIN_N * NE + 1] = t[1];
  for (c = 0; c < NU; ++c)
    for (i = 0; i < 2; ++i) {
      double v = tj[NX * 2 + i] * hj[c * 2] + tj[(NX + 1) * 2 + i] * hj[c * 2 + 1];
      for (j = 0; j < NX; ++j) v += tj[j * 2 + i] * s[cur][c * NX + j];
      jt[c * 2 + i] = v * scale[c & 1];
    }
  accumulate(jt, 2, 2, NU, t, h, g);
  /* the lower triangle from the upper */
  for (c = 0; c < NU; ++c)
    for (j = c + 1; j < NU; ++j) h[c * NU + j] = h[j * NU + c];
  if (res[0]) memcpy(res[0], rm, sizeof rm);
  if (res[1]) memcpy(res[1], h, sizeof h);
  if (res[2]) memcpy(res[2], g, sizeof g);
  return 0;
}
