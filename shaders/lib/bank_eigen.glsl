// Descending eigenvalues of a symmetric 3x3 matrix for the feature bank's
// Hessian and structure-tensor groups. The CPU (features::eigen) uses the
// closed trigonometric form in f64; in f32 that form loses up to ~4e-4 of
// the largest entry near a repeated pair (the acos singularity), and
// structure tensors are nearly rank-1 almost everywhere (two eigenvalues
// near 0). So the GPU runs cyclic Jacobi rotations in f32 on the matrix
// scaled to its largest entry: quadratic convergence, six sweeps of the
// three rotations are past f32 precision for any 3x3, and the error stays
// a few ulp of the largest entry however close the eigenvalues are. A
// non-finite matrix gives zeros, as on the CPU.
#ifndef VOLPAINT_BANK_EIGEN_GLSL
#define VOLPAINT_BANK_EIGEN_GLSL

bool finite_bits(float v) {
    return (floatBitsToUint(v) & 0x7fffffffu) < 0x7f800000u;
}

// One rotation zeroing m[p][q] (r is the third index); eigenvalues only.
void jacobi_rotate(inout mat3 m, int p, int q, int r) {
    float apq = m[p][q];
    if (apq == 0.0) {
        return;
    }
    float theta = (m[q][q] - m[p][p]) / (2.0 * apq);
    // t = tan of the rotation angle, the smaller root; 1/(2 theta) where
    // theta^2 would overflow.
    float at = abs(theta);
    float t = at > 1e18 ? 0.5 / theta
                        : (theta >= 0.0 ? 1.0 : -1.0) / (at + sqrt(theta * theta + 1.0));
    float c = 1.0 / sqrt(t * t + 1.0);
    float s = t * c;
    float arp = m[r][p];
    float arq = m[r][q];
    m[p][p] = m[p][p] - t * apq;
    m[q][q] = m[q][q] + t * apq;
    m[p][q] = 0.0;
    m[q][p] = 0.0;
    float nrp = c * arp - s * arq;
    float nrq = s * arp + c * arq;
    m[r][p] = nrp;
    m[p][r] = nrp;
    m[r][q] = nrq;
    m[q][r] = nrq;
}

// Entries (xx, yy, zz, xy, xz, yz), each multiplied by its factor first
// (diag: diagonal factors, off: xy, xz, yz factors), as the CPU does.
vec3 eigen_sym3(float xx, float yy, float zz, float xy, float xz, float yz, vec3 diag, vec3 off) {
    precise float m0 = xx * diag.x;
    precise float m1 = yy * diag.y;
    precise float m2 = zz * diag.z;
    precise float m3 = xy * off.x;
    precise float m4 = xz * off.y;
    precise float m5 = yz * off.z;
    bool finite = finite_bits(m0) && finite_bits(m1) && finite_bits(m2)
        && finite_bits(m3) && finite_bits(m4) && finite_bits(m5);
    if (!finite) {
        return vec3(0.0);
    }
    float scale = max(max(max(abs(m0), abs(m1)), max(abs(m2), abs(m3))), max(abs(m4), abs(m5)));
    if (scale == 0.0) {
        return vec3(0.0);
    }
    float inv = 1.0 / scale;
    mat3 m = mat3(m0 * inv, m3 * inv, m4 * inv,
                  m3 * inv, m1 * inv, m5 * inv,
                  m4 * inv, m5 * inv, m2 * inv);
    for (int sweep = 0; sweep < 6; ++sweep) {
        jacobi_rotate(m, 0, 1, 2);
        jacobi_rotate(m, 0, 2, 1);
        jacobi_rotate(m, 1, 2, 0);
    }
    float a = m[0][0], b = m[1][1], c = m[2][2];
    float hi = max(a, max(b, c));
    float lo = min(a, min(b, c));
    float mid = (a + b + c) - hi - lo;
    mid = min(max(mid, lo), hi);
    vec3 l = vec3(hi, mid, lo) * scale;
    bool ok = finite_bits(l.x) && finite_bits(l.y) && finite_bits(l.z);
    return ok ? l : vec3(0.0);
}

#endif
