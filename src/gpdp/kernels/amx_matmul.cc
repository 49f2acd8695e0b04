// bfloat16 matrix products on Intel AMX for the training update (gpdp.kernels), as an XLA FFI custom call.
//
//   C[b] = bf16(A[b]) @ bf16(B[b])   (float32 in, float32 out, float32 accumulation in the AMX tiles)
//
// A: (..., M, K), B: (..., K, N) row-major float32; the leading dimensions (flattened) must agree or be 1
// (broadcast). The operands are rounded to bfloat16 (round to nearest even, as the AVX512-BF16 conversion
// does) while being packed: A row-major with K padded to 32, B in the VNNI pair layout AMX reads
// (Bp[k / 2][n][k % 2]), both zero-padded to multiples of 32 rows / columns. Products accumulate in float32
// tiles of 16 x 16 (TDPBF16PS, Intel Architecture Instruction Set Extensions Programming Reference, ch. 3);
// a 32 x 32 block of C uses four of them, two A tiles and two B tiles (the eight tiles of palette 1).
//
// The summation order is fixed by the loops below, so a product is the same on every call: the training
// update stays deterministic. Built by gpdp.kernels with the system C++ compiler; nothing here runs unless
// the CPU has AMX-BF16 and the kernel asks Linux for the tile state (arch_prctl ARCH_REQ_XCOMP_PERM).

#include <immintrin.h>
#include <sys/syscall.h>
#include <unistd.h>

#include <atomic>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <memory>
#include <mutex>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int kArchReqXcompPerm = 0x1023;
constexpr int kXfeatureXtiledata = 18;

struct TileConfig {
  uint8_t palette_id;
  uint8_t start_row;
  uint8_t reserved[14];
  uint16_t colsb[16];
  uint8_t rows[16];
};

bool RequestAmx() {
  static const bool granted = syscall(SYS_arch_prctl, kArchReqXcompPerm, kXfeatureXtiledata) == 0;
  return granted;
}

void LoadTileConfig() {
  TileConfig cfg;
  std::memset(&cfg, 0, sizeof(cfg));
  cfg.palette_id = 1;
  for (int t = 0; t < 8; ++t) {
    cfg.rows[t] = 16;
    cfg.colsb[t] = 64;
  }
  _tile_loadconfig(&cfg);
}

inline int64_t RoundUp(int64_t x, int64_t m) { return (x + m - 1) / m * m; }

inline __mmask16 TailMask(int64_t left) {
  return left >= 16 ? 0xFFFF : (left <= 0 ? 0 : (__mmask16)((1u << left) - 1));
}

// Packed layouts: every AMX tile's 16 rows of 64 bytes lie contiguously (1 KB), so a tile load streams one
// block. A tile (i / 16, l / 32) holds rows i, entries l of A; a B tile (j / 16, l / 32) holds the 16 pairs
// (B[l][j], B[l + 1][j]) of 16 columns j. kt = Kp / 32 tiles along K.
inline int64_t AIndex(int64_t i, int64_t l, int64_t kt) {
  return ((i >> 4) * kt + (l >> 5)) * 512 + (i & 15) * 32 + (l & 31);
}
inline int64_t BIndex(int64_t r, int64_t j, int64_t kt) {  // r = pair index l / 2
  return ((j >> 4) * kt + (r >> 4)) * 512 + (r & 15) * 32 + (j & 15) * 2;
}

// Rows i_begin .. i_end of A (M x K float32, row stride K) -> Ap (Mp x Kp bfloat16, tiled), zero padding.
void PackA(const float* a, int64_t m, int64_t k, uint16_t* ap, int64_t mp, int64_t kp, int64_t i_begin,
           int64_t i_end) {
  const int64_t kt = kp / 32;
  for (int64_t i = i_begin; i < i_end; ++i) {
    const float* src = a + i * k;
    for (int64_t j = 0; j < kp; j += 16) {
      const __m512 v = i < m ? _mm512_maskz_loadu_ps(TailMask(k - j), src + j) : _mm512_setzero_ps();
      _mm256_storeu_si256(reinterpret_cast<__m256i*>(ap + AIndex(i, j, kt)), (__m256i)_mm512_cvtneps_pbh(v));
    }
  }
}

// B (K x N float32, row stride N) -> Bp (tiled pairs (B[2r][n], B[2r + 1][n])), zero padding.
void PackB(const float* b, int64_t k, int64_t n, uint16_t* bp, int64_t kp, int64_t np, int64_t j_begin,
           int64_t j_end) {
  // interleave the 16 bf16 of row 2r (low half) with the 16 of row 2r + 1 (high half)
  alignas(64) uint16_t idx_data[32];
  for (int j = 0; j < 16; ++j) {
    idx_data[2 * j] = static_cast<uint16_t>(j);
    idx_data[2 * j + 1] = static_cast<uint16_t>(16 + j);
  }
  const __m512i idx = _mm512_load_si512(idx_data);
  for (int64_t r = 0; r < kp / 2; ++r) {
    const int64_t k0 = 2 * r, k1 = 2 * r + 1;
    for (int64_t j = j_begin; j < j_end; j += 16) {
      const __mmask16 mask = TailMask(n - j);
      __m512 lo = k0 < k ? _mm512_maskz_loadu_ps(mask, b + k0 * n + j) : _mm512_setzero_ps();
      __m512 hi = k1 < k ? _mm512_maskz_loadu_ps(mask, b + k1 * n + j) : _mm512_setzero_ps();
      __m512i both = (__m512i)_mm512_cvtne2ps_pbh(hi, lo);
      __m512i pairs = _mm512_permutexvar_epi16(idx, both);
      _mm512_storeu_si512(bp + BIndex(r, j, kp / 32), pairs);
    }
  }
}

// Columns j_begin .. j_end of Cp (Mp x Np float32, row stride Np) = Ap @ Bp; all multiples of 32.
void TileProduct(const uint16_t* ap, const uint16_t* bp, float* cp, int64_t mp, int64_t np, int64_t kp,
                 int64_t j_begin, int64_t j_end) {
  const int64_t kt = kp / 32, c_stride = np * 4;
  for (int64_t i = 0; i < mp; i += 32) {
    for (int64_t j = j_begin; j < j_end; j += 32) {
      _tile_zero(0);
      _tile_zero(1);
      _tile_zero(2);
      _tile_zero(3);
      for (int64_t l = 0; l < kp; l += 32) {
        _tile_loadd(4, ap + AIndex(i, l, kt), 64);
        _tile_loadd(5, ap + AIndex(i + 16, l, kt), 64);
        _tile_loadd(6, bp + BIndex(l / 2, j, kt), 64);
        _tile_loadd(7, bp + BIndex(l / 2, j + 16, kt), 64);
        _tile_dpbf16ps(0, 4, 6);
        _tile_dpbf16ps(1, 4, 7);
        _tile_dpbf16ps(2, 5, 6);
        _tile_dpbf16ps(3, 5, 7);
      }
      _tile_stored(0, cp + i * np + j, c_stride);
      _tile_stored(1, cp + i * np + j + 16, c_stride);
      _tile_stored(2, cp + (i + 16) * np + j, c_stride);
      _tile_stored(3, cp + (i + 16) * np + j + 16, c_stride);
    }
  }
}

// In-register transpose of a 16 x 16 block of 32-bit values, r[i] = row i: four butterfly stages, the one
// with block size b swapping the off-diagonal b x b sub-blocks of every 2b x 2b block (two two-source
// permutes per row pair and stage).
struct TransposeIndex {
  __m512i lo[4], hi[4];
  TransposeIndex() {
    for (int s = 0; s < 4; ++s) {
      const int b = 8 >> s;
      alignas(64) int32_t l[16], h[16];
      for (int j = 0; j < 16; ++j) {
        const bool upper = (j & b) != 0;
        l[j] = upper ? 16 + j - b : j;
        h[j] = upper ? 16 + j : j + b;
      }
      lo[s] = _mm512_load_si512(l);
      hi[s] = _mm512_load_si512(h);
    }
  }
};

inline void Transpose16(__m512 r[16], const TransposeIndex& ix) {
  for (int s = 0; s < 4; ++s) {
    const int b = 8 >> s;
    for (int i = 0; i < 16; ++i) {
      if (i & b) continue;
      const __m512 x = r[i], y = r[i + b];
      r[i] = _mm512_permutex2var_ps(x, ix.lo[s], y);
      r[i + b] = _mm512_permutex2var_ps(x, ix.hi[s], y);
    }
  }
}

// A given transposed, At (K x M float32, row stride M) -> Ap (Mp x Kp bfloat16) = bf16(At^T), zero padding.
void PackATransposed(const float* at, int64_t m, int64_t k, uint16_t* ap, int64_t mp, int64_t kp,
                     int64_t i_begin, int64_t i_end) {
  static const TransposeIndex ix;
  __m512 r[16];
  for (int64_t i0 = i_begin; i0 < i_end; i0 += 16) {
    const __mmask16 mask = TailMask(m - i0);
    for (int64_t l0 = 0; l0 < kp; l0 += 16) {
      for (int t = 0; t < 16; ++t) {
        r[t] = l0 + t < k ? _mm512_maskz_loadu_ps(mask, at + (l0 + t) * m + i0) : _mm512_setzero_ps();
      }
      Transpose16(r, ix);  // r[t] = column i0 + t of At = row i0 + t of A, entries l0 .. l0 + 15
      for (int t = 0; t < 16; ++t) {
        _mm256_storeu_si256(reinterpret_cast<__m256i*>(ap + AIndex(i0 + t, l0, kp / 32)),
                            (__m256i)_mm512_cvtneps_pbh(r[t]));
      }
    }
  }
}

// B given transposed, Bt (N x K float32, row stride K) -> Bp (Kp / 2 x Np x 2 bfloat16): row n of Bt
// converted to bfloat16 already holds the pairs (B[2r][n], B[2r + 1][n]) in order, so a 16 x 16 transpose
// of 32-bit pairs places them.
void PackBTransposed(const float* bt, int64_t k, int64_t n, uint16_t* bp, int64_t kp, int64_t np,
                     int64_t j_begin, int64_t j_end) {
  static const TransposeIndex ix;
  __m512 r[16];
  for (int64_t j0 = j_begin; j0 < j_end; j0 += 16) {
    for (int64_t l0 = 0; l0 < kp; l0 += 32) {
      const __mmask16 m0 = TailMask(k - l0), m1 = TailMask(k - l0 - 16);
      for (int t = 0; t < 16; ++t) {
        if (j0 + t < n) {
          const float* row = bt + (j0 + t) * k + l0;
          __m512 lo = _mm512_maskz_loadu_ps(m0, row), hi = _mm512_maskz_loadu_ps(m1, row + 16);
          r[t] = _mm512_castsi512_ps((__m512i)_mm512_cvtne2ps_pbh(hi, lo));
        } else {
          r[t] = _mm512_setzero_ps();
        }
      }
      Transpose16(r, ix);  // r[t] = pair l0 / 2 + t of columns j0 .. j0 + 15
      for (int t = 0; t < 16; ++t) _mm512_storeu_ps(bp + BIndex(l0 / 2 + t, j0, kp / 32), r[t]);
    }
  }
}

// One product, split into work units that the calling thread and one task on XLA's intra-op thread pool
// claim from counters: first the packing of A in blocks of kRows rows (for every batch item), then, once all
// of A is packed, kCols columns of C per batch item, each unit packing its own columns of B, multiplying and,
// when C is padded, copying its columns out. The helper is scheduled before any work so that its wake-up
// overlaps the packing; if it starts late it finds fewer (or no) units left. The work of an element of C
// never depends on who computes it, so results do not depend on the split either.
constexpr int64_t kRows = 64;
constexpr int64_t kCols = 32;

struct Job {
  const float* pa;
  const float* pb;
  float* pc;
  int64_t m, n, k, mp, np, kp, ba, bb, row_blocks, col_blocks, a_units, units;
  bool trans_a, trans_b, direct;
  std::vector<uint16_t> ap, bp;
  std::vector<float> cp;
  std::atomic<int64_t> next_a{0}, done_a{0}, next{0}, done{0};
};

// Jobs (with their buffers) are reused: a job goes back to the pool when its last holder, the caller or a
// late helper task, lets go, so a helper that starts after the product finished finds no units left.
std::mutex pool_mutex;
std::vector<Job*> pool;

std::shared_ptr<Job> AcquireJob() {
  Job* job = nullptr;
  {
    std::lock_guard<std::mutex> lock(pool_mutex);
    if (!pool.empty()) {
      job = pool.back();
      pool.pop_back();
    }
  }
  if (job == nullptr) job = new Job();
  return std::shared_ptr<Job>(job, [](Job* j) {
    std::lock_guard<std::mutex> lock(pool_mutex);
    pool.push_back(j);
  });
}

void PackAUnit(Job& j, int64_t u) {
  const int64_t t = u / j.row_blocks, i0 = (u % j.row_blocks) * kRows;
  const int64_t rows = (i0 + kRows < j.mp ? i0 + kRows : j.mp) - i0;
  const float* src = j.pa + t * j.m * j.k;
  uint16_t* ap = j.ap.data() + t * j.mp * j.kp;
  if (j.trans_a) {
    PackATransposed(src, j.m, j.k, ap, j.mp, j.kp, i0, i0 + rows);
  } else {
    PackA(src, j.m, j.k, ap, j.mp, j.kp, i0, i0 + rows);
  }
}

void ProductUnit(Job& j, int64_t u) {
  const int64_t t = u / j.col_blocks, j0 = (u % j.col_blocks) * kCols;
  const int64_t j1 = j0 + kCols < j.np ? j0 + kCols : j.np;
  const uint16_t* ap = j.ap.data() + (j.ba > 1 ? t : 0) * j.mp * j.kp;
  uint16_t* bp = j.bp.data() + t * j.kp * j.np;
  const float* src = j.pb + (j.bb > 1 ? t : 0) * j.k * j.n;
  if (j.trans_b) {
    PackBTransposed(src, j.k, j.n, bp, j.kp, j.np, j0, j1);
  } else {
    PackB(src, j.k, j.n, bp, j.kp, j.np, j0, j1);
  }
  float* out = j.pc + t * j.m * j.n;
  if (j.direct) {
    TileProduct(ap, bp, out, j.mp, j.np, j.kp, j0, j1);
  } else {
    float* cp = j.cp.data() + t * j.mp * j.np;
    TileProduct(ap, bp, cp, j.mp, j.np, j.kp, j0, j1);
    const int64_t width = (j1 < j.n ? j1 : j.n) - j0;
    if (width > 0) {
      for (int64_t i = 0; i < j.m; ++i) std::memcpy(out + i * j.n + j0, cp + i * j.np + j0, sizeof(float) * width);
    }
  }
}

void RunUnits(Job& j) {
  for (;;) {
    const int64_t u = j.next_a.fetch_add(1, std::memory_order_relaxed);
    if (u >= j.a_units) break;
    PackAUnit(j, u);
    j.done_a.fetch_add(1, std::memory_order_release);
  }
  bool configured = false;
  for (;;) {
    const int64_t u = j.next.fetch_add(1, std::memory_order_relaxed);
    if (u >= j.units) break;
    if (!configured) {
      while (j.done_a.load(std::memory_order_acquire) < j.a_units) _mm_pause();  // all of A packed
      LoadTileConfig();
      configured = true;
    }
    ProductUnit(j, u);
    j.done.fetch_add(1, std::memory_order_release);
  }
  if (configured) _tile_release();
}

// trans_a: A is given as (..., K, M) and used transposed; trans_b: B is given as (..., N, K).
ffi::Error MatmulImpl(ffi::ThreadPool thread_pool, ffi::AnyBuffer a, ffi::AnyBuffer b,
                      ffi::Result<ffi::AnyBuffer> c, int32_t trans_a, int32_t trans_b) {
  if (a.element_type() != ffi::DataType::F32 || b.element_type() != ffi::DataType::F32 ||
      c->element_type() != ffi::DataType::F32) {
    return ffi::Error::InvalidArgument("gpdp_amx_matmul takes and returns float32");
  }
  if (!RequestAmx()) return ffi::Error::Internal("gpdp_amx_matmul: Linux refused the AMX tile state");
  auto da = a.dimensions(), db = b.dimensions();
  const size_t ra = da.size(), rb = db.size();
  if (ra < 2 || rb < 2) return ffi::Error::InvalidArgument("gpdp_amx_matmul needs rank >= 2 operands");
  const int64_t m = trans_a ? da[ra - 1] : da[ra - 2], k = trans_a ? da[ra - 2] : da[ra - 1];
  const int64_t n = trans_b ? db[rb - 2] : db[rb - 1];
  if ((trans_b ? db[rb - 1] : db[rb - 2]) != k) {
    return ffi::Error::InvalidArgument("gpdp_amx_matmul: inner dimensions differ");
  }
  int64_t ba = 1, bb = 1;
  for (size_t i = 0; i + 2 < ra; ++i) ba *= da[i];
  for (size_t i = 0; i + 2 < rb; ++i) bb *= db[i];
  const int64_t batch = ba > bb ? ba : bb;
  if ((ba != batch && ba != 1) || (bb != batch && bb != 1)) {
    return ffi::Error::InvalidArgument("gpdp_amx_matmul: batch dimensions differ");
  }
  if (m == 0 || n == 0 || batch == 0) return ffi::Error::Success();

  std::shared_ptr<Job> job = AcquireJob();
  Job& j = *job;
  j.pa = static_cast<const float*>(a.untyped_data());
  j.pb = static_cast<const float*>(b.untyped_data());
  j.pc = static_cast<float*>(c->untyped_data());
  j.m = m, j.n = n, j.k = k, j.ba = ba, j.bb = bb;
  j.mp = RoundUp(m, 32), j.np = RoundUp(n, 32), j.kp = RoundUp(k > 0 ? k : 1, 32);
  j.trans_a = trans_a != 0, j.trans_b = trans_b != 0, j.direct = (j.mp == m && j.np == n);
  j.row_blocks = (j.mp + kRows - 1) / kRows;
  j.col_blocks = (j.np + kCols - 1) / kCols;
  j.a_units = ba * j.row_blocks;
  j.units = batch * j.col_blocks;
  j.ap.resize(ba * j.mp * j.kp);
  j.bp.resize(batch * j.kp * j.np);
  if (!j.direct) j.cp.resize(batch * j.mp * j.np);
  j.next_a.store(0, std::memory_order_relaxed);
  j.done_a.store(0, std::memory_order_relaxed);
  j.next.store(0, std::memory_order_relaxed);
  j.done.store(0, std::memory_order_relaxed);
  // a second thread only for products big enough to pay for waking it; GPDP_AMX_THREADS=1 keeps every
  // product on the calling thread (for measurements)
  static const bool helper = std::getenv("GPDP_AMX_THREADS") == nullptr || std::atoi(std::getenv("GPDP_AMX_THREADS")) > 1;
  if (helper && j.units > 1 && j.mp * j.np * j.kp >= (int64_t{1} << 21)) {
    thread_pool.Schedule([job] { RunUnits(*job); });
  }
  RunUnits(j);
  while (j.done.load(std::memory_order_acquire) < j.units) _mm_pause();
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(GpdpAmxMatmul, MatmulImpl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Attr<int32_t>("trans_a")
                                  .Attr<int32_t>("trans_b"));

// 1 when the process may use the AMX tiles (asks Linux once), else 0. The caller checks the CPU flags first.
extern "C" int gpdp_amx_request() { return RequestAmx() ? 1 : 0; }
