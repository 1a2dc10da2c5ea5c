/* The benchmark's cloth written as plain single-threaded C: the hand-written baseline the
 * issue "Speed and scale" asks jaxparticles to be within 1.5x of. The same model as
 * benchmarks/benchmark.py: damped springs (the lecture's force law), gravity along -z, linear
 * drag, a soft ground plane z = ground (penalty kg * depth), semi-implicit Euler; pinned
 * particles have inv_m = 0. float32, arrays of structures (x[3 * p + k]).
 * Built and loaded by benchmark.py with `cc -O3 -shared -fPIC`. */
#include <math.h>
#include <string.h>

void cloth_run(int n, int s, const int *pairs, const float *rest, float *x, float *v,
               const float *m, const float *inv_m, float *f, int steps, float dt, float ks,
               float kd, float drag, float kg, float ground, float g) {
    for (int step = 0; step < steps; ++step) {
        for (int p = 0; p < n; ++p) {
            f[3 * p + 0] = -drag * v[3 * p + 0];
            f[3 * p + 1] = -drag * v[3 * p + 1];
            float depth = ground - x[3 * p + 2];
            f[3 * p + 2] = -drag * v[3 * p + 2] - g * m[p] + (depth > 0.0f ? kg * depth : 0.0f);
        }
        for (int q = 0; q < s; ++q) {
            int i = pairs[2 * q], j = pairs[2 * q + 1];
            float l0 = x[3 * i] - x[3 * j], l1 = x[3 * i + 1] - x[3 * j + 1], l2 = x[3 * i + 2] - x[3 * j + 2];
            float d0 = v[3 * i] - v[3 * j], d1 = v[3 * i + 1] - v[3 * j + 1], d2 = v[3 * i + 2] - v[3 * j + 2];
            float len = sqrtf(l0 * l0 + l1 * l1 + l2 * l2);
            float inv = 1.0f / (len > 1e-12f ? len : 1e-12f);
            float u0 = l0 * inv, u1 = l1 * inv, u2 = l2 * inv;
            float c = -(ks * (len - rest[q]) + kd * (d0 * u0 + d1 * u1 + d2 * u2));
            f[3 * i] += c * u0; f[3 * i + 1] += c * u1; f[3 * i + 2] += c * u2;
            f[3 * j] -= c * u0; f[3 * j + 1] -= c * u1; f[3 * j + 2] -= c * u2;
        }
        for (int p = 0; p < n; ++p) {
            for (int k = 0; k < 3; ++k) {
                v[3 * p + k] += dt * f[3 * p + k] * inv_m[p];
                x[3 * p + k] += dt * v[3 * p + k];
            }
        }
    }
}
