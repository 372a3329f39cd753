/*
 * ebsm._kernel: the compiled twin of ebsm/polytope.py (the exact projection onto
 * {A v <= b} and {A v <= b, |v| <= R} in 3-D). Every floating-point operation is written in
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
    int ok;
} Proj;

static void polytope(const double *x, const Rows *r, double tol, const Py_ssize_t *hint,
                     int nhint, Proj *out) {
    double w[3] = {x[0], x[1], x[2]};
    out->q = 0;
    if (r->m == 0) {
        memcpy(out->v, w, sizeof w);
        out->ok = 1;
        return;
    }
    if (nhint > 0) {
        double warm[3];
        if (verify(w, r, hint, nhint, tol, warm)) {
            memcpy(out->v, warm, sizeof warm);
            for (int j = 0; j < nhint; j++) out->act[j] = hint[j];
            out->q = nhint;
            out->ok = 1;
            return;
        }
    }
    Py_ssize_t act[4];
    double normals[4][3], u[4];
    int q = 0;
    for (int step = 0; step < MAX_STEPS; step++) {
        double viol;
        Py_ssize_t p = worst(r, w, &viol);
        if (viol <= tol) {
            memcpy(out->v, w, sizeof w);
            for (int j = 0; j < q; j++) out->act[j] = act[j];
            out->q = q;
            out->ok = 1;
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
                if (!gram_apply(normals, q, rhs, rr)) goto infeasible;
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
            if (isinf(t_full) && isinf(t_drop)) goto infeasible;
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
        if (q > 3) goto infeasible; /* four active rows in 3-D: cannot be (rounding) */
    }
infeasible:
    memcpy(out->v, w, sizeof w);
    if (q > 3) q = 3;
    for (int j = 0; j < q; j++) out->act[j] = act[j];
    out->q = q;
    out->ok = 0;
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
                          int nhint, Proj *out) {
    double tol = 1e-12 * fmax(1.0, R);
    double big = fmax(fmax(fabs(x[0]), fabs(x[1])), fabs(x[2])) / (FAR * fmax(1.0, R));
    polytope(x, r, tol * fmax(1.0, big), hint, nhint, out);
    if (!out->ok) return;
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
        polytope(sx, r, tol, act, q, &cur);
        double n = sqrt(cur.v[0] * cur.v[0] + cur.v[1] * cur.v[1] + cur.v[2] * cur.v[2]);
        if (fabs(n - R) <= 1e-10 * R) {
            *out = cur;
            into_ball(out->v, R);
            out->ok = 1;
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
        polytope(zero, r, tol, NULL, 0, &best);
        double *z = best.v;
        if (z[0] * z[0] + z[1] * z[1] + z[2] * z[2] > R * R * (1.0 + 1e-9)) {
            *out = best;
            out->q = 0;
            out->ok = 0;
            return;
        }
    }
    *out = best;
    into_ball(out->v, R);
    out->ok = 1;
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

static PyObject *result(const Proj *p) {
    PyObject *act = PyTuple_New(p->q);
    if (act == NULL) return NULL;
    for (int j = 0; j < p->q; j++) PyTuple_SET_ITEM(act, j, PyLong_FromSsize_t(p->act[j]));
    return Py_BuildValue("dddNO", p->v[0], p->v[1], p->v[2], act, p->ok ? Py_True : Py_False);
}

static PyObject *k_polytope(PyObject *self, PyObject *args) {
    (void)self;
    double x[3], tol;
    PyObject *A, *b, *hint = NULL;
    if (!PyArg_ParseTuple(args, "(ddd)OOd|O", &x[0], &x[1], &x[2], &A, &b, &tol, &hint))
        return NULL;
    Py_buffer ab, bb;
    Rows r;
    Py_ssize_t h[3];
    int nh;
    if (!get_hint(hint, h, &nh)) return NULL;
    if (!get_rows(A, b, &ab, &bb, &r)) return NULL;
    Proj p;
    if (nh > 3) nh = 0, h[0] = -1; /* an impossible hint is no hint, as in the twin */
    polytope(x, &r, tol, h, nh, &p);
    PyBuffer_Release(&ab);
    PyBuffer_Release(&bb);
    return result(&p);
}

static PyObject *k_polytope_ball(PyObject *self, PyObject *args) {
    (void)self;
    double x[3], R;
    PyObject *A, *b, *hint = NULL;
    if (!PyArg_ParseTuple(args, "(ddd)OOd|O", &x[0], &x[1], &x[2], &A, &b, &R, &hint))
        return NULL;
    Py_buffer ab, bb;
    Rows r;
    Py_ssize_t h[3];
    int nh;
    if (!get_hint(hint, h, &nh)) return NULL;
    if (!get_rows(A, b, &ab, &bb, &r)) return NULL;
    Proj p;
    if (nh > 3) nh = 0, h[0] = -1;
    polytope_ball(x, &r, R, h, nh, &p);
    PyBuffer_Release(&ab);
    PyBuffer_Release(&bb);
    return result(&p);
}

static PyMethodDef methods[] = {
    {"polytope", k_polytope, METH_VARARGS,
     "polytope((x0, x1, x2), A, b, tol, hint=()) -> (v0, v1, v2, active, feasible)"},
    {"polytope_ball", k_polytope_ball, METH_VARARGS,
     "polytope_ball((x0, x1, x2), A, b, R, hint=()) -> (v0, v1, v2, active, feasible)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "ebsm._kernel",
    "The compiled twin of ebsm.polytope: identical results, bit for bit.", -1, methods,
    NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__kernel(void) { return PyModule_Create(&module); }
