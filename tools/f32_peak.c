// The machine's f32 peak: 512-bit FMAs on 12 independent accumulators per
// thread (enough to hide the FMA latency on two pipes), the yardstick of
// BENCHMARKS.md's "distance from the f32 peak".
//   gcc -O2 -mavx512f -mfma -pthread tools/f32_peak.c -o /tmp/f32_peak && /tmp/f32_peak 2
#include <immintrin.h>
#include <stdio.h>
#include <stdlib.h>
#include <pthread.h>
#include <time.h>
#define ITERS 200000000L
// Twelve accumulators in registers (an array would live in memory).
#define EACH(X) X(0) X(1) X(2) X(3) X(4) X(5) X(6) X(7) X(8) X(9) X(10) X(11)
#define DECLARE(i) __m512 a##i = _mm512_set1_ps((float)i);
#define STEP(i) a##i = _mm512_fmadd_ps(a##i, x, y);
#define SUM(i) s += _mm512_reduce_add_ps(a##i);
static void *run(void *out) {
  __m512 x = _mm512_set1_ps(1.0000001f), y = _mm512_set1_ps(0.9999999f);
  EACH(DECLARE)
  for (long n = 0; n < ITERS; n++) {
    EACH(STEP)
  }
  float s = 0;
  EACH(SUM)
  *(float *)out = s;
  return NULL;
}

int main(int argc, char **argv) {
  int t = argc > 1 ? atoi(argv[1]) : 1;
  pthread_t th[16]; float out[16]; struct timespec s, e;
  clock_gettime(CLOCK_MONOTONIC, &s);
  for (int i = 0; i < t; i++) pthread_create(&th[i], NULL, run, &out[i]);
  for (int i = 0; i < t; i++) pthread_join(th[i], NULL);
  clock_gettime(CLOCK_MONOTONIC, &e);
  double sec = (e.tv_sec - s.tv_sec) + (e.tv_nsec - s.tv_nsec) * 1e-9;
  double flops = (double)t * ITERS * 12 * 16 * 2;
  printf("%d threads: %.1f GFLOP/s (%.2f s, check %g)\n", t, flops / sec / 1e9, sec, out[0]);
  return 0;
}
