// fuse_example CALIB NARROW WIDE: one frame pair's detections fused as the detector runtime does it.
// NARROW, WIDE: text files of one camera's detections, one per line "class score x0 y0 x1 y1"
// (that camera's pixels). Prints the fused set, one box per line, "source index class score x0 y0
// x1 y1" in wide pixels (source narrow or wide, index the line in its file, from 0), then
// "unmappable i ..." for narrow boxes with no wide pixel.
//
//   INC=$(python -c 'import dualcam_calib.runtime as r; print(r.cpp_include_dir())')
//   g++ -std=c++17 -O2 -I"$INC" docs/cpp/fuse_example.cpp -o fuse_example
//   ./fuse_example calib.yaml narrow.txt wide.txt
#include <cstdint>
#include <cstdio>
#include <vector>

#include "dualcam_runtime.hpp"

namespace {

struct Frame {
  std::vector<dualcam::Box> boxes;
  std::vector<double> scores;
  std::vector<std::int64_t> classes;
};

bool read(const char* path, Frame& f) {
  std::FILE* in = std::fopen(path, "r");
  if (!in) {
    std::fprintf(stderr, "%s: cannot read file\n", path);
    return false;
  }
  long cls;
  double score, x0, y0, x1, y1;
  int got;
  while ((got = std::fscanf(in, "%ld %lf %lf %lf %lf %lf", &cls, &score, &x0, &y0, &x1, &y1)) == 6) {
    f.classes.push_back(cls);
    f.scores.push_back(score);
    f.boxes.push_back({x0, y0, x1, y1});
  }
  std::fclose(in);
  if (got != EOF) {
    std::fprintf(stderr, "%s: line %zu: expected 'class score x0 y0 x1 y1'\n", path, f.boxes.size() + 1);
    return false;
  }
  return true;
}

}  // namespace

int main(int argc, char** argv) {
  if (argc != 4) {
    std::fprintf(stderr, "usage: fuse_example CALIB NARROW WIDE\n");
    return 2;
  }
  dualcam::Error err;
  const dualcam::Rig rig = dualcam::Rig::load(argv[1], err);  // with the lookup table (the default)
  if (err) {
    std::fprintf(stderr, "%s\n", err.message().c_str());
    return 2;
  }
  Frame narrow, wide;
  if (!read(argv[2], narrow) || !read(argv[3], wide)) return 2;

  // maps the narrow boxes' outlines into the wide frame, then Algorithm 1 with the file's zeta
  dualcam::FusionResult fused;
  err = rig.fuse({narrow.boxes, narrow.scores, narrow.classes}, {wide.boxes, wide.scores, wide.classes}, fused);
  if (err) {
    std::fprintf(stderr, "%s\n", err.message().c_str());
    return 2;
  }
  for (std::size_t k = 0; k < fused.boxes.size(); ++k) {
    const dualcam::Box& b = fused.boxes[k];
    std::printf("%s %zu %lld %.6f %.9f %.9f %.9f %.9f\n", fused.source[k] == dualcam::kNarrow ? "narrow" : "wide",
                fused.index[k], static_cast<long long>(fused.classes[k]), fused.scores[k], b.x0, b.y0, b.x1, b.y1);
  }
  std::printf("unmappable");
  for (std::size_t i : fused.dropped_unmappable) std::printf(" %zu", i);
  std::printf("\n");
  return 0;
}
