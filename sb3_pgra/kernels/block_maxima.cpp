// The exact mapping's first pass in one loop: every block of actions' best score for each query,
// without writing the (batch, |A|) scores that a matmul followed by a max writes and reads again
// (benchmarks/RESULTS.md, "The mapping's first pass compiled"). Compiled at first use by sb3_pgra/compiled_mapping.py, with
// SCORE_ROWS (d + 1) fixed so that the queries stay in registers.
#ifndef SCORE_ROWS
#error "compile with -DSCORE_ROWS=<rows of the score matrix>"
#endif

// 16 queries at once: one AVX-512 register, two AVX2 ones (GCC and Clang vector extensions).
typedef float lanes __attribute__((vector_size(64)));
typedef int lane_flags __attribute__((vector_size(64)));
static const int LANES = 16;
static const lane_flags LANE_BITS = {1 << 0, 1 << 1, 1 << 2,  1 << 3,  1 << 4,  1 << 5,  1 << 6,  1 << 7,
                                     1 << 8, 1 << 9, 1 << 10, 1 << 11, 1 << 12, 1 << 13, 1 << 14, 1 << 15};
static const long MAX_BLOCK = 4096;
static const unsigned char NO_FLAGS[MAX_BLOCK] = {};

// matrix: (SCORE_ROWS, ld) float32, column a holding action a's [w, -|w|^2] (or [w, 0]);
// queries: (groups, SCORE_ROWS, LANES), each group's queries as columns; out: (groups * LANES, blocks).
// Scores `blocks` blocks of `block` actions each (a multiple of 4, at most MAX_BLOCK) on `threads`
// OpenMP threads. Built with -fopenmp, the library binds to the libgomp torch has loaded, so these are
// torch's own threads: a second pool would spin against torch's on the same cores.
// MASKED: `valid` holds the batch's flags (nonzero: valid), row r at valid + r * valid_ld, unit stride
// along the actions, for the `batch` queries; a block's best is over its valid actions (-inf if none).
template <bool MASKED>
static void score_blocks(const float* matrix, long ld, long blocks, long block, const float* queries,
                         long groups, float* out, int threads, const unsigned char* valid, long valid_ld,
                         long batch) {
#pragma omp parallel for schedule(static) num_threads(threads)
  for (long b = 0; b < blocks; b++) {
    // Per action of the block, one bit per query of the group: its flag (MASKED only).
    unsigned int bits[MASKED ? MAX_BLOCK : 1];
    for (long g = 0; g < groups; g++) {
      lanes q[SCORE_ROWS];
      // memcpy: the queries need not be 64-byte aligned, as a vector load through a pointer would assume.
      for (int k = 0; k < SCORE_ROWS; k++) __builtin_memcpy(&q[k], queries + (g * SCORE_ROWS + k) * LANES, sizeof(lanes));
      if constexpr (MASKED) {
        // Each action's 16 flags gathered in one pass over the block (padding lanes read NO_FLAGS).
        const unsigned char* flags[LANES];
        for (long l = 0; l < LANES; l++) {
          flags[l] = g * LANES + l < batch ? valid + (g * LANES + l) * valid_ld + b * block : NO_FLAGS;
        }
        for (long j = 0; j < block; j++) {
          unsigned int word = 0;
#pragma GCC unroll 16
          for (int l = 0; l < LANES; l++) word |= (unsigned int)(flags[l][j] != 0) << l;
          bits[j] = word;
        }
      }
      lanes best = lanes{} - __builtin_inff();
      auto keep = [&](lanes score, long j) {
        if constexpr (MASKED) {
          lane_flags allowed = ((lane_flags{} + (int)bits[j]) & LANE_BITS) != 0;
          best = (allowed & (score > best)) ? score : best;
        } else {
          best = score > best ? score : best;
        }
      };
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
        keep(s0, j);
        keep(s1, j + 1);
        keep(s2, j + 2);
        keep(s3, j + 3);
      }
      for (int l = 0; l < LANES; l++) out[(g * LANES + l) * blocks + b] = best[l];
    }
  }
}

extern "C" void block_maxima(const float* matrix, long ld, long blocks, long block, const float* queries,
                             long groups, float* out, int threads) {
  score_blocks<false>(matrix, ld, blocks, block, queries, groups, out, threads, nullptr, 0, 0);
}

extern "C" void masked_block_maxima(const float* matrix, long ld, long blocks, long block, const float* queries,
                                    long groups, float* out, int threads, const unsigned char* valid,
                                    long valid_ld, long batch) {
  score_blocks<true>(matrix, ld, blocks, block, queries, groups, out, threads, valid, valid_ld, batch);
}
