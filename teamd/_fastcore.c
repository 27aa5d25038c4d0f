/*
 * teamd._fastcore: the per-message hot paths of teamd in C (use them via teamd.fastcore).
 *
 *   wls2(anchors, ranges, sigmas, prior)  2-D weighted Gauss-Newton trilateration, the whole
 *       `trilaterate(method="wls")` path of teamd/localize.py for k anchors (spec 6.2).
 *   trace_cells(u0, v0, du, dv, hit)      the per-crossing cell set of teamd/grid.py
 *       `trace_scan` (Amanatides & Woo 1987), free/occupied codes in one window.
 *   team_range_update(...)                 one range round of the joint team filter,
 *       teamd/teamfilter.py `TeamFilter.update_ranges` (optimal gain); see kernel 3 below
 *       for why it agrees to rounding rather than to the bit.
 *
 * Exactness. The Python code is the reference and this file is its twin, not an
 * approximation: every expression is evaluated in the reference's order in IEEE double
 * arithmetic, never contracted into fused multiply-adds (the pragmas below; FMA rounds
 * once where Python rounds twice), and the functions Python calls are called here too: libm
 * pow() where Python writes `x ** 2` (glibc's pow(x, 2) is not always x * x), Python's own
 * math.hypot and math.fsum (CPython's hypot is not libm's). So results are bit-identical.
 *
 * Declining. wls2 returns None, with no exception set, whenever the reference would raise or
 * take a branch kept only in Python (invalid input, a dtype other than float64, more than
 * MAX_ANCHORS anchors, fewer than 3 distinct anchor positions, a Fisher information too weak
 * for the closed-form 2x2 inverse, a non-finite solution). The caller then runs the Python
 * path, which raises or flags exactly as it always did.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <float.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#if defined(__clang__)
#pragma clang fp contract(off)
#elif defined(__GNUC__)
#pragma GCC optimize("fp-contract=off")
#elif defined(_MSC_VER)
#pragma fp_contract(off)
#endif

#if !defined(FLT_EVAL_METHOD) || FLT_EVAL_METHOD != 0
/* x87 extended precision would round differently from Python's doubles: stay in Python. */
#error "teamd._fastcore needs double evaluation in double precision (FLT_EVAL_METHOD == 0)"
#endif

#define MAX_ANCHORS 64
#define MAX_ITER 20          /* localize._MAX_ITER */
#define MAX_ABS_M 1.0e6      /* localize.MAX_ABS_M */
#define DEFAULT_SIGMA_M 0.1  /* localize.DEFAULT_SIGMA_M */
#define COINCIDENT_M 1.0e-6  /* localize.COINCIDENT_M */
#define TWIN_RATIO 0.3       /* localize.TWIN_RATIO */
#define FLAT_SEED_RATIO 1e-3 /* localize.FLAT_SEED_RATIO */
#define AMBIGUITY_CHI2 9.0   /* localize.AMBIGUITY_CHI2 */

#define CODE_FREE 1 /* grid.CODE_FREE */
#define CODE_OCCUPIED 2

/* Read through a volatile so the compiler cannot fold pow(x, 2.0) into x * x. */
static volatile double k_two = 2.0;

static PyObject *py_hypot; /* math.hypot */
static PyObject *py_fsum;  /* math.fsum */

/* ------------------------------------------------------------------------------------------
 * Input: float64 buffers (any strides) or lists/tuples of numbers. Return -1 to decline.
 * ---------------------------------------------------------------------------------------- */

static int is_native_f8(const Py_buffer *view)
{
    const char *f = view->format;
    if (view->itemsize != 8 || f == NULL) {
        return 0;
    }
    if (f[0] == '@' || f[0] == '=') {
        f++;
    }
    return f[0] == 'd' && f[1] == '\0';
}

static int number(PyObject *item, double *out)
{
    double v = PyFloat_AsDouble(item);
    if (v == -1.0 && PyErr_Occurred()) {
        PyErr_Clear();
        return -1;
    }
    *out = v;
    return 0;
}

/* A vector (n,) into out[cap]; *n gets its length. scalar_ok lets a 0-d buffer or a Python
 * number through as n = 0 with the value in out[0] (the broadcast sigma). */
static int read_vector(PyObject *obj, double *out, Py_ssize_t cap, Py_ssize_t *n, int scalar_ok)
{
    if (PyList_Check(obj) || PyTuple_Check(obj)) {
        Py_ssize_t len = PySequence_Fast_GET_SIZE(obj);
        PyObject **items = PySequence_Fast_ITEMS(obj);
        if (len > cap) {
            return -1;
        }
        for (Py_ssize_t i = 0; i < len; i++) {
            if (number(items[i], &out[i]) < 0) {
                return -1;
            }
        }
        *n = len;
        return 0;
    }
    if (scalar_ok && (PyFloat_Check(obj) || PyLong_Check(obj))) {
        *n = 0;
        return number(obj, &out[0]);
    }
    Py_buffer view;
    if (PyObject_GetBuffer(obj, &view, PyBUF_RECORDS_RO) < 0) {
        PyErr_Clear();
        return -1;
    }
    int rc = -1;
    if (!is_native_f8(&view)) {
        goto done;
    }
    if (view.ndim == 0 && scalar_ok) {
        memcpy(&out[0], view.buf, sizeof(double));
        *n = 0;
        rc = 0;
    }
    else if (view.ndim == 1 && view.shape[0] <= cap) {
        const char *base = view.buf;
        for (Py_ssize_t i = 0; i < view.shape[0]; i++) {
            memcpy(&out[i], base + i * view.strides[0], sizeof(double));
        }
        *n = view.shape[0];
        rc = 0;
    }
done:
    PyBuffer_Release(&view);
    return rc;
}

/* Anchors (k, 2) into xs, ys. A (k, 3) set is declined: the 3-D path stays in Python. */
static int read_anchors(PyObject *obj, double *xs, double *ys, Py_ssize_t *k)
{
    if (PyList_Check(obj) || PyTuple_Check(obj)) {
        Py_ssize_t len = PySequence_Fast_GET_SIZE(obj);
        PyObject **rows = PySequence_Fast_ITEMS(obj);
        if (len > MAX_ANCHORS) {
            return -1;
        }
        for (Py_ssize_t i = 0; i < len; i++) {
            double row[2];
            Py_ssize_t m;
            if (read_vector(rows[i], row, 2, &m, 0) < 0 || m != 2) {
                return -1;
            }
            xs[i] = row[0];
            ys[i] = row[1];
        }
        *k = len;
        return 0;
    }
    Py_buffer view;
    if (PyObject_GetBuffer(obj, &view, PyBUF_RECORDS_RO) < 0) {
        PyErr_Clear();
        return -1;
    }
    int rc = -1;
    if (is_native_f8(&view) && view.ndim == 2 && view.shape[1] == 2 &&
        view.shape[0] <= MAX_ANCHORS) {
        const char *base = view.buf;
        for (Py_ssize_t i = 0; i < view.shape[0]; i++) {
            const char *row = base + i * view.strides[0];
            memcpy(&xs[i], row, sizeof(double));
            memcpy(&ys[i], row + view.strides[1], sizeof(double));
        }
        *k = view.shape[0];
        rc = 0;
    }
    PyBuffer_Release(&view);
    return rc;
}

/* ------------------------------------------------------------------------------------------
 * Python's own hypot and fsum (the reference calls them; results must match to the bit)
 * ---------------------------------------------------------------------------------------- */

static int hypot2(double a, double b, double *out)
{
    PyObject *args[2] = {PyFloat_FromDouble(a), PyFloat_FromDouble(b)};
    PyObject *res = NULL;
    if (args[0] != NULL && args[1] != NULL) {
        res = PyObject_Vectorcall(py_hypot, args, 2, NULL);
    }
    Py_XDECREF(args[0]);
    Py_XDECREF(args[1]);
    if (res == NULL) {
        return -1;
    }
    *out = PyFloat_AsDouble(res);
    Py_DECREF(res);
    return 0;
}

static int fsum(const double *v, Py_ssize_t n, double *out)
{
    PyObject *list = PyList_New(n);
    if (list == NULL) {
        return -1;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *f = PyFloat_FromDouble(v[i]);
        if (f == NULL) {
            Py_DECREF(list);
            return -1;
        }
        PyList_SET_ITEM(list, i, f);
    }
    PyObject *res = PyObject_CallOneArg(py_fsum, list);
    Py_DECREF(list);
    if (res == NULL) {
        return -1;
    }
    *out = PyFloat_AsDouble(res);
    Py_DECREF(res);
    return 0;
}

/* ------------------------------------------------------------------------------------------
 * Kernel 1: 2-D WLS trilateration (localize._moments2, _linear_seed, _gn2, _axis2,
 * _twin_seeds2, _flat_seeds, _choose_twin, _cov2, _make_fix, in that code's operation order)
 * ---------------------------------------------------------------------------------------- */

typedef struct {
    Py_ssize_t k;
    double x[MAX_ANCHORS], y[MAX_ANCHORS], r[MAX_ANCHORS], s[MAX_ANCHORS], w[MAX_ANCHORS];
} problem2;

typedef struct {
    double x, y, a11, a12, a22, chi2, sse;
    int iterations;
} solution2;

typedef struct {
    double mx, my, s11, s12, s22, b1, b2;
} moments2;

/* Python's max(a, b) / min(a, b) keep the first argument unless the second is strictly
 * greater / smaller. */
static inline double py_max(double a, double b) { return b > a ? b : a; }
static inline double py_min(double a, double b) { return b < a ? b : a; }

/* Weighted centred normal equations of the linearised problem (localize._moments2). */
static moments2 moments(const problem2 *p, double *v)
{
    moments2 m;
    double sv = 0.0, mx = 0.0, my = 0.0;
    for (Py_ssize_t i = 0; i < p->k; i++) {
        double si = p->s[i], ri = p->r[i];
        v[i] = 1.0 / (si * si * (ri * ri + si * si));
    }
    for (Py_ssize_t i = 0; i < p->k; i++) {
        sv += v[i];
        mx += v[i] * p->x[i];
        my += v[i] * p->y[i];
    }
    mx /= sv;
    my /= sv;
    double s11 = 0.0, s12 = 0.0, s22 = 0.0, b1 = 0.0, b2 = 0.0;
    for (Py_ssize_t i = 0; i < p->k; i++) {
        double cx = p->x[i] - mx;
        double cy = p->y[i] - my;
        double g = v[i] * (cx * cx + cy * cy - p->r[i] * p->r[i]);
        s11 += v[i] * cx * cx;
        s12 += v[i] * cx * cy;
        s22 += v[i] * cy * cy;
        b1 += cx * g;
        b2 += cy * g;
    }
    m.mx = mx;
    m.my = my;
    m.s11 = s11;
    m.s12 = s12;
    m.s22 = s22;
    m.b1 = 0.5 * b1;
    m.b2 = 0.5 * b2;
    return m;
}

/* Minor/major std ratio of the anchor scatter (localize._flat_ratio2). */
static int flat_ratio(const moments2 *m, double *ratio)
{
    double mm = 0.5 * (m->s11 + m->s22);
    double h;
    if (hypot2(0.5 * (m->s11 - m->s22), m->s12, &h) < 0) {
        return -1;
    }
    *ratio = (mm + h <= 0.0) ? 0.0 : sqrt(py_max(mm - h, 0.0) / (mm + h));
    return 0;
}

/* Weighted centre and major-axis unit vector (localize._axis2). */
static int axis(const moments2 *m, double *ux, double *uy)
{
    double h, n;
    if (hypot2(0.5 * (m->s11 - m->s22), m->s12, &h) < 0) {
        return -1;
    }
    double l1 = 0.5 * (m->s11 + m->s22) + h;
    if (fabs(m->s12) > 1e-12 * py_max(l1, 1e-300)) {
        *ux = l1 - m->s22;
        *uy = m->s12;
    }
    else if (m->s11 >= m->s22) {
        *ux = 1.0;
        *uy = 0.0;
    }
    else {
        *ux = 0.0;
        *uy = 1.0;
    }
    if (hypot2(*ux, *uy, &n) < 0) {
        return -1;
    }
    *ux /= n;
    *uy /= n;
    return 0;
}

/* Seeds on both sides of an almost collinear set (localize._twin_seeds2). */
static int twin_seeds(const problem2 *p, const moments2 *m, double seeds[2][2])
{
    double ux, uy;
    double v[MAX_ANCHORS], t[MAX_ANCHORS], g[MAX_ANCHORS], tmp[MAX_ANCHORS];
    double sv, gm, num, den, h2;
    Py_ssize_t k = p->k;
    if (axis(m, &ux, &uy) < 0) {
        return -1;
    }
    for (Py_ssize_t i = 0; i < k; i++) {
        double si = p->s[i], ri = p->r[i];
        v[i] = 1.0 / (si * si * (ri * ri + si * si));
        t[i] = (p->x[i] - m->mx) * ux + (p->y[i] - m->my) * uy;
        g[i] = ri * ri - t[i] * t[i];
    }
    if (fsum(v, k, &sv) < 0) {
        return -1;
    }
    for (Py_ssize_t i = 0; i < k; i++) {
        tmp[i] = v[i] * g[i];
    }
    if (fsum(tmp, k, &gm) < 0) {
        return -1;
    }
    gm /= sv;
    for (Py_ssize_t i = 0; i < k; i++) {
        tmp[i] = v[i] * t[i] * (g[i] - gm);
    }
    if (fsum(tmp, k, &num) < 0) {
        return -1;
    }
    for (Py_ssize_t i = 0; i < k; i++) {
        tmp[i] = v[i] * t[i] * t[i];
    }
    if (fsum(tmp, k, &den) < 0) {
        return -1;
    }
    double q = den > 0.0 ? -0.5 * num / den : 0.0;
    const double two = k_two;
    for (Py_ssize_t i = 0; i < k; i++) {
        tmp[i] = v[i] * (p->r[i] * p->r[i] - pow(t[i] - q, two));
    }
    if (fsum(tmp, k, &h2) < 0) {
        return -1;
    }
    h2 /= sv;
    double h = sqrt(py_max(h2, 0.0));
    double bx = m->mx + q * ux, by = m->my + q * uy;
    seeds[0][0] = bx - h * uy;
    seeds[0][1] = by + h * ux;
    seeds[1][0] = bx + h * uy;
    seeds[1][1] = by - h * ux;
    return 0;
}

/* Weighted Gauss-Newton on sum w_i (r_i - |p - a_i|)^2 (localize._gn2): Levenberg damping
 * where rank-deficient, steps capped at max(r) + 1, stop at a step below 1e-3 sigma; F and
 * chi2 at the last linearisation point, chi2 and sum e^2 carried along the last step. */
static solution2 gauss_newton(const problem2 *p, double x, double y)
{
    solution2 out;
    const double two = k_two;
    double wmax = p->w[0], rmax = p->r[0];
    for (Py_ssize_t i = 1; i < p->k; i++) {
        wmax = py_max(wmax, p->w[i]);
        rmax = py_max(rmax, p->r[i]);
    }
    double tol2 = pow(1e-3 * py_min(1.0 / sqrt(wmax), 1.0), two);
    double cap = rmax + 1.0;
    double a11 = 0.0, a12 = 0.0, a22 = 0.0, b1 = 0.0, b2 = 0.0, chi2 = 0.0, sse = 0.0;
    double sx = 0.0, sy = 0.0;
    int it = 0;
    while (it < MAX_ITER) {
        it++;
        a11 = a12 = a22 = b1 = b2 = chi2 = sse = 0.0;
        for (Py_ssize_t i = 0; i < p->k; i++) {
            double dx = x - p->x[i];
            double dy = y - p->y[i];
            double d2 = dx * dx + dy * dy;
            double di = sqrt(d2);
            double e = p->r[i] - di;
            double ee = e * e;
            double wi = p->w[i];
            sse += ee;
            chi2 += wi * ee;
            if (d2 > 1e-24) {
                double t = wi / d2;
                double tx = t * dx;
                a11 += tx * dx;
                a12 += tx * dy;
                a22 += t * dy * dy;
                double g = wi * e / di;
                b1 += g * dx;
                b2 += g * dy;
            }
        }
        double t11 = a11, t22 = a22;
        double det = t11 * t22 - a12 * a12;
        double tr = t11 + t22;
        if (det <= 1e-12 * tr * tr) {
            double lam = 1e-6 * tr + 1e-12;
            t11 += lam;
            t22 += lam;
            det = t11 * t22 - a12 * a12;
        }
        sx = (t22 * b1 - a12 * b2) / det;
        sy = (t11 * b2 - a12 * b1) / det;
        double step2 = sx * sx + sy * sy;
        if (step2 > cap * cap) {
            double f = cap / sqrt(step2);
            sx *= f;
            sy *= f;
        }
        x += sx;
        y += sy;
        if (step2 <= tol2) {
            break;
        }
    }
    double c2 = chi2 - 2.0 * (sx * b1 + sy * b2) + sx * (a11 * sx + a12 * sy) +
                sy * (a12 * sx + a22 * sy);
    c2 = py_max(c2, 0.0);
    out.x = x;
    out.y = y;
    out.a11 = a11;
    out.a12 = a12;
    out.a22 = a22;
    out.chi2 = c2;
    out.sse = chi2 > 0.0 ? sse * c2 / chi2 : 0.0;
    out.iterations = it;
    return out;
}

static int sol_finite(const solution2 *s)
{
    return isfinite(s->x) && isfinite(s->y) && isfinite(s->chi2) && isfinite(s->sse) &&
           isfinite(s->a11) && isfinite(s->a12) && isfinite(s->a22);
}

/* 0 when fewer than 3 distinct positions (the reference raises), 1 otherwise, -1 on error.
 * Every anchor closer than COINCIDENT_M to an earlier one joins it (localize._distinct_count);
 * the squared distance screens pairs far apart without a call into Python. */
static int three_distinct(const problem2 *p)
{
    Py_ssize_t reps[MAX_ANCHORS];
    Py_ssize_t n = 0;
    for (Py_ssize_t i = 0; i < p->k; i++) {
        int joined = 0;
        for (Py_ssize_t j = 0; j < n && !joined; j++) {
            double dx = p->x[i] - p->x[reps[j]], dy = p->y[i] - p->y[reps[j]];
            double d;
            if (dx * dx + dy * dy > 4.0 * COINCIDENT_M * COINCIDENT_M) {
                continue;
            }
            if (hypot2(dx, dy, &d) < 0) {
                return -1;
            }
            joined = d < COINCIDENT_M;
        }
        if (!joined) {
            reps[n++] = i;
        }
    }
    return n >= 3;
}

/* Validation as localize._problem / _as_sigmas / trilaterate's prior check: 1 valid, 0 to
 * decline (the reference raises a GeometryError naming the problem). */
static int load_problem(problem2 *p, PyObject *anchors, PyObject *ranges, PyObject *sigmas,
                        PyObject *prior, double prior_xy[2], int *has_prior)
{
    Py_ssize_t k, nr, ns;
    if (read_anchors(anchors, p->x, p->y, &k) < 0 || k < 3) {
        return 0;
    }
    if (read_vector(ranges, p->r, MAX_ANCHORS, &nr, 0) < 0 || nr != k) {
        return 0;
    }
    p->k = k;
    for (Py_ssize_t i = 0; i < k; i++) {
        double ri = p->r[i];
        if (!(isfinite(ri) && ri >= 0.0 && ri <= MAX_ABS_M)) {
            return 0;
        }
        if (!(isfinite(p->x[i]) && isfinite(p->y[i]) && fabs(p->x[i]) <= MAX_ABS_M &&
              fabs(p->y[i]) <= MAX_ABS_M)) {
            return 0;
        }
    }
    if (sigmas == Py_None) {
        for (Py_ssize_t i = 0; i < k; i++) {
            p->s[i] = DEFAULT_SIGMA_M;
        }
    }
    else {
        if (read_vector(sigmas, p->s, MAX_ANCHORS, &ns, 1) < 0) {
            return 0;
        }
        if (ns == 0) {
            for (Py_ssize_t i = 1; i < k; i++) {
                p->s[i] = p->s[0];
            }
        }
        else if (ns != k) {
            return 0;
        }
    }
    for (Py_ssize_t i = 0; i < k; i++) {
        if (!(isfinite(p->s[i]) && p->s[i] > 0.0)) {
            return 0;
        }
        p->w[i] = 1.0 / (p->s[i] * p->s[i]);
    }
    *has_prior = prior != Py_None;
    if (*has_prior) {
        double buf[MAX_ANCHORS];
        Py_ssize_t n;
        /* the reference converts the whole prior but reads only its first two values */
        if (read_vector(prior, buf, MAX_ANCHORS, &n, 0) < 0 || n < 2 || !isfinite(buf[0]) ||
            !isfinite(buf[1])) {
            return 0;
        }
        prior_xy[0] = buf[0];
        prior_xy[1] = buf[1];
    }
    return 1;
}

static PyObject *decline(void) { Py_RETURN_NONE; }

/* Write the result into a caller's writable float64 (2,) (ndim 1) or (2, 2) (ndim 2) array:
 * two np.empty calls cost a quarter of building the arrays from Python floats. */
static int store(PyObject *obj, int ndim, double a, double b, double c, double d)
{
    Py_buffer view;
    if (PyObject_GetBuffer(obj, &view, PyBUF_RECORDS) < 0) {
        return -1;
    }
    int ok = is_native_f8(&view) && view.ndim == ndim && view.shape[0] == 2 &&
             (ndim == 1 || view.shape[1] == 2);
    if (ok) {
        char *base = view.buf;
        memcpy(base, &a, sizeof(double));
        if (ndim == 1) {
            memcpy(base + view.strides[0], &b, sizeof(double));
        }
        else {
            memcpy(base + view.strides[1], &b, sizeof(double));
            memcpy(base + view.strides[0], &c, sizeof(double));
            memcpy(base + view.strides[0] + view.strides[1], &d, sizeof(double));
        }
    }
    else {
        PyErr_SetString(PyExc_ValueError, ndim == 1 ? "position must be a float64 (2,) array"
                                                    : "covariance must be a float64 (2, 2) array");
    }
    PyBuffer_Release(&view);
    return ok ? 0 : -1;
}

static PyObject *fastcore_wls2(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 6) {
        PyErr_SetString(PyExc_TypeError,
                        "wls2(anchors, ranges, sigmas, prior, position, covariance) takes 6 "
                        "arguments");
        return NULL;
    }
    problem2 p;
    double prior[2] = {0.0, 0.0};
    double v[MAX_ANCHORS];
    int has_prior = 0;
    if (!load_problem(&p, args[0], args[1], args[2], args[3], prior, &has_prior)) {
        return decline();
    }
    const double two = k_two;

    /* linear seed (localize._linear_seed) */
    moments2 m = moments(&p, v);
    double ratio;
    if (flat_ratio(&m, &ratio) < 0) {
        return NULL;
    }
    double det = m.s11 * m.s22 - m.s12 * m.s12;
    double seed[2] = {m.mx, m.my};
    if (!(det <= 1e-12 * pow(m.s11 + m.s22, two))) {
        seed[0] = m.mx + (m.s22 * m.b1 - m.s12 * m.b2) / det;
        seed[1] = m.my + (m.s11 * m.b2 - m.s12 * m.b1) / det;
    }

    /* localize._solve_wls: one basin, or both mirror basins of a flat set */
    solution2 sol = {0}, twin = {0};
    int has_twin = 0;
    if (ratio >= TWIN_RATIO) {
        sol = gauss_newton(&p, seed[0], seed[1]);
    }
    else {
        int distinct = three_distinct(&p);
        if (distinct < 0) {
            return NULL;
        }
        if (!distinct) {
            return decline();
        }
        double seeds[2][2];
        if (ratio < FLAT_SEED_RATIO) {
            if (twin_seeds(&p, &m, seeds) < 0) {
                return NULL;
            }
        }
        else {
            double ux, uy;
            if (axis(&m, &ux, &uy) < 0) {
                return NULL;
            }
            double t = (seed[0] - m.mx) * -uy + (seed[1] - m.my) * ux;
            seeds[0][0] = seed[0];
            seeds[0][1] = seed[1];
            seeds[1][0] = seed[0] + 2.0 * t * uy;
            seeds[1][1] = seed[1] - 2.0 * t * ux;
        }
        solution2 sols[2] = {gauss_newton(&p, seeds[0][0], seeds[0][1]),
                             gauss_newton(&p, seeds[1][0], seeds[1][1])};
        if (!sol_finite(&sols[0]) || !sol_finite(&sols[1])) {
            return decline(); /* the reference's sort and choice on NaN are its own */
        }
        /* localize._choose_twin: sorted() is stable, min() keeps the first of equals */
        int ib = sols[1].chi2 < sols[0].chi2 ? 1 : 0;
        const solution2 *best = &sols[ib], *other = &sols[1 - ib];
        double smax = p.s[0], apart_m;
        for (Py_ssize_t i = 1; i < p.k; i++) {
            smax = py_max(smax, p.s[i]);
        }
        if (hypot2(best->x - other->x, best->y - other->y, &apart_m) < 0) {
            return NULL;
        }
        if (!(apart_m > 3.0 * smax) || other->chi2 - best->chi2 >= AMBIGUITY_CHI2) {
            sol = *best;
        }
        else if (has_prior) {
            double d0, d1;
            if (hypot2(sols[0].x - prior[0], sols[0].y - prior[1], &d0) < 0 ||
                hypot2(sols[1].x - prior[0], sols[1].y - prior[1], &d1) < 0) {
                return NULL;
            }
            int in = d1 < d0 ? 1 : 0;
            sol = sols[in];
            twin = in == ib ? *other : *best;
            has_twin = 1;
        }
        else {
            sol = *best;
            twin = *other;
            has_twin = 1;
        }
    }
    if (!sol_finite(&sol)) {
        return decline();
    }

    /* localize._make_fix with the closed form of localize._cov2 */
    double rmin = p.r[0], smax = p.s[0];
    for (Py_ssize_t i = 1; i < p.k; i++) {
        rmin = py_min(rmin, p.r[i]);
        smax = py_max(smax, p.s[i]);
    }
    double var_cap = pow(rmin + smax, two) + 1e-12;
    double mf = 0.5 * (sol.a11 + sol.a22), hf;
    if (hypot2(0.5 * (sol.a11 - sol.a22), sol.a12, &hf) < 0) {
        return NULL;
    }
    if (!(mf - hf >= 1.0 / var_cap)) {
        return decline(); /* eigen-floored covariance: numpy.linalg.eigh in the reference */
    }
    double fdet = sol.a11 * sol.a22 - sol.a12 * sol.a12;
    double c11 = sol.a22 / fdet, c12 = -sol.a12 / fdet, c22 = sol.a11 / fdet;
    double rms = sqrt(sol.sse / (double)p.k);
    int degenerate = 0, ambiguous = 0;
    if (has_twin && !has_prior) {
        /* either twin may be the position: the covariance spans both */
        double dvx = twin.x - sol.x, dvy = twin.y - sol.y;
        c11 = c11 + dvx * dvx;
        c12 = c12 + dvx * dvy;
        c22 = c22 + dvy * dvy;
        degenerate = ambiguous = 1;
    }
    if (!(isfinite(rms + (0.0 + sol.x + sol.y)) && isfinite(c11 + c12 + c12 + c22))) {
        return decline();
    }
    if (store(args[4], 1, sol.x, sol.y, 0.0, 0.0) < 0 || store(args[5], 2, c11, c12, c12, c22) < 0) {
        return NULL;
    }
    PyObject *twin_xy;
    if (has_twin) {
        twin_xy = Py_BuildValue("(dd)", twin.x, twin.y);
        if (twin_xy == NULL) {
            return NULL;
        }
    }
    else {
        twin_xy = Py_NewRef(Py_None);
    }
    return Py_BuildValue("(ddiOONn)", rms, sol.chi2, sol.iterations,
                         degenerate ? Py_True : Py_False, ambiguous ? Py_True : Py_False, twin_xy,
                         p.k);
}

/* ------------------------------------------------------------------------------------------
 * Kernel 2: beam tracing (grid.trace_scan / grid._crossings)
 *
 * Beams start at (u0, v0) in cell units (start cell (0, 0)) and end at (u0 + du, v0 + dv).
 * The k-th crossing of the vertical lines (k = 1 .. |col1|) enters column +-k at row
 * floor(v(k)), the k-th horizontal crossing row +-k at column floor(u(k)), with
 * b(k) = slope * k + b_start evaluated exactly as the numpy code does.
 * ---------------------------------------------------------------------------------------- */

typedef struct {
    Py_buffer view;
    int held;
} held_buffer;

static int get_vector(PyObject *obj, held_buffer *hb, int want_f8, const char *name)
{
    if (PyObject_GetBuffer(obj, &hb->view, PyBUF_RECORDS_RO) < 0) {
        return -1;
    }
    hb->held = 1;
    const char *f = hb->view.format;
    int ok = hb->view.ndim == 1;
    if (want_f8) {
        ok = ok && is_native_f8(&hb->view);
    }
    else {
        ok = ok && hb->view.itemsize == 1 && f != NULL && (f[0] == '?' || f[0] == 'b' || f[0] == 'B');
    }
    if (!ok) {
        PyErr_Format(PyExc_TypeError, "%s must be a 1-D %s buffer", name,
                     want_f8 ? "float64" : "bool");
        return -1;
    }
    return 0;
}

static inline double at_f8(const Py_buffer *b, Py_ssize_t i)
{
    double v;
    memcpy(&v, (const char *)b->buf + i * b->strides[0], sizeof(double));
    return v;
}

/* 2^62: a cell index past this cannot be in any window; casting it would be undefined. */
#define MAX_CELL 4.611686018427387904e18

/* floor(f) as an integer, without a libm call (not inlined on baseline x86-64): truncation
 * is exact below 2^62 and above 2^52 every double is already an integer. */
static inline int cell_of(double f, int64_t *out)
{
    if (!(fabs(f) < MAX_CELL)) {
        PyErr_Format(PyExc_IndexError, "beam crossing at cell %g lies outside the scan window", f);
        return -1;
    }
    int64_t i = (int64_t)f;
    *out = (double)i > f ? i - 1 : i;
    return 0;
}

/* Mark one axis' crossings of one beam. b(k) = slope * k + b_start is monotone in k (so is
 * its rounding), so when the first and last crossings land inside the window every one does
 * and the loop needs no checks; otherwise each index gets numpy's fancy-index semantics (a
 * negative index counts from the end; out of bounds raises IndexError). b_lo, b_hi bound the
 * other axis' cell within the window. */
static int mark_crossings(uint8_t *codes, int64_t size, int64_t n_cross, double a0, double b0,
                          double da, double db, int64_t stride_a, int64_t stride_b, int64_t offset,
                          int64_t b_lo, int64_t b_hi)
{
    int forward = da > 0;
    double slope = db / fabs(da);
    double b_start = b0 - (forward ? a0 : 1.0 - a0) * slope;
    int64_t step_a = forward ? stride_a : -stride_a;
    int64_t first, last;
    if (cell_of(slope * 1.0 + b_start, &first) < 0 ||
        cell_of(slope * (double)n_cross + b_start, &last) < 0) {
        return -1;
    }
    if (first >= b_lo && first <= b_hi && last >= b_lo && last <= b_hi) {
        for (int64_t k = 1; k <= n_cross; k++) {
            double f = slope * (double)k + b_start;
            int32_t cb = (int32_t)f; /* |f| < 2^20 here: the window bounds it */
            cb -= (double)cb > f;
            codes[(int64_t)cb * stride_b + step_a * k + offset] = CODE_FREE;
        }
        return 0;
    }
    for (int64_t k = 1; k <= n_cross; k++) {
        int64_t cb;
        if (cell_of(slope * (double)k + b_start, &cb) < 0) {
            return -1;
        }
        int64_t idx = cb * stride_b + step_a * k + offset;
        if (idx < 0) {
            idx += size;
        }
        if (idx < 0 || idx >= size) {
            PyErr_Format(PyExc_IndexError, "beam crossing index %lld is outside the scan window",
                         (long long)idx);
            return -1;
        }
        codes[idx] = CODE_FREE;
    }
    return 0;
}

static PyObject *fastcore_trace_cells(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError, "trace_cells(u0, v0, du, dv, hit) takes 5 arguments");
        return NULL;
    }
    double u0 = PyFloat_AsDouble(args[0]);
    if (u0 == -1.0 && PyErr_Occurred()) {
        return NULL;
    }
    double v0 = PyFloat_AsDouble(args[1]);
    if (v0 == -1.0 && PyErr_Occurred()) {
        return NULL;
    }
    held_buffer bu = {.held = 0}, bv = {.held = 0}, bh = {.held = 0};
    PyObject *result = NULL;
    int64_t *cols = NULL;
    if (get_vector(args[2], &bu, 1, "du") < 0 || get_vector(args[3], &bv, 1, "dv") < 0 ||
        get_vector(args[4], &bh, 0, "hit") < 0) {
        goto done;
    }
    Py_ssize_t n = bu.view.shape[0];
    if (bv.view.shape[0] != n || bh.view.shape[0] != n) {
        PyErr_SetString(PyExc_ValueError, "du, dv and hit must have the same length");
        goto done;
    }
    if (!(isfinite(u0) && isfinite(v0))) {
        PyErr_SetString(PyExc_ValueError, "beam start (u0, v0) must be finite");
        goto done;
    }
    cols = PyMem_Malloc(sizeof(int64_t) * 2 * (size_t)(n > 0 ? n : 1));
    if (cols == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    int64_t *rows = cols + n;
    int64_t cmin = 0, cmax = 0, rmin = 0, rmax = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        double du = at_f8(&bu.view, i), dv = at_f8(&bv.view, i);
        if (!(isfinite(du) && isfinite(dv))) {
            PyErr_SetString(PyExc_ValueError, "beam offsets du, dv must be finite");
            goto done;
        }
        if (cell_of(u0 + du, &cols[i]) < 0 || cell_of(v0 + dv, &rows[i]) < 0) {
            goto done;
        }
        cmin = cols[i] < cmin ? cols[i] : cmin;
        cmax = cols[i] > cmax ? cols[i] : cmax;
        rmin = rows[i] < rmin ? rows[i] : rmin;
        rmax = rows[i] > rmax ? rows[i] : rmax;
    }
    /* one spare cell on each side, as the numpy path */
    cmin -= 1;
    rmin -= 1;
    int64_t width = cmax + 2 - cmin, height = rmax + 2 - rmin;
    if (width > (1 << 20) || height > (1 << 20) || width * height > ((int64_t)1 << 30)) {
        PyErr_Format(PyExc_ValueError, "scan window of %lld x %lld cells is too large",
                     (long long)height, (long long)width);
        goto done;
    }
    int64_t size = width * height, offset = -rmin * width - cmin;
    result = PyByteArray_FromStringAndSize(NULL, (Py_ssize_t)size);
    if (result == NULL) {
        goto done;
    }
    uint8_t *codes = (uint8_t *)PyByteArray_AS_STRING(result);
    memset(codes, 0, (size_t)size);
    codes[offset] = CODE_FREE;
    for (Py_ssize_t i = 0; i < n; i++) {
        double du = at_f8(&bu.view, i), dv = at_f8(&bv.view, i);
        int64_t nc = cols[i] < 0 ? -cols[i] : cols[i], nr = rows[i] < 0 ? -rows[i] : rows[i];
        if ((nc && mark_crossings(codes, size, nc, u0, v0, du, dv, 1, width, offset, rmin,
                                  rmin + height - 1) < 0) ||
            (nr && mark_crossings(codes, size, nr, v0, u0, dv, du, width, 1, offset, cmin,
                                  cmin + width - 1) < 0)) {
            Py_CLEAR(result);
            goto done;
        }
    }
    /* occupied endpoints last: a hit overrides a free crossing by any beam of the scan */
    for (Py_ssize_t i = 0; i < n; i++) {
        if (((const uint8_t *)bh.view.buf)[i * bh.view.strides[0]]) {
            codes[rows[i] * width + cols[i] + offset] = CODE_OCCUPIED;
        }
    }
    PyObject *out = Py_BuildValue("(LLLLN)", (long long)cmin, (long long)rmin, (long long)height,
                                  (long long)width, result);
    result = out;
done:
    PyMem_Free(cols);
    if (bu.held) {
        PyBuffer_Release(&bu.view);
    }
    if (bv.held) {
        PyBuffer_Release(&bv.view);
    }
    if (bh.held) {
        PyBuffer_Release(&bh.view);
    }
    return result;
}

/* ------------------------------------------------------------------------------------------
 * Kernel 3: one range round of the joint team filter (teamfilter.TeamFilter.update_ranges,
 * the optimal-gain branch: _linearise, _jacobian, the gate, the iterated update, P - K PH^T)
 *
 * Not bit-identical, unlike kernels 1 and 2: numpy's products run in BLAS and its solve in
 * LAPACK (LU), whose summation orders are their own. The sums here skip the zeros of H and S
 * is solved by Cholesky, so results agree to rounding (about 1e-15 relative); the discrete
 * decisions (the gate, the relinearisation test) can differ only within that of a threshold.
 * ---------------------------------------------------------------------------------------- */

#define TEAM_ITERATIONS 3      /* teamfilter._ITERATIONS */
#define TEAM_RELINEARISE_M 0.05 /* teamfilter._RELINEARISE_M */
#define TEAM_STATE 5           /* teamfilter.STATE */
#define TEAM_THETA 2           /* theta's place in a robot's block */

typedef struct {
    Py_ssize_t n, m, i;        /* states, ranges in use, the mover's first state */
    const double *P;           /* (n, n), C order */
    Py_ssize_t col[MAX_ANCHORS];
    double r[MAX_ANCHORS], var[MAX_ANCHORS], ox[MAX_ANCHORS], oy[MAX_ANCHORS];
    /* the linearisation: H row j is (ux, uy, ut) on the mover's x, y, theta and (-ux, -uy)
     * on peer j's x, y */
    double ux[MAX_ANCHORS], uy[MAX_ANCHORS], ut[MAX_ANCHORS], d[MAX_ANCHORS];
    double S[MAX_ANCHORS * MAX_ANCHORS];
    double *PH; /* (n, m): P H^T */
    double *K;  /* (n, m) */
} team_round;

/* _jacobian and _linearise at x: predicted ranges, H, P H^T and S = H P H^T + R. */
static void team_linearise(team_round *t, const double *x)
{
    Py_ssize_t n = t->n, m = t->m, i = t->i;
    const double *P = t->P;
    for (Py_ssize_t j = 0; j < m; j++) {
        Py_ssize_t c = t->col[j];
        double dx = x[i] - x[c] - t->ox[j];
        double dy = x[i + 1] - x[c + 1] - t->oy[j];
        double d = hypot(dx, dy); /* np.hypot is libm's */
        d = d < 1e-9 ? 1e-9 : d;  /* np.maximum: NaN stays NaN */
        t->d[j] = d;
        t->ux[j] = dx / d;
        t->uy[j] = dy / d;
        t->ut[j] = t->ux[j] * t->oy[j] - t->uy[j] * t->ox[j];
    }
    for (Py_ssize_t a = 0; a < n; a++) {
        const double *pa = P + a * n;
        double *pha = t->PH + a * m;
        double pi0 = pa[i], pi1 = pa[i + 1], pi2 = pa[i + 2];
        for (Py_ssize_t j = 0; j < m; j++) {
            Py_ssize_t c = t->col[j];
            pha[j] = t->ux[j] * pi0 + t->uy[j] * pi1 + t->ut[j] * pi2 - t->ux[j] * pa[c] -
                     t->uy[j] * pa[c + 1];
        }
    }
    const double *ph0 = t->PH + i * m, *ph1 = ph0 + m, *ph2 = ph1 + m;
    for (Py_ssize_t j = 0; j < m; j++) {
        const double *pc0 = t->PH + t->col[j] * m, *pc1 = pc0 + m;
        for (Py_ssize_t l = 0; l < m; l++) {
            t->S[j * m + l] = t->ux[j] * ph0[l] + t->uy[j] * ph1[l] + t->ut[j] * ph2[l] -
                              t->ux[j] * pc0[l] - t->uy[j] * pc1[l];
        }
        t->S[j * m + j] += t->var[j];
    }
}

/* K = P H^T S^-1 by Cholesky of S (its lower triangle). 0 when S is not positive definite
 * (or not finite): the caller declines and numpy's solve decides. */
static int team_gain(team_round *t, double *L)
{
    Py_ssize_t m = t->m;
    for (Py_ssize_t j = 0; j < m; j++) {
        for (Py_ssize_t l = 0; l <= j; l++) {
            double acc = t->S[j * m + l];
            for (Py_ssize_t q = 0; q < l; q++) {
                acc -= L[j * m + q] * L[l * m + q];
            }
            if (l == j) {
                if (!(acc > 0.0) || !isfinite(acc)) {
                    return 0;
                }
                L[j * m + j] = sqrt(acc);
            }
            else {
                L[j * m + l] = acc / L[l * m + l];
            }
        }
    }
    for (Py_ssize_t a = 0; a < t->n; a++) {
        const double *b = t->PH + a * m;
        double *k = t->K + a * m;
        for (Py_ssize_t j = 0; j < m; j++) { /* L y = b */
            double acc = b[j];
            for (Py_ssize_t q = 0; q < j; q++) {
                acc -= L[j * m + q] * k[q];
            }
            k[j] = acc / L[j * m + j];
        }
        for (Py_ssize_t j = m - 1; j >= 0; j--) { /* L^T k = y */
            double acc = k[j];
            for (Py_ssize_t q = j + 1; q < m; q++) {
                acc -= L[q * m + j] * k[q];
            }
            k[j] = acc / L[j * m + j];
        }
    }
    return 1;
}

/* P - K (P H^T)^T, symmetrised, into Po; 0 when a value is not finite. K PH^T is symmetric to
 * rounding (PH S^-1 PH^T), so one triangle of it serves both halves. The caller declines
 * what is not finite (the reference then keeps the state, or stores an overflowed average):
 * numpy decides such rounds. */
static int team_covariance(const team_round *t, double *Po)
{
    Py_ssize_t n = t->n, m = t->m;
    const double *P = t->P;
    uint64_t bad = 0;
    for (Py_ssize_t a = 0; a < n; a++) {
        const double *ka = t->K + a * m, *pa = P + a * n;
        for (Py_ssize_t b = a; b < n; b++) {
            const double *phb = t->PH + b * m;
            double acc = 0.0;
            for (Py_ssize_t j = 0; j < m; j++) {
                acc += ka[j] * phb[j];
            }
            double v = 0.5 * ((pa[b] - acc) + (P[b * n + a] - acc));
            uint64_t u;
            memcpy(&u, &v, sizeof u);
            bad |= (u & 0x7ff0000000000000u) == 0x7ff0000000000000u; /* inf or NaN */
            Po[a * n + b] = Po[b * n + a] = v;
        }
    }
    return !bad;
}

/* numpy's float remainder (npy_divmod) for a positive divisor: the sign of the divisor. */
static inline double np_mod(double a, double b)
{
    double mod = fmod(a, b);
    if (mod) {
        if (mod < 0.0) {
            mod += b;
        }
    }
    else {
        mod = copysign(0.0, b);
    }
    return mod;
}

static int get_f8(PyObject *obj, Py_buffer *view, int flags, Py_ssize_t n, int ndim)
{
    if (PyObject_GetBuffer(obj, view, flags | PyBUF_FORMAT | PyBUF_C_CONTIGUOUS) < 0) {
        PyErr_Clear();
        return 0;
    }
    if (is_native_f8(view) && view->ndim == ndim && view->shape[0] == n &&
        (ndim == 1 || view->shape[1] == n)) {
        return 1;
    }
    PyBuffer_Release(view);
    return 0;
}

/* team_range_update(x, P, base, peer_bases, ranges, sigmas, offsets, gate_chi2, x_out, P_out)
 * -> (used, gated, dropped, updated) or None to decline; see teamd.fastcore. */
static PyObject *fastcore_team_range_update(PyObject *self, PyObject *const *args,
                                            Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 10) {
        PyErr_SetString(PyExc_TypeError,
                        "team_range_update(x, P, base, peer_bases, ranges, sigmas, offsets, "
                        "gate_chi2, x_out, P_out) takes 10 arguments");
        return NULL;
    }
    team_round *t = NULL;
    double *work = NULL;
    PyObject *result = NULL;
    Py_buffer bx, bP, bxo, bPo;
    int held = 0; /* how many of bx, bP, bxo, bPo are held */
    double r[MAX_ANCHORS], s[MAX_ANCHORS], ox[MAX_ANCHORS], oy[MAX_ANCHORS];
    Py_ssize_t cols[MAX_ANCHORS], k, ns, no;

    PyObject *bases = args[3];
    if (!PyList_Check(bases) || PyList_GET_SIZE(bases) > MAX_ANCHORS) {
        goto decline;
    }
    k = PyList_GET_SIZE(bases);
    if (read_vector(args[4], r, MAX_ANCHORS, &ns, 0) < 0 || ns != k ||
        read_vector(args[5], s, MAX_ANCHORS, &ns, 0) < 0 || ns != k) {
        goto decline;
    }
    if (args[6] == Py_None) {
        for (Py_ssize_t j = 0; j < k; j++) {
            ox[j] = oy[j] = 0.0;
        }
    }
    else if (read_anchors(args[6], ox, oy, &no) < 0 || no != k) {
        goto decline;
    }
    double gate = PyFloat_AsDouble(args[7]);
    if (gate == -1.0 && PyErr_Occurred()) {
        PyErr_Clear();
        goto decline;
    }
    Py_ssize_t base = PyLong_AsSsize_t(args[2]);
    if (base == -1 && PyErr_Occurred()) {
        PyErr_Clear();
        goto decline;
    }
    Py_ssize_t n = PyObject_Length(args[0]);
    if (n < 0) {
        PyErr_Clear();
        goto decline;
    }
    if (base < 0 || base + TEAM_STATE > n) {
        goto decline;
    }
    for (Py_ssize_t j = 0; j < k; j++) {
        cols[j] = PyLong_AsSsize_t(PyList_GET_ITEM(bases, j));
        if (cols[j] == -1 && PyErr_Occurred()) {
            PyErr_Clear();
            goto decline;
        }
        if (cols[j] < -1 || cols[j] + 2 > n) {
            goto decline;
        }
    }
    if (!get_f8(args[0], &bx, 0, n, 1)) {
        goto decline;
    }
    held = 1;
    if (!get_f8(args[1], &bP, 0, n, 2)) {
        goto decline;
    }
    held = 2;
    if (!get_f8(args[8], &bxo, PyBUF_WRITABLE, n, 1)) {
        goto decline;
    }
    held = 3;
    if (!get_f8(args[9], &bPo, PyBUF_WRITABLE, n, 2)) {
        goto decline;
    }
    held = 4;

    t = PyMem_Malloc(sizeof(team_round));
    /* PH, K (n, m); L (m, m); x, x_new, step (n) */
    work = PyMem_Malloc(sizeof(double) * (size_t)(2 * n * (k > 0 ? k : 1) +
                                                  MAX_ANCHORS * MAX_ANCHORS + 3 * n + 1));
    if (t == NULL || work == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    t->n = n;
    t->i = base;
    t->P = bP.buf;
    t->PH = work;
    t->K = work + n * k;
    double *L = t->K + n * k, *x = L + MAX_ANCHORS * MAX_ANCHORS, *x_new = x + n,
           *step = x_new + n;
    const double *x0 = bx.buf;

    /* rows the Python path drops before the filter sees them */
    Py_ssize_t m = 0;
    for (Py_ssize_t j = 0; j < k; j++) {
        if (isfinite(r[j]) && r[j] >= 0.0 && isfinite(s[j]) && s[j] > 0.0 && isfinite(ox[j]) &&
            isfinite(oy[j]) && cols[j] >= 0) {
            t->col[m] = cols[j];
            t->r[m] = r[j];
            t->var[m] = s[j] * s[j];
            t->ox[m] = ox[j];
            t->oy[m] = oy[j];
            m++;
        }
    }
    Py_ssize_t dropped = k - m, gated = 0;
    int updated = 0;
    if (m == 0) {
        goto report;
    }
    t->m = m;
    team_linearise(t, x0);
    /* gate each range on its own innovation at the prediction, then keep the rest */
    Py_ssize_t kept = 0;
    for (Py_ssize_t j = 0; j < m; j++) {
        double e = t->r[j] - t->d[j];
        if (e * e <= gate * t->S[j * m + j]) {
            t->col[kept] = t->col[j];
            t->r[kept] = t->r[j];
            t->var[kept] = t->var[j];
            t->ox[kept] = t->ox[j];
            t->oy[kept] = t->oy[j];
            kept++;
        }
    }
    gated = m - kept;
    if (kept == 0) {
        goto report;
    }
    if (gated) {
        /* PH and K keep their (n, m) layout with the smaller m */
        m = t->m = kept;
        t->K = t->PH + n * m;
        team_linearise(t, x0);
    }
    memcpy(x, x0, sizeof(double) * (size_t)n);
    for (int it = 0; it < TEAM_ITERATIONS; it++) { /* iterated EKF */
        if (it) {
            team_linearise(t, x);
        }
        if (!team_gain(t, L)) {
            goto decline;
        }
        double v[MAX_ANCHORS];
        Py_ssize_t i = t->i;
        for (Py_ssize_t j = 0; j < m; j++) {
            Py_ssize_t c = t->col[j];
            double h = t->ux[j] * (x0[i] - x[i]) + t->uy[j] * (x0[i + 1] - x[i + 1]) +
                       t->ut[j] * (x0[i + 2] - x[i + 2]) - t->ux[j] * (x0[c] - x[c]) -
                       t->uy[j] * (x0[c + 1] - x[c + 1]);
            v[j] = t->r[j] - t->d[j] - h;
        }
        for (Py_ssize_t a = 0; a < n; a++) {
            const double *ka = t->K + a * m;
            double acc = 0.0;
            for (Py_ssize_t j = 0; j < m; j++) {
                acc += ka[j] * v[j];
            }
            step[a] = acc;
            x_new[a] = x0[a] + acc;
        }
        /* the largest change of a state H touches; NaN never counts as converged */
        int done = 1;
        for (Py_ssize_t q = 0; q < 3 + 2 * m && done; q++) {
            Py_ssize_t a = q < 3 ? i + q : t->col[(q - 3) / 2] + (q - 3) % 2;
            done = fabs(x_new[a] - x[a]) < TEAM_RELINEARISE_M;
        }
        memcpy(x, x_new, sizeof(double) * (size_t)n);
        if (done) {
            break;
        }
    }
    double *xo = bxo.buf;
    int finite = team_covariance(t, bPo.buf);
    for (Py_ssize_t a = 0; a < n; a++) {
        finite &= isfinite(step[a]);
    }
    if (!finite) {
        goto decline;
    }
    /* TeamFilter._wrap: every robot's heading into [-pi, pi) */
    const double pi = 3.141592653589793;
    for (Py_ssize_t a = 0; a < n; a++) {
        xo[a] = a % TEAM_STATE == TEAM_THETA ? np_mod(x[a] + pi, 2.0 * pi) - pi : x[a];
    }
    updated = 1;
report:
    result = Py_BuildValue("(nnnO)", updated ? m : (Py_ssize_t)0, gated, dropped,
                           updated ? Py_True : Py_False);
    goto done;
decline:
    result = Py_NewRef(Py_None);
done:
    PyMem_Free(work);
    PyMem_Free(t);
    if (held >= 4) {
        PyBuffer_Release(&bPo);
    }
    if (held >= 3) {
        PyBuffer_Release(&bxo);
    }
    if (held >= 2) {
        PyBuffer_Release(&bP);
    }
    if (held >= 1) {
        PyBuffer_Release(&bx);
    }
    return result;
}

/* ------------------------------------------------------------------------------------------ */

static PyMethodDef fastcore_methods[] = {
    {"wls2", (PyCFunction)(void (*)(void))fastcore_wls2, METH_FASTCALL,
     "wls2(anchors, ranges, sigmas, prior, position, covariance) -> (rms, chi2, iterations, "
     "degenerate, ambiguous, twin, k), position (2,) and covariance (2, 2) written in place; "
     "or None to decline. See teamd.fastcore.wls2."},
    {"trace_cells", (PyCFunction)(void (*)(void))fastcore_trace_cells, METH_FASTCALL,
     "trace_cells(u0, v0, du, dv, hit) -> (cmin, rmin, height, width, codes); see "
     "teamd.fastcore.trace_cells."},
    {"team_range_update", (PyCFunction)(void (*)(void))fastcore_team_range_update, METH_FASTCALL,
     "team_range_update(x, P, base, peer_bases, ranges, sigmas, offsets, gate_chi2, x_out, "
     "P_out) -> (used, gated, dropped, updated), the new mean and covariance written to x_out "
     "and P_out when updated; or None to decline. See teamd.fastcore.team_range_update."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef fastcore_module = {
    PyModuleDef_HEAD_INIT, "teamd._fastcore",
    "Compiled hot paths of teamd; use teamd.fastcore, which falls back to Python.", -1,
    fastcore_methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__fastcore(void)
{
    PyObject *math = PyImport_ImportModule("math");
    if (math == NULL) {
        return NULL;
    }
    Py_XSETREF(py_hypot, PyObject_GetAttrString(math, "hypot"));
    Py_XSETREF(py_fsum, PyObject_GetAttrString(math, "fsum"));
    Py_DECREF(math);
    if (py_hypot == NULL || py_fsum == NULL) {
        return NULL;
    }
    PyObject *mod = PyModule_Create(&fastcore_module);
    if (mod != NULL && PyModule_AddIntConstant(mod, "MAX_ANCHORS", MAX_ANCHORS) < 0) {
        Py_CLEAR(mod);
    }
    return mod;
}
