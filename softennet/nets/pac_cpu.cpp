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
// its "columns" (the k*k weighted neighbour slices, C*k*k x P for P pixels, row c*k*k + o) fit a core's L2 cache; one
// GEMM per tile applies the weight. Nothing k*k times the activation's size ever goes to memory. In
// a flattened image, the neighbour at offset o is pixel i + shift_o; every loop runs along pixels,
// contiguous in NCHW, so it vectorises, and K = 0 masks the neighbours that wrap across a row end.
#include <torch/extension.h>

#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>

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
  std::vector<A> D(kk * BLOCK);
  std::vector<int64_t> from(kk), to(kk), column(BLOCK);
  for (int64_t i0 = lo; i0 < hi; i0 += BLOCK) {
    const int64_t i1 = std::min(hi, i0 + BLOCK), n = i1 - i0;
    std::fill(D.begin(), D.end(), A(0));
    for (int64_t o = 0; o < kk; ++o) s.range(o, i0, i1, &from[o], &to[o]);
    for (int64_t c = 0; c < s.Cf; ++c) {
      const X* fc = fb + c * HW;
      for (int64_t o = 0; o < kk; ++o) {
        if (o == kk / 2) continue;
        const int64_t sh = s.shift(o);
        A* d = D.data() + o * BLOCK - i0;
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
      const A* d = D.data() + o * BLOCK;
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

// cols (C*kk, P): cols[c*kk + o, p] = K_o(p) x_c(p + s_o) for the tile's pixels p (row stride P).
template <typename X, typename T, typename A>
void tile_columns(const Shape& s, const Tile& t, const X* x, const A* K_all, T* cols) {
  const int64_t HW = s.HW(), kk = s.kk(), P = t.pixels(s);
  std::vector<A> row(std::is_same_v<T, A> ? 0 : (t.h1 - t.h0) * s.W);
  for_images(s, t, [&](int64_t b, int64_t lo, int64_t hi, int64_t col0) {
    const X* xb = x + b * s.C * HW;
    for (int64_t o = 0; o < kk; ++o) {
      const A* K = K_all + (b * kk + o) * HW;
      int64_t from, to;
      s.range(o, lo, hi, &from, &to);
      const int64_t sh = s.shift(o);
      for (int64_t c = 0; c < s.C; ++c) {
        T* dst = cols + (c * kk + o) * P + col0 - lo;
        const X* xc = xb + c * HW + sh;
        std::fill(dst + lo, dst + from, T(0));
        if constexpr (std::is_same_v<T, A>) {
#pragma omp simd
          for (int64_t i = from; i < to; ++i) dst[i] = K[i] * load<A>(xc[i]);
        } else {  // in float, then converted in one pass
          A* tmp = row.data() - from;
#pragma omp simd
          for (int64_t i = from; i < to; ++i) tmp[i] = K[i] * load<A>(xc[i]);
          store_row(dst + from, row.data(), to - from);
        }
        std::fill(dst + to, dst + hi, T(0));
      }
    }
  });
}

// The tile's pixels of NCHW `img` (B, Cs, HW) into a contiguous (Cs, P) matrix `m`.
template <typename T>
void gather_tile(const Shape& s, const Tile& t, const T* img, int64_t Cs, T* m) {
  const int64_t n = (t.h1 - t.h0) * s.W, P = t.pixels(s);
  for (int64_t j = 0; j < t.images; ++j)
    for (int64_t c = 0; c < Cs; ++c)
      std::memcpy(m + c * P + j * n, img + ((t.b + j) * Cs + c) * s.HW() + t.h0 * s.W, n * sizeof(T));
}

// The reverse, adding bias[c] (if given): img[b, c, tile pixels] = m[c, :] + bias[c].
template <typename T>
void scatter_tile(const Shape& s, const Tile& t, const T* m, int64_t Cs, const T* bias, T* img) {
  using A = at::opmath_type<T>;
  const int64_t n = (t.h1 - t.h0) * s.W, P = t.pixels(s);
  for (int64_t j = 0; j < t.images; ++j) {
    for (int64_t c = 0; c < Cs; ++c) {
      T* d = img + ((t.b + j) * Cs + c) * s.HW() + t.h0 * s.W;
      const T* src = m + c * P + j * n;
      if (bias == nullptr) {
        std::memcpy(d, src, n * sizeof(T));
        continue;
      }
      const A add = load<A>(bias[c]);
#pragma omp simd
      for (int64_t i = 0; i < n; ++i) d[i] = store<T>(load<A>(src[i]) + add);
    }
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
    using scalar_t = decltype(t_type);
    using A = at::opmath_type<scalar_t>;
    const auto tiles = plan_tiles(s, 0, s.B, sizeof(scalar_t));
    at::parallel_for(0, tiles.size(), 1, [&](int64_t t0, int64_t t1) {
      Tensor cols, obuf;
      for (int64_t ti = t0; ti < t1; ++ti) {
        const Tile& t = tiles[ti];
        const int64_t P = t.pixels(s);
        if (!cols.defined() || cols.numel() < s.kk() * s.C * P) {
          cols = at::empty({s.kk() * s.C * P}, w.options());
          obuf = at::empty({s.Co, P}, w.options());
        }
        tile_kernels<X, A>(s, t, f.data_ptr<X>(), A(floor), K.data_ptr<A>());
        Tensor cols_t = cols.narrow(0, 0, s.kk() * s.C * P).view({s.kk() * s.C, P});
        tile_columns<X, scalar_t, A>(s, t, x.data_ptr<X>(), K.data_ptr<A>(), cols_t.data_ptr<scalar_t>());
        Tensor o = obuf.view({-1}).narrow(0, 0, s.Co * P).view({s.Co, P});
        at::mm_out(o, w, cols_t);  // into a contiguous buffer: strided outputs make oneDNN copy
        scatter_tile<scalar_t>(s, t, o.data_ptr<scalar_t>(), s.Co, bias.defined() ? bias.data_ptr<scalar_t>() : nullptr,
                               out.data_ptr<scalar_t>());
      }
    });
  });
  return {out, K};
}

namespace {

struct Needs {
  bool x, f, w;
};

// x-side gradients of one tile from dcols = W^T g (C*kk, P): u_o(p) = K_o(p) sum_c dcols[c*kk + o, p] x_c(p + s_o)
// (dL/dK_o(p) times K_o(p), into U (images, kk, HW)) and gx_c(p + s_o) += K_o(p) dcols[c*kk + o, p]
// (into GX (images, C, HW) in float). U and GX hold the tile's images, starting at image t.b.
template <typename X, typename T, typename A>
void tile_input_grads(const Shape& s, const Tile& t, const X* x, const A* K_all, const T* dcols, A* GX, A* U) {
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
        const T* dc = dcols + (c * kk + o) * P + col0 - lo;
        const X* xc = xb + c * HW + sh;
        A* g = GX ? GX + ((b - t.b) * s.C + c) * HW + sh : nullptr;
        if (u && g) {
#pragma omp simd
          for (int64_t i = from; i < to; ++i) {
            const A d = load<A>(dc[i]);
            u[i] += d * load<A>(xc[i]);
            g[i] += K[i] * d;
          }
        } else if (u) {
#pragma omp simd
          for (int64_t i = from; i < to; ++i) u[i] += load<A>(dc[i]) * load<A>(xc[i]);
        } else {
#pragma omp simd
          for (int64_t i = from; i < to; ++i) g[i] += K[i] * load<A>(dc[i]);
        }
      }
      if (u) {
#pragma omp simd
        for (int64_t i = from; i < to; ++i) u[i] *= K[i];
      }
    }
  });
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
  std::vector<A> UT(kk * BLOCK), acc(BLOCK);
  std::vector<int64_t> from(kk), to(kk);
  for (int64_t i0 = 0; i0 < HW; i0 += BLOCK) {
    const int64_t i1 = std::min(HW, i0 + BLOCK);
    for (int64_t o = 0; o < kk; ++o) {
      s.range(o, i0, i1, &from[o], &to[o]);
      if (o == kk / 2) continue;
      const A* K = Kb + o * HW;
      const A* uo = U + o * HW;
      const A* um = U + (kk - 1 - o) * HW + s.shift(o);
      A* ut = UT.data() + o * BLOCK - i0;
#pragma omp simd
      for (int64_t i = from[o]; i < to[o]; ++i) ut[i] = K[i] != A(0) ? uo[i] + um[i] : A(0);
    }
    for (int64_t c = 0; c < s.Cf; ++c) {
      const X* fc = fb + c * HW;
      A* a = acc.data() - i0;
      std::fill(acc.begin(), acc.end(), A(0));
      for (int64_t o = 0; o < kk; ++o) {
        if (o == kk / 2) continue;
        const int64_t sh = s.shift(o);
        const A* ut = UT.data() + o * BLOCK - i0;
#pragma omp simd
        for (int64_t i = from[o]; i < to[o]; ++i) a[i] += ut[i] * (load<A>(fc[i + sh]) - load<A>(fc[i]));
      }
      store_row(gfb + c * HW + i0, acc.data(), i1 - i0);
    }
  }
}

// Backward over images [b0, b1) (one thread, so the gradient rows that tiles share are not contended).
template <typename X, typename T>
void backward_images(const Shape& s, int64_t b0, int64_t b1, const Tensor& g, const Tensor& x, const Tensor& f,
                     const Tensor& w, const Tensor& K, Needs need, Tensor gw, Tensor gx, Tensor gf) {
  using A = at::opmath_type<T>;
  const int64_t kk = s.kk(), C = s.C, HW = s.HW();
  const auto tiles = plan_tiles(s, b0, b1, sizeof(T));
  const A* Kp = K.data_ptr<A>();
  const int64_t max_images = tiles.empty() ? 1 : tiles.front().images;
  const int64_t max_pixels = tiles.empty() ? 1 : tiles.front().pixels(s);
  const auto opts = w.options();
  Tensor cols = at::empty({kk * C, max_pixels}, opts), dcols = at::empty({kk * C, max_pixels}, opts);
  Tensor gbuf = at::empty({s.Co, max_pixels}, opts);
  Tensor gw_tile = (need.w && !std::is_same<T, A>::value) ? at::empty({s.Co, kk * C}, opts) : Tensor();
  bool first = true;  // gw is written by the first tile's GEMM, then accumulated
  std::vector<A> GX(need.x ? max_images * C * HW : 0), U(need.f ? max_images * kk * HW : 0);
  for (const Tile& t : tiles) {
    const int64_t P = t.pixels(s);
    Tensor gt = gbuf.view({-1}).narrow(0, 0, s.Co * P).view({s.Co, P});
    gather_tile<T>(s, t, g.data_ptr<T>(), s.Co, gt.data_ptr<T>());
    Tensor cols_t = cols.narrow(1, 0, P), dcols_t = dcols.narrow(1, 0, P);
    if (P < max_pixels) {  // a shorter last tile: keep the buffers' row stride equal to P
      cols_t = cols.view({-1}).narrow(0, 0, kk * C * P).view({kk * C, P});
      dcols_t = dcols.view({-1}).narrow(0, 0, kk * C * P).view({kk * C, P});
    }
    if (t.h0 == 0) {  // a tile starting new images: clear their accumulators
      std::fill(GX.begin(), GX.end(), A(0));
      std::fill(U.begin(), U.end(), A(0));
    }
    if (need.w) {
      tile_columns<X, T, A>(s, t, x.data_ptr<X>(), Kp, cols_t.data_ptr<T>());
      if (std::is_same<T, A>::value) {
        if (first) at::mm_out(gw, gt, cols_t.t());
        else gw.addmm_(gt, cols_t.t());
      } else {  // a low-precision GEMM per tile, summed in float
        at::mm_out(gw_tile, gt, cols_t.t());
        if (first) gw.copy_(gw_tile);
        else gw.add_(gw_tile);
      }
      first = false;
    }
    if (!(need.x || need.f)) continue;
    at::mm_out(dcols_t, w.t(), gt);
    tile_input_grads<X, T, A>(s, t, x.data_ptr<X>(), Kp, dcols_t.data_ptr<T>(), need.x ? GX.data() : nullptr,
                           need.f ? U.data() : nullptr);
    if (t.h1 < s.H) continue;  // the image is not finished
    for (int64_t j = 0; j < t.images; ++j) {
      const int64_t b = t.b + j;
      if (need.x) store_row(gx.data_ptr<X>() + b * C * HW, GX.data() + j * C * HW, C * HW);
      if (need.f) image_guidance_grad<X, A>(s, b, f.data_ptr<X>(), Kp, U.data() + j * kk * HW, gf.data_ptr<X>());
    }
  }
}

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
    using scalar_t = decltype(t_type);
    // images split evenly over the threads: each thread owns whole images
    at::parallel_for(0, threads, 1, [&](int64_t t0, int64_t t1) {
      for (int64_t ti = t0; ti < t1; ++ti) {
        const int64_t b0 = s.B * ti / threads, b1 = s.B * (ti + 1) / threads;
        backward_images<X, scalar_t>(s, b0, b1, g, x, f, w, K, need, need_w ? gw_threads[ti] : Tensor(), gx, gf);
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
