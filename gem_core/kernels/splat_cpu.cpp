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
// sparse_forward (inference only) returns just the voxels above an occupancy threshold: pass 1 accumulates
// T alone (recording each visited row's lane values a), pass 2 replays those values to accumulate the class
// mixture only where the threshold holds (no exp recomputed); no dense [N, X, Y, Z, C+1] output.
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cstring>
#include <utility>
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
        const int32_t k32 = static_cast<int32_t>(kc), len32 = static_cast<int32_t>(len);  // see visit_rows
        for (int32_t u = 0; u < len32; ++u) {
          const scalar_t dz = static_cast<scalar_t>(g.z0) + (static_cast<scalar_t>(k32 + u) + scalar_t(0.5)) * vs - mu[2];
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

// Row-wise visit for the forward passes: for every (i, j) row of the box (i in [ia, ib]) that the cut-off
// ellipsoid crosses, optionally narrowed by range(i, j, klo, khi) (return false to skip the row), calls
// f(v, len, a) with a[u] = min(o·g, 1 − eps) for voxel v + u where d² <= cutoff², and exactly 0 elsewhere.
// The voxels with a != 0 and their values are those visit_voxels hands on (both test d² <= cutoff² per voxel
// inside the same box), so T *= 1 − a and sums += a·c give bitwise the same results (factors of 1 and addends
// of 0 change nothing). A row is evaluated in fixed-width lanes over the box's whole k range (Z is small):
// no square root or division per row and no per-voxel branch, which vectorises well.
// Whether the (i, j) row with d²(dz) = c0 + 2 bz dz + p22 dz² can reach d² <= cutoff²: its minimum over dz,
// c0 − bz²/p22, is tested against cutoff² with a small margin (the per-voxel test is the exact one).
template <typename scalar_t>
inline bool row_crosses(scalar_t c0, scalar_t bz, scalar_t p22, const Grid& g) {
  const double disc = static_cast<double>(bz) * bz - static_cast<double>(p22) * (static_cast<double>(c0) - g.cut2);
  return disc >= -1e-6 * static_cast<double>(p22) * g.cut2;
}

template <typename scalar_t, typename R, typename F>
inline void visit_rows(const scalar_t* mu, const scalar_t* P, scalar_t o, const Box& b, int64_t ia, int64_t ib,
                       const Grid& g, int64_t vbase, R&& range, F&& f) {
  const scalar_t p00 = P[0], p01 = P[1], p02 = P[2], p11 = P[3], p12 = P[4], p22 = P[5];
  const scalar_t vs = static_cast<scalar_t>(g.vs);
  const scalar_t cut2 = static_cast<scalar_t>(g.cut2);
  const scalar_t amax = static_cast<scalar_t>(1.0 - g.eps);
  constexpr int64_t kLanes = 16;
  for (int64_t i = ia; i <= ib; ++i) {
    const scalar_t dx = static_cast<scalar_t>(g.x0) + (static_cast<scalar_t>(i) + scalar_t(0.5)) * vs - mu[0];
    for (int64_t j = b.j0; j <= b.j1; ++j) {
      const scalar_t dy = static_cast<scalar_t>(g.y0) + (static_cast<scalar_t>(j) + scalar_t(0.5)) * vs - mu[1];
      const scalar_t c0 = p00 * dx * dx + scalar_t(2) * p01 * dx * dy + p11 * dy * dy;
      const scalar_t bz = p02 * dx + p12 * dy;
      if (!row_crosses(c0, bz, p22, g)) continue;
      int64_t klo = b.k0, khi = b.k1;
      if (!range(i, j, klo, khi)) continue;
      const int64_t vrow = vbase + (i * g.Y + j) * g.Z;
      scalar_t ab[kLanes];
      for (int64_t kc = klo; kc <= khi; kc += kLanes) {
        const int64_t len = std::min<int64_t>(kLanes, khi - kc + 1);
        // The voxel index as int32 (the same value, exactly representable): AVX2 has no int64 -> float vector
        // conversion, and an int64 index kept GCC from vectorising this loop for AVX2 targets.
        const int32_t k32 = static_cast<int32_t>(kc);
        for (int32_t u = 0; u < static_cast<int32_t>(kLanes); ++u) {
          const scalar_t dz = static_cast<scalar_t>(g.z0) + (static_cast<scalar_t>(k32 + u) + scalar_t(0.5)) * vs - mu[2];
          const scalar_t d2 = c0 + dz * (scalar_t(2) * bz + p22 * dz);
          const scalar_t gv = exp_nonpositive(scalar_t(-0.5) * (d2 > 0 ? d2 : scalar_t(0)));
          scalar_t a = o * gv;
          a = a > amax ? amax : a;
          ab[u] = d2 <= cut2 ? a : scalar_t(0);
        }
        f(vrow + kc, len, static_cast<const scalar_t*>(ab));
      }
    }
  }
}

// Replays the rows that visit_rows (with WholeRows) visited for one Gaussian, in the same order, from the
// lane values it recorded: ``rec`` points at the Gaussian's record (for each crossing row, a[k - k0] for k in
// [k0, k1], k1 - k0 + 1 values) and is advanced past it. For each row, range(i, j, klo, khi) narrows the k
// range (false skips the row) and f(v, len, a) receives voxel v = the row's voxel klo and a[0 .. len) — the
// very values pass 1 computed, so nothing is recomputed and the results are those of visit_rows.
template <typename scalar_t, typename R, typename F>
inline void replay_rows(const scalar_t* mu, const scalar_t* P, const Box& b, int64_t ia, int64_t ib, const Grid& g,
                        int64_t vbase, const scalar_t*& rec, R&& range, F&& f) {
  const scalar_t p00 = P[0], p01 = P[1], p02 = P[2], p11 = P[3], p12 = P[4], p22 = P[5];
  const scalar_t vs = static_cast<scalar_t>(g.vs);
  const int64_t row_len = b.k1 - b.k0 + 1;
  for (int64_t i = ia; i <= ib; ++i) {
    const scalar_t dx = static_cast<scalar_t>(g.x0) + (static_cast<scalar_t>(i) + scalar_t(0.5)) * vs - mu[0];
    for (int64_t j = b.j0; j <= b.j1; ++j) {
      const scalar_t dy = static_cast<scalar_t>(g.y0) + (static_cast<scalar_t>(j) + scalar_t(0.5)) * vs - mu[1];
      const scalar_t c0 = p00 * dx * dx + scalar_t(2) * p01 * dx * dy + p11 * dy * dy;
      const scalar_t bz = p02 * dx + p12 * dy;
      if (!row_crosses(c0, bz, p22, g)) continue;
      const scalar_t* a = rec;
      rec += row_len;
      int64_t klo = b.k0, khi = b.k1;
      if (!range(i, j, klo, khi)) continue;
      f(vbase + (i * g.Y + j) * g.Z + klo, khi - klo + 1, a + (klo - b.k0));
    }
  }
}

struct WholeRows {
  bool operator()(int64_t, int64_t, int64_t&, int64_t&) const { return true; }
};

// Run f(s, e) over work items [0, n) handed out one at a time to torch's intra-op threads. Work items differ in
// cost, and the machine may be oversubscribed: at::parallel_for splits the range statically, so one
// descheduled thread stalls the whole call; dynamic hand-out lets the running threads take over its share.
template <typename F>
void parallel_items(int64_t n, F&& f) {
#ifdef _OPENMP
  const int64_t threads = std::min<int64_t>(at::get_num_threads(), n);
  if (threads > 1 && !at::in_parallel_region()) {
#pragma omp parallel for schedule(dynamic, 1) num_threads(threads)
    for (int64_t w = 0; w < n; ++w) f(w, w + 1);
    return;
  }
#endif
  if (n > 0) f(0, n);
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

// Per-Gaussian voxel boxes and the Gaussians binned per (slice, x-slab) work item (CSR: members of work item w
// are members[start[w] .. start[w+1])). Gaussians with opacity <= min_opacity are left out: with
// min_opacity = 0 only those with o = 0, which add exactly nothing (the differentiable forward); the
// inference-only paths pass a tiny positive threshold.
struct Bins {
  std::vector<Box> boxes;
  std::vector<int64_t> start, members;
};

template <typename scalar_t>
Bins bin_gaussians(const scalar_t* mu, const scalar_t* rad, const scalar_t* op, int64_t N, int64_t Q,
                   int64_t ntiles, const Grid& g, double min_opacity) {
  Bins bins;
  bins.boxes.resize(N * Q);
  // Serial: cheap, and every parallel region costs a wake-up of all threads (long on a loaded machine).
  for (int64_t g_ = 0; g_ < N * Q; ++g_) {
    bins.boxes[g_] = gaussian_box(mu + 3 * g_, rad + 3 * g_, g);
    if (!(static_cast<double>(op[g_]) > min_opacity)) bins.boxes[g_].i0 = bins.boxes[g_].i1 + 1;  // empty
  }
  bins.start.assign(N * ntiles + 1, 0);
  for (int64_t g_ = 0; g_ < N * Q; ++g_) {
    const Box& b = bins.boxes[g_];
    if (b.i0 > b.i1 || b.j0 > b.j1 || b.k0 > b.k1) continue;
    const int64_t n = g_ / Q;
    for (int64_t t = b.i0 / kTile; t <= b.i1 / kTile; ++t) ++bins.start[n * ntiles + t + 1];
  }
  for (int64_t w = 0; w < N * ntiles; ++w) bins.start[w + 1] += bins.start[w];
  bins.members.resize(bins.start[N * ntiles]);
  std::vector<int64_t> fill(bins.start.begin(), bins.start.end() - 1);
  for (int64_t g_ = 0; g_ < N * Q; ++g_) {
    const Box& b = bins.boxes[g_];
    if (b.i0 > b.i1 || b.j0 > b.j1 || b.k0 > b.k1) continue;
    const int64_t n = g_ / Q;
    for (int64_t t = b.i0 / kTile; t <= b.i1 / kTile; ++t) bins.members[fill[n * ntiles + t]++] = g_;
  }
  return bins;
}

// Dense forward. need_state = false (inference) keeps transmittance and mass in per-work-item buffers and
// returns them as empty tensors; min_opacity > 0 (inference only) skips Gaussians that are (nearly) transparent.
std::vector<at::Tensor> splat_forward(at::Tensor means, at::Tensor prec, at::Tensor opac, at::Tensor cls,
                                      at::Tensor radius, std::vector<double> origin, double vs,
                                      std::vector<int64_t> dims, double cut2, double eps, bool need_state,
                                      double min_opacity) {
  check_inputs(means, prec, opac, cls, radius);
  const Grid g = make_grid(origin, vs, dims, cut2, eps);
  const int64_t N = means.size(0), Q = means.size(1), C = cls.size(2), C1 = C + 1;
  const int64_t V = g.X * g.Y * g.Z;
  const int64_t slab = kTile * g.Y * g.Z;  // voxels per work item (at most)
  // Each work item initialises, accumulates and normalises its own slab (first touch, cache-hot).
  auto out = at::empty({N, g.X, g.Y, g.Z, C1}, means.options());
  auto trans = at::empty({need_state ? N : 0, V}, means.options().dtype(at::kDouble));
  auto mass = at::empty({need_state ? N : 0, V}, means.options().dtype(at::kDouble));
  const int64_t ntiles = (g.X + kTile - 1) / kTile;

  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "gem_splat_forward", [&] {
    const scalar_t* mu = means.data_ptr<scalar_t>();
    const scalar_t* P = prec.data_ptr<scalar_t>();
    const scalar_t* op = opac.data_ptr<scalar_t>();
    const scalar_t* cl = cls.data_ptr<scalar_t>();
    const scalar_t* rad = radius.data_ptr<scalar_t>();
    scalar_t* o = out.data_ptr<scalar_t>();
    const Bins bins = bin_gaussians(mu, rad, op, N, Q, ntiles, g, min_opacity);

    // Accumulate: each work item owns the voxels of one x-slab of one slice.
    parallel_items(N * ntiles, [&](int64_t s, int64_t e) {
      std::vector<scalar_t> c(C);
      std::vector<double> local_tr(need_state ? 0 : slab), local_ms(need_state ? 0 : slab);
      for (int64_t w = s; w < e; ++w) {
        const int64_t n = w / ntiles, tile = w % ntiles;
        const int64_t xlo = tile * kTile, xhi = std::min<int64_t>(xlo + kTile, g.X) - 1;
        const int64_t v0 = n * V + xlo * g.Y * g.Z, v1 = n * V + (xhi + 1) * g.Y * g.Z;
        // tr[v], ms[v] for v in [v0, v1): the saved state, or the local buffers shifted by v0.
        double* tr = need_state ? trans.data_ptr<double>() : local_tr.data() - v0;
        double* ms = need_state ? mass.data_ptr<double>() : local_ms.data() - v0;
        std::fill(o + v0 * C1, o + v1 * C1, scalar_t(0));
        std::fill(tr + v0, tr + v1, 1.0);
        std::fill(ms + v0, ms + v1, 0.0);
        for (int64_t m = bins.start[w]; m < bins.start[w + 1]; ++m) {
          const int64_t g_ = bins.members[m];
          const Box& b = bins.boxes[g_];
          const scalar_t* cg = cl + C * g_;
          scalar_t csum = 0;
          for (int64_t cc = 0; cc < C; ++cc) { c[cc] = cg[cc]; csum += cg[cc]; }
          const scalar_t* cp = c.data();
          visit_rows<scalar_t>(mu + 3 * g_, P + 6 * g_, op[g_], b, std::max(b.i0, xlo), std::min(b.i1, xhi), g,
                               n * V, WholeRows{}, [&](int64_t v, int64_t len, const scalar_t* ab) {
            for (int64_t u = 0; u < len; ++u) tr[v + u] *= 1.0 - static_cast<double>(ab[u]);
            for (int64_t u = 0; u < len; ++u) {
              const scalar_t a = ab[u];
              if (a == scalar_t(0)) continue;
              ms[v + u] += static_cast<double>(a) * csum;
              scalar_t* ov = o + (v + u) * C1;
              for (int64_t cc = 0; cc < C; ++cc) ov[cc] += a * cp[cc];
            }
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

// The kernel inputs of the slices, from SlicedGaussians' own tensors, in one serial pass (no torch ops: on a
// loaded machine every parallel torch op costs a thread wake-up of milliseconds). Checks what
// gem_core.splat._check_inputs checks, with the same ValueError messages. Per slice g = n·Q + q: precision
// Σ⁻¹ (6, given per world Gaussian by the caller, the very values the dense path uses, so that d² and with it
// the cut-off test are identical) and box radius cutoff·√Σ_aa·(1 + 1e-6) (3); per world Gaussian b·Q + q:
// c renormalised (C), times n = 1 / sqrt((2π)³ |Σ|) for the density mixture (gem_core.splat's "density").
template <typename scalar_t>
struct SliceInputs {
  std::vector<scalar_t> prec, radius, cls;
  std::vector<double> cut2;  // per slice g: the squared Mahalanobis cut-off of that Gaussian (see min_alpha)
};

template <typename scalar_t>
SliceInputs<scalar_t> prepare_slices(const at::Tensor& means, const at::Tensor& cov, const at::Tensor& prec,
                                     const at::Tensor& opac, const at::Tensor& probs, int64_t num_times,
                                     double cutoff, double min_alpha, bool density) {
  const int64_t N = means.size(0), Q = means.size(1), B = cov.size(0), C = probs.size(2) - 1;
  const scalar_t* mu = means.data_ptr<scalar_t>();
  const scalar_t* cv = cov.data_ptr<scalar_t>();
  const scalar_t* op = opac.data_ptr<scalar_t>();
  const scalar_t* pr = probs.data_ptr<scalar_t>();
  auto all_finite = [](const scalar_t* x, int64_t n) {
    for (int64_t u = 0; u < n; ++u) if (!std::isfinite(static_cast<double>(x[u]))) return false;
    return true;
  };
  TORCH_CHECK_VALUE(all_finite(mu, N * Q * 3), "SlicedGaussians.means contains non-finite values (NaN or inf)");
  TORCH_CHECK_VALUE(all_finite(cv, B * Q * 9), "SlicedGaussians.covariances contains non-finite values (NaN or inf)");
  TORCH_CHECK_VALUE(all_finite(op, N * Q), "SlicedGaussians.opacity contains non-finite values (NaN or inf)");
  TORCH_CHECK_VALUE(all_finite(pr, B * Q * (C + 1)),
                    "SlicedGaussians.class_probs contains non-finite values (NaN or inf)");
  SliceInputs<scalar_t> in;
  const scalar_t* prec_b = prec.data_ptr<scalar_t>();
  std::vector<double> radius_b(B * Q * 3), norm_b(B * Q, 1.0);
  const double grow = cutoff * (1 + 1e-6);
  for (int64_t bq = 0; bq < B * Q; ++bq) {
    const scalar_t* c = cv + 9 * bq;
    const double a = c[0], b_ = c[1], c_ = c[2], d = c[4], e = c[5], f = c[8];
    // Sylvester's criterion on the leading principal minors (as _check_inputs, which reads the full matrix).
    const double m2 = a * d - static_cast<double>(c[1]) * c[3];
    const double m3 = a * (d * f - e * static_cast<double>(c[7])) - b_ * (static_cast<double>(c[3]) * f - e * c[6]) +
                      c_ * (static_cast<double>(c[3]) * c[7] - d * c[6]);
    TORCH_CHECK_VALUE(a > 0 && m2 > 0 && m3 > 0,
                      "SlicedGaussians.covariances must be positive definite (zero or negative scales?)");
    if (density) norm_b[bq] = 1.0 / std::sqrt(std::pow(2.0 * M_PI, 3) * std::max(m3, 1e-30));
    radius_b[3 * bq] = grow * std::sqrt(a);
    radius_b[3 * bq + 1] = grow * std::sqrt(d);
    radius_b[3 * bq + 2] = grow * std::sqrt(f);
  }
  in.prec.resize(N * Q * 6);
  in.radius.resize(N * Q * 3);
  in.cut2.assign(N * Q, cutoff * cutoff);
  for (int64_t g_ = 0; g_ < N * Q; ++g_) {
    const int64_t bq = (g_ / Q / num_times) * Q + g_ % Q;
    for (int u = 0; u < 6; ++u) in.prec[6 * g_ + u] = prec_b[6 * bq + u];
    // min_alpha > 0: a = o·exp(-d²/2) >= min_alpha  <=>  d² <= 2 ln(o / min_alpha); the Gaussian's cut-off
    // and box shrink to that (faint Gaussians touch fewer voxels; o <= min_alpha: none, see bin_gaussians).
    double shrink = 1.0;
    const double o = static_cast<double>(op[g_]);
    if (min_alpha > 0 && o > min_alpha) {
      const double c2 = 2.0 * std::log(o / min_alpha);
      if (c2 < in.cut2[g_]) {
        shrink = std::sqrt(c2) / cutoff;
        in.cut2[g_] = c2;
      }
    }
    for (int u = 0; u < 3; ++u) in.radius[3 * g_ + u] = static_cast<scalar_t>(shrink * radius_b[3 * bq + u]);
  }
  in.cls.resize(B * Q * C);
  for (int64_t bq = 0; bq < B * Q; ++bq) {
    const scalar_t* x = pr + (C + 1) * bq;
    double sum = 0;
    for (int64_t cc = 0; cc < C; ++cc) sum += x[cc];
    sum = std::max(sum, 1e-12);
    for (int64_t cc = 0; cc < C; ++cc) in.cls[C * bq + cc] = static_cast<scalar_t>(x[cc] / sum * norm_b[bq]);
  }
  return in;
}

// Inference-only sparse forward, from SlicedGaussians' tensors: means [N, Q, 3] and opacity [N, Q] per slice
// n = b·num_times + t, covariances [B, Q, 3, 3] with their precision [B, Q, 6], class_probs [B, Q, C + 1]
// (the last = free, ignored).
// Returns the voxels with occupancy 1 - T >= min_occupancy (and T < 1), in flat order
// n·V + (i·Y + j)·Z + k. Per work item, pass 1 accumulates only the transmittance T (one double per voxel) and
// records the lane values a of every row it visits (one float per voxel of each Gaussian's crossing rows, about
// 1 MB per x-slab for SMALL's 2 m Gaussians); pass 2 replays the slab's Gaussians from that record (no d², no
// exp: 200 -> 140 ms for six horizons of the shipped model), restricted to the k range of kept voxels of each
// (i, j) row, and accumulates the mass M and the class sums m_c only for the kept voxels, by the same
// operations in the same order as splat_forward (so, given the same inputs, the same values as the dense output).
// min_alpha > 0 (an approximation; 0 = exact) leaves out lane values a < min_alpha: each slice Gaussian gets
// its own cut-off d² <= min(cutoff², 2 ln(o / min_alpha)) and box (prepare_slices), and those with
// o <= min_alpha are not binned. With min_alpha = 0 the selection is gem_core.splat's dense one, exactly (see below);
// allowed: empty or a bool [C] label mask;
// centre_x/y/z: [X], [Y], [Z] voxel-centre coordinates. Returns {index [K, 5] int64 (b, t, i, j, k) with
// n = b·num_times + t, label [K] int64 (argmax over c of (1 - T) m_c / M), occupancy [K] (1 - T),
// centre [K, 3]}.
std::vector<at::Tensor> splat_sparse_forward(at::Tensor means, at::Tensor cov, at::Tensor prec, at::Tensor opac,
                                             at::Tensor probs,
                                             std::vector<double> origin, double vs, std::vector<int64_t> dims,
                                             double cutoff, double eps, double min_occupancy, double min_opacity,
                                             double min_alpha, int64_t num_times, at::Tensor allowed, at::Tensor centre_x,
                                             at::Tensor centre_y, at::Tensor centre_z, bool density) {
  TORCH_CHECK(means.dim() == 3 && means.size(2) == 3, "splat kernel: means must be [N, Q, 3]");
  const int64_t N = means.size(0), Q = means.size(1);
  TORCH_CHECK(num_times > 0 && N % num_times == 0, "splat kernel: num_times must divide the number of slices");
  const int64_t B = N / num_times;
  TORCH_CHECK(cov.sizes() == at::IntArrayRef({B, Q, 3, 3}), "splat kernel: covariances must be [B, Q, 3, 3]");
  TORCH_CHECK(prec.sizes() == at::IntArrayRef({B, Q, 6}), "splat kernel: precision must be [B, Q, 6]");
  TORCH_CHECK(opac.sizes() == at::IntArrayRef({N, Q}), "splat kernel: opacity must be [N, Q]");
  TORCH_CHECK(probs.dim() == 3 && probs.size(0) == B && probs.size(1) == Q && probs.size(2) >= 2,
              "splat kernel: class_probs must be [B, Q, C + 1]");
  for (const auto* t : {&means, &cov, &prec, &opac, &probs}) {
    TORCH_CHECK(t->device().is_cpu() && t->is_contiguous(), "splat kernel: inputs must be contiguous CPU tensors");
    TORCH_CHECK(t->scalar_type() == means.scalar_type(), "splat kernel: inputs must share one dtype");
  }
  TORCH_CHECK(cutoff > 0, "splat kernel: cutoff must be positive");
  TORCH_CHECK_VALUE(min_alpha >= 0 && min_alpha < 1, "splat kernel: min_alpha must be in [0, 1)");
  const Grid g = make_grid(origin, vs, dims, cutoff * cutoff, eps);
  const int64_t C = probs.size(2) - 1;
  const int64_t V = g.X * g.Y * g.Z;
  const int64_t ntiles = (g.X + kTile - 1) / kTile;
  const int64_t slab = kTile * g.Y * g.Z;
  TORCH_CHECK(allowed.numel() == 0 || (allowed.scalar_type() == at::kBool && allowed.numel() == C &&
              allowed.is_contiguous()), "splat kernel: allowed must be empty or a contiguous bool [C] mask");
  TORCH_CHECK(centre_x.numel() == g.X && centre_y.numel() == g.Y && centre_z.numel() == g.Z &&
              centre_x.scalar_type() == means.scalar_type() && centre_y.scalar_type() == means.scalar_type() &&
              centre_z.scalar_type() == means.scalar_type(), "splat kernel: centres must be [X], [Y], [Z]");
  const bool* allow = allowed.numel() ? allowed.data_ptr<bool>() : nullptr;
  at::Tensor index_t, label_t, prob_t, centre_t;

  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "gem_splat_sparse_forward", [&] {
    const SliceInputs<scalar_t> in = prepare_slices<scalar_t>(means, cov, prec, opac, probs, num_times, cutoff,
                                                               min_alpha, density);
    const scalar_t* mu = means.data_ptr<scalar_t>();
    const scalar_t* P = in.prec.data();
    const scalar_t* op = opac.data_ptr<scalar_t>();
    const scalar_t* cl = in.cls.data();
    const scalar_t* rad = in.radius.data();
    const Bins bins = bin_gaussians(mu, rad, op, N, Q, ntiles, g, std::max(min_opacity, min_alpha));
    struct Kept {
      std::vector<int64_t> voxel, label;
      std::vector<scalar_t> occupancy;
    };
    std::vector<Kept> kept(N * ntiles);

    parallel_items(N * ntiles, [&](int64_t s, int64_t e) {
      std::vector<double> tr(slab), ms;
      std::vector<int32_t> slot(slab);           // index into the kept voxels, -1 if not kept
      std::vector<int32_t> row_lo(kTile * g.Y), row_hi(kTile * g.Y);  // kept k range of row (i - xlo, j)
      // Class sums are kept in rows padded to kPadded entries (zeros beyond C): whole vectors, no scalar tail.
      constexpr int64_t kPadded = 32;
      const int64_t W = C <= kPadded ? kPadded : C;
      std::vector<scalar_t> c(W, scalar_t(0)), mix, sem(C);
      // Pass 1's lane values, replayed by pass 2: ~1 MB per work item, kept per thread across work items and
      // calls (one allocation per thread, not a malloc/free of a large block per x-slab).
      thread_local std::vector<scalar_t> rec;
      for (int64_t w = s; w < e; ++w) {
        const int64_t n = w / ntiles, tile = w % ntiles;
        const int64_t xlo = tile * kTile, xhi = std::min<int64_t>(xlo + kTile, g.X) - 1;
        const int64_t v0 = n * V + xlo * g.Y * g.Z, v1 = n * V + (xhi + 1) * g.Y * g.Z;
        const int64_t len = v1 - v0;
        double* trv = tr.data() - v0;
        std::fill(tr.begin(), tr.begin() + len, 1.0);
        // Pass 1: transmittance only; the lane values a of every visited row are recorded for pass 2.
        int64_t need = 0;
        for (int64_t m = bins.start[w]; m < bins.start[w + 1]; ++m) {
          const Box& b = bins.boxes[bins.members[m]];
          need += (std::min(b.i1, xhi) - std::max(b.i0, xlo) + 1) * (b.j1 - b.j0 + 1) * (b.k1 - b.k0 + 1);
        }
        if (static_cast<int64_t>(rec.size()) < need) rec.resize(need);
        scalar_t* recp = rec.data();
        for (int64_t m = bins.start[w]; m < bins.start[w + 1]; ++m) {
          const int64_t g_ = bins.members[m];
          const Box& b = bins.boxes[g_];
          Grid gg = g;  // this Gaussian's cut-off
          gg.cut2 = in.cut2[g_];
          visit_rows<scalar_t>(mu + 3 * g_, P + 6 * g_, op[g_], b, std::max(b.i0, xlo), std::min(b.i1, xhi), gg,
                               n * V, WholeRows{}, [&](int64_t v, int64_t len, const scalar_t* ab) {
            double* t = trv + v;
            for (int64_t u = 0; u < len; ++u) t[u] *= 1.0 - static_cast<double>(ab[u]);
            std::memcpy(recp, ab, len * sizeof(scalar_t));
            recp += len;
          });
        }
        // Threshold a little loosely on the double T (the exact test, on the rounded occupancy, follows pass 2).
        Kept& out = kept[w];
        std::fill(row_lo.begin(), row_lo.end(), static_cast<int32_t>(g.Z));
        std::fill(row_hi.begin(), row_hi.end(), -1);
        for (int64_t u = 0; u < len; ++u) {
          const double T = tr[u];
          if (T < 1.0 && 1.0 - T >= min_occupancy - 1e-6) {
            slot[u] = static_cast<int32_t>(out.voxel.size());
            out.voxel.push_back(v0 + u);
            const int32_t k = static_cast<int32_t>(u % g.Z);
            row_lo[u / g.Z] = std::min(row_lo[u / g.Z], k);
            row_hi[u / g.Z] = k;
          } else {
            slot[u] = -1;
          }
        }
        const int64_t K = static_cast<int64_t>(out.voxel.size());
        if (K == 0) continue;
        // Pass 2: mass and class sums for the kept voxels only.
        ms.assign(K, 0.0);
        mix.assign(K * W, scalar_t(0));
        const int32_t* slotv = slot.data() - v0;
        auto kept_range = [&](int64_t i, int64_t j, int64_t& klo, int64_t& khi) {
          const int64_t r = (i - xlo) * g.Y + j;
          klo = std::max<int64_t>(klo, row_lo[r]);
          khi = std::min<int64_t>(khi, row_hi[r]);
          return klo <= khi;
        };
        const scalar_t* replay = rec.data();
        for (int64_t m = bins.start[w]; m < bins.start[w + 1]; ++m) {
          const int64_t g_ = bins.members[m];
          const Box& b = bins.boxes[g_];
          const scalar_t* cg = cl + C * ((g_ / Q / num_times) * Q + g_ % Q);
          scalar_t csum = 0;
          for (int64_t cc = 0; cc < C; ++cc) { c[cc] = cg[cc]; csum += cg[cc]; }
          const scalar_t* cp = c.data();
          Grid gg = g;
          gg.cut2 = in.cut2[g_];
          replay_rows<scalar_t>(mu + 3 * g_, P + 6 * g_, b, std::max(b.i0, xlo), std::min(b.i1, xhi), gg,
                                n * V, replay, kept_range, [&](int64_t v, int64_t len, const scalar_t* ab) {
            for (int64_t u = 0; u < len; ++u) {
              const int32_t k = slotv[v + u];
              const scalar_t a = ab[u];
              if (k < 0 || a == scalar_t(0)) continue;
              ms[k] += static_cast<double>(a) * csum;
              scalar_t* mk = mix.data() + k * W;
              if (W == kPadded) {
                for (int64_t cc = 0; cc < kPadded; ++cc) mk[cc] += a * cp[cc];
              } else {
                for (int64_t cc = 0; cc < W; ++cc) mk[cc] += a * cp[cc];
              }
            }
          });
        }
        // The dense output's values and their argmax (the first maximum, as torch.argmax), then splat.py's
        // dense selection exactly: occupancy = 1 - free in scalar_t, >= the threshold rounded to scalar_t
        // (as torch compares with a Python float), > 0 when the threshold is 0, label allowed.
        const scalar_t thr = static_cast<scalar_t>(min_occupancy);
        int64_t kept_n = 0;
        for (int64_t k = 0; k < K; ++k) {
          const double T = tr[out.voxel[k] - v0], M = ms[k];
          const scalar_t occ = scalar_t(1) - static_cast<scalar_t>(T);
          if (!(occ >= thr) || (min_occupancy == 0 && !(occ > 0))) continue;
          const scalar_t f = M > 0 ? static_cast<scalar_t>((1.0 - T) / M) : scalar_t(0);
          for (int64_t cc = 0; cc < C; ++cc) sem[cc] = mix[k * W + cc] * f;
          int64_t best = 0;
          for (int64_t cc = 1; cc < C; ++cc) if (sem[cc] > sem[best]) best = cc;
          if (allow != nullptr && !allow[best]) continue;
          out.voxel[kept_n++] = out.voxel[k];
          out.label.push_back(best);
          out.occupancy.push_back(occ);
        }
        out.voxel.resize(kept_n);
      }
    });

    // Concatenate the work items' voxels (work items are in flat voxel order).
    std::vector<int64_t> offset(N * ntiles + 1, 0);
    for (int64_t w = 0; w < N * ntiles; ++w) offset[w + 1] = offset[w] + static_cast<int64_t>(kept[w].voxel.size());
    const int64_t total = offset[N * ntiles];
    index_t = at::empty({total, 5}, means.options().dtype(at::kLong));
    label_t = at::empty({total}, means.options().dtype(at::kLong));
    prob_t = at::empty({total}, means.options());
    centre_t = at::empty({total, 3}, means.options());
    int64_t* io = index_t.data_ptr<int64_t>();
    int64_t* lo = label_t.data_ptr<int64_t>();
    scalar_t* po = prob_t.data_ptr<scalar_t>();
    scalar_t* co = centre_t.data_ptr<scalar_t>();
    const scalar_t* cx = centre_x.contiguous().data_ptr<scalar_t>();
    const scalar_t* cy = centre_y.contiguous().data_ptr<scalar_t>();
    const scalar_t* cz = centre_z.contiguous().data_ptr<scalar_t>();
    for (int64_t w = 0; w < N * ntiles; ++w) {  // serial: a copy, cheaper than waking threads
      const Kept& k = kept[w];
      std::copy(k.occupancy.begin(), k.occupancy.end(), po + offset[w]);
      std::copy(k.label.begin(), k.label.end(), lo + offset[w]);
      for (size_t u = 0; u < k.voxel.size(); ++u) {
        const int64_t n = k.voxel[u] / V, v = k.voxel[u] % V;
        const int64_t r = offset[w] + static_cast<int64_t>(u);
        const int64_t i = v / (g.Y * g.Z), j = (v / g.Z) % g.Y, kk = v % g.Z;
        int64_t* row = io + 5 * r;
        row[0] = n / num_times; row[1] = n % num_times; row[2] = i; row[3] = j; row[4] = kk;
        co[3 * r] = cx[i]; co[3 * r + 1] = cy[j]; co[3 * r + 2] = cz[kk];
      }
    }
  });
  return {index_t, label_t, prob_t, centre_t};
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
    constexpr int64_t kChunkGaussians = 16;
    parallel_items((N * Q + kChunkGaussians - 1) / kChunkGaussians, [&](int64_t cs, int64_t ce) {
      std::vector<scalar_t> acc_c(C);
      for (int64_t g_ = cs * kChunkGaussians; g_ < std::min(ce * kChunkGaussians, N * Q); ++g_) {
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

// The kernels touch no Python object, so they run with the GIL released: a splat (tens to hundreds of ms) must
// not stall the caller's other Python threads (in gem_node: the executor taking camera messages, the query
// service) as torch's own ops do not.
PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  using release_gil = py::call_guard<py::gil_scoped_release>;
  m.def("forward", &splat_forward, "Gaussian-to-voxel splat forward (CPU)", release_gil());
  m.def("sparse_forward", &splat_sparse_forward,
        "Inference-only sparse splat (CPU): indices, labels, occupancy and centres of the occupied voxels",
        release_gil());
  m.def("backward", &splat_backward, "Gaussian-to-voxel splat backward (CPU)", release_gil());
}
