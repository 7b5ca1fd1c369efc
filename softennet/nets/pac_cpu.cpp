// Fused CPU kernel for pixel-adaptive convolution (PAC), built on first use by softennet/nets/pac_cpu.py.
//
//   out_i = sum_o K_o(i) W_o x(i + s_o) + b,   K_o(i) = exp(-0.5 |f(i + s_o) - f(i)|^2)  (0 below `floor`)
//
// over the k*k offsets s_o (offset-major, o = dy * k + dx, s_o = (dy - r, dx - r), r = k / 2), zero padding.
// Everything is NCHW: x (B, C, H, W), f (B, Cf, H, W), out (B, Co, H, W), the weight W (Co, C, k, k)
// seen as a (Co, C*k*k) matrix; the kernel maps K (B, k*k, H, W) are kept for the backward and are 0
// where the neighbour lies outside the image.
//
// Work goes tile by tile (a block of rows of one image, or several whole small images), sized so that
// its "columns" (the k*k weighted neighbour slices, C*k*k x P for P pixels, row c*k*k + o) fit a
// core's L2 cache; one GEMM per tile applies the weight. Nothing k*k times the activation's size ever
// goes to memory. In a flattened image, the neighbour at offset o is pixel i + shift_o; every loop
// runs along pixels, contiguous in NCHW, so it vectorises, and K = 0 masks the neighbours that wrap
// across a row end. GEMMs: at::mm (MKL) for float32/float64; for bfloat16 on CPUs with AMX,
// cpublas::brgemm on operands packed in bfloat16 pairs, accumulating in float32. Images are split
// over the torch threads (the backward) or tiles are (the forward). Below float32 the elementwise work
// and the saved kernel maps stay in float32.
#include <torch/extension.h>

#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <ATen/native/CPUBlas.h>

#include <immintrin.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <vector>

namespace {

using at::Tensor;

struct Shape {
  int64_t B, C, Cf, Co, H, W, k;
  int64_t tile_bytes;  // bytes of columns per tile
  int64_t min_pixels;  // pixels per tile at least
  int64_t r() const { return k / 2; }
  int64_t kk() const { return k * k; }
  int64_t HW() const { return H * W; }
  int64_t dy(int64_t o) const { return o / k - r(); }
  int64_t dx(int64_t o) const { return o % k - r(); }
  int64_t shift(int64_t o) const { return dy(o) * W + dx(o); }
  // pixels i in [lo, hi) of the image whose neighbour row at offset o is inside the image and whose
  // neighbour index i + shift lies in the image's memory (column wrap-around is masked by K = 0)
  void range(int64_t o, int64_t lo, int64_t hi, int64_t* from, int64_t* to) const {
    const int64_t sh = shift(o);
    *from = std::min(hi, std::max({lo, std::max<int64_t>(0, -dy(o)) * W, -sh}));
    *to = std::max(*from, std::min({hi, std::min(H, H - dy(o)) * W, HW() - sh}));
  }
};

// ---- element conversions: bfloat16 by bit operations the compiler vectorises (round to nearest even)

template <typename A, typename T>
inline A load(T v) {
  return static_cast<A>(v);
}
template <>
inline float load<float, c10::BFloat16>(c10::BFloat16 v) {
  return __builtin_bit_cast(float, static_cast<uint32_t>(v.x) << 16);
}
template <typename T, typename A>
inline T store(A v) {
  return static_cast<T>(v);
}
template <>
inline c10::BFloat16 store<c10::BFloat16, float>(float v) {
  const uint32_t bits = __builtin_bit_cast(uint32_t, v);
  const uint32_t rounded = bits + 0x7fffu + ((bits >> 16) & 1u);
  const uint16_t out = v != v ? uint16_t(0x7fc0) : static_cast<uint16_t>(rounded >> 16);
  return c10::BFloat16(out, c10::BFloat16::from_bits());
}

// exp(x) for x <= 0, vectorisable: 2^n * e^t with |t| <= ln2 / 2 and a degree-7 Taylor polynomial
// (relative error < 1e-7 before rounding). Below -87 it returns exp(-87), far under any kernel floor.
inline float exp_nonpositive(float x) {
  const float xc = x < -87.0f ? -87.0f : x;
  const float n = (xc * 1.44269504088896341f + 12582912.0f) - 12582912.0f;  // round to nearest (|n| < 2^22)
  float t = xc - n * 0.693145751953125f;
  t -= n * 1.42860682030941723212e-6f;
  float p = 1.0f / 5040.0f;
  p = p * t + 1.0f / 720.0f;
  p = p * t + 1.0f / 120.0f;
  p = p * t + 1.0f / 24.0f;
  p = p * t + 1.0f / 6.0f;
  p = p * t + 0.5f;
  p = p * t + 1.0f;
  p = p * t + 1.0f;
  const float scale = __builtin_bit_cast(float, (static_cast<int32_t>(n) + 127) << 23);
  return x != x ? x : p * scale;
}
inline double exp_nonpositive(double x) { return std::exp(x); }

// dst[i] = src[i] converted, i < n; one instruction per 16 values for bfloat16 where the CPU has it.
template <typename T, typename A>
inline void store_row(T* dst, const A* src, int64_t n) {
#pragma omp simd
  for (int64_t i = 0; i < n; ++i) dst[i] = store<T>(src[i]);
}
#ifdef __AVX512BF16__
template <>
inline void store_row<c10::BFloat16, float>(c10::BFloat16* dst, const float* src, int64_t n) {
  int64_t i = 0;
  for (; i + 16 <= n; i += 16) {
    const __m256bh v = _mm512_cvtneps_pbh(_mm512_loadu_ps(src + i));
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(dst + i), (__m256i)v);
  }
  for (; i < n; ++i) dst[i] = store<c10::BFloat16>(src[i]);
}
#endif

constexpr int64_t BLOCK = 512;  // pixels per block of the per-pixel loops (their rows stay in L1)

// Per-thread scratch buffers, kept from call to call (fresh large allocations cost page faults).
// Slots: 0-9 for the float compute type's buffers, 10-15 for buffers of the GEMM operand type.
enum Slot { kTmp, kTmpB, kOut, kDcols, kGw, kGx, kU, kDist, kUt, kAcc, kG = 10, kCols, kCols2, kObuf, kDcolsT, kGwTile };

template <typename V>
V* scratch(int slot, int64_t n) {
  thread_local std::vector<std::vector<V>> buffers(16);
  std::vector<V>& b = buffers[slot];
  if (static_cast<int64_t>(b.size()) < n) b.resize(n);
  return b.data();
}

// ---- tiles: rows [h0, h1) of image b, or whole images b .. b + images - 1

struct Tile {
  int64_t b, images, h0, h1;
  int64_t pixels(const Shape& s) const { return images * (h1 - h0) * s.W; }
};

// Pixels per tile: columns of about tile_bytes, but at least min_pixels, so that the weight (which each
// tile's GEMMs read again) is amortised over enough pixels when the channels are many.
std::vector<Tile> plan_tiles(const Shape& s, int64_t b0, int64_t b1, int64_t element_size) {
  const int64_t target = std::max(s.min_pixels, s.tile_bytes / (s.kk() * s.C * element_size));
  std::vector<Tile> tiles;
  if (s.HW() <= target) {
    const int64_t per_tile = target / s.HW();
    for (int64_t b = b0; b < b1; b += per_tile) tiles.push_back({b, std::min(per_tile, b1 - b), 0, s.H});
    return tiles;
  }
  const int64_t rows = std::max<int64_t>(1, target / s.W);
  for (int64_t b = b0; b < b1; ++b)
    for (int64_t h = 0; h < s.H; h += rows) tiles.push_back({b, 1, h, std::min(s.H, h + rows)});
  return tiles;
}

// Calls fn(image index b, first pixel lo, end hi, first column of the tile's buffers) per image of the tile.
template <typename Fn>
void for_images(const Shape& s, const Tile& t, Fn fn) {
  const int64_t n = (t.h1 - t.h0) * s.W;
  for (int64_t j = 0; j < t.images; ++j) fn(t.b + j, t.h0 * s.W, t.h1 * s.W, j * n);
}

// K maps of pixels [lo, hi) of image b (into K_all, (B, kk, HW)) from guidance f (B, Cf, HW), a block
// of pixels at a time: each guidance row is read once for all offsets.
template <typename X, typename A>
void kernels_range(const Shape& s, int64_t b, int64_t lo, int64_t hi, const X* f, A floor, A* K_all) {
  const int64_t HW = s.HW(), kk = s.kk();
  const X* fb = f + b * s.Cf * HW;
  A* D = scratch<A>(kDist, kk * BLOCK);
  std::vector<int64_t> from(kk), to(kk), column(BLOCK);
  for (int64_t i0 = lo; i0 < hi; i0 += BLOCK) {
    const int64_t i1 = std::min(hi, i0 + BLOCK), n = i1 - i0;
    std::fill(D, D + kk * BLOCK, A(0));
    for (int64_t o = 0; o < kk; ++o) s.range(o, i0, i1, &from[o], &to[o]);
    for (int64_t c = 0; c < s.Cf; ++c) {
      const X* fc = fb + c * HW;
      for (int64_t o = 0; o < kk; ++o) {
        if (o == kk / 2) continue;
        const int64_t sh = s.shift(o);
        A* d = D + o * BLOCK - i0;
#pragma omp simd
        for (int64_t i = from[o]; i < to[o]; ++i) {
          const A e = load<A>(fc[i + sh]) - load<A>(fc[i]);
          d[i] += e * e;
        }
      }
    }
    for (int64_t j = 0, w = i0 % s.W; j < n; ++j, w = (w + 1 == s.W ? 0 : w + 1)) column[j] = w;
    for (int64_t o = 0; o < kk; ++o) {
      A* K = K_all + (b * kk + o) * HW + i0;
      const A* d = D + o * BLOCK;
      const int64_t dx = s.dx(o), a = from[o] - i0, z = to[o] - i0;
#pragma omp simd
      for (int64_t j = 0; j < n; ++j) {
        const A v = exp_nonpositive(A(-0.5) * d[j]);
        const bool inside = j >= a && j < z && column[j] + dx >= 0 && column[j] + dx < s.W;
        K[j] = (inside && !(v < floor)) ? v : A(0);
      }
    }
  }
}

template <typename X, typename A>
void tile_kernels(const Shape& s, const Tile& t, const X* f, A floor, A* K_all) {
  for_images(s, t, [&](int64_t b, int64_t lo, int64_t hi, int64_t) { kernels_range<X, A>(s, b, lo, hi, f, floor, K_all); });
}

// ---- columns: row r = c*kk + o of a tile's weighted neighbour slices, K_o(p) x_c(p + s_o)

// dst[i] = K[i] x[i], i in [i0, i1).
template <typename X, typename A>
inline void scale_row(A* __restrict__ dst, const A* __restrict__ K, const X* __restrict__ x, int64_t i0, int64_t i1) {
#pragma omp simd
  for (int64_t i = i0; i < i1; ++i) dst[i] = K[i] * load<A>(x[i]);
}

// row (P values of the compute type A) for the tile's pixels; zero for padding rows r >= C*kk.
template <typename X, typename A>
void column_row(const Shape& s, const Tile& t, const X* x, const A* K_all, int64_t r, A* row) {
  const int64_t HW = s.HW(), kk = s.kk();
  if (r >= s.C * kk) {
    std::fill(row, row + t.pixels(s), A(0));
    return;
  }
  const int64_t c = r / kk, o = r % kk, sh = s.shift(o);
  for_images(s, t, [&](int64_t b, int64_t lo, int64_t hi, int64_t col0) {
    const A* K = K_all + (b * kk + o) * HW;
    const X* xc = x + (b * s.C + c) * HW + sh;
    A* dst = row + col0 - lo;
    int64_t from, to;
    s.range(o, lo, hi, &from, &to);
    std::fill(dst + lo, dst + from, A(0));
    scale_row<X, A>(dst, K, xc, from, to);
    std::fill(dst + to, dst + hi, A(0));
  });
}

// cols (rows, ld): the first `rows` column rows of the tile, columns [P, ld) zero.
template <typename X, typename T, typename A>
void tile_columns(const Shape& s, const Tile& t, const X* x, const A* K_all, int64_t rows, int64_t ld, T* cols) {
  const int64_t P = t.pixels(s);
  A* tmp = scratch<A>(kTmp, P);
  for (int64_t r = 0; r < rows; ++r) {
    T* dst = cols + r * ld;
    if constexpr (std::is_same_v<T, A>) {
      column_row(s, t, x, K_all, r, dst);
    } else {
      column_row(s, t, x, K_all, r, tmp);
      store_row(dst, tmp, P);
    }
    std::fill(dst + P, dst + ld, T(0));
  }
}

// ---- bfloat16 pairs for AMX ("VNNI" layout: a K x N matrix as [K/2][N][2])

inline uint32_t bf16_pair(c10::BFloat16 lo, c10::BFloat16 hi) {
  return static_cast<uint32_t>(lo.x) | (static_cast<uint32_t>(hi.x) << 16);
}

// dst[j] = (bf16(a[j]), bf16(b[j])), j < n.
inline void store_pairs(const float* a, const float* b, int64_t n, uint32_t* dst) {
  int64_t j = 0;
#ifdef __AVX512BF16__
  const __m512i interleave = _mm512_set_epi16(31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8, 23, 7, 22,
                                              6, 21, 5, 20, 4, 19, 3, 18, 2, 17, 1, 16, 0);
  for (; j + 16 <= n; j += 16) {  // words 0-15 from a, 16-31 from b, then interleaved
    const __m512bh v = _mm512_cvtne2ps_pbh(_mm512_loadu_ps(b + j), _mm512_loadu_ps(a + j));
    _mm512_storeu_si512(dst + j, _mm512_permutexvar_epi16(interleave, (__m512i)v));
  }
#endif
  for (; j < n; ++j) dst[j] = bf16_pair(store<c10::BFloat16>(a[j]), store<c10::BFloat16>(b[j]));
}

// colsV ((Kp/2) x P pairs): the tile's columns with rows paired, Kp = C*kk rounded up to even.
template <typename X>
void tile_columns_pairs(const Shape& s, const Tile& t, const X* x, const float* K_all, int64_t Kp, uint32_t* colsV) {
  const int64_t P = t.pixels(s);
  float* ta = scratch<float>(kTmp, P);
  float* tb = scratch<float>(kTmpB, P);
  for (int64_t q = 0; q < Kp / 2; ++q) {
    column_row(s, t, x, K_all, 2 * q, ta);
    column_row(s, t, x, K_all, 2 * q + 1, tb);
    store_pairs(ta, tb, P, colsV + q * P);
  }
}

// ---- NCHW tiles in and out

// The tile's pixels of NCHW `img` (B, Cs, HW) into a contiguous (Cs, P) matrix `m`.
template <typename T>
void gather_tile(const Shape& s, const Tile& t, const T* img, int64_t Cs, T* m) {
  const int64_t n = (t.h1 - t.h0) * s.W, P = t.pixels(s);
  for (int64_t j = 0; j < t.images; ++j)
    for (int64_t c = 0; c < Cs; ++c)
      std::memcpy(m + c * P + j * n, img + ((t.b + j) * Cs + c) * s.HW() + t.h0 * s.W, n * sizeof(T));
}

// img[b, c, tile pixels] = m[c, :] + bias[c] (bias may be null), m (Cs, P) of any type.
template <typename T, typename M>
void scatter_tile(const Shape& s, const Tile& t, const M* m, int64_t Cs, const T* bias, T* img) {
  using A = at::opmath_type<T>;
  const int64_t n = (t.h1 - t.h0) * s.W, P = t.pixels(s);
  for (int64_t j = 0; j < t.images; ++j) {
    for (int64_t c = 0; c < Cs; ++c) {
      T* d = img + ((t.b + j) * Cs + c) * s.HW() + t.h0 * s.W;
      const M* src = m + c * P + j * n;
      const A add = bias ? load<A>(bias[c]) : A(0);
#pragma omp simd
      for (int64_t i = 0; i < n; ++i) d[i] = store<T>(load<A>(src[i]) + add);
    }
  }
}

// gm (Cs, P) bf16 -> channel pairs ((Cs+1)/2, P) and pixel pairs ((P+1)/2, Cs), zero padded.
inline void pair_channels(const c10::BFloat16* gm, int64_t Cs, int64_t P, uint32_t* dst) {
  const c10::BFloat16 zero(0.0f);
  for (int64_t q = 0; q < (Cs + 1) / 2; ++q) {
    const c10::BFloat16* a = gm + 2 * q * P;
    const c10::BFloat16* b = 2 * q + 1 < Cs ? a + P : nullptr;
    uint32_t* d = dst + q * P;
    if (b) {
#pragma omp simd
      for (int64_t j = 0; j < P; ++j) d[j] = bf16_pair(a[j], b[j]);
    } else {
      for (int64_t j = 0; j < P; ++j) d[j] = bf16_pair(a[j], zero);
    }
  }
}

inline void pair_pixels(const c10::BFloat16* gm, int64_t Cs, int64_t P, uint32_t* dst) {
  // a transpose of the (Cs, P/2) matrix of 32-bit pixel pairs, in 16 x 16 blocks that stay in L1
  const int64_t Q = P / 2;
  for (int64_t q0 = 0; q0 < Q; q0 += 16) {
    for (int64_t c0 = 0; c0 < Cs; c0 += 16) {
      for (int64_t q = q0; q < std::min(Q, q0 + 16); ++q) {
        for (int64_t c = c0; c < std::min(Cs, c0 + 16); ++c) {
          uint32_t pair;  // two adjacent bfloat16 (rows of odd length leave it unaligned)
          std::memcpy(&pair, gm + c * P + 2 * q, sizeof(pair));
          dst[q * Cs + c] = pair;
        }
      }
    }
  }
  if (P % 2) {
    const c10::BFloat16 zero(0.0f);
    for (int64_t c = 0; c < Cs; ++c) dst[Q * Cs + c] = bf16_pair(gm[c * P + P - 1], zero);
  }
}

// Calls fn(X{}, T{}) with T the compute type (the weight's: the GEMMs and the output) and X the type
// of x and f (T, or float32 under a lower-precision T: converted as the columns are formed).
template <typename Fn>
void dispatch(at::ScalarType input, at::ScalarType compute, Fn fn) {
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, compute, "pac_cpu", [&] {
    if (input == compute) {
      fn(scalar_t{}, scalar_t{});
    } else {
      TORCH_CHECK(input == at::kFloat, "pac_cpu: x and f must have the weight's dtype or float32, got ", input);
      fn(float{}, scalar_t{});
    }
  });
}

// bfloat16 GEMMs go through cpublas::brgemm (oneDNN's AMX micro-kernels, float accumulation) where
// the CPU has AMX: 2-5x faster than at::mm at these shapes (few channels, a tile of pixels).
template <typename T>
bool use_amx() {
  if constexpr (std::is_same_v<T, c10::BFloat16>) {
    static const bool ok = at::native::cpublas::could_pack(at::kBFloat16);
    return ok;
  }
  return false;
}

constexpr int64_t GEMM_BLOCK_M = 64, GEMM_BLOCK_N = 256;  // brgemm call blocks

struct Needs {
  bool x, f, w;
};

// ---- forward

template <typename X, typename T>
struct Forward {
  using A = at::opmath_type<T>;
  const Shape& s;
  const X* x;
  const X* f;
  const Tensor& w;  // (Co, C*kk)
  const T* bias;
  A floor;
  A* K;
  T* out;
  Tensor wp;  // AMX: w with C*kk padded to even, bf16
  int64_t Kc() const { return s.C * s.kk(); }
  int64_t Kp() const { return (Kc() + 1) / 2 * 2; }

  void prepare() {
    if (use_amx<T>()) wp = at::constant_pad_nd(w, {0, Kp() - Kc()}).contiguous();
  }

  // one thread's tiles
  void run(const std::vector<Tile>& tiles, int64_t t0, int64_t t1) {
    for (int64_t ti = t0; ti < t1; ++ti) {
      const Tile& t = tiles[ti];
      const int64_t P = t.pixels(s);
      tile_kernels<X, A>(s, t, f, floor, K);
      if constexpr (std::is_same_v<T, c10::BFloat16>) {
        if (use_amx<T>()) {
          uint32_t* colsV = scratch<uint32_t>(0, Kp() / 2 * P);
          float* outF = scratch<float>(kOut, s.Co * P);
          tile_columns_pairs<X>(s, t, x, K, Kp(), colsV);
          const auto* B = reinterpret_cast<const c10::BFloat16*>(colsV);
          const auto* Am = wp.data_ptr<c10::BFloat16>();
          for (int64_t m0 = 0; m0 < s.Co; m0 += GEMM_BLOCK_M)
            for (int64_t n0 = 0; n0 < P; n0 += GEMM_BLOCK_N)
              at::native::cpublas::brgemm(std::min(GEMM_BLOCK_M, s.Co - m0), std::min(GEMM_BLOCK_N, P - n0), Kp(),
                                          Kp(), P, P, false, Am + m0 * Kp(), B + 2 * n0, outF + m0 * P + n0);
          scatter_tile<T, float>(s, t, outF, s.Co, bias, out);
          continue;
        }
      }
      Tensor cols_t = at::from_blob(scratch<T>(kCols, Kc() * P), {Kc(), P}, w.options());
      tile_columns<X, T, A>(s, t, x, K, Kc(), P, cols_t.data_ptr<T>());
      Tensor o = at::from_blob(scratch<T>(kObuf, s.Co * P), {s.Co, P}, w.options());
      at::mm_out(o, w, cols_t);  // into a contiguous buffer: strided outputs make oneDNN copy
      scatter_tile<T, T>(s, t, o.data_ptr<T>(), s.Co, bias, out);
    }
    if (use_amx<T>()) at::native::cpublas::brgemm_release();
  }
};

}  // namespace

// x (B, C, H, W), f (B, Cf, H, W) of one dtype (the weight's or float32); w (Co, C*k*k), bias (Co) or
// None, of the compute dtype; all contiguous. Returns out (B, Co, H, W) in the compute dtype and
// K (B, k*k, H, W) in its float type (float, or double for double).
std::vector<Tensor> pac_forward(const Tensor& x_in, const Tensor& f_in, const Tensor& w_in,
                                const c10::optional<Tensor>& bias_in, int64_t k, double floor, int64_t tile_bytes,
                                int64_t min_pixels) {
  // worker threads do not inherit grad mode: work on detached tensors (autograd is handled in Python)
  const Tensor x = x_in.detach(), f = f_in.detach(), w = w_in.detach();
  const Tensor bias = bias_in.has_value() ? bias_in->detach().contiguous() : Tensor();
  TORCH_CHECK(x.dim() == 4 && f.dim() == 4 && w.dim() == 2, "pac_forward: expected x, f (B, C, H, W) and w (Co, C*k*k)");
  TORCH_CHECK(x.is_contiguous() && f.is_contiguous() && w.is_contiguous(), "pac_forward: inputs must be contiguous");
  const Shape s{x.size(0), x.size(1), f.size(1), w.size(0), x.size(2), x.size(3), k, tile_bytes, min_pixels};
  TORCH_CHECK(w.size(1) == s.kk() * s.C, "pac_forward: w must have C*k*k columns");
  TORCH_CHECK(f.scalar_type() == x.scalar_type(), "pac_forward: x and f must have one dtype");
  Tensor out = at::empty({s.B, s.Co, s.H, s.W}, w.options());
  Tensor K = at::empty({s.B, s.kk(), s.H, s.W}, w.options().dtype(at::toOpMathType(w.scalar_type())));
  dispatch(x.scalar_type(), w.scalar_type(), [&](auto x_type, auto t_type) {
    using X = decltype(x_type);
    using T = decltype(t_type);
    using A = at::opmath_type<T>;
    Forward<X, T> fw{s, x.data_ptr<X>(), f.data_ptr<X>(), w, bias.defined() ? bias.data_ptr<T>() : nullptr,
                     A(floor), K.data_ptr<A>(), out.data_ptr<T>(), Tensor()};
    fw.prepare();
    const auto tiles = plan_tiles(s, 0, s.B, std::max<int64_t>(sizeof(T), 4));
    at::parallel_for(0, tiles.size(), 1, [&](int64_t t0, int64_t t1) { fw.run(tiles, t0, t1); });
  });
  return {out, K};
}

namespace {

// x-side gradients of one tile from dcols = W^T g (rows c*kk + o, row stride P; D float or the compute
// type): u_o(p) = K_o(p) sum_c dcols[c*kk + o, p] x_c(p + s_o) (dL/dK_o(p) times K_o(p), into U
// (images, kk, HW)) and gx_c(p + s_o) += K_o(p) dcols[c*kk + o, p] (into GX (images, C, HW) in float).
// U and GX hold the tile's images, starting at image t.b.
// The innermost loops, as functions of restrict pointers (inside the lambdas the compiler otherwise
// reloads captured pointers every iteration): u += d x and g += K d over pixels [i0, i1).
template <typename D, typename X, typename A>
inline void accumulate_ug(A* __restrict__ u, A* __restrict__ g, const A* __restrict__ K, const D* __restrict__ dc,
                          const X* __restrict__ xs, int64_t i0, int64_t i1) {
  if (u && g) {
#pragma omp simd
    for (int64_t i = i0; i < i1; ++i) {
      const A d = load<A>(dc[i]);
      u[i] += d * load<A>(xs[i]);
      g[i] += K[i] * d;
    }
  } else if (u) {
#pragma omp simd
    for (int64_t i = i0; i < i1; ++i) u[i] += load<A>(dc[i]) * load<A>(xs[i]);
  } else {
#pragma omp simd
    for (int64_t i = i0; i < i1; ++i) g[i] += K[i] * load<A>(dc[i]);
  }
}

template <typename X, typename D, typename A>
void tile_input_grads(const Shape& s, const Tile& t, const X* x, const A* K_all, const D* dcols, A* GX, A* U) {
  const int64_t HW = s.HW(), kk = s.kk(), P = t.pixels(s);
  for_images(s, t, [&](int64_t b, int64_t lo, int64_t hi, int64_t col0) {
    const X* xb = x + b * s.C * HW;
    for (int64_t o = 0; o < kk; ++o) {
      const A* K = K_all + (b * kk + o) * HW;
      int64_t from, to;
      s.range(o, lo, hi, &from, &to);
      const int64_t sh = s.shift(o);
      A* u = U ? U + ((b - t.b) * kk + o) * HW : nullptr;
      for (int64_t c = 0; c < s.C; ++c) {
        const D* dc = dcols + (c * kk + o) * P + col0 - lo;
        const X* xc = xb + c * HW + sh;
        A* g = GX ? GX + ((b - t.b) * s.C + c) * HW + sh : nullptr;
        accumulate_ug<D, X, A>(u, g, K, dc, xc, from, to);
      }
      if (u) {
#pragma omp simd
        for (int64_t i = from; i < to; ++i) u[i] *= K[i];
      }
    }
  });
}

// a[i] += w[i] (y[i] - z[i]), i in [i0, i1).
template <typename X, typename A>
inline void add_weighted_difference(A* __restrict__ a, const A* __restrict__ w, const X* __restrict__ y,
                                    const X* __restrict__ z, int64_t i0, int64_t i1) {
#pragma omp simd
  for (int64_t i = i0; i < i1; ++i) a[i] += w[i] * (load<A>(y[i]) - load<A>(z[i]));
}

// dL/df of image b from U (kk, HW) of that image: the pair (p, p + s_o) has one kernel, shared by
// K_o(p) and K_{kk-1-o}(p + s_o), so with ut = u_o(p) + u_{kk-1-o}(p + s_o):
// gf_c(p) = sum_o ut (f_c(p + s_o) - f_c(p)). A block of pixels at a time, each guidance row read once.
template <typename X, typename A>
void image_guidance_grad(const Shape& s, int64_t b, const X* f, const A* K_all, const A* U, X* gf) {
  const int64_t HW = s.HW(), kk = s.kk();
  const X* fb = f + b * s.Cf * HW;
  const A* Kb = K_all + b * kk * HW;
  X* gfb = gf + b * s.Cf * HW;
  A* UT = scratch<A>(kUt, kk * BLOCK);
  A* acc = scratch<A>(kAcc, BLOCK);
  std::vector<int64_t> from(kk), to(kk);
  for (int64_t i0 = 0; i0 < HW; i0 += BLOCK) {
    const int64_t i1 = std::min(HW, i0 + BLOCK);
    for (int64_t o = 0; o < kk; ++o) {
      s.range(o, i0, i1, &from[o], &to[o]);
      if (o == kk / 2) continue;
      const A* K = Kb + o * HW;
      const A* uo = U + o * HW;
      const A* um = U + (kk - 1 - o) * HW + s.shift(o);
      A* ut = UT + o * BLOCK - i0;
#pragma omp simd
      for (int64_t i = from[o]; i < to[o]; ++i) ut[i] = K[i] != A(0) ? uo[i] + um[i] : A(0);
    }
    for (int64_t c = 0; c < s.Cf; ++c) {
      const X* fc = fb + c * HW;
      A* a = acc - i0;
      std::fill(acc, acc + BLOCK, A(0));
      for (int64_t o = 0; o < kk; ++o) {
        if (o == kk / 2) continue;
        const int64_t sh = s.shift(o);
        const A* ut = UT + o * BLOCK - i0;
        add_weighted_difference<X, A>(a, ut, fc + sh, fc, from[o], to[o]);
      }
      store_row(gfb + c * HW + i0, acc, i1 - i0);
    }
  }
}

// ---- backward

// Backward over images [b0, b1) by one thread (so the gradient rows that tiles share are not
// contended): weight gradient into gw (Co, C*kk) (float), x gradient into gx, guidance gradient into gf.
template <typename X, typename T>
struct Backward {
  using A = at::opmath_type<T>;
  const Shape& s;
  const Tensor& g;  // (B, Co, H, W), compute type
  const X* x;
  const X* f;
  const Tensor& w;   // (Co, C*kk)
  const Tensor& wT;  // AMX: (Kp, Cop) = w^T padded to even sizes
  const A* K;
  Needs need;
  X* gx;
  X* gf;
  int64_t Kc() const { return s.C * s.kk(); }
  int64_t Kp() const { return (Kc() + 1) / 2 * 2; }
  int64_t Cop() const { return (s.Co + 1) / 2 * 2; }

  // The x gradient of the current tile's images, (images, C, HW) in float: gx itself where x is
  // float, else a scratch buffer converted into gx when the images are done.
  static constexpr bool direct_gx = std::is_same_v<X, A>;
  A* GX = nullptr;
  A* U = nullptr;   // u of the current tile's images, (images, kk, HW)
  T* gm = nullptr;  // g of the current tile, (Co, P)
  float* gwF = nullptr;  // AMX: the weight gradient transposed, (Kp, Co)
  bool first = true;

  // The weight gradient transposed, (Kc, Co), runs faster with few output channels (measured: 1.5x
  // at Co = 16, equal from Co = 64); it is transposed back once at the end.
  bool transposed_gw() const { return s.Co <= 32; }

  // gw (Co, Kc), or gwT (Kc, Co) under transposed_gw(), += g cols^T (float sums).
  void weight_grad_mm(const Tile& t, const Tensor& gt, Tensor& acc) {
    const int64_t P = t.pixels(s);
    Tensor cols_t = at::from_blob(scratch<T>(kCols, Kc() * P), {Kc(), P}, w.options());
    tile_columns<X, T, A>(s, t, x, K, Kc(), P, cols_t.data_ptr<T>());
    const bool tr = transposed_gw();
    const Tensor a = tr ? cols_t : gt, b = tr ? gt.t() : cols_t.t();
    if constexpr (std::is_same_v<T, A>) {
      if (first) at::mm_out(acc, a, b);
      else acc.addmm_(a, b);
    } else {  // a low-precision GEMM per tile, summed in float
      Tensor part = at::from_blob(scratch<T>(kGwTile, s.Co * Kc()), acc.sizes(), w.options());
      at::mm_out(part, a, b);
      if (first) acc.copy_(part);
      else acc.add_(part);
    }
  }

  // AMX: gwF (Kp, Co) += cols (Kp, Pp) @ g^T, with g's pixels paired.
  void weight_grad_amx(const Tile& t) {
    const int64_t P = t.pixels(s), Pp = (P + 1) / 2 * 2;
    T* colsT = scratch<T>(kCols2, Kp() * Pp);
    tile_columns<X, T, A>(s, t, x, K, Kp(), Pp, colsT);
    uint32_t* gpairs = scratch<uint32_t>(1, Pp / 2 * s.Co);
    pair_pixels(reinterpret_cast<const c10::BFloat16*>(gm), s.Co, P, gpairs);
    const auto* B = reinterpret_cast<const c10::BFloat16*>(gpairs);
    const auto* Am = reinterpret_cast<const c10::BFloat16*>(colsT);
    for (int64_t m0 = 0; m0 < Kp(); m0 += GEMM_BLOCK_M)
      at::native::cpublas::brgemm(std::min(GEMM_BLOCK_M, Kp() - m0), s.Co, Pp, Pp, s.Co, s.Co, !first,
                                  Am + m0 * Pp, B, gwF + m0 * s.Co);
  }

  // AMX: dcolsF (Kp, P) = w^T g, with g's channels paired.
  float* input_side_amx(const Tile& t) {
    const int64_t P = t.pixels(s);
    float* dcolsF = scratch<float>(kDcols, Kp() * P);
    uint32_t* gpairs = scratch<uint32_t>(1, Cop() / 2 * P);
    pair_channels(reinterpret_cast<const c10::BFloat16*>(gm), s.Co, P, gpairs);
    const auto* B = reinterpret_cast<const c10::BFloat16*>(gpairs);
    const auto* Am = wT.data_ptr<c10::BFloat16>();
    for (int64_t m0 = 0; m0 < Kp(); m0 += GEMM_BLOCK_M)
      for (int64_t n0 = 0; n0 < P; n0 += GEMM_BLOCK_N)
        at::native::cpublas::brgemm(std::min(GEMM_BLOCK_M, Kp() - m0), std::min(GEMM_BLOCK_N, P - n0), Cop(), Cop(),
                                    P, P, false, Am + m0 * Cop(), B + 2 * n0, dcolsF + m0 * P + n0);
    return dcolsF;
  }

  void finish_images(const Tile& t) {
    const int64_t HW = s.HW(), kk = s.kk();
    for (int64_t j = 0; j < t.images; ++j) {
      const int64_t b = t.b + j;
      if (need.x && !direct_gx) store_row(gx + b * s.C * HW, GX + j * s.C * HW, s.C * HW);
      if (need.f) image_guidance_grad<X, A>(s, b, f, K, U + j * kk * HW, gf);
    }
  }

  void run(int64_t b0, int64_t b1, Tensor gw) {
    const auto tiles = plan_tiles(s, b0, b1, std::max<int64_t>(sizeof(T), 4));
    if (tiles.empty()) return;
    const bool amx = use_amx<T>();
    const int64_t images = tiles.front().images, HW = s.HW();
    U = scratch<A>(kU, need.f ? images * s.kk() * HW : 0);
    A* gx_scratch = direct_gx ? nullptr : scratch<A>(kGx, need.x ? images * s.C * HW : 0);
    if (amx && need.w) gwF = scratch<float>(kGw, Kp() * s.Co);
    Tensor gw_acc = gw;  // the mm path's weight-gradient sum, (Co, Kc) or transposed
    if (!amx && need.w && transposed_gw())
      gw_acc = at::from_blob(scratch<A>(kGw, Kc() * s.Co), {Kc(), s.Co}, gw.options());
    for (const Tile& t : tiles) {
      const int64_t P = t.pixels(s);
      gm = scratch<T>(kG, s.Co * P);
      gather_tile<T>(s, t, g.data_ptr<T>(), s.Co, gm);
      if constexpr (direct_gx) {
        GX = need.x ? reinterpret_cast<A*>(gx) + t.b * s.C * HW : nullptr;
      } else {
        GX = gx_scratch;
      }
      if (t.h0 == 0) {  // a tile starting new images: clear their accumulators
        if (need.x) std::fill(GX, GX + t.images * s.C * HW, A(0));
        if (need.f) std::fill(U, U + t.images * s.kk() * HW, A(0));
      }
      Tensor gt = at::from_blob(gm, {s.Co, P}, w.options());
      if (need.w) {
        if (amx) weight_grad_amx(t);
        else weight_grad_mm(t, gt, gw_acc);
        first = false;
      }
      if (!(need.x || need.f)) continue;
      A* gxa = need.x ? GX : nullptr;
      A* ua = need.f ? U : nullptr;
      if (amx) {
        tile_input_grads<X, float, A>(s, t, x, K, input_side_amx(t), gxa, ua);
      } else {
        Tensor dcols_t = at::from_blob(scratch<T>(kDcolsT, Kc() * P), {Kc(), P}, w.options());
        at::mm_out(dcols_t, w.t(), gt);
        tile_input_grads<X, T, A>(s, t, x, K, dcols_t.data_ptr<T>(), gxa, ua);
      }
      if (t.h1 == s.H) finish_images(t);
    }
    if (amx) {
      at::native::cpublas::brgemm_release();
      if (need.w) gw.copy_(at::from_blob(gwF, {Kp(), s.Co}, at::kFloat).narrow(0, 0, Kc()).t());
    } else if (need.w && transposed_gw()) {
      gw.copy_(gw_acc.t());
    }
  }
};

}  // namespace

// Gradients of pac_forward. g (B, Co, H, W) contiguous, of the compute dtype; K from pac_forward.
// Returns [grad_x (B, C, H, W) and grad_f (B, Cf, H, W) in x's dtype, grad_w (Co, C*k*k) in K's
// dtype]; undefined where not needed.
std::vector<Tensor> pac_backward(const Tensor& g_in, const Tensor& x_in, const Tensor& f_in, const Tensor& w_in,
                                 const Tensor& K_in, int64_t k, bool need_x, bool need_f, bool need_w,
                                 int64_t tile_bytes, int64_t min_pixels) {
  const Tensor g = g_in.detach(), x = x_in.detach(), f = f_in.detach(), w = w_in.detach(), K = K_in.detach();
  TORCH_CHECK(g.is_contiguous() && x.is_contiguous() && f.is_contiguous() && w.is_contiguous() && K.is_contiguous(),
              "pac_backward: inputs must be contiguous");
  const Shape s{x.size(0), x.size(1), f.size(1), w.size(0), x.size(2), x.size(3), k, tile_bytes, min_pixels};
  TORCH_CHECK(g.scalar_type() == w.scalar_type() && g.size(1) == s.Co,
              "pac_backward: g must be (B, Co, H, W) of the weight's dtype");
  const Needs need{need_x, need_f, need_w};
  Tensor gx = need_x ? at::empty_like(x) : Tensor();
  Tensor gf = need_f ? at::empty_like(f) : Tensor();
  const int64_t threads = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), s.B));
  Tensor gw_threads = need_w ? at::empty({threads, s.Co, s.kk() * s.C}, K.options()) : Tensor();
  dispatch(x.scalar_type(), w.scalar_type(), [&](auto x_type, auto t_type) {
    using X = decltype(x_type);
    using T = decltype(t_type);
    Tensor wT;
    if (use_amx<T>()) {
      const int64_t Kc = s.C * s.kk();
      wT = at::constant_pad_nd(w.t(), {0, s.Co % 2, 0, Kc % 2}).contiguous();
    }
    // images split evenly over the threads: each thread owns whole images
    at::parallel_for(0, threads, 1, [&](int64_t t0, int64_t t1) {
      for (int64_t ti = t0; ti < t1; ++ti) {
        Backward<X, T> bw{s, g, x.data_ptr<X>(), f.data_ptr<X>(), w, wT, K.data_ptr<at::opmath_type<T>>(), need,
                          need_x ? gx.data_ptr<X>() : nullptr, need_f ? gf.data_ptr<X>() : nullptr};
        bw.run(s.B * ti / threads, s.B * (ti + 1) / threads, need_w ? gw_threads[ti] : Tensor());
      }
    });
  });
  Tensor gw = !need_w ? Tensor() : threads == 1 ? gw_threads[0] : gw_threads.sum(0);
  return {gx, gf, gw};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &pac_forward, "PAC forward (fused tiles)");
  m.def("backward", &pac_backward, "PAC backward (fused tiles)");
}
