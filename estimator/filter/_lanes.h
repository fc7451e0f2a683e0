/*
 * The lane groups of the filter's kernel (_kernel.c includes this file once per vector width):
 * LANES sets side by side on vectors of VW doubles. _kernel.c defines VW, LANE_FN (the
 * functions' attribute: the instruction set of this width) and LANE_SUFFIX (the names'
 * suffix) before each inclusion.
 */
/* The batch loop runs LANES sets side by side (a group): the hot path of the sets that take
 * their common branch (the prediction's covariance, the accelerometer update, the heading
 * update) is computed on vectors of VW lanes (GCC/Clang vector types: SSE2 pairs on any
 * x86-64, AVX2 quads where the processor has them) over a struct-of-arrays copy of q, b_g, b_a and P. Every lane does exactly
 * the scalar routine's operations in its order (no contraction, no reassociation; a select
 * where the scalar code branches), so a set in a group gives the bits it gives alone. A set
 * whose step takes another branch runs the scalar routine on its own state, written out of
 * the group before and read back after. */
#define NV (LANES / VW)
#define LANE_CAT(a, b) a##_##b
#define LANE_NAME(a, b) LANE_CAT(a, b)
#define V2 LANE_NAME(V2, LANE_SUFFIX)
#define M2 LANE_NAME(M2, LANE_SUFFIX)
#define Lane LANE_NAME(Lane, LANE_SUFFIX)
#define Mask LANE_NAME(Mask, LANE_SUFFIX)
#define Group LANE_NAME(Group, LANE_SUFFIX)
#define ZERO2 LANE_NAME(ZERO2, LANE_SUFFIX)
#define vsel LANE_NAME(vsel, LANE_SUFFIX)
#define vsqrt LANE_NAME(vsqrt, LANE_SUFFIX)
#define vfinite LANE_NAME(vfinite, LANE_SUFFIX)
#define lane_in LANE_NAME(lane_in, LANE_SUFFIX)
#define lane_out LANE_NAME(lane_out, LANE_SUFFIX)
#define lanes_zero_rate LANE_NAME(lanes_zero_rate, LANE_SUFFIX)
#define lanes_rate_noise LANE_NAME(lanes_rate_noise, LANE_SUFFIX)
#define sign_flip_mask LANE_NAME(sign_flip_mask, LANE_SUFFIX)
#define lane_restart LANE_NAME(lane_restart, LANE_SUFFIX)
#define lanes_finite LANE_NAME(lanes_finite, LANE_SUFFIX)
#define lanes_transition LANE_NAME(lanes_transition, LANE_SUFFIX)
#define lanes_propagate LANE_NAME(lanes_propagate, LANE_SUFFIX)
#define lanes_exact_step LANE_NAME(lanes_exact_step, LANE_SUFFIX)
#define lanes_apply_error LANE_NAME(lanes_apply_error, LANE_SUFFIX)
#define lanes_correct LANE_NAME(lanes_correct, LANE_SUFFIX)
#define lanes_imu LANE_NAME(lanes_imu, LANE_SUFFIX)
#define group_imu LANE_NAME(group_imu, LANE_SUFFIX)
#define lanes_correct_heading LANE_NAME(lanes_correct_heading, LANE_SUFFIX)
#define lanes_mag LANE_NAME(lanes_mag, LANE_SUFFIX)
#define group_mag LANE_NAME(group_mag, LANE_SUFFIX)
#define run_group LANE_NAME(run_group, LANE_SUFFIX)

typedef double V2 __attribute__((vector_size(8 * VW)));
typedef long long M2 __attribute__((vector_size(8 * VW)));   /* a lane mask: -1 (true) or 0 */

/* One double per lane, as NV vectors (v) or LANES doubles (d). */
typedef union {
    V2 v[NV];
    double d[LANES];
} Lane;

typedef union {
    M2 v[NV];
    long long d[LANES];
} Mask;

typedef struct {
    Set s[LANES];
    Lane x[LANE_STATE];      /* x[SF offset]: the group's q, b_g, b_a, P */
    int symmetric[LANES];    /* the lane's P is symmetric bit for bit (lane_in) */
} Group;

#define LN for (l = 0; l < LANES; l++)
#define VN for (v = 0; v < NV; v++)
#define V_(a) ((a).v[v])                     /* lane vector v of a Lane or Mask */
#define GX(g, k) ((g)->x[k])
#define GP(g, idx) ((g)->x[SF_P + (idx)])   /* P element idx (row-major 9x9) */

static const V2 ZERO2 = {0.0};

/* m ? a : b, lane by lane. */
static inline LANE_FN V2 vsel(M2 m, V2 a, V2 b)
{
    return (V2)((m & (M2)a) | (~m & (M2)b));
}

static inline LANE_FN V2 vsqrt(V2 a)
{
    V2 r;
    int k;
    for (k = 0; k < VW; k++) r[k] = sqrt(a[k]);
    return r;
}

/* isfinite, lane by lane: a - a is 0 exactly when a is finite (NaN for NaN and +-inf). */
static inline LANE_FN M2 vfinite(V2 a)
{
    return (a - a) == ZERO2;
}


/* Lane l's q, b_g, b_a and P from its set's state. */
static LANE_FN void lane_in(Group *g, int l)
{
    const double *p = g->s[l].f + SF_P;
    int k, i, j, sym = 1;
    for (k = 0; k < LANE_STATE; k++) g->x[k].d[l] = g->s[l].f[k];
    /* Every update keeps P symmetric bit for bit (both triangles get one value), so that the
     * lanes' Joseph update writes P_ji = P_ij without a select; a set whose P is not (a state
     * from elsewhere) takes the scalar routines, which keep its lower triangle. */
    for (i = 1; i < 9 && sym; i++)
        for (j = 0; j < i; j++)
            if (memcmp(p + 9 * i + j, p + 9 * j + i, sizeof(double)) != 0) {
                sym = 0;
                break;
            }
    g->symmetric[l] = sym;
}

/* Lane l's q, b_g, b_a and P into its set's state. */
static LANE_FN void lane_out(Group *g, int l)
{
    int k;
    for (k = 0; k < LANE_STATE; k++) g->s[l].f[k] = g->x[k].d[l];
}



/* The core's finite-state check after the lanes' update (state_finite): fin is set on the
 * lanes whose trace P and q sum are finite. */
static LANE_FN void lanes_finite(Group *g, Mask *fin)
{
    int k, v;
    VN {
        V2 trace = V_(GP(g, 0));
        for (k = 1; k < 9; k++) trace += V_(GP(g, 10 * k));
        V_(*fin) = vfinite(trace)
                   & vfinite(V_(GX(g, 0)) + V_(GX(g, 1)) + V_(GX(g, 2)) + V_(GX(g, 3)));
    }
}

/* A lane whose state is not finite (lanes_finite): count RS_FILTER_NONFINITE (into *last) and
 * restart the set (core_restart, on its own state). */
static LANE_FN void lane_restart(Group *g, int l, int *last)
{
    count(g->s + l, RS_FILTER_NONFINITE, last);
    lane_out(g, l);
    core_restart(g->s + l);
    lane_in(g, l);
}

/* transition_top on every lane: the upper 3x6 block [F11, F12] of F = expm(A dt) for the
 * lanes' rate w and dt (the series of sin, 1 - cos and x - sin below SMALL_ANGLE, else the
 * closed form with sin and cos per lane); f as transition_top's t, lane by lane. */
static LANE_FN void lanes_transition(Group *g, const Lane *w, const Lane *dt, Lane *f)
{
    Lane s1, c1, s2, cube;
    int k, l, v;
    if (g->s[0].sw[SW_A_MATRIX_BLOCK] == A_MATRIX_BLOCK_ZERO) {   /* F11 = I, F12 = -dt/2 I */
        VN {
            V2 h = -0.5 * V_(*dt);
            for (k = 0; k < 18; k++) V_(f[k]) = ZERO2;
            V_(f[0]) = V_(f[7]) = V_(f[14]) = ZERO2 + 1.0;
            V_(f[3]) = V_(f[10]) = V_(f[17]) = h;
        }
        return;
    }
    LN cube.d[l] = memo_cube(g->s + l, MEMO_DT_CUBED, dt->d[l]);
    VN {                                             /* series of sin, 1 - cos, x - sin */
        V2 w0 = V_(w[0]), w1 = V_(w[1]), w2 = V_(w[2]), d = V_(*dt);
        V2 theta2 = (w0 * w0 + w1 * w1 + w2 * w2) * d * d;
        V_(s1) = d * (1.0 - theta2 / 6.0 * (1.0 - theta2 / 20.0));
        V_(c1) = d * d * (0.5 - theta2 / 24.0 * (1.0 - theta2 / 30.0));
        V_(s2) = V_(cube) * (1.0 / 6.0 - theta2 / 120.0 * (1.0 - theta2 / 42.0));
    }
    LN {
        double w0 = w[0].d[l], w1 = w[1].d[l], w2 = w[2].d[l], d = dt->d[l];
        double rate2 = w0 * w0 + w1 * w1 + w2 * w2;
        if (!(rate2 * d * d < SMALL_ANGLE * SMALL_ANGLE)) {   /* the closed form */
            double rate = sqrt(rate2), sn = sin(rate * d);
            s1.d[l] = sn / rate;
            c1.d[l] = (1.0 - cos(rate * d)) / rate2;
            s2.d[l] = (d - sn / rate) / rate2;
        }
    }
    VN {
        V2 w0 = V_(w[0]), w1 = V_(w[1]), w2 = V_(w[2]), d = V_(*dt);
        V2 a = w0 * w0, b = w1 * w1, c = w2 * w2, p1 = V_(s1), p2 = V_(c1), p3 = V_(s2);
        V2 d0 = -(b + c), d1 = -(a + c), d2 = -(a + b);       /* diagonal of [w x]^2 */
        V2 xy = w0 * w1, xz = w0 * w2, yz = w1 * w2;
        V2 sx = p1 * w0, sy = p1 * w1, sz = p1 * w2;
        V2 cx = p2 * w0, cy = p2 * w1, cz = p2 * w2;
        V2 cxy = p2 * xy, cxz = p2 * xz, cyz = p2 * yz;
        V2 txy = p3 * xy, txz = p3 * xz, tyz = p3 * yz;
        /* F11 = I - s1 [w x] + c1 [w x]^2, F12 = -0.5 (dt I - c1 [w x] + s2 [w x]^2) */
        V_(f[0]) = 1.0 + p2 * d0; V_(f[1]) = sz + cxy; V_(f[2]) = cxz - sy;
        V_(f[3]) = -0.5 * (d + p3 * d0); V_(f[4]) = -0.5 * (cz + txy);
        V_(f[5]) = -0.5 * (txz - cy);
        V_(f[6]) = cxy - sz; V_(f[7]) = 1.0 + p2 * d1; V_(f[8]) = sx + cyz;
        V_(f[9]) = -0.5 * (txy - cz); V_(f[10]) = -0.5 * (d + p3 * d1);
        V_(f[11]) = -0.5 * (cx + tyz);
        V_(f[12]) = sy + cxz; V_(f[13]) = cyz - sx; V_(f[14]) = 1.0 + p2 * d2;
        V_(f[15]) = -0.5 * (cy + txz); V_(f[16]) = -0.5 * (tyz - cx);
        V_(f[17]) = -0.5 * (d + p3 * d2);
    }
}

/* propagate_covariance on every lane: P <- F P F^T + Q_d with the lanes' [F11 F12] f and
 * noise q11, q12, q22, q33 (the same products and sums in the same order). */
static LANE_FN void lanes_propagate(Group *g, const Lane *f, const Lane *q11, const Lane *q12,
                            const Lane *q22, const Lane *q33)
{
    Lane t[27];
    int i, j, k, v;
    for (j = 0; j < 9; j++)                           /* T = [F11 F12] P[0:6, :] (3, 9) */
        for (i = 0; i < 3; i++) {
            const Lane *fi = f + 6 * i;
            VN V_(t[9 * i + j]) =
                ((((V_(fi[0]) * V_(GP(g, j)) + V_(fi[1]) * V_(GP(g, 9 + j)))
                   + V_(fi[2]) * V_(GP(g, 18 + j))) + V_(fi[3]) * V_(GP(g, 27 + j)))
                 + V_(fi[4]) * V_(GP(g, 36 + j))) + V_(fi[5]) * V_(GP(g, 45 + j));
        }
    for (i = 0; i < 3; i++) {
        const Lane *ti = t + 9 * i;
        for (j = i; j < 3; j++) {                     /* attitude block: T [F11 F12]^T */
            const Lane *fj = f + 6 * j;
            VN {
                V2 acc = ((((V_(ti[0]) * V_(fj[0]) + V_(ti[1]) * V_(fj[1]))
                            + V_(ti[2]) * V_(fj[2])) + V_(ti[3]) * V_(fj[3]))
                          + V_(ti[4]) * V_(fj[4])) + V_(ti[5]) * V_(fj[5]);
                if (i == j) acc += V_(*q11);
                V_(GP(g, 9 * i + j)) = acc;
                V_(GP(g, 9 * j + i)) = acc;
            }
        }
        for (j = 3; j < 9; j++)                       /* attitude rows x bias columns: T */
            VN {
                V2 val = V_(ti[j]);
                if (j == i + 3) val += V_(*q12);
                V_(GP(g, 9 * i + j)) = val;
                V_(GP(g, 9 * j + i)) = val;
            }
    }
    for (k = 3; k < 6; k++) VN V_(GP(g, 10 * k)) += V_(*q22);
    for (k = 6; k < 9; k++) VN V_(GP(g, 10 * k)) += V_(*q33);
}

/* All lanes -1 with sign_flip (q's sign kept so that eta >= 0), else 0. */
static LANE_FN M2 sign_flip_mask(const Group *g)
{
    M2 m = {0};
    return m + mask_of((int)g->s[0].sw[SW_SIGN_FLIP]);
}

/* exact_step on every lane: q <- normalise(q (x) exp_increment(w, dt)), the sign kept
 * positive with sign_flip (filter_predict); sin and cos per lane (libm). */
static LANE_FN void lanes_exact_step(Group *g, const Lane *w, const Lane *dt)
{
    Lane rate, half, sinc, b0;
    M2 flip = sign_flip_mask(g);
    int l, v;
    VN {
        V2 w0 = V_(w[0]), w1 = V_(w[1]), w2 = V_(w[2]);
        V_(rate) = vsqrt(w0 * w0 + w1 * w1 + w2 * w2);
        V_(half) = 0.5 * V_(rate) * V_(*dt);
    }
    LN {
        double hf = half.d[l];
        if (hf < 1e-4) {
            sinc.d[l] = 0.5 * dt->d[l] * (1.0 - hf * hf / 6.0);
            b0.d[l] = cos(hf);
        } else {                                      /* sin and cos of one angle: sincos */
            sinc.d[l] = sin(hf) / rate.d[l];
            b0.d[l] = cos(hf);
        }
    }
    VN {
        V2 e1 = V_(GX(g, 0)), e2 = V_(GX(g, 1)), e3 = V_(GX(g, 2)), eta = V_(GX(g, 3));
        V2 sn = V_(sinc), c0 = V_(b0);
        V2 b1 = V_(w[0]) * sn, b2 = V_(w[1]) * sn, b3 = V_(w[2]) * sn;
        V2 x = eta * b1 + c0 * e1 + e2 * b3 - e3 * b2;
        V2 y = eta * b2 + c0 * e2 + e3 * b1 - e1 * b3;
        V2 z = eta * b3 + c0 * e3 + e1 * b2 - e2 * b1;
        V2 ww = eta * c0 - e1 * b1 - e2 * b2 - e3 * b3;
        V2 n = vsqrt(x * x + y * y + z * z + ww * ww);
        M2 neg;
        x = x / n; y = y / n; z = z / n; ww = ww / n;
        neg = flip & (ww < ZERO2);                    /* sign_flip: q <- -q when eta < 0 */
        V_(GX(g, 0)) = vsel(neg, -x, x);
        V_(GX(g, 1)) = vsel(neg, -y, y);
        V_(GX(g, 2)) = vsel(neg, -z, z);
        V_(GX(g, 3)) = vsel(neg, -ww, ww);
    }
}

/* apply_error on the lanes of use: q <- normalise(q (x) [dx_q, 1]) (the sign kept positive
 * with sign_flip), and with biases b += dx_b. */
static LANE_FN void lanes_apply_error(Group *g, const Lane *dx, const Mask *use, int biases)
{
    M2 flip = sign_flip_mask(g);
    int k, v;
    VN {
        V2 d1 = V_(dx[0]), d2 = V_(dx[1]), d3 = V_(dx[2]);
        V2 e1 = V_(GX(g, 0)), e2 = V_(GX(g, 1)), e3 = V_(GX(g, 2)), eta = V_(GX(g, 3));
        V2 x = eta * d1 + e1 + e2 * d3 - e3 * d2;
        V2 y = eta * d2 + e2 + e3 * d1 - e1 * d3;
        V2 z = eta * d3 + e3 + e1 * d2 - e2 * d1;
        V2 w = eta - e1 * d1 - e2 * d2 - e3 * d3;
        V2 n = vsqrt(x * x + y * y + z * z + w * w);
        M2 u = V_(*use);
        n = vsel(flip & (w < ZERO2), -n, n);
        V_(GX(g, 0)) = vsel(u, x / n, e1);
        V_(GX(g, 1)) = vsel(u, y / n, e2);
        V_(GX(g, 2)) = vsel(u, z / n, e3);
        V_(GX(g, 3)) = vsel(u, w / n, eta);
    }
    if (biases)
        for (k = 0; k < 6; k++)
            VN {
                V2 b = V_(GX(g, SF_GYRO_BIAS + k));
                V_(GX(g, SF_GYRO_BIAS + k)) = vsel(V_(*use), b + V_(dx[3 + k]), b);
            }
}

/* correct on every lane (R = r I): S = H P H^T + R = L L^T, the NIS, and on the lanes of use
 * whose S is positive definite and whose NIS passes the gate (> 0), Joseph's form
 * P <- P - B B^T (B = P H^T L^-T) and the correction K z folded into q and the biases. Per
 * lane: ok (S positive definite), nis (NaN when not), applied. */
static LANE_FN void lanes_correct(Group *g, const Lane *z, const Lane *hp, const Lane *sf,
                          const Lane *r, const Lane *gate, const Mask *use, Mask *ok,
                          Lane *nis, Mask *applied)
{
    Lane b0[9], b1[9], b2[9], dx[9], k0, k1, k2, i00, i10, i11, i20, i21, i22;
    const V2 nan2 = ZERO2 + NAN;
    int i, j, v;
    VN {
        /* S, symmetric, as correct forms it (R's zero off-diagonal added) */
        V2 a = V_(sf[0]) + V_(*r);
        V2 b = ((V_(sf[1]) + ZERO2) + (V_(sf[3]) + ZERO2)) * 0.5;
        V2 c = ((V_(sf[2]) + ZERO2) + (V_(sf[6]) + ZERO2)) * 0.5;
        V2 d = V_(sf[4]) + V_(*r);
        V2 e = ((V_(sf[5]) + ZERO2) + (V_(sf[7]) + ZERO2)) * 0.5;
        V2 f = V_(sf[8]) + V_(*r);
        /* cholesky3: L L^T = S */
        V2 l00 = vsqrt(a), l10 = b / l00, l20 = c / l00, r1 = d - l10 * l10;
        M2 good = (a > ZERO2) & vfinite(a) & (r1 > ZERO2);
        V2 l11 = vsqrt(r1);
        V2 l21 = (e - l20 * l10) / l11;
        V2 r2 = f - l20 * l20 - l21 * l21;
        V2 l22, j00, j11, j22, j10, j21, j20, w0, w1, w2, n;
        good = good & (r2 > ZERO2) & vfinite(r2);
        l22 = vsqrt(r2);
        j00 = 1.0 / l00; j11 = 1.0 / l11; j22 = 1.0 / l22;               /* L^-1 */
        j10 = -l10 * j00 * j11;
        j21 = -l21 * j11 * j22;
        j20 = (l10 * l21 - l11 * l20) * j00 * j11 * j22;
        w0 = j00 * V_(z[0]);                                              /* L^-1 z */
        w1 = j10 * V_(z[0]) + j11 * V_(z[1]);
        w2 = j20 * V_(z[0]) + j21 * V_(z[1]) + j22 * V_(z[2]);
        n = w0 * w0 + w1 * w1 + w2 * w2;
        V_(*ok) = good;
        V_(*nis) = vsel(good, n, nan2);
        V_(*applied) = good & V_(*use) & ~((V_(*gate) > ZERO2) & (n > V_(*gate)));
        V_(k0) = j00 * w0 + j10 * w1 + j20 * w2;                          /* M z */
        V_(k1) = j11 * w1 + j21 * w2;
        V_(k2) = j22 * w2;
        V_(i00) = j00; V_(i10) = j10; V_(i11) = j11;
        V_(i20) = j20; V_(i21) = j21; V_(i22) = j22;
    }
    /* B^T = L^-1 (H P), zero on the lanes not applied; (K z)^T = (M z)^T H P */
    for (j = 0; j < 9; j++)
        VN {
            V2 h0 = V_(hp[j]), h1 = V_(hp[9 + j]), h2 = V_(hp[18 + j]);
            M2 ap = V_(*applied);
            V_(b0[j]) = (V2)(ap & (M2)(V_(i00) * h0));
            V_(b1[j]) = (V2)(ap & (M2)(V_(i10) * h0 + V_(i11) * h1));
            V_(b2[j]) = (V2)(ap & (M2)((V_(i20) * h0 + V_(i21) * h1) + V_(i22) * h2));
            V_(dx[j]) = (V_(k0) * h0 + V_(k1) * h1) + V_(k2) * h2;
        }
    /* joseph_rank3: P_ij - (B B^T)_ij for j >= i (P_ij - 0 = P_ij exactly where B = 0),
     * mirrored to P_ji (P is symmetric bit for bit on the lanes: lane_in) */
    for (i = 0; i < 9; i++)
        for (j = i; j < 9; j++)
            VN {
                V2 val = V_(GP(g, 9 * i + j)) - ((V_(b0[i]) * V_(b0[j]) + V_(b1[i]) * V_(b1[j]))
                                                 + V_(b2[i]) * V_(b2[j]));
                V_(GP(g, 9 * i + j)) = val;
                V_(GP(g, 9 * j + i)) = val;
            }
    lanes_apply_error(g, dx, applied, 1);
}

/* add_rate_noise on the lanes of use: P11 += v (I - u u^T), u = C(q) e_z (its third
 * column), v = 0.25 (k |w|)^2 dt per lane. */
static LANE_FN void lanes_rate_noise(Group *g, const Lane *rv, const Mask *use)
{
    int i, j, v;
    VN {
        V2 e1 = V_(GX(g, 0)), e2 = V_(GX(g, 1)), e3 = V_(GX(g, 2)), eta = V_(GX(g, 3));
        V2 u[3];
        u[0] = 2.0 * (e1 * e3 - eta * e2);
        u[1] = 2.0 * (e2 * e3 + eta * e1);
        u[2] = 1.0 - 2.0 * (e1 * e1 + e2 * e2);
        for (i = 0; i < 3; i++)
            for (j = 0; j < 3; j++) {
                V2 p = V_(GP(g, 9 * i + j));
                V2 add = V_(*rv) * ((i == j ? 1.0 : 0.0) - u[i] * u[j]);
                V_(GP(g, 9 * i + j)) = vsel(V_(*use), p + add, p);
            }
    }
}

/* The zero-rate update on the lanes of use (rest_accel_window at rest): z = lp(y_g) - b_g,
 * H = [0, I, 0] (H P = P[3:6, :]), R = zero_rate_noise^2 I, no gate; counted per set. */
static LANE_FN void lanes_zero_rate(Group *g, const Mask *use)
{
    Lane z[3], hp[27], sf[9], r, gate, nis;
    Mask ok, applied;
    int i, j, k, l, v;
    LN {
        const double *lg = g->s[l].f + SF_LP_GYRO;
        for (k = 0; k < 3; k++) z[k].d[l] = lg[k] - GX(g, SF_GYRO_BIAS + k).d[l];
        r.d[l] = CO_(g->s + l, R_ZERO_RATE);
        gate.d[l] = 0.0;
    }
    for (i = 0; i < 3; i++)
        for (j = 0; j < 9; j++) VN V_(hp[9 * i + j]) = V_(GP(g, 9 * (3 + i) + j));
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++) VN V_(sf[3 * i + j]) = V_(hp[9 * i + 3 + j]);
    lanes_correct(g, z, hp, sf, &r, &gate, use, &ok, &nis, &applied);
    LN
        if (applied.d[l]) I_(g->s + l, ZERO_RATE_UPDATES) += 1;
}

/* The lanes' step of core_on_imu's common branch (act: the lanes that take it):
 * filter_predict (exact; mean, latest or delayed rate; the gyro scale factors), the rest
 * detector's and the new-field rule's gyro windows, propagate_covariance, the rate noise,
 * filter_update_accel (the rest detector with the zero-rate update, the world-frame low-pass
 * and its noise, the configured R and the NIS gate), the core's counters and the finite-state
 * check. outcome[l] and est[l] as core_on_imu returns them (on the active lanes). */
static LANE_FN void lanes_imu(Group *g, const Mask *act, int64_t t, const double *y,
                      const double *accel, int *outcome, int *est)
{
    Lane f[18], z[3], hp[27], sf[9], h[3], q11, q12, q22, q33, r, gate, gz, nis, wl[3], dtl;
    Lane rv, ay[3];
    Mask ok, applied, rate_noise, zero_rate, all, fin;
    double dt[LANES];
    const int64_t *sw = g->s[0].sw;
    int l, i, j, k, v, any_rate_noise = 0, any_zero_rate = 0;
    LN {                                            /* filter_predict */
        Set *s = g->s + l;
        double *prev = s->f + SF_GYRO_PREV, ys[3], pv[3], w0, w1, w2;
        const double *yl = y;
        dt[l] = (double)(t - I_(s, LAST_IMU_NS)) * 1e-9;
        if (gyro_scale_on(s)) {
            scale_gyro(s, y, ys);
            yl = ys;
        }
        for (k = 0; k < 3; k++) pv[k] = prev[k];
        if (sw[SW_GYRO_STEP_RATE] == GYRO_STEP_RATE_MEAN) {        /* mean rate - b_g */
            w0 = 0.5 * (yl[0] + pv[0]) - GX(g, SF_GYRO_BIAS).d[l];
            w1 = 0.5 * (yl[1] + pv[1]) - GX(g, SF_GYRO_BIAS + 1).d[l];
            w2 = 0.5 * (yl[2] + pv[2]) - GX(g, SF_GYRO_BIAS + 2).d[l];
        } else {                                                   /* latest rate - b_g */
            w0 = yl[0] - GX(g, SF_GYRO_BIAS).d[l];
            w1 = yl[1] - GX(g, SF_GYRO_BIAS + 1).d[l];
            w2 = yl[2] - GX(g, SF_GYRO_BIAS + 2).d[l];
        }
        if (PA_(s, GYRO_DELAY) > 0.0) {
            double rd[3];
            delayed_rate(s, yl, pv, dt[l], rd);
            w0 = rd[0] - GX(g, SF_GYRO_BIAS).d[l];
            w1 = rd[1] - GX(g, SF_GYRO_BIAS + 1).d[l];
            w2 = rd[2] - GX(g, SF_GYRO_BIAS + 2).d[l];
        }
        wl[0].d[l] = w0; wl[1].d[l] = w1; wl[2].d[l] = w2; dtl.d[l] = dt[l];
        if (sw[SW_PROCESS_NOISE] == PROCESS_NOISE_CONTINUOUS) {
            double qbg = CO_(s, QBG);
            q11.d[l] = CO_(s, QG) * dt[l] + qbg * memo_cube(s, MEMO_DT_CUBED, dt[l]) / 12.0;
            q12.d[l] = -0.25 * qbg * dt[l] * dt[l];
            q22.d[l] = qbg * dt[l];
            q33.d[l] = CO_(s, QBA) * dt[l];
        } else {
            q11.d[l] = CO_(s, QG); q12.d[l] = 0.0; q22.d[l] = CO_(s, QBG);
            q33.d[l] = CO_(s, QBA);
        }
        {
            double kr = PA_(s, GYRO_RATE_NOISE);
            rv.d[l] = 0.25 * (kr * kr) * (w0 * w0 + w1 * w1 + w2 * w2) * dt[l];
            rate_noise.d[l] = mask_of(act->d[l] && kr > 0.0);
            any_rate_noise |= kr > 0.0;
        }
        gz.d[l] = CO_(s, G_Z);
        all.d[l] = -1;
        if (!act->d[l]) continue;
        F_(s, LAST_DT) = dt[l];
        prev[0] = yl[0]; prev[1] = yl[1]; prev[2] = yl[2];
        F_(s, TIME) += dt[l];
        if (sw[SW_REST_DETECTION]) rest_gyro_window(s, yl, dt[l]);
        if (sw[SW_USE_MAG] && PA_(s, MAG_NEW_FIELD_TIME) > 0.0)
            mag_rotation_window(s, yl, dt[l]);
        I_(s, LAST_IMU_NS) = t;
    }
    lanes_transition(g, wl, &dtl, f);
    lanes_exact_step(g, wl, &dtl);
    lanes_propagate(g, f, &q11, &q12, &q22, &q33);
    if (any_rate_noise) lanes_rate_noise(g, &rv, &rate_noise);
    LN {                                            /* filter_update_accel: the rest detector */
        Set *s = g->s + l;
        double dta = F_(s, TIME) - F_(s, LAST_ACCEL_TIME);
        zero_rate.d[l] = 0;
        dtl.d[l] = dta;
        if (!act->d[l]) continue;
        F_(s, LAST_ACCEL_TIME) = F_(s, TIME);
        if (sw[SW_REST_DETECTION] && rest_accel_state(s, accel, dta)) {
            zero_rate.d[l] = -1;
            any_zero_rate = 1;
        }
    }
    if (any_zero_rate) lanes_zero_rate(g, &zero_rate);
    LN {                                            /* R, the world-frame low-pass, the gate */
        Set *s = g->s + l;
        double yl[3] = {accel[0], accel[1], accel[2]};
        r.d[l] = CO_(s, R_ACCEL);
        gate.d[l] = PA_(s, ACCEL_NIS_GATE);
        if (act->d[l]) {
            if (sw[SW_REST_DETECTION] && I_(s, AT_REST) && PA_(s, ACCEL_REST_NOISE) > 0.0)
                r.d[l] = pow(PA_(s, ACCEL_REST_NOISE), 2.0);   /* no external acceleration */
            if (PA_(s, ACCEL_LOWPASS_TIME_CONSTANT) > 0.0) {
                for (k = 0; k < SF_ACCEL_BIAS; k++) s->f[k] = GX(g, k).d[l];   /* q, b_g */
                lowpass_world(s, yl, dtl.d[l]);
                if (PA_(s, ACCEL_EXTERNAL_GAIN) > 0.0)   /* the shaking adds noise */
                    r.d[l] += pow(PA_(s, ACCEL_EXTERNAL_GAIN), 2.0) * F_(s, ACCEL_EXTERNAL_POWER);
            }
        }
        for (k = 0; k < 3; k++) ay[k].d[l] = yl[k];
    }
    VN {                                            /* z and H = [2 [c x], 0, I], c = C(q) g */
        V2 e1 = V_(GX(g, 0)), e2 = V_(GX(g, 1)), e3 = V_(GX(g, 2)), eta = V_(GX(g, 3));
        V2 c0 = 2.0 * (e1 * e3 - eta * e2) * V_(gz);
        V2 c1 = 2.0 * (e2 * e3 + eta * e1) * V_(gz);
        V2 c2 = (1.0 - 2.0 * (e1 * e1 + e2 * e2)) * V_(gz);
        V_(z[0]) = V_(ay[0]) - (c0 + V_(GX(g, SF_ACCEL_BIAS)));
        V_(z[1]) = V_(ay[1]) - (c1 + V_(GX(g, SF_ACCEL_BIAS + 1)));
        V_(z[2]) = V_(ay[2]) - (c2 + V_(GX(g, SF_ACCEL_BIAS + 2)));
        V_(h[0]) = 2.0 * c0; V_(h[1]) = 2.0 * c1; V_(h[2]) = 2.0 * c2;
    }
    for (j = 0; j < 9; j++)                         /* H P */
        VN {
            V2 p0 = V_(GP(g, j)), p1 = V_(GP(g, 9 + j)), p2 = V_(GP(g, 18 + j));
            V_(hp[j]) = (-V_(h[2]) * p1 + V_(h[1]) * p2) + V_(GP(g, 54 + j));
            V_(hp[9 + j]) = (V_(h[2]) * p0 - V_(h[0]) * p2) + V_(GP(g, 63 + j));
            V_(hp[18 + j]) = (-V_(h[1]) * p0 + V_(h[0]) * p1) + V_(GP(g, 72 + j));
        }
    for (i = 0; i < 3; i++)                         /* H P H^T */
        VN {
            const Lane *row = hp + 9 * i;
            V_(sf[3 * i]) = (-V_(h[2]) * V_(row[1]) + V_(h[1]) * V_(row[2])) + V_(row[6]);
            V_(sf[3 * i + 1]) = (V_(h[2]) * V_(row[0]) - V_(h[0]) * V_(row[2])) + V_(row[7]);
            V_(sf[3 * i + 2]) = (-V_(h[1]) * V_(row[0]) + V_(h[0]) * V_(row[1])) + V_(row[8]);
        }
    lanes_correct(g, z, hp, sf, &r, &gate, &all, &ok, &nis, &applied);
    lanes_finite(g, &fin);
    LN {                                            /* the filter's and the core's counters */
        Set *s = g->s + l;
        int reason = !ok.d[l] ? RS_ACCEL_SINGULAR_INNOVATION_COVARIANCE
                     : (applied.d[l] ? RS_OK : RS_ACCEL_NIS_GATE), last = -1;
        if (!act->d[l]) continue;
        if (reason == RS_ACCEL_NIS_GATE) I_(s, SKIPPED_NIS) += 1;
        accel_gate_after(s, gate.d[l], nis.d[l]);
        I_(s, LAST_ACCEL_REASON) = reason;
        F_(s, LAST_NIS_ACCEL) = nis.d[l];
        if (!applied.d[l]) count(s, reason, &last);
        if (!fin.d[l]) {
            lane_restart(g, l, &last);
            outcome[l] = last;
            est[l] = 0;
            continue;
        }
        I_(s, IMU_COUNT) += 1;
        est[l] = 1;
        outcome[l] = last >= 0 ? last : RS_OK;
    }
}

/* One IMU event through the group: the lanes that take the common branch together, the
 * others by core_on_imu on their own state. Returns the number of lanes that took it. */
static LANE_FN int group_imu(Group *g, int64_t t, const double *val, int32_t flags,
                      const double *cov, int *outcome, int *est)
{
    const double *gyro = val, *accel = val + 3;
    Mask act;
    int l, any = 0;
    int event_ok = finite3(gyro) && finite3(accel) && max_abs3(gyro) <= PLAUSIBLE_GYRO &&
                   max_abs3(accel) <= PLAUSIBLE_ACCEL && !(flags & FLAG_NO_GYRO) && t != 0 &&
                   group_imu_switches(g->s[0].sw);
    LN {
        int a = event_ok && g->symmetric[l] && imu_lane_ok(g->s + l, t, gyro, accel, flags);
        act.d[l] = mask_of(a);
        any |= a;
        if (!a) lane_out(g, l);
    }
    if (any) lanes_imu(g, &act, t, gyro, accel, outcome, est);
    LN
        if (!act.d[l]) {
            outcome[l] = core_on_imu(g->s + l, t, val, flags, cov, est + l);
            lane_in(g, l);
        }
    return lanes_taken(&act);
}


/* correct_heading on the lanes of use (H = [2 [c x], 0, 0], R = r I with the off-diagonal
 * roff, u the body vertical): S, its cofactor inverse M, the NIS, k = M T^T u,
 * g = P[:, 0:3] (k x h) - (k^T S k / 2) e, P <- P - e g^T - g e^T on the attitude rows and
 * columns, q corrected by (k . z) u. ok: S invertible; nis (NaN when not). */
static LANE_FN void lanes_correct_heading(Group *g, const Lane *z, const Lane *c, const Lane *r,
                                  const Lane *roff, const Lane *u, const Mask *use, Mask *ok,
                                  Lane *nis)
{
    Lane gg[9], dx[3], w0, w1, w2, hs;
    Mask applied;
    const V2 nan2 = ZERO2 + NAN;
    int j, v;
    VN {
        V2 h0 = 2.0 * V_(c[0]), h1 = 2.0 * V_(c[1]), h2 = 2.0 * V_(c[2]);
        V2 p00 = V_(GP(g, 0)), p01 = V_(GP(g, 1)), p02 = V_(GP(g, 2));
        V2 p11 = V_(GP(g, 10)), p12 = V_(GP(g, 11)), p22 = V_(GP(g, 20));
        V2 u0 = V_(u[0]), u1 = V_(u[1]), u2 = V_(u[2]);
        V2 z0 = V_(z[0]), z1 = V_(z[1]), z2 = V_(z[2]), ro = V_(*roff);
        /* T = P_qq H_s^T with H_s = [h x]: row i is h x P[i, 0:3] */
        V2 t00 = h1 * p02 - h2 * p01, t01 = h2 * p00 - h0 * p02, t02 = h0 * p01 - h1 * p00;
        V2 t10 = h1 * p12 - h2 * p11, t11 = h2 * p01 - h0 * p12, t12 = h0 * p11 - h1 * p01;
        V2 t20 = h1 * p22 - h2 * p12, t21 = h2 * p02 - h0 * p22, t22 = h0 * p12 - h1 * p02;
        /* S = H_s T + R, upper triangle */
        V2 a = h1 * t20 - h2 * t10 + V_(*r);
        V2 b = h1 * t21 - h2 * t11 + 0.5 * (ro + ro);
        V2 cc = h1 * t22 - h2 * t12 + 0.5 * (ro + ro);
        V2 d = h2 * t01 - h0 * t21 + V_(*r);
        V2 e = h2 * t02 - h0 * t22 + 0.5 * (ro + ro);
        V2 f = h0 * t12 - h1 * t02 + V_(*r);
        /* inv_sym3: the cofactor inverse */
        V2 c00 = d * f - e * e, c01 = cc * e - b * f, c02 = b * e - cc * d;
        V2 det = a * c00 + b * c01 + cc * c02;
        V2 m0 = c00 / det, m1 = c01 / det, m2 = c02 / det;
        V2 m3 = (a * f - cc * cc) / det, m4 = (b * cc - a * e) / det;
        V2 m5 = (a * d - b * b) / det;
        V2 v0 = m0 * z0 + m1 * z1 + m2 * z2;                             /* M z */
        V2 v1 = m1 * z0 + m3 * z1 + m4 * z2;
        V2 v2 = m2 * z0 + m4 * z1 + m5 * z2;
        V2 n = z0 * v0 + z1 * v1 + z2 * v2;
        V2 a0 = u0 * t00 + u1 * t10 + u2 * t20;                          /* a = T^T u */
        V2 a1 = u0 * t01 + u1 * t11 + u2 * t21;
        V2 a2 = u0 * t02 + u1 * t12 + u2 * t22;
        V2 k0 = m0 * a0 + m1 * a1 + m2 * a2;                             /* k = M a */
        V2 k1 = m1 * a0 + m3 * a1 + m4 * a2;
        V2 k2 = m2 * a0 + m4 * a1 + m5 * a2;
        V2 kz = k0 * z0 + k1 * z1 + k2 * z2;
        M2 good = (det > ZERO2) & vfinite(det);
        V_(hs) = 0.5 * (k0 * (a * k0 + b * k1 + cc * k2) +                /* k^T S k / 2 */
                        k1 * (b * k0 + d * k1 + e * k2) +
                        k2 * (cc * k0 + e * k1 + f * k2));
        V_(w0) = k1 * h2 - k2 * h1; V_(w1) = k2 * h0 - k0 * h2; V_(w2) = k0 * h1 - k1 * h0;
        V_(*ok) = good;
        V_(*nis) = vsel(good, n, nan2);
        V_(applied) = good & V_(*use);
        V_(dx[0]) = kz * u0; V_(dx[1]) = kz * u1; V_(dx[2]) = kz * u2;
    }
    for (j = 3; j < 9; j++)                         /* g = P[:, 0:3] (k x h), bias rows */
        VN V_(gg[j]) = V_(w0) * V_(GP(g, j)) + V_(w1) * V_(GP(g, 9 + j))
                       + V_(w2) * V_(GP(g, 18 + j));
    VN {                                            /* the attitude rows, - hs e */
        V2 p00 = V_(GP(g, 0)), p01 = V_(GP(g, 1)), p02 = V_(GP(g, 2));
        V2 p11 = V_(GP(g, 10)), p12 = V_(GP(g, 11)), p22 = V_(GP(g, 20));
        V2 u0 = V_(u[0]), u1 = V_(u[1]), u2 = V_(u[2]);
        V2 g0 = V_(w0) * p00 + V_(w1) * p01 + V_(w2) * p02 - V_(hs) * u0;
        V2 g1 = V_(w0) * p01 + V_(w1) * p11 + V_(w2) * p12 - V_(hs) * u1;
        V2 g2 = V_(w0) * p02 + V_(w1) * p12 + V_(w2) * p22 - V_(hs) * u2;
        /* P - e g^T - g e^T on the attitude block, symmetric by construction */
        V2 q01 = p01 - (u0 * g1 + g0 * u1);
        V2 q02 = p02 - (u0 * g2 + g0 * u2);
        V2 q12 = p12 - (u1 * g2 + g1 * u2);
        M2 ap = V_(applied);
        V_(GP(g, 0)) = vsel(ap, p00 - 2.0 * u0 * g0, p00);
        V_(GP(g, 10)) = vsel(ap, p11 - 2.0 * u1 * g1, p11);
        V_(GP(g, 20)) = vsel(ap, p22 - 2.0 * u2 * g2, p22);
        V_(GP(g, 1)) = V_(GP(g, 9)) = vsel(ap, q01, p01);
        V_(GP(g, 2)) = V_(GP(g, 18)) = vsel(ap, q02, p02);
        V_(GP(g, 11)) = V_(GP(g, 19)) = vsel(ap, q12, p12);
    }
    for (j = 3; j < 9; j++)                         /* attitude rows x bias columns */
        VN {
            V2 x0 = V_(GP(g, j)), x1 = V_(GP(g, 9 + j)), x2 = V_(GP(g, 18 + j));
            M2 ap = V_(applied);
            V2 y0 = vsel(ap, x0 - V_(u[0]) * V_(gg[j]), x0);
            V2 y1 = vsel(ap, x1 - V_(u[1]) * V_(gg[j]), x1);
            V2 y2 = vsel(ap, x2 - V_(u[2]) * V_(gg[j]), x2);
            V_(GP(g, j)) = y0; V_(GP(g, 9 * j)) = y0;
            V_(GP(g, 9 + j)) = y1; V_(GP(g, 9 * j + 1)) = y1;
            V_(GP(g, 18 + j)) = y2; V_(GP(g, 9 * j + 2)) = y2;
        }
    lanes_apply_error(g, dx, &applied, 0);
}

/* The lanes' part of core_on_mag's common branch (act): the count, the disturbance gate
 * (mag_disturbance, per set), the innovation z = y - C(q) m, correct_heading, the core's
 * counters and the finite-state check; outcome[l] as core_on_mag returns it. y is the
 * calibrated sample. */
static LANE_FN void lanes_mag(Group *g, const Mask *act, const double *y, int *outcome)
{
    Lane z[3], c[3], u[3], r, roff, nis;
    Mask use, ok, fin;
    int l, k;
    LN {
        Set *s = g->s + l;
        double e1 = GX(g, 0).d[l], e2 = GX(g, 1).d[l], e3 = GX(g, 2).d[l];
        double eta = GX(g, 3).d[l], uz = s->co[CO_UP + 2], r3[3], scale, m0, m1, m2;
        double e11, e22, e33, e12, e13, e23, n1, n2, n3;
        const double *mw = s->f + SF_MAG_REF;
        use.d[l] = 0;
        for (k = 0; k < 3; k++) { z[k].d[l] = 0.0; c[k].d[l] = 0.0; u[k].d[l] = 0.0; }
        r.d[l] = 1.0;
        roff.d[l] = 0.0;
        if (!act->d[l]) continue;
        I_(s, MAG_COUNT) += 1;
        r3[0] = 2.0 * (e1 * e3 - eta * e2) * uz;              /* vertical_in_body */
        r3[1] = 2.0 * (e2 * e3 + eta * e1) * uz;
        r3[2] = (1.0 - 2.0 * (e1 * e1 + e2 * e2)) * uz;
        if (CO_(s, MAG_GATING) != 0.0) {
            /* the heading noise of a rejected sample (mag_disturbance) adds to P_qq: the set's
             * own P_qq is the lane's around the call */
            int noise = PA_(s, MAG_REJECTED_HEADING_NOISE) > 0.0, i, j;
            if (noise)
                for (i = 0; i < 3; i++)
                    for (j = 0; j < 3; j++) s->f[SF_P + 9 * i + j] = GP(g, 9 * i + j).d[l];
            scale = mag_disturbance(s, y, r3);
            if (noise)
                for (i = 0; i < 3; i++)
                    for (j = 0; j < 3; j++) GP(g, 9 * i + j).d[l] = s->f[SF_P + 9 * i + j];
        } else {
            scale = 1.0;
        }
        m0 = mw[0]; m1 = mw[1]; m2 = mw[2];
        e11 = e1 * e1; e22 = e2 * e2; e33 = e3 * e3;
        e12 = e1 * e2; e13 = e1 * e3; e23 = e2 * e3;
        n1 = eta * e1; n2 = eta * e2; n3 = eta * e3;
        /* c = C(q) m */
        c[0].d[l] = (1.0 - 2.0 * (e22 + e33)) * m0 + 2.0 * (e12 + n3) * m1
                    + 2.0 * (e13 - n2) * m2;
        c[1].d[l] = 2.0 * (e12 - n3) * m0 + (1.0 - 2.0 * (e33 + e11)) * m1
                    + 2.0 * (e23 + n1) * m2;
        c[2].d[l] = 2.0 * (e13 + n2) * m0 + 2.0 * (e23 - n1) * m1
                    + (1.0 - 2.0 * (e11 + e22)) * m2;
        for (k = 0; k < 3; k++) {
            z[k].d[l] = y[k] - c[k].d[l];
            u[k].d[l] = r3[k];
        }
        r.d[l] = CO_(s, R_MAG);
        if (scale != 1.0) {                         /* rejection budget spent: reduced gain */
            r.d[l] *= scale;
            roff.d[l] *= scale;
        }
        use.d[l] = mask_of(scale != 0.0);
    }
    lanes_correct_heading(g, z, c, &r, &roff, u, &use, &ok, &nis);
    lanes_finite(g, &fin);
    LN {
        Set *s = g->s + l;
        int reason = !use.d[l] ? RS_MAG_DISTURBED
                     : (ok.d[l] ? RS_OK : RS_MAG_SINGULAR_INNOVATION_COVARIANCE), last = -1;
        if (!act->d[l]) continue;
        I_(s, LAST_MAG_REASON) = reason;
        F_(s, LAST_NIS_MAG) = use.d[l] ? nis.d[l] : NAN;
        if (reason != RS_OK) count(s, reason, &last);
        if (!fin.d[l]) {
            lane_restart(g, l, &last);
            outcome[l] = last;
            continue;
        }
        outcome[l] = last >= 0 ? last : reason;
    }
}

/* One magnetometer event through the group: the lanes that take the common branch
 * together, the others by core_on_mag on their own state. Returns the number of lanes that
 * took it. */
static LANE_FN int group_mag(Group *g, int64_t t, const double *m, int32_t flags, const double *cov,
                      int *outcome)
{
    Mask act;
    double m_cal[3];
    const double *y = m;
    int l, any = 0;
    int event_ok = finite3(m) && max_abs3(m) <= PLAUSIBLE_MAG && t != 0;
    if (event_ok && mag_calibration_on(g->s[0].ru)) {
        mag_calibrate(g->s[0].ru, m, NULL, m_cal, NULL);
        y = m_cal;
    }
    event_ok = event_ok && finite3(y);
    LN {
        int a = event_ok && g->symmetric[l] && mag_lane_ok(g->s + l, t);
        act.d[l] = mask_of(a);
        any |= a;
        if (!a) lane_out(g, l);
    }
    if (any) lanes_mag(g, &act, y, outcome);
    LN
        if (!act.d[l]) {
            outcome[l] = core_on_mag(g->s + l, t, m, flags, cov);
            lane_in(g, l);
        }
    return lanes_taken(&act);
}

/* One group (the sets k0 .. k0 + LANES - 1 of the batch, bound in g) through every event, as
 * run_blocks runs a set (outcomes into reasons, estimates into record). Returns the number of
 * set-events the lane path took. */
static LANE_FN int64_t run_group(Group *g, Py_ssize_t k0, Py_ssize_t m, const int8_t *kinds,
                              const int64_t *stamps, const double *values,
                              const int32_t *flags, const double *covs, Py_ssize_t n,
                              int16_t *reasons, const int64_t *rindex, double *record,
                              int record_mode, Py_ssize_t rec_size)
{
    Py_ssize_t e;
    int64_t taken = 0;
    int l, outcome[LANES], est[LANES];
    for (l = 0; l < LANES; l++) lane_in(g, l);
    for (e = 0; e < n; e++) {
        const double *cov = covs ? covs + 9 * e : NULL;
        if (kinds[e] == EV_IMU) {
            taken += group_imu(g, stamps[e], values + 6 * e, flags[e], cov, outcome, est);
            if (rindex != NULL && rindex[e] >= 0)
                for (l = 0; l < LANES; l++) {
                    if (est[l]) lane_out(g, l);
                    record_row(g->s + l, record + (rindex[e] * m + k0 + l) * rec_size, est[l],
                               record_mode, rec_size);
                }
        } else {
            taken += group_mag(g, stamps[e], values + 6 * e, flags[e], cov, outcome);
        }
        if (reasons != NULL)
            for (l = 0; l < LANES; l++) reasons[e * m + k0 + l] = (int16_t)outcome[l];
    }
    for (l = 0; l < LANES; l++) lane_out(g, l);
    return taken;
}

#undef NV
#undef LANE_CAT
#undef LANE_NAME
#undef LN
#undef VN
#undef V_
#undef GX
#undef GP
#undef V2
#undef M2
#undef Lane
#undef Mask
#undef Group
#undef ZERO2
#undef vsel
#undef vsqrt
#undef vfinite
#undef lane_in
#undef lane_out
#undef lanes_zero_rate
#undef lanes_rate_noise
#undef sign_flip_mask
#undef lane_restart
#undef lanes_finite
#undef lanes_transition
#undef lanes_propagate
#undef lanes_exact_step
#undef lanes_apply_error
#undef lanes_correct
#undef lanes_imu
#undef group_imu
#undef lanes_correct_heading
#undef lanes_mag
#undef group_mag
#undef run_group
