// float32 matrix products through the CBLAS sgemm of the BLAS numpy loaded (OpenBLAS in numpy's wheels), as an
// XLA FFI custom call (gpdp.kernels, matmul precision "float32-blas").
//
//   C[b] = op(A[b]) @ op(B[b])   (float32 in, out and accumulation; op = transpose where asked)
//
// A: (..., M, K) or (..., K, M) with trans_a, B: (..., K, N) or (..., N, K) with trans_b, row-major; the leading
// dimensions (flattened) must agree or be 1 (broadcast). Nothing here picks a BLAS: gpdp.kernels finds the
// library's cblas_sgemm in the process and hands its address to gpdp_blas_set_sgemm before the first call. Both
// integer widths of CBLAS are supported (an ILP64 build such as numpy's scipy_openblas64_ takes 64-bit sizes).
//
// XLA's CPU dot is not the fastest float32 product on every CPU (on the AVX2 EPYC OpenBLAS multiplies 256^3
// at 1.37x XLA's rate and the first layers' thin products at 2-3x: results/bench/matmul_libraries.json). sgemm
// splits a product over rows and columns, never over K, so each element's sum has one order and a product is
// the same on every call: the training update stays deterministic.

#include <cstdint>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int kRowMajor = 101, kNoTrans = 111, kTrans = 112;  // the CBLAS enums

using Sgemm64 = void (*)(int, int, int, int64_t, int64_t, int64_t, float, const float*, int64_t, const float*,
                         int64_t, float, float*, int64_t);
using Sgemm32 = void (*)(int, int, int, int32_t, int32_t, int32_t, float, const float*, int32_t, const float*,
                         int32_t, float, float*, int32_t);

void* g_sgemm = nullptr;
int g_int_bits = 0;

ffi::Error MatmulImpl(ffi::AnyBuffer a, ffi::AnyBuffer b, ffi::Result<ffi::AnyBuffer> c, int32_t trans_a,
                      int32_t trans_b) {
  if (g_sgemm == nullptr) return ffi::Error::Internal("gpdp_blas_matmul: no sgemm was given to the kernel");
  if (a.element_type() != ffi::DataType::F32 || b.element_type() != ffi::DataType::F32 ||
      c->element_type() != ffi::DataType::F32) {
    return ffi::Error::InvalidArgument("gpdp_blas_matmul takes and returns float32");
  }
  auto da = a.dimensions(), db = b.dimensions();
  const size_t ra = da.size(), rb = db.size();
  if (ra < 2 || rb < 2) return ffi::Error::InvalidArgument("gpdp_blas_matmul needs rank >= 2 operands");
  const int64_t m = trans_a ? da[ra - 1] : da[ra - 2], k = trans_a ? da[ra - 2] : da[ra - 1];
  const int64_t n = trans_b ? db[rb - 2] : db[rb - 1];
  if ((trans_b ? db[rb - 1] : db[rb - 2]) != k) {
    return ffi::Error::InvalidArgument("gpdp_blas_matmul: inner dimensions differ");
  }
  int64_t ba = 1, bb = 1;
  for (size_t i = 0; i + 2 < ra; ++i) ba *= da[i];
  for (size_t i = 0; i + 2 < rb; ++i) bb *= db[i];
  const int64_t batch = ba > bb ? ba : bb;
  if ((ba != batch && ba != 1) || (bb != batch && bb != 1)) {
    return ffi::Error::InvalidArgument("gpdp_blas_matmul: batch dimensions differ");
  }
  if (g_int_bits == 32 && (m > INT32_MAX || n > INT32_MAX || k > INT32_MAX)) {
    return ffi::Error::InvalidArgument("gpdp_blas_matmul: a dimension is too large for this BLAS's 32-bit sizes");
  }
  const float* pa = static_cast<const float*>(a.untyped_data());
  const float* pb = static_cast<const float*>(b.untyped_data());
  float* pc = static_cast<float*>(c->untyped_data());
  const int64_t lda = trans_a ? m : k, ldb = trans_b ? k : n;
  for (int64_t i = 0; i < batch; ++i) {
    const float* ai = pa + (ba == 1 ? 0 : i * m * k);
    const float* bi = pb + (bb == 1 ? 0 : i * k * n);
    float* ci = pc + i * m * n;
    if (k == 0) {  // an empty sum; BLAS would leave C as it is
      for (int64_t j = 0; j < m * n; ++j) ci[j] = 0.0f;
      continue;
    }
    if (m == 0 || n == 0) continue;
    const int ta = trans_a ? kTrans : kNoTrans, tb = trans_b ? kTrans : kNoTrans;
    if (g_int_bits == 64) {
      reinterpret_cast<Sgemm64>(g_sgemm)(kRowMajor, ta, tb, m, n, k, 1.0f, ai, lda, bi, ldb, 0.0f, ci, n);
    } else {
      reinterpret_cast<Sgemm32>(g_sgemm)(kRowMajor, ta, tb, static_cast<int32_t>(m), static_cast<int32_t>(n),
                                         static_cast<int32_t>(k), 1.0f, ai, static_cast<int32_t>(lda), bi,
                                         static_cast<int32_t>(ldb), 0.0f, ci, static_cast<int32_t>(n));
    }
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(GpdpBlasMatmul, MatmulImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Attr<int32_t>("trans_a")
                                  .Attr<int32_t>("trans_b"));

// Hands the kernel the CBLAS sgemm to call (its address) and the width of its integer arguments (32 or 64).
// Returns 1 when accepted.
extern "C" int gpdp_blas_set_sgemm(void* sgemm, int int_bits) {
  if (sgemm == nullptr || (int_bits != 32 && int_bits != 64)) return 0;
  g_sgemm = sgemm;
  g_int_bits = int_bits;
  return 1;
}
