// The test driver of tests/test_cpp_runtime.py: runs one operation of dualcam_runtime.hpp on raw
// float64 files written by the test (numpy's tofile), writes raw float64 results, and prints
// "ok" or "error<TAB>key<TAB>message" on its first line of stdout.
//
//   runtime_driver load CALIB [nolut]
//   runtime_driver map_points CALIB IN OUT exact|lut        IN: N x 2            OUT: N x 2
//   runtime_driver map_boxes CALIB IN OUT SAMPLES exact|lut  IN: N x 4            OUT: N x 4
//   runtime_driver map_points_depth CALIB IN OUT             IN: N x 3 (x, y, d)  OUT: N x 2
//   runtime_driver map_boxes_depth CALIB IN OUT SAMPLES      IN: N x 5 (box, d)   OUT: N x 4
//   runtime_driver map_boxes_height CALIB IN OUT SAMPLES     IN: N x 5 (box, h)   OUT: N x 5 (box, depth)
//   runtime_driver map_boxes_class_height CALIB IN OUT SAMPLES
//       IN: [K, K x (class, h), N x 5 (box, class)]   OUT: N x 5 (box, depth)
//   runtime_driver fuse_mapped REGION IN OUT                 frames [n, m, zeta, n x 4, m x 4]
//   runtime_driver fuse CALIB IN OUT exact|lut [HEIGHTS]     frames [n, m, n x (4 + 2), m x (4 + 2)]
//       (box, score, class: classes through dualcam::class_ids, calls through throw_if_error);
//       HEIGHTS: a raw file of (class, h) pairs, FuseOptions::class_height_m
//   runtime_driver inside REGION IN OUT                      IN: N x 4            OUT: N (0 or 1)
//   runtime_driver camera CALIB IN OUT narrow|wide OP        one camera's lens model alone, OP:
//       undistort (IN: N x 2 pixels), distort (IN: N x 2 ideal pixels), project (IN: N x 3)  OUT: N x 2
// REGION is a calib.yaml (its R0) or a raw file [K, K x 2 vertices, bbox 4].
#include <cstdio>
#include <cstdlib>
#include <string>
#include <vector>

#include "dualcam_runtime.hpp"

namespace {

std::vector<double> read_f64(const char* path) {
  std::vector<double> v;
  std::FILE* f = std::fopen(path, "rb");
  if (!f) return v;
  double buf[4096];
  std::size_t got;
  while ((got = std::fread(buf, sizeof(double), 4096, f)) > 0) v.insert(v.end(), buf, buf + got);
  std::fclose(f);
  return v;
}

void write_f64(const char* path, const std::vector<double>& v) {
  std::FILE* f = std::fopen(path, "wb");
  if (!f) std::exit(5);
  if (!v.empty()) std::fwrite(v.data(), sizeof(double), v.size(), f);
  std::fclose(f);
}

int report(const dualcam::Error& e) {
  if (e) {
    std::printf("error\t%s\t%s\n", e.key.c_str(), e.message().c_str());
  } else {
    std::printf("ok\n");
  }
  return 0;
}

std::string num(double v) {
  char b[40];
  std::snprintf(b, sizeof b, "%.17g", v);
  return b;
}

bool load_region(const std::string& arg, dualcam::Region& region, dualcam::Error& err) {
  if (arg.size() > 5 && arg.substr(arg.size() - 5) == ".yaml") {
    dualcam::LoadOptions o;
    o.lookup_table = false;
    dualcam::Rig rig = dualcam::Rig::load(arg, err, o);
    region = rig.region;
    return !err;
  }
  std::vector<double> v = read_f64(arg.c_str());
  std::size_t k = static_cast<std::size_t>(v.at(0));
  std::vector<dualcam::Point> poly(k);
  for (std::size_t i = 0; i < k; ++i) poly[i] = {v.at(1 + 2 * i), v.at(2 + 2 * i)};
  std::size_t b = 1 + 2 * k;
  region = dualcam::Region::make(poly, {v.at(b), v.at(b + 1), v.at(b + 2), v.at(b + 3)}, err);
  return !err;
}

std::vector<dualcam::Box> boxes_of(const double* p, std::size_t n, std::size_t stride) {
  std::vector<dualcam::Box> b(n);
  for (std::size_t i = 0; i < n; ++i) b[i] = {p[i * stride], p[i * stride + 1], p[i * stride + 2], p[i * stride + 3]};
  return b;
}

void put_boxes(std::vector<double>& out, const std::vector<dualcam::Box>& b) {
  for (const auto& x : b) out.insert(out.end(), {x.x0, x.y0, x.x1, x.y1});
}

}  // namespace

int main(int argc, char** argv) {
  if (argc < 3) return 2;
  std::string cmd = argv[1];
  dualcam::Error err;
  if (cmd == "fuse_mapped" || cmd == "inside") {
    dualcam::Region region;
    if (!load_region(argv[2], region, err)) return report(err);
    std::vector<double> in = read_f64(argv[3]), out;
    if (cmd == "inside") {
      for (std::size_t i = 0; i + 3 < in.size(); i += 4)
        out.push_back(region.contains_box({in[i], in[i + 1], in[i + 2], in[i + 3]}) ? 1.0 : 0.0);
      write_f64(argv[4], out);
      return report(err);
    }
    dualcam::FusionResult res;
    for (std::size_t p = 0; p < in.size();) {
      std::size_t n = static_cast<std::size_t>(in[p]), m = static_cast<std::size_t>(in[p + 1]);
      double zeta = in[p + 2];
      std::vector<dualcam::Box> nb = boxes_of(&in[p + 3], n, 4), wb = boxes_of(&in[p + 3 + 4 * n], m, 4);
      p += 3 + 4 * (n + m);
      err = dualcam::fuse_mapped({nb, {}, {}}, {wb, {}, {}}, region, zeta, res);
      if (err) return report(err);
      out.push_back(static_cast<double>(res.index.size()));
      for (std::size_t k = 0; k < res.index.size(); ++k) {
        out.push_back(res.source[k]);
        out.push_back(static_cast<double>(res.index[k]));
      }
      out.push_back(static_cast<double>(res.dropped_unmappable.size()));
      for (std::size_t u : res.dropped_unmappable) out.push_back(static_cast<double>(u));
    }
    write_f64(argv[4], out);
    return report(err);
  }

  dualcam::LoadOptions opt;
  bool lut = (cmd == "load" && !(argc > 3 && std::string(argv[3]) == "nolut")) ||
             ((cmd == "map_boxes" || cmd == "map_points") && std::string(argv[argc - 1]) == "lut") ||
             (cmd == "fuse" && argc > 5 && std::string(argv[5]) == "lut");
  bool exact = std::string(argv[argc - 1]) == "exact";
  opt.lookup_table = lut;
  dualcam::Rig rig = dualcam::Rig::load(argv[2], err, opt);
  if (cmd == "load") {
    if (err) return report(err);
    std::printf("ok\n");
    std::printf("zeta %s\n", num(rig.zeta).c_str());
    std::printf("depth_range %s %s %d\n", num(rig.depth_range_m[0]).c_str(), num(rig.depth_range_m[1]).c_str(),
                rig.file_has_depth_range ? 1 : 0);
    std::printf("extrinsics %d\n", rig.has_extrinsics ? 1 : 0);
    std::printf("models %s %s\n", rig.narrow.lens->name, rig.wide.lens->name);
    const auto& t = rig.lut();
    std::printf("lut %d %d %s %s\n", t.ny, t.nx, num(t.step_px).c_str(), num(t.max_error_px).c_str());
    std::printf("region %zu\n", rig.region.polygon().size());
    std::printf("verdict %s\n", rig.verdict.empty() ? "-" : rig.verdict.c_str());
    std::printf("failed_checks");
    for (const std::string& c : rig.failed_checks) std::printf("\t%s", c.c_str());
    std::printf("\n");
    return 0;
  }
  if (err) return report(err);
  std::vector<double> in = read_f64(argv[3]), out;
  const char* out_path = argv[4];
  if (cmd == "map_points") {
    for (std::size_t i = 0; i + 1 < in.size(); i += 2) {
      dualcam::Point q = exact ? rig.map_point_exact({in[i], in[i + 1]}) : rig.map_point({in[i], in[i + 1]});
      out.insert(out.end(), {q.x, q.y});
    }
  } else if (cmd == "map_boxes") {
    int s = std::atoi(argv[5]);
    std::vector<dualcam::Box> b = boxes_of(in.data(), in.size() / 4, 4), mapped;
    err = std::string(argv[6]) == "exact" ? rig.map_boxes_exact(b, mapped, s) : rig.map_boxes(b, mapped, s);
    put_boxes(out, mapped);
  } else if (cmd == "map_points_depth") {
    std::vector<dualcam::Point> p;
    std::vector<double> d;
    for (std::size_t i = 0; i + 2 < in.size(); i += 3) {
      p.push_back({in[i], in[i + 1]});
      d.push_back(in[i + 2]);
    }
    std::vector<dualcam::Point> q;
    err = rig.map_points_at_depth(p, d, q);
    for (const auto& x : q) out.insert(out.end(), {x.x, x.y});
  } else if (cmd == "map_boxes_depth" || cmd == "map_boxes_height") {
    int s = std::atoi(argv[5]);
    std::size_t n = in.size() / 5;
    std::vector<dualcam::Box> b = boxes_of(in.data(), n, 5), mapped;
    std::vector<double> d(n), z;
    for (std::size_t i = 0; i < n; ++i) d[i] = in[i * 5 + 4];
    if (cmd == "map_boxes_depth") {
      err = rig.map_boxes_at_depth(b, d, mapped, s);
      put_boxes(out, mapped);
    } else {
      err = rig.map_boxes_from_height(b, d, mapped, s);
      if (!err) err = rig.box_depths(b, d, z);
      for (std::size_t i = 0; i < mapped.size(); ++i)
        out.insert(out.end(), {mapped[i].x0, mapped[i].y0, mapped[i].x1, mapped[i].y1, z[i]});
    }
  } else if (cmd == "map_boxes_class_height") {
    int s = std::atoi(argv[5]);
    std::size_t k = static_cast<std::size_t>(in.at(0)), n = (in.size() - 1 - 2 * k) / 5;
    std::vector<dualcam::ClassHeight> heights(k);
    for (std::size_t i = 0; i < k; ++i)
      heights[i] = {static_cast<std::int64_t>(in[1 + 2 * i]), in[2 + 2 * i]};
    const double* bd = &in[1 + 2 * k];
    std::vector<dualcam::Box> b = boxes_of(bd, n, 5), mapped;
    std::vector<std::int64_t> classes(n);
    for (std::size_t i = 0; i < n; ++i) classes[i] = static_cast<std::int64_t>(bd[5 * i + 4]);
    std::vector<double> z;
    err = rig.map_boxes_from_height(b, heights, classes, mapped, s);
    if (!err) err = rig.box_depths(b, heights, classes, z);
    for (std::size_t i = 0; i < mapped.size(); ++i)
      out.insert(out.end(), {mapped[i].x0, mapped[i].y0, mapped[i].x1, mapped[i].y1, z[i]});
  } else if (cmd == "fuse") {
    dualcam::FusionResult res;
    std::vector<dualcam::ClassHeight> heights;
    if (argc > 6) {
      std::vector<double> h = read_f64(argv[6]);
      for (std::size_t i = 0; i + 1 < h.size(); i += 2) heights.push_back({static_cast<std::int64_t>(h[i]), h[i + 1]});
    }
    dualcam::FuseOptions options;
    options.class_height_m = heights;
    for (std::size_t p = 0; p < in.size();) {
      std::size_t n = static_cast<std::size_t>(in[p]), m = static_cast<std::size_t>(in[p + 1]);
      const double* nd = &in[p + 2];
      const double* wd = nd + 6 * n;
      p += 2 + 6 * (n + m);
      std::vector<dualcam::Box> nb = boxes_of(nd, n, 6), wb = boxes_of(wd, m, 6);
      std::vector<double> ns(n), ws(m), nlabel(n), wlabel(m);
      for (std::size_t i = 0; i < n; ++i) {
        ns[i] = nd[6 * i + 4];
        nlabel[i] = nd[6 * i + 5];
      }
      for (std::size_t j = 0; j < m; ++j) {
        ws[j] = wd[6 * j + 4];
        wlabel[j] = wd[6 * j + 5];
      }
      std::vector<std::int64_t> nc, wc;
      try {  // the throwing convenience: a Failure exactly where the calls return an Error
        dualcam::throw_if_error(dualcam::class_ids(nlabel, nc, "narrow_classes"));
        dualcam::throw_if_error(dualcam::class_ids(wlabel, wc, "wide_classes"));
        dualcam::throw_if_error(rig.fuse({nb, ns, nc}, {wb, ws, wc}, res, options));
      } catch (const dualcam::Failure& f) {
        err = f.error;
        if (f.what() != err.message()) return 4;
        break;
      }
      out.push_back(static_cast<double>(res.index.size()));
      for (std::size_t k = 0; k < res.index.size(); ++k)
        out.insert(out.end(), {static_cast<double>(res.source[k]), static_cast<double>(res.index[k]), res.scores[k],
                               static_cast<double>(res.classes[k]), res.boxes[k].x0, res.boxes[k].y0, res.boxes[k].x1,
                               res.boxes[k].y1});
      out.push_back(static_cast<double>(res.dropped_unmappable.size()));
      for (std::size_t u : res.dropped_unmappable) out.push_back(static_cast<double>(u));
    }
  } else if (cmd == "camera") {
    const dualcam::Camera& cam = std::string(argv[5]) == "narrow" ? rig.narrow : rig.wide;
    const std::string op = argv[6];
    const std::size_t dim = op == "project" ? 3 : 2;
    for (std::size_t i = 0; i + dim <= in.size(); i += dim) {
      dualcam::Point q = op == "project"     ? cam.project(in[i], in[i + 1], in[i + 2])
                         : op == "undistort" ? cam.undistort({in[i], in[i + 1]})
                                             : cam.distort({in[i], in[i + 1]});
      out.insert(out.end(), {q.x, q.y});
    }
  } else {
    return 2;
  }
  write_f64(out_path, out);
  return report(err);
}
