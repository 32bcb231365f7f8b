/* libFuzzer target of the exported step (issue 16, item 6), built by
 * tests/test_export_abuse.py with clang -fsanitize=fuzzer,address,undefined next to a
 * package with the prefix rmfc_paper (double or float): the source is included so that the
 * parameter box table is visible. FUZZ_EPS_THETA and FUZZ_VARTHETA_MAX come from the test.
 *
 * Input: byte 0 = flags (bit 0: gate open; bit 1: the sample counter from bytes 1-8;
 * bit 2: tau_out aliases qbar; bit 3: tau_out aliases qdbar; bit 4: random bounds through
 * rmfc_paper_set_limits), then samples of 1 + 4 sizeof(real) bytes: a mode byte (even: the
 * four reals' raw bits, NaN and infinity included; odd: a clean sample with one input moved
 * by a signed power of ten chosen by the bytes) and the data.
 * Fails (abort) on: status OK with a non-finite torque, a parameter outside its box plus
 * eps_theta, k not advanced by exactly one; an error status with a non-zero torque, a
 * changed z, k or q_last. ASan and UBSan report the rest. */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "rmfc_paper.c"

#ifndef FUZZ_EPS_THETA
#error "FUZZ_EPS_THETA: the adaptation's eps_theta, from the test"
#endif

static const double fuzz_vartheta_max[RMFC_PAPER_N] = FUZZ_VARTHETA_MAX;
static rmfc_paper_state fuzz_state, fuzz_before;

static int fuzz_finite(rmfc_paper_real x)
{
    return rmfc_paper_all_finite(&x, 1);
}

static void fuzz_check_box(const rmfc_paper_state *s)
{
    const double eps = FUZZ_EPS_THETA, slack = 1e-6;
    const int per_joint = RMFC_PAPER_N_THETA / RMFC_PAPER_N;
    int i, j;
    for (i = 0; i < RMFC_PAPER_N; ++i) {
        const rmfc_paper_real *beta = s->z + 2 * RMFC_PAPER_N + i * per_joint;
        const double bmax = rmfc_paper_theta0_box[3 * i] + eps + slack;
        const double lo = rmfc_paper_theta0_box[3 * i + 1] - eps - slack;
        const double hi = rmfc_paper_theta0_box[3 * i + 2] + eps + slack;
        const double v = s->z[2 * RMFC_PAPER_N + RMFC_PAPER_N_THETA + i];
        for (j = 0; j < RMFC_PAPER_RULES; ++j) {
            if (!(beta[j] >= -bmax && beta[j] <= bmax)) abort();
        }
        for (j = 0; j <= RMFC_PAPER_RULES; ++j) {
            const double w = beta[RMFC_PAPER_RULES + j];
            if (!(w >= lo && w <= hi)) abort();
        }
        if (!(v >= -(fuzz_vartheta_max[i] + eps + slack) && v <= fuzz_vartheta_max[i] + eps + slack)) {
            abort();
        }
    }
}

static rmfc_paper_real fuzz_real(const uint8_t *data)
{
    rmfc_paper_real x;
    memcpy(&x, data, sizeof x);
    return x;
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    const size_t sample = 1 + 4 * sizeof(rmfc_paper_real);
    rmfc_paper_real clean[4] = {-1.4f, -1.1f, 0.1f, 0.2f};
    size_t at = 1;
    uint8_t flags;
    int i;
    if (size < 1) return 0;
    flags = data[0];
    if (rmfc_paper_init(&fuzz_state, 0) != RMFC_PAPER_OK) abort();
    if (flags & 1) {
        rmfc_paper_limits wide;
        for (i = 0; i < RMFC_PAPER_N; ++i) {
            wide.q_min[i] = (rmfc_paper_real)-1e38f;
            wide.q_max[i] = (rmfc_paper_real)1e38f;
            wide.qd_max[i] = (rmfc_paper_real)1e38f;
            wide.dq_max[i] = (rmfc_paper_real)1e38f;
        }
        if (rmfc_paper_set_limits(&fuzz_state, &wide) != RMFC_PAPER_OK) abort();
    }
    if ((flags & 2) && size >= 9) {
        unsigned long long k = 0;
        for (i = 0; i < 8; ++i) k = (k << 8) | data[1 + i];
        fuzz_state.k = k;
        at = 9;
    }
    if ((flags & 16) && size >= at + 4 * RMFC_PAPER_N * sizeof(rmfc_paper_real)) {
        rmfc_paper_limits given;
        rmfc_paper_real *v = &given.q_min[0];
        for (i = 0; i < 4 * RMFC_PAPER_N; ++i) {
            v[i] = fuzz_real(data + at);
            at += sizeof(rmfc_paper_real);
        }
        (void)rmfc_paper_set_limits(&fuzz_state, &given); /* refused or not: no crash */
    }
    while (at + sample <= size) {
        const uint8_t mode = data[at];
        rmfc_paper_real in[4], q[RMFC_PAPER_N], qd[RMFC_PAPER_N], *tau, out[RMFC_PAPER_N];
        int code;
        if (mode & 1) {
            const int which = (mode >> 1) & 3, power = (int)(data[at + 1] % 76) - 38;
            const int sign = (data[at + 2] & 1) ? -1 : 1;
            memcpy(in, clean, sizeof in);
            in[which] += (rmfc_paper_real)(sign * pow(10.0, power) * (1 + data[at + 3] / 64.0));
        } else {
            for (i = 0; i < 4; ++i) in[i] = fuzz_real(data + at + 1 + i * sizeof(rmfc_paper_real));
        }
        at += sample;
        for (i = 0; i < RMFC_PAPER_N; ++i) {
            q[i] = in[i];
            qd[i] = in[RMFC_PAPER_N + i];
        }
        tau = (flags & 4) ? q : (flags & 8) ? qd : out;
        fuzz_before = fuzz_state;
        code = rmfc_paper_step(&fuzz_state, q, qd, tau);
        if (code == RMFC_PAPER_OK) {
            for (i = 0; i < RMFC_PAPER_N; ++i) {
                if (!fuzz_finite(tau[i])) abort();
            }
            if (fuzz_state.k != fuzz_before.k + 1) abort();
            fuzz_check_box(&fuzz_state);
        } else {
            if (code != RMFC_PAPER_ERR_INPUT && code != RMFC_PAPER_ERR_GATE
                && code != RMFC_PAPER_ERR_NONFINITE) abort();
            for (i = 0; i < RMFC_PAPER_N; ++i) {
                if (tau[i] != 0) abort();
            }
            if (memcmp(fuzz_state.z, fuzz_before.z, sizeof fuzz_state.z) != 0) abort();
            if (memcmp(fuzz_state.q_last, fuzz_before.q_last, sizeof fuzz_state.q_last) != 0) abort();
            if (fuzz_state.k != fuzz_before.k) abort();
        }
    }
    return 0;
}
