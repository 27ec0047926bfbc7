// Timing of dualcam_runtime.hpp for bench/cpp_runtime.py: load, box mapping, fusion and
// per-point mapping on one frame pair; prints one JSON object (microseconds, medians; the boxes
// each way keeps, as [source, index] pairs).
//
//   runtime_bench CALIB FRAME REPEATS
//   runtime_bench points CALIB POINTS REPEATS      (the per-point times alone)
// FRAME: text, the numbers n, m, n x 4 narrow boxes, m x 4 wide boxes, P, P x 2 points;
// POINTS: text, P, P x 2 points.
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <string>
#include <vector>

#include "dualcam_runtime.hpp"

namespace {

// the frame's numbers, whitespace-separated (written with repr: they read back exactly)
std::vector<double> read_numbers(const char* path) {
  std::vector<double> v;
  std::FILE* f = std::fopen(path, "r");
  if (!f) return v;
  for (double x; std::fscanf(f, "%lf", &x) == 1;) v.push_back(x);
  std::fclose(f);
  return v;
}

volatile double sink = 0.0;  // keeps the optimiser from dropping the timed work

// median wall time of fn() in microseconds, over `repeats` runs of `inner` calls each
template <class F>
double median_us(F&& fn, int repeats, int inner = 1) {
  std::vector<double> t;
  fn();  // warm-up
  for (int r = 0; r < repeats; ++r) {
    auto a = std::chrono::steady_clock::now();
    for (int k = 0; k < inner; ++k) fn();
    auto b = std::chrono::steady_clock::now();
    t.push_back(std::chrono::duration<double, std::micro>(b - a).count() / inner);
  }
  std::nth_element(t.begin(), t.begin() + static_cast<long>(t.size() / 2), t.end());
  return t[t.size() / 2];
}

struct PerPoint {
  double exact_us, lut_us;
};

// per point: batches of 1,000 of the points in turn (a batch of ~0.2 ms is rarely preempted on
// a shared machine, all 20,000 at once often is); the exact chain and the rig's default (table)
PerPoint per_point_us(const dualcam::Rig& rig, const std::vector<dualcam::Point>& pts, int repeats) {
  const std::size_t np = pts.size(), batch = std::min<std::size_t>(1000, np);
  std::size_t at = 0;
  auto next = [&] { return at = (at + batch) % (np - batch + 1); };
  double exact = median_us([&] {
                   const std::size_t a = next();
                   for (std::size_t i = a; i < a + batch; ++i) sink = sink + rig.map_point_exact(pts[i]).x;
                 }, std::max(50, repeats)) / static_cast<double>(batch);
  double lut = median_us([&] {
                 const std::size_t a = next();
                 for (std::size_t i = a; i < a + batch; ++i) sink = sink + rig.map_point(pts[i]).x;
               }, std::max(50, repeats), 10) / static_cast<double>(batch);
  return {exact, lut};
}

std::vector<dualcam::Point> points_of(const double* pp) {
  std::vector<dualcam::Point> pts(static_cast<std::size_t>(pp[0]));
  for (std::size_t i = 0; i < pts.size(); ++i) pts[i] = {pp[1 + 2 * i], pp[2 + 2 * i]};
  return pts;
}

int points_only(const char* calib, const char* points, int repeats) {
  std::vector<double> f = read_numbers(points);
  if (f.empty()) return 2;
  dualcam::Error err;
  dualcam::Rig rig = dualcam::Rig::load(calib, err);
  if (err) {
    std::fprintf(stderr, "%s\n", err.message().c_str());
    return 3;
  }
  std::vector<dualcam::Point> pts = points_of(f.data());
  PerPoint t = per_point_us(rig, pts, repeats);
  std::printf("{\"point_exact_us\": %.5f, \"point_lut_us\": %.5f, \"points\": %zu, \"lut_max_error_px\": %.6g}\n",
              t.exact_us, t.lut_us, pts.size(), rig.lut().max_error_px);
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  if (argc >= 5 && std::string(argv[1]) == "points") return points_only(argv[2], argv[3], std::atoi(argv[4]));
  if (argc < 4) return 2;
  int repeats = std::atoi(argv[3]);
  std::vector<double> f = read_numbers(argv[2]);
  std::size_t n = static_cast<std::size_t>(f[0]), m = static_cast<std::size_t>(f[1]);
  std::vector<dualcam::Box> narrow(n), wide(m);
  for (std::size_t i = 0; i < n; ++i) narrow[i] = {f[2 + 4 * i], f[3 + 4 * i], f[4 + 4 * i], f[5 + 4 * i]};
  const double* w = &f[2 + 4 * n];
  for (std::size_t j = 0; j < m; ++j) wide[j] = {w[4 * j], w[4 * j + 1], w[4 * j + 2], w[4 * j + 3]};
  std::vector<dualcam::Point> pts = points_of(w + 4 * m);

  dualcam::Error err;
  dualcam::Rig rig = dualcam::Rig::load(argv[1], err);
  if (err) {
    std::fprintf(stderr, "%s\n", err.message().c_str());
    return 3;
  }
  dualcam::LoadOptions exact_opt;
  exact_opt.lookup_table = false;
  dualcam::Rig exact = dualcam::Rig::load(argv[1], err, exact_opt);

  std::vector<dualcam::Box> mapped, mapped_exact;
  rig.map_boxes(narrow, mapped);
  exact.map_boxes_exact(narrow, mapped_exact);
  double lut_vs_exact = 0.0;
  for (std::size_t i = 0; i < n; ++i)
    lut_vs_exact = std::max({lut_vs_exact, std::fabs(mapped[i].x0 - mapped_exact[i].x0), std::fabs(mapped[i].y0 - mapped_exact[i].y0),
                             std::fabs(mapped[i].x1 - mapped_exact[i].x1), std::fabs(mapped[i].y1 - mapped_exact[i].y1)});
  dualcam::FusionResult res, res_exact;
  rig.fuse({narrow, {}, {}}, {wide, {}, {}}, res);
  exact.fuse({narrow, {}, {}}, {wide, {}, {}}, res_exact);
  std::size_t kept_n = 0, kept_w = 0;
  for (auto s : res.source) (s == dualcam::kNarrow ? kept_n : kept_w)++;

  double t_load = median_us([&] { dualcam::Rig r = dualcam::Rig::load(argv[1], err); sink = sink + r.zeta; }, std::max(5, repeats / 20));
  double t_load_exact =
      median_us([&] { dualcam::Rig r = dualcam::Rig::load(argv[1], err, exact_opt); sink = sink + r.zeta; }, std::max(5, repeats / 20));
  double t_map = median_us([&] { rig.map_boxes(narrow, mapped); sink = sink + mapped[0].x0; }, repeats, 10);
  double t_map_exact = median_us([&] { exact.map_boxes_exact(narrow, mapped_exact); sink = sink + mapped_exact[0].x0; }, repeats, 2);
  double t_fuse = median_us([&] { dualcam::fuse_mapped({mapped, {}, {}}, {wide, {}, {}}, rig.region, rig.zeta, res); sink = sink + res.index.size(); },
                            repeats, 10);
  double t_all = median_us([&] { rig.fuse({narrow, {}, {}}, {wide, {}, {}}, res); sink = sink + res.index.size(); }, repeats, 10);
  double t_all_exact = median_us([&] { exact.fuse({narrow, {}, {}}, {wide, {}, {}}, res_exact); sink = sink + res_exact.index.size(); }, repeats, 2);
  dualcam::FuseOptions size;
  const double height_m[1] = {0.3};
  size.object_height_m = height_m;
  if (dualcam::Error e = rig.fuse({narrow, {}, {}}, {wide, {}, {}}, res, size)) {
    std::fprintf(stderr, "%s\n", e.message().c_str());
    return 3;
  }
  double t_size = median_us([&] { rig.fuse({narrow, {}, {}}, {wide, {}, {}}, res, size); sink = sink + res.index.size(); },
                            std::max(5, repeats / 10));
  const PerPoint per_point = per_point_us(rig, pts, repeats);
  const double t_point_exact = per_point.exact_us, t_point_lut = per_point.lut_us;
  const auto& lut = rig.lut();
  rig.fuse({narrow, {}, {}}, {wide, {}, {}}, res);
  exact.fuse({narrow, {}, {}}, {wide, {}, {}}, res_exact);
  auto kept = [](const dualcam::FusionResult& r) {
    std::string s = "[";
    for (std::size_t k = 0; k < r.index.size(); ++k)
      s += (k ? ", [" : "[") + std::to_string(static_cast<int>(r.source[k])) + ", " + std::to_string(r.index[k]) + "]";
    return s + "]";
  };
  std::printf("{\"narrow\": %zu, \"wide\": %zu, \"kept_narrow\": %zu, \"kept_wide\": %zu, \"lut_nodes\": [%d, %d], "
              "\"lut_step_px\": %.6g, \"lut_max_error_px\": %.6g, \"lut_vs_exact_boxes_px\": %.6g, "
              "\"same_kept_lut_exact\": %s, \"load_us\": %.3f, \"load_exact_us\": %.3f, \"map_us\": %.3f, "
              "\"map_exact_us\": %.3f, \"fuse_us\": %.3f, \"map_fuse_us\": %.3f, \"map_fuse_exact_us\": %.3f, "
              "\"map_fuse_size_exact_us\": %.3f, \"point_exact_us\": %.5f, \"point_lut_us\": %.5f, \"points\": %zu, "
              "\"kept\": %s, \"kept_exact\": %s}\n",
              n, m, kept_n, kept_w, lut.ny, lut.nx, lut.step_px, lut.max_error_px, lut_vs_exact,
              res.index == res_exact.index && res.source == res_exact.source ? "true" : "false", t_load, t_load_exact, t_map,
              t_map_exact, t_fuse, t_all, t_all_exact, t_size, t_point_exact, t_point_lut, pts.size(), kept(res).c_str(),
              kept(res_exact).c_str());
  return 0;
}
