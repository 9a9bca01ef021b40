/* The compute-only yardstick of issue 15: the paper's 11 inputs (value,
 * gradient magnitude, 6 face neighbours, grid position) of a u8 NIfTI-1
 * volume through an MLP n-h-1 with logistic units, as a vectorising C
 * compiler would do it. Built by tools/bench_batch.sh with
 *   cc -O3 -march=native -ffast-math -fopenmp
 * and run with OMP_NUM_THREADS=2. Only the classification loop is timed
 * (the volume is read and the output buffer allocated first), so it is the
 * floor an end-to-end `volpaint classify` is compared with.
 *
 * Usage: classify VOLUME.nii PARAMS.txt [OUT.f32] [REPEATS]
 * PARAMS.txt (written by tools/bench_batch.py from a volpaint model):
 *   n_inputs hidden
 *   offset scale norm_min norm_max      (channel normalisation)
 *   gradient_scale hx hy hz             (hx = 0.5 / spacing_x, ...)
 *   px py pz                            (grid position: 1 / (n - 1))
 *   w1 (hidden × n_inputs, row-major) b1 (hidden) w2 (hidden) b2
 * The exp is the same Cephes polynomial as src/classify/fastmath.rs, so the
 * output agrees with volpaint's to float rounding (the script checks it). */
#include <math.h>
#include <omp.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#define MAX_HIDDEN 64
#define N_INPUTS 11

static inline float exp_poly(float x) {
    x = fminf(fmaxf(x, -87.0f), 88.0f);
    /* rintf, not the add-a-magic-number trick of fastmath.rs: -ffast-math
     * may fold (x + m) - m into x. Both round to nearest, so n agrees. */
    float n = rintf(x * 1.44269504f);
    int32_t ni = (int32_t)n;
    float r = x - n * 0.693359375f + n * 2.12194440e-4f;
    float r2 = r * r;
    float p = 1.9875691e-4f;
    p = p * r + 1.3981999e-3f;
    p = p * r + 8.3334520e-3f;
    p = p * r + 4.1665796e-2f;
    p = p * r + 1.6666665e-1f;
    p = p * r + 0.5f;
    float er = p * r2 + r + 1.0f;
    uint32_t sb = (uint32_t)(ni + 127) << 23;
    float scale;
    memcpy(&scale, &sb, 4);
    return er * scale;
}

static inline float sigmoid(float z) {
    z = fminf(fmaxf(z, -80.0f), 80.0f);
    return 1.0f / (1.0f + exp_poly(-z));
}

static double now_s(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return t.tv_sec + t.tv_nsec * 1e-9;
}

int main(int argc, char **argv) {
    if (argc < 3) {
        fprintf(stderr, "usage: %s VOLUME.nii PARAMS.txt [OUT.f32] [REPEATS]\n", argv[0]);
        return 2;
    }
    FILE *f = fopen(argv[1], "rb");
    if (!f) { perror(argv[1]); return 1; }
    unsigned char hdr[352];
    if (fread(hdr, 1, 352, f) != 352) { fprintf(stderr, "short header\n"); return 1; }
    int32_t sizeof_hdr;
    int16_t dim[8], datatype;
    float vox_offset;
    memcpy(&sizeof_hdr, hdr, 4);
    memcpy(dim, hdr + 40, 16);
    memcpy(&datatype, hdr + 70, 2);
    memcpy(&vox_offset, hdr + 108, 4);
    if (sizeof_hdr != 348 || datatype != 2) {
        fprintf(stderr, "needs a little-endian NIfTI-1 u8 volume\n");
        return 1;
    }
    const long nx = dim[1], ny = dim[2], nz = dim[3];
    const size_t count = (size_t)nx * ny * nz;
    uint8_t *vol = malloc(count);
    fseek(f, (long)vox_offset, SEEK_SET);
    if (fread(vol, 1, count, f) != count) { fprintf(stderr, "short data\n"); return 1; }
    fclose(f);

    FILE *p = fopen(argv[2], "r");
    if (!p) { perror(argv[2]); return 1; }
    int n_in, hidden;
    float off, sc, nmin, nmax, gs, hx, hy, hz, px, py, pz;
    float w1[MAX_HIDDEN * N_INPUTS], b1[MAX_HIDDEN], w2[MAX_HIDDEN], b2;
    int ok = fscanf(p, "%d %d %f %f %f %f %f %f %f %f %f %f %f", &n_in, &hidden, &off, &sc,
                    &nmin, &nmax, &gs, &hx, &hy, &hz, &px, &py, &pz) == 13;
    ok = ok && n_in == N_INPUTS && hidden > 0 && hidden <= MAX_HIDDEN;
    for (int i = 0; ok && i < hidden * n_in; i++) ok = fscanf(p, "%f", &w1[i]) == 1;
    for (int i = 0; ok && i < hidden; i++) ok = fscanf(p, "%f", &b1[i]) == 1;
    for (int i = 0; ok && i < hidden; i++) ok = fscanf(p, "%f", &w2[i]) == 1;
    ok = ok && fscanf(p, "%f", &b2) == 1;
    fclose(p);
    if (!ok) { fprintf(stderr, "bad params (11 inputs, ≤ %d hidden)\n", MAX_HIDDEN); return 1; }

    float *out = malloc(count * sizeof(float));
    memset(out, 0, count * sizeof(float));
    int repeats = argc > 4 ? atoi(argv[4]) : 5;
    double best = 1e30;
    for (int rep = 0; rep < repeats; rep++) {
        double t0 = now_s();
#pragma omp parallel
        {
            /* Structure of arrays per x-row: every loop below vectorises. */
            float *feat = malloc(sizeof(float) * N_INPUTS * nx);
            float *acc = malloc(sizeof(float) * nx);
#pragma omp for collapse(2) schedule(static)
            for (long z = 0; z < nz; z++) {
                for (long y = 0; y < ny; y++) {
                    const uint8_t *r = vol + ((size_t)z * ny + y) * nx;
                    const uint8_t *rym = vol + ((size_t)z * ny + (y > 0 ? y - 1 : 0)) * nx;
                    const uint8_t *ryp =
                        vol + ((size_t)z * ny + (y + 1 < ny ? y + 1 : ny - 1)) * nx;
                    const uint8_t *rzm = vol + ((size_t)(z > 0 ? z - 1 : 0) * ny + y) * nx;
                    const uint8_t *rzp =
                        vol + ((size_t)(z + 1 < nz ? z + 1 : nz - 1) * ny + y) * nx;
                    float *o = out + ((size_t)z * ny + y) * nx;
                    float *f0 = feat, *f1 = feat + nx, *f2 = feat + 2 * nx, *f3 = feat + 3 * nx,
                          *f4 = feat + 4 * nx, *f5 = feat + 5 * nx, *f6 = feat + 6 * nx,
                          *f7 = feat + 7 * nx, *f8 = feat + 8 * nx, *f9 = feat + 9 * nx,
                          *f10 = feat + 10 * nx;
#define NORM(v) fminf(fmaxf(((float)(v) - off) * sc, nmin), nmax)
                    for (long x = 0; x < nx; x++) {
                        f0[x] = NORM(r[x]);
                        f4[x] = NORM(rym[x]);
                        f5[x] = NORM(ryp[x]);
                        f6[x] = NORM(rzm[x]);
                        f7[x] = NORM(rzp[x]);
                        f8[x] = (float)x * px;
                        f9[x] = (float)y * py;
                        f10[x] = (float)z * pz;
                    }
                    for (long x = 1; x + 1 < nx; x++) {
                        f2[x] = f0[x - 1];
                        f3[x] = f0[x + 1];
                    }
                    f2[0] = f0[0];
                    f3[nx - 1] = f0[nx - 1];
                    if (nx > 1) {
                        f3[0] = f0[1];
                        f2[nx - 1] = f0[nx - 2];
                    }
                    for (long x = 0; x < nx; x++) {
                        const float gx = (f3[x] - f2[x]) * hx, gy = (f5[x] - f4[x]) * hy,
                                    gz = (f7[x] - f6[x]) * hz;
                        f1[x] = sqrtf(gx * gx + gy * gy + gz * gz) * gs;
                        acc[x] = b2;
                    }
                    for (int h = 0; h < hidden; h++) {
                        const float *w = w1 + h * N_INPUTS;
                        for (long x = 0; x < nx; x++) {
                            float a = b1[h];
                            for (int i = 0; i < N_INPUTS; i++) a += w[i] * feat[i * nx + x];
                            acc[x] += w2[h] * sigmoid(a);
                        }
                    }
                    for (long x = 0; x < nx; x++) o[x] = sigmoid(acc[x]);
                }
            }
            free(acc);
            free(feat);
        }
        double dt = now_s() - t0;
        if (dt < best) best = dt;
    }
    printf("{\"voxels\": %zu, \"hidden\": %d, \"threads\": %d, \"best_s\": %.6f, \"repeats\": %d}\n",
           count, hidden, omp_get_max_threads(), best, repeats);
    if (argc > 3 && strcmp(argv[3], "-") != 0) {
        FILE *w = fopen(argv[3], "wb");
        if (!w || fwrite(out, sizeof(float), count, w) != count) { perror(argv[3]); return 1; }
        fclose(w);
    }
    free(out);
    free(vol);
    return 0;
}
