// map_points CALIB: reads narrow pixels "x y", one per line, on stdin and prints the wide pixel
// of each, "u v" with 9 decimals ("nan nan" where the chain has none), by the exact chain
// (undistort, H_wide_from_narrow, distort): what the Python runtime's
// RigCalibration.load(CALIB, lookup_table=False).map_points gives, so that any script can check
// the header against it.
//
//   INC=$(python -c 'import dualcam_calib.runtime as r; print(r.cpp_include_dir())')
//   g++ -std=c++17 -O2 -I"$INC" docs/cpp/map_points.cpp -o map_points
//   printf '960 540\n-0.5 -0.5\n' | ./map_points calib.yaml
#include <cmath>
#include <cstdio>
#include <cstring>

#include "dualcam_runtime.hpp"

namespace {

void print(double v, char end) {
  if (std::isnan(v)) std::printf("nan%c", end);
  else std::printf("%.9f%c", v, end);
}

}  // namespace

int main(int argc, char** argv) {
  if (argc != 2) {
    std::fprintf(stderr, "usage: map_points CALIB < points\n");
    return 2;
  }
  dualcam::LoadOptions options;
  options.lookup_table = false;  // the exact chain for every point
  dualcam::Error err;
  dualcam::Rig rig = dualcam::Rig::load(argv[1], err, options);
  if (err) {
    std::fprintf(stderr, "%s\n", err.message().c_str());
    return 2;
  }
  char line[4096];
  for (long n = 1; std::fgets(line, sizeof line, stdin); ++n) {
    double x, y;
    char rest;
    int got = std::sscanf(line, "%lf %lf %c", &x, &y, &rest);
    if (got == EOF) continue;  // a blank line
    if (got != 2) {
      std::fprintf(stderr, "stdin: line %ld: expected 'x y', got %.40s", n, line);
      return 2;
    }
    dualcam::Point q = rig.map_point({x, y});
    print(q.x, ' ');
    print(q.y, '\n');
  }
  return 0;
}
