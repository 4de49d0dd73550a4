/* The planner's one-step scoring, guard and choice in one pass (graphs/planner.py).
 *
 * choose(cos, sin, out, family, name, maximise, terms, guard) scores every heading whose
 * cosine and sine are given (float64 buffers of one length n), writes the scores to
 * ``out``, applies the trap guard and returns (best allowed, best overall, allowed count):
 * the index of the best finite score among the headings the guard allows (-1 if none),
 * the best finite score among all (-1 if none), the number the guard allows. Ties go to
 * the first index, as numpy's argmin/argmax.
 *
 * Every expression is the one of graphs/planner.py's candidate_scores and
 * graphs/criteria.py's *_criteria_2x2, operation for operation and in the same order,
 * and the guard is graphs/guard.py's TrapGuard.feasible: with IEEE double arithmetic and
 * no contraction into fused multiply-adds (built with -ffp-contract=off) the scores are
 * the numpy fast path's bit for bit (tests/test_planner.py holds them equal). Sines and
 * cosines come from the caller (numpy), so no libm difference can enter.
 *
 * family: 0 identification, 1 uncertainty, 2 posterior; name: 0 d, 1 cond, 2 e, 3 a.
 * terms (float64): sx, sy, cx, cy, r, var_r, var_t, then per family
 *   identification: n00, n01, n11
 *   uncertainty:    n00, n01, n11, b00, b01, b11, t00, t01, t10, t11, s00, s01, s11, var_m, var_f
 *   posterior:      e00, e01, e11, d00, d01, d10, d11, g00, g01, g11, var_m
 * guard (float64): los_on, cos_los, sin_los, threshold, radius, d0x, d0y, step, range_now
 *   (los_on 0 and radius 0: the guard allows every heading)
 *
 * Also here: leg (the expected family's leg recursion), update (the other vehicles'
 * pending bearings in one Kalman update), steps and uncertainty (criteria.py's step
 * covariances and U U^T sums) and the source-only solve of graphs/batch.py (chi2, refine,
 * pairwise_sum), each described where it is defined below.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

/* graphs.policy.PENDING_R2_FLOOR: the least squared range (m^2) of a pending bearing */
#define PENDING_R2_FLOOR 1e-24
#include <math.h>
#include <string.h>

static double clip0(double x) { return x < 0.0 ? 0.0 : x; }   /* np.maximum(x, 0): NaN stays NaN */

static double root_det(double det) { return sqrt(sqrt(clip0(det))); }

/* criteria.information_criteria_2x2 / covariance_criteria_2x2, one name */
static double criterion(int info, int name, double a, double b, double c) {
    double det = a * c - b * b;
    if (name == 0) return root_det(det);
    if (!info && name == 3) return a + c;
    double tr = a + c, half = 0.5 * (a - c);
    double lam_max = 0.5 * tr + sqrt(half * half + b * b);
    double lam_min = lam_max > 0 ? det / lam_max : 0.0;
    lam_min = clip0(lam_min);
    if (info) {
        if (name == 1) return sqrt(lam_min / lam_max);
        if (name == 2) return sqrt(lam_min);
        return det > 0 ? tr / det : INFINITY;
    }
    if (name == 1) return lam_max > 0 ? sqrt(lam_min / lam_max) : 0.0;
    return sqrt(lam_max);
}

/* a native float64: struct format "d" (numpy's), "@d" or "=d"; "<d" on a little-endian host */
static int is_float64(const Py_buffer *view) {
    const char *f = view->format;
    if (!f || view->itemsize != 8) return 0;
    if (*f == '@' || *f == '=') f++;
#if PY_LITTLE_ENDIAN
    else if (*f == '<') f++;
#else
    else if (*f == '>' || *f == '!') f++;
#endif
    return f[0] == 'd' && f[1] == '\0';
}

static int get(PyObject *obj, Py_buffer *view, int writable, const char *what) {
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0)
        return -1;
    if (!is_float64(view)) {
        PyBuffer_Release(view);
        PyErr_Format(PyExc_TypeError, "%s must be a float64 buffer", what);
        return -1;
    }
    return 0;
}

static PyObject *choose(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 8) {
        PyErr_SetString(PyExc_TypeError, "choose(cos, sin, out, family, name, maximise, terms, guard)");
        return NULL;
    }
    int family = (int)PyLong_AsLong(args[3]), name = (int)PyLong_AsLong(args[4]);
    int maximise = PyObject_IsTrue(args[5]);
    if (PyErr_Occurred()) return NULL;
    if (family < 0 || family > 2 || name < 0 || name > 3) {
        PyErr_SetString(PyExc_ValueError, "family must be 0..2 and name 0..3");
        return NULL;
    }
    static const Py_ssize_t n_terms[3] = {10, 22, 18};
    Py_buffer vc, vs, vo, vt, vg;
    if (get(args[0], &vc, 0, "cos") < 0) return NULL;
    if (get(args[1], &vs, 0, "sin") < 0) { PyBuffer_Release(&vc); return NULL; }
    if (get(args[2], &vo, 1, "out") < 0) { PyBuffer_Release(&vc); PyBuffer_Release(&vs); return NULL; }
    if (get(args[6], &vt, 0, "terms") < 0) {
        PyBuffer_Release(&vc); PyBuffer_Release(&vs); PyBuffer_Release(&vo); return NULL;
    }
    if (get(args[7], &vg, 0, "guard") < 0) {
        PyBuffer_Release(&vc); PyBuffer_Release(&vs); PyBuffer_Release(&vo); PyBuffer_Release(&vt); return NULL;
    }
    Py_ssize_t n = vc.len / 8;
    PyObject *result = NULL;
    if (vs.len != vc.len || vo.len != vc.len || vt.len != 8 * n_terms[family] || vg.len != 8 * 9) {
        PyErr_SetString(PyExc_ValueError, "cos, sin and out must have one length; terms and guard their own");
        goto done;
    }
    const double *ca = vc.buf, *sa = vs.buf, *t = vt.buf, *g = vg.buf;
    double *out = vo.buf;
    const double sx = t[0], sy = t[1], cx = t[2], cy = t[3], r = t[4], var_r = t[5], var_t = t[6];
    const double *k = t + 7;
    const int los_on = g[0] != 0.0;
    const double cl = g[1], sl = g[2], thr = g[3], radius = g[4], d0x = g[5], d0y = g[6], step = g[7],
                 rng_now = g[8];
    Py_ssize_t best_ok = -1, best_any = -1, allowed = 0;
    double v_ok = 0.0, v_any = 0.0;
    for (Py_ssize_t i = 0; i < n; i++) {
        const double c = ca[i], s = sa[i];
        const double dx = sx - (cx + r * c), dy = sy - (cy + r * s);
        const double rho2 = dx * dx + dy * dy;
        double a11, a12, a22, score;
        if (family == 0) {
            const double inv_rho = 1.0 / sqrt(rho2);
            const double jx = dy * inv_rho, jy = -dx * inv_rho;
            a11 = k[0] + jx * jx;
            a12 = k[1] + jx * jy;
            a22 = k[2] + jy * jy;
            score = criterion(1, name, a11, a12, a22);
        } else {
            const double cc = c * c, ss = s * s, cs = c * s;
            const double q11 = var_r * cc + var_t * ss, q12 = (var_r - var_t) * cs, q22 = var_r * ss + var_t * cc;
            if (family == 1) {
                const double inv_rho = 1.0 / sqrt(rho2);
                const double jx = dy * inv_rho, jy = -dx * inv_rho;
                const double n11 = k[0] + jx * jx, n12 = k[1] + jx * jy, n22 = k[2] + jy * jy;
                const double tjx = k[6] * jx + k[7] * jy, tjy = k[8] * jx + k[9] * jy;
                const double s11 = k[10] + q11, s12 = k[11] + q12, s22 = k[12] + q22;
                const double w = s11 * jx * jx + 2.0 * s12 * jx * jy + s22 * jy * jy + rho2 * k[13] + k[14];
                const double b11 = k[3] + 2.0 * tjx * jx + w * jx * jx;
                const double b12 = k[4] + tjx * jy + jx * tjy + w * jx * jy;
                const double b22 = k[5] + 2.0 * tjy * jy + w * jy * jy;
                const double p = n22, q = -n12, rr = n11;
                const double det = n11 * n22 - n12 * n12;
                const double m11 = p * b11 + q * b12, m12 = p * b12 + q * b22;
                const double m21 = q * b11 + rr * b12, m22 = q * b12 + rr * b22;
                const double inv_det2 = 1.0 / (det * det);
                a11 = (m11 * p + m12 * q) * inv_det2;
                a12 = (m11 * q + m12 * rr) * inv_det2;
                a22 = (m21 * q + m22 * rr) * inv_det2;
            } else {
                const double gx = -dy / rho2, gy = dx / rho2;
                const double ssum = (k[0] + q11) * gx * gx + 2.0 * (k[1] + q12) * gx * gy + (k[2] + q22) * gy * gy
                                    + k[10];
                const double px = k[3] * gx + k[4] * gy, py = k[5] * gx + k[6] * gy;
                const double inv_s = 1.0 / ssum;
                a11 = k[7] - px * px * inv_s;
                a12 = k[8] - px * py * inv_s;
                a22 = k[9] - py * py * inv_s;
            }
            score = criterion(0, name, a11, a12, a22);
        }
        out[i] = score;
        int ok = 1;
        if (los_on) ok = fabs(s * cl - c * sl) >= thr;
        if (radius > 0) {
            const double rn = hypot(d0x - step * c, d0y - step * s);
            ok = ok && (rn >= radius || rn >= rng_now);
        }
        allowed += ok;
        if (!isfinite(score)) continue;
        if (best_any < 0 || (maximise ? score > v_any : score < v_any)) { best_any = i; v_any = score; }
        if (ok && (best_ok < 0 || (maximise ? score > v_ok : score < v_ok))) { best_ok = i; v_ok = score; }
    }
    result = Py_BuildValue("(nnn)", best_ok, best_any, allowed);
done:
    PyBuffer_Release(&vc); PyBuffer_Release(&vs); PyBuffer_Release(&vo); PyBuffer_Release(&vt); PyBuffer_Release(&vg);
    return result;
}

/* leg(cos, sin, out, name, terms, points, weights, priors, horizon): graphs/planner.py's
 * leg_scores for one criterion, candidate by candidate and hypothesis by hypothesis, the
 * numpy recursion's operations in its order (so the same values bit for bit): out (J, n)
 * gets each hypothesis' criterion (the caller weighs them as the numpy path does, whose
 * (n, J) criteria are laid out hypothesis-major too).
 * terms (float64): var_r, var_t, step, var_m, floor; points (J, 2), weights (J,), priors
 * (J, 4, 4) float64, C order. */
static PyObject *leg(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 9) {
        PyErr_SetString(PyExc_TypeError, "leg(cos, sin, out, name, terms, points, weights, priors, horizon)");
        return NULL;
    }
    int name = (int)PyLong_AsLong(args[3]);
    long horizon = PyLong_AsLong(args[8]);
    if (PyErr_Occurred()) return NULL;
    if (name < 0 || name > 3 || horizon < 1) {
        PyErr_SetString(PyExc_ValueError, "name must be 0..3 and horizon >= 1");
        return NULL;
    }
    Py_buffer v[7];
    const int idx[7] = {0, 1, 2, 4, 5, 6, 7};
    int got = 0;
    for (; got < 7; got++)
        if (get(args[idx[got]], &v[got], got == 2, "array") < 0) break;
    PyObject *result = NULL;
    if (got < 7) goto done;
    const Py_ssize_t n = v[0].len / 8, nj = v[5].len / 8;
    if (v[1].len != v[0].len || v[2].len != v[0].len * nj || v[3].len != 8 * 5 || v[4].len != 16 * nj
        || v[6].len != 16 * 8 * nj || nj < 1) {
        PyErr_SetString(PyExc_ValueError, "leg: inconsistent lengths");
        goto done;
    }
    const double *ca = v[0].buf, *sa = v[1].buf, *t = v[3].buf, *pts = v[4].buf, *pri = v[6].buf;
    double *out = v[2].buf;
    const double var_r = t[0], var_t = t[1], step = t[2], var_m = t[3], floor_ = t[4];
    for (Py_ssize_t i = 0; i < n; i++) {
        const double c = ca[i], s = sa[i];
        const double cc = c * c, ss = s * s, cs = c * s;
        const double q11 = var_r * cc + var_t * ss, q12 = (var_r - var_t) * cs, q22 = var_r * ss + var_t * cc;
        for (Py_ssize_t j = 0; j < nj; j++) {
            double p[4][4];
            memcpy(p, pri + 16 * j, sizeof p);
            const double px = pts[2 * j], py = pts[2 * j + 1];
            for (long k = 1; k <= horizon; k++) {
                p[0][0] += q11;
                p[0][1] += q12;
                p[1][0] += q12;
                p[1][1] += q22;
                const double kr = (double)k * step;
                const double dx = px - kr * c, dy = py - kr * s;
                double r2 = dx * dx + dy * dy;
                if (r2 < floor_) r2 = floor_;                      /* np.maximum: NaN stays */
                const double inv_rho2 = 1.0 / r2;
                const double gx = -dy * inv_rho2, gy = dx * inv_rho2;
                double dd[4][2], ph[4];
                for (int a = 0; a < 4; a++) {
                    dd[a][0] = p[a][2] - p[a][0];
                    dd[a][1] = p[a][3] - p[a][1];
                    ph[a] = dd[a][0] * gx + dd[a][1] * gy;
                }
                const double e11 = dd[2][0] - dd[0][0], e12 = dd[2][1] - dd[0][1], e22 = dd[3][1] - dd[1][1];
                const double h11 = 2.0 * dx * dy * inv_rho2 * inv_rho2;
                const double h12 = (dy * dy - dx * dx) * inv_rho2 * inv_rho2;
                const double m11 = h11 * e11 + h12 * e12, m12 = h11 * e12 + h12 * e22;
                const double m21 = h12 * e11 - h11 * e12, m22 = h12 * e12 - h11 * e22;
                const double second = 0.5 * (m11 * m11 + 2.0 * m12 * m21 + m22 * m22);
                const double root = sqrt((ph[2] - ph[0]) * gx + (ph[3] - ph[1]) * gy + var_m + second);
                for (int a = 0; a < 4; a++) ph[a] /= root;
                for (int a = 0; a < 4; a++)
                    for (int b = 0; b < 4; b++) p[a][b] -= ph[a] * ph[b];
            }
            out[j * n + i] = criterion(0, name, p[2][2], p[2][3], p[3][3]);
        }
    }
    result = Py_None;
    Py_INCREF(result);
done:
    for (int a = 0; a < got; a++) PyBuffer_Release(&v[a]);
    return result;
}

/* update(joint, source, at, var_m, out): graphs/policy.py's predicted_update, its float
 * path operation for operation (so the same values bit for bit): the (u_K, s) covariance
 * ``joint`` (4, 4) after predicted bearings of ``source`` (2,) from the P positions ``at``
 * (P, 2), each of variance var_m, in one Kalman update, symmetrised, into ``out`` (4, 4).
 * All float64, C order. */
static PyObject *update(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError, "update(joint, source, at, var_m, out)");
        return NULL;
    }
    const double var_m = PyFloat_AsDouble(args[3]);
    if (PyErr_Occurred()) return NULL;
    Py_buffer v[4];
    const int idx[4] = {0, 1, 2, 4};
    int got = 0;
    for (; got < 4; got++)
        if (get(args[idx[got]], &v[got], got == 3, "array") < 0) break;
    PyObject *result = NULL;
    if (got < 4) goto done;
    if (v[0].len != 16 * 8 || v[1].len != 2 * 8 || v[2].len % 16 != 0 || v[3].len != 16 * 8) {
        PyErr_SetString(PyExc_ValueError, "update: joint and out must be 4x4, source 2, at (P, 2)");
        goto done;
    }
    const double *p = v[0].buf, *src = v[1].buf, *at = v[2].buf;
    double *out = v[3].buf;
    const Py_ssize_t n = v[2].len / 16;
    double y11 = 0.0, y12 = 0.0, y22 = 0.0;
    for (Py_ssize_t i = 0; i < n; i++) {
        const double dx = src[0] - at[2 * i], dy = src[1] - at[2 * i + 1];
        double r2 = dx * dx + dy * dy;
        if (r2 < PENDING_R2_FLOOR) r2 = PENDING_R2_FLOOR;           /* a pending position on the source */
        const double gx = -dy / r2, gy = dx / r2;
        y11 += gx * gx;
        y12 += gx * gy;
        y22 += gy * gy;
    }
    y11 /= var_m;
    y12 /= var_m;
    y22 /= var_m;
    const double p11 = p[10], p12 = p[11], p22 = p[15];
    const double a11 = 1.0 + y11 * p11 + y12 * p12, a12 = y11 * p12 + y12 * p22;
    const double a21 = y12 * p11 + y22 * p12, a22 = 1.0 + y12 * p12 + y22 * p22;
    const double det = a11 * a22 - a12 * a21;
    const double k[2][2] = {{(a22 * y11 - a12 * y12) / det, (a22 * y12 - a12 * y22) / det},
                            {(a11 * y12 - a21 * y11) / det, (a11 * y22 - a21 * y12) / det}};
    double kc[4][2], o[4][4];
    for (int i = 0; i < 4; i++)
        for (int j = 0; j < 2; j++) kc[i][j] = p[4 * i + 2] * k[0][j] + p[4 * i + 3] * k[1][j];
    for (int i = 0; i < 4; i++)
        for (int j = 0; j < 4; j++) o[i][j] = p[4 * i + j] - (kc[i][0] * p[4 * j + 2] + kc[i][1] * p[4 * j + 3]);
    for (int i = 0; i < 4; i++)
        for (int j = 0; j < 4; j++) out[4 * i + j] = 0.5 * (o[i][j] + o[j][i]);
    result = Py_None;
    Py_INCREF(result);
done:
    for (int a = 0; a < got; a++) PyBuffer_Release(&v[a]);
    return result;
}

/* ---------------------------------------------------------------------------------------------
 * The source-only solve (graphs/batch.py): chi^2 of the bearings at many sources (chi2), and
 * the damped robust Gauss-Newton of one source (refine), operation for operation and in the
 * order of batch.py's numpy path, so the same values bit for bit.
 *
 * Azimuths come from numpy's own arctan2, and the Cauchy loss's logarithm from numpy's own
 * log1p, called from here on arrays this code fills: on AVX-512 numpy evaluates both with
 * SVML, which differs from libm's in a few per cent of inputs, so no libm transcendental
 * enters. Sums are numpy's pairwise summation (np_sum below; batch.py checks it against
 * np.sum before it uses this code) and angles wrap as models.wrap_angle, with numpy's
 * floor-modulo.
 *
 * loss: 0 none, 1 huber, 2 cauchy (factors.robust_loss and robust_weight with their k).
 * u (K, 2), m (K,), sigma (K,): float64, C order.
 * ------------------------------------------------------------------------------------------- */

static PyObject *np_arctan2, *np_log1p, *np_empty;   /* numpy's, bound on first use */

static int bind_numpy(void) {
    if (np_empty) return 0;
    PyObject *np = PyImport_ImportModule("numpy");
    if (!np) return -1;
    PyObject *a = PyObject_GetAttrString(np, "arctan2"), *l = PyObject_GetAttrString(np, "log1p"),
             *e = PyObject_GetAttrString(np, "empty");
    Py_DECREF(np);
    if (!a || !l || !e) {
        Py_XDECREF(a); Py_XDECREF(l); Py_XDECREF(e);
        return -1;
    }
    np_arctan2 = a;
    np_log1p = l;
    np_empty = e;
    return 0;
}

/* numpy's pairwise summation (DOUBLE_pairwise_sum: eight accumulators over blocks of at
 * most 128 elements, halves of multiples of 8 above) after the 0.0 its add reduction starts
 * from: np.sum of a contiguous float64 row, bit for bit */
#define PW_BLOCKSIZE 128
static double pairwise(const double *a, Py_ssize_t n) {
    if (n < 8) {
        double res = 0.0;
        for (Py_ssize_t i = 0; i < n; i++) res += a[i];
        return res;
    }
    if (n <= PW_BLOCKSIZE) {
        double r[8], res;
        Py_ssize_t i;
        for (int j = 0; j < 8; j++) r[j] = a[j];
        for (i = 8; i < n - (n % 8); i += 8)
            for (int j = 0; j < 8; j++) r[j] += a[i + j];
        res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for (; i < n; i++) res += a[i];
        return res;
    }
    Py_ssize_t n2 = n / 2;
    n2 -= n2 % 8;
    return pairwise(a, n2) + pairwise(a + n2, n - n2);
}

static double np_sum(const double *a, Py_ssize_t n) { return 0.0 + pairwise(a, n); }

/* models.wrap_angle's array path: inside (-pi, pi] unchanged, else pi - mod(pi - a, 2 pi)
 * with numpy's floor-modulo (npy_divmod: fmod, plus the divisor when the signs differ, +0
 * for a zero remainder). fmod(x, b) is exact, and for b <= |x| < 2b it is x -+ b, itself
 * exact (Sterbenz): libm's fmod only beyond that */
static const double PI = 3.141592653589793;
static double wrap_outside(double a) {
    const double b = 2.0 * PI, x = PI - a, ax = fabs(x);
    double mod = ax < b ? x : ax < 2.0 * b ? (x > 0 ? x - b : x + b) : fmod(x, b);
    if (mod) {
        if ((b < 0) != (mod < 0)) mod += b;
    } else {
        mod = copysign(0.0, b);
    }
    return PI - mod;
}

static inline double wrap(double a) { return a > -PI && a <= PI ? a : wrap_outside(a); }

/* a float64 numpy array of n elements and its buffer */
typedef struct {
    PyObject *obj;
    Py_buffer view;
    double *p;
} Arr;

static int arr_new(Arr *a, Py_ssize_t n) {
    a->obj = PyObject_CallFunction(np_empty, "n", n);
    if (!a->obj) return -1;
    if (PyObject_GetBuffer(a->obj, &a->view, PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS) < 0) {
        Py_CLEAR(a->obj);
        return -1;
    }
    a->p = a->view.buf;
    return 0;
}

static void arr_free(Arr *a) {
    if (a->obj) {
        PyBuffer_Release(&a->view);
        Py_CLEAR(a->obj);
    }
}

/* numpy evaluates f(x, y) or f(x) into out */
static int call_ufunc(PyObject *f, Arr *x, Arr *y, Arr *out) {
    PyObject *r = y ? PyObject_CallFunctionObjArgs(f, x->obj, y->obj, out->obj, NULL)
                    : PyObject_CallFunctionObjArgs(f, x->obj, out->obj, NULL);
    if (!r) return -1;
    Py_DECREF(r);
    return 0;
}

/* one evaluation of `rows` sources against n bearings: d = s - u (dx, dy), its azimuths,
 * for Cauchy q = (|z| / k)^2 and log1p(q) (numpy arrays, rows x n); z and the loss terms
 * of one row (n) */
typedef struct {
    Arr dx, dy, az, q, lq;
    double *z, *rho;
} Work;

static void work_free(Work *w) {
    arr_free(&w->dx); arr_free(&w->dy); arr_free(&w->az); arr_free(&w->q); arr_free(&w->lq);
    PyMem_Free(w->z);
    PyMem_Free(w->rho);
    memset(w, 0, sizeof *w);
}

static int work_new(Work *w, Py_ssize_t rows, Py_ssize_t n, int loss) {
    memset(w, 0, sizeof *w);
    const Py_ssize_t total = rows * n;
    if (arr_new(&w->dx, total) < 0 || arr_new(&w->dy, total) < 0 || arr_new(&w->az, total) < 0
        || (loss == 2 && (arr_new(&w->q, total) < 0 || arr_new(&w->lq, total) < 0)))
        goto fail;
    w->z = PyMem_Malloc((size_t)(n > 0 ? n : 1) * sizeof(double));
    w->rho = PyMem_Malloc((size_t)(n > 0 ? n : 1) * sizeof(double));
    if (!w->z || !w->rho) {
        PyErr_NoMemory();
        goto fail;
    }
    return 0;
fail:
    work_free(w);
    return -1;
}

typedef struct {
    const double *u, *m, *sig;
    Py_ssize_t n;
    int loss;
    double k;
} Bearings;

static void fill_d(const Bearings *b, Work *w, Py_ssize_t row, double sx, double sy) {
    double *dx = w->dx.p + row * b->n, *dy = w->dy.p + row * b->n;
    for (Py_ssize_t i = 0; i < b->n; i++) {
        dx[i] = sx - b->u[2 * i];
        dy[i] = sy - b->u[2 * i + 1];
    }
}

/* batch._source_chi2 of the `rows` sources whose d is filled: arctan2 by numpy, then
 * z = wrap(az - m) / sigma and 2 sum rho(z) per row into out; w->z holds the last row's z */
static int chi2_rows(const Bearings *b, Work *w, Py_ssize_t rows, double *out) {
    const Py_ssize_t n = b->n;
    const double k = b->k, half_kk = 0.5 * k * k;
    const double *m = b->m, *sig = b->sig;
    double *z = w->z, *rho = w->rho;
    if (call_ufunc(np_arctan2, &w->dy, &w->dx, &w->az) < 0) return -1;
    for (Py_ssize_t r = 0; r < rows; r++) {
        const double *az = w->az.p + r * n;
        for (Py_ssize_t i = 0; i < n; i++) z[i] = wrap(az[i] - m[i]) / sig[i];
        if (b->loss == 0) {
            for (Py_ssize_t i = 0; i < n; i++) {
                const double a = fabs(z[i]);
                rho[i] = 0.5 * a * a;
            }
        } else if (b->loss == 1) {
            for (Py_ssize_t i = 0; i < n; i++) {
                const double a = fabs(z[i]);
                rho[i] = a <= k ? 0.5 * a * a : k * a - half_kk;
            }
        } else {
            double *q = w->q.p + r * n;
            for (Py_ssize_t i = 0; i < n; i++) {
                const double a = fabs(z[i]) / k;
                q[i] = a * a;
            }
            continue;
        }
        out[r] = 2.0 * np_sum(rho, n);
    }
    if (b->loss == 2) {
        if (call_ufunc(np_log1p, &w->q, NULL, &w->lq) < 0) return -1;
        for (Py_ssize_t r = 0; r < rows; r++) {
            const double *lq = w->lq.p + r * n;
            for (Py_ssize_t i = 0; i < n; i++) rho[i] = half_kk * lq[i];
            out[r] = 2.0 * np_sum(rho, n);
        }
    }
    return 0;
}

/* factors.robust_weight of |z| = a */
static double weight(int loss, double k, double a) {
    if (loss == 0) return 1.0;
    if (loss == 1) return a <= k ? 1.0 : k / (a < 1e-300 ? 1e-300 : a);
    const double q = a / k;
    return 1.0 / (1.0 + q * q);
}

/* the bearings' buffers and checks shared by chi2 and refine */
static int get_bearings(PyObject *const *args, Py_buffer v[3], Bearings *b) {
    int got = 0;
    for (; got < 3; got++)
        if (get(args[got], &v[got], 0, "array") < 0) break;
    if (got == 3) {
        b->n = v[1].len / 8;
        if (v[0].len == 16 * b->n && v[2].len == v[1].len) {
            b->u = v[0].buf;
            b->m = v[1].buf;
            b->sig = v[2].buf;
            return 0;
        }
        PyErr_SetString(PyExc_ValueError, "u must be (K, 2), m and sigma (K,)");
    }
    for (int a = 0; a < got; a++) PyBuffer_Release(&v[a]);
    return -1;
}

static int get_loss(PyObject *loss, PyObject *k, Bearings *b) {
    b->loss = (int)PyLong_AsLong(loss);
    b->k = PyFloat_AsDouble(k);
    if (PyErr_Occurred()) return -1;
    if (b->loss < 0 || b->loss > 2) {
        PyErr_SetString(PyExc_ValueError, "loss must be 0 (none), 1 (huber) or 2 (cauchy)");
        return -1;
    }
    return 0;
}

/* chi2(points, u, m, sigma, loss, k, out, block): batch.source_chi2 at the N sources
 * points (N, 2) into out (N,), min(block, CACHE_BLOCK) // K sources at a time: the numpy
 * path's bound on its temporaries, and work arrays that stay in cache (and below malloc's
 * mmap threshold, whose fresh pages would fault on every call) */
#define CACHE_BLOCK 8192
static PyObject *chi2(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 8) {
        PyErr_SetString(PyExc_TypeError, "chi2(points, u, m, sigma, loss, k, out, block)");
        return NULL;
    }
    Bearings b;
    const Py_ssize_t block = PyLong_AsSsize_t(args[7]);
    if ((block == -1 && PyErr_Occurred()) || get_loss(args[4], args[5], &b) < 0 || bind_numpy() < 0) return NULL;
    Py_buffer v[3], vp, vo;
    if (get_bearings(args + 1, v, &b) < 0) return NULL;
    PyObject *result = NULL;
    if (get(args[0], &vp, 0, "points") < 0) goto release_b;
    if (get(args[6], &vo, 1, "out") < 0) goto release_p;
    const Py_ssize_t np_ = vo.len / 8, n = b.n;
    if (vp.len != 16 * np_) {
        PyErr_SetString(PyExc_ValueError, "points must be (N, 2) and out (N,)");
        goto release_o;
    }
    Py_ssize_t per = (block < CACHE_BLOCK ? block : CACHE_BLOCK) / (n > 1 ? n : 1);
    if (per < 1) per = 1;
    const double *pts = vp.buf;
    double *out = vo.buf;
    Work w;
    memset(&w, 0, sizeof w);
    Py_ssize_t have = 0;
    for (Py_ssize_t i0 = 0; i0 < np_; i0 += per) {
        const Py_ssize_t rows = np_ - i0 < per ? np_ - i0 : per;
        if (rows != have) {
            work_free(&w);
            if (work_new(&w, rows, n, b.loss) < 0) goto release_o;
            have = rows;
        }
        for (Py_ssize_t r = 0; r < rows; r++) fill_d(&b, &w, r, pts[2 * (i0 + r)], pts[2 * (i0 + r) + 1]);
        if (chi2_rows(&b, &w, rows, out + i0) < 0) {
            work_free(&w);
            goto release_o;
        }
    }
    work_free(&w);
    result = Py_None;
    Py_INCREF(result);
release_o:
    PyBuffer_Release(&vo);
release_p:
    PyBuffer_Release(&vp);
release_b:
    for (int a = 0; a < 3; a++) PyBuffer_Release(&v[a]);
    return result;
}

/* refine(sx, sy, u, m, sigma, loss, k, iterations) -> (sx, sy, chi2): batch._refine, the
 * damped robust Gauss-Newton (Levenberg, Marquardt scaling) of one source; the sums of the
 * normal equations and every trial's chi^2 as the numpy path forms them */
static PyObject *refine(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 8) {
        PyErr_SetString(PyExc_TypeError, "refine(sx, sy, u, m, sigma, loss, k, iterations)");
        return NULL;
    }
    Bearings b;
    double sx = PyFloat_AsDouble(args[0]), sy = PyFloat_AsDouble(args[1]);
    const long iterations = PyLong_AsLong(args[7]);
    if (PyErr_Occurred() || get_loss(args[5], args[6], &b) < 0 || bind_numpy() < 0) return NULL;
    Py_buffer v[3];
    if (get_bearings(args + 2, v, &b) < 0) return NULL;
    PyObject *result = NULL;
    const Py_ssize_t n = b.n;
    Work wa, wb;
    double *sums = NULL;
    memset(&wb, 0, sizeof wb);
    if (work_new(&wa, 1, n, b.loss) < 0) goto release;
    if (work_new(&wb, 1, n, b.loss) < 0) goto release;
    sums = PyMem_Malloc((size_t)(n > 0 ? n : 1) * 5 * sizeof(double));
    if (!sums) {
        PyErr_NoMemory();
        goto release;
    }
    Work *cur = &wa, *trial = &wb;
    double chi;
    fill_d(&b, cur, 0, sx, sy);
    if (chi2_rows(&b, cur, 1, &chi) < 0) goto release;
    double lam = 1e-6;
    double *s00 = sums, *s01 = sums + n, *s11 = sums + 2 * n, *t0 = sums + 3 * n, *t1 = sums + 4 * n;
    for (long it = 0; it < iterations; it++) {
        const double *dx = cur->dx.p, *dy = cur->dy.p, *z = cur->z;
        for (Py_ssize_t i = 0; i < n; i++) {
            double rho2 = dx[i] * dx[i] + dy[i] * dy[i];
            if (rho2 < 1e-300) rho2 = 1e-300;                       /* np.maximum: NaN stays */
            const double w = weight(b.loss, b.k, fabs(z[i]));
            const double jx = -dy[i] / rho2 / b.sig[i], jy = dx[i] / rho2 / b.sig[i];
            s00[i] = w * jx * jx;
            s01[i] = w * jx * jy;
            s11[i] = w * jy * jy;
            t0[i] = w * jx * z[i];
            t1[i] = w * jy * z[i];
        }
        const double h00 = np_sum(s00, n), h01 = np_sum(s01, n), h11 = np_sum(s11, n);
        const double g0 = np_sum(t0, n), g1 = np_sum(t1, n);
        int improved = 0, converged = 0;
        for (int j = 0; j < 12; j++) {
            const double a00 = h00 * (1.0 + lam) + 1e-300, a11 = h11 * (1.0 + lam) + 1e-300;
            const double det = a00 * a11 - h01 * h01;
            if (!(det > 0)) {
                lam *= 10.0;
                continue;
            }
            const double tx = sx + -(a11 * g0 - h01 * g1) / det, ty = sy + -(a00 * g1 - h01 * g0) / det;
            double c;
            fill_d(&b, trial, 0, tx, ty);
            if (chi2_rows(&b, trial, 1, &c) < 0) goto release;
            if (isfinite(c) && c <= chi) {
                converged = chi - c <= 1e-10 * (1.0 > chi ? 1.0 : chi);   /* Python's max(chi, 1.0) */
                sx = tx;
                sy = ty;
                chi = c;
                lam = 1e-12 > lam / 10.0 ? 1e-12 : lam / 10.0;
                Work *t = cur;
                cur = trial;
                trial = t;
                improved = 1;
                break;
            }
            lam *= 10.0;
        }
        if (!improved || converged) break;
    }
    result = Py_BuildValue("(ddd)", sx, sy, chi);
release:
    PyMem_Free(sums);
    work_free(&wa);
    work_free(&wb);
    for (int a = 0; a < 3; a++) PyBuffer_Release(&v[a]);
    return result;
}

/* ---------------------------------------------------------------------------------------------
 * steps(cos, sin, r, rel_std, heading_std, out): criteria.step_covariances' Q_k (models.py's
 * MotionNoise.step_covariance_terms on arrays, operation for operation): for the K - 1 steps
 * of headings whose cosines and sines are given (numpy's) and lengths r, var_r =
 * (r rel_std)^2, var_t = (r heading_std)^2, Q = [[var_r c^2 + var_t s^2, (var_r - var_t) c s],
 * [., var_r s^2 + var_t c^2]]; out (K, 2, 2), Q_1 = 0. float64, C order.
 * ------------------------------------------------------------------------------------------- */
static PyObject *steps(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 6) {
        PyErr_SetString(PyExc_TypeError, "steps(cos, sin, r, rel_std, heading_std, out)");
        return NULL;
    }
    const double rel = PyFloat_AsDouble(args[3]);
    if (PyErr_Occurred()) return NULL;
    const double hdg = PyFloat_AsDouble(args[4]);
    if (PyErr_Occurred()) return NULL;
    Py_buffer v[4];
    const int idx[4] = {0, 1, 2, 5};
    int got = 0;
    for (; got < 4; got++)
        if (get(args[idx[got]], &v[got], got == 3, "array") < 0) break;
    PyObject *result = NULL;
    if (got < 4) goto done;
    const Py_ssize_t n = v[0].len / 8;
    if (v[1].len != v[0].len || v[2].len != v[0].len || v[3].len != (n + 1) * 32) {
        PyErr_SetString(PyExc_ValueError, "steps: cos, sin and r of one length n, out (n + 1, 2, 2)");
        goto done;
    }
    const double *ca = v[0].buf, *sa = v[1].buf, *r = v[2].buf;
    double *out = v[3].buf;
    for (int i = 0; i < 4; i++) out[i] = 0.0;
    for (Py_ssize_t k = 0; k < n; k++) {
        const double a = r[k] * rel, b = r[k] * hdg;
        const double var_r = a * a, var_t = b * b;
        const double cc = ca[k] * ca[k], ss = sa[k] * sa[k], cs = ca[k] * sa[k];
        double *q = out + 4 * (k + 1);
        q[0] = var_r * cc + var_t * ss;
        q[1] = q[2] = (var_r - var_t) * cs;
        q[3] = var_r * ss + var_t * cc;
    }
    result = Py_None;
    Py_INCREF(result);
done:
    for (int a = 0; a < got; a++) PyBuffer_Release(&v[a]);
    return result;
}

/* ---------------------------------------------------------------------------------------------
 * uncertainty(j, q, source, u, bearing_std, var_f, out): the sums of graphs/criteria.py's
 * uncertainty_parts (U U^T's statistics after K bearings) in one pass, operation for
 * operation its numpy expressions': S_k = cumsum(Q) (the first row copied, then added in
 * order), the two einsums "kab,kb->ka" as (0 + x_0 y_0) + x_1 y_1, the row sum of j * S j
 * as (0 + p_0) + p_1, T_k = cumsum(j_k (S_k j_k)^T), and b = sum_k [(T_{k-1} j_k) j_k^T +
 * j_k (T_{k-1} j_k)^T + w_kk j_k j_k^T] added in order from 0 (np.sum over the first axis).
 * rho_k = cos m_k d_x + sin m_k d_y with cos m_k = -j_k1 and sin m_k = j_k0 (the rows
 * [sin m, -cos m] from numpy: negation is exact); w_kk = sum(j S j) + (rho sigma_m)^2 + var_f.
 * j (K, 2), q (K, 2, 2), source (2,), u (K, 2), out (12,): b, t (= T_K) and s_last (= S_K),
 * each 2x2 in C order; K >= 1. criteria.py checks these sums against its numpy path.
 * ------------------------------------------------------------------------------------------- */
static PyObject *uncertainty(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 7) {
        PyErr_SetString(PyExc_TypeError, "uncertainty(j, q, source, u, bearing_std, var_f, out)");
        return NULL;
    }
    const double bs = PyFloat_AsDouble(args[4]);
    if (PyErr_Occurred()) return NULL;
    const double var_f = PyFloat_AsDouble(args[5]);
    if (PyErr_Occurred()) return NULL;
    Py_buffer v[5];
    const int idx[5] = {0, 1, 2, 3, 6};
    int got = 0;
    for (; got < 5; got++)
        if (get(args[idx[got]], &v[got], got == 4, "array") < 0) break;
    PyObject *result = NULL;
    if (got < 5) goto done;
    const Py_ssize_t n = v[0].len / 16;
    if (n < 1 || v[0].len != n * 16 || v[1].len != n * 32 || v[2].len != 16 || v[3].len != n * 16
        || v[4].len != 12 * 8) {
        PyErr_SetString(PyExc_ValueError, "uncertainty: j and u must be (K, 2), q (K, 2, 2), K >= 1, "
                                          "source 2, out 12");
        goto done;
    }
    const double *j = v[0].buf, *q = v[1].buf, *src = v[2].buf, *u = v[3].buf;
    double *out = v[4].buf;
    double c[4], t[4] = {0.0, 0.0, 0.0, 0.0}, b[4] = {0.0, 0.0, 0.0, 0.0};
    for (Py_ssize_t k = 0; k < n; k++) {
        const double *qk = q + 4 * k;
        const double j0 = j[2 * k], j1 = j[2 * k + 1];
        if (k == 0)
            for (int i = 0; i < 4; i++) c[i] = qk[i];
        else
            for (int i = 0; i < 4; i++) c[i] = c[i] + qk[i];
        const double sj0 = (0.0 + c[0] * j0) + c[1] * j1, sj1 = (0.0 + c[2] * j0) + c[3] * j1;
        /* T_{k-1} j_k, before this row's outer product joins T */
        const double tj0 = (0.0 + t[0] * j0) + t[1] * j1, tj1 = (0.0 + t[2] * j0) + t[3] * j1;
        const double o[4] = {j0 * sj0, j0 * sj1, j1 * sj0, j1 * sj1};
        if (k == 0)
            for (int i = 0; i < 4; i++) t[i] = o[i];
        else
            for (int i = 0; i < 4; i++) t[i] = t[i] + o[i];
        const double rho = -j1 * (src[0] - u[2 * k]) + j0 * (src[1] - u[2 * k + 1]);
        const double r = rho * bs;
        const double w = (((0.0 + j0 * sj0) + j1 * sj1) + r * r) + var_f;
        const double jj[4] = {j0 * j0, j0 * j1, j1 * j0, j1 * j1};
        const double cr[4] = {tj0 * j0, tj0 * j1, tj1 * j0, tj1 * j1};     /* (T j) j^T */
        const double x[4] = {(cr[0] + cr[0]) + w * jj[0], (cr[1] + cr[2]) + w * jj[1],
                             (cr[2] + cr[1]) + w * jj[2], (cr[3] + cr[3]) + w * jj[3]};
        for (int i = 0; i < 4; i++) b[i] = b[i] + x[i];
    }
    for (int i = 0; i < 4; i++) {
        out[i] = b[i];
        out[4 + i] = t[i];
        out[8 + i] = c[i];
    }
    result = Py_None;
    Py_INCREF(result);
done:
    for (int a = 0; a < got; a++) PyBuffer_Release(&v[a]);
    return result;
}

/* pairwise_sum(a) -> float: np_sum of a float64 buffer (batch.py's check and the tests) */
static PyObject *pairwise_sum(PyObject *self, PyObject *arg) {
    (void)self;
    Py_buffer v;
    if (get(arg, &v, 0, "a") < 0) return NULL;
    const double s = np_sum(v.buf, v.len / 8);
    PyBuffer_Release(&v);
    return PyFloat_FromDouble(s);
}

static PyMethodDef methods[] = {
    {"choose", (PyCFunction)(void (*)(void))choose, METH_FASTCALL,
     "choose(cos, sin, out, family, name, maximise, terms, guard) -> (best allowed, best, allowed count)"},
    {"leg", (PyCFunction)(void (*)(void))leg, METH_FASTCALL,
     "leg(cos, sin, out, name, terms, points, weights, priors, horizon): each hypothesis' leg criterion into out (J, n)"},
    {"update", (PyCFunction)(void (*)(void))update, METH_FASTCALL,
     "update(joint, source, at, var_m, out): the (u_K, s) covariance after predicted bearings from at, into out"},
    {"chi2", (PyCFunction)(void (*)(void))chi2, METH_FASTCALL,
     "chi2(points, u, m, sigma, loss, k, out, block): the bearings' chi^2 at each source, into out"},
    {"refine", (PyCFunction)(void (*)(void))refine, METH_FASTCALL,
     "refine(sx, sy, u, m, sigma, loss, k, iterations) -> (sx, sy, chi2): damped robust Gauss-Newton of the source"},
    {"steps", (PyCFunction)(void (*)(void))steps, METH_FASTCALL,
     "steps(cos, sin, r, rel_std, heading_std, out): step_covariances' Q_k into out (K, 2, 2)"},
    {"uncertainty", (PyCFunction)(void (*)(void))uncertainty, METH_FASTCALL,
     "uncertainty(j, q, source, u, bearing_std, var_f, out): uncertainty_parts' b, t and s_last into out (12,)"},
    {"pairwise_sum", pairwise_sum, METH_O, "pairwise_sum(a) -> np.sum of a float64 buffer, as numpy sums it"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_plankernel", "The planner's one-step scoring and the source-only solve's kernels.",
                                    -1, methods};

PyMODINIT_FUNC PyInit__plankernel(void) { return PyModule_Create(&module); }
