// The exact mapping's two passes: every block of actions' best score for each query, in one loop, without
// writing the (batch, |A|) scores that a matmul followed by a max writes and reads again (benchmarks/RESULTS.md,
// "The mapping's first pass compiled"); then each query's best block searched for its action
// (best_in_best_blocks, at the end). Compiled at first use by sb3_pgra/compiled_mapping.py, with SCORE_ROWS
// (d + 1) fixed so that the queries stay in registers.
#include <cstdint>

#ifndef SCORE_ROWS
#error "compile with -DSCORE_ROWS=<rows of the score matrix>"
#endif

// 16 queries at once: one AVX-512 register, two AVX2 ones (GCC and Clang vector extensions). The queries'
// layout; how they are scored depends on the registers (score_blocks below).
typedef float lanes __attribute__((vector_size(64)));
typedef int lane_flags __attribute__((vector_size(64)));
static const int LANES = 16;
static const lane_flags LANE_BITS = {1 << 0, 1 << 1, 1 << 2,  1 << 3,  1 << 4,  1 << 5,  1 << 6,  1 << 7,
                                     1 << 8, 1 << 9, 1 << 10, 1 << 11, 1 << 12, 1 << 13, 1 << 14, 1 << 15};
static const long MAX_BLOCK = 4096;
static const unsigned char NO_FLAGS[MAX_BLOCK] = {};
static const lanes ZERO = {};

// Every score is a chain of multiply-adds from zero (0 + m0 q0, then + mk qk), one product per addition:
// -ffp-contract=fast then fuses each step the one way, and the one-action-at-a-time paths (score_at) fuse
// explicitly, so every path gives an action the same float32 score. A sum started from the product m0 q0 could
// be fused either way, and GCC fused a rolled scalar loop not at all: an exact copy of a row in the short last
// block then beat the original by a rounding step.
static inline float multiply_add(float a, float b, float c) {
#ifdef __FMA__
  return __builtin_fmaf(a, b, c);  // as the vector bodies' contracted sums, on CPUs with FMA
#else
  return a * b + c;  // no FMA instruction: the vector bodies multiply and add too
#endif
}

// One action's score for one query: the column's entries `ld` apart, the query's `LANES` apart (its layout).
static inline float score_at(const float* column, long ld, const float* query) {
  float score = 0.0f;
  for (int k = 0; k < SCORE_ROWS; k++) score = multiply_add(column[k * ld], query[k * LANES], score);
  return score;
}

// matrix: (SCORE_ROWS, ld) float32, column a holding action a's [w, -|w|^2] (or [w, 0]);
// queries: (groups, SCORE_ROWS, LANES), each group's queries as columns; out: (groups * LANES, blocks).
// Scores the blocks of `block` actions each (a multiple of 4, at most MAX_BLOCK) that cover n_actions on `threads`
// OpenMP threads. Built with -fopenmp, the library binds to the libgomp torch has loaded, so these are
// torch's own threads: a second pool would spin against torch's on the same cores.
// MASKED: `valid` holds the batch's flags (nonzero: valid), row r at valid + r * valid_ld, unit stride
// along the actions, for the `batch` queries; a block's best is over its valid actions (-inf if none).
// score_block: block b's best score for every query, into out; one of two bodies, by the registers at hand.
#if defined(__AVX512F__)
// AVX-512: a group's SCORE_ROWS query rows stay in 32 registers, and each action's entry is broadcast.
template <bool MASKED>
static inline void score_block(const float* matrix, long ld, long blocks, long block, long b, const float* queries,
                               long groups, float* out, const unsigned char* valid, long valid_ld, long batch) {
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
      lanes s0 = ZERO + column[0] * q[0], s1 = ZERO + column[1] * q[0], s2 = ZERO + column[2] * q[0],
            s3 = ZERO + column[3] * q[0];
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

#else
// AVX2 and older (16 registers, too few for a group's SCORE_ROWS query rows, which then spill to the stack
// and cost a load per multiply-add): vectors run along the actions instead, 8 per register, in tiles of
// TILE_QUERIES queries x TILE_VECTORS vectors. Per row of the matrix a tile loads its vectors and
// broadcasts its queries' entries, and its sums stay in registers. 4 queries x 2 vectors, each entry broadcast
// from the queries as it is used: 6 loads for 8 multiply-adds. Left to itself, GCC hoists the broadcasts out of
// the action loop (they do not change along it), spills them to the stack, and every multiply-add loads its
// broadcast again (the 8 x 1 tile: 9 full-width loads for 8 multiply-adds, bound by Zen 1's two 128-bit load
// ports). Measured
// on Zen 1 (benchmarks/RESULTS.md, "The exact mapping on a Zen 1 machine with 8 MiB of L3"): 1.06-1.10x the
// 8 x 1 tile with folded broadcasts, which was 1.3-1.5x the 2 x 4 tile on Zen 3 ("The exact mapping on an AVX2
// machine, near its floor").
typedef float octet __attribute__((vector_size(32)));
typedef float octet_u __attribute__((vector_size(32), aligned(4)));  // an unaligned load
typedef int octet_flags __attribute__((vector_size(32)));
typedef unsigned char octet_bytes __attribute__((vector_size(8), aligned(1)));
static const int TILE_QUERIES = 4, TILE_VECTORS = 2, TILE_ACTIONS = 8 * TILE_VECTORS;

static inline octet load8(const float* at) { return *(const octet_u*)at; }

// The 8 actions' scores where `flags` (8 bytes, nonzero: valid) allow them, -inf elsewhere.
static inline octet allowed8(octet score, const unsigned char* flags) {
  octet_flags valid = __builtin_convertvector(*(const octet_bytes*)flags, octet_flags) != 0;
  return valid ? score : (octet{} - __builtin_inff());
}

static inline float max8(octet v) {
  float best = v[0];
  for (int l = 1; l < 8; l++) best = v[l] > best ? v[l] : best;
  return best;
}

template <bool MASKED>
static inline void score_block(const float* matrix, long ld, long blocks, long block, long b, const float* queries,
                               long groups, float* out, const unsigned char* valid, long valid_ld, long batch) {
  const float* first = matrix + b * block;
  for (long g = 0; g < groups; g++) {
    for (int t = 0; t < LANES; t += TILE_QUERIES) {
      const float* q = queries + g * SCORE_ROWS * LANES + t;  // entry k of query t + i at q[k * LANES + i]
      const unsigned char* flags[TILE_QUERIES];
      for (int i = 0; i < TILE_QUERIES; i++) {
        long row = g * LANES + t + i;
        flags[i] = MASKED && row < batch ? valid + row * valid_ld + b * block : NO_FLAGS;
      }
      octet best[TILE_QUERIES];
      float tail_best[TILE_QUERIES];
      for (int i = 0; i < TILE_QUERIES; i++) best[i] = octet{} - __builtin_inff(), tail_best[i] = -__builtin_inff();
      long j = 0;
      for (; j + TILE_ACTIONS <= block; j += TILE_ACTIONS) {
        octet s[TILE_QUERIES][TILE_VECTORS];
        const float* column = first + j;
        const float* entries = q;
        asm volatile("" : "+r"(entries));  // opaque to the compiler: the broadcasts stay in the loop (above)
        for (int i = 0; i < TILE_QUERIES; i++) {
          octet entry = entries[i] - octet{};  // x - 0 is x (0 + x is not, for x = -0), so no addition is left
          for (int v = 0; v < TILE_VECTORS; v++) s[i][v] = octet{} + load8(column + 8 * v) * entry;
        }
#pragma GCC unroll 64
        for (int k = 1; k < SCORE_ROWS; k++) {
          column += ld;
          octet m[TILE_VECTORS];
          for (int v = 0; v < TILE_VECTORS; v++) m[v] = load8(column + 8 * v);
          for (int i = 0; i < TILE_QUERIES; i++) {
            octet entry = entries[k * LANES + i] - octet{};
            for (int v = 0; v < TILE_VECTORS; v++) s[i][v] += m[v] * entry;
          }
        }
        for (int i = 0; i < TILE_QUERIES; i++) {
          for (int v = 0; v < TILE_VECTORS; v++) {
            if constexpr (MASKED) s[i][v] = allowed8(s[i][v], flags[i] + j + 8 * v);
            best[i] = s[i][v] > best[i] ? s[i][v] : best[i];
          }
        }
      }
      for (; j < block; j++) {  // a block that is not a multiple of TILE_ACTIONS (small tables): one at a time
        for (int i = 0; i < TILE_QUERIES; i++) {
          float score = score_at(first + j, ld, q + i);
          bool allowed = !MASKED || flags[i][j] != 0;
          if (allowed && score > tail_best[i]) tail_best[i] = score;
        }
      }
      for (int i = 0; i < TILE_QUERIES; i++) {
        float vector_best = max8(best[i]);
        out[(g * LANES + t + i) * blocks + b] = vector_best > tail_best[i] ? vector_best : tail_best[i];
      }
    }
  }
}
#endif

// Query r's score of action a (the queries in the first pass's layout) with the vector bodies' arithmetic
// (score_at), so a block's scores here equal its scores there.
static inline float score_of(const float* matrix, long ld, long a, const float* queries, long r) {
  return score_at(matrix + a, ld, queries + (r / LANES) * SCORE_ROWS * LANES + r % LANES);
}

// The table's last block when it is shorter than `block` (width actions from `start`), one action at a
// time for both bodies: a few dozen actions, not worth a vector body's tail.
template <bool MASKED>
static void score_short_block(const float* matrix, long ld, long blocks, long start, long width, long b,
                              const float* queries, long groups, float* out, const unsigned char* valid,
                              long valid_ld, long batch) {
  for (long r = 0; r < groups * LANES; r++) {
    float best = -__builtin_inff();
    for (long a = start; a < start + width; a++) {
      float score = score_of(matrix, ld, a, queries, r);
      bool allowed = !MASKED || (r < batch && valid[r * valid_ld + a] != 0);
      if (allowed && score > best) best = score;
    }
    out[r * blocks + b] = best;
  }
}

template <bool MASKED>
static void score_blocks(const float* matrix, long ld, long n_actions, long block, const float* queries,
                         long groups, float* out, int threads, const unsigned char* valid, long valid_ld,
                         long batch) {
  long full = n_actions / block, blocks = (n_actions + block - 1) / block;
#pragma omp parallel for schedule(static) num_threads(threads)
  for (long b = 0; b < full; b++) {
    score_block<MASKED>(matrix, ld, blocks, block, b, queries, groups, out, valid, valid_ld, batch);
  }
  if (full < blocks) {
    score_short_block<MASKED>(matrix, ld, blocks, full * block, n_actions - full * block, full, queries, groups, out,
                              valid, valid_ld, batch);
  }
}

// The first pass: (groups * LANES, ceil(n_actions / block)) maxima into out; the last block may be short.
extern "C" void block_maxima(const float* matrix, long ld, long n_actions, long block, const float* queries,
                             long groups, float* out, int threads) {
  score_blocks<false>(matrix, ld, n_actions, block, queries, groups, out, threads, nullptr, 0, 0);
}

extern "C" void masked_block_maxima(const float* matrix, long ld, long n_actions, long block, const float* queries,
                                    long groups, float* out, int threads, const unsigned char* valid,
                                    long valid_ld, long batch) {
  score_blocks<true>(matrix, ld, n_actions, block, queries, groups, out, threads, valid, valid_ld, batch);
}

// The second pass, for each of the `batch` queries: its first block with the best of its row of `maxima`
// (the first pass's out), searched action by action with the first pass's arithmetic: the best (valid)
// score, and the lowest action id that holds it (n_actions where the block has no valid action).
// A few thousand maxima and one block a query: microseconds, where torch's gather and its small ops
// took about half a millisecond at 10^6 actions (benchmarks/RESULTS.md, "The exact mapping on an AVX2
// machine, near its floor").
extern "C" void best_in_best_blocks(const float* matrix, long ld, long n_actions, long block, const float* queries,
                                    const float* maxima, long blocks, long batch, const unsigned char* valid,
                                    long valid_ld, float* best_score, int64_t* best_index) {
  for (long r = 0; r < batch; r++) {
    const float* row = maxima + r * blocks;
    long best_block = 0;
    for (long b = 1; b < blocks; b++) best_block = row[b] > row[best_block] ? b : best_block;
    float best = -__builtin_inff();
    long index = n_actions, end = (best_block + 1) * block < n_actions ? (best_block + 1) * block : n_actions;
    for (long a = best_block * block; a < end; a++) {
      float score = score_of(matrix, ld, a, queries, r);
      if ((valid == nullptr || valid[r * valid_ld + a] != 0) && score > best) best = score, index = a;
    }
    best_score[r] = best;
    best_index[r] = index;
  }
}
