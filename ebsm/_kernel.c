/*
 * ebsm._kernel: the compiled twin of ebsm/polytope.py (the exact projection onto
 * {A v <= b} and {A v <= b, |v| <= R} in 3-D) and of ebsm/beams.py (the per-beam part of a
 * boundary build). Every floating-point operation is written in
 * the same order as there, ties go to the first row and every branch is the same, so the two
 * give identical results; build with -ffp-contract=off (no fused multiply-adds), as setup.py
 * does. A and b come through the buffer protocol (C-contiguous float64, no numpy headers).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

#define MAX_STEPS 400
#define ROOT_STEPS 80
#define FAR 1e3
#define UNBOUNDED ((Py_ssize_t)1 << 62)

enum { EMPTY = 0, SOLVED = 1, OVER_BUDGET = 2 };

/* row visits spent against a budget: every pass over the rows is paid before it runs */
typedef struct {
    Py_ssize_t budget;
    Py_ssize_t visits;
} Work;

static int afford(Work *w, Py_ssize_t rows) {
    if (w->visits + rows > w->budget) return 0;
    w->visits += rows;
    return 1;
}

typedef struct {
    const double *a; /* rows, m x 3 */
    const double *b;
    Py_ssize_t m;
} Rows;

static double dot3(const double *a, const double *b) {
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
}

/* (N N')^-1 rhs for q <= 3 normals; 0 when dependent */
static int gram_apply(double normals[][3], int q, const double *rhs, double *out) {
    if (q == 1) {
        double g = dot3(normals[0], normals[0]);
        if (!(g > 0.0)) return 0;
        out[0] = rhs[0] / g;
        return 1;
    }
    double g[3][3];
    for (int i = 0; i < q; i++)
        for (int j = 0; j < q; j++) g[i][j] = dot3(normals[i], normals[j]);
    if (q == 2) {
        double det = g[0][0] * g[1][1] - g[0][1] * g[1][0];
        if (fabs(det) < 1e-300) return 0;
        out[0] = (rhs[0] * g[1][1] - g[0][1] * rhs[1]) / det;
        out[1] = (g[0][0] * rhs[1] - g[1][0] * rhs[0]) / det;
        return 1;
    }
    double c00 = g[1][1] * g[2][2] - g[1][2] * g[2][1];
    double c01 = g[1][2] * g[2][0] - g[1][0] * g[2][2];
    double c02 = g[1][0] * g[2][1] - g[1][1] * g[2][0];
    double det = g[0][0] * c00 + g[0][1] * c01 + g[0][2] * c02;
    if (fabs(det) < 1e-300) return 0;
    double inv[3][3] = {
        {c00, g[0][2] * g[2][1] - g[0][1] * g[2][2], g[0][1] * g[1][2] - g[0][2] * g[1][1]},
        {c01, g[0][0] * g[2][2] - g[0][2] * g[2][0], g[0][2] * g[1][0] - g[0][0] * g[1][2]},
        {c02, g[0][1] * g[2][0] - g[0][0] * g[2][1], g[0][0] * g[1][1] - g[0][1] * g[1][0]},
    };
    for (int i = 0; i < 3; i++)
        out[i] = (inv[i][0] * rhs[0] + inv[i][1] * rhs[1] + inv[i][2] * rhs[2]) / det;
    return 1;
}

/* w - sum_j coef_j normals_j, summed in row order from 0.0 */
static void combine(const double *w, const double *coef, double normals[][3], int q,
                    double *out) {
    for (int k = 0; k < 3; k++) {
        double s = 0.0;
        for (int j = 0; j < q; j++) s = s + coef[j] * normals[j][k];
        out[k] = w[k] - s;
    }
}

/* the most violated row (the first of equals; the first NaN as numpy's argmax) */
static Py_ssize_t worst(const Rows *r, const double *v, double *viol_out) {
    const double *a = r->a;
    double best = a[0] * v[0] + a[1] * v[1] + a[2] * v[2] - r->b[0];
    Py_ssize_t p = 0;
    if (isnan(best)) {
        *viol_out = best;
        return 0;
    }
    for (Py_ssize_t i = 1; i < r->m; i++) {
        const double *ai = a + 3 * i;
        double x = ai[0] * v[0] + ai[1] * v[1] + ai[2] * v[2] - r->b[i];
        if (isnan(x)) {
            *viol_out = x;
            return i;
        }
        if (x > best) {
            best = x;
            p = i;
        }
    }
    *viol_out = best;
    return p;
}

static void row(const Rows *r, Py_ssize_t i, double *out) {
    out[0] = r->a[3 * i];
    out[1] = r->a[3 * i + 1];
    out[2] = r->a[3 * i + 2];
}

/* the projection if rows is the active set, else 0 */
static int verify(const double *x, const Rows *r, const Py_ssize_t *rows, int q, double tol,
                  double *v) {
    if (q == 0 || q > 3) return 0;
    for (int j = 0; j < q; j++)
        if (rows[j] < 0 || rows[j] >= r->m) return 0;
    double normals[3][3], rhs[3], u[3];
    for (int j = 0; j < q; j++) {
        row(r, rows[j], normals[j]);
        rhs[j] = dot3(normals[j], x) - r->b[rows[j]];
    }
    if (!gram_apply(normals, q, rhs, u)) return 0;
    double mn = u[0];
    for (int j = 1; j < q; j++)
        if (u[j] < mn) mn = u[j];
    if (mn < -1e-12) return 0;
    combine(x, u, normals, q, v);
    double viol;
    worst(r, v, &viol);
    return viol <= tol;
}

typedef struct {
    double v[3];
    Py_ssize_t act[3];
    int q;
    int ok; /* EMPTY, SOLVED or OVER_BUDGET */
} Proj;

static void polytope(const double *x, const Rows *r, double tol, const Py_ssize_t *hint,
                     int nhint, Work *work, Proj *out) {
    double w[3] = {x[0], x[1], x[2]};
    out->q = 0;
    if (r->m == 0) {
        memcpy(out->v, w, sizeof w);
        out->ok = SOLVED;
        return;
    }
    if (nhint > 0) {
        double warm[3];
        if (!afford(work, r->m)) {
            memcpy(out->v, w, sizeof w);
            out->ok = OVER_BUDGET;
            return;
        }
        if (verify(w, r, hint, nhint, tol, warm)) {
            memcpy(out->v, warm, sizeof warm);
            for (int j = 0; j < nhint; j++) out->act[j] = hint[j];
            out->q = nhint;
            out->ok = SOLVED;
            return;
        }
    }
    Py_ssize_t act[4];
    double normals[4][3], u[4];
    int q = 0;
    int outcome = EMPTY;
    for (int step = 0; step < MAX_STEPS; step++) {
        double viol;
        if (!afford(work, r->m)) {
            outcome = OVER_BUDGET;
            goto stop;
        }
        Py_ssize_t p = worst(r, w, &viol);
        if (viol <= tol) {
            memcpy(out->v, w, sizeof w);
            for (int j = 0; j < q; j++) out->act[j] = act[j];
            out->q = q;
            out->ok = SOLVED;
            return;
        }
        double a[3];
        row(r, p, a);
        double bp = r->b[p];
        double u_p = 0.0;
        for (;;) {
            double rr[3], z[3];
            int nr = q;
            if (q > 0) {
                double rhs[3];
                for (int j = 0; j < q; j++) rhs[j] = dot3(normals[j], a);
                if (!gram_apply(normals, q, rhs, rr)) goto stop;
                if (q == 3) {
                    z[0] = z[1] = z[2] = 0.0;
                } else {
                    combine(a, rr, normals, q, z);
                }
            } else {
                z[0] = a[0];
                z[1] = a[1];
                z[2] = a[2];
            }
            double zz = dot3(z, z);
            double t_full = zz > 1e-18 ? (dot3(a, w) - bp) / zz : INFINITY;
            double t_drop = INFINITY;
            int j_drop = -1;
            for (int j = 0; j < nr; j++) {
                if (rr[j] > 1e-15 && u[j] / rr[j] < t_drop) {
                    t_drop = u[j] / rr[j];
                    j_drop = j;
                }
            }
            if (isinf(t_full) && isinf(t_drop)) goto stop;
            if (t_full <= t_drop) {
                for (int k = 0; k < 3; k++) w[k] = w[k] - t_full * z[k];
                for (int j = 0; j < nr; j++) u[j] = u[j] - t_full * rr[j];
                u[q] = u_p + t_full;
                act[q] = p;
                memcpy(normals[q], a, sizeof a);
                q++;
                break;
            }
            if (zz > 1e-18)
                for (int k = 0; k < 3; k++) w[k] = w[k] - t_drop * z[k];
            for (int j = 0; j < nr; j++) u[j] = u[j] - t_drop * rr[j];
            u_p = u_p + t_drop;
            for (int j = j_drop; j < q - 1; j++) {
                u[j] = u[j + 1];
                act[j] = act[j + 1];
                memcpy(normals[j], normals[j + 1], sizeof normals[j]);
            }
            q--;
        }
        if (q > 3) goto stop; /* four active rows in 3-D: cannot be (rounding) */
    }
stop:
    memcpy(out->v, w, sizeof w);
    if (q > 3) q = 3;
    for (int j = 0; j < q; j++) out->act[j] = act[j];
    out->q = q;
    out->ok = outcome;
}

static int affine_root(const double *x, const Rows *r, const Py_ssize_t *act, int q, double R,
                       double lo, double hi, double *s_out) {
    double w[3], c[3];
    if (q > 0) {
        double normals[3][3], rx[3], rb[3], gx[3], gb[3], zero[3] = {0.0, 0.0, 0.0};
        for (int j = 0; j < q; j++) {
            row(r, act[j], normals[j]);
            rx[j] = dot3(normals[j], x);
            rb[j] = r->b[act[j]];
        }
        if (!gram_apply(normals, q, rx, gx)) return 0;
        if (!gram_apply(normals, q, rb, gb)) return 0;
        combine(x, gx, normals, q, w);
        combine(zero, gb, normals, q, c);
        c[0] = -c[0];
        c[1] = -c[1];
        c[2] = -c[2];
    } else {
        w[0] = x[0];
        w[1] = x[1];
        w[2] = x[2];
        c[0] = c[1] = c[2] = 0.0;
    }
    double qa = dot3(w, w);
    double qb = 2.0 * dot3(w, c);
    double qc = dot3(c, c) - R * R;
    if (qa <= 1e-300) return 0;
    double disc = qb * qb - 4.0 * qa * qc;
    if (disc < 0.0) return 0;
    double s = (-qb + sqrt(disc)) / (2.0 * qa);
    if (lo - 1e-12 <= s && s <= hi + 1e-12) {
        *s_out = s;
        return 1;
    }
    return 0;
}

static void into_ball(double *v, double R) {
    double n = sqrt(dot3(v, v));
    if (n > R) {
        double k = R / n;
        v[0] = v[0] * k;
        v[1] = v[1] * k;
        v[2] = v[2] * k;
    }
}

static void polytope_ball(const double *x, const Rows *r, double R, const Py_ssize_t *hint,
                          int nhint, Work *work, Proj *out) {
    double tol = 1e-12 * fmax(1.0, R);
    double big = fmax(fmax(fabs(x[0]), fabs(x[1])), fabs(x[2])) / (FAR * fmax(1.0, R));
    polytope(x, r, tol * fmax(1.0, big), hint, nhint, work, out);
    if (out->ok != SOLVED) return;
    const double *v = out->v;
    if (v[0] * v[0] + v[1] * v[1] + v[2] * v[2] <= R * R * (1.0 + 1e-12)) return;
    double lo = 0.0, hi = 1.0, s, root;
    int have_best = 0;
    Proj best, cur;
    Py_ssize_t act[3];
    int q = out->q;
    for (int j = 0; j < q; j++) act[j] = out->act[j];
    s = (affine_root(x, r, act, q, R, lo, hi, &root) && lo < root && root < hi) ? root : 0.5;
    for (int step = 0; step < ROOT_STEPS; step++) {
        double sx[3] = {s * x[0], s * x[1], s * x[2]};
        polytope(sx, r, tol, act, q, work, &cur);
        if (cur.ok == OVER_BUDGET) {
            *out = cur;
            return;
        }
        double n = sqrt(cur.v[0] * cur.v[0] + cur.v[1] * cur.v[1] + cur.v[2] * cur.v[2]);
        if (fabs(n - R) <= 1e-10 * R) {
            *out = cur;
            into_ball(out->v, R);
            out->ok = SOLVED;
            return;
        }
        if (n > R) {
            hi = fmin(hi, s);
        } else {
            lo = fmax(lo, s);
            best = cur;
            have_best = 1;
        }
        if (hi - lo < 1e-15) break;
        q = cur.q;
        for (int j = 0; j < q; j++) act[j] = cur.act[j];
        s = (affine_root(x, r, act, q, R, lo, hi, &root) && lo < root && root < hi)
                ? root
                : 0.5 * (lo + hi);
    }
    if (!have_best) {
        double zero[3] = {0.0, 0.0, 0.0};
        polytope(zero, r, tol, NULL, 0, work, &best);
        if (best.ok == OVER_BUDGET) {
            *out = best;
            return;
        }
        double *z = best.v;
        if (z[0] * z[0] + z[1] * z[1] + z[2] * z[2] > R * R * (1.0 + 1e-9)) {
            *out = best;
            out->q = 0;
            out->ok = EMPTY;
            return;
        }
    }
    *out = best;
    into_ball(out->v, R);
    out->ok = SOLVED;
}

/* the largest t in [0, 1] with A (p + t (x - p)) <= b (the twin of segment_reach) */
static double segment_reach(const double *p, const double *x, const Rows *r) {
    double d0 = x[0] - p[0], d1 = x[1] - p[1], d2 = x[2] - p[2];
    double t = INFINITY;
    int moving = 0, nan = 0;
    for (Py_ssize_t i = 0; i < r->m; i++) {
        const double *a = r->a + 3 * i;
        double rate = a[0] * d0 + a[1] * d1 + a[2] * d2;
        if (rate > 0.0) {
            double room = r->b[i] - (a[0] * p[0] + a[1] * p[1] + a[2] * p[2]);
            double ti = (room >= 0.0 || isnan(room) ? room : 0.0) / rate;
            if (isnan(ti)) nan = 1;
            if (!moving || ti < t) t = ti;
            moving = 1;
        }
    }
    if (!moving) return 1.0;
    if (nan) return 0.0;
    return t < 1.0 ? t : 1.0;
}

/* --- the per-beam part of a boundary build (the twin of ebsm/beams.py) ---------------- */

static double np_maximum(double a, double b) { return (a >= b || isnan(a)) ? a : b; }
static double np_minimum(double a, double b) { return (a <= b || isnan(a)) ? a : b; }
static double np_fmin(double a, double b) {
    if (isnan(a)) return b;
    if (isnan(b)) return a;
    return a <= b ? a : b;
}

/* fill the runs of unknown beams of one row (positions pos[0..len) of lam/unk, in order,
   the run bounded by the beams just outside: NaN where there is none) */
static void fill_runs(double *lam, unsigned char *unk, const Py_ssize_t *pos, Py_ssize_t len,
                      double max_beams) {
    Py_ssize_t k = 0;
    double limit = max_beams * (1.0 - 1e-9);
    while (k < len) {
        if (!unk[pos[k]]) {
            k++;
            continue;
        }
        Py_ssize_t s = k;
        while (k < len && unk[pos[k]]) k++;
        Py_ssize_t e = k; /* exclusive */
        double left = s > 0 ? lam[pos[s - 1]] : NAN;
        double right = e < len ? lam[pos[e]] : NAN;
        double fill = np_fmin(left, right);
        if ((double)(e - s) < limit && !isnan(fill)) {
            for (Py_ssize_t i = s; i < e; i++) {
                lam[pos[i]] = fill;
                unk[pos[i]] = 0;
            }
        }
    }
}

static PyObject *k_beam_bounds(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *r_o, *lam_o, *raw_o, *unk_o, *b_o;
    Py_ssize_t rows;
    double range_min, radius, d_sf, v_max, cap, fill_beams;
    int full_circle;
    if (!PyArg_ParseTuple(args, "OOOOOnddddddp", &r_o, &lam_o, &raw_o, &unk_o, &b_o, &rows,
                          &range_min, &radius, &d_sf, &v_max, &cap, &fill_beams, &full_circle))
        return NULL;
    Py_buffer rb, lb, rawb, ub, bb;
    if (PyObject_GetBuffer(r_o, &rb, PyBUF_C_CONTIGUOUS) < 0) return NULL;
    if (PyObject_GetBuffer(lam_o, &lb, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) < 0) goto e1;
    if (PyObject_GetBuffer(raw_o, &rawb, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) < 0) goto e2;
    if (PyObject_GetBuffer(unk_o, &ub, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) < 0) goto e3;
    if (PyObject_GetBuffer(b_o, &bb, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) < 0) goto e4;
    Py_ssize_t m = rb.len / (Py_ssize_t)sizeof(double);
    if (rows <= 0 || m % rows || lb.len != rb.len || bb.len != rb.len || rawb.len != m ||
        ub.len != m) {
        PyErr_SetString(PyExc_ValueError, "beam_bounds: arrays of mismatched sizes");
        goto e5;
    }
    const double *r = (const double *)rb.buf;
    double *lam = (double *)lb.buf, *b = (double *)bb.buf;
    unsigned char *raw = (unsigned char *)rawb.buf, *unk = (unsigned char *)ub.buf;
    Py_ssize_t n = m / rows, rejected = 0;
    Py_ssize_t *pos = (Py_ssize_t *)PyMem_Malloc((size_t)(n + 1) * sizeof(Py_ssize_t));
    if (pos == NULL) {
        PyErr_NoMemory();
        goto e5;
    }
    for (Py_ssize_t i = 0; i < m; i++) {
        double x = r[i];
        int fin = isfinite(x);
        int neg = fin && x < 0.0;
        int u = isnan(x) || (fin && x < range_min) || neg;
        double l = fin ? np_maximum(x - radius, 0.0) : (x < 0.0 ? 0.0 : x);
        lam[i] = u ? NAN : l;
        raw[i] = (unsigned char)u;
        unk[i] = (unsigned char)u;
        rejected += neg;
    }
    for (Py_ssize_t j = 0; j < rows; j++) {
        double *rl = lam + j * n;
        unsigned char *ru = unk + j * n;
        Py_ssize_t first_known = -1, any = 0;
        for (Py_ssize_t i = 0; i < n; i++) {
            if (ru[i]) any = 1;
            else if (first_known < 0) first_known = i;
        }
        if (!any) continue;
        if (full_circle && first_known >= 0 && (ru[0] || ru[n - 1])) {
            /* the row read from its first known beam round to it again */
            for (Py_ssize_t k = 0; k <= n; k++) pos[k] = (first_known + k) % n;
            fill_runs(rl, ru, pos, n + 1, fill_beams);
        } else {
            for (Py_ssize_t k = 0; k < n; k++) pos[k] = k;
            fill_runs(rl, ru, pos, n, fill_beams);
        }
    }
    PyMem_Free(pos);
    double two_d = 2.0 * d_sf;
    Py_ssize_t unknown = 0;
    for (Py_ssize_t i = 0; i < m; i++) {
        double t = two_d / (lam[i] + d_sf);
        double ratio = t * t;
        double speed = v_max * sqrt(fabs(1.0 - ratio));
        b[i] = ratio <= 1.0 ? speed : -np_minimum(speed, cap);
        unknown += unk[i];
    }
    PyBuffer_Release(&bb);
    PyBuffer_Release(&ub);
    PyBuffer_Release(&rawb);
    PyBuffer_Release(&lb);
    PyBuffer_Release(&rb);
    return Py_BuildValue("nn", rejected, unknown);
e5:
    PyBuffer_Release(&bb);
e4:
    PyBuffer_Release(&ub);
e3:
    PyBuffer_Release(&rawb);
e2:
    PyBuffer_Release(&lb);
e1:
    PyBuffer_Release(&rb);
    return NULL;
}

/* the measured rows (known, not free) in beam order, the nearest clearance, and the returns
   as near as it (within 1e-9 relative): how many, the first, their bearings' sum in order */
static PyObject *k_known_rows(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *brg_o, *lam_o, *unk_o, *b_o, *on_o, *ol_o, *ob_o;
    if (!PyArg_ParseTuple(args, "OOOOOOO", &brg_o, &lam_o, &unk_o, &b_o, &on_o, &ol_o, &ob_o))
        return NULL;
    Py_buffer brg, lb, ub, bb, onb, olb, obb;
    PyObject *result = NULL;
    if (PyObject_GetBuffer(brg_o, &brg, PyBUF_C_CONTIGUOUS) < 0) return NULL;
    if (PyObject_GetBuffer(lam_o, &lb, PyBUF_C_CONTIGUOUS) < 0) goto f1;
    if (PyObject_GetBuffer(unk_o, &ub, PyBUF_C_CONTIGUOUS) < 0) goto f2;
    if (PyObject_GetBuffer(b_o, &bb, PyBUF_C_CONTIGUOUS) < 0) goto f3;
    if (PyObject_GetBuffer(on_o, &onb, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) < 0) goto f4;
    if (PyObject_GetBuffer(ol_o, &olb, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) < 0) goto f5;
    if (PyObject_GetBuffer(ob_o, &obb, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) < 0) goto f6;
    Py_ssize_t m = lb.len / (Py_ssize_t)sizeof(double);
    if (brg.len != 3 * lb.len || ub.len != m || bb.len != lb.len || onb.len < 3 * lb.len ||
        olb.len < lb.len || obb.len < lb.len) {
        PyErr_SetString(PyExc_ValueError, "known_rows: arrays of mismatched sizes");
        goto f7;
    }
    {
        const double *bearings = (const double *)brg.buf, *lam = (const double *)lb.buf;
        const double *b = (const double *)bb.buf;
        const unsigned char *unk = (const unsigned char *)ub.buf;
        double *on = (double *)onb.buf, *ol = (double *)olb.buf, *ob = (double *)obb.buf;
        Py_ssize_t k = 0;
        double nearest = INFINITY;
        for (Py_ssize_t i = 0; i < m; i++) {
            double l = unk[i] ? INFINITY : lam[i];
            if (l < nearest) nearest = l;
            if (!(l < INFINITY)) continue;
            on[3 * k] = bearings[3 * i];
            on[3 * k + 1] = bearings[3 * i + 1];
            on[3 * k + 2] = bearings[3 * i + 2];
            ol[k] = lam[i];
            ob[k] = b[i];
            k++;
        }
        Py_ssize_t tied = 0, first = -1;
        double sx = 0.0, sy = 0.0, sz = 0.0;
        if (nearest < INFINITY) {
            double limit = nearest + 1e-9 * fmax(1.0, nearest);
            for (Py_ssize_t i = 0; i < k; i++) {
                if (!(ol[i] <= limit)) continue;
                if (first < 0) first = i;
                tied++;
                sx = sx + on[3 * i];
                sy = sy + on[3 * i + 1];
                sz = sz + on[3 * i + 2];
            }
        }
        result = Py_BuildValue("ndnn(ddd)", k, nearest, tied, first, sx, sy, sz);
    }
f7:
    PyBuffer_Release(&obb);
f6:
    PyBuffer_Release(&olb);
f5:
    PyBuffer_Release(&onb);
f4:
    PyBuffer_Release(&bb);
f3:
    PyBuffer_Release(&ub);
f2:
    PyBuffer_Release(&lb);
f1:
    PyBuffer_Release(&brg);
    return result;
}

/* the least and greatest of a float64 vector (NaN as numpy's min and max: it wins) */
static PyObject *k_extent(PyObject *self, PyObject *arg) {
    (void)self;
    Py_buffer vb;
    if (PyObject_GetBuffer(arg, &vb, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return NULL;
    if (!vb.format || strcmp(vb.format, "d") != 0 || vb.len == 0) {
        PyBuffer_Release(&vb);
        PyErr_SetString(PyExc_ValueError, "extent: a non-empty C-contiguous float64 vector");
        return NULL;
    }
    const double *v = (const double *)vb.buf;
    Py_ssize_t n = vb.len / (Py_ssize_t)sizeof(double);
    double lo = v[0], hi = v[0];
    for (Py_ssize_t i = 1; i < n && !isnan(lo); i++) {
        double x = v[i];
        if (isnan(x)) {
            lo = hi = x;
            break;
        }
        if (x < lo) lo = x;
        if (x > hi) hi = x;
    }
    PyBuffer_Release(&vb);
    return Py_BuildValue("dd", lo, hi);
}

/* --- Python glue --------------------------------------------------------------------- */

static int get_rows(PyObject *A, PyObject *b, Py_buffer *ab, Py_buffer *bb, Rows *r) {
    if (PyObject_GetBuffer(A, ab, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return 0;
    if (PyObject_GetBuffer(b, bb, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) {
        PyBuffer_Release(ab);
        return 0;
    }
    int fa = ab->format && strcmp(ab->format, "d") == 0;
    int fb = bb->format && strcmp(bb->format, "d") == 0;
    Py_ssize_t m = bb->len / (Py_ssize_t)sizeof(double);
    if (!fa || !fb || ab->len != 3 * m * (Py_ssize_t)sizeof(double) || bb->len % 8) {
        PyBuffer_Release(ab);
        PyBuffer_Release(bb);
        PyErr_SetString(PyExc_ValueError, "A must be (m, 3) and b (m,) C-contiguous float64");
        return 0;
    }
    r->a = (const double *)ab->buf;
    r->b = (const double *)bb->buf;
    r->m = m;
    return 1;
}

static int get_hint(PyObject *hint, Py_ssize_t *out, int *n) {
    *n = 0;
    if (hint == NULL || hint == Py_None) return 1;
    PyObject *seq = PySequence_Fast(hint, "hint must be a sequence of ints");
    if (seq == NULL) return 0;
    Py_ssize_t len = PySequence_Fast_GET_SIZE(seq);
    if (len > 3) { /* no active set in 3-D has more: the Python twin refuses it too */
        Py_DECREF(seq);
        *n = 4;
        return 1;
    }
    for (Py_ssize_t i = 0; i < len; i++) {
        Py_ssize_t v = PyNumber_AsSsize_t(PySequence_Fast_GET_ITEM(seq, i), PyExc_OverflowError);
        if (v == -1 && PyErr_Occurred()) {
            Py_DECREF(seq);
            return 0;
        }
        out[i] = v;
    }
    *n = (int)len;
    Py_DECREF(seq);
    return 1;
}

static PyObject *result(const Proj *p, const Work *w) {
    PyObject *act = PyTuple_New(p->q);
    if (act == NULL) return NULL;
    for (int j = 0; j < p->q; j++) PyTuple_SET_ITEM(act, j, PyLong_FromSsize_t(p->act[j]));
    return Py_BuildValue("dddNin", p->v[0], p->v[1], p->v[2], act, p->ok, w->visits);
}

/* The polytope projections' shared wrapper: arguments (x, A, b, tol or R, hint, budget),
 * the hint and rows read, the projection run (onto the ball too with `ball`), the result. */
static PyObject *projected(PyObject *args, int ball) {
    double x[3], scalar;
    PyObject *A, *b, *hint = NULL;
    Work work = {UNBOUNDED, 0};
    if (!PyArg_ParseTuple(args, "(ddd)OOd|On", &x[0], &x[1], &x[2], &A, &b, &scalar, &hint,
                          &work.budget))
        return NULL;
    Py_buffer ab, bb;
    Rows r;
    Py_ssize_t h[3];
    int nh;
    if (!get_hint(hint, h, &nh)) return NULL;
    if (!get_rows(A, b, &ab, &bb, &r)) return NULL;
    Proj p;
    if (nh > 3) nh = 0, h[0] = -1; /* an impossible hint is no hint, as in the twin */
    if (ball)
        polytope_ball(x, &r, scalar, h, nh, &work, &p);
    else
        polytope(x, &r, scalar, h, nh, &work, &p);
    PyBuffer_Release(&ab);
    PyBuffer_Release(&bb);
    return result(&p, &work);
}

static PyObject *k_polytope(PyObject *self, PyObject *args) {
    (void)self;
    return projected(args, 0);
}

static PyObject *k_polytope_ball(PyObject *self, PyObject *args) {
    (void)self;
    return projected(args, 1);
}

static PyObject *k_segment_reach(PyObject *self, PyObject *args) {
    (void)self;
    double p[3], x[3];
    PyObject *A, *b;
    if (!PyArg_ParseTuple(args, "(ddd)(ddd)OO", &p[0], &p[1], &p[2], &x[0], &x[1], &x[2], &A,
                          &b))
        return NULL;
    Py_buffer ab, bb;
    Rows r;
    if (!get_rows(A, b, &ab, &bb, &r)) return NULL;
    double t = segment_reach(p, x, &r);
    PyBuffer_Release(&ab);
    PyBuffer_Release(&bb);
    return PyFloat_FromDouble(t);
}

static PyMethodDef methods[] = {
    {"polytope", k_polytope, METH_VARARGS,
     "polytope((x0, x1, x2), A, b, tol, hint=(), budget=UNBOUNDED) -> (v0, v1, v2, active, "
     "outcome, visits)"},
    {"polytope_ball", k_polytope_ball, METH_VARARGS,
     "polytope_ball((x0, x1, x2), A, b, R, hint=(), budget=UNBOUNDED) -> (v0, v1, v2, active, "
     "outcome, visits)"},
    {"segment_reach", k_segment_reach, METH_VARARGS,
     "segment_reach((p0, p1, p2), (x0, x1, x2), A, b) -> the largest t in [0, 1] with "
     "A (p + t (x - p)) <= b"},
    {"beam_bounds", k_beam_bounds, METH_VARARGS,
     "beam_bounds(ranges, lam, raw_unknown, unknown, bounds, rows, range_min, radius, d_sf, "
     "v_max, retreat_cap, fill_beams, full_circle) -> (rejected, unknown) (outputs written in "
     "place)"},
    {"known_rows", k_known_rows, METH_VARARGS,
     "known_rows(bearings, lam, unknown, bounds, out_normals, out_lam, out_bounds) -> "
     "(count, nearest, tied, first_tied, (sum of the tied bearings)): the measured rows "
     "compacted in beam order"},
    {"extent", k_extent, METH_O, "extent(v) -> (min, max) of a float64 vector"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "ebsm._kernel",
    "The compiled twins of ebsm.polytope and ebsm.beams: identical results.", -1, methods,
    NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__kernel(void) { return PyModule_Create(&module); }
