// Fused CPU kernel for Gaussian-to-voxel splatting (probabilistic superposition, local aggregation).
//
// Mirrors gem_core/splat.py's torch "local" path exactly; tested against splat.py's dense reference.
// Per slice n (n = b * T + t) and Gaussian q with mean mu, precision P = Σ⁻¹ (6 unique entries
// P00 P01 P02 P11 P12 P22), effective opacity o and class distribution c (C = 17 entries):
//   a(x)  = min(o · exp(-½ d²), 1 - eps), d² = (x-mu)ᵀ P (x-mu), only where d² <= cutoff²
//   T(x)  = Π (1 - a)        (transmittance, accumulated in double)
//   m_c   = Σ a c_c,  M = Σ a Σ_c c_c
//   out_c = (1 - T) m_c / M for c < C (0 where M = 0), out_C = T (free).
// Forward parallelises over x-slabs of the grid (each slab owns its voxels: no atomics, deterministic);
// backward parallelises over Gaussians (each owns its gradients) and recomputes a(x).
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cstring>
#include <cmath>
#include <vector>

namespace {

constexpr int kTile = 2;  // x-columns per forward work item

struct Grid {
  double x0, y0, z0, vs;
  int64_t X, Y, Z;
  double cut2, eps;
};

inline int64_t clamp_floor(double v, int64_t lo, int64_t hi) {
  if (!(v > lo)) return lo;  // also catches -inf / NaN
  if (v > hi) return hi;
  return static_cast<int64_t>(std::floor(v));
}
inline int64_t clamp_ceil(double v, int64_t lo, int64_t hi) {
  if (!(v > lo)) return lo;
  if (v > hi) return hi;
  return static_cast<int64_t>(std::ceil(v));
}

struct Box { int64_t i0, i1, j0, j1, k0, k1; };

// exp(x) for x <= 0. float: Cody-Waite reduction + degree-6 polynomial (relative error ~2e-7), written
// so that the compiler vectorises it; double: std::exp (used by the float64 reference tests).
inline float exp_nonpositive(float x) {
  x = x < -87.0f ? -87.0f : x;
  const float n = std::nearbyint(x * 1.44269504088896341f);
  const float r = (x - n * 0.693359375f) + n * 2.12194440e-4f;
  float p = 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  int32_t bits;
  const int32_t e = (static_cast<int32_t>(n) + 127) << 23;
  std::memcpy(&bits, &p, 4);
  bits += e - (127 << 23);
  float out;
  std::memcpy(&out, &bits, 4);
  return out;
}
inline double exp_nonpositive(double x) { return std::exp(x); }

// Voxel index range whose centres lie within mu ± r (empty when lo > hi).
template <typename scalar_t>
inline Box gaussian_box(const scalar_t* mu, const scalar_t* r, const Grid& g) {
  Box b;
  const double lo_x = (mu[0] - r[0] - g.x0) / g.vs - 0.5, hi_x = (mu[0] + r[0] - g.x0) / g.vs - 0.5;
  const double lo_y = (mu[1] - r[1] - g.y0) / g.vs - 0.5, hi_y = (mu[1] + r[1] - g.y0) / g.vs - 0.5;
  const double lo_z = (mu[2] - r[2] - g.z0) / g.vs - 0.5, hi_z = (mu[2] + r[2] - g.z0) / g.vs - 0.5;
  if (hi_x < 0 || lo_x > g.X - 1 || hi_y < 0 || lo_y > g.Y - 1 || hi_z < 0 || lo_z > g.Z - 1) {
    b.i0 = 1; b.i1 = 0; b.j0 = 1; b.j1 = 0; b.k0 = 1; b.k1 = 0;
    return b;
  }
  b.i0 = clamp_ceil(lo_x, 0, g.X - 1); b.i1 = clamp_floor(hi_x, 0, g.X - 1);
  b.j0 = clamp_ceil(lo_y, 0, g.Y - 1); b.j1 = clamp_floor(hi_y, 0, g.Y - 1);
  b.k0 = clamp_ceil(lo_z, 0, g.Z - 1); b.k1 = clamp_floor(hi_z, 0, g.Z - 1);
  return b;
}

// Visit every voxel (i in [ia, ib]) of a Gaussian with d² <= cutoff²: f(v, a, g, dx, dy, dz, saturated).
template <typename scalar_t, typename F>
inline void visit_voxels(const scalar_t* mu, const scalar_t* P, scalar_t o, const Box& b, int64_t ia, int64_t ib,
                         const Grid& g, int64_t vbase, F&& f) {
  const scalar_t p00 = P[0], p01 = P[1], p02 = P[2], p11 = P[3], p12 = P[4], p22 = P[5];
  const scalar_t vs = static_cast<scalar_t>(g.vs);
  const scalar_t cut2 = static_cast<scalar_t>(g.cut2);
  const scalar_t amax = static_cast<scalar_t>(1.0 - g.eps);
  for (int64_t i = ia; i <= ib; ++i) {
    const scalar_t dx = static_cast<scalar_t>(g.x0) + (static_cast<scalar_t>(i) + scalar_t(0.5)) * vs - mu[0];
    for (int64_t j = b.j0; j <= b.j1; ++j) {
      const scalar_t dy = static_cast<scalar_t>(g.y0) + (static_cast<scalar_t>(j) + scalar_t(0.5)) * vs - mu[1];
      const scalar_t c0 = p00 * dx * dx + scalar_t(2) * p01 * dx * dy + p11 * dy * dy;
      const scalar_t bz = p02 * dx + p12 * dy;
      // d²(dz) = c0 + 2 bz dz + p22 dz²  <= cut2  ->  dz in [(-bz - s) / p22, (-bz + s) / p22]
      const double disc = static_cast<double>(bz) * bz - static_cast<double>(p22) * (static_cast<double>(c0) - g.cut2);
      if (!(disc >= 0)) continue;
      const double s = std::sqrt(disc);
      const double dz_lo = (-bz - s) / p22, dz_hi = (-bz + s) / p22;
      const int64_t klo = std::max<int64_t>(b.k0, clamp_ceil((mu[2] + dz_lo - g.z0) / g.vs - 0.5, -1, g.Z) - 1);
      const int64_t khi = std::min<int64_t>(b.k1, clamp_floor((mu[2] + dz_hi - g.z0) / g.vs - 0.5, -1, g.Z) + 1);
      const int64_t vrow = vbase + (i * g.Y + j) * g.Z;
      constexpr int64_t kChunk = 32;
      scalar_t d2b[kChunk], gb[kChunk];
      for (int64_t kc = klo; kc <= khi; kc += kChunk) {
        const int64_t len = std::min<int64_t>(kChunk, khi - kc + 1);
        for (int64_t u = 0; u < len; ++u) {
          const scalar_t dz = static_cast<scalar_t>(g.z0) + (static_cast<scalar_t>(kc + u) + scalar_t(0.5)) * vs - mu[2];
          const scalar_t d2 = c0 + dz * (scalar_t(2) * bz + p22 * dz);
          d2b[u] = d2;
          gb[u] = exp_nonpositive(scalar_t(-0.5) * (d2 > 0 ? d2 : scalar_t(0)));
        }
        for (int64_t u = 0; u < len; ++u) {
          if (!(d2b[u] <= cut2)) continue;
          const int64_t k = kc + u;
          const scalar_t dz = static_cast<scalar_t>(g.z0) + (static_cast<scalar_t>(k) + scalar_t(0.5)) * vs - mu[2];
          const scalar_t gv = gb[u];
          scalar_t a = o * gv;
          const bool saturated = a > amax;
          if (saturated) a = amax;
          f(vrow + k, a, gv, dx, dy, dz, saturated);
        }
      }
    }
  }
}

Grid make_grid(const std::vector<double>& origin, double vs, const std::vector<int64_t>& dims, double cut2, double eps) {
  TORCH_CHECK(origin.size() == 3 && dims.size() == 3, "splat kernel: origin and dims must have 3 entries");
  return Grid{origin[0], origin[1], origin[2], vs, dims[0], dims[1], dims[2], cut2, eps};
}

void check_inputs(const at::Tensor& means, const at::Tensor& prec, const at::Tensor& opac, const at::Tensor& cls,
                  const at::Tensor& radius) {
  TORCH_CHECK(means.dim() == 3 && means.size(2) == 3, "splat kernel: means must be [N, Q, 3]");
  const auto N = means.size(0), Q = means.size(1);
  TORCH_CHECK(prec.sizes() == at::IntArrayRef({N, Q, 6}), "splat kernel: precision must be [N, Q, 6]");
  TORCH_CHECK(opac.sizes() == at::IntArrayRef({N, Q}), "splat kernel: opacity must be [N, Q]");
  TORCH_CHECK(cls.dim() == 3 && cls.size(0) == N && cls.size(1) == Q, "splat kernel: classes must be [N, Q, C]");
  TORCH_CHECK(radius.sizes() == at::IntArrayRef({N, Q, 3}), "splat kernel: radius must be [N, Q, 3]");
  for (const auto* t : {&means, &prec, &opac, &cls, &radius}) {
    TORCH_CHECK(t->device().is_cpu() && t->is_contiguous(), "splat kernel: inputs must be contiguous CPU tensors");
    TORCH_CHECK(t->scalar_type() == means.scalar_type(), "splat kernel: inputs must share one dtype");
  }
}

std::vector<at::Tensor> splat_forward(at::Tensor means, at::Tensor prec, at::Tensor opac, at::Tensor cls,
                                      at::Tensor radius, std::vector<double> origin, double vs,
                                      std::vector<int64_t> dims, double cut2, double eps) {
  check_inputs(means, prec, opac, cls, radius);
  const Grid g = make_grid(origin, vs, dims, cut2, eps);
  const int64_t N = means.size(0), Q = means.size(1), C = cls.size(2), C1 = C + 1;
  const int64_t V = g.X * g.Y * g.Z;
  // Each work item initialises, accumulates and normalises its own slab (first touch, cache-hot).
  auto out = at::empty({N, g.X, g.Y, g.Z, C1}, means.options());
  auto trans = at::empty({N, V}, means.options().dtype(at::kDouble));
  auto mass = at::empty({N, V}, means.options().dtype(at::kDouble));
  const int64_t ntiles = (g.X + kTile - 1) / kTile;

  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "gem_splat_forward", [&] {
    const scalar_t* mu = means.data_ptr<scalar_t>();
    const scalar_t* P = prec.data_ptr<scalar_t>();
    const scalar_t* op = opac.data_ptr<scalar_t>();
    const scalar_t* cl = cls.data_ptr<scalar_t>();
    const scalar_t* rad = radius.data_ptr<scalar_t>();
    scalar_t* o = out.data_ptr<scalar_t>();
    double* tr = trans.data_ptr<double>();
    double* ms = mass.data_ptr<double>();

    // 1. Boxes, and the Gaussians binned per (slice, x-slab) work item (CSR).
    std::vector<Box> boxes(N * Q);
    at::parallel_for(0, N * Q, 4096, [&](int64_t s, int64_t e) {
      for (int64_t g_ = s; g_ < e; ++g_) boxes[g_] = gaussian_box(mu + 3 * g_, rad + 3 * g_, g);
    });
    std::vector<int64_t> start(N * ntiles + 1, 0);
    for (int64_t g_ = 0; g_ < N * Q; ++g_) {
      const Box& b = boxes[g_];
      if (b.i0 > b.i1 || b.j0 > b.j1 || b.k0 > b.k1) continue;
      const int64_t n = g_ / Q;
      for (int64_t t = b.i0 / kTile; t <= b.i1 / kTile; ++t) ++start[n * ntiles + t + 1];
    }
    for (int64_t w = 0; w < N * ntiles; ++w) start[w + 1] += start[w];
    std::vector<int64_t> members(start[N * ntiles]);
    {
      std::vector<int64_t> fill(start.begin(), start.end() - 1);
      for (int64_t g_ = 0; g_ < N * Q; ++g_) {
        const Box& b = boxes[g_];
        if (b.i0 > b.i1 || b.j0 > b.j1 || b.k0 > b.k1) continue;
        const int64_t n = g_ / Q;
        for (int64_t t = b.i0 / kTile; t <= b.i1 / kTile; ++t) members[fill[n * ntiles + t]++] = g_;
      }
    }

    // 2. Accumulate: each work item owns the voxels of one x-slab of one slice.
    at::parallel_for(0, N * ntiles, 1, [&](int64_t s, int64_t e) {
      std::vector<scalar_t> c(C);
      for (int64_t w = s; w < e; ++w) {
        const int64_t n = w / ntiles, tile = w % ntiles;
        const int64_t xlo = tile * kTile, xhi = std::min<int64_t>(xlo + kTile, g.X) - 1;
        const int64_t v0 = n * V + xlo * g.Y * g.Z, v1 = n * V + (xhi + 1) * g.Y * g.Z;
        std::fill(o + v0 * C1, o + v1 * C1, scalar_t(0));
        std::fill(tr + v0, tr + v1, 1.0);
        std::fill(ms + v0, ms + v1, 0.0);
        for (int64_t m = start[w]; m < start[w + 1]; ++m) {
          const int64_t g_ = members[m];
          const Box& b = boxes[g_];
          const scalar_t* cg = cl + C * g_;
          scalar_t csum = 0;
          for (int64_t cc = 0; cc < C; ++cc) { c[cc] = cg[cc]; csum += cg[cc]; }
          const scalar_t* cp = c.data();
          visit_voxels<scalar_t>(mu + 3 * g_, P + 6 * g_, op[g_], b, std::max(b.i0, xlo), std::min(b.i1, xhi), g,
                                 n * V, [&](int64_t v, scalar_t a, scalar_t, scalar_t, scalar_t, scalar_t, bool) {
            tr[v] *= 1.0 - static_cast<double>(a);
            ms[v] += static_cast<double>(a) * csum;
            scalar_t* ov = o + v * C1;
            for (int64_t cc = 0; cc < C; ++cc) ov[cc] += a * cp[cc];
          });
        }
        // Normalise the mixture and write occupancy / free.
        for (int64_t v = v0; v < v1; ++v) {
          scalar_t* ov = o + v * C1;
          const double T = tr[v], M = ms[v];
          const scalar_t f = M > 0 ? static_cast<scalar_t>((1.0 - T) / M) : scalar_t(0);
          for (int64_t cc = 0; cc < C; ++cc) ov[cc] *= f;
          ov[C] = static_cast<scalar_t>(T);
        }
      }
    });
  });
  return {out, trans, mass};
}

std::vector<at::Tensor> splat_backward(at::Tensor grad_out, at::Tensor out, at::Tensor trans, at::Tensor mass,
                                       at::Tensor means, at::Tensor prec, at::Tensor opac, at::Tensor cls,
                                       at::Tensor radius, std::vector<double> origin, double vs,
                                       std::vector<int64_t> dims, double cut2, double eps) {
  check_inputs(means, prec, opac, cls, radius);
  const Grid g = make_grid(origin, vs, dims, cut2, eps);
  const int64_t N = means.size(0), Q = means.size(1), C = cls.size(2), C1 = C + 1;
  const int64_t V = g.X * g.Y * g.Z;
  TORCH_CHECK(grad_out.is_contiguous() && out.is_contiguous() && grad_out.numel() == N * V * C1 &&
              out.numel() == N * V * C1, "splat kernel: grad_out/out must be contiguous [N, X, Y, Z, C+1]");
  auto g_means = at::zeros_like(means), g_prec = at::zeros_like(prec), g_opac = at::zeros_like(opac),
       g_cls = at::zeros_like(cls);
  // Per-voxel coefficients: U = T (S - G_free), pm = p / M, S = Σ_c G_c q_c with q_c = out_c / p.
  std::vector<double> U(N * V), PM(N * V), S(N * V);

  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "gem_splat_backward", [&] {
    const scalar_t* G = grad_out.data_ptr<scalar_t>();
    const scalar_t* o = out.data_ptr<scalar_t>();
    const double* tr = trans.data_ptr<double>();
    const double* ms = mass.data_ptr<double>();
    at::parallel_for(0, N * V, 8192, [&](int64_t s, int64_t e) {
      for (int64_t v = s; v < e; ++v) {
        const double T = tr[v], M = ms[v], p = 1.0 - T;
        const scalar_t* Gv = G + v * C1;
        const scalar_t* ov = o + v * C1;
        double sq = 0;
        if (p > 0)
          for (int64_t cc = 0; cc < C; ++cc) sq += static_cast<double>(Gv[cc]) * ov[cc];
        const double Sv = p > 0 ? sq / p : 0.0;
        S[v] = Sv;
        U[v] = T * (Sv - static_cast<double>(Gv[C]));
        PM[v] = M > 0 ? p / M : 0.0;
      }
    });

    const scalar_t* mu = means.data_ptr<scalar_t>();
    const scalar_t* P = prec.data_ptr<scalar_t>();
    const scalar_t* op = opac.data_ptr<scalar_t>();
    const scalar_t* cl = cls.data_ptr<scalar_t>();
    const scalar_t* rad = radius.data_ptr<scalar_t>();
    scalar_t* gm = g_means.data_ptr<scalar_t>();
    scalar_t* gp = g_prec.data_ptr<scalar_t>();
    scalar_t* go = g_opac.data_ptr<scalar_t>();
    scalar_t* gc = g_cls.data_ptr<scalar_t>();
    at::parallel_for(0, N * Q, 16, [&](int64_t s, int64_t e) {
      std::vector<scalar_t> acc_c(C);
      for (int64_t g_ = s; g_ < e; ++g_) {
        const Box b = gaussian_box(mu + 3 * g_, rad + 3 * g_, g);
        if (b.i0 > b.i1 || b.j0 > b.j1 || b.k0 > b.k1) continue;
        const int64_t n = g_ / Q;
        const scalar_t* cg = cl + C * g_;
        double csum = 0;
        for (int64_t cc = 0; cc < C; ++cc) csum += cg[cc];
        std::fill(acc_c.begin(), acc_c.end(), scalar_t(0));
        const scalar_t og = op[g_];
        double acc_o = 0, ex = 0, ey = 0, ez = 0, exx = 0, exy = 0, exz = 0, eyy = 0, eyz = 0, ezz = 0;
        visit_voxels<scalar_t>(mu + 3 * g_, P + 6 * g_, og, b, b.i0, b.i1, g, n * V,
                               [&](int64_t v, scalar_t a, scalar_t gv, scalar_t dx, scalar_t dy, scalar_t dz,
                                   bool saturated) {
          const scalar_t* Gv = G + v * C1;
          const double pm = PM[v], Sv = S[v];
          scalar_t gdotc = 0;
          for (int64_t cc = 0; cc < C; ++cc) gdotc += Gv[cc] * cg[cc];
          const double ad = static_cast<double>(a);
          if (pm != 0) {
            const scalar_t w = static_cast<scalar_t>(ad * pm), sv = static_cast<scalar_t>(Sv);
            for (int64_t cc = 0; cc < C; ++cc) acc_c[cc] += w * (Gv[cc] - sv);
          }
          if (saturated) return;  // a = 1 - eps is constant there
          const double h = U[v] / (1.0 - ad) + pm * (gdotc - Sv * csum);  // dℓ/da
          acc_o += h * gv;
          const double e_ = h * ad;  // dℓ/dg · g = h · o · g
          ex += e_ * dx; ey += e_ * dy; ez += e_ * dz;
          exx += e_ * dx * dx; exy += e_ * dx * dy; exz += e_ * dx * dz;
          eyy += e_ * dy * dy; eyz += e_ * dy * dz; ezz += e_ * dz * dz;
        });
        const scalar_t* Pg = P + 6 * g_;
        // dg/dμ = g P δ; dg/dP_uv = -½ g δ_u δ_v (off-diagonals counted twice in d²).
        gm[3 * g_ + 0] = static_cast<scalar_t>(Pg[0] * ex + Pg[1] * ey + Pg[2] * ez);
        gm[3 * g_ + 1] = static_cast<scalar_t>(Pg[1] * ex + Pg[3] * ey + Pg[4] * ez);
        gm[3 * g_ + 2] = static_cast<scalar_t>(Pg[2] * ex + Pg[4] * ey + Pg[5] * ez);
        gp[6 * g_ + 0] = static_cast<scalar_t>(-0.5 * exx);
        gp[6 * g_ + 1] = static_cast<scalar_t>(-exy);
        gp[6 * g_ + 2] = static_cast<scalar_t>(-exz);
        gp[6 * g_ + 3] = static_cast<scalar_t>(-0.5 * eyy);
        gp[6 * g_ + 4] = static_cast<scalar_t>(-eyz);
        gp[6 * g_ + 5] = static_cast<scalar_t>(-0.5 * ezz);
        go[g_] = static_cast<scalar_t>(acc_o);
        for (int64_t cc = 0; cc < C; ++cc) gc[C * g_ + cc] = static_cast<scalar_t>(acc_c[cc]);
      }
    });
  });
  return {g_means, g_prec, g_opac, g_cls};
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &splat_forward, "Gaussian-to-voxel splat forward (CPU)");
  m.def("backward", &splat_backward, "Gaussian-to-voxel splat backward (CPU)");
}
