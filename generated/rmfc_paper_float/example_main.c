/* example_main.c: drive rmfc_paper with a fixed, deterministic input sequence and print the
 * torques, one line per sample: k status tau_1 .. tau_n. The rmfc-codegen tests run it on
 * the host and as an ARM build under qemu and compare the output. */
#include <math.h>
#include <stdio.h>

#include "rmfc_paper.h"

#define STEPS 200

/* Static storage: the state holds the work arrays and is too big for a small stack. */
static rmfc_paper_state controller;

int main(void)
{
    rmfc_paper_real qbar[RMFC_PAPER_N], qdbar[RMFC_PAPER_N], tau[RMFC_PAPER_N];
    int k, i;
    if (rmfc_paper_init(&controller, 0) != RMFC_PAPER_OK) {
        return 1;
    }
    for (k = 0; k < STEPS; ++k) {
        const rmfc_paper_real t = (rmfc_paper_real)k * RMFC_PAPER_SAMPLE_TIME; /* float throughout */
        int status;
        for (i = 0; i < RMFC_PAPER_N; ++i) {
            /* a smooth made-up measurement around the reference's start */
            const rmfc_paper_real q0 = rmfc_paper_default_params.qM_init[i];
            qbar[i] = q0 + 0.3f * sinf(2.0f * t + (rmfc_paper_real)i);
            qdbar[i] = 0.6f * cosf(2.0f * t + (rmfc_paper_real)i);
        }
        status = rmfc_paper_step(&controller, qbar, qdbar, tau); /* at t = k Ts */
        printf("%d %d", k, status);
        for (i = 0; i < RMFC_PAPER_N; ++i) {
            printf(" %.17g", (double)tau[i]); /* printf takes a double */
        }
        printf("\n");
    }
    return 0;
}
