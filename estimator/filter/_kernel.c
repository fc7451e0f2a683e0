/*
 * The filter as a compiled kernel: EstimatorCore's input rules driving the quaternion
 * indirect Kalman filter (estimator/filter/reference.py is its specification, doc/
 * architecture.md "The filter" its description), on the arrays of
 * estimator/filter/layout.py (offsets in the generated layout.h), in place.
 *
 * Conventions (seed note, Suh 2010): q = [e1, e2, e3, eta], C(q) maps world to body (eq.
 * 6.15); error state x = [q_e, b_g, b_a], P (9, 9) row-major; the attitude error is on the
 * body side, dtheta_body = 2 q_e. Every routine mirrors the reference's function of the same
 * step (same branches, same order of operations where it matters), so the kernel equals the
 * reference to round-off (the reference.* names in the comments below are those functions).
 * Nothing is allocated per step; the GIL is released in the loop.
 */

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <string.h>

#include "layout.h"

/* Horizontal part of a heading vector: at least this fraction of its norm
 * (reference.MIN_HORIZONTAL_FRACTION). */
#define MIN_HORIZONTAL_FRACTION 1e-3
/* Below this |w| dt the closed-form F uses its Taylor series (reference.SMALL_ANGLE). */
#define SMALL_ANGLE 1e-2
/* Suh's adaptive estimate: number of innovations (reference.EXTERNAL_ACCEL_WINDOW). */
#define WINDOW 3

/* The last argument and value of a libm call whose argument repeats at a steady rate (dt,
 * dt / tau): the same argument gives the value the call returned, bit for bit. */
typedef struct {
    double x, value;
} Memo;

/* The memos of a set, one per call site. */
enum {
    MEMO_DT_CUBED,       /* dt^3 (transition_top, propagate_covariance) */
    MEMO_REST_GYRO,      /* exp(-dt / rest_filter_time_constant) of the IMU step */
    MEMO_REST_ACCEL,     /* the same of the accelerometer step */
    MEMO_LOWPASS,        /* exp(-dt / accel_lowpass_time_constant) */
    MEMO_NEW_FIELD,      /* exp(-dt / mag_new_field_time_constant) */
    MEMO_MAG_REFERENCE,  /* exp(-dt / mag_reference_time_constant) */
    MEMO_COUNT
};

/* One filter set: its settings and its state (pointers into the batch's arrays), and the
 * memos of its run (not state: a fresh Set recomputes them). */
typedef struct {
    const int64_t *sw;   /* SW_SIZE switches (shared) */
    const double *ru;    /* RU_SIZE input rules (shared) */
    const double *pa;    /* PA_SIZE parameters */
    const double *co;    /* CO_SIZE derived coefficients */
    double *f;           /* SF_SIZE float state */
    int64_t *i;          /* SI_SIZE int state */
    Memo memo[MEMO_COUNT];
} Set;

/* The outcome of one measurement update: the reference's (accepted, reason, nis). */
typedef struct {
    int accepted;
    int reason;          /* RS_OK or an RS_ACCEL_* / RS_MAG_* code, or RS_HEADING_ALIGNED */
    double nis;
} Update;

#define F_(s, name) ((s)->f[SF_##name])
#define I_(s, name) ((s)->i[SI_##name])
#define PA_(s, name) ((s)->pa[PA_##name])
#define CO_(s, name) ((s)->co[CO_##name])
#define P_(s) ((s)->f + SF_P)
#define Q_(s) ((s)->f + SF_Q)

/* ------------------------------------------------------------------ small helpers */

/* Forget the memos (NaN never equals an argument). */
static void memo_clear(Set *s)
{
    int k;
    for (k = 0; k < MEMO_COUNT; k++) {
        s->memo[k].x = NAN;
        s->memo[k].value = NAN;
    }
}

/* exp(x), from the memo when x is its last argument. */
static double memo_exp(Set *s, int slot, double x)
{
    Memo *m = s->memo + slot;
    if (x != m->x) {
        m->x = x;
        m->value = exp(x);
    }
    return m->value;
}

/* pow(x, 3.0) (Python's x ** 3), from the memo when x is its last argument. */
static double memo_cube(Set *s, int slot, double x)
{
    Memo *m = s->memo + slot;
    if (x != m->x) {
        m->x = x;
        m->value = pow(x, 3.0);
    }
    return m->value;
}

static int finite3(const double *v)
{
    return isfinite(v[0]) && isfinite(v[1]) && isfinite(v[2]);
}

static double max_abs3(const double *v)
{
    double a = fabs(v[0]), b = fabs(v[1]), c = fabs(v[2]);
    double m = a;            /* Python max(): the first of equal values */
    if (b > m) m = b;
    if (c > m) m = c;
    return m;
}

/* min(1.0, max(-1.0, x)) with Python's semantics (a NaN x gives -1.0). */
static double clip1(double x)
{
    double m = (x > -1.0) ? x : -1.0;
    return (m < 1.0) ? m : 1.0;
}

static double norm3(const double *v)
{
    return sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
}

static double dot3(const double *a, const double *b)
{
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
}

/* c = a x b */
static void cross3(const double *a, const double *b, double *c)
{
    c[0] = a[1] * b[2] - a[2] * b[1];
    c[1] = a[2] * b[0] - a[0] * b[2];
    c[2] = a[0] * b[1] - a[1] * b[0];
}

/* C(q) (eq. 6.15), row-major 3x3 (reference.dcm). */
static void dcm(const double *q, double *c)
{
    double e1 = q[0], e2 = q[1], e3 = q[2], eta = q[3];
    double e11 = e1 * e1, e22 = e2 * e2, e33 = e3 * e3;
    double e12 = e1 * e2, e13 = e1 * e3, e23 = e2 * e3;
    double n1 = eta * e1, n2 = eta * e2, n3 = eta * e3;
    c[0] = 1.0 - 2.0 * (e22 + e33); c[1] = 2.0 * (e12 + n3); c[2] = 2.0 * (e13 - n2);
    c[3] = 2.0 * (e12 - n3); c[4] = 1.0 - 2.0 * (e33 + e11); c[5] = 2.0 * (e23 + n1);
    c[6] = 2.0 * (e13 + n2); c[7] = 2.0 * (e23 - n1); c[8] = 1.0 - 2.0 * (e11 + e22);
}

/* r3 = C(q) up: the world vertical in body axes; up = +-e_z, so uz times C's third column. */
static void vertical_in_body(const Set *s, double *r3)
{
    const double *q = Q_(s);
    double e1 = q[0], e2 = q[1], e3 = q[2], eta = q[3];
    double uz = s->co[CO_UP + 2];
    r3[0] = 2.0 * (e1 * e3 - eta * e2) * uz;              /* 2 (e13 - n2) uz */
    r3[1] = 2.0 * (e2 * e3 + eta * e1) * uz;              /* 2 (e23 + n1) uz */
    r3[2] = (1.0 - 2.0 * (e1 * e1 + e2 * e2)) * uz;       /* (1 - 2 (e11 + e22)) uz */
}

static void flip_sign(Set *s)
{
    double *q = Q_(s);
    if (q[3] < 0.0) {
        q[0] = -q[0]; q[1] = -q[1]; q[2] = -q[2]; q[3] = -q[3];
    }
}

/* The cofactor inverse of the symmetric [[a, b, c], [b, d, e], [c, e, f]]
 * (reference.inverse_by_cofactors):
 * its upper triangle in m; 0 when the determinant is not positive and finite. */
static int inv_sym3(const double *s, double *m)
{
    double a = s[0], b = s[1], c = s[2], d = s[3], e = s[4], f = s[5];
    double c00 = d * f - e * e;
    double c01 = c * e - b * f;
    double c02 = b * e - c * d;
    double det = a * c00 + b * c01 + c * c02;
    if (!(det > 0.0 && isfinite(det))) return 0;
    m[0] = c00 / det; m[1] = c01 / det; m[2] = c02 / det;
    m[3] = (a * f - c * c) / det; m[4] = (b * c - a * e) / det; m[5] = (a * d - b * b) / det;
    return 1;
}

/* Cholesky factor L (L L^T = S) of the symmetric S given as its upper triangle
 * (reference.inverse_by_cholesky); l = (l00, l10, l11, l20, l21, l22); 0 when not positive
 * definite. */
static int cholesky3(const double *s, double *l)
{
    double a = s[0], b = s[1], c = s[2], d = s[3], e = s[4], f = s[5], r;
    if (!(a > 0.0 && isfinite(a))) return 0;
    l[0] = sqrt(a);
    l[1] = b / l[0];
    l[3] = c / l[0];
    r = d - l[1] * l[1];
    if (!(r > 0.0)) return 0;
    l[2] = sqrt(r);
    l[4] = (e - l[3] * l[1]) / l[2];
    r = f - l[3] * l[3] - l[4] * l[4];
    if (!(r > 0.0 && isfinite(r))) return 0;
    l[5] = sqrt(r);
    return 1;
}

/* Shepperd's method (quaternion.from_matrix): q with C(q) = c (row-major), normalised. */
static void from_matrix(const double *c, double *q)
{
    double c11 = c[0], c12 = c[1], c13 = c[2], c21 = c[3], c22 = c[4], c23 = c[5];
    double c31 = c[6], c32 = c[7], c33 = c[8];
    double t = c11 + c22 + c33, sv, n;
    int which = 0;                                     /* argmax of (T, c11, c22, c33) */
    double best = t;
    if (c11 > best) { best = c11; which = 1; }
    if (c22 > best) { best = c22; which = 2; }
    if (c33 > best) { best = c33; which = 3; }
    if (which == 0) {                                  /* eta = sqrt(1 + T) / 2 */
        sv = sqrt(fmax(1.0 + t, 0.0)) * 2.0;
        if (!(sv > 0.0)) sv = 1.0;
        q[0] = (c23 - c32) / sv; q[1] = (c31 - c13) / sv; q[2] = (c12 - c21) / sv;
        q[3] = 0.25 * sv;
    } else if (which == 1) {                           /* e1 = sqrt(1 + 2 c11 - T) / 2 */
        sv = sqrt(fmax(1.0 + 2.0 * c11 - t, 0.0)) * 2.0;
        if (!(sv > 0.0)) sv = 1.0;
        q[0] = 0.25 * sv; q[1] = (c12 + c21) / sv; q[2] = (c13 + c31) / sv;
        q[3] = (c23 - c32) / sv;
    } else if (which == 2) {                           /* e2 */
        sv = sqrt(fmax(1.0 + 2.0 * c22 - t, 0.0)) * 2.0;
        if (!(sv > 0.0)) sv = 1.0;
        q[0] = (c12 + c21) / sv; q[1] = 0.25 * sv; q[2] = (c23 + c32) / sv;
        q[3] = (c31 - c13) / sv;
    } else {                                           /* e3 */
        sv = sqrt(fmax(1.0 + 2.0 * c33 - t, 0.0)) * 2.0;
        if (!(sv > 0.0)) sv = 1.0;
        q[0] = (c13 + c31) / sv; q[1] = (c23 + c32) / sv; q[2] = 0.25 * sv;
        q[3] = (c12 - c21) / sv;
    }
    n = sqrt(((q[0] * q[0] + q[1] * q[1]) + q[2] * q[2]) + q[3] * q[3]);
    q[0] /= n; q[1] /= n; q[2] /= n; q[3] /= n;
}

/* Eigen-decomposition of the symmetric 3x3 a (row-major) by cyclic Jacobi rotations:
 * eigenvalues ascending in lam, eigenvectors as the columns of v (row-major). */
static void jacobi_eig3(const double *a_in, double *lam, double *v)
{
    double a[9];
    int sweep, p, q, r, k, order[3];
    memcpy(a, a_in, sizeof a);
    for (k = 0; k < 9; k++) v[k] = (k % 4 == 0) ? 1.0 : 0.0;
    for (sweep = 0; sweep < 50; sweep++) {
        double off = fabs(a[1]) + fabs(a[2]) + fabs(a[5]);
        double scale = fabs(a[0]) + fabs(a[4]) + fabs(a[8]);
        if (off == 0.0 || off <= 1e-300 || off < 1e-17 * scale) break;
        for (p = 0; p < 2; p++) {
            for (q = p + 1; q < 3; q++) {
                double apq = a[3 * p + q], app, aqq, theta, t, c, sn;
                if (apq == 0.0) continue;
                app = a[3 * p + p];
                aqq = a[3 * q + q];
                theta = (aqq - app) / (2.0 * apq);            /* cot 2phi */
                t = (theta >= 0.0 ? 1.0 : -1.0) / (fabs(theta) + sqrt(theta * theta + 1.0));
                c = 1.0 / sqrt(t * t + 1.0);
                sn = t * c;
                for (r = 0; r < 3; r++) {                     /* A <- A J (columns p, q) */
                    double arp = a[3 * r + p], arq = a[3 * r + q];
                    a[3 * r + p] = c * arp - sn * arq;
                    a[3 * r + q] = sn * arp + c * arq;
                }
                for (r = 0; r < 3; r++) {                     /* A <- J^T A (rows p, q) */
                    double apr = a[3 * p + r], aqr = a[3 * q + r];
                    a[3 * p + r] = c * apr - sn * aqr;
                    a[3 * q + r] = sn * apr + c * aqr;
                }
                a[3 * p + q] = a[3 * q + p] = 0.0;
                for (r = 0; r < 3; r++) {                     /* V <- V J */
                    double vrp = v[3 * r + p], vrq = v[3 * r + q];
                    v[3 * r + p] = c * vrp - sn * vrq;
                    v[3 * r + q] = sn * vrp + c * vrq;
                }
            }
        }
    }
    /* sort ascending (numpy.linalg.eigh's order) */
    order[0] = 0; order[1] = 1; order[2] = 2;
    for (p = 0; p < 2; p++)
        for (q = 0; q < 2 - p; q++)
            if (a[4 * order[q]] > a[4 * order[q + 1]]) {
                k = order[q]; order[q] = order[q + 1]; order[q + 1] = k;
            }
    {
        double w[9];
        memcpy(w, v, sizeof w);
        for (k = 0; k < 3; k++) {
            lam[k] = a[4 * order[k]];
            for (r = 0; r < 3; r++) v[3 * r + k] = w[3 * r + order[k]];
        }
    }
}

/* ----------------------------------------------------------- settings and reset */

/* m = strength (cos dip n - sin dip u): the magnetic reference, world
 * (reference._mag_reference_update);
 * NaN when the strength is not known yet. */
static void update_mag_reference(Set *s)
{
    double strength = F_(s, MAG_STRENGTH), cd, sd;
    const double *n = s->co + CO_MAG_NORTH, *u = s->co + CO_UP;
    double *m = s->f + SF_MAG_REF;
    if (isnan(strength)) {
        m[0] = m[1] = m[2] = NAN;
        return;
    }
    cd = cos(F_(s, MAG_DIP));
    sd = sin(F_(s, MAG_DIP));
    m[0] = strength * (cd * n[0] - sd * u[0]);
    m[1] = strength * (cd * n[1] - sd * u[1]);
    m[2] = strength * (cd * n[2] - sd * u[2]);
}

/* The int and float state fields reference.filter_reset (its FILTER_RESET) clears to 0,
 * to NaN ("None"), and the ones it sets to -1. */
static const int reset_zero_i[] = {
    SI_INITIALIZED, SI_HAS_GYRO_PREV, SI_HEADING_ALIGNED, SI_HAS_LP_GYRO, SI_REST_GYRO_OK,
    SI_AT_REST, SI_N_INNOVATIONS, SI_EXTERNAL_ACCEL, SI_MAG_DISTURBED, SI_SKIPPED_NIS,
    SI_SKIPPED_MAG_DISTURBED, SI_ZERO_RATE_UPDATES, SI_EXTERNAL_ACCEL_UPDATES,
    SI_MAG_REFERENCE_RENEWALS, SI_HAS_MAG_LP_GYRO, SI_MAG_NEW_FIELD_RENEWALS,
    SI_MAG_REDUCED_GAIN_UPDATES, SI_ACCEL_GATE_TIMEOUTS};
static const int reset_minus_one_i[] = {SI_LAST_ACCEL_REASON, SI_LAST_MAG_REASON};
static const int reset_nan_f[] = {SF_LAST_ACCEL_TIME, SF_MAG_DISTURBED_SINCE, SF_LAST_MAG_TIME,
                                  SF_MAG_CANDIDATE_STRENGTH, SF_MAG_CANDIDATE_DIP,
                                  SF_ACCEL_GATED_SINCE};
static const int reset_zero_f[] = {SF_ACCEL_EXTERNAL_POWER};

#define COUNT_OF(a) ((int)(sizeof(a) / sizeof((a)[0])))

/* reference.scale_tracked: the sensitivity V to the gyro scale errors is propagated (the
 * online estimate, or the published covariance's consider term alone). */
#define SCALE_TRACKED(s) (PA_((s), GYRO_SCALE_SIGMA) > 0.0 \
                          || PA_((s), PUBLISHED_GYRO_SCALE_SIGMA) > 0.0)

/* reference._scale_reset: the online gyro scale s = 0, V = 0, P_s = gyro_scale_sigma^2 I. */
static void scale_reset(Set *s)
{
    double sig = PA_(s, GYRO_SCALE_SIGMA), *ps = s->f + SF_GYRO_SCALE_COVARIANCE;
    int k;
    for (k = 0; k < 3; k++) s->f[SF_GYRO_SCALE_ERROR + k] = 0.0;
    for (k = 0; k < 27; k++) s->f[SF_GYRO_SCALE_SENSITIVITY + k] = 0.0;
    for (k = 0; k < 9; k++) ps[k] = (k % 4 == 0) ? sig * sig : 0.0;
}

/* reference.filter_reset: uninitialised, identity attitude, zero biases, P = P0 (diagonal). */
static void filter_reset(Set *s)
{
    double *p = P_(s), *q = Q_(s);
    int k;
    for (k = 0; k < COUNT_OF(reset_zero_i); k++) s->i[reset_zero_i[k]] = 0;
    for (k = 0; k < COUNT_OF(reset_minus_one_i); k++) s->i[reset_minus_one_i[k]] = -1;
    for (k = 0; k < COUNT_OF(reset_nan_f); k++) s->f[reset_nan_f[k]] = NAN;
    for (k = 0; k < COUNT_OF(reset_zero_f); k++) s->f[reset_zero_f[k]] = 0.0;
    I_(s, MAG_REFERENCE_SAMPLES) = 1;
    q[0] = q[1] = q[2] = 0.0; q[3] = 1.0;
    for (k = 0; k < 3; k++) {
        s->f[SF_GYRO_BIAS + k] = 0.0;
        s->f[SF_ACCEL_BIAS + k] = 0.0;
    }
    for (k = 0; k < 81; k++) p[k] = 0.0;
    for (k = 0; k < 9; k++) p[10 * k] = s->co[CO_P0 + k / 3];
    F_(s, TIME) = 0.0;
    F_(s, REST_TIME) = 0.0;
    F_(s, MAG_CANDIDATE_TIME) = 0.0;
    F_(s, MAG_REJECTION_TIME) = 0.0;
    for (k = 0; k < 9; k++) {
        s->f[SF_INNOVATIONS + k] = 0.0;
        s->f[SF_R_EXTERNAL + k] = 0.0;
    }
    /* the magnetic reference: learned again, or the configured one (_configure) */
    if (s->sw[SW_LEARN_MAGNETIC_REFERENCE]) {
        F_(s, MAG_STRENGTH) = NAN;
        F_(s, MAG_DIP) = NAN;
    } else {
        F_(s, MAG_STRENGTH) = PA_(s, MAGNETIC_FIELD_STRENGTH);
        F_(s, MAG_DIP) = PA_(s, MAGNETIC_DIP);
    }
    update_mag_reference(s);
    scale_reset(s);
}

/* ------------------------------------------------------------------ initialisation */

/* TRIAD (reference.triad): the attitude mapping up to r3 exactly and magnetic north to m's
 * horizontal part; 0 when m has no usable horizontal part. */
static int triad(const Set *s, const double *r3, const double *m, double *q)
{
    double mr = dot3(m, r3), h[3], hn, mn, b2[3], b3[3], c[9];
    const double *up = s->co + CO_UP, *no = s->co + CO_MAG_NORTH, *we = s->co + CO_MAG_WEST;
    int i, j;
    h[0] = m[0] - mr * r3[0];                          /* h = m - (m . r3) r3 */
    h[1] = m[1] - mr * r3[1];
    h[2] = m[2] - mr * r3[2];
    hn = norm3(h);
    mn = norm3(m);
    if (mn == 0.0 || hn < MIN_HORIZONTAL_FRACTION * mn) return 0;
    b2[0] = h[0] / hn; b2[1] = h[1] / hn; b2[2] = h[2] / hn;
    cross3(r3, b2, b3);
    /* C = body world^T: body columns (r3, b2, b3), world columns (up, north, up x north) */
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++)
            c[3 * i + j] = (r3[i] * up[j] + b2[i] * no[j]) + b3[i] * we[j];
    from_matrix(c, q);
    return 1;
}

/* The strength and dip of the field m seen with the body vertical r3
 * (reference._learn_mag_reference). */
static void learn_mag_reference(Set *s, const double *r3, const double *m)
{
    double mn = norm3(m);
    F_(s, MAG_STRENGTH) = mn;
    F_(s, MAG_DIP) = asin(clip1(-dot3(m, r3) / mn));
    update_mag_reference(s);
}

/* P_qx <- proj P_qx, P_qq <- proj P_qq proj + add (reference._project_attitude). */
static void project_attitude(Set *s, const double *pr, const double *add)
{
    double t[9], b[9], *p = P_(s);
    int i, j;
    for (j = 3; j < 9; j++) {                          /* P[0:3, 3:9] <- proj P[0:3, 3:9] */
        double x0 = p[j], x1 = p[9 + j], x2 = p[18 + j];
        for (i = 0; i < 3; i++) {
            double y = (pr[3 * i] * x0 + pr[3 * i + 1] * x1) + pr[3 * i + 2] * x2;
            p[9 * i + j] = y;
            p[9 * j + i] = y;
        }
    }
    for (i = 0; i < 3; i++)                            /* t = proj P_qq */
        for (j = 0; j < 3; j++)
            t[3 * i + j] = (pr[3 * i] * p[j] + pr[3 * i + 1] * p[9 + j]) + pr[3 * i + 2] * p[18 + j];
    for (i = 0; i < 3; i++)                            /* b = t proj */
        for (j = 0; j < 3; j++)
            b[3 * i + j] = (t[3 * i] * pr[j] + t[3 * i + 1] * pr[3 + j]) + t[3 * i + 2] * pr[6 + j];
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++) {
            double sym = (b[3 * i + j] + b[3 * j + i]) * 0.5;
            p[9 * i + j] = sym + add[3 * i + j];
        }
}

/* Give the attitude error about the world vertical the std sigma (reference.set_heading_sigma):
 * with proj = I - v v^T, P_qx <- proj P_qx, P_qq <- sym(proj P_qq proj) + sigma^2/4 v v^T. */
static void set_heading_sigma(Set *s, double sigma)
{
    double c[9], v[3], pr[9], add[9];
    const double *up = s->co + CO_UP;
    int i, j;
    if (PA_(s, INITIAL_HEADING_SIGMA) == PA_(s, INITIAL_ATTITUDE_SIGMA)) return;
    dcm(Q_(s), c);
    for (i = 0; i < 3; i++) v[i] = (c[3 * i] * up[0] + c[3 * i + 1] * up[1]) + c[3 * i + 2] * up[2];
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++) {
            pr[3 * i + j] = (i == j ? 1.0 : 0.0) - v[i] * v[j];
            add[3 * i + j] = (0.25 * sigma * sigma) * (v[i] * v[j]);
        }
    project_attitude(s, pr, add);
}

/* Give the attitude error about the horizontal axes (the tilt) the std sigma, uncorrelated
 * with the heading and the biases (reference.set_tilt_sigma): proj = v v^T, add =
 * sigma^2 / 4 (I - v v^T) with v = C(q) up. */
static void set_tilt_sigma(Set *s, double sigma)
{
    double c[9], v[3], pr[9], add[9];
    const double *up = s->co + CO_UP;
    int i, j;
    dcm(Q_(s), c);
    for (i = 0; i < 3; i++) v[i] = (c[3 * i] * up[0] + c[3 * i + 1] * up[1]) + c[3 * i + 2] * up[2];
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++) {
            pr[3 * i + j] = v[i] * v[j];
            add[3 * i + j] = (0.25 * sigma * sigma) * ((i == j ? 1.0 : 0.0) - v[i] * v[j]);
        }
    project_attitude(s, pr, add);
}

/* reference.filter_initialize(accel, mag): tilt from the accelerometer, heading from mag (TRIAD)
 * or zero; 0 when the accelerometer is (nearly) zero (no tilt). mag may be NULL. */
static int filter_initialize(Set *s, const double *a, const double *mag)
{
    double norm = norm3(a), r3[3], q[4], c[9];
    int have_q = 0, has_prev = (int)I_(s, HAS_GYRO_PREV), k;
    double prev[3];
    if (norm < 1e-9) return 0;
    for (k = 0; k < 3; k++) prev[k] = s->f[SF_GYRO_PREV + k];
    filter_reset(s);
    I_(s, HAS_GYRO_PREV) = has_prev;                   /* a sample given to predict before */
    for (k = 0; k < 3; k++) s->f[SF_GYRO_PREV + k] = prev[k];
    r3[0] = a[0] / norm; r3[1] = a[1] / norm; r3[2] = a[2] / norm;
    if (mag != NULL && s->sw[SW_USE_MAG]) have_q = triad(s, r3, mag, q);
    if (!have_q) {
        /* zero heading: z_b = r3 up_z; roll, pitch of to_euler; from_euler(roll, pitch, 0) */
        double uz = s->co[CO_UP + 2];
        double z0 = r3[0] * uz, z1 = r3[1] * uz, z2 = r3[2] * uz;
        double roll = atan2(z1, z2), pitch = asin(clip1(-z0));
        double hr = 0.5 * roll, hp = 0.5 * pitch;
        double cr = cos(hr), sr = sin(hr), cp = cos(hp), sp = sin(hp), cy = 1.0, sy = 0.0;
        q[0] = sr * cp * cy - cr * sp * sy;
        q[1] = cr * sp * cy + sr * cp * sy;
        q[2] = cr * cp * sy - sr * sp * cy;
        q[3] = cr * cp * cy + sr * sp * sy;
    } else {
        I_(s, HEADING_ALIGNED) = 1;
        if (isnan(F_(s, MAG_STRENGTH))) learn_mag_reference(s, r3, mag);
    }
    memcpy(Q_(s), q, sizeof q);
    if (s->sw[SW_SIGN_FLIP]) flip_sign(s);
    dcm(Q_(s), c);
    if (!I_(s, HEADING_ALIGNED)) set_heading_sigma(s, PA_(s, INITIAL_HEADING_SIGMA));
    for (k = 0; k < 3; k++) {
        s->f[SF_LP_ACCEL + k] = a[k];
        /* accel_world_lp = C^T a */
        s->f[SF_ACCEL_WORLD_LP + k] = (c[k] * a[0] + c[3 + k] * a[1]) + c[6 + k] * a[2];
    }
    F_(s, LAST_ACCEL_TIME) = 0.0;
    I_(s, INITIALIZED) = 1;
    return 1;
}

/* ------------------------------------------------------------------ prediction */

/* q <- normalise(q (x) exp_increment(w, dt)) (reference.exp_increment). */
static void exact_step(double *q, double w0, double w1, double w2, double dt)
{
    double e1 = q[0], e2 = q[1], e3 = q[2], eta = q[3];
    double rate = sqrt(w0 * w0 + w1 * w1 + w2 * w2);
    double half = 0.5 * rate * dt, sinc, b1, b2, b3, b0, x, y, z, w, n;
    if (half < 1e-4) {
        sinc = 0.5 * dt * (1.0 - half * half / 6.0);
        b0 = cos(half);
    } else {                                          /* sin and cos of one angle: sincos */
        sinc = sin(half) / rate;
        b0 = cos(half);
    }
    b1 = w0 * sinc; b2 = w1 * sinc; b3 = w2 * sinc;
    x = eta * b1 + b0 * e1 + e2 * b3 - e3 * b2;
    y = eta * b2 + b0 * e2 + e3 * b1 - e1 * b3;
    z = eta * b3 + b0 * e3 + e1 * b2 - e2 * b1;
    w = eta * b0 - e1 * b1 - e2 * b2 - e3 * b3;
    n = sqrt(x * x + y * y + z * z + w * w);
    q[0] = x / n; q[1] = y / n; q[2] = z / n; q[3] = w / n;
}

/* Suh's third-order step as one product q (x) p (reference.suh3_increment). */
static void suh3_step(double *q, const double *w, const double *wp, double dt)
{
    double w2 = dot3(w, w), t2 = dt * dt;
    double a = 0.75 * dt - w2 * t2 * dt / 48.0;
    double b = 0.25 * dt, c = t2 / 24.0, x[3], p[4], o[4], n;
    double a1 = q[0], a2 = q[1], a3 = q[2], a0 = q[3], b1, b2, b3, b0;
    cross3(w, wp, x);
    p[0] = a * w[0] - b * wp[0] - c * x[0];
    p[1] = a * w[1] - b * wp[1] - c * x[1];
    p[2] = a * w[2] - b * wp[2] - c * x[2];
    p[3] = 1.0 - w2 * t2 / 6.0 + c * dot3(w, wp);
    b1 = p[0]; b2 = p[1]; b3 = p[2]; b0 = p[3];
    o[0] = a0 * b1 + b0 * a1 + a2 * b3 - a3 * b2;     /* reference.qmul */
    o[1] = a0 * b2 + b0 * a2 + a3 * b1 - a1 * b3;
    o[2] = a0 * b3 + b0 * a3 + a1 * b2 - a2 * b1;
    o[3] = a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3;
    n = sqrt(((o[0] * o[0] + o[1] * o[1]) + o[2] * o[2]) + o[3] * o[3]);
    q[0] = o[0] / n; q[1] = o[1] / n; q[2] = o[2] / n; q[3] = o[3] / n;
}

/* Low-pass the raw gyro, decide the gyro half of the rest condition
 * (reference._rest_gyro_window). */
static void rest_gyro_window(Set *s, const double *y, double dt)
{
    double *lp = s->f + SF_LP_GYRO, l0, l1, l2, thr2, d0, d1, d2;
    if (!I_(s, HAS_LP_GYRO)) {
        l0 = y[0]; l1 = y[1]; l2 = y[2];
    } else {
        double a = memo_exp(s, MEMO_REST_GYRO, -dt / PA_(s, REST_FILTER_TIME_CONSTANT));
        double b = 1.0 - a;
        l0 = a * lp[0] + b * y[0]; l1 = a * lp[1] + b * y[1]; l2 = a * lp[2] + b * y[2];
    }
    lp[0] = l0; lp[1] = l1; lp[2] = l2;
    I_(s, HAS_LP_GYRO) = 1;
    thr2 = pow(PA_(s, REST_GYRO_THRESHOLD), 2.0);
    d0 = y[0] - l0; d1 = y[1] - l1; d2 = y[2] - l2;
    I_(s, REST_GYRO_OK) = (l0 * l0 + l1 * l1 + l2 * l2 < thr2 &&
                           d0 * d0 + d1 * d1 + d2 * d2 < thr2);
}

/* Low-pass the raw gyro for the new-field rule (reference._mag_rotation_window). */
static void mag_rotation_window(Set *s, const double *y, double dt)
{
    double *lp = s->f + SF_MAG_LP_GYRO;
    if (!I_(s, HAS_MAG_LP_GYRO)) {
        lp[0] = y[0]; lp[1] = y[1]; lp[2] = y[2];
    } else {
        double a = memo_exp(s, MEMO_REST_GYRO, -dt / PA_(s, REST_FILTER_TIME_CONSTANT));
        double b = 1.0 - a;
        lp[0] = a * lp[0] + b * y[0]; lp[1] = a * lp[1] + b * y[1]; lp[2] = a * lp[2] + b * y[2];
    }
    I_(s, HAS_MAG_LP_GYRO) = 1;
}

/* The upper 3x6 block [F11, F12] of F = expm(A dt), row-major (reference.transition). */
static void transition_top(Set *s, double w0, double w1, double w2, double dt, double *t)
{
    double a, b, c, rate2, theta2, s1, c1, s2, d0, d1, d2, xy, xz, yz;
    double sx, sy, sz, cx, cy, cz, cxy, cxz, cyz, txy, txz, tyz;
    if (s->sw[SW_A_MATRIX_BLOCK] == A_MATRIX_BLOCK_ZERO) {   /* F11 = I, F12 = -dt/2 I */
        double h = -0.5 * dt;
        double z[18] = {1.0, 0.0, 0.0, h, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, h, 0.0,
                        0.0, 0.0, 1.0, 0.0, 0.0, h};
        memcpy(t, z, sizeof z);
        return;
    }
    a = w0 * w0; b = w1 * w1; c = w2 * w2;
    rate2 = a + b + c;
    theta2 = rate2 * dt * dt;
    if (theta2 < SMALL_ANGLE * SMALL_ANGLE) {         /* series of sin, 1 - cos, x - sin */
        s1 = dt * (1.0 - theta2 / 6.0 * (1.0 - theta2 / 20.0));
        c1 = dt * dt * (0.5 - theta2 / 24.0 * (1.0 - theta2 / 30.0));
        s2 = memo_cube(s, MEMO_DT_CUBED, dt)
             * (1.0 / 6.0 - theta2 / 120.0 * (1.0 - theta2 / 42.0));
    } else {
        double rate = sqrt(rate2), sn = sin(rate * dt);
        s1 = sn / rate;
        c1 = (1.0 - cos(rate * dt)) / rate2;
        s2 = (dt - sn / rate) / rate2;
    }
    d0 = -(b + c); d1 = -(a + c); d2 = -(a + b);      /* diagonal of [w x]^2 */
    xy = w0 * w1; xz = w0 * w2; yz = w1 * w2;
    sx = s1 * w0; sy = s1 * w1; sz = s1 * w2;
    cx = c1 * w0; cy = c1 * w1; cz = c1 * w2;
    cxy = c1 * xy; cxz = c1 * xz; cyz = c1 * yz;
    txy = s2 * xy; txz = s2 * xz; tyz = s2 * yz;
    /* F11 = I - s1 [w x] + c1 [w x]^2, F12 = -0.5 (dt I - c1 [w x] + s2 [w x]^2) */
    t[0] = 1.0 + c1 * d0; t[1] = sz + cxy; t[2] = cxz - sy;
    t[3] = -0.5 * (dt + s2 * d0); t[4] = -0.5 * (cz + txy); t[5] = -0.5 * (txz - cy);
    t[6] = cxy - sz; t[7] = 1.0 + c1 * d1; t[8] = sx + cyz;
    t[9] = -0.5 * (txy - cz); t[10] = -0.5 * (dt + s2 * d1); t[11] = -0.5 * (cx + tyz);
    t[12] = sy + cxz; t[13] = cyz - sx; t[14] = 1.0 + c1 * d2;
    t[15] = -0.5 * (cy + txz); t[16] = -0.5 * (tyz - cx); t[17] = -0.5 * (dt + s2 * d2);
}

/* P <- F P F^T + Q_d (reference.filter_predict, reference.process_noise). F is the identity
 * outside its attitude rows [F11, F12, 0]: only P's attitude rows and columns change; the
 * attitude block's upper triangle is mirrored, so P stays exactly symmetric. */
static void propagate_covariance(Set *s, double w0, double w1, double w2, double dt)
{
    double f[18], t[27], *p = P_(s), q11, q12, q22, q33;
    int i, j, k;
    transition_top(s, w0, w1, w2, dt, f);
    if (s->sw[SW_PROCESS_NOISE] == PROCESS_NOISE_CONTINUOUS) {
        double qg = CO_(s, QG), qbg = CO_(s, QBG), qba = CO_(s, QBA);
        /* 0.25 sg^2 dt + sbg^2 dt^3 / 12 */
        q11 = qg * dt + qbg * memo_cube(s, MEMO_DT_CUBED, dt) / 12.0;
        q12 = -0.25 * qbg * dt * dt;                  /* -sbg^2 dt^2 / 4 */
        q22 = qbg * dt;
        q33 = qba * dt;
    } else {
        q11 = CO_(s, QG); q12 = 0.0; q22 = CO_(s, QBG); q33 = CO_(s, QBA);
    }
    for (j = 0; j < 9; j++) {                         /* T = [F11 F12] P[0:6, :] (3, 9) */
        double p0 = p[j], p1 = p[9 + j], p2 = p[18 + j], p3 = p[27 + j], p4 = p[36 + j];
        double p5 = p[45 + j];
        for (i = 0; i < 3; i++) {
            const double *fi = f + 6 * i;
            t[9 * i + j] = ((((fi[0] * p0 + fi[1] * p1) + fi[2] * p2) + fi[3] * p3)
                            + fi[4] * p4) + fi[5] * p5;
        }
    }
    for (i = 0; i < 3; i++) {
        const double *ti = t + 9 * i;
        for (j = i; j < 3; j++) {                     /* attitude block: T [F11 F12]^T */
            const double *fj = f + 6 * j;
            double acc = ((((ti[0] * fj[0] + ti[1] * fj[1]) + ti[2] * fj[2]) + ti[3] * fj[3])
                          + ti[4] * fj[4]) + ti[5] * fj[5];
            if (i == j) acc += q11;
            p[9 * i + j] = acc;
            p[9 * j + i] = acc;
        }
        for (j = 3; j < 9; j++) {                     /* attitude rows x bias columns: T */
            double v = ti[j];
            if (j == i + 3) v += q12;
            p[9 * i + j] = v;
            p[9 * j + i] = v;
        }
    }
    for (k = 3; k < 6; k++) p[10 * k] += q22;
    for (k = 6; k < 9; k++) p[10 * k] += q33;
}

/* The rate of a step whose gyro samples lag their stamps by d = gyro_delay
 * (reference._delayed_rate): 0.5 (y + prev) + d (y - prev) / dt. */
static void delayed_rate(const Set *s, const double *y, const double *prev, double dt,
                         double *r)
{
    double c = PA_(s, GYRO_DELAY) / dt;
    int k;
    for (k = 0; k < 3; k++) r[k] = 0.5 * (y[k] + prev[k]) + c * (y[k] - prev[k]);
}

/* P11 += 0.25 (k |w|)^2 dt (I - u u^T), k = gyro_rate_noise, u = C(q) e_z
 * (reference._add_rate_noise): the tilt a gyro scale-factor or misalignment error turns per
 * step grows with the rate. */
static void add_rate_noise(Set *s, double w0, double w1, double w2, double dt)
{
    double k = PA_(s, GYRO_RATE_NOISE), *p = P_(s), c[9], u[3];
    double v = 0.25 * (k * k) * (w0 * w0 + w1 * w1 + w2 * w2) * dt;
    int i, j;
    dcm(Q_(s), c);
    u[0] = c[2]; u[1] = c[5]; u[2] = c[8];
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++)
            p[9 * i + j] += v * ((i == j ? 1.0 : 0.0) - u[i] * u[j]);
}

/* reference._scale_propagate: V <- F V + [-F12 diag(y); 0; 0] over the step of the rate
 * w (bias-corrected) and y = w + b_g; only the attitude rows of V change. */
static void scale_propagate(Set *s, double w0, double w1, double w2, double y0, double y1,
                            double y2, double dt)
{
    double f[18], *v = s->f + SF_GYRO_SCALE_SENSITIVITY, t[9], y[3] = {y0, y1, y2};
    int i, j;
    transition_top(s, w0, w1, w2, dt, f);
    for (i = 0; i < 3; i++) {
        const double *fi = f + 6 * i;
        for (j = 0; j < 3; j++)
            t[3 * i + j] = (((((fi[0] * v[j] + fi[1] * v[3 + j]) + fi[2] * v[6 + j])
                              + fi[3] * v[9 + j]) + fi[4] * v[12 + j]) + fi[5] * v[15 + j])
                           - fi[3 + j] * y[j];
    }
    for (i = 0; i < 9; i++) v[i] = t[i];
}

/* reference._scale_update, after the filter's gain K (9, 3, row-major) of an update with
 * H V = hv (3, 3) and S = H P H^T + R = sv (upper triangle): V <- U = V - K hv; with learn,
 * K_s = P_s hv^T (S + hv P_s hv^T)^-1, ds = K_s z, s += ds, P_s -= K_s hv P_s, and
 * dx += U ds. */
static void scale_update(Set *s, const double *kg, const double *hv_in, const double *sv,
                         const double *z, int learn, double *dx)
{
    double *v = s->f + SF_GYRO_SCALE_SENSITIVITY, *ps = s->f + SF_GYRO_SCALE_COVARIANCE;
    double *se = s->f + SF_GYRO_SCALE_ERROR, a[9], st[9], tp[6], m[6], mi[9], ks[9], ds[3];
    double kh[9], np[9], hv[9];
    int i, j, k;
    for (i = 0; i < 9; i++) hv[i] = hv_in[i];     /* hv may point into V (the zero-rate H) */
    for (i = 0; i < 9; i++)                                   /* U = V - K hv */
        for (j = 0; j < 3; j++)
            v[3 * i + j] -= (kg[3 * i] * hv[j] + kg[3 * i + 1] * hv[3 + j])
                            + kg[3 * i + 2] * hv[6 + j];
    if (!learn) return;
    for (i = 0; i < 3; i++)                                   /* a = hv P_s */
        for (j = 0; j < 3; j++)
            a[3 * i + j] = (hv[3 * i] * ps[j] + hv[3 * i + 1] * ps[3 + j])
                           + hv[3 * i + 2] * ps[6 + j];
    for (i = 0; i < 3; i++)                                   /* hv P_s hv^T */
        for (j = 0; j < 3; j++)
            st[3 * i + j] = (a[3 * i] * hv[3 * j] + a[3 * i + 1] * hv[3 * j + 1])
                            + a[3 * i + 2] * hv[3 * j + 2];
    tp[0] = sv[0] + st[0];
    tp[1] = sv[1] + 0.5 * (st[1] + st[3]);
    tp[2] = sv[2] + 0.5 * (st[2] + st[6]);
    tp[3] = sv[3] + st[4];
    tp[4] = sv[4] + 0.5 * (st[5] + st[7]);
    tp[5] = sv[5] + st[8];
    if (!inv_sym3(tp, m)) return;
    mi[0] = m[0]; mi[1] = m[1]; mi[2] = m[2];
    mi[3] = m[1]; mi[4] = m[3]; mi[5] = m[4];
    mi[6] = m[2]; mi[7] = m[4]; mi[8] = m[5];
    for (i = 0; i < 3; i++)                                   /* K_s = (hv P_s)^T M */
        for (j = 0; j < 3; j++)
            ks[3 * i + j] = (a[i] * mi[j] + a[3 + i] * mi[3 + j]) + a[6 + i] * mi[6 + j];
    for (i = 0; i < 3; i++)
        ds[i] = (ks[3 * i] * z[0] + ks[3 * i + 1] * z[1]) + ks[3 * i + 2] * z[2];
    for (i = 0; i < 3; i++) se[i] += ds[i];
    for (i = 0; i < 3; i++)                                   /* K_s hv P_s = K_s a */
        for (j = 0; j < 3; j++)
            kh[3 * i + j] = (ks[3 * i] * a[j] + ks[3 * i + 1] * a[3 + j]) + ks[3 * i + 2] * a[6 + j];
    for (i = 0; i < 9; i++) np[i] = ps[i] - kh[i];
    for (i = 0; i < 3; i++)                                   /* symmetric */
        for (j = 0; j < 3; j++) ps[3 * i + j] = 0.5 * (np[3 * i + j] + np[3 * j + i]);
    for (k = 0; k < 9; k++)                                   /* dx += U ds */
        dx[k] += (v[3 * k] * ds[0] + v[3 * k + 1] * ds[1]) + v[3 * k + 2] * ds[2];
}

/* reference.gyro_scale_on: any of gyro_scale_x, _y, _z other than 1. */
static int gyro_scale_on(const Set *s)
{
    return PA_(s, GYRO_SCALE_X) != 1.0 || PA_(s, GYRO_SCALE_Y) != 1.0
        || PA_(s, GYRO_SCALE_Z) != 1.0;
}

/* reference.scale_gyro: out = (s_x y_x, s_y y_y, s_z y_z). */
static void scale_gyro(const Set *s, const double *y, double *out)
{
    out[0] = PA_(s, GYRO_SCALE_X) * y[0];
    out[1] = PA_(s, GYRO_SCALE_Y) * y[1];
    out[2] = PA_(s, GYRO_SCALE_Z) * y[2];
}

/* reference.filter_predict(gyro, dt): propagate the attitude and the covariance over one step
 * ending at this sample (dt > 0 and the gyro finite: the caller's rules ensure both).
 * bridge (a bridged IMU gap): exact with the mean of the two samples, whatever the
 * integrator and gyro_step_rate (reference.filter_predict). */
static void filter_predict(Set *s, const double *y_raw, double dt, int bridge)
{
    double *prev = s->f + SF_GYRO_PREV, *q = Q_(s), ys[3];
    const double *y = y_raw;
    const double *bg = s->f + SF_GYRO_BIAS;
    int has_prev = (int)I_(s, HAS_GYRO_PREV);
    double pv[3] = {prev[0], prev[1], prev[2]}, w0, w1, w2;
    if (gyro_scale_on(s)) {
        scale_gyro(s, y_raw, ys);
        y = ys;
    }
    if (PA_(s, GYRO_SCALE_SIGMA) > 0.0) {          /* the online scale: (1 + s) y */
        const double *se = s->f + SF_GYRO_SCALE_ERROR;
        double y0 = y[0], y1 = y[1], y2 = y[2];
        ys[0] = y0 * (1.0 + se[0]); ys[1] = y1 * (1.0 + se[1]); ys[2] = y2 * (1.0 + se[2]);
        y = ys;
    }
    prev[0] = y[0]; prev[1] = y[1]; prev[2] = y[2];
    I_(s, HAS_GYRO_PREV) = 1;
    if (!I_(s, INITIALIZED)) return;
    if (s->sw[SW_INTEGRATOR] == INTEGRATOR_EXACT || bridge) {
        if ((s->sw[SW_GYRO_STEP_RATE] == GYRO_STEP_RATE_MEAN || bridge) && has_prev) {
            w0 = 0.5 * (y[0] + pv[0]) - bg[0];       /* mean of the two samples - b_g */
            w1 = 0.5 * (y[1] + pv[1]) - bg[1];
            w2 = 0.5 * (y[2] + pv[2]) - bg[2];
        } else {
            w0 = y[0] - bg[0]; w1 = y[1] - bg[1]; w2 = y[2] - bg[2];
        }
        if (PA_(s, GYRO_DELAY) > 0.0 && has_prev && !bridge) {
            double r[3];
            delayed_rate(s, y, pv, dt, r);
            w0 = r[0] - bg[0]; w1 = r[1] - bg[1]; w2 = r[2] - bg[2];
        }
        exact_step(q, w0, w1, w2, dt);
    } else {
        double w[3], wp[3];
        w0 = y[0] - bg[0]; w1 = y[1] - bg[1]; w2 = y[2] - bg[2];
        w[0] = w0; w[1] = w1; w[2] = w2;
        if (has_prev) {
            wp[0] = pv[0] - bg[0]; wp[1] = pv[1] - bg[1]; wp[2] = pv[2] - bg[2];
        } else {
            wp[0] = w0; wp[1] = w1; wp[2] = w2;
        }
        suh3_step(q, w, wp, dt);
    }
    if (s->sw[SW_SIGN_FLIP] && q[3] < 0.0) {
        q[0] = -q[0]; q[1] = -q[1]; q[2] = -q[2]; q[3] = -q[3];
    }
    F_(s, TIME) += dt;
    if (s->sw[SW_REST_DETECTION]) rest_gyro_window(s, y, dt);
    if (s->sw[SW_USE_MAG] && PA_(s, MAG_NEW_FIELD_TIME) > 0.0) mag_rotation_window(s, y, dt);
    propagate_covariance(s, w0, w1, w2, dt);
    if (SCALE_TRACKED(s))
        scale_propagate(s, w0, w1, w2, w0 + bg[0], w1 + bg[1], w2 + bg[2], dt);
    if (PA_(s, GYRO_RATE_NOISE) > 0.0) add_rate_noise(s, w0, w1, w2, dt);
}

/* ------------------------------------------------------------------ updates */

/* Fold dx = [q_e, d b_g, d b_a] into the nominal state (reference._apply_error):
 * q <- normalise(q (x) [q_e, 1]), biases += d b (when biases). */
static void apply_error(Set *s, const double *dx, int biases)
{
    double *q = Q_(s), d1 = dx[0], d2 = dx[1], d3 = dx[2];
    double e1 = q[0], e2 = q[1], e3 = q[2], eta = q[3], x, y, z, w, n;
    int k;
    x = eta * d1 + e1 + e2 * d3 - e3 * d2;
    y = eta * d2 + e2 + e3 * d1 - e1 * d3;
    z = eta * d3 + e3 + e1 * d2 - e2 * d1;
    w = eta - e1 * d1 - e2 * d2 - e3 * d3;
    n = sqrt(x * x + y * y + z * z + w * w);
    if (s->sw[SW_SIGN_FLIP] && w < 0.0) n = -n;
    q[0] = x / n; q[1] = y / n; q[2] = z / n; q[3] = w / n;
    if (biases)
        for (k = 0; k < 6; k++) s->f[SF_GYRO_BIAS + k] += dx[3 + k];
}

/* Joseph's form for the gain K = P H^T M of correct (reference._joseph): P <- P - B B^T with
 * the columns b0..b2 (9 each) of B = P H^T L^-T, on the upper triangle, then mirrored. */
static void joseph_rank3(double *restrict p, const double *restrict b0,
                         const double *restrict b1, const double *restrict b2)
{
    int i, j;
    for (i = 0; i < 9; i++) {
        double bi0 = b0[i], bi1 = b1[i], bi2 = b2[i];
        double *row = p + 9 * i;
        for (j = i; j < 9; j++)                        /* P_ij - (B B^T)_ij */
            row[j] = row[j] - ((bi0 * b0[j] + bi1 * b1[j]) + bi2 * b2[j]);
    }
    for (i = 1; i < 9; i++)                            /* P_ji = P_ij */
        for (j = 0; j < i; j++) p[9 * i + j] = p[9 * j + i];
}

/* The Kalman correction for the innovation z with the Jacobian rows hp = H P (3, 9), the
 * innovation covariance sfull = H P H^T (3, 3) and R = r (reference._correct): S = L L^T,
 * M = S^-1 = L^-T L^-1, K = P H^T M; the correction K z = P H^T (M z). Joseph's form
 * (I - K H) P (I - K H)^T + K R K^T is P - B B^T + U U^T with B = P H^T L^-T and
 * U = P H^T (M L - L^-T); M is computed as L^-T L^-1, so U is M's rounding alone and
 * U U^T ~ eps^2 B B^T lies below half an ulp of P: it changed no bit of P in about 160 000
 * updates of eight configurations, and is left out (P - B B^T, symmetric by construction).
 * gate > 0: an innovation with NIS above it is not applied. */
static Update correct(Set *s, const double *z, const double *hp, const double *sfull,
                      const double *r, double gate, int reason_singular, int reason_gate,
                      const double *hv)
{
    Update out = {0, RS_OK, NAN};
    double sv[6], l[6], *p = P_(s);
    double i00, i11, i22, i10, i21, i20, w0, w1, w2, nis;
    double l00, l10, l11, l20, l21, l22, k0, k1, k2, b0[9], b1[9], b2[9], dx[9];
    int j;
    sv[0] = sfull[0] + r[0];
    sv[1] = ((sfull[1] + r[1]) + (sfull[3] + r[3])) * 0.5;   /* symmetric S */
    sv[2] = ((sfull[2] + r[2]) + (sfull[6] + r[6])) * 0.5;
    sv[3] = sfull[4] + r[4];
    sv[4] = ((sfull[5] + r[5]) + (sfull[7] + r[7])) * 0.5;
    sv[5] = sfull[8] + r[8];
    if (!cholesky3(sv, l)) {
        out.reason = reason_singular;
        return out;
    }
    l00 = l[0]; l10 = l[1]; l11 = l[2]; l20 = l[3]; l21 = l[4]; l22 = l[5];
    i00 = 1.0 / l00; i11 = 1.0 / l11; i22 = 1.0 / l22;      /* L^-1 (lower triangular) */
    i10 = -l10 * i00 * i11;
    i21 = -l21 * i11 * i22;
    i20 = (l10 * l21 - l11 * l20) * i00 * i11 * i22;
    w0 = i00 * z[0];                                           /* L^-1 z */
    w1 = i10 * z[0] + i11 * z[1];
    w2 = i20 * z[0] + i21 * z[1] + i22 * z[2];
    nis = w0 * w0 + w1 * w1 + w2 * w2;
    out.nis = nis;
    if (gate > 0.0 && nis > gate) {
        out.reason = reason_gate;
        return out;
    }
    k0 = i00 * w0 + i10 * w1 + i20 * w2;                       /* M z = L^-T (L^-1 z) */
    k1 = i11 * w1 + i21 * w2;
    k2 = i22 * w2;
    for (j = 0; j < 9; j++) {                       /* B^T = L^-1 (H P), (K z)^T = (M z)^T H P */
        double h0 = hp[j], h1 = hp[9 + j], h2 = hp[18 + j];
        b0[j] = i00 * h0;                                      /* L^-1 is lower triangular */
        b1[j] = i10 * h0 + i11 * h1;
        b2[j] = (i20 * h0 + i21 * h1) + i22 * h2;
        dx[j] = (k0 * h0 + k1 * h1) + k2 * h2;
    }
    if (hv != NULL) {                 /* the online gyro scale: K = B L^-1 (9, 3) */
        double kg[27];
        for (j = 0; j < 9; j++) {
            kg[3 * j] = (b0[j] * i00 + b1[j] * i10) + b2[j] * i20;
            kg[3 * j + 1] = b1[j] * i11 + b2[j] * i21;
            kg[3 * j + 2] = b2[j] * i22;
        }
        scale_update(s, kg, hv, sv, z, PA_(s, GYRO_SCALE_SIGMA) > 0.0, dx);
    }
    joseph_rank3(p, b0, b1, b2);
    apply_error(s, dx, 1);
    out.accepted = 1;
    out.reason = RS_OK;
    return out;
}

/* Low-pass the accelerometer and update the rest state (the first half of
 * reference._rest_accel_window); 1 when the zero-rate update applies (at rest, with a
 * low-passed gyro). */
static int rest_accel_state(Set *s, const double *y, double dt)
{
    double *lp = s->f + SF_LP_ACCEL, a, b, l0, l1, l2, d0, d1, d2, thr = PA_(s, REST_ACCEL_THRESHOLD);
    a = memo_exp(s, MEMO_REST_ACCEL, -dt / PA_(s, REST_FILTER_TIME_CONSTANT));
    b = 1.0 - a;
    l0 = a * lp[0] + b * y[0]; l1 = a * lp[1] + b * y[1]; l2 = a * lp[2] + b * y[2];
    lp[0] = l0; lp[1] = l1; lp[2] = l2;
    d0 = y[0] - l0; d1 = y[1] - l1; d2 = y[2] - l2;
    if (I_(s, REST_GYRO_OK) && d0 * d0 + d1 * d1 + d2 * d2 < pow(thr, 2.0))
        F_(s, REST_TIME) += dt;
    else
        F_(s, REST_TIME) = 0.0;
    I_(s, AT_REST) = F_(s, REST_TIME) > 0.0 && F_(s, REST_TIME) >= PA_(s, REST_MIN_DURATION);
    return I_(s, AT_REST) && I_(s, HAS_LP_GYRO);
}

/* Low-pass the accelerometer, update the rest state, apply the zero-rate update at rest
 * (reference._rest_accel_window): z = lp(y_g) - b_g, H = [0, I, 0], R = zero_rate_noise^2 I. */
static void rest_accel_window(Set *s, const double *y, double dt)
{
    if (rest_accel_state(s, y, dt)) {
        const double *g = s->f + SF_LP_GYRO, *bg = s->f + SF_GYRO_BIAS, *p = P_(s);
        double z[3], hp[27], sf[9], r[9], rz = CO_(s, R_ZERO_RATE);
        Update res;
        int i, j;
        z[0] = g[0] - bg[0]; z[1] = g[1] - bg[1]; z[2] = g[2] - bg[2];
        for (i = 0; i < 3; i++)                               /* H P = P[3:6, :] */
            for (j = 0; j < 9; j++) hp[9 * i + j] = p[9 * (3 + i) + j];
        for (i = 0; i < 3; i++)                               /* H P H^T = P[3:6, 3:6] */
            for (j = 0; j < 3; j++) {
                sf[3 * i + j] = hp[9 * i + 3 + j];
                r[3 * i + j] = (i == j) ? rz : 0.0;
            }
        res = correct(s, z, hp, sf, r, 0.0, RS_ACCEL_SINGULAR_INNOVATION_COVARIANCE, RS_OK,
                      SCALE_TRACKED(s) ? s->f + SF_GYRO_SCALE_SENSITIVITY + 9
                                                     : NULL);   /* H V = V[3:6] */
        if (res.accepted) I_(s, ZERO_RATE_UPDATES) += 1;
    }
}

/* Low-pass the specific force in the world frame, return it in body axes
 * (reference._lowpass_world):
 * lp <- a lp + (1 - a) C^T y, y <- C lp. */
/* C of the attitude accel_delay d before now, q (x) exp(-w d) with w the latest raw gyro
 * sample minus the bias (reference._delayed_dcm). */
static void delayed_dcm(const Set *s, double *c)
{
    const double *g = s->f + SF_GYRO_PREV, *bg = s->f + SF_GYRO_BIAS, *q = Q_(s);
    double ql[4] = {q[0], q[1], q[2], q[3]};
    exact_step(ql, -(g[0] - bg[0]), -(g[1] - bg[1]), -(g[2] - bg[2]), PA_(s, ACCEL_DELAY));
    dcm(ql, c);
}

static void lowpass_world(Set *s, double *y, double dt)
{
    double c[9], cw[9], a, b, *lp = s->f + SF_ACCEL_WORLD_LP, l0, l1, l2, w0, w1, w2, d0, d1, d2;
    dcm(Q_(s), c);
    if (PA_(s, ACCEL_DELAY) > 0.0) delayed_dcm(s, cw);
    else memcpy(cw, c, sizeof c);
    a = memo_exp(s, MEMO_LOWPASS, -dt / PA_(s, ACCEL_LOWPASS_TIME_CONSTANT));
    b = 1.0 - a;
    w0 = cw[0] * y[0] + cw[3] * y[1] + cw[6] * y[2];
    w1 = cw[1] * y[0] + cw[4] * y[1] + cw[7] * y[2];
    w2 = cw[2] * y[0] + cw[5] * y[1] + cw[8] * y[2];
    l0 = a * lp[0] + b * w0;
    l1 = a * lp[1] + b * w1;
    l2 = a * lp[2] + b * w2;
    lp[0] = l0; lp[1] = l1; lp[2] = l2;
    d0 = w0 - l0; d1 = w1 - l1; d2 = w2 - l2;   /* the power about the low-pass */
    F_(s, ACCEL_EXTERNAL_POWER) = a * F_(s, ACCEL_EXTERNAL_POWER) + b * (d0 * d0 + d1 * d1 + d2 * d2);
    y[0] = c[0] * l0 + c[1] * l1 + c[2] * l2;
    y[1] = c[3] * l0 + c[4] * l1 + c[5] * l2;
    y[2] = c[6] * l0 + c[7] * l1 + c[8] * l2;
}

/* Suh's adaptive external-acceleration covariance (reference._adapt_external_accel): U = mean of
 * r r^T over the last three innovations = sum lambda_i u_i u_i^T, mu_i = u_i^T S0 u_i with
 * S0 = H P H^T + R; R_ext = sum over lambda_i > mu_i of (lambda_i - mu_i) u_i u_i^T when
 * max(lambda_i - mu_i) >= gamma. Adds R_ext to r (3x3, in place). */
static void adapt_external_accel(Set *s, const double *z, const double *s0, double *r)
{
    double *hist = s->f + SF_INNOVATIONS, *rext = s->f + SF_R_EXTERNAL;
    double u[9], lam[3], v[9], mu[3], ex[3], emax;
    int64_t n = I_(s, N_INNOVATIONS);
    int i, j, k;
    for (k = 0; k < 3; k++) hist[3 * (n % WINDOW) + k] = z[k];
    I_(s, N_INNOVATIONS) = n + 1;
    I_(s, EXTERNAL_ACCEL) = 0;
    for (k = 0; k < 9; k++) rext[k] = 0.0;
    if (n + 1 < WINDOW || !finite3(z)) return;
    for (i = 0; i < 3; i++)                                   /* U = hist^T hist / 3 */
        for (j = 0; j < 3; j++) {
            double acc = 0.0;
            for (k = 0; k < WINDOW; k++) acc += hist[3 * k + i] * hist[3 * k + j];
            u[3 * i + j] = acc / WINDOW;
        }
    jacobi_eig3(u, lam, v);
    emax = -INFINITY;
    for (k = 0; k < 3; k++) {                                 /* mu_k = v_k^T S0 v_k */
        double acc = 0.0;
        for (i = 0; i < 3; i++)
            for (j = 0; j < 3; j++) acc += v[3 * i + k] * s0[3 * i + j] * v[3 * j + k];
        mu[k] = acc;
        ex[k] = lam[k] - mu[k];
        if (ex[k] > emax || isnan(ex[k])) emax = ex[k];
    }
    if (!(emax >= PA_(s, EXTERNAL_ACCEL_GAMMA))) return;
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++) {
            double acc = 0.0;
            for (k = 0; k < 3; k++)
                if (ex[k] > 0.0) acc += v[3 * i + k] * ex[k] * v[3 * j + k];
            rext[3 * i + j] = acc;
        }
    I_(s, EXTERNAL_ACCEL) = 1;
    I_(s, EXTERNAL_ACCEL_UPDATES) += 1;
    for (k = 0; k < 9; k++) r[k] += rext[k];
}

/* R = the message's covariance cov (3x3 row-major) or, when cov is NULL, r_diag I; 0 when the
 * measurement y or cov is not finite (the filter's non_finite rejection). */
static int measurement_covariance(const double *y, const double *cov, double r_diag, double *r)
{
    int k;
    if (cov != NULL) {
        for (k = 0; k < 9; k++) r[k] = cov[k];
    } else {
        for (k = 0; k < 9; k++) r[k] = (k % 4 == 0) ? r_diag : 0.0;
    }
    return finite3(y) && (cov == NULL || (finite3(r) && finite3(r + 3) && finite3(r + 6)));
}

/* The NIS gate of this accelerometer update (reference._accel_gate): accel_nis_gate, or 0
 * (open) once the NIS has stayed above it for accel_gate_timeout (> 0) of filter time; at the
 * opening (the last update was gated) the tilt gets initial_attitude_sigma again. */
static double accel_gate(Set *s)
{
    double gate = PA_(s, ACCEL_NIS_GATE), timeout = PA_(s, ACCEL_GATE_TIMEOUT);
    double since = F_(s, ACCEL_GATED_SINCE);
    if (gate > 0.0 && timeout > 0.0 && !isnan(since) && F_(s, TIME) - since >= timeout) {
        /* opening: the tilt is lost, not the biases (they keep their estimates) */
        if (I_(s, LAST_ACCEL_REASON) == RS_ACCEL_NIS_GATE)
            set_tilt_sigma(s, PA_(s, INITIAL_ATTITUDE_SIGMA));
        return 0.0;
    }
    return gate;
}

/* After an accelerometer update (reference._accel_gate_after): note when its NIS went above
 * accel_nis_gate (NaN again once one passes it); count those accepted by the open gate. */
static void accel_gate_after(Set *s, double gate, double nis)
{
    if (!(PA_(s, ACCEL_NIS_GATE) > 0.0) || isnan(nis)) return;
    if (nis > PA_(s, ACCEL_NIS_GATE)) {
        if (isnan(F_(s, ACCEL_GATED_SINCE))) F_(s, ACCEL_GATED_SINCE) = F_(s, TIME);
        if (gate == 0.0) I_(s, ACCEL_GATE_TIMEOUTS) += 1;
    } else {
        F_(s, ACCEL_GATED_SINCE) = NAN;
    }
}

/* reference.filter_update_accel(y, cov, gap_check): tilt and accelerometer bias. H = [2 [c x],
 * 0, I] with c = C(q) g, innovation y - c - b_a. cov: the message's R (3x3) or NULL
 * (accel_noise^2 I). gap_check: the sample ending a bridged gap, checked by core_on_imu
 * instead of the NIS gate (gate and its timer untouched). */
static Update filter_update_accel(Set *s, const double *y_in, const double *cov, int gap_check)
{
    Update out = {0, RS_OK, NAN};
    double y[3] = {y_in[0], y_in[1], y_in[2]}, r[9], dt, c0, c1, c2, z[3], h[3], gate;
    double hp[27], sf[9], *p = P_(s), hv[9];
    const double *q = Q_(s), *ba = s->f + SF_ACCEL_BIAS;
    double gz = CO_(s, G_Z);
    int i, j, k;
    if (!I_(s, INITIALIZED)) {
        out.reason = RS_OK;  /* not reached from the event loop */
        return out;
    }
    if (!measurement_covariance(y, cov, CO_(s, R_ACCEL), r)) {
        out.reason = RS_ACCEL_NON_FINITE;
        return out;
    }
    dt = F_(s, TIME) - F_(s, LAST_ACCEL_TIME);
    F_(s, LAST_ACCEL_TIME) = F_(s, TIME);
    if (s->sw[SW_REST_DETECTION]) {
        rest_accel_window(s, y, dt);
        if (I_(s, AT_REST) && PA_(s, ACCEL_REST_NOISE) > 0.0) {  /* no external acceleration */
            double rr = pow(PA_(s, ACCEL_REST_NOISE), 2.0);
            for (k = 0; k < 9; k++) r[k] = (k % 4 == 0) ? rr : 0.0;
        }
    }
    if (PA_(s, ACCEL_LOWPASS_TIME_CONSTANT) > 0.0) {
        lowpass_world(s, y, dt);
        if (PA_(s, ACCEL_EXTERNAL_GAIN) > 0.0) {  /* the accelerometer's shaking adds noise */
            double re = pow(PA_(s, ACCEL_EXTERNAL_GAIN), 2.0) * F_(s, ACCEL_EXTERNAL_POWER);
            r[0] += re; r[4] += re; r[8] += re;
        }
    }
    gate = gap_check ? 0.0 : accel_gate(s);  /* before H P: an opening gate resets P_tilt */
    /* C(q) g with g = g_z e_z: g_z times C's third column */
    c0 = 2.0 * (q[0] * q[2] - q[3] * q[1]) * gz;
    c1 = 2.0 * (q[1] * q[2] + q[3] * q[0]) * gz;
    c2 = (1.0 - 2.0 * (q[0] * q[0] + q[1] * q[1])) * gz;
    z[0] = y[0] - (c0 + ba[0]);
    z[1] = y[1] - (c1 + ba[1]);
    z[2] = y[2] - (c2 + ba[2]);
    h[0] = 2.0 * c0; h[1] = 2.0 * c1; h[2] = 2.0 * c2;
    /* H P: row i = [h x]_i P[0:3, :] + P[6 + i, :]; [h x] rows (0, -hz, hy), (hz, 0, -hx),
     * (-hy, hx, 0) */
    for (j = 0; j < 9; j++) {
        double p0 = p[j], p1 = p[9 + j], p2 = p[18 + j];
        hp[j] = (-h[2] * p1 + h[1] * p2) + p[54 + j];
        hp[9 + j] = (h[2] * p0 - h[0] * p2) + p[63 + j];
        hp[18 + j] = (-h[1] * p0 + h[0] * p1) + p[72 + j];
    }
    for (i = 0; i < 3; i++) {                      /* H P H^T: (H P)[i, 0:3] [h x]_j^T + (H P)[i, 6 + j] */
        const double *row = hp + 9 * i;
        sf[3 * i + 0] = (-h[2] * row[1] + h[1] * row[2]) + row[6];
        sf[3 * i + 1] = (h[2] * row[0] - h[0] * row[2]) + row[7];
        sf[3 * i + 2] = (-h[1] * row[0] + h[0] * row[1]) + row[8];
    }
    if (s->sw[SW_ADAPTIVE_EXTERNAL_ACCEL]) {
        double s0[9];
        for (k = 0; k < 9; k++) s0[k] = sf[k] + r[k];
        adapt_external_accel(s, z, s0, r);
    }
    if (SCALE_TRACKED(s)) {   /* H V = [h x] V[0:3] + V[6:9] */
        const double *v = s->f + SF_GYRO_SCALE_SENSITIVITY;
        for (j = 0; j < 3; j++) {
            hv[j] = (-h[2] * v[3 + j] + h[1] * v[6 + j]) + v[18 + j];
            hv[3 + j] = (h[2] * v[j] - h[0] * v[6 + j]) + v[21 + j];
            hv[6 + j] = (-h[1] * v[j] + h[0] * v[3 + j]) + v[24 + j];
        }
    }
    out = correct(s, z, hp, sf, r, gate, RS_ACCEL_SINGULAR_INNOVATION_COVARIANCE,
                  RS_ACCEL_NIS_GATE, SCALE_TRACKED(s) ? hv : NULL);
    if (out.reason == RS_ACCEL_NIS_GATE) I_(s, SKIPPED_NIS) += 1;
    if (!gap_check) accel_gate_after(s, gate, out.nis);
    return out;
}

/* VQF's rule for a new field (reference._mag_new_field), for a disturbed sample: 1 when the
 * candidate (a running mean of the disturbed samples' strength and dip that stayed within
 * the tolerances while the body rotated for mag_new_field_time) became the reference. */
static int mag_new_field(Set *s, double yn, double dip, double dt)
{
    double cn = F_(s, MAG_CANDIDATE_STRENGTH), cd = F_(s, MAG_CANDIDATE_DIP), k, rate;
    double ntol = PA_(s, MAG_NORM_TOLERANCE), dtol = PA_(s, MAG_DIP_TOLERANCE);
    const double *lp = s->f + SF_MAG_LP_GYRO;
    if (isnan(cn) || (ntol > 0.0 && fabs(yn - cn) > ntol * cn) ||
            (dtol > 0.0 && fabs(dip - cd) > dtol)) {
        F_(s, MAG_CANDIDATE_STRENGTH) = yn;
        F_(s, MAG_CANDIDATE_DIP) = dip;
        F_(s, MAG_CANDIDATE_TIME) = 0.0;
        return 0;
    }
    rate = PA_(s, MAG_NEW_FIELD_MIN_RATE);
    if (I_(s, HAS_MAG_LP_GYRO) && lp[0] * lp[0] + lp[1] * lp[1] + lp[2] * lp[2] >= rate * rate)
        F_(s, MAG_CANDIDATE_TIME) += dt;
    k = 1.0 - memo_exp(s, MEMO_NEW_FIELD, -dt / PA_(s, MAG_NEW_FIELD_TIME_CONSTANT));
    F_(s, MAG_CANDIDATE_STRENGTH) = cn + k * (yn - cn);
    F_(s, MAG_CANDIDATE_DIP) = cd + k * (dip - cd);
    if (F_(s, MAG_CANDIDATE_TIME) < PA_(s, MAG_NEW_FIELD_TIME)) return 0;
    F_(s, MAG_STRENGTH) = F_(s, MAG_CANDIDATE_STRENGTH);
    F_(s, MAG_DIP) = F_(s, MAG_CANDIDATE_DIP);
    update_mag_reference(s);
    I_(s, MAG_NEW_FIELD_RENEWALS) += 1;
    return 1;
}

/* The magnetic disturbance gate and the reference's learning (reference._mag_disturbance):
 * the factor of R of the sample, 0 when it disagrees with the reference's strength or dip
 * (skip it), mag_rejection_factor^2 when the rejection budget is spent. */
static double mag_disturbance(Set *s, const double *y, const double *r3)
{
    double yn = norm3(y), dot, dip, tau, timeout, dt, rej, noise;
    double ntol = PA_(s, MAG_NORM_TOLERANCE), dtol = PA_(s, MAG_DIP_TOLERANCE);
    double strength, mdip;
    int disturbed;
    if (yn == 0.0) return 1.0;
    dot = y[0] * r3[0] + y[1] * r3[1] + y[2] * r3[2];
    dip = asin(clip1(-dot / yn));
    dt = isnan(F_(s, LAST_MAG_TIME)) ? 0.0 : F_(s, TIME) - F_(s, LAST_MAG_TIME);
    strength = F_(s, MAG_STRENGTH);
    mdip = F_(s, MAG_DIP);
    disturbed = (ntol > 0.0 && fabs(yn - strength) > ntol * strength) ||
                (dtol > 0.0 && fabs(dip - mdip) > dtol);
    if (PA_(s, MAG_NEW_FIELD_TIME) > 0.0 && !disturbed) {
        F_(s, MAG_CANDIDATE_STRENGTH) = yn;        /* a candidate is the disturbing field */
        F_(s, MAG_CANDIDATE_DIP) = dip;
        F_(s, MAG_CANDIDATE_TIME) = 0.0;
    } else if (PA_(s, MAG_NEW_FIELD_TIME) > 0.0 && mag_new_field(s, yn, dip, dt)) {
        I_(s, MAG_DISTURBED) = 0;
        F_(s, MAG_DISTURBED_SINCE) = NAN;
        F_(s, LAST_MAG_TIME) = F_(s, TIME);
        return 1.0;
    }
    if (!disturbed) {
        I_(s, MAG_DISTURBED) = 0;
        F_(s, MAG_DISTURBED_SINCE) = NAN;
        rej = F_(s, MAG_REJECTION_TIME) - PA_(s, MAG_REJECTION_FACTOR) * dt;
        F_(s, MAG_REJECTION_TIME) = rej > 0.0 ? rej : 0.0;
        tau = PA_(s, MAG_REFERENCE_TIME_CONSTANT);
        if (tau > 0.0 && s->sw[SW_LEARN_MAGNETIC_REFERENCE]) {
            int64_t n = I_(s, MAG_REFERENCE_SAMPLES) + 1;
            double a = 1.0 / (double)n, b = 1.0 - memo_exp(s, MEMO_MAG_REFERENCE, -dt / tau);
            I_(s, MAG_REFERENCE_SAMPLES) = n;
            if (b > a) a = b;                              /* max(1 / n, 1 - exp(-dt / tau)) */
            F_(s, MAG_STRENGTH) = strength + a * (yn - strength);
            F_(s, MAG_DIP) = mdip + a * (dip - mdip);
            update_mag_reference(s);
        }
        F_(s, LAST_MAG_TIME) = F_(s, TIME);
        return 1.0;
    }
    if (isnan(F_(s, MAG_DISTURBED_SINCE))) F_(s, MAG_DISTURBED_SINCE) = F_(s, TIME);
    timeout = PA_(s, MAG_DISTURBANCE_TIMEOUT);
    if (timeout > 0.0 && F_(s, TIME) - F_(s, MAG_DISTURBED_SINCE) >= timeout) {
        F_(s, MAG_STRENGTH) = yn;
        F_(s, MAG_DIP) = dip;
        update_mag_reference(s);
        I_(s, MAG_REFERENCE_RENEWALS) += 1;
        I_(s, MAG_REFERENCE_SAMPLES) = 1;
        I_(s, MAG_DISTURBED) = 0;
        F_(s, MAG_DISTURBED_SINCE) = NAN;
        return 1.0;
    }
    I_(s, MAG_DISTURBED) = 1;
    F_(s, LAST_MAG_TIME) = F_(s, TIME);
    if (PA_(s, MAG_MAX_REJECTION_TIME) > 0.0 &&
            F_(s, MAG_REJECTION_TIME) > PA_(s, MAG_MAX_REJECTION_TIME)) {
        I_(s, MAG_REDUCED_GAIN_UPDATES) += 1;
        return PA_(s, MAG_REJECTION_FACTOR) * PA_(s, MAG_REJECTION_FACTOR);
    }
    F_(s, MAG_REJECTION_TIME) += dt;
    I_(s, SKIPPED_MAG_DISTURBED) += 1;
    noise = PA_(s, MAG_REJECTED_HEADING_NOISE);
    if (noise > 0.0) {
        /* heading variance noise^2 dt about the vertical: P_qq += (var / 4) r3 r3^T */
        double c = 0.25 * (noise * noise * dt), *p = P_(s);
        int i, j;
        for (i = 0; i < 3; i++)
            for (j = 0; j < 3; j++) p[9 * i + j] += c * (r3[i] * r3[j]);
    }
    return 0.0;
}

/* The heading-only magnetometer correction (reference._correct_heading): H = [2 [c x], 0, 0],
 * gain K = e k^T with e = [u, 0, 0] and k = S^-1 (P H^T)^T e; Joseph's form for it is
 * P - e g^T - g e^T with g = P H^T k - (k^T S k / 2) e; the correction (k . z) u. */
static Update correct_heading(Set *s, const double *z, const double *c, const double *r,
                              const double *u)
{
    Update out = {0, RS_OK, NAN};
    double *p = P_(s), h0 = 2.0 * c[0], h1 = 2.0 * c[1], h2 = 2.0 * c[2];
    double p00 = p[0], p01 = p[1], p02 = p[2], p11 = p[10], p12 = p[11], p22 = p[20];
    double t00, t01, t02, t10, t11, t12, t20, t21, t22, sv[6], m[6], v0, v1, v2, nis;
    double a0, a1, a2, k0, k1, k2, hs, w0, w1, w2, g[9], kz, dx[3];
    double u0 = u[0], u1 = u[1], u2 = u[2];
    int j;
    /* T = P_qq H_s^T with H_s = [h x]: row i is h x P[i, 0:3] */
    t00 = h1 * p02 - h2 * p01; t01 = h2 * p00 - h0 * p02; t02 = h0 * p01 - h1 * p00;
    t10 = h1 * p12 - h2 * p11; t11 = h2 * p01 - h0 * p12; t12 = h0 * p11 - h1 * p01;
    t20 = h1 * p22 - h2 * p12; t21 = h2 * p02 - h0 * p22; t22 = h0 * p12 - h1 * p02;
    /* S = H_s T + R, upper triangle */
    sv[0] = h1 * t20 - h2 * t10 + r[0];
    sv[1] = h1 * t21 - h2 * t11 + 0.5 * (r[1] + r[3]);
    sv[2] = h1 * t22 - h2 * t12 + 0.5 * (r[2] + r[6]);
    sv[3] = h2 * t01 - h0 * t21 + r[4];
    sv[4] = h2 * t02 - h0 * t22 + 0.5 * (r[5] + r[7]);
    sv[5] = h0 * t12 - h1 * t02 + r[8];
    if (!inv_sym3(sv, m)) {
        out.reason = RS_MAG_SINGULAR_INNOVATION_COVARIANCE;
        return out;
    }
    v0 = m[0] * z[0] + m[1] * z[1] + m[2] * z[2];           /* M z */
    v1 = m[1] * z[0] + m[3] * z[1] + m[4] * z[2];
    v2 = m[2] * z[0] + m[4] * z[1] + m[5] * z[2];
    nis = z[0] * v0 + z[1] * v1 + z[2] * v2;
    a0 = u0 * t00 + u1 * t10 + u2 * t20;                      /* a = T^T u */
    a1 = u0 * t01 + u1 * t11 + u2 * t21;
    a2 = u0 * t02 + u1 * t12 + u2 * t22;
    k0 = m[0] * a0 + m[1] * a1 + m[2] * a2;                   /* k = M a */
    k1 = m[1] * a0 + m[3] * a1 + m[4] * a2;
    k2 = m[2] * a0 + m[4] * a1 + m[5] * a2;
    hs = 0.5 * (k0 * (sv[0] * k0 + sv[1] * k1 + sv[2] * k2) +      /* k^T S k / 2 */
                k1 * (sv[1] * k0 + sv[3] * k1 + sv[4] * k2) +
                k2 * (sv[2] * k0 + sv[4] * k1 + sv[5] * k2));
    w0 = k1 * h2 - k2 * h1; w1 = k2 * h0 - k0 * h2; w2 = k0 * h1 - k1 * h0;   /* k x h */
    for (j = 0; j < 9; j++)                                   /* g = P[:, 0:3] w - hs e */
        g[j] = w0 * p[9 * 0 + j] + w1 * p[9 * 1 + j] + w2 * p[9 * 2 + j];
    /* rows 0..2 use the upper triangle of P_qq as the Python filter reads it */
    g[0] = w0 * p00 + w1 * p01 + w2 * p02 - hs * u0;
    g[1] = w0 * p01 + w1 * p11 + w2 * p12 - hs * u1;
    g[2] = w0 * p02 + w1 * p12 + w2 * p22 - hs * u2;
    {
        /* P - e g^T - g e^T on the attitude rows and columns, symmetric by construction */
        double q01 = p01 - (u0 * g[1] + g[0] * u1);
        double q02 = p02 - (u0 * g[2] + g[0] * u2);
        double q12 = p12 - (u1 * g[2] + g[1] * u2);
        p[0] = p00 - 2.0 * u0 * g[0];
        p[10] = p11 - 2.0 * u1 * g[1];
        p[20] = p22 - 2.0 * u2 * g[2];
        p[1] = p[9] = q01;
        p[2] = p[18] = q02;
        p[11] = p[19] = q12;
        for (j = 3; j < 9; j++) {
            double x = p[j] - u0 * g[j], y = p[9 + j] - u1 * g[j], zz = p[18 + j] - u2 * g[j];
            p[j] = x; p[9 * j] = x;
            p[9 + j] = y; p[9 * j + 1] = y;
            p[18 + j] = zz; p[9 * j + 2] = zz;
        }
    }
    if (SCALE_TRACKED(s)) {  /* online gyro scale (reference._scale_update,
                                              * not learning): V <- V - K [h x] V[0:3] */
        double *v = s->f + SF_GYRO_SCALE_SENSITIVITY;
        for (j = 0; j < 3; j++) {
            double hv0 = -h2 * v[3 + j] + h1 * v[6 + j];
            double hv1 = h2 * v[j] - h0 * v[6 + j];
            double hv2 = -h1 * v[j] + h0 * v[3 + j];
            double kh = (k0 * hv0 + k1 * hv1) + k2 * hv2;
            v[j] -= u0 * kh; v[3 + j] -= u1 * kh; v[6 + j] -= u2 * kh;
        }
    }
    kz = k0 * z[0] + k1 * z[1] + k2 * z[2];
    dx[0] = kz * u0; dx[1] = kz * u1; dx[2] = kz * u2;
    apply_error(s, dx, 0);
    out.accepted = 1;
    out.nis = nis;
    out.reason = RS_OK;
    return out;
}

/* reference.filter_update_mag(y, cov): heading only; the first sample after an initialisation
 * without one sets the heading (TRIAD). cov: the message's R or NULL (mag_noise^2 I). */
static Update filter_update_mag(Set *s, const double *y, const double *cov)
{
    Update out = {0, RS_OK, NAN};
    double r[9], r3[3], c[3], z[3];
    const double *q = Q_(s), *mw = s->f + SF_MAG_REF;
    double scale;
    int k;
    if (!I_(s, INITIALIZED) || !s->sw[SW_USE_MAG]) {
        out.reason = I_(s, INITIALIZED) ? RS_MAG_DISABLED : RS_OK;
        return out;
    }
    if (!measurement_covariance(y, cov, CO_(s, R_MAG), r)) {
        out.reason = RS_MAG_NON_FINITE;
        return out;
    }
    vertical_in_body(s, r3);
    if (!I_(s, HEADING_ALIGNED)) {
        double qn[4];
        if (!triad(s, r3, y, qn)) {
            out.reason = RS_MAG_DEGENERATE;
            return out;
        }
        if (((qn[0] * q[0] + qn[1] * q[1]) + qn[2] * q[2]) + qn[3] * q[3] < 0.0)
            for (k = 0; k < 4; k++) qn[k] = -qn[k];           /* keep the sign continuous */
        memcpy(Q_(s), qn, sizeof qn);
        if (s->sw[SW_SIGN_FLIP]) flip_sign(s);
        I_(s, HEADING_ALIGNED) = 1;
        set_heading_sigma(s, PA_(s, INITIAL_ATTITUDE_SIGMA));
        if (isnan(F_(s, MAG_STRENGTH))) learn_mag_reference(s, r3, y);
        I_(s, MAG_REFERENCE_SAMPLES) = 1;
        out.accepted = 1;
        out.reason = RS_HEADING_ALIGNED;
        return out;
    }
    if (isnan(mw[0])) {
        /* heading already set (initialize with mag), reference not learned yet */
        if (norm3(y) == 0.0) {
            out.reason = RS_MAG_DEGENERATE;
            return out;
        }
        learn_mag_reference(s, r3, y);
    }
    scale = CO_(s, MAG_GATING) != 0.0 ? mag_disturbance(s, y, r3) : 1.0;
    {
        double e1 = q[0], e2 = q[1], e3 = q[2], eta = q[3], m0 = mw[0], m1 = mw[1], m2 = mw[2];
        double e11 = e1 * e1, e22 = e2 * e2, e33 = e3 * e3;
        double e12 = e1 * e2, e13 = e1 * e3, e23 = e2 * e3;
        double n1 = eta * e1, n2 = eta * e2, n3 = eta * e3;
        /* c = C(q) m */
        c[0] = (1.0 - 2.0 * (e22 + e33)) * m0 + 2.0 * (e12 + n3) * m1 + 2.0 * (e13 - n2) * m2;
        c[1] = 2.0 * (e12 - n3) * m0 + (1.0 - 2.0 * (e33 + e11)) * m1 + 2.0 * (e23 + n1) * m2;
        c[2] = 2.0 * (e13 + n2) * m0 + 2.0 * (e23 - n1) * m1 + (1.0 - 2.0 * (e11 + e22)) * m2;
    }
    z[0] = y[0] - c[0]; z[1] = y[1] - c[1]; z[2] = y[2] - c[2];
    if (scale == 0.0) {
        out.reason = RS_MAG_DISTURBED;
        return out;
    }
    if (scale != 1.0)
        for (k = 0; k < 9; k++) r[k] *= scale;   /* rejection budget spent: reduced gain */
    return correct_heading(s, z, c, r, r3);
}

/* ------------------------------------------------------------------ the core's rules */

static void count(Set *s, int reason, int *last)
{
    s->i[SI_COUNTERS + reason] += 1;
    *last = reason;
}

/* EstimatorCore._restart: reset the filter for a re-initialisation from this message. */
static void core_restart(Set *s)
{
    filter_reset(s);
    I_(s, HAS_PENDING_MAG) = 0;
    F_(s, LAST_DT) = NAN;
}

static double trace_p(const Set *s)
{
    const double *p = s->f + SF_P;
    double t = p[0];
    int k;
    for (k = 1; k < 9; k++) t += p[10 * k];
    return t;
}

static int state_finite(const Set *s)
{
    const double *q = s->f + SF_Q;
    return isfinite(trace_p(s)) && isfinite(q[0] + q[1] + q[2] + q[3]);
}

/* EstimatorCore._accel_skip_reason: why the accelerometer update is skipped, or -1. */
static int accel_skip_reason(const Set *s, const double *gyro, const double *accel, int given)
{
    const double *ru = s->ru;
    double norm, thr;
    if (!given) return RS_ACCEL_NOT_PROVIDED;
    if (ru[RU_MAX_ACCEL] > 0.0 && max_abs3(accel) >= ru[RU_MAX_ACCEL]) return RS_ACCEL_SATURATED;
    if (ru[RU_MAX_GYRO_RATE] > 0.0 && max_abs3(gyro) >= ru[RU_MAX_GYRO_RATE])
        return RS_GYRO_SATURATED;
    norm = sqrt(accel[0] * accel[0] + accel[1] * accel[1] + accel[2] * accel[2]);
    if (norm < ru[RU_FREE_FALL_THRESHOLD]) return RS_ACCEL_FREE_FALL;
    thr = ru[RU_ACCEL_REJECTION_THRESHOLD];
    if (thr > 0.0 && fabs(norm - PA_(s, GRAVITY)) > thr) return RS_ACCEL_OFF_GRAVITY;
    return -1;
}

/* With use_message_covariance: the message's R (valid per the pre-pass), or NULL for the
 * configured noise; an invalid one is counted as invalid_reason. */
static const double *message_r(Set *s, int32_t flags, const double *cov, int invalid_reason,
                               int *last)
{
    if (!s->sw[SW_USE_MESSAGE_COVARIANCE]) return NULL;
    if (flags & FLAG_COV_INVALID) {
        count(s, invalid_reason, last);
        return NULL;
    }
    return ((flags & FLAG_COV_GIVEN) && cov != NULL) ? cov : NULL;
}

/* reference.gap_covariance: a bridged gap of dt s grows the attitude error std by
 * sigma = min(gap_rate_uncertainty dt, GAP_MAX_SIGMA) about each body axis. */
static void gap_covariance(Set *s, double dt)
{
    double sigma = fmin(s->ru[RU_GAP_RATE_UNCERTAINTY] * dt, GAP_MAX_SIGMA), *p = P_(s);
    double add = 0.25 * sigma * sigma;
    p[0] += add; p[10] += add; p[20] += add;
}

/* reference._core_initialize: initialise from an IMU message; RS_INITIALIZED, or -1 with
 * RS_IMU_NO_TILT counted when it gives no tilt. */
static int core_initialize(Set *s, int64_t t, const double *gyro, const double *accel,
                           int given, int *last)
{
    if (accel_skip_reason(s, gyro, accel, given) >= 0) {
        count(s, RS_IMU_NO_TILT, last);
        return -1;
    }
    if (!filter_initialize(s, accel, (I_(s, HAS_PENDING_MAG) && s->sw[SW_USE_MAG])
                                     ? s->f + SF_PENDING_MAG : NULL)) {
        count(s, RS_IMU_NO_TILT, last);
        return -1;
    }
    I_(s, LAST_IMU_NS) = t;
    I_(s, HAS_LAST_IMU) = 1;
    return RS_INITIALIZED;
}

/* EstimatorCore.on_imu: returns the event's outcome (the last counted reason, or RS_OK /
 * RS_INITIALIZED); *estimate is set to 1 when the message yields an estimate. A step longer
 * than max_dt and at most max_gap is bridged (reference.core_on_imu). */
static int core_on_imu(Set *s, int64_t t, const double *v, int32_t flags, const double *cov,
                       int *estimate)
{
    const double *gyro = v, *accel = v + 3;
    int last = -1, outcome, given, skip, bridged = 0;
    *estimate = 0;
    if (!(finite3(gyro) && finite3(accel))) { count(s, RS_IMU_NONFINITE, &last); return last; }
    if (max_abs3(gyro) > PLAUSIBLE_GYRO || max_abs3(accel) > PLAUSIBLE_ACCEL) {
        count(s, RS_IMU_IMPLAUSIBLE, &last);
        return last;
    }
    if (flags & FLAG_NO_GYRO) { count(s, RS_IMU_NO_GYRO, &last); return last; }
    if (t == 0) { count(s, RS_IMU_ZERO_STAMP, &last); return last; }
    if (I_(s, HAS_LAST_IMU) && I_(s, INITIALIZED)) {
        int64_t dt_ns = t - I_(s, LAST_IMU_NS);
        if (dt_ns == 0) { count(s, RS_IMU_DUPLICATE_STAMP, &last); return last; }
        if (dt_ns < 0) {
            if ((double)(-dt_ns) <= s->ru[RU_TIME_JUMP_THRESHOLD] * 1e9) {
                count(s, RS_IMU_OUT_OF_ORDER, &last);
                return last;
            }
            count(s, RS_TIME_JUMP_BACK, &last);
            core_restart(s);
        } else if ((double)dt_ns > s->ru[RU_MAX_DT] * 1e9) {
            if ((double)dt_ns > s->ru[RU_MAX_GAP] * 1e9) {
                count(s, RS_IMU_GAP, &last);
                core_restart(s);
            } else {
                bridged = 1;
            }
        }
    }
    given = !(flags & FLAG_NO_ACCEL);
    if (!I_(s, INITIALIZED)) {
        outcome = core_initialize(s, t, gyro, accel, given, &last);
        if (outcome < 0) return last;
    } else {
        double dt = (double)(t - I_(s, LAST_IMU_NS)) * 1e-9;
        F_(s, LAST_DT) = dt;
        filter_predict(s, gyro, dt, bridged);
        if (bridged) gap_covariance(s, dt);
        I_(s, LAST_IMU_NS) = t;
        skip = accel_skip_reason(s, gyro, accel, given);
        if (skip >= 0) {
            count(s, skip, &last);
            F_(s, LAST_NIS_ACCEL) = NAN;
        } else {
            const double *r = message_r(s, flags, cov, RS_ACCEL_COV_INVALID, &last);
            int gap_check = bridged && s->ru[RU_GAP_NIS_THRESHOLD] > 0.0;
            Update res = filter_update_accel(s, accel, r, gap_check);
            I_(s, LAST_ACCEL_REASON) = res.reason;
            F_(s, LAST_NIS_ACCEL) = res.nis;
            if (!res.accepted) count(s, res.reason, &last);
        }
        outcome = RS_OK;
        if (bridged) {
            double nis = F_(s, LAST_NIS_ACCEL);       /* NaN: nothing checked the prior */
            if (s->ru[RU_GAP_NIS_THRESHOLD] > 0.0 && nis > s->ru[RU_GAP_NIS_THRESHOLD]) {
                count(s, RS_IMU_GAP_INCONSISTENT, &last);
                core_restart(s);
                outcome = core_initialize(s, t, gyro, accel, given, &last);
                if (outcome < 0) return last;
            } else {
                count(s, RS_IMU_GAP_BRIDGED, &last);
            }
        }
    }
    if (!state_finite(s)) {
        count(s, RS_FILTER_NONFINITE, &last);
        core_restart(s);
        return last;
    }
    I_(s, IMU_COUNT) += 1;
    *estimate = 1;
    return last >= 0 ? last : outcome;
}

/* 1 unless the magnetometer calibration is the default (b = 0, S = I: skipped, so that the
 * default path is unchanged bit for bit). */
static int mag_calibration_on(const double *ru)
{
    int k;
    for (k = 0; k < 3; k++) if (ru[RU_MAG_HARD_IRON + k] != 0.0) return 1;
    for (k = 0; k < 9; k++)
        if (ru[RU_MAG_SOFT_IRON + k] != ((k % 4 == 0) ? 1.0 : 0.0)) return 1;
    return 0;
}

/* reference.calibrate_mag: out = S (m - b); cov_out = S C S^T when cov is not NULL. */
static void mag_calibrate(const double *ru, const double *m, const double *cov, double *out,
                          double *cov_out)
{
    const double *b = ru + RU_MAG_HARD_IRON, *sm = ru + RU_MAG_SOFT_IRON;
    double d[3], sc[9], col[3];
    int i, j;
    d[0] = m[0] - b[0];
    d[1] = m[1] - b[1];
    d[2] = m[2] - b[2];
    for (i = 0; i < 3; i++) out[i] = dot3(sm + 3 * i, d);
    if (cov == NULL) return;
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++) {
            col[0] = cov[j];
            col[1] = cov[3 + j];
            col[2] = cov[6 + j];
            sc[3 * i + j] = dot3(sm + 3 * i, col);
        }
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++) cov_out[3 * i + j] = dot3(sc + 3 * i, sm + 3 * j);
}

/* ------------------------------------------------------------ online hard iron */

/* A sample farther than this times the fit's RMS radius from the applied offset is not
 * learned (reference.IRON_OUTLIER_FACTOR). */
#define IRON_OUTLIER_FACTOR 2.0

/* reference._iron_radius_square: the weighted mean of |m - b|^2. */
static double iron_radius_square(const Set *s, const double *b)
{
    return F_(s, MAG_IRON_MEAN_SQUARE) - 2.0 * dot3(s->f + SF_MAG_IRON_MEAN, b) + dot3(b, b);
}

/* reference._iron_learn: add m (y = |m|^2) to the exponentially weighted moments. */
static void iron_learn(Set *s, const double *m, double y, double lam)
{
    double w = lam * F_(s, MAG_IRON_WEIGHT) + 1.0, a = 1.0 / w, d[3], e;
    double *mean = s->f + SF_MAG_IRON_MEAN, *c = s->f + SF_MAG_IRON_COVARIANCE;
    double *cr = s->f + SF_MAG_IRON_CROSS;
    int i, j;
    for (i = 0; i < 3; i++) d[i] = m[i] - mean[i];
    e = y - F_(s, MAG_IRON_MEAN_SQUARE);
    F_(s, MAG_IRON_WEIGHT) = w;
    for (i = 0; i < 3; i++) mean[i] = mean[i] + a * d[i];
    F_(s, MAG_IRON_MEAN_SQUARE) = F_(s, MAG_IRON_MEAN_SQUARE) + a * e;
    for (i = 0; i < 3; i++)
        for (j = i; j < 3; j++)
            c[3 * i + j] = c[3 * j + i] = (1.0 - a) * (c[3 * i + j] + a * d[i] * d[j]);
    for (i = 0; i < 3; i++) cr[i] = (1.0 - a) * (cr[i] + a * d[i] * e);
    F_(s, MAG_IRON_SQUARE_VARIANCE) = (1.0 - a) * (F_(s, MAG_IRON_SQUARE_VARIANCE) + a * e * e);
}

/* reference._iron_solve: the sphere fit's offset into b when all three directions are
 * observed and it differs from b_old by more than twice the fit's error bound (counted),
 * else b_old; returns the number of observed directions. */
static int iron_solve(Set *s, double *b)
{
    const double *b_old = s->f + SF_MAG_IRON_OFFSET, *cr = s->f + SF_MAG_IRON_CROSS;
    double r2 = iron_radius_square(s, b_old), lam[3], v[9], bound, explained = 0.0;
    double residual, moved[3], lam_min = 0.0;
    int i, k, observed = 0;
    for (i = 0; i < 3; i++) b[i] = b_old[i];
    if (!(r2 > 0.0)) return 0;
    jacobi_eig3(s->f + SF_MAG_IRON_COVARIANCE, lam, v);
    bound = PA_(s, MAG_ONLINE_HARD_IRON_MIN_SPREAD) * PA_(s, MAG_ONLINE_HARD_IRON_MIN_SPREAD) * r2;
    for (k = 0; k < 3; k++) {
        double vk[3], along, coef;
        if (!(lam[k] >= bound && lam[k] > 0.0)) continue;
        for (i = 0; i < 3; i++) vk[i] = v[3 * i + k];
        along = dot3(vk, cr);
        coef = along / (2.0 * lam[k]) - dot3(vk, b_old);
        for (i = 0; i < 3; i++) b[i] = b[i] + coef * vk[i];
        explained += along * along / lam[k];
        if (observed == 0) lam_min = lam[k];
        observed += 1;
    }
    residual = F_(s, MAG_IRON_SQUARE_VARIANCE) - explained;
    if (residual < 0.0) residual = 0.0;
    for (i = 0; i < 3; i++) moved[i] = b[i] - b_old[i];
    if (observed < 3 || !(dot3(moved, moved) * lam_min > residual)) {
        for (i = 0; i < 3; i++) b[i] = b_old[i];
        return observed;
    }
    I_(s, MAG_IRON_UPDATES) += 1;
    return observed;
}

/* reference._iron_realign: realign the heading and relearn the reference after the offset
 * moved to b. */
static void iron_realign(Set *s, const double *b)
{
    int k;
    for (k = 0; k < 3; k++) s->f[SF_MAG_IRON_REFERENCE_OFFSET + k] = b[k];
    if (!(I_(s, INITIALIZED) && s->sw[SW_USE_MAG])) return;
    I_(s, MAG_IRON_REALIGNMENTS) += 1;
    I_(s, HEADING_ALIGNED) = 0;
    if (s->sw[SW_LEARN_MAGNETIC_REFERENCE]) {
        F_(s, MAG_STRENGTH) = NAN;
        F_(s, MAG_DIP) = NAN;
        update_mag_reference(s);
    }
    F_(s, MAG_CANDIDATE_STRENGTH) = NAN;
    F_(s, MAG_CANDIDATE_DIP) = NAN;
    F_(s, MAG_CANDIDATE_TIME) = 0.0;
    I_(s, MAG_DISTURBED) = 0;
    F_(s, MAG_DISTURBED_SINCE) = NAN;
}

/* reference._iron_heading_variance: grow the heading std by |step| / h (h the reference's
 * horizontal strength): heading variance += 2 sigma delta + delta^2. */
static void iron_heading_variance(Set *s, const double *step)
{
    double h, moved, delta, r3[3], pr[3], sigma2, var, *p = P_(s);
    int i, j;
    if (!(I_(s, INITIALIZED) && I_(s, HEADING_ALIGNED) && s->sw[SW_USE_MAG]) ||
            isnan(F_(s, MAG_STRENGTH)))
        return;
    h = F_(s, MAG_STRENGTH) * cos(F_(s, MAG_DIP));
    moved = dot3(step, step);
    if (!(h > 0.0 && moved > 0.0)) return;
    delta = sqrt(moved) / h;
    vertical_in_body(s, r3);
    for (i = 0; i < 3; i++) pr[i] = dot3(p + 9 * i, r3);
    sigma2 = 4.0 * dot3(r3, pr);
    var = 2.0 * sqrt(sigma2 > 0.0 ? sigma2 : 0.0) * delta + delta * delta;
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++) p[9 * i + j] += (0.25 * var) * (r3[i] * r3[j]);
}

/* reference.online_hard_iron: learn m (stamp t) into the fit; out = m - b (applied). */
static void online_hard_iron(Set *s, int64_t t, const double *m, double *out)
{
    double *b = s->f + SF_MAG_IRON_OFFSET, y = dot3(m, m), d[3], lam, r2, b_new[3], moved[3];
    double tol;
    int k;
    for (k = 0; k < 3; k++) d[k] = m[k] - b[k];
    if (F_(s, MAG_IRON_WEIGHT) > 0.0) {
        double dt;
        r2 = iron_radius_square(s, b);
        if (dot3(d, d) > IRON_OUTLIER_FACTOR * IRON_OUTLIER_FACTOR * r2) {
            I_(s, MAG_IRON_OUTLIERS) += 1;
            for (k = 0; k < 3; k++) out[k] = d[k];
            return;
        }
        dt = (double)(t - I_(s, MAG_IRON_LAST_NS)) * 1e-9;
        if (dt < 0.0) dt = 0.0;
        lam = exp(-dt / PA_(s, MAG_ONLINE_HARD_IRON_TIME_CONSTANT));
    } else {
        lam = 0.0;
    }
    iron_learn(s, m, y, lam);
    I_(s, MAG_IRON_LAST_NS) = t;
    I_(s, MAG_IRON_SAMPLES) += 1;
    I_(s, MAG_IRON_OBSERVED) = iron_solve(s, b_new);
    for (k = 0; k < 3; k++) {
        moved[k] = b_new[k] - b[k];
        b[k] = b_new[k];
    }
    iron_heading_variance(s, moved);
    r2 = iron_radius_square(s, b_new);
    tol = PA_(s, MAG_NORM_TOLERANCE);
    for (k = 0; k < 3; k++) moved[k] = b_new[k] - s->f[SF_MAG_IRON_REFERENCE_OFFSET + k];
    if (tol > 0.0 && dot3(moved, moved) > tol * tol * r2) iron_realign(s, b_new);
    for (k = 0; k < 3; k++) out[k] = m[k] - b_new[k];
}

/* EstimatorCore.on_mag: returns the event's outcome. */
static int core_on_mag(Set *s, int64_t t, const double *m, int32_t flags, const double *cov)
{
    int last = -1, k;
    const double *r = NULL;
    double m_cal[3], cov_cal[9], m_iron[3];
    Update res;
    if (!finite3(m)) { count(s, RS_MAG_NONFINITE, &last); return last; }
    if (max_abs3(m) > PLAUSIBLE_MAG) { count(s, RS_MAG_IMPLAUSIBLE, &last); return last; }
    if (t == 0) { count(s, RS_MAG_ZERO_STAMP, &last); return last; }
    if (I_(s, INITIALIZED) && I_(s, HAS_LAST_IMU) &&
            (double)(I_(s, LAST_IMU_NS) - t) > s->ru[RU_MAG_MAX_LAG] * 1e9) {
        count(s, RS_MAG_STALE, &last);
        return last;
    }
    I_(s, MAG_COUNT) += 1;
    if (mag_calibration_on(s->ru)) {
        const double *c = ((flags & FLAG_COV_GIVEN) && cov != NULL) ? cov : NULL;
        mag_calibrate(s->ru, m, c, m_cal, cov_cal);
        m = m_cal;
        if (c != NULL) cov = cov_cal;
    }
    if (PA_(s, MAG_ONLINE_HARD_IRON_TIME_CONSTANT) > 0.0) {
        online_hard_iron(s, t, m, m_iron);
        m = m_iron;
    }
    if (!I_(s, INITIALIZED)) {
        for (k = 0; k < 3; k++) s->f[SF_PENDING_MAG + k] = m[k];
        I_(s, HAS_PENDING_MAG) = 1;
        return RS_MAG_PENDING;
    }
    if (!s->sw[SW_USE_MAG]) return RS_MAG_DISABLED;
    r = message_r(s, flags, cov, RS_MAG_COV_INVALID, &last);
    res = filter_update_mag(s, m, r);
    I_(s, LAST_MAG_REASON) = res.reason;
    F_(s, LAST_NIS_MAG) = res.nis;
    if (!res.accepted) count(s, res.reason, &last);
    if (!state_finite(s)) {
        count(s, RS_FILTER_NONFINITE, &last);
        core_restart(s);
        return last;
    }
    if (last >= 0) return last;
    return res.reason;
}

/* ------------------------------------------------------------------ the record */

/* C^T (4 P_qe) C: the attitude error covariance about the world axes, row-major (9). */
static void orientation_covariance_world(const Set *s, double *out)
{
    double c[9], a[9];
    const double *p = s->f + SF_P;
    double p00 = p[0], p01 = p[1], p02 = p[2], p11 = p[10], p12 = p[11], p22 = p[20];
    int j;
    dcm(s->f + SF_Q, c);
    for (j = 0; j < 3; j++) {                              /* A = 4 P_qe C */
        a[j] = 4.0 * (p00 * c[j] + p01 * c[3 + j] + p02 * c[6 + j]);
        a[3 + j] = 4.0 * (p01 * c[j] + p11 * c[3 + j] + p12 * c[6 + j]);
        a[6 + j] = 4.0 * (p02 * c[j] + p12 * c[3 + j] + p22 * c[6 + j]);
    }
    out[0] = c[0] * a[0] + c[3] * a[3] + c[6] * a[6];     /* upper triangle of C^T A */
    out[1] = c[0] * a[1] + c[3] * a[4] + c[6] * a[7];
    out[2] = c[0] * a[2] + c[3] * a[5] + c[6] * a[8];
    out[4] = c[1] * a[1] + c[4] * a[4] + c[7] * a[7];
    out[5] = c[1] * a[2] + c[4] * a[5] + c[7] * a[8];
    out[8] = c[2] * a[2] + c[5] * a[5] + c[8] * a[8];
    out[3] = out[1]; out[6] = out[2]; out[7] = out[5];
}

/* The published covariance's factors (issue 17): element (i, j) times d_i d_j, d = (sqrt t,
 * sqrt t, sqrt h), t = published_tilt_variance_scale, h = published_heading_variance_scale
 * (world z is vertical); both 1: unchanged. The filter's P is not touched. */
static void scale_published_covariance(const Set *s, double *out)
{
    double t = s->pa[PA_PUBLISHED_TILT_VARIANCE_SCALE];
    double h = s->pa[PA_PUBLISHED_HEADING_VARIANCE_SCALE];
    double d[3];
    int i, j;
    if (t == 1.0 && h == 1.0) return;
    d[0] = sqrt(t); d[1] = d[0]; d[2] = sqrt(h);
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++) out[3 * i + j] *= d[i] * d[j];
}

/* reference.consider_terms: the published covariance plus sigma^2 W W^T, W = 2 C^T V_q (the
 * attitude rows of the sensitivity to the gyro scale errors in world axes), sigma =
 * published_gyro_scale_sigma, and (published_accel_bias_sigma / gravity)^2 on the two
 * horizontal world axes; both 0: unchanged. */
static void add_consider_terms(const Set *s, double *out)
{
    double sig = s->pa[PA_PUBLISHED_GYRO_SCALE_SIGMA], sb = s->pa[PA_PUBLISHED_ACCEL_BIAS_SIGMA];
    double c[9], w[9], k;
    const double *v = s->f + SF_GYRO_SCALE_SENSITIVITY;
    int i, j;
    if (sig > 0.0) {
        dcm(s->f + SF_Q, c);
        for (i = 0; i < 3; i++)                               /* W = C^T V_q */
            for (j = 0; j < 3; j++)
                w[3 * i + j] = (c[i] * v[j] + c[3 + i] * v[3 + j]) + c[6 + i] * v[6 + j];
        k = 4.0 * sig * sig;
        for (i = 0; i < 3; i++)
            for (j = 0; j < 3; j++)
                out[3 * i + j] += k * ((w[3 * i] * w[3 * j] + w[3 * i + 1] * w[3 * j + 1])
                                       + w[3 * i + 2] * w[3 * j + 2]);
    }
    if (sb > 0.0) {
        k = pow(sb / s->pa[PA_GRAVITY], 2.0);
        out[0] += k;
        out[4] += k;
    }
}

/* reference.published_covariance: C^T (4 P_qe) C with the published factors and the
 * consider terms, row-major (9): what write_record records and covariance() returns. */
static void published_covariance(const Set *s, double *out)
{
    orientation_covariance_world(s, out);
    scale_published_covariance(s, out);
    add_consider_terms(s, out);
}

static void write_record(const Set *s, double *rec, int mode)
{
    const double *f = s->f;
    int k;
    for (k = 0; k < 4; k++) rec[RE_Q + k] = f[SF_Q + k];
    if (mode == 1) return;
    published_covariance(s, rec + RE_ORIENTATION_COVARIANCE);
    for (k = 0; k < 3; k++) {
        rec[RE_ATTITUDE_SIGMA + k] = 2.0 * sqrt(f[SF_P + 10 * k]);
        rec[RE_GYRO_BIAS + k] = f[SF_GYRO_BIAS + k];
        rec[RE_ACCEL_BIAS + k] = f[SF_ACCEL_BIAS + k];
    }
    rec[RE_TRACE_P] = trace_p(s);
    rec[RE_NIS_ACCEL] = f[SF_LAST_NIS_ACCEL];
}

/* ------------------------------------------------------------------ Python glue */

typedef struct {
    Py_buffer b;
    int held;
} Buf;

static void release(Buf *bufs, int n)
{
    int k;
    for (k = 0; k < n; k++)
        if (bufs[k].held) {
            PyBuffer_Release(&bufs[k].b);
            bufs[k].held = 0;
        }
}

/* Get a C-contiguous buffer of the given item format ('d', 'q', 'b', 'i', 'h') and item
 * count (-1: any); obj may be None when optional. */
static int get_buf(PyObject *obj, Buf *out, const char *name, char fmt, Py_ssize_t count,
                   int writable, int optional)
{
    Py_ssize_t itemsize;
    const char *f;
    out->held = 0;
    if (obj == Py_None && optional) return 1;
    if (PyObject_GetBuffer(obj, &out->b, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT |
                                         (writable ? PyBUF_WRITABLE : 0)) < 0) {
        PyErr_Format(PyExc_ValueError, "%s must be a C-contiguous%s array", name,
                     writable ? " writable" : "");
        return 0;
    }
    out->held = 1;
    f = out->b.format ? out->b.format : "B";
    if (*f == '<' || *f == '=' || *f == '@') f++;
    itemsize = out->b.itemsize;
    if (!((fmt == 'd' && *f == 'd' && itemsize == 8) ||
          (fmt == 'q' && (*f == 'q' || *f == 'l') && itemsize == 8) ||
          (fmt == 'i' && (*f == 'i' || *f == 'l') && itemsize == 4) ||
          (fmt == 'h' && *f == 'h' && itemsize == 2) ||
          (fmt == 'b' && (*f == 'b' || *f == 'B') && itemsize == 1))) {
        PyErr_Format(PyExc_ValueError, "%s has the wrong dtype (format %s, itemsize %zd)",
                     name, f, itemsize);
        return 0;
    }
    if (count >= 0 && out->b.len / itemsize != count) {
        PyErr_Format(PyExc_ValueError, "%s must have %zd items, got %zd", name, count,
                     out->b.len / itemsize);
        return 0;
    }
    return 1;
}

/* ------------------------------------------------------------------ lane groups */

/* The batch loop runs LANES sets side by side (a group, _lanes.h): the hot path of the sets
 * that take their common branch (the prediction, the accelerometer update with Joseph's form,
 * the heading update) runs on vectors of lanes over a struct-of-arrays copy of q, b_g, b_a
 * and P, with exactly the scalar routines' operations per lane, so that a set gives the same
 * bits in a group as alone; a set taking another branch runs the scalar routine. */
#define LANES 8
/* q, b_g, b_a and P: the first LANE_STATE doubles of SF. */
#define LANE_STATE (SF_P + 81)
#if SF_Q != 0 || SF_GYRO_BIAS != 4 || SF_ACCEL_BIAS != 7 || SF_P != 10
#error "the lane state assumes q, b_g, b_a, P at the start of SF"
#endif

/* The number of lanes of the mask act (LANES long) that are set. */
static int lanes_taken(const void *act)
{
    const long long *d = act;
    int l, k = 0;
    for (l = 0; l < LANES; l++) k += d[l] != 0;
    return k;
}

/* -1 (a true lane mask) or 0. */
static inline long long mask_of(int b)
{
    return b ? -1 : 0;
}

/* 1 when the group's switches let its sets take the lane path of an IMU event. */
static int group_imu_switches(const int64_t *sw)
{
    return sw[SW_INTEGRATOR] == INTEGRATOR_EXACT && !sw[SW_ADAPTIVE_EXTERNAL_ACCEL]
        && !sw[SW_USE_MESSAGE_COVARIANCE];
}

/* 1 when core_on_imu would take the common branch for set s on this (finite, plausible,
 * stamped, gyro-carrying) message: initialised, a previous sample, 0 < dt <= max_dt,
 * the accelerometer used and the NIS gate not opening (accel_gate's reset of the tilt).
 * (A set with the gyro scale sensitivity never is in a group: lane_settings_ok.) */
static int imu_lane_ok(const Set *s, int64_t t, const double *gyro, const double *accel,
                       int32_t flags)
{
    int64_t dt_ns;
    double since, dt;
    if (!(I_(s, INITIALIZED) && I_(s, HAS_LAST_IMU) && I_(s, HAS_GYRO_PREV))) return 0;
    dt_ns = t - I_(s, LAST_IMU_NS);
    if (dt_ns <= 0 || (double)dt_ns > s->ru[RU_MAX_DT] * 1e9) return 0;
    if (accel_skip_reason(s, gyro, accel, !(flags & FLAG_NO_ACCEL)) >= 0) return 0;
    dt = (double)dt_ns * 1e-9;
    since = F_(s, ACCEL_GATED_SINCE);
    if (PA_(s, ACCEL_NIS_GATE) > 0.0 && PA_(s, ACCEL_GATE_TIMEOUT) > 0.0 && !isnan(since) &&
            (F_(s, TIME) + dt) - since >= PA_(s, ACCEL_GATE_TIMEOUT))
        return 0;
    return 1;
}

/* 1 when core_on_mag would take the common branch for set s on this (finite, plausible,
 * stamped) sample: initialised, not stale, the heading aligned and a magnetic reference,
 * the configured R and no online hard iron. */
static int mag_lane_ok(const Set *s, int64_t t)
{
    if (!(I_(s, INITIALIZED) && I_(s, HEADING_ALIGNED)) || !s->sw[SW_USE_MAG] ||
            s->sw[SW_USE_MESSAGE_COVARIANCE])
        return 0;
    if (I_(s, HAS_LAST_IMU) && (double)(I_(s, LAST_IMU_NS) - t) > s->ru[RU_MAG_MAX_LAG] * 1e9)
        return 0;
    if (PA_(s, MAG_ONLINE_HARD_IRON_TIME_CONSTANT) > 0.0 || isnan(F_(s, MAG_REF)))
        return 0;
    return 1;
}

/* 1 when set s's settings let it run in a lane group (its IMU events' common branch is the
 * lane path's). */
static int lane_settings_ok(const Set *s)
{
    /* the lanes carry no V: neither the online gyro scale nor the consider term */
    return group_imu_switches(s->sw) && !SCALE_TRACKED(s);
}

/* Set s = set k of the batch's arrays, with fresh memos. */
static void bind_set(Set *s, const int64_t *sw, const double *ru, const double *pa,
                     const double *co, double *sf, int64_t *si, Py_ssize_t k)
{
    s->sw = sw; s->ru = ru; s->pa = pa + k * PA_SIZE; s->co = co + k * CO_SIZE;
    s->f = sf + k * SF_SIZE; s->i = si + k * SI_SIZE;
    memo_clear(s);
}

/* The record row of an IMU event's set: its estimate, or NaN without one. */
static void record_row(const Set *s, double *rec, int est, int record_mode, Py_ssize_t rec_size)
{
    Py_ssize_t c;
    if (est) {
        write_record(s, rec, record_mode);
    } else {
        for (c = 0; c < rec_size; c++) rec[c] = NAN;
    }
}

/* The lane code for SSE2 pairs (any x86-64; the generic vectors elsewhere) and, where the
 * compiler can target it, AVX2 quads chosen at run time (function multiversioning by hand:
 * the same source, the same operations, the same bits). */
#define VW 2
#define LANE_FN
#define LANE_SUFFIX w2
#include "_lanes.h"
#undef VW
#undef LANE_FN
#undef LANE_SUFFIX
#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#define HAVE_LANES_AVX2 1
#define VW 4
#define LANE_FN __attribute__((target("avx2")))
#define LANE_SUFFIX w4
#include "_lanes.h"
#undef VW
#undef LANE_FN
#undef LANE_SUFFIX
#endif

/* The lane path of run_events: LANES_NONE (every set by the scalar routines), LANES_W2, or
 * LANES_W4 (AVX2); the widest the processor runs, chosen at import (lanes() changes it). */
enum { LANES_NONE, LANES_W2, LANES_W4 };
static int lane_path = LANES_W2;
/* The set-events the lane path took since import (lane_steps()): updated with the GIL held. */
static long long lane_steps_total = 0;

static int widest_lane_path(void)
{
#ifdef HAVE_LANES_AVX2
    if (__builtin_cpu_supports("avx2")) return LANES_W4;
#endif
    return LANES_W2;
}

/* One set (set k of the batch, bound in s) through every event by the scalar routines. */
static void run_set(Set *s, Py_ssize_t k, Py_ssize_t m, const int8_t *kinds,
                    const int64_t *stamps, const double *values, const int32_t *flags,
                    const double *covs, Py_ssize_t n, int16_t *reasons, const int64_t *rindex,
                    double *record, int record_mode, Py_ssize_t rec_size)
{
    Py_ssize_t e;
    for (e = 0; e < n; e++) {
        int out, est = 0;
        const double *cov = covs ? covs + 9 * e : NULL;
        if (kinds[e] == EV_IMU) {
            out = core_on_imu(s, stamps[e], values + 6 * e, flags[e], cov, &est);
            if (rindex != NULL && rindex[e] >= 0)
                record_row(s, record + (rindex[e] * m + k) * rec_size, est, record_mode,
                           rec_size);
        } else {
            out = core_on_mag(s, stamps[e], values + 6 * e, flags[e], cov);
        }
        if (reasons != NULL) reasons[e * m + k] = (int16_t)out;
    }
}

/* The batch loop of run_events on the lane path `path` (lane_path, read with the GIL held):
 * every event through every set. Each run of LANES sets whose settings allow it is a lane
 * group (events outer, the group's lanes inner); the other sets run one by one. Either way
 * each set's steps are those it takes alone. Returns the number of set-events the lane path
 * took. */
static int64_t run_blocks(int path, const int64_t *sw, const double *ru, const double *pa,
                          const double *co, double *sf, int64_t *si, Py_ssize_t m,
                          const int8_t *kinds, const int64_t *stamps, const double *values,
                          const int32_t *flags, const double *covs, Py_ssize_t n,
                          int16_t *reasons, const int64_t *rindex, double *record,
                          int record_mode, Py_ssize_t rec_size)
{
    Py_ssize_t k0 = 0;
    int64_t taken = 0;
    int l;
    while (k0 < m) {
        Set gs[LANES];
        int lanes_ok = path != LANES_NONE && k0 + LANES <= m;
        for (l = 0; l < LANES && lanes_ok; l++) {
            bind_set(gs + l, sw, ru, pa, co, sf, si, k0 + l);
            lanes_ok = lane_settings_ok(gs + l);
        }
        if (!lanes_ok) {                            /* set k0 alone */
            bind_set(gs, sw, ru, pa, co, sf, si, k0);
            run_set(gs, k0, m, kinds, stamps, values, flags, covs, n, reasons, rindex, record,
                    record_mode, rec_size);
            k0 += 1;
            continue;
        }
#ifdef HAVE_LANES_AVX2
        if (path == LANES_W4) {
            Group_w4 g;
            memcpy(g.s, gs, sizeof gs);
            taken += run_group_w4(&g, k0, m, kinds, stamps, values, flags, covs, n, reasons,
                                  rindex, record, record_mode, rec_size);
            k0 += LANES;
            continue;
        }
#endif
        {
            Group_w2 g;
            memcpy(g.s, gs, sizeof gs);
            taken += run_group_w2(&g, k0, m, kinds, stamps, values, flags, covs, n, reasons,
                                  rindex, record, record_mode, rec_size);
        }
        k0 += LANES;
    }
    return taken;
}

static const char lane_steps_doc[] =
    "lane_steps() -> int\n\n"
    "The set-events (one set, one event) that run_events ran on the lane path since import.";

static PyObject *lane_steps(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    (void)args;
    if (nargs != 0) {
        PyErr_Format(PyExc_TypeError, "lane_steps() takes no arguments (%zd given)", nargs);
        return NULL;
    }
    return PyLong_FromLongLong(lane_steps_total);
}

static const char lanes_doc[] =
    "lanes(path=None) -> str\n\n"
    "The batch loop's lane path: 'none' (every set by the scalar routines), 'w2' (SSE2 pairs)\n"
    "or 'w4' (AVX2 quads, where the processor has them); the widest at import. With a path,\n"
    "select it (tests and benchmarks: every path gives the same bits) and return the old one.";

static const char *const lane_path_names[] = {"none", "w2", "w4"};

static PyObject *lanes(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    int old = lane_path, k;
    const char *name;
    (void)self;
    if (nargs > 1) {
        PyErr_Format(PyExc_TypeError, "lanes() takes at most 1 argument (%zd given)", nargs);
        return NULL;
    }
    if (nargs == 1 && args[0] != Py_None) {
        name = PyUnicode_AsUTF8(args[0]);
        if (name == NULL) return NULL;
        for (k = 0; k < 3; k++)
            if (strcmp(name, lane_path_names[k]) == 0) break;
        if (k == 3 || (k == LANES_W4 && widest_lane_path() != LANES_W4)) {
            PyErr_Format(PyExc_ValueError, "lane path must be one of 'none', 'w2'%s, got %R",
                         widest_lane_path() == LANES_W4 ? ", 'w4'" : "", args[0]);
            return NULL;
        }
        lane_path = k;
    }
    return PyUnicode_FromString(lane_path_names[old]);
}

static const char run_events_doc[] =
    "run_events(switches, rules, params, coeffs, state_f, state_i, kinds, stamps, values,\n"
    "           flags, covs, reasons, record_index, record, record_mode) -> None\n\n"
    "Run the events through every set, in place (see estimator.filter.kernel).";

static PyObject *run_events(PyObject *self, PyObject *args)
{
    PyObject *o[15];
    Buf b[15];
    Py_ssize_t m, n, k;
    int record_mode, nb = 0;
    const int64_t *sw;
    const double *ru, *pa, *co, *values, *covs;
    double *sf, *record;
    int64_t *si;
    const int8_t *kinds;
    const int64_t *stamps, *rindex;
    const int32_t *flags;
    int16_t *reasons;
    Py_ssize_t nrec, rec_size;
    int64_t taken;
    int path = lane_path;
    (void)self;
    memset(b, 0, sizeof b);
    if (!PyArg_ParseTuple(args, "OOOOOOOOOOOOOOi", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5],
                          &o[6], &o[7], &o[8], &o[9], &o[10], &o[11], &o[12], &o[13],
                          &record_mode))
        return NULL;
    if (record_mode != 0 && record_mode != 1) {
        PyErr_SetString(PyExc_ValueError, "record_mode must be 0 (full) or 1 (q only)");
        return NULL;
    }
    rec_size = record_mode == 0 ? RE_SIZE : RQ_SIZE;
#define GET(idx, name, fmt, cnt, wr, opt) \
    do { nb = idx + 1; if (!get_buf(o[idx], &b[idx], name, fmt, cnt, wr, opt)) goto fail; } while (0)
    GET(0, "switches", 'q', SW_SIZE, 0, 0);
    GET(1, "rules", 'd', RU_SIZE, 0, 0);
    GET(2, "params", 'd', -1, 0, 0);
    m = b[2].b.len / 8 / PA_SIZE;
    if (m < 1 || m * PA_SIZE * 8 != b[2].b.len) {
        PyErr_SetString(PyExc_ValueError, "params must be (M, PA_SIZE) with M >= 1");
        goto fail;
    }
    GET(3, "coeffs", 'd', m * CO_SIZE, 0, 0);
    GET(4, "state_f", 'd', m * SF_SIZE, 1, 0);
    GET(5, "state_i", 'q', m * SI_SIZE, 1, 0);
    GET(6, "kinds", 'b', -1, 0, 0);
    n = b[6].b.len;
    GET(7, "stamps", 'q', n, 0, 0);
    GET(8, "values", 'd', n * 6, 0, 0);
    GET(9, "flags", 'i', n, 0, 0);
    GET(10, "covs", 'd', n * 9, 0, 1);
    GET(11, "reasons", 'h', n * m, 1, 1);
    GET(12, "record_index", 'q', n, 0, 1);
    GET(13, "record", 'd', -1, 1, 1);
    if ((b[12].held != 0) != (b[13].held != 0)) {
        PyErr_SetString(PyExc_ValueError, "record_index and record go together");
        goto fail;
    }
    nrec = b[13].held ? b[13].b.len / 8 / (m * rec_size) : 0;
    if (b[13].held && nrec * m * rec_size * 8 != b[13].b.len) {
        PyErr_SetString(PyExc_ValueError, "record must be (R, M, record size)");
        goto fail;
    }
    sw = b[0].b.buf; ru = b[1].b.buf; pa = b[2].b.buf; co = b[3].b.buf;
    sf = b[4].b.buf; si = b[5].b.buf; kinds = b[6].b.buf; stamps = b[7].b.buf;
    values = b[8].b.buf; flags = b[9].b.buf;
    covs = b[10].held ? b[10].b.buf : NULL;
    reasons = b[11].held ? b[11].b.buf : NULL;
    rindex = b[12].held ? b[12].b.buf : NULL;
    record = b[13].held ? b[13].b.buf : NULL;
    if (rindex != NULL)
        for (k = 0; k < n; k++)
            if (rindex[k] >= nrec || rindex[k] < -1) {
                PyErr_Format(PyExc_ValueError, "record_index[%zd] = %lld is outside [-1, %zd)",
                             k, (long long)rindex[k], nrec);
                goto fail;
            }
    Py_BEGIN_ALLOW_THREADS
    taken = run_blocks(path, sw, ru, pa, co, sf, si, m, kinds, stamps, values, flags, covs, n,
                       reasons, rindex, record, record_mode, rec_size);
    Py_END_ALLOW_THREADS
    lane_steps_total += taken;
    release(b, 15);
    Py_RETURN_NONE;
fail:
    release(b, nb > 15 ? 15 : nb);
    return NULL;
#undef GET
}

static const char reset_doc[] =
    "reset(switches, rules, params, coeffs, state_f, state_i) -> None\n\n"
    "Put every set into EstimatorCore's fresh state (uninitialised filter, no stamps).";

static PyObject *reset(PyObject *self, PyObject *args)
{
    PyObject *o[6];
    Buf b[6];
    Py_ssize_t m, k;
    int nb = 0;
    (void)self;
    memset(b, 0, sizeof b);
    if (!PyArg_ParseTuple(args, "OOOOOO", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5]))
        return NULL;
#define GET(idx, name, fmt, cnt, wr) \
    do { nb = idx + 1; if (!get_buf(o[idx], &b[idx], name, fmt, cnt, wr, 0)) goto fail; } while (0)
    GET(0, "switches", 'q', SW_SIZE, 0);
    GET(1, "rules", 'd', RU_SIZE, 0);
    GET(2, "params", 'd', -1, 0);
    m = b[2].b.len / 8 / PA_SIZE;
    if (m < 1 || m * PA_SIZE * 8 != b[2].b.len) {
        PyErr_SetString(PyExc_ValueError, "params must be (M, PA_SIZE) with M >= 1");
        goto fail;
    }
    GET(3, "coeffs", 'd', m * CO_SIZE, 0);
    GET(4, "state_f", 'd', m * SF_SIZE, 1);
    GET(5, "state_i", 'q', m * SI_SIZE, 1);
    for (k = 0; k < m; k++) {
        Set s;
        int j;
        s.sw = b[0].b.buf; s.ru = b[1].b.buf;
        s.pa = (const double *)b[2].b.buf + k * PA_SIZE;
        s.co = (const double *)b[3].b.buf + k * CO_SIZE;
        s.f = (double *)b[4].b.buf + k * SF_SIZE;
        s.i = (int64_t *)b[5].b.buf + k * SI_SIZE;
        memo_clear(&s);
        memset(s.f, 0, SF_SIZE * sizeof(double));
        memset(s.i, 0, SI_SIZE * sizeof(int64_t));
        filter_reset(&s);
        for (j = 0; j < 3; j++) s.f[SF_PENDING_MAG + j] = NAN;
        F_(&s, LAST_DT) = NAN;
        F_(&s, LAST_NIS_ACCEL) = NAN;
        F_(&s, LAST_NIS_MAG) = NAN;
    }
    release(b, 6);
    Py_RETURN_NONE;
fail:
    release(b, nb);
    return NULL;
#undef GET
}

/* One set bound once for the per-message calls: the arrays' data pointers, with references
 * to the arrays held by the capsule (the facade writes them in place, never reallocates). */
typedef struct {
    Set s;
    double *record;
    PyObject *refs[7];
} Bound;

#define BOUND_NAME "estimator.filter._kernel.Bound"

static void bound_free(PyObject *capsule)
{
    Bound *b = PyCapsule_GetPointer(capsule, BOUND_NAME);
    int k;
    if (b == NULL) return;
    for (k = 0; k < 7; k++) Py_XDECREF(b->refs[k]);
    PyMem_Free(b);
}

static const char bind_doc[] =
    "bind(switches, rules, params, coeffs, state_f, state_i, record) -> capsule\n\n"
    "Bind one set (M = 1) and a record row for imu() and mag().";

static PyObject *bind(PyObject *self, PyObject *args)
{
    PyObject *o[7], *capsule;
    Buf b[7];
    Bound *bd;
    int k, nb = 0;
    static const char *names[7] = {"switches", "rules", "params", "coeffs", "state_f",
                                   "state_i", "record"};
    static const char fmts[7] = {'q', 'd', 'd', 'd', 'd', 'q', 'd'};
    static const Py_ssize_t counts[7] = {SW_SIZE, RU_SIZE, PA_SIZE, CO_SIZE, SF_SIZE, SI_SIZE,
                                         RE_SIZE};
    (void)self;
    memset(b, 0, sizeof b);
    if (!PyArg_ParseTuple(args, "OOOOOOO", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5], &o[6]))
        return NULL;
    for (k = 0; k < 7; k++) {
        nb = k + 1;
        if (!get_buf(o[k], &b[k], names[k], fmts[k], counts[k], k >= 4, 0)) {
            release(b, nb);
            return NULL;
        }
    }
    bd = PyMem_Calloc(1, sizeof(Bound));
    if (bd == NULL) {
        release(b, 7);
        return PyErr_NoMemory();
    }
    bd->s.sw = b[0].b.buf; bd->s.ru = b[1].b.buf; bd->s.pa = b[2].b.buf;
    bd->s.co = b[3].b.buf; bd->s.f = b[4].b.buf; bd->s.i = b[5].b.buf;
    bd->record = b[6].b.buf;
    memo_clear(&bd->s);
    for (k = 0; k < 7; k++) {
        Py_INCREF(o[k]);
        bd->refs[k] = o[k];
    }
    release(b, 7);
    capsule = PyCapsule_New(bd, BOUND_NAME, bound_free);
    if (capsule == NULL) {
        for (k = 0; k < 7; k++) Py_DECREF(bd->refs[k]);
        PyMem_Free(bd);
    }
    return capsule;
}

static const char imu_doc[] =
    "imu(bound, stamp_ns, gx, gy, gz, ax, ay, az, flags) -> int\n\n"
    "One IMU message (no message covariance) through the bound set: the outcome code, plus 256\n"
    "when it yields an estimate (then written to the bound record row).";

/* The bound set of the capsule args[0] and the arguments of imu() / mag() (METH_FASTCALL: no
 * argument tuple, no format string): the int stamp args[1], expected - 3 floats from args[2]
 * into v, the int flags args[expected - 1]; NULL with the exception set on a wrong count or
 * type. */
static Bound *message_args(PyObject *const *args, Py_ssize_t nargs, Py_ssize_t expected,
                           const char *name, int64_t *stamp, double *v, int *flags)
{
    Bound *b;
    long long t;
    long fl;
    Py_ssize_t k;
    if (nargs != expected) {
        PyErr_Format(PyExc_TypeError, "%s() takes %zd arguments (%zd given)", name, expected,
                     nargs);
        return NULL;
    }
    b = PyCapsule_GetPointer(args[0], BOUND_NAME);
    if (b == NULL) return NULL;
    t = PyLong_AsLongLong(args[1]);
    if (t == -1 && PyErr_Occurred()) return NULL;
    for (k = 0; k < expected - 3; k++) {
        v[k] = PyFloat_AsDouble(args[2 + k]);
        if (v[k] == -1.0 && PyErr_Occurred()) return NULL;
    }
    fl = PyLong_AsLong(args[expected - 1]);
    if (fl == -1 && PyErr_Occurred()) return NULL;
    if (fl < INT32_MIN || fl > INT32_MAX) {
        PyErr_SetString(PyExc_OverflowError, "flags does not fit in int32");
        return NULL;
    }
    *stamp = (int64_t)t;
    *flags = (int)fl;
    return b;
}

static PyObject *imu(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    int64_t t;
    double v[6];
    int flags, est = 0, outcome;
    Bound *b;
    (void)self;
    b = message_args(args, nargs, 9, "imu", &t, v, &flags);
    if (b == NULL) return NULL;
    outcome = core_on_imu(&b->s, t, v, (int32_t)flags, NULL, &est);
    if (est) write_record(&b->s, b->record, 0);
    return PyLong_FromLong(outcome + (est ? 256 : 0));
}

static const char mag_doc[] =
    "mag(bound, stamp_ns, mx, my, mz, flags) -> int\n\n"
    "One magnetometer message (no message covariance) through the bound set: its outcome.";

static PyObject *mag(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    int64_t t;
    double v[3];
    int flags;
    Bound *b;
    (void)self;
    b = message_args(args, nargs, 6, "mag", &t, v, &flags);
    if (b == NULL) return NULL;
    return PyLong_FromLong(core_on_mag(&b->s, t, v, (int32_t)flags, NULL));
}

static const char covariance_doc[] =
    "covariance(bound) -> tuple of 9 floats\n\n"
    "The bound set's published orientation covariance about the world axes, rad^2, row-major:\n"
    "C^T (4 P_qe) C with the published factors and consider terms, what write_record records.";

static PyObject *covariance(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    double c[9];
    Bound *b;
    (void)self;
    if (nargs != 1) {
        PyErr_Format(PyExc_TypeError, "covariance() takes 1 argument (%zd given)", nargs);
        return NULL;
    }
    b = PyCapsule_GetPointer(args[0], BOUND_NAME);
    if (b == NULL) return NULL;
    published_covariance(&b->s, c);
    return Py_BuildValue("(ddddddddd)", c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7], c[8]);
}

static PyMethodDef methods[] = {
    {"run_events", run_events, METH_VARARGS, run_events_doc},
    {"reset", reset, METH_VARARGS, reset_doc},
    {"bind", bind, METH_VARARGS, bind_doc},
    {"imu", (PyCFunction)(void (*)(void))imu, METH_FASTCALL, imu_doc},
    {"mag", (PyCFunction)(void (*)(void))mag, METH_FASTCALL, mag_doc},
    {"covariance", (PyCFunction)(void (*)(void))covariance, METH_FASTCALL, covariance_doc},
    {"lanes", (PyCFunction)(void (*)(void))lanes, METH_FASTCALL, lanes_doc},
    {"lane_steps", (PyCFunction)(void (*)(void))lane_steps, METH_FASTCALL, lane_steps_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_kernel",
    "The filter's compiled kernel (see estimator.filter.kernel).", -1, methods,
    NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__kernel(void)
{
    PyObject *mod = PyModule_Create(&module);
    if (mod == NULL) return NULL;
    lane_path = widest_lane_path();
    if (PyModule_AddStringConstant(mod, "LAYOUT_HASH", LAYOUT_HASH) < 0) {
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
