/* Polar local search: the start set of the force-closure cutting-plane loop (server/grasp/polar.py).
 *
 * For wrenches W (k x 6, row-major) whose convex hull holds the origin, the polar set P* = {y : W y <= 1} is a
 * polytope whose vertices are the hull's facets: a facet a . x <= b is the vertex y = a / b, so the facet nearest
 * the origin (epsilon = b) is the vertex of largest norm. From a start direction c, this walks from y = 0 to a
 * vertex (phase 1: along c, projected off the rows already tight) and then pivots (phase 2, the simplex method on
 * max c . y with c = y / |y| renewed at every vertex: |y| grows at every step that moves) to a vertex that is the
 * optimum of its own direction, a local maximum of |y|. The rows tight there are a facet of conv(W) locally
 * nearest the origin. This is a heuristic start only: the loop in closure.py certifies every answer with qhull.
 *
 * Plain C99, no Python headers: built by `make` into _polar.so and called through ctypes.
 */
#include <math.h>
#include <string.h>

#define D 6

/* inv = a^-1 for a 6x6 row-major matrix, Gauss-Jordan with partial pivoting; 0 when a pivot is <= tiny. */
static int invert6(const double *a, double *inv, double tiny) {
    double m[D][2 * D];
    for (int i = 0; i < D; i++) {
        for (int j = 0; j < D; j++) {
            m[i][j] = a[i * D + j];
            m[i][D + j] = (i == j) ? 1.0 : 0.0;
        }
    }
    for (int col = 0; col < D; col++) {
        int p = col;
        for (int r = col + 1; r < D; r++)
            if (fabs(m[r][col]) > fabs(m[p][col])) p = r;
        if (!(fabs(m[p][col]) > tiny)) return 0;
        if (p != col) {
            for (int j = 0; j < 2 * D; j++) {
                double t = m[p][j];
                m[p][j] = m[col][j];
                m[col][j] = t;
            }
        }
        double s = 1.0 / m[col][col];
        for (int j = 0; j < 2 * D; j++) m[col][j] *= s;
        for (int r = 0; r < D; r++) {
            if (r == col || m[r][col] == 0.0) continue;
            double f = m[r][col];
            for (int j = 0; j < 2 * D; j++) m[r][j] -= f * m[col][j];
        }
    }
    for (int i = 0; i < D; i++)
        for (int j = 0; j < D; j++) inv[i * D + j] = m[i][D + j];
    return 1;
}

static double dot6(const double *a, const double *b) {
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3] + a[4] * b[4] + a[5] * b[5];
}

/* The blocking row of a move from y along dir: argmin over rows not in `in_basis` with W_r . dir > tol of
 * max(1 - W_r . y, 0) / (W_r . dir) (ties: the lowest row). -1 when nothing blocks (P* unbounded along dir). */
static int ratio_test(const double *W, int k, const double *y, const double *dir, const unsigned char *in_basis,
                      double tol, double *step) {
    int best = -1;
    double best_t = INFINITY;
    for (int r = 0; r < k; r++) {
        if (in_basis[r]) continue;
        const double *w = W + r * D;
        double wd = dot6(w, dir);
        if (wd <= tol) continue;
        double slack = 1.0 - dot6(w, y);
        double t = (slack > 0.0 ? slack : 0.0) / wd;
        if (t < best_t) {
            best_t = t;
            best = r;
        }
    }
    *step = best_t;
    return best;
}

/* v minus its components along the nb orthonormal rows of q (Gram-Schmidt, twice for round-off). */
static void project_off(double q[D][D], int nb, double *v) {
    for (int pass = 0; pass < 2; pass++) {
        for (int b = 0; b < nb; b++) {
            double s = dot6(q[b], v);
            for (int i = 0; i < D; i++) v[i] -= s * q[b][i];
        }
    }
}

/* Move y along the unit direction dir to the first row it meets (returned); -1 when none blocks: dir is then an
 * unbounded direction of P*, copied to ray. */
static int advance(const double *W, int k, double *y, const double *dir, const unsigned char *in_basis, double tol,
                   double *ray) {
    double step;
    int r = ratio_test(W, k, y, dir, in_basis, tol, &step);
    if (r < 0) {
        for (int i = 0; i < D; i++) ray[i] = dir[i];
        return -1;
    }
    for (int i = 0; i < D; i++) y[i] += step * dir[i];
    return r;
}

/* One local search from direction c (unit). Returns 1 at a vertex (y, basis[6] filled), 0 when P* is unbounded
 * along a unit direction (written to ray), -1 when it could not go on (a singular basis). */
static int local_search(const double *W, int k, double scale, const double *c0, int max_pivots, double tol,
                        double *y, int *basis, double *ray, unsigned char *in_basis) {
    double q[D][D]; /* orthonormal basis of the tight rows (phase 1) */
    double dir[D], c[D];
    int nb = 0;
    memset(in_basis, 0, (size_t)k);
    for (int i = 0; i < D; i++) y[i] = 0.0;
    /* phase 1: from the origin to a vertex, moving along c projected off the tight rows */
    while (nb < D) {
        for (int i = 0; i < D; i++) dir[i] = c0[i];
        project_off(q, nb, dir);
        double n = sqrt(dot6(dir, dir));
        if (n < 1e-9) { /* c lies in the tight rows' span: any direction off them will do */
            for (int axis = 0; axis < D && n < 0.1; axis++) {
                for (int i = 0; i < D; i++) dir[i] = (i == axis) ? 1.0 : 0.0;
                project_off(q, nb, dir);
                n = sqrt(dot6(dir, dir));
            }
            if (n < 0.1) return -1;
        }
        for (int i = 0; i < D; i++) dir[i] /= n;
        int r = advance(W, k, y, dir, in_basis, tol, ray);
        if (r < 0) return 0;
        basis[nb] = r;
        in_basis[r] = 1;
        /* the new row, orthonormalised against the others (it is off their span: it blocked a move along it) */
        for (int i = 0; i < D; i++) q[nb][i] = W[r * D + i];
        project_off(q, nb, q[nb]);
        double qn = sqrt(dot6(q[nb], q[nb]));
        if (!(qn > 1e-12)) return -1;
        for (int i = 0; i < D; i++) q[nb][i] /= qn;
        nb++;
    }
    /* phase 2: simplex pivots on max c . y, c = y / |y| */
    double a[D * D], inv[D * D];
    for (int pivot = 0; pivot <= max_pivots; pivot++) {
        for (int b = 0; b < D; b++) memcpy(a + b * D, W + basis[b] * D, D * sizeof(double));
        if (!invert6(a, inv, 1e-12 * scale)) return -1;
        double n = sqrt(dot6(y, y));
        if (!(n > 0.0)) return -1;
        for (int i = 0; i < D; i++) c[i] = y[i] / n;
        /* c = A^T lam: lam = A^-T c; y is the optimum of c when lam >= 0 */
        int leave = -1;
        double most = -1e-12;
        for (int j = 0; j < D; j++) {
            double s = 0.0;
            for (int i = 0; i < D; i++) s += inv[i * D + j] * c[i];
            if (s < most) {
                most = s;
                leave = j;
            }
        }
        if (leave < 0 || pivot == max_pivots) return 1;
        /* move off row `leave`, keeping the others tight: A dir = -e_leave */
        for (int i = 0; i < D; i++) dir[i] = -inv[i * D + leave];
        double dn = sqrt(dot6(dir, dir));
        for (int i = 0; i < D; i++) dir[i] /= dn;
        int r = advance(W, k, y, dir, in_basis, tol, ray);
        if (r < 0) return 0;
        in_basis[basis[leave]] = 0;
        basis[leave] = r;
        in_basis[r] = 1;
    }
    return 1;
}

/* For each of the m start directions (m x 6, unit rows): a local search; marks in mask[k] the rows tight at its
 * end vertex (1 - W_r . y <= tight_tol) and the row least along that vertex (the far side of the hull). Returns
 * the number of searches that ended at a vertex, or -1 with a unit direction in ray when one found P* unbounded
 * along it (no row has a component above tol along it: the origin is not strictly inside conv(W); the caller
 * checks it). scratch: k bytes. */
int ufg_polar_start(const double *W, int k, const double *dirs, int m, int max_pivots, double tol,
                    double tight_tol, unsigned char *mask, double *ray, unsigned char *scratch) {
    double y[D];
    int basis[D];
    int found = 0;
    double scale = 0.0; /* the largest |W_ij|: a basis pivot below 1e-12 of it counts as singular */
    for (int r = 0; r < k * D; r++) scale = fmax(scale, fabs(W[r]));
    memset(mask, 0, (size_t)k);
    for (int s = 0; s < m; s++) {
        int status = local_search(W, k, scale, dirs + s * D, max_pivots, tol, y, basis, ray, scratch);
        if (status == 0) return -1;
        if (status < 0) continue;
        found++;
        int far = -1;
        double least = INFINITY;
        for (int r = 0; r < k; r++) {
            double wy = dot6(W + r * D, y);
            if (1.0 - wy <= tight_tol) mask[r] = 1;
            if (wy < least) {
                least = wy;
                far = r;
            }
        }
        if (far >= 0) mask[far] = 1;
    }
    return found;
}
