/* C reference of the closed-loop workload of shared/bench/SPEC.md (gcc -O2, one core).
 * Written from the SPEC's text, operation for operation, so that `ocm bench` can measure the
 * reference speed on the machine it runs on. Usage: spec_workload N  -> prints
 * "w1_end max_abs_T_gear seconds" for N steps of the nominal vehicle. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#define NDEL 10

static double tg(double phi, double dw, double C, double d, double phiB) {
    if (phi > phiB) return C * (phi - phiB) + d * dw;
    if (phi < -phiB) return C * (phi + phiB) + d * dw;
    return 0.0;
}

int main(int argc, char **argv) {
    long n = argc > 1 ? atol(argv[1]) : 20000;
    const double ts = 0.001, J1 = 0.1, J2 = 0.35, C = 150.45663598105114, d = 0.05, phiB = 0.02;
    const double c0 = 5.0, c1 = 0.5, OMD = 8.168140899333462;
    const double WM2 = 63165.46816697189, ZW2 = 351.85837720205683, Q = 0.5, iQ = 1.0 / Q;
    const double L11 = 0.32, L12 = -0.03, L21 = 0.013, L22 = 0.016, L31 = -0.036, L32 = 0.01;
    const double b0 = -8.0, b1 = 19.2, b2 = -14.8, b3 = 3.6;
    const double a1 = -2.3000000000000003, a2 = 1.7400000000000002, a3 = -0.43200000000000005;
    const double iJ1 = 1.0 / J1, iJ2 = 1.0 / J2, h2 = 0.5 * ts, h6 = ts / 6.0;
    double x[5] = {0}, w1h = 0, w2h = 0, dph = 0, z1 = 0, z2 = 0, z3 = 0, mx = 0;
    double rw2[NDEL] = {0}, rw2h[NDEL] = {0};
    int idx = 0;
    struct timespec t0, t1;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    for (long k = 0; k < n; k++) {
        double y2 = rw2[idx];
        rw2[idx] = Q * floor(x[1] * iQ + 0.5);
        double e1 = x[0] - w1h, e2 = y2 - rw2h[idx];
        rw2h[idx] = w2h;
        idx = (idx + 1) % NDEL;
        double Tgh = C * (dph > phiB ? dph - phiB : (dph < -phiB ? dph + phiB : 0.0));
        double u = Tgh, y = b0 * u + z1;
        z1 = b1 * u - a1 * y + z2;
        z2 = b2 * u - a2 * y + z3;
        z3 = b3 * u - a3 * y;
        double Tc = y > 50.0 ? 50.0 : (y < -50.0 ? -50.0 : y);
        double Tref = ((k % 4000) < 2000 ? 100.0 : 0.0) + Tc;
        double w1n = w1h + ts / J1 * (x[3] - Tgh) + L11 * e1 + L12 * e2;
        double w2n = w2h + ts / J2 * Tgh + L21 * e1 + L22 * e2;
        dph = dph + ts / 2 * (w1n - w2n + w1h - w2h) + L31 * e1 + L32 * e2;
        w1h = w1n;
        w2h = w2n;
        double Tl = c0 + 8.0 * sin(OMD * (k * ts));
        double k1[5], k2[5], k3[5], k4[5], s[5];
        double T;
#define DERIV(out, v)                                                                  \
    T = tg(v[2], v[0] - v[1], C, d, phiB);                                             \
    out[0] = (v[3] - T) * iJ1;                                                         \
    out[1] = (T - Tl - c1 * v[1]) * iJ2;                                               \
    out[2] = v[0] - v[1];                                                              \
    out[3] = v[4];                                                                     \
    out[4] = WM2 * (Tref - v[3]) - ZW2 * v[4];
        DERIV(k1, x);
        double a = fabs(T);
        if (a > mx) mx = a;
        for (int j = 0; j < 5; j++) s[j] = x[j] + h2 * k1[j];
        DERIV(k2, s);
        for (int j = 0; j < 5; j++) s[j] = x[j] + h2 * k2[j];
        DERIV(k3, s);
        for (int j = 0; j < 5; j++) s[j] = x[j] + ts * k3[j];
        DERIV(k4, s);
        for (int j = 0; j < 5; j++) x[j] = x[j] + h6 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j]);
    }
    clock_gettime(CLOCK_MONOTONIC, &t1);
    double sec = (t1.tv_sec - t0.tv_sec) + 1e-9 * (t1.tv_nsec - t0.tv_nsec);
    printf("%.17g %.17g %.9g\n", x[0], mx, sec);
    return 0;
}
