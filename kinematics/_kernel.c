/*
 * kinematics._kernel: the compiled twin of DeltaLinkage.forward_jacobian (kinematics/delta.py),
 * the joint device's hot path: the handle position and the Jacobian from the encoder angles.
 * Every floating-point operation is written in the same order as there and every branch is
 * the same, so the two give identical results, bit for bit (cos, sin and sqrt are the same
 * libm calls Python's math module makes); build with -ffp-contract=off (no fused
 * multiply-adds), as setup.py does. Where the twin refuses (the angles not finite, the forearms
 * not meeting, a parallel singularity) this calls the same Python method the twin calls
 * (refuse or singular, which raise) and returns what it returns: one source of the errors.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

typedef struct {
    PyObject_HEAD
    PyObject *refuse, *singular; /* callables of the joint angles */
    double L, k, l2, h;
    double e[3][2];
    int perm[3];
    double sign[3];
} Delta;

static int Delta_init(Delta *self, PyObject *args, PyObject *kwds) {
    (void)kwds;
    PyObject *refuse, *singular;
    if (!PyArg_ParseTuple(args, "dddd(dd)(dd)(dd)(iii)(ddd)OO", &self->L, &self->k, &self->l2,
                          &self->h, &self->e[0][0], &self->e[0][1], &self->e[1][0],
                          &self->e[1][1], &self->e[2][0], &self->e[2][1], &self->perm[0],
                          &self->perm[1], &self->perm[2], &self->sign[0], &self->sign[1],
                          &self->sign[2], &refuse, &singular))
        return -1;
    if (!PyCallable_Check(refuse) || !PyCallable_Check(singular)) {
        PyErr_SetString(PyExc_TypeError, "refuse and singular must be callables");
        return -1;
    }
    Py_INCREF(refuse);
    Py_XSETREF(self->refuse, refuse);
    Py_INCREF(singular);
    Py_XSETREF(self->singular, singular);
    for (int i = 0; i < 3; i++) {
        if (self->perm[i] < 0 || self->perm[i] > 2) {
            PyErr_SetString(PyExc_ValueError, "perm must hold axis indices 0, 1 and 2");
            return -1;
        }
    }
    return 0;
}

/* the callables are the linkage's own methods, so a Delta and its linkage form a cycle */
static int Delta_traverse(Delta *self, visitproc visit, void *arg) {
    Py_VISIT(self->refuse);
    Py_VISIT(self->singular);
    return 0;
}

static int Delta_clear(Delta *self) {
    Py_CLEAR(self->refuse);
    Py_CLEAR(self->singular);
    return 0;
}

static void Delta_dealloc(Delta *self) {
    PyObject_GC_UnTrack(self);
    Delta_clear(self);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyObject *triple(double a, double b, double c) {
    PyObject *t = PyTuple_New(3);
    if (t == NULL) return NULL;
    PyObject *x = PyFloat_FromDouble(a), *y = PyFloat_FromDouble(b), *z = PyFloat_FromDouble(c);
    if (x == NULL || y == NULL || z == NULL) {
        Py_XDECREF(x);
        Py_XDECREF(y);
        Py_XDECREF(z);
        Py_DECREF(t);
        return NULL;
    }
    PyTuple_SET_ITEM(t, 0, x);
    PyTuple_SET_ITEM(t, 1, y);
    PyTuple_SET_ITEM(t, 2, z);
    return t;
}

/* forward_jacobian(q) -> ((x, y, z), (row0, row1, row2)), or what refuse / singular return */
static PyObject *Delta_forward_jacobian(Delta *self, PyObject *q) {
    double t1, t2, t3;
    if (PyTuple_CheckExact(q) && PyTuple_GET_SIZE(q) == 3) {
        t1 = PyFloat_AsDouble(PyTuple_GET_ITEM(q, 0));
        t2 = PyFloat_AsDouble(PyTuple_GET_ITEM(q, 1));
        t3 = PyFloat_AsDouble(PyTuple_GET_ITEM(q, 2));
    } else { /* any other sequence of three, as the twin's unpacking takes */
        PyObject *t = PySequence_Tuple(q);
        if (t == NULL) return NULL;
        if (PyTuple_GET_SIZE(t) != 3) {
            PyErr_Format(PyExc_ValueError, "expected 3 joint angles, got %zd",
                         PyTuple_GET_SIZE(t));
            Py_DECREF(t);
            return NULL;
        }
        t1 = PyFloat_AsDouble(PyTuple_GET_ITEM(t, 0));
        t2 = PyFloat_AsDouble(PyTuple_GET_ITEM(t, 1));
        t3 = PyFloat_AsDouble(PyTuple_GET_ITEM(t, 2));
        Py_DECREF(t);
    }
    if (PyErr_Occurred()) return NULL;
    if (self->refuse == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "Delta was not initialised");
        return NULL;
    }
    const double L = self->L, k = self->k;
    const double e1x = self->e[0][0], e1y = self->e[0][1], e2x = self->e[1][0],
                 e2y = self->e[1][1], e3x = self->e[2][0], e3y = self->e[2][1];
    double ct1 = cos(t1), st1 = sin(t1), ct2 = cos(t2), st2 = sin(t2);
    double ct3 = cos(t3), st3 = sin(t3);
    double u1 = k + L * ct1, u2 = k + L * ct2, u3 = k + L * ct3;
    double x1 = u1 * e1x, y1 = u1 * e1y, z1 = -L * st1;
    double ax = u2 * e2x - x1, ay = u2 * e2y - y1, az = -L * st2 - z1;
    double bx = u3 * e3x - x1, by = u3 * e3y - y1, bz = -L * st3 - z1;
    double nx = ay * bz - az * by, ny = az * bx - ax * bz, nz = ax * by - ay * bx;
    double nn = nx * nx + ny * ny + nz * nz;
    double aa = ax * ax + ay * ay + az * az, bb = bx * bx + by * by + bz * bz;
    double wx = aa * bx - bb * ax, wy = aa * by - bb * ay, wz = aa * bz - bb * az;
    if (!(nn > 0.0)) return PyObject_CallOneArg(self->refuse, q);
    double half = 0.5 / nn;
    double px = (wy * nz - wz * ny) * half, py = (wz * nx - wx * nz) * half,
           pz = (wx * ny - wy * nx) * half;
    double disc = (self->l2 - (px * px + py * py + pz * pz)) / nn;
    if (!(disc >= 0.0)) return PyObject_CallOneArg(self->refuse, q);
    double h = nz >= 0.0 ? sqrt(disc) : -sqrt(disc);
    double s1x = px - h * nx, s1y = py - h * ny, s1z = pz - h * nz;
    double s2x = s1x - ax, s2y = s1y - ay, s2z = s1z - az;
    double s3x = s1x - bx, s3y = s1y - by, s3z = s1z - bz;
    double c1x = s2y * s3z - s2z * s3y, c1y = s2z * s3x - s2x * s3z, c1z = s2x * s3y - s2y * s3x;
    double c2x = s3y * s1z - s3z * s1y, c2y = s3z * s1x - s3x * s1z, c2z = s3x * s1y - s3y * s1x;
    double c3x = s1y * s2z - s1z * s2y, c3y = s1z * s2x - s1x * s2z, c3z = s1x * s2y - s1y * s2x;
    double det = s1x * c1x + s1y * c1y + s1z * c1z;
    if (det == 0.0) return PyObject_CallOneArg(self->singular, q);
    double m = -L / det;
    double k1 = m * (st1 * (s1x * e1x + s1y * e1y) + ct1 * s1z);
    double k2 = m * (st2 * (s2x * e2x + s2y * e2y) + ct2 * s2z);
    double k3 = m * (st3 * (s3x * e3x + s3y * e3y) + ct3 * s3z);
    const double native[4][3] = {{x1 + s1x, y1 + s1y, z1 + s1z + self->h},
                                 {c1x * k1, c2x * k2, c3x * k3},
                                 {c1y * k1, c2y * k2, c3y * k3},
                                 {c1z * k1, c2z * k2, c3z * k3}};
    const int pa = self->perm[0], pb = self->perm[1], pc = self->perm[2];
    const double sa = self->sign[0], sb = self->sign[1], sc = self->sign[2];
    const double *P = native[0], *ra = native[pa + 1], *rb = native[pb + 1],
                 *rc = native[pc + 1];
    PyObject *pos = triple(sa * P[pa], sb * P[pb], sc * P[pc]);
    PyObject *r0 = triple(sa * ra[0], sa * ra[1], sa * ra[2]);
    PyObject *r1 = triple(sb * rb[0], sb * rb[1], sb * rb[2]);
    PyObject *r2 = triple(sc * rc[0], sc * rc[1], sc * rc[2]);
    if (pos == NULL || r0 == NULL || r1 == NULL || r2 == NULL) {
        Py_XDECREF(pos);
        Py_XDECREF(r0);
        Py_XDECREF(r1);
        Py_XDECREF(r2);
        return NULL;
    }
    PyObject *jac = PyTuple_Pack(3, r0, r1, r2);
    Py_DECREF(r0);
    Py_DECREF(r1);
    Py_DECREF(r2);
    if (jac == NULL) {
        Py_DECREF(pos);
        return NULL;
    }
    PyObject *out = PyTuple_Pack(2, pos, jac);
    Py_DECREF(pos);
    Py_DECREF(jac);
    return out;
}

static PyMethodDef Delta_methods[] = {
    {"forward_jacobian", (PyCFunction)Delta_forward_jacobian, METH_O,
     "forward_jacobian(q_rad) -> ((x, y, z), J): the twin of DeltaLinkage.forward_jacobian."},
    {NULL, NULL, 0, NULL}};

static PyTypeObject DeltaType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "kinematics._kernel.Delta",
    .tp_basicsize = sizeof(Delta),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_GC,
    .tp_traverse = (traverseproc)Delta_traverse,
    .tp_clear = (inquiry)Delta_clear,
    .tp_doc = "Delta(L, k, l2, h, e1, e2, e3, perm, sign, refuse, singular): one delta "
              "geometry's constants, as DeltaLinkage holds them, and its refusals.",
    .tp_dealloc = (destructor)Delta_dealloc,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Delta_init,
    .tp_methods = Delta_methods,
};

static struct PyModuleDef kernel_module = {PyModuleDef_HEAD_INIT, "kinematics._kernel",
                                           "The compiled twin of the delta's hot path.", -1,
                                           NULL};

PyMODINIT_FUNC PyInit__kernel(void) {
    if (PyType_Ready(&DeltaType) < 0) return NULL;
    PyObject *m = PyModule_Create(&kernel_module);
    if (m == NULL) return NULL;
    Py_INCREF(&DeltaType);
    if (PyModule_AddObject(m, "Delta", (PyObject *)&DeltaType) < 0) {
        Py_DECREF(&DeltaType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
