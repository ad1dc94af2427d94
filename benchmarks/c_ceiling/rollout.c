/* A hand-written C kernel of the benchmark's closed loop: the performance ceiling that the JAX
 * forward rollout of `auvjax bench` is compared against (benchmarks/c_ceiling.py builds and
 * loads it; docs/performance.md#a-hand-written-c-ceiling).
 *
 * The same closed loop as auvjax.rollouts.rollout on the ideal system of the paper's scenario
 * (docs/model.md): the vehicle (Fossen's model: J(eta) nu, M^-1 (tau - C(nu) nu - D(nu) nu -
 * g(eta))), the passive law tau = g(eta) - J(eta)^T u with u = u_r + K_d tanh(Lambda eb) +
 * K_v tanh(Delta eps), the filter eps = zf + K eb, zf' = -alpha K eps, spherical regions, and
 * classical RK4. Per step it does what the rollout does with store=False: the force tau at the
 * step's start, the Lyapunov function V there, the running max of |tau| and of V(k+1) - V(k),
 * and the divergence check (a non-finite state or |theta| >= pitch limit freezes the member at
 * its last good state and records the step).
 *
 * Layout: structure of arrays, component-major, x[c * n + i] for component c (18: eta, nu, zf)
 * of member i. Members are split into tiles of TILE; OpenMP threads share the tiles, and each
 * tile runs every step with the member loop innermost (#pragma omp simd), so the compiler
 * vectorises across members and calls glibc's libmvec for sin, cos, tanh, expm1 and log1p.
 *
 * Build (float32 or float64 through the macro REAL):
 *   cc -O3 -march=native -ffast-math -fopenmp -fPIC -shared -DREAL=float -DNSPH=2 rollout.c \
 *      -o k.so -lm
 * -ffast-math lets the compiler reassociate sums and contract multiply-adds, so results differ
 * from the JAX rollout by round-off (the driver states the bound it checks).
 */
#include <float.h>
#include <math.h>
#include <omp.h>
#include <stdint.h>

#ifndef REAL
#define REAL double
#endif
#ifndef TILE
#define TILE 64
#endif
/* The number of spheres of the region set: fixed at compile time (the driver passes the
 * system's), so that every inner loop unrolls and the member loop vectorises. */
#ifndef NSPH
#define NSPH 2
#endif
#define UNROLL _Pragma("GCC unroll 64")
#define INLINE __attribute__((always_inline))

#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)
#define REAL_KIND_float 1
#define REAL_KIND_double 2
/* sin and cos through declarations of their own, bound to glibc's symbols and declared SIMD
 * (libmvec has the vector versions): GCC otherwise merges sin(x) and cos(x) of one argument into
 * one sincos (a complex cexpi) before vectorising, and cannot vectorise that. */
#pragma omp declare simd notinbranch
extern float ceiling_sinf(float) __asm__("sinf") __attribute__((const, nothrow));
#pragma omp declare simd notinbranch
extern float ceiling_cosf(float) __asm__("cosf") __attribute__((const, nothrow));
#pragma omp declare simd notinbranch
extern double ceiling_sin(double) __asm__("sin") __attribute__((const, nothrow));
#pragma omp declare simd notinbranch
extern double ceiling_cos(double) __asm__("cos") __attribute__((const, nothrow));

#if CAT(REAL_KIND_, REAL) == 1
#define SIN ceiling_sinf
#define COS ceiling_cosf
#define TANH tanhf
#define EXPM1 expm1f
#define LOG1P log1pf
#define FABS fabsf
#define FMIN fminf
#define FMAX fmaxf
#define REAL_MAX FLT_MAX
typedef uint32_t BITS;
#define EXP_MASK ((BITS)0x7f800000u)
#elif CAT(REAL_KIND_, REAL) == 2
#define SIN ceiling_sin
#define COS ceiling_cos
#define TANH tanh
#define EXPM1 expm1
#define LOG1P log1p
#define FABS fabs
#define FMIN fmin
#define FMAX fmax
#define REAL_MAX DBL_MAX
typedef uint64_t BITS;
#define EXP_MASK ((BITS)0x7ff0000000000000ull)
#else
#error "REAL must be float or double"
#endif

#define NX 18
#define MAX_SPHERES 4
#if NSPH < 0 || NSPH > MAX_SPHERES
#error "NSPH must be 0 to MAX_SPHERES"
#endif

/* Layout of the parameter vector (double) the driver passes; the driver builds it in this
 * order (benchmarks/c_ceiling.py, params_of). */
enum {
    P_MINV = 0,         /* (36) M^-1, row-major */
    P_M = 36,           /* (36) M = M_RB + M_A, row-major */
    P_DLIN = 72,        /* (6) linear drag */
    P_DQUAD = 78,       /* (6) quadratic drag */
    P_W = 84,           /* weight m g, N */
    P_B = 85,           /* buoyancy rho g V, N */
    P_RG = 86,          /* (3) centre of gravity, body frame, m */
    P_RB = 89,          /* (3) centre of buoyancy, body frame, m */
    P_KD = 92,          /* (6) K_d */
    P_KV = 98,          /* (6) K_v */
    P_LAM = 104,        /* (6) Lambda */
    P_DELTA = 110,      /* (6) Delta */
    P_KF = 116,         /* (6) the filter's K */
    P_ALPHA = 122,      /* alpha */
    P_ETAD = 123,       /* (6) target pose */
    P_NSPH = 129,       /* number of spheres (must equal NSPH) */
    P_SPH = 130,        /* MAX_SPHERES x (cx, cy, cz, radius, k, sign): sign +1 attract, -1 repel */
    P_PITCH = 154,      /* pitch limit of the divergence check, rad */
    P_LEN = 155
};

typedef struct {
    REAL minv[36], m[36], dlin[6], dquad[6];
    REAL wb, gx, gy, gz, bx, by, bz; /* W - B and the moments' coefficients of g(eta) */
    REAL kd[6], kv[6], lam[6], delta[6], kf[6], alpha, etad[6];
    REAL kd_lam[6], kv_kfd[6]; /* K_d / Lambda, K_v / (K Delta): V's ln cosh weights */
    REAL sc[MAX_SPHERES][3], sr2[MAX_SPHERES], sk[MAX_SPHERES], ssign[MAX_SPHERES];
    REAL pitch;
} Par;

static void load_par(const double *q, Par *p) {
    UNROLL for (int i = 0; i < 36; i++) {
        p->minv[i] = (REAL)q[P_MINV + i];
        p->m[i] = (REAL)q[P_M + i];
    }
    UNROLL for (int i = 0; i < 6; i++) {
        p->dlin[i] = (REAL)q[P_DLIN + i];
        p->dquad[i] = (REAL)q[P_DQUAD + i];
        p->kd[i] = (REAL)q[P_KD + i];
        p->kv[i] = (REAL)q[P_KV + i];
        p->lam[i] = (REAL)q[P_LAM + i];
        p->delta[i] = (REAL)q[P_DELTA + i];
        p->kf[i] = (REAL)q[P_KF + i];
        p->etad[i] = (REAL)q[P_ETAD + i];
        p->kd_lam[i] = p->kd[i] / p->lam[i];
        p->kv_kfd[i] = p->kv[i] / (p->kf[i] * p->delta[i]);
    }
    REAL w = (REAL)q[P_W], b = (REAL)q[P_B];
    REAL xg = (REAL)q[P_RG], yg = (REAL)q[P_RG + 1], zg = (REAL)q[P_RG + 2];
    REAL xb = (REAL)q[P_RB], yb = (REAL)q[P_RB + 1], zb = (REAL)q[P_RB + 2];
    p->wb = w - b;
    p->gx = xg * w - xb * b;
    p->gy = yg * w - yb * b;
    p->gz = zg * w - zb * b;
    p->alpha = (REAL)q[P_ALPHA];
    UNROLL for (int s = 0; s < MAX_SPHERES; s++) {
        const double *o = q + P_SPH + 6 * s;
        UNROLL for (int j = 0; j < 3; j++) p->sc[s][j] = (REAL)o[j];
        p->sr2[s] = (REAL)o[3] * (REAL)o[3];
        p->sk[s] = (REAL)o[4];
        p->ssign[s] = (REAL)o[5];
    }
    p->pitch = (REAL)q[P_PITCH];
}

/* ln cosh x as auvjax.lyapunov.log_cosh: log1p(e^2 / (2 (e + 1))), e = expm1(|x|), below 20. */
static inline INLINE REAL log_cosh(REAL x) {
    REAL a = FABS(x);
    REAL e = EXPM1(FMIN(a, (REAL)20));
    REAL small = LOG1P(e * e / ((REAL)2 * (e + (REAL)1)));
    return a < (REAL)20 ? small : a - (REAL)0.69314718055994530942;
}

/* The spheres at the position eta[0:3]: their force sum k max(0, f) df/dp into f (3, NED, N);
 * returns their potential sum k/2 max(0, f)^2, J. */
static inline INLINE REAL regions(const Par *restrict p, const REAL *eta, REAL *f) {
    REAL pot = 0;
    f[0] = f[1] = f[2] = 0;
    UNROLL for (int s = 0; s < NSPH; s++) {
        REAL dx = eta[0] - p->sc[s][0], dy = eta[1] - p->sc[s][1], dz = eta[2] - p->sc[s][2];
        REAL fs = p->ssign[s] * (dx * dx + dy * dy + dz * dz - p->sr2[s]);
        REAL a = FMAX(fs, (REAL)0);
        REAL c = p->sk[s] * a * (REAL)2 * p->ssign[s];
        f[0] += c * dx;
        f[1] += c * dy;
        f[2] += c * dz;
        pot += (REAL)0.5 * p->sk[s] * a * a;
    }
    return pot;
}

/* The closed loop's x' into dx (18) and the control force into tau (6) at x = (eta, nu, zf). */
static inline INLINE void rhs(const Par *restrict p, const REAL *x, REAL *dx, REAL *tau) {
    const REAL *eta = x, *nu = x + 6, *zf = x + 12;
    REAL sf = SIN(eta[3]), cf = COS(eta[3]);
    REAL st = SIN(eta[4]), ct = COS(eta[4]);
    REAL sp = SIN(eta[5]), cp = COS(eta[5]);
    REAL ict = (REAL)1 / ct, tt = st * ict;
    REAL r[3][3] = {
        {cp * ct, -sp * cf + cp * st * sf, sp * sf + cp * cf * st},
        {sp * ct, cp * cf + sf * st * sp, -cp * sf + st * sp * cf},
        {-st, ct * sf, ct * cf},
    };
    REAL t[3][3] = {
        {1, sf * tt, cf * tt},
        {0, cf, -sf},
        {0, sf * ict, cf * ict},
    };

    /* u = u_r + K_d tanh(Lambda eb) + K_v tanh(Delta eps); eps = zf + K eb; zf' = -alpha K eps */
    REAL u[6];
    (void)regions(p, eta, u);
    u[3] = u[4] = u[5] = 0;
    UNROLL for (int i = 0; i < 6; i++) {
        REAL eb = eta[i] - p->etad[i];
        REAL eps = zf[i] + p->kf[i] * eb;
        dx[12 + i] = -p->alpha * p->kf[i] * eps;
        u[i] += p->kd[i] * TANH(p->lam[i] * eb) + p->kv[i] * TANH(p->delta[i] * eps);
    }

    REAL g[6] = {
        p->wb * st,
        -p->wb * ct * sf,
        -p->wb * ct * cf,
        -p->gy * ct * cf + p->gz * ct * sf,
        p->gz * st + p->gx * ct * cf,
        -p->gx * ct * sf - p->gy * st,
    };
    /* the passive law: tau = g - J^T u = g - [R^T u1; T^T u2] */
    UNROLL for (int j = 0; j < 3; j++) {
        tau[j] = g[j] - (r[0][j] * u[0] + r[1][j] * u[1] + r[2][j] * u[2]);
        tau[3 + j] = g[3 + j] - (t[0][j] * u[3] + t[1][j] * u[4] + t[2][j] * u[5]);
    }

    /* C(nu) nu from the total inertia M (C is linear in it: C_RB nu + C_A nu):
     * h = M nu, a = h[0:3], b = h[3:6]; [-(a x w); -(a x v) - (b x w)], v = nu[0:3], w = nu[3:6] */
    REAL h[6];
    UNROLL for (int i = 0; i < 6; i++) {
        REAL acc = 0;
        UNROLL for (int j = 0; j < 6; j++) acc += p->m[6 * i + j] * nu[j];
        h[i] = acc;
    }
    const REAL *v = nu, *w = nu + 3, *a = h, *b = h + 3;
    REAL cn[6] = {
        -(a[1] * w[2] - a[2] * w[1]),
        -(a[2] * w[0] - a[0] * w[2]),
        -(a[0] * w[1] - a[1] * w[0]),
        -(a[1] * v[2] - a[2] * v[1]) - (b[1] * w[2] - b[2] * w[1]),
        -(a[2] * v[0] - a[0] * v[2]) - (b[2] * w[0] - b[0] * w[2]),
        -(a[0] * v[1] - a[1] * v[0]) - (b[0] * w[1] - b[1] * w[0]),
    };
    /* nu' = M^-1 (tau - C(nu) nu - D(nu) nu - g) */
    REAL net[6];
    UNROLL for (int i = 0; i < 6; i++) {
        REAL drag = (p->dlin[i] + p->dquad[i] * FABS(nu[i])) * nu[i];
        net[i] = tau[i] - cn[i] - drag - g[i];
    }
    UNROLL for (int i = 0; i < 6; i++) {
        REAL acc = 0;
        UNROLL for (int j = 0; j < 6; j++) acc += p->minv[6 * i + j] * net[j];
        dx[6 + i] = acc;
    }
    /* eta' = [R nu1; T nu2] */
    UNROLL for (int i = 0; i < 3; i++) {
        dx[i] = r[i][0] * v[0] + r[i][1] * v[1] + r[i][2] * v[2];
        dx[3 + i] = t[i][0] * w[0] + t[i][1] * w[1] + t[i][2] * w[2];
    }
}

/* The Lyapunov function V (paper eq. 16) at x (18), J. */
static inline INLINE REAL lyapunov(const Par *restrict p, const REAL *x) {
    const REAL *eta = x, *nu = x + 6, *zf = x + 12;
    REAL kin = 0;
    UNROLL for (int i = 0; i < 6; i++) {
        REAL acc = 0;
        UNROLL for (int j = 0; j < 6; j++) acc += p->m[6 * i + j] * nu[j];
        kin += nu[i] * acc;
    }
    REAL pos = 0, filt = 0;
    UNROLL for (int i = 0; i < 6; i++) {
        REAL eb = eta[i] - p->etad[i];
        REAL eps = zf[i] + p->kf[i] * eb;
        pos += p->kd_lam[i] * log_cosh(p->lam[i] * eb);
        filt += p->kv_kfd[i] * log_cosh(p->delta[i] * eps);
    }
    REAL f[3];
    return (REAL)0.5 * kin + pos + filt + regions(p, eta, f);
}

/* 1 where v is not finite (exponent bits all set); read by bits, since -ffast-math assumes
 * finite values and folds isfinite() to true. */
static inline INLINE int not_finite(REAL v) {
    union {
        REAL r;
        BITS u;
    } b = {v};
    return (b.u & EXP_MASK) == EXP_MASK;
}

/* The monitors' arrays of a rollout (component-major, (k, n)): the peak |tau| (6, n), V at the
 * last sample (n), the largest increase of V (n). */
#define MONITORS REAL *restrict peak, REAL *restrict v, REAL *restrict vinc

/* Member i's sample at x: the derivative there (the first RK4 stage) into dx and the force
 * into tq; V folded into the monitors (the increase V - V_prev unless first), |tau| into the
 * peak. */
static inline INLINE void sample(const Par *restrict p, int n, int i, const REAL *x, int first,
                                 REAL *dx, REAL *tq, MONITORS) {
    rhs(p, x, dx, tq);
    REAL vk = lyapunov(p, x);
    if (!first) vinc[i] = FMAX(vinc[i], vk - v[i]);
    v[i] = vk;
    UNROLL for (int c = 0; c < 6; c++) peak[c * n + i] = FMAX(peak[c * n + i], FABS(tq[c]));
}

/* One RK4 step k of dt of member i, as a step of auvjax.rollouts.rollout: the sample at the
 * step's start, the four stages, the divergence check. The body of the member loop is a
 * function of its own, with its arrays local to it: GCC turns an array declared in an
 * `omp simd` loop's body (when its address is taken) into an array per lane, and then cannot
 * vectorise the loop; inlined into the loop, these arrays become registers. */
static inline INLINE void step_member(const Par *restrict p, int n, int i, int k, REAL dt,
                                      REAL *restrict x, int *restrict div_step, MONITORS) {
    const REAL half = (REAL)0.5 * dt, dt6 = dt / (REAL)6;
    REAL x0[NX], xs[NX], kk[NX], sum[NX], tq[6];
    UNROLL for (int c = 0; c < NX; c++) x0[c] = x[c * n + i];
    sample(p, n, i, x0, k == 0, kk, tq, peak, v, vinc);
    /* the sum in the textbook's order: k1 + 2 k2 + 2 k3 + k4 */
    UNROLL for (int c = 0; c < NX; c++) {
        sum[c] = kk[c];
        xs[c] = x0[c] + half * kk[c];
    }
    rhs(p, xs, kk, tq);
    UNROLL for (int c = 0; c < NX; c++) {
        sum[c] += (REAL)2 * kk[c];
        xs[c] = x0[c] + half * kk[c];
    }
    rhs(p, xs, kk, tq);
    UNROLL for (int c = 0; c < NX; c++) {
        sum[c] += (REAL)2 * kk[c];
        xs[c] = x0[c] + dt * kk[c];
    }
    rhs(p, xs, kk, tq);
    int bad = 0;
    UNROLL for (int c = 0; c < NX; c++) {
        xs[c] = x0[c] + dt6 * (sum[c] + kk[c]);
        bad |= not_finite(xs[c]);
    }
    bad |= FABS(xs[4]) >= p->pitch;
    const int before = div_step[i];
    const int keep = bad | (before >= 0);
    div_step[i] = bad && before < 0 ? k + 1 : before;
    UNROLL for (int c = 0; c < NX; c++) x[c * n + i] = keep ? x0[c] : xs[c];
}

/* Member i's final sample: the monitors, and the force at the final state into tau. */
static inline INLINE void final_member(const Par *restrict p, int n, int i,
                                       const REAL *restrict x, REAL *restrict tau, MONITORS) {
    REAL x0[NX], kk[NX], tq[6];
    UNROLL for (int c = 0; c < NX; c++) x0[c] = x[c * n + i];
    sample(p, n, i, x0, 0, kk, tq, peak, v, vinc);
    UNROLL for (int c = 0; c < 6; c++) tau[c * n + i] = tq[c];
}

/* Roll out n members for n_steps RK4 steps of dt from x (18, n), component-major, in place.
 * Outputs (component-major): tau (6, n) the force at the final state; peak (6, n) max |tau| over
 * the steps' starts and the final state; v (n) V at the final state; vinc (n) the largest
 * V(k+1) - V(k); div_step (n) the first step whose result was bad, -1 if none (a bad member is
 * frozen at its last good state). q: the parameters (P_LEN doubles). threads: OpenMP threads
 * (<= 0: the runtime's default). Returns 0, or -1 on bad arguments. */
int auv_ceiling_rollout(int n, int n_steps, double dt, const double *q, REAL *restrict x,
                        REAL *restrict tau, REAL *restrict peak, REAL *restrict v,
                        REAL *restrict vinc, int *restrict div_step, int threads) {
    if (n < 1 || n_steps < 1 || (int)q[P_NSPH] != NSPH) return -1;
    Par par;
    load_par(q, &par);
    const Par *restrict p = &par;
    const REAL h = (REAL)dt;
    const int n_tiles = (n + TILE - 1) / TILE;
    if (threads <= 0) threads = omp_get_max_threads();

#pragma omp parallel for schedule(static) num_threads(threads)
    for (int tile = 0; tile < n_tiles; tile++) {
        const int lo = tile * TILE, hi = lo + TILE < n ? lo + TILE : n;
        for (int i = lo; i < hi; i++) {
            v[i] = 0;
            vinc[i] = -REAL_MAX; /* not -inf: -ffast-math assumes finite values */
            div_step[i] = -1;
            for (int c = 0; c < 6; c++) peak[c * n + i] = 0;
        }
        for (int k = 0; k < n_steps; k++) {
#pragma omp simd
            for (int i = lo; i < hi; i++) step_member(p, n, i, k, h, x, div_step, peak, v, vinc);
        }
#pragma omp simd
        for (int i = lo; i < hi; i++) final_member(p, n, i, x, tau, peak, v, vinc);
    }
    return 0;
}
