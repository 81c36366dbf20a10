// The exact mapping's first pass in one loop: every block of actions' best score for each query,
// without writing the (batch, |A|) scores that a matmul followed by a max writes and reads again
// (benchmarks/RESULTS.md, section 27). Compiled at first use by sb3_pgra/compiled_mapping.py, with
// SCORE_ROWS (d + 1) fixed so that the queries stay in registers.
#ifndef SCORE_ROWS
#error "compile with -DSCORE_ROWS=<rows of the score matrix>"
#endif

// 16 queries at once: one AVX-512 register, two AVX2 ones (GCC and Clang vector extensions).
typedef float lanes __attribute__((vector_size(64)));
static const int LANES = 16;

// matrix: (SCORE_ROWS, ld) float32, column a holding action a's [w, -|w|^2] (or [w, 0]);
// queries: (groups, SCORE_ROWS, LANES), each group's queries as columns; out: (groups * LANES, blocks).
// Scores `blocks` blocks of `block` actions each (a multiple of 4) on `threads` OpenMP threads. Built
// with -fopenmp, the library binds to the libgomp torch has loaded, so these are torch's own threads:
// a second pool would spin against torch's on the same cores.
extern "C" void block_maxima(const float* matrix, long ld, long blocks, long block, const float* queries,
                             long groups, float* out, int threads) {
#pragma omp parallel for schedule(static) num_threads(threads)
  for (long b = 0; b < blocks; b++) {
    for (long g = 0; g < groups; g++) {
      lanes q[SCORE_ROWS];
      for (int k = 0; k < SCORE_ROWS; k++) q[k] = *(const lanes*)(queries + (g * SCORE_ROWS + k) * LANES);
      lanes best = lanes{} - __builtin_inff();
      const float* column = matrix + b * block;
      // Four actions at a time: four independent sums hide the latency of the multiply-adds.
      for (long j = 0; j < block; j += 4, column += 4) {
        lanes s0 = column[0] * q[0], s1 = column[1] * q[0], s2 = column[2] * q[0], s3 = column[3] * q[0];
#pragma GCC unroll 64
        for (int k = 1; k < SCORE_ROWS; k++) {
          const float* row = column + k * ld;
          s0 += row[0] * q[k];
          s1 += row[1] * q[k];
          s2 += row[2] * q[k];
          s3 += row[3] * q[k];
        }
        best = s0 > best ? s0 : best;
        best = s1 > best ? s1 : best;
        best = s2 > best ? s2 : best;
        best = s3 > best ? s3 : best;
      }
      for (int l = 0; l < LANES; l++) out[(g * LANES + l) * blocks + b] = best[l];
    }
  }
}
