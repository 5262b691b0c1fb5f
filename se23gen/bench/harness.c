/* se23gen bench harness (se23gen/bench/harness.c, compiled by se23gen/bench/steps.py
 * against one generated library): replays the recorded inputs of a closed-loop
 * run through se23_mpc_step and times every call.
 *
 *   harness --sizes            print the compile-time sizes as JSON
 *   harness IN.bin OUT.bin K   IN: K records of 15 state + 3 rates + 1 dt +
 *                              SE23_MPC_NWINDOW window doubles; OUT: K int64 ns,
 *                              then 4K doubles u, K int32 status, K int32 iterations
 *
 * The library's names carry its folder's prefix (mpc_paper_mpc_step, MPC_PAPER_MPC_N):
 * steps.py passes it as -DSE23_PREFIX=mpc_paper -DSE23_PREFIX_UPPER=MPC_PAPER, and P(x) /
 * PU(x) below spell PREFIX_x / PREFIX_UPPER_x.
 */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "se23_mpc.h"

#ifndef SE23_PREFIX
#define SE23_PREFIX se23
#define SE23_PREFIX_UPPER SE23
#endif
#define H_CAT2(a, b) a##_##b
#define H_CAT(a, b) H_CAT2(a, b)
#define P(x) H_CAT(SE23_PREFIX, x)
#define PU(x) H_CAT(SE23_PREFIX_UPPER, x)

static long long bench_now_ns(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (long long)ts.tv_sec * 1000000000LL + (long long)ts.tv_nsec;
}

int main(int argc, char** argv) {
  long k, K, rec;
  double* in;
  long long* ns;
  double* u;
  int *status, *iters;
  FILE* f;
  P(mpc_workspace)* ws;
  P(mpc_info) info;
  if (argc == 2 && strcmp(argv[1], "--sizes") == 0) {
#if PU(MPC_RICCATI)
#define QP_SOLVER "riccati"
#define QP_WORKSPACE P(ocp_workspace)
#else
#define QP_SOLVER "condensed"
#define QP_WORKSPACE P(qp_workspace)
#endif
    printf("{\"N\": %d, \"NX\": %d, \"NV\": %d, \"NWINDOW\": %d, \"qp_workspace_bytes\": %lu, "
           "\"mpc_workspace_bytes\": %lu, \"real_bytes\": %lu, \"qp_max_iter\": %d, "
           "\"qp_solver\": \"%s\"}\n",
           PU(MPC_N), PU(MPC_NX), PU(MPC_NV), PU(MPC_NWINDOW),
           (unsigned long)sizeof(QP_WORKSPACE), (unsigned long)sizeof(P(mpc_workspace)),
           (unsigned long)sizeof(P(real)), PU(MPC_QP_MAX_ITER), QP_SOLVER);
    return 0;
  }
  if (argc != 4) {
    fprintf(stderr, "usage: %s IN.bin OUT.bin K | --sizes\n", argv[0]);
    return 2;
  }
  K = atol(argv[3]);
  rec = 15 + 3 + 1 + PU(MPC_NWINDOW);
  if (K <= 0) return 2;
  in = (double*)malloc(sizeof(double) * (size_t)(K * rec));
  ns = (long long*)malloc(sizeof(long long) * (size_t)K);
  u = (double*)malloc(sizeof(double) * (size_t)(4 * K));
  status = (int*)malloc(sizeof(int) * (size_t)K);
  iters = (int*)malloc(sizeof(int) * (size_t)K);
  if (!in || !ns || !u || !status || !iters) return 3;
  f = fopen(argv[1], "rb");
  if (!f || fread(in, sizeof(double), (size_t)(K * rec), f) != (size_t)(K * rec)) {
    fprintf(stderr, "cannot read %ld records from %s\n", K, argv[1]);
    return 4;
  }
  fclose(f);
  memset(u, 0, sizeof(double) * (size_t)(4 * K)); /* no page faults inside the timed calls */
  ws = P(mpc_create)();
  if (!ws) return 5;
  for (k = 0; k < K; ++k) {
    const double* r = in + k * rec;
    long long t0 = bench_now_ns();
    int st = P(mpc_step)(ws, r, r + 15, r[18], r + 19, u + 4 * k, &info);
    long long t1 = bench_now_ns();
    ns[k] = t1 - t0;
    status[k] = st;
    iters[k] = info.iterations;
  }
  P(mpc_free)(ws);
  f = fopen(argv[2], "wb");
  if (!f) return 6;
  if (fwrite(ns, sizeof(long long), (size_t)K, f) != (size_t)K ||
      fwrite(u, sizeof(double), (size_t)(4 * K), f) != (size_t)(4 * K) ||
      fwrite(status, sizeof(int), (size_t)K, f) != (size_t)K ||
      fwrite(iters, sizeof(int), (size_t)K, f) != (size_t)K) {
    return 7;
  }
  fclose(f);
  free(in);
  free(ns);
  free(u);
  free(status);
  free(iters);
  return 0;
}
