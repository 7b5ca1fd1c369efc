// Fused CPU kernel for pixel-adaptive convolution (PAC), built on first use by softennet/nets/pac_cpu.py.
//
//   out_i = sum_o K_o(i) W_o x(i + s_o) + b,   K_o(i) = exp(-0.5 |f(i + s_o) - f(i)|^2)  (0 below `floor`)
//
// over the k*k offsets s_o (offset-major, o = dy * k + dx, s_o = (dy - r, dx - r), r = k / 2), zero padding.
// Everything is NCHW: x (B, C, H, W), f (B, Cf, H, W), out (B, Co, H, W); the weight is "wm"
// (k*k*C, Co), row o*C + c = W[:, c, dy, dx]; the kernel maps K (B, k*k, H, W) are kept for the backward
// and are 0 where the neighbour lies outside the image.
//
// Work goes tile by tile (a block of rows of one image, or several whole small images), sized so that
// its "columns" (the k*k weighted neighbour slices, k*k*C x P for P pixels) fit a core's L2 cache; one
// GEMM per tile applies the weight. Nothing k*k times the activation's size ever goes to memory. In
// a flattened image, the neighbour at offset o is pixel i + shift_o; every loop runs along pixels,
// contiguous in NCHW, so it vectorises, and K = 0 masks the neighbours that wrap across a row end.
#include <torch/extension.h>

#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <vector>

namespace {

using at::Tensor;

struct Shape {
  int64_t B, C, Cf, Co, H, W, k;
  int64_t tile_bytes;  // bytes of columns per tile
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
  const uint32_t bits = static_cast<uint32_t>(v.x) << 16;
  float out;
  std::memcpy(&out, &bits, sizeof(out));
  return out;
}
template <typename T, typename A>
inline T store(A v) {
  return static_cast<T>(v);
}
template <>
inline c10::BFloat16 store<c10::BFloat16, float>(float v) {
  uint32_t bits;
  std::memcpy(&bits, &v, sizeof(bits));
  const uint32_t rounded = bits + 0x7fffu + ((bits >> 16) & 1u);
  const uint16_t out = v != v ? uint16_t(0x7fc0) : static_cast<uint16_t>(rounded >> 16);
  return c10::BFloat16(out, c10::BFloat16::from_bits());
}

// exp(x) for x <= 0, vectorisable: 2^n * e^t with |t| <= ln2 / 2 and a degree-7 Taylor polynomial
// (relative error < 1e-7 before rounding). Below -87 it returns exp(-87), far under any kernel floor.
inline float exp_nonpositive(float x) {
  const float xc = x < -87.0f ? -87.0f : x;
  const float n = std::floor(xc * 1.44269504088896341f + 0.5f);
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
  const int32_t bits = (static_cast<int32_t>(n) + 127) << 23;
  float scale;
  std::memcpy(&scale, &bits, sizeof(scale));
  return x != x ? x : p * scale;
}
inline double exp_nonpositive(double x) { return std::exp(x); }

// ---- tiles: rows [h0, h1) of image b, or whole images b .. b + images - 1

struct Tile {
  int64_t b, images, h0, h1;
  int64_t pixels(const Shape& s) const { return images * (h1 - h0) * s.W; }
};

std::vector<Tile> plan_tiles(const Shape& s, int64_t b0, int64_t b1, int64_t element_size) {
  const int64_t target = std::max<int64_t>(1, s.tile_bytes / (s.kk() * s.C * element_size));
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

// K maps of the tile's pixels (into K_all, (B, kk, HW)) from guidance f (B, Cf, HW).
template <typename T, typename A>
void tile_kernels(const Shape& s, const Tile& t, const T* f, A floor, A* K_all) {
  const int64_t HW = s.HW(), kk = s.kk();
  for_images(s, t, [&](int64_t b, int64_t lo, int64_t hi, int64_t) {
    const T* fb = f + b * s.Cf * HW;
    for (int64_t o = 0; o < kk; ++o) {
      A* K = K_all + (b * kk + o) * HW;
      int64_t from, to;
      s.range(o, lo, hi, &from, &to);
      std::fill(K + lo, K + hi, A(0));
      if (o == kk / 2) {
        std::fill(K + lo, K + hi, A(1));
        continue;
      }
      const int64_t sh = s.shift(o);
      for (int64_t c = 0; c < s.Cf; ++c) {
        const T* fc = fb + c * HW;
#pragma omp simd
        for (int64_t i = from; i < to; ++i) {
          const A e = load<A>(fc[i + sh]) - load<A>(fc[i]);
          K[i] += e * e;
        }
      }
      const int64_t dx = s.dx(o);
      for (int64_t h = from / s.W; h * s.W < to; ++h) {
        A* Kr = K + h * s.W;
#pragma omp simd
        for (int64_t w = 0; w < s.W; ++w) {
          const A v = exp_nonpositive(A(-0.5) * Kr[w]);
          const bool inside = w + dx >= 0 && w + dx < s.W && h * s.W + w >= from && h * s.W + w < to;
          Kr[w] = (inside && !(v < floor)) ? v : A(0);
        }
      }
    }
  });
}

// cols (kk*C, P): cols[o*C + c, p] = K_o(p) x_c(p + s_o) for the tile's pixels p (row stride P).
template <typename T, typename A>
void tile_columns(const Shape& s, const Tile& t, const T* x, const A* K_all, T* cols) {
  const int64_t HW = s.HW(), kk = s.kk(), P = t.pixels(s);
  for_images(s, t, [&](int64_t b, int64_t lo, int64_t hi, int64_t col0) {
    const T* xb = x + b * s.C * HW;
    for (int64_t o = 0; o < kk; ++o) {
      const A* K = K_all + (b * kk + o) * HW;
      int64_t from, to;
      s.range(o, lo, hi, &from, &to);
      const int64_t sh = s.shift(o);
      for (int64_t c = 0; c < s.C; ++c) {
        T* dst = cols + (o * s.C + c) * P + col0 - lo;
        const T* xc = xb + c * HW + sh;
        std::fill(dst + lo, dst + from, T(0));
#pragma omp simd
        for (int64_t i = from; i < to; ++i) dst[i] = store<T>(K[i] * load<A>(xc[i]));
        std::fill(dst + to, dst + hi, T(0));
      }
    }
  });
}

// The tile's pixels of NCHW `img` (B, Cs, HW) as a (Cs, P) matrix: a view for a block of rows, a
// gathered copy into `buf` for several images.
Tensor tile_matrix(const Shape& s, const Tile& t, const Tensor& img, Tensor& buf) {
  const int64_t Cs = img.size(1), n = (t.h1 - t.h0) * s.W;
  if (t.images == 1) return img[t.b].view({Cs, s.HW()}).narrow(1, t.h0 * s.W, n);
  Tensor m = buf.narrow(1, 0, t.images * n);
  for (int64_t j = 0; j < t.images; ++j) m.narrow(1, j * n, n).copy_(img[t.b + j].view({Cs, s.HW()}));
  return m;
}

void scatter_tile_matrix(const Shape& s, const Tile& t, const Tensor& m, Tensor& img) {
  if (t.images == 1) return;  // written in place
  const int64_t Cs = img.size(1);
  for (int64_t j = 0; j < t.images; ++j) img[t.b + j].view({Cs, s.HW()}).copy_(m.narrow(1, j * s.HW(), s.HW()));
}

}  // namespace

// x (B, C, H, W), f (B, Cf, H, W), wm (k*k*C, Co), bias (Co) or None; contiguous, of one dtype.
// Returns out (B, Co, H, W) in x's dtype and K (B, k*k, H, W) in the compute type (float or double).
std::vector<Tensor> pac_forward(const Tensor& x_in, const Tensor& f_in, const Tensor& wm_in,
                                const c10::optional<Tensor>& bias_in, int64_t k, double floor, int64_t tile_bytes) {
  // worker threads do not inherit grad mode: work on detached tensors (autograd is handled in Python)
  const Tensor x = x_in.detach(), f = f_in.detach(), wm = wm_in.detach();
  const Tensor bias = bias_in.has_value() ? bias_in->detach() : Tensor();
  TORCH_CHECK(x.dim() == 4 && f.dim() == 4 && wm.dim() == 2, "pac_forward: expected x, f (B, C, H, W) and wm (k*k*C, Co)");
  TORCH_CHECK(x.is_contiguous() && f.is_contiguous() && wm.is_contiguous(), "pac_forward: inputs must be contiguous");
  const Shape s{x.size(0), x.size(1), f.size(1), wm.size(1), x.size(2), x.size(3), k, tile_bytes};
  TORCH_CHECK(wm.size(0) == s.kk() * s.C, "pac_forward: wm must have k*k*C rows");
  Tensor out = at::empty({s.B, s.Co, s.H, s.W}, x.options());
  Tensor K = at::empty({s.B, s.kk(), s.H, s.W}, x.options().dtype(at::toOpMathType(x.scalar_type())));
  const Tensor wmT = wm.t();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, x.scalar_type(), "pac_forward", [&] {
    using A = at::opmath_type<scalar_t>;
    const auto tiles = plan_tiles(s, 0, s.B, sizeof(scalar_t));
    at::parallel_for(0, tiles.size(), 1, [&](int64_t t0, int64_t t1) {
      Tensor cols, obuf;
      for (int64_t ti = t0; ti < t1; ++ti) {
        const Tile& t = tiles[ti];
        const int64_t P = t.pixels(s);
        if (!cols.defined() || cols.numel() < s.kk() * s.C * P) {
          cols = at::empty({s.kk() * s.C * P}, x.options());
          obuf = at::empty({s.Co, P}, x.options());
        }
        tile_kernels<scalar_t, A>(s, t, f.data_ptr<scalar_t>(), A(floor), K.data_ptr<A>());
        Tensor cols_t = cols.narrow(0, 0, s.kk() * s.C * P).view({s.kk() * s.C, P});
        tile_columns<scalar_t, A>(s, t, x.data_ptr<scalar_t>(), K.data_ptr<A>(), cols_t.data_ptr<scalar_t>());
        Tensor o = tile_matrix(s, t, out, obuf);
        if (bias.defined()) {
          at::addmm_out(o, bias.unsqueeze(1), wmT, cols_t);
        } else {
          at::mm_out(o, wmT, cols_t);
        }
        scatter_tile_matrix(s, t, o, out);
      }
    });
  });
  return {out, K};
}

namespace {

struct Needs {
  bool x, f, w;
};

// x-side gradients of one tile from dcols = W g (kk*C, P): u_o(p) = K_o(p) sum_c dcols[o*C + c, p] x_c(p + s_o)
// (dL/dK_o(p) times K_o(p), into U (images, kk, HW)) and gx_c(p + s_o) += K_o(p) dcols[o*C + c, p]
// (into GX (images, C, HW) in float). U and GX hold the tile's images, starting at image t.b.
template <typename T, typename A>
void tile_input_grads(const Shape& s, const Tile& t, const T* x, const A* K_all, const T* dcols, A* GX, A* U) {
  const int64_t HW = s.HW(), kk = s.kk(), P = t.pixels(s);
  for_images(s, t, [&](int64_t b, int64_t lo, int64_t hi, int64_t col0) {
    const T* xb = x + b * s.C * HW;
    for (int64_t o = 0; o < kk; ++o) {
      const A* K = K_all + (b * kk + o) * HW;
      int64_t from, to;
      s.range(o, lo, hi, &from, &to);
      const int64_t sh = s.shift(o);
      A* u = U ? U + ((b - t.b) * kk + o) * HW : nullptr;
      for (int64_t c = 0; c < s.C; ++c) {
        const T* dc = dcols + (o * s.C + c) * P + col0 - lo;
        if (u) {
          const T* xc = xb + c * HW + sh;
#pragma omp simd
          for (int64_t i = from; i < to; ++i) u[i] += load<A>(dc[i]) * load<A>(xc[i]);
        }
        if (GX) {
          A* g = GX + ((b - t.b) * s.C + c) * HW + sh;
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
// gf_c(p) = sum_o ut (f_c(p + s_o) - f_c(p)). GF (Cf, HW) float scratch; result into gf (Cf, HW).
template <typename T, typename A>
void image_guidance_grad(const Shape& s, int64_t b, const T* f, const A* K_all, A* U, A* UT, A* GF, T* gf) {
  const int64_t HW = s.HW(), kk = s.kk();
  const T* fb = f + b * s.Cf * HW;
  const A* Kb = K_all + b * kk * HW;
  std::fill(GF, GF + s.Cf * HW, A(0));
  for (int64_t o = 0; o < kk; ++o) {
    if (o == kk / 2) continue;
    int64_t from, to;
    s.range(o, 0, HW, &from, &to);
    const int64_t sh = s.shift(o);
    const A* K = Kb + o * HW;
    const A* uo = U + o * HW;
    const A* um = U + (kk - 1 - o) * HW + sh;
    A* ut = UT;
#pragma omp simd
    for (int64_t i = from; i < to; ++i) ut[i] = K[i] != A(0) ? uo[i] + um[i] : A(0);
    for (int64_t c = 0; c < s.Cf; ++c) {
      const T* fc = fb + c * HW;
      A* g = GF + c * HW;
#pragma omp simd
      for (int64_t i = from; i < to; ++i) g[i] += ut[i] * (load<A>(fc[i + sh]) - load<A>(fc[i]));
    }
  }
  T* gfb = gf + b * s.Cf * HW;
#pragma omp simd
  for (int64_t i = 0; i < s.Cf * HW; ++i) gfb[i] = store<T>(GF[i]);
}

// Backward over images [b0, b1) (one thread, so the gradient rows that tiles share are not contended).
template <typename T>
void backward_images(const Shape& s, int64_t b0, int64_t b1, const Tensor& g, const Tensor& x, const Tensor& f,
                     const Tensor& wm, const Tensor& K, Needs need, Tensor gw, Tensor gx, Tensor gf) {
  using A = at::opmath_type<T>;
  const int64_t kk = s.kk(), C = s.C, HW = s.HW();
  const auto tiles = plan_tiles(s, b0, b1, sizeof(T));
  const A* Kp = K.data_ptr<A>();
  const int64_t max_images = tiles.empty() ? 1 : tiles.front().images;
  const int64_t max_pixels = tiles.empty() ? 1 : tiles.front().pixels(s);
  const auto opts = x.options();
  Tensor cols = at::empty({kk * C, max_pixels}, opts), dcols = at::empty({kk * C, max_pixels}, opts);
  Tensor gbuf = at::empty({s.Co, max_pixels}, opts);
  Tensor gw_tile = (need.w && !std::is_same<T, A>::value) ? at::empty({s.Co, kk * C}, opts) : Tensor();
  std::vector<A> GX(need.x ? max_images * C * HW : 0), U(need.f ? max_images * kk * HW : 0);
  std::vector<A> UT(need.f ? HW : 0), GF(need.f ? s.Cf * HW : 0);
  for (const Tile& t : tiles) {
    const int64_t P = t.pixels(s);
    Tensor gt = tile_matrix(s, t, g, gbuf);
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
      tile_columns<T, A>(s, t, x.data_ptr<T>(), Kp, cols_t.data_ptr<T>());
      if (std::is_same<T, A>::value) {
        gw.addmm_(gt, cols_t.t());
      } else {
        at::mm_out(gw_tile, gt, cols_t.t());  // low-precision GEMM per tile, summed in float
        gw.add_(gw_tile);
      }
    }
    if (!(need.x || need.f)) continue;
    at::mm_out(dcols_t, wm, gt);
    tile_input_grads<T, A>(s, t, x.data_ptr<T>(), Kp, dcols_t.data_ptr<T>(), need.x ? GX.data() : nullptr,
                           need.f ? U.data() : nullptr);
    if (t.h1 < s.H) continue;  // the image is not finished
    for (int64_t j = 0; j < t.images; ++j) {
      const int64_t b = t.b + j;
      if (need.x) {
        T* gxb = gx.data_ptr<T>() + b * C * HW;
        const A* src = GX.data() + j * C * HW;
#pragma omp simd
        for (int64_t i = 0; i < C * HW; ++i) gxb[i] = store<T>(src[i]);
      }
      if (need.f) image_guidance_grad<T, A>(s, b, f.data_ptr<T>(), Kp, U.data() + j * kk * HW, UT.data(), GF.data(),
                                            gf.data_ptr<T>());
    }
  }
}

}  // namespace

// Gradients of pac_forward. g (B, Co, H, W) contiguous in x's dtype; K from pac_forward.
// Returns [grad_x (B, C, H, W), grad_f (B, Cf, H, W), grad_w (Co, k*k*C) in K's dtype, column o*C + c
// = W[:, c, dy, dx]]; undefined where not needed.
std::vector<Tensor> pac_backward(const Tensor& g_in, const Tensor& x_in, const Tensor& f_in, const Tensor& wm_in,
                                 const Tensor& K_in, int64_t k, bool need_x, bool need_f, bool need_w,
                                 int64_t tile_bytes) {
  const Tensor g = g_in.detach(), x = x_in.detach(), f = f_in.detach(), wm = wm_in.detach(), K = K_in.detach();
  TORCH_CHECK(g.is_contiguous() && x.is_contiguous() && f.is_contiguous() && wm.is_contiguous() && K.is_contiguous(),
              "pac_backward: inputs must be contiguous");
  const Shape s{x.size(0), x.size(1), f.size(1), wm.size(1), x.size(2), x.size(3), k, tile_bytes};
  TORCH_CHECK(g.scalar_type() == x.scalar_type() && g.size(1) == s.Co, "pac_backward: g must be (B, Co, H, W) of x's dtype");
  const Needs need{need_x, need_f, need_w};
  Tensor gx = need_x ? at::empty_like(x) : Tensor();
  Tensor gf = need_f ? at::empty_like(f) : Tensor();
  const int64_t threads = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), s.B));
  Tensor gw_threads = need_w ? at::zeros({threads, s.Co, s.kk() * s.C}, K.options()) : Tensor();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, x.scalar_type(), "pac_backward", [&] {
    // images split evenly over the threads: each thread owns whole images
    at::parallel_for(0, threads, 1, [&](int64_t t0, int64_t t1) {
      for (int64_t ti = t0; ti < t1; ++ti) {
        const int64_t b0 = s.B * ti / threads, b1 = s.B * (ti + 1) / threads;
        backward_images<scalar_t>(s, b0, b1, g, x, f, wm, K, need, need_w ? gw_threads[ti] : Tensor(), gx, gf);
      }
    });
  });
  Tensor gw = need_w ? gw_threads.sum(0) : Tensor();
  return {gx, gf, gw};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &pac_forward, "PAC forward (fused tiles)");
  m.def("backward", &pac_backward, "PAC backward (fused tiles)");
}
