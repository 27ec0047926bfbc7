// dualcam_runtime.hpp - the dualcam-calib detector runtime in C++17, one header, standard
// library only: read calib.yaml (schema dualcam-calib/1), map narrow-camera pixels and boxes into
// the wide camera, fuse the two detectors' boxes (Algorithm 1). The same rules and numbers as the
// Python runtime (dualcam_calib.runtime: calibfile.py, mapping.py, fusion.py, rig.py).
//
//     // g++ -std=c++17 -O2 -I"$(python -c 'import dualcam_calib.runtime as r; print(r.cpp_include_dir())')"
//     #include "dualcam_runtime.hpp"
//     dualcam::Error err;
//     const dualcam::Rig rig = dualcam::Rig::load("calib.yaml", err);    // no exceptions
//     if (err) { std::fprintf(stderr, "%s\n", err.message().c_str()); return 2; }
//     dualcam::FusionResult fused;                // boxes, source, index, scores, classes
//     err = rig.fuse({narrow_boxes, narrow_scores, narrow_classes},
//                    {wide_boxes, wide_scores, wide_classes}, fused);
//
// Conventions (those of the Python package): a pixel is (x, y) = (column, row), the centre of the
// top-left pixel at (0, 0); boxes are x0, y0, x1, y1 with x1 >= x0, y1 >= y0; transforms are
// named dst_from_src. Every function that can fail returns an Error (empty when it did not):
// `load` names the file, the key and the reason, in the Python reader's words; the other calls
// refuse what the Python runtime refuses with its InputError's words. With exceptions enabled,
// `load_or_throw` and `throw_if_error(call(...))` throw a dualcam::Failure in the same cases.
//
// Build with IEEE arithmetic: -ffast-math is refused (the fusion rule's predicates are exact).
// For results bit-identical to the Python runtime's keep floating-point contraction off (GCC's
// default with -std=c++17; this header switches it off for clang).

#ifndef DUALCAM_RUNTIME_HPP
#define DUALCAM_RUNTIME_HPP

#if defined(__FAST_MATH__)
#error "dualcam_runtime.hpp needs IEEE floating point: do not compile it with -ffast-math"
#endif
#if defined(__clang__)
#pragma clang fp contract(off)
#endif

#include <algorithm>
#include <array>
#include <cctype>
#include <cerrno>
#include <charconv>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <limits>
#include <string>
#include <system_error>
#include <unordered_map>
#include <utility>
#include <vector>
#if defined(__cpp_exceptions)
#include <stdexcept>
#endif

namespace dualcam {

inline constexpr const char* kSchema = "dualcam-calib/1";
// the IoU tie tolerance of the fusion rule (fusion.TIE_RTOL)
inline constexpr double kTieRtol = 1e-12;
// the objects' depth range when a calibration gives none (mapping.DEFAULT_DEPTH_RANGE_M)
inline constexpr double kDefaultDepthRangeM[2] = {20.0, 200.0};
// the most boxes one frame may hold, per camera (fusion.MAX_BOXES): more are refused
inline constexpr std::size_t kMaxBoxes = 10000;

// The reader's limits, those of calibfile.py ("the reader's limits"): a file beyond one is
// refused with one line before any work that grows with it.
//   1. only a regular file (not a folder, FIFO or device), checked before it is opened, of at
//      most kMaxFileBytes;
//   2. no YAML anchors or aliases (the reader reads the regular form only: they are not valid
//      values there);
//   3. mappings and lists nested at most kMaxNesting deep, checked without recursion;
//   4. integers within +-2**63: one beyond is out of range, never converted;
//   5. image sides of at most kMaxImageSidePx and at most kMaxImagePixels pixels.
inline constexpr std::size_t kMaxFileBytes = std::size_t(2) << 20;
inline constexpr int kMaxNesting = 16;
inline constexpr std::int64_t kMaxImageSidePx = 65536;
inline constexpr std::int64_t kMaxImagePixels = std::int64_t(1) << 28;

struct Point {
  double x, y;
};

struct Box {
  double x0, y0, x1, y1;
};

// What went wrong: `file` (empty for an argument), `key` (the key or argument at fault, e.g.
// "cameras.narrow.distortion" or "boxes[3]"; may be empty) and `reason` (one line, naming the key).
// An Error converts to true when there is one.
struct Error {
  std::string file;
  std::string key;
  std::string reason;
  explicit operator bool() const noexcept { return !reason.empty(); }
  std::string message() const { return file.empty() ? reason : file + ": " + reason; }
};

#if defined(__cpp_exceptions)
// An Error as an exception (what(): its message), thrown by the throwing conveniences.
struct Failure : std::runtime_error {
  Error error;
  explicit Failure(const Error& e) : std::runtime_error(e.message()), error(e) {}
};
// The throwing convenience of every call that returns an Error: throw_if_error(rig.fuse(...))
// throws a Failure exactly where the call returns an Error.
inline void throw_if_error(const Error& e) {
  if (e) throw Failure(e);
}
#endif

// A read-only view of contiguous values (a std::vector, an array, or a pointer and a size).
template <class T>
struct Span {
  const T* data = nullptr;
  std::size_t size = 0;
  Span() = default;
  Span(const T* d, std::size_t n) : data(d), size(n) {}
  Span(const std::vector<T>& v) : data(v.data()), size(v.size()) {}  // NOLINT: implicit on purpose
  Span(const std::vector<T>&&) = delete;  // a view of a temporary would dangle
  template <std::size_t N>
  Span(const T (&a)[N]) : data(a), size(N) {}  // NOLINT
  const T& operator[](std::size_t i) const { return data[i]; }
  bool empty() const { return size == 0; }
};

namespace detail {

inline double nan() { return std::numeric_limits<double>::quiet_NaN(); }

// ================================================================ Python's words for values
// repr() of a float, as Python prints it (shortest round trip; exponent below 1e-4 and from 1e16)
inline std::string repr_float(double v) {
  if (std::isnan(v)) return "nan";
  if (std::isinf(v)) return v > 0 ? "inf" : "-inf";
  if (v == 0.0) return std::signbit(v) ? "-0.0" : "0.0";
  char buf[64];
  auto r = std::to_chars(buf, buf + sizeof buf, v, std::chars_format::scientific);
  std::string s(buf, r.ptr);
  std::string sign;
  if (s[0] == '-') {
    sign = "-";
    s = s.substr(1);
  }
  std::size_t e = s.find('e');
  std::string mant = s.substr(0, e);
  int exp10 = std::atoi(s.c_str() + e + 1);
  std::string digits;
  for (char c : mant)
    if (c != '.') digits += c;
  int decpt = exp10 + 1;  // digits d1 d2 ... = 0.d1d2... x 10^decpt
  std::string out;
  if (decpt > -4 && decpt <= 16) {
    if (decpt <= 0) {
      out = "0." + std::string(static_cast<std::size_t>(-decpt), '0') + digits;
    } else if (static_cast<std::size_t>(decpt) >= digits.size()) {
      out = digits + std::string(static_cast<std::size_t>(decpt) - digits.size(), '0') + ".0";
    } else {
      out = digits.substr(0, static_cast<std::size_t>(decpt)) + "." + digits.substr(static_cast<std::size_t>(decpt));
    }
  } else {
    out = digits.substr(0, 1);
    if (digits.size() > 1) out += "." + digits.substr(1);
    char eb[16];
    std::snprintf(eb, sizeof eb, "e%c%02d", exp10 < 0 ? '-' : '+', exp10 < 0 ? -exp10 : exp10);
    out += eb;
  }
  return sign + out;
}

// str.isprintable for one character (an approximation beyond the Latin-1 range: the format,
// separator, surrogate and private-use characters Python escapes)
inline bool py_printable(char32_t c) {
  if (c < 0x20 || (c >= 0x7F && c <= 0xA0) || c == 0xAD) return false;
  if (c < 0x100) return true;
  return !(c == 0x1680 || (c >= 0x2000 && c <= 0x200F) || (c >= 0x2028 && c <= 0x202F) || (c >= 0x205F && c <= 0x206F) ||
           c == 0x3000 || (c >= 0xD800 && c <= 0xF8FF) || c == 0xFEFF || (c >= 0xFFF0 && c <= 0xFFFF) ||
           (c >= 0xE0000 && c <= 0xE007F) || c >= 0xF0000);
}

inline bool decode_utf8(const std::string& s, std::vector<char32_t>& out);
inline void append_utf8(std::string& s, char32_t cp);

// repr() of a str, as Python quotes and escapes it
inline std::string repr_str(const std::string& s) {
  bool has_single = s.find('\'') != std::string::npos, has_double = s.find('"') != std::string::npos;
  char q = (has_single && !has_double) ? '"' : '\'';
  std::vector<char32_t> cps;
  if (!decode_utf8(s, cps)) {  // not UTF-8: byte by byte
    cps.clear();
    for (unsigned char ch : s) cps.push_back(ch);
  }
  std::string out(1, q);
  for (char32_t c : cps) {
    if (c == '\\') out += "\\\\";
    else if (c == static_cast<char32_t>(q)) { out += '\\'; out += q; }
    else if (c == '\n') out += "\\n";
    else if (c == '\r') out += "\\r";
    else if (c == '\t') out += "\\t";
    else if (!py_printable(c)) {
      char b[16];
      if (c < 0x100) std::snprintf(b, sizeof b, "\\x%02x", static_cast<unsigned>(c));
      else if (c < 0x10000) std::snprintf(b, sizeof b, "\\u%04x", static_cast<unsigned>(c));
      else std::snprintf(b, sizeof b, "\\U%08x", static_cast<unsigned>(c));
      out += b;
    } else append_utf8(out, c);
  }
  return out + q;
}

inline std::string repr_shape(const std::vector<std::size_t>& shape) {
  std::string s = "(";
  for (std::size_t i = 0; i < shape.size(); ++i) s += (i ? ", " : "") + std::to_string(shape[i]);
  return s + (shape.size() == 1 ? ",)" : ")");
}

inline std::string repr_list(const std::vector<double>& v) {
  std::string s = "[";
  for (std::size_t i = 0; i < v.size(); ++i) s += (i ? ", " : "") + repr_float(v[i]);
  return s + "]";
}

// ================================================================ UTF-8 and Python's str methods
inline bool decode_utf8(const std::string& s, std::vector<char32_t>& out) {
  // strict, as Python's utf-8 codec: no overlong forms, no surrogates, nothing above U+10FFFF
  out.clear();
  out.reserve(s.size());
  const auto* p = reinterpret_cast<const unsigned char*>(s.data());
  std::size_t n = s.size(), i = 0;
  while (i < n) {
    unsigned c = p[i];
    if (c < 0x80) {
      out.push_back(c);
      ++i;
      continue;
    }
    int len;
    char32_t cp;
    unsigned lo = 0x80, hi = 0xBF;
    if (c >= 0xC2 && c <= 0xDF) { len = 2; cp = c & 0x1F; }
    else if (c >= 0xE0 && c <= 0xEF) {
      len = 3; cp = c & 0x0F;
      if (c == 0xE0) lo = 0xA0;
      if (c == 0xED) hi = 0x9F;
    } else if (c >= 0xF0 && c <= 0xF4) {
      len = 4; cp = c & 0x07;
      if (c == 0xF0) lo = 0x90;
      if (c == 0xF4) hi = 0x8F;
    } else return false;
    if (i + static_cast<std::size_t>(len) > n) return false;
    for (int k = 1; k < len; ++k) {
      unsigned b = p[i + static_cast<std::size_t>(k)];
      if (b < (k == 1 ? lo : 0x80u) || b > (k == 1 ? hi : 0xBFu)) return false;
      cp = (cp << 6) | (b & 0x3F);
    }
    out.push_back(cp);
    i += static_cast<std::size_t>(len);
  }
  return true;
}

inline void append_utf8(std::string& s, char32_t cp) {
  // surrogates (from a lone \ud800 escape, which Python keeps) are written as 3 bytes too
  if (cp < 0x80) s += static_cast<char>(cp);
  else if (cp < 0x800) {
    s += static_cast<char>(0xC0 | (cp >> 6));
    s += static_cast<char>(0x80 | (cp & 0x3F));
  } else if (cp < 0x10000) {
    s += static_cast<char>(0xE0 | (cp >> 12));
    s += static_cast<char>(0x80 | ((cp >> 6) & 0x3F));
    s += static_cast<char>(0x80 | (cp & 0x3F));
  } else {
    s += static_cast<char>(0xF0 | (cp >> 18));
    s += static_cast<char>(0x80 | ((cp >> 12) & 0x3F));
    s += static_cast<char>(0x80 | ((cp >> 6) & 0x3F));
    s += static_cast<char>(0x80 | (cp & 0x3F));
  }
}

inline std::string encode_utf8(const char32_t* b, const char32_t* e) {
  std::string s;
  for (; b != e; ++b) append_utf8(s, *b);
  return s;
}

// str.isspace
inline bool py_space(char32_t c) {
  return (c >= 0x09 && c <= 0x0D) || (c >= 0x1C && c <= 0x20) || c == 0x85 || c == 0xA0 || c == 0x1680 ||
         (c >= 0x2000 && c <= 0x200A) || c == 0x2028 || c == 0x2029 || c == 0x202F || c == 0x205F || c == 0x3000;
}

// str.splitlines boundaries
inline bool py_line_break(char32_t c) {
  return c == '\n' || c == '\r' || c == 0x0B || c == 0x0C || (c >= 0x1C && c <= 0x1E) || c == 0x85 || c == 0x2028 ||
         c == 0x2029;
}

// str.isalnum for one character: exact for ASCII; beyond it an approximation of Unicode's
// letters and digits (calib.yaml's keys are ASCII names; other keys are carried, not read)
inline bool py_alnum(char32_t c) {
  if (c < 0x80) return (c >= '0' && c <= '9') || (c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z');
  if (c < 0xA0) return false;
  if (c < 0xC0) return c == 0xAA || c == 0xB2 || c == 0xB3 || c == 0xB5 || c == 0xB9 || c == 0xBA || (c >= 0xBC && c <= 0xBE);
  if (c == 0xD7 || c == 0xF7) return false;
  if (py_space(c)) return false;
  if (c >= 0x0300 && c <= 0x036F) return false;  // combining marks
  if (c >= 0x2000 && c <= 0x2BFF) return c == 0x2070 || c == 0x2071 || (c >= 0x2074 && c <= 0x2079) || c == 0x207F ||
                                           (c >= 0x2080 && c <= 0x2089) || (c >= 0x2150 && c <= 0x2189);
  if (c >= 0x3000 && c <= 0x303F) return c == 0x3005 || c == 0x3006 || c == 0x3007;
  if (c >= 0xD800 && c <= 0xF8FF) return false;  // surrogates, private use
  if (c >= 0xFE00 && c <= 0xFE0F) return false;
  if (c >= 0xFE30 && c <= 0xFE6F) return false;
  if (c == 0xFEFF || (c >= 0xFF00 && c <= 0xFF0F) || (c >= 0xFF1A && c <= 0xFF20) || c >= 0xFFF0) return c >= 0x10000 &&
                                                                                                         c < 0x1F000;
  if (c >= 0x1F000) return false;  // emoji and symbols
  return true;
}

// ================================================================ JSON values
struct Json {
  enum Type { Null, Bool, Int, Float, String, List, Dict } type = Null;
  bool b = false;
  double num = 0.0;          // Int: the value rounded to float64 (as numpy converts it)
  bool int_huge = false;     // Int: |value| > 2**63 (the reader refuses it)
  std::string text;          // String: the value (UTF-8); Int: the digits, as Python prints them
  std::vector<Json> items;   // List
  std::vector<std::pair<std::string, Json>> fields;  // Dict, in insertion order

  Json() = default;
  Json(const Json&) = default;
  Json(Json&&) noexcept = default;
  Json& operator=(const Json&) = default;
  Json& operator=(Json&&) noexcept = default;
  // freed without recursion: the block form nests a mapping per indented line, as deep as the
  // file's size allows until the reader refuses it
  ~Json() {
    if (items.empty() && fields.empty()) return;
    std::vector<Json> pending;
    release(pending);
    while (!pending.empty()) {
      Json x = std::move(pending.back());
      pending.pop_back();
      x.release(pending);  // x goes without children
    }
  }
  void release(std::vector<Json>& to) {
    for (Json& v : items) to.push_back(std::move(v));
    for (auto& f : fields) to.push_back(std::move(f.second));
    items.clear();
    fields.clear();
  }

  const Json* get(const std::string& k) const {
    for (const auto& f : fields)
      if (f.first == k) return &f.second;
    return nullptr;
  }
  bool is_number() const { return type == Int || type == Float; }
};

inline std::string repr(const Json& v) {
  switch (v.type) {
    case Json::Null: return "None";
    case Json::Bool: return v.b ? "True" : "False";
    case Json::Int: return v.text;
    case Json::Float: return repr_float(v.num);
    case Json::String: return repr_str(v.text);
    case Json::List: {
      std::string s = "[";
      for (std::size_t i = 0; i < v.items.size(); ++i) s += (i ? ", " : "") + repr(v.items[i]);
      return s + "]";
    }
    case Json::Dict: {
      std::string s = "{";
      for (std::size_t i = 0; i < v.fields.size(); ++i)
        s += (i ? ", " : "") + repr_str(v.fields[i].first) + ": " + repr(v.fields[i].second);
      return s + "}";
    }
  }
  return "";
}

// the reader's nesting scan (nesting_problem) has refused deeper values before they are parsed:
// this bound only keeps the parser's recursion finite whatever it is handed
inline constexpr int kMaxParseDepth = kMaxNesting;

// json.loads(text, parse_constant=<refuse>) of one value, as Python's C scanner reads it; on
// failure `err` is the exception text Python gives
class JsonParser {
 public:
  JsonParser(const std::vector<char32_t>& s) : s_(s) {}  // NOLINT

  bool parse(Json& out, std::string& err) {
    std::size_t i = skip(0);
    if (i < s_.size() && s_[i] == 0xFEFF) return fail(err, "Unexpected UTF-8 BOM (decode using utf-8-sig)", 0);
    if (!value(i, out, err, 0)) return false;
    i = skip(i);
    if (i != s_.size()) return fail(err, "Extra data", i);
    return true;
  }

 private:
  const std::vector<char32_t>& s_;

  std::size_t skip(std::size_t i) const {
    while (i < s_.size() && (s_[i] == ' ' || s_[i] == '\t' || s_[i] == '\n' || s_[i] == '\r')) ++i;
    return i;
  }
  bool fail(std::string& err, const std::string& msg, std::size_t pos) {
    err = msg + ": line 1 column " + std::to_string(pos + 1) + " (char " + std::to_string(pos) + ")";
    return false;
  }
  bool word(std::size_t i, const char* w) const {
    for (std::size_t k = 0; w[k]; ++k)
      if (i + k >= s_.size() || s_[i + k] != static_cast<char32_t>(w[k])) return false;
    return true;
  }

  bool value(std::size_t& i, Json& out, std::string& err, int depth) {
    if (depth > kMaxParseDepth) {
      err = "nested deeper than " + std::to_string(kMaxParseDepth) + " levels";
      return false;
    }
    if (i >= s_.size()) return fail(err, "Expecting value", i);
    char32_t c = s_[i];
    if (c == '"') {
      out.type = Json::String;
      return string(i, out.text, err);
    }
    if (c == '{') return object(i, out, err, depth);
    if (c == '[') return array(i, out, err, depth);
    if (word(i, "null")) { out.type = Json::Null; i += 4; return true; }
    if (word(i, "true")) { out.type = Json::Bool; out.b = true; i += 4; return true; }
    if (word(i, "false")) { out.type = Json::Bool; out.b = false; i += 5; return true; }
    if (word(i, "NaN")) { err = "NaN is not allowed"; return false; }
    if (word(i, "Infinity")) { err = "Infinity is not allowed"; return false; }
    if (word(i, "-Infinity")) { err = "-Infinity is not allowed"; return false; }
    return number(i, out, err);
  }

  bool number(std::size_t& i, Json& out, std::string& err) {
    std::size_t start = i, k = i;
    auto digit = [&](std::size_t p) { return p < s_.size() && s_[p] >= '0' && s_[p] <= '9'; };
    if (k < s_.size() && s_[k] == '-') ++k;
    if (!digit(k)) return fail(err, "Expecting value", start);
    if (s_[k] == '0') ++k;
    else while (digit(k)) ++k;
    std::size_t int_end = k;
    bool is_float = false;
    if (k < s_.size() && s_[k] == '.' && digit(k + 1)) {
      is_float = true;
      k += 1;
      while (digit(k)) ++k;
    }
    if (k < s_.size() && (s_[k] == 'e' || s_[k] == 'E')) {
      std::size_t e = k + 1;
      if (e < s_.size() && (s_[e] == '+' || s_[e] == '-')) ++e;
      if (digit(e)) {
        is_float = true;
        while (digit(e)) ++e;
        k = e;
      }
    }
    std::string lit;
    for (std::size_t p = start; p < k; ++p) lit += static_cast<char>(s_[p]);
    i = k;
    if (!is_float) {
      // calibfile._parse_int: beyond 2**63 the value is out of range, never converted
      std::size_t ndigits = int_end - start - (lit[0] == '-' ? 1 : 0);
      static const std::string two63 = "9223372036854775808";
      out.type = Json::Int;
      out.int_huge = ndigits > two63.size() ||
                     (ndigits == two63.size() && lit.compare(lit.size() - ndigits, ndigits, two63) > 0);
      if (out.int_huge) {
        out.text = lit.substr(0, 1) + "...";  // never printed: the reader refuses it first
        out.num = lit[0] == '-' ? -std::numeric_limits<double>::infinity() : std::numeric_limits<double>::infinity();
        return true;
      }
      out.text = lit == "-0" ? "0" : lit;
      out.num = to_double(out.text);
      return true;
    }
    out.type = Json::Float;
    out.num = to_double(lit);
    return true;
  }

 public:
  // a decimal literal to the nearest float64 (as Python's float() and int -> float round), inf
  // beyond the largest, 0 below the smallest
  static double to_double(const std::string& lit) {
    double v = 0.0;
    const char* b = lit.data();
    const char* e = b + lit.size();
    bool neg = b != e && *b == '-';
    auto r = std::from_chars(b, e, v);
    if (r.ec == std::errc::result_out_of_range) {
      // beyond float64's range one way or the other: find the decimal exponent of the leading digit
      long exp10 = 0, lead = 0;
      bool seen_point = false, seen_digit = false;
      long pos = 0;
      const char* p = b + (neg ? 1 : 0);
      for (; p != e && *p != 'e' && *p != 'E'; ++p) {
        if (*p == '.') { seen_point = true; continue; }
        if (!seen_digit && *p != '0') { seen_digit = true; lead = pos; }
        if (!seen_point) ++exp10;
        ++pos;
      }
      long ex = 0;
      if (p != e) ex = std::strtol(p + 1, nullptr, 10);
      long magnitude = exp10 - lead - 1 + ex;  // the leading digit's power of ten
      v = magnitude >= 0 ? std::numeric_limits<double>::infinity() : 0.0;
      if (neg) v = -v;
    } else if (neg && v == 0.0 && lit.find_first_of(".eE") == std::string::npos) {
      v = 0.0;  // the integer -0 is 0
    }
    return v;
  }

 private:
  bool string(std::size_t& i, std::string& out, std::string& err) {
    std::size_t start = i;
    ++i;
    std::vector<char32_t> cps;
    while (true) {
      if (i >= s_.size()) return fail(err, "Unterminated string starting at", start);
      char32_t c = s_[i];
      if (c == '"') { ++i; break; }
      if (c < 0x20) return fail(err, "Invalid control character at", i);
      if (c != '\\') { cps.push_back(c); ++i; continue; }
      if (i + 1 >= s_.size()) return fail(err, "Unterminated string starting at", start);
      char32_t e = s_[i + 1];
      switch (e) {
        case '"': cps.push_back('"'); i += 2; continue;
        case '\\': cps.push_back('\\'); i += 2; continue;
        case '/': cps.push_back('/'); i += 2; continue;
        case 'b': cps.push_back('\b'); i += 2; continue;
        case 'f': cps.push_back('\f'); i += 2; continue;
        case 'n': cps.push_back('\n'); i += 2; continue;
        case 'r': cps.push_back('\r'); i += 2; continue;
        case 't': cps.push_back('\t'); i += 2; continue;
        case 'u': break;
        default: return fail(err, "Invalid \\escape", i);
      }
      char32_t u;
      if (!hex4(i + 2, u)) return fail(err, "Invalid \\uXXXX escape", i + 1);
      i += 6;
      if (u >= 0xD800 && u <= 0xDBFF && i + 1 < s_.size() && s_[i] == '\\' && s_[i + 1] == 'u') {
        char32_t u2;
        if (!hex4(i + 2, u2)) return fail(err, "Invalid \\uXXXX escape", i + 1);
        if (u2 >= 0xDC00 && u2 <= 0xDFFF) {
          u = 0x10000 + ((u - 0xD800) << 10) + (u2 - 0xDC00);
          i += 6;
        }
      }
      cps.push_back(u);
    }
    out = encode_utf8(cps.data(), cps.data() + cps.size());
    return true;
  }
  bool hex4(std::size_t i, char32_t& u) const {
    if (i + 4 > s_.size()) return false;
    u = 0;
    for (std::size_t k = i; k < i + 4; ++k) {
      char32_t c = s_[k];
      unsigned d;
      if (c >= '0' && c <= '9') d = c - '0';
      else if (c >= 'a' && c <= 'f') d = c - 'a' + 10;
      else if (c >= 'A' && c <= 'F') d = c - 'A' + 10;
      else return false;
      u = u * 16 + d;
    }
    return true;
  }
  bool object(std::size_t& i, Json& out, std::string& err, int depth) {
    out.type = Json::Dict;
    std::unordered_map<std::string, std::size_t> index;
    i = skip(i + 1);
    if (i < s_.size() && s_[i] == '}') { ++i; return true; }
    while (true) {
      if (i >= s_.size() || s_[i] != '"') return fail(err, "Expecting property name enclosed in double quotes", i);
      std::string key;
      if (!string(i, key, err)) return false;
      i = skip(i);
      if (i >= s_.size() || s_[i] != ':') return fail(err, "Expecting ':' delimiter", i);
      i = skip(i + 1);
      Json v;
      if (!value(i, v, err, depth + 1)) return false;
      // a repeated key keeps its place and takes the last value (found by hashing: a file may
      // hold a mapping of a million keys)
      auto at = index.emplace(key, out.fields.size());
      if (!at.second) out.fields[at.first->second].second = std::move(v);
      else out.fields.emplace_back(std::move(key), std::move(v));
      i = skip(i);
      if (i < s_.size() && s_[i] == '}') { ++i; return true; }
      if (i >= s_.size() || s_[i] != ',') return fail(err, "Expecting ',' delimiter", i);
      i = skip(i + 1);
    }
  }
  bool array(std::size_t& i, Json& out, std::string& err, int depth) {
    out.type = Json::List;
    i = skip(i + 1);
    if (i < s_.size() && s_[i] == ']') { ++i; return true; }
    while (true) {
      Json v;
      if (!value(i, v, err, depth + 1)) return false;
      out.items.push_back(std::move(v));
      i = skip(i);
      if (i < s_.size() && s_[i] == ']') { ++i; return true; }
      if (i >= s_.size() || s_[i] != ',') return fail(err, "Expecting ',' delimiter", i);
      i = skip(i + 1);
    }
  }
};

// ================================================================ the regular YAML form
// calibfile.nesting_problem: the deepest bracket nesting of a JSON text outside its strings
// (calibfile._STRING, '"(?:[^"\\]|\\.)*"', replaced by ""), refused beyond kMaxNesting before the
// text is parsed. A quote that opens no complete string is an ordinary character; once one fails
// every later quote fails too (each was the escaped second character of a pair of the failed
// scan, whose pairs it shares), so the scan is linear.
inline bool nested_too_deep(const char32_t* s, std::size_t n) {
  long depth = 0, deepest = 0;
  bool strings = true;  // a string can still open here
  for (std::size_t i = 0; i < n; ++i) {
    char32_t c = s[i];
    if (c == '"' && strings) {
      std::size_t k = i + 1;
      while (k < n && s[k] != '"') k += (s[k] == '\\' && k + 1 < n) ? 2 : 1;
      if (k < n) {  // a string, brackets and all: skipped
        i = k;
        continue;
      }
      strings = false;
      continue;
    }
    if (c == '[' || c == '{') deepest = std::max(deepest, ++depth);
    else if (c == ']' || c == '}') --depth;
    if (deepest > kMaxNesting) return true;
  }
  return false;
}

// calibfile.parse_text: block mappings by indentation, one `key: value` per line, JSON values
inline bool parse_regular(const std::vector<char32_t>& text, Json& root, std::string& reason, std::string& key_out) {
  root = Json();
  root.type = Json::Dict;
  // each open mapping's keys, hashed: "appears twice" must not cost the square of a mapping's keys
  struct Open { long indent; Json* map; std::unordered_map<std::string, char> keys; };
  std::vector<Open> stack;
  stack.push_back({-1, &root, {}});
  std::size_t n = text.size(), i = 0;
  long lineno = 0;
  while (i < n) {
    std::size_t j = i;
    while (j < n && !py_line_break(text[j])) ++j;
    std::size_t next = j;
    if (next < n) next += (text[next] == '\r' && next + 1 < n && text[next + 1] == '\n') ? 2 : 1;
    ++lineno;
    const char32_t* raw = text.data() + i;
    std::size_t len = j - i;
    i = next;
    std::size_t a = 0, b = len;
    while (a < b && py_space(raw[a])) ++a;
    while (b > a && py_space(raw[b - 1])) --b;
    if (a == b || raw[a] == '#') continue;
    long indent = 0;
    while (static_cast<std::size_t>(indent) < len && raw[indent] == ' ') ++indent;
    const char32_t* line = raw + a;
    std::size_t llen = b - a;
    std::size_t colon = 0;
    while (colon < llen && line[colon] != ':') ++colon;
    std::string key = encode_utf8(line, line + std::min(colon, llen));
    bool name = colon < llen && colon > 0;
    if (name) {
      bool any = false;
      for (std::size_t k = 0; k < colon; ++k) {
        if (line[k] == '_' || line[k] == '-') continue;
        any = true;
        if (!py_alnum(line[k])) { name = false; break; }
      }
      name = name && any;
    }
    if (!name) {
      reason = "line " + std::to_string(lineno) + ": expected 'key: value', got " +
               repr_str(encode_utf8(line, line + std::min<std::size_t>(llen, 40)));
      return false;
    }
    while (indent <= stack.back().indent) stack.pop_back();
    Json* parent = stack.back().map;
    if (!stack.back().keys.emplace(key, 0).second) {
      reason = "line " + std::to_string(lineno) + ": key " + repr_str(key) + " appears twice";
      key_out = key;
      return false;
    }
    std::size_t r0 = colon + 1, r1 = llen;
    while (r0 < r1 && py_space(line[r0])) ++r0;
    while (r1 > r0 && py_space(line[r1 - 1])) --r1;
    if (r0 == r1) {
      Json child;
      child.type = Json::Dict;
      parent->fields.emplace_back(key, std::move(child));
      stack.push_back({indent, &parent->fields.back().second, {}});
      continue;
    }
    if (nested_too_deep(line + r0, r1 - r0)) {
      reason = "line " + std::to_string(lineno) + ": value of " + repr_str(key) + " is nested deeper than " +
               std::to_string(kMaxNesting) + " levels";
      key_out = key;
      return false;
    }
    std::vector<char32_t> rest(line + r0, line + r1);
    Json v;
    std::string err;
    JsonParser p(rest);
    if (!p.parse(v, err)) {
      reason = "line " + std::to_string(lineno) + ": value of " + repr_str(key) + " is not valid (" + err + ")";
      key_out = key;
      return false;
    }
    parent->fields.emplace_back(key, std::move(v));
  }
  return true;
}

// ================================================================ numpy's float64 arrays
// float(str) of an ASCII string, as Python reads it ("1_000", " 1.5 ", "inf", "nan")
inline bool py_float(const std::string& s, double& out) {
  std::vector<char32_t> cps;
  if (!decode_utf8(s, cps)) return false;
  std::size_t a = 0, b = cps.size();
  while (a < b && py_space(cps[a])) ++a;
  while (b > a && py_space(cps[b - 1])) --b;
  std::string t;
  for (std::size_t k = a; k < b; ++k) {
    if (cps[k] >= 0x80) return false;
    t += static_cast<char>(cps[k]);
  }
  if (t.empty()) return false;
  std::size_t k = 0;
  bool neg = false;
  if (t[0] == '+' || t[0] == '-') { neg = t[0] == '-'; k = 1; }
  std::string word;
  for (std::size_t p = k; p < t.size(); ++p) word += static_cast<char>(std::tolower(static_cast<unsigned char>(t[p])));
  if (word == "inf" || word == "infinity") { out = neg ? -std::numeric_limits<double>::infinity() : std::numeric_limits<double>::infinity(); return true; }
  if (word == "nan") { out = nan(); return true; }
  // digits with single underscores between digits; [digits][.digits][e[+-]digits]
  std::string lit = neg ? "-" : "";
  auto digits = [&](std::size_t& p, bool& any) {
    any = false;
    bool last_digit = false;
    while (p < t.size()) {
      char c = t[p];
      if (c >= '0' && c <= '9') { lit += c; any = true; last_digit = true; ++p; }
      else if (c == '_' && last_digit && p + 1 < t.size() && t[p + 1] >= '0' && t[p + 1] <= '9') { last_digit = false; ++p; }
      else break;
    }
  };
  bool int_part = false, frac_part = false, exp_part = false;
  digits(k, int_part);
  if (k < t.size() && t[k] == '.') {
    lit += '.';
    ++k;
    digits(k, frac_part);
  }
  if (!int_part && !frac_part) return false;
  if (k < t.size() && (t[k] == 'e' || t[k] == 'E')) {
    lit += 'e';
    ++k;
    if (k < t.size() && (t[k] == '+' || t[k] == '-')) lit += t[k++];
    digits(k, exp_part);
    if (!exp_part) return false;
  }
  if (k != t.size()) return false;
  if (lit.back() == '.') lit += '0';
  if (lit.size() > 1 && lit[lit[0] == '-' ? 1 : 0] == '.') lit.insert(lit[0] == '-' ? 1 : 0, "0");
  out = JsonParser::to_double(lit);
  if (out == 0.0 && neg) out = -0.0;
  return true;
}

// np.array(value, dtype=np.float64): the shape and the values, or the exception's words
// (`type_error` true for a TypeError, false for a ValueError)
inline bool numpy_array(const Json& v, std::vector<std::size_t>& shape, std::vector<double>& values, std::string& err,
                        bool* type_error = nullptr) {
  shape.clear();
  values.clear();
  std::vector<const Json*> level{&v};
  while (true) {
    std::size_t lists = 0;
    for (const Json* x : level) lists += x->type == Json::List;
    if (lists == 0) break;
    bool same = lists == level.size();
    std::size_t len = same ? level[0]->items.size() : 0;
    for (const Json* x : level)
      if (same && x->items.size() != len) same = false;
    if (!same) {
      err = "setting an array element with a sequence. The requested array has an inhomogeneous shape after " +
            std::to_string(shape.size()) + " dimensions. The detected shape was " + repr_shape(shape) +
            " + inhomogeneous part.";
      if (type_error) *type_error = false;
      return false;
    }
    shape.push_back(len);
    std::vector<const Json*> next;
    next.reserve(level.size() * len);
    for (const Json* x : level)
      for (const Json& y : x->items) next.push_back(&y);
    level.swap(next);
    if (level.empty()) break;
  }
  values.reserve(level.size());
  for (const Json* x : level) {
    switch (x->type) {
      case Json::Int:
      case Json::Float: values.push_back(x->num); break;
      case Json::Bool: values.push_back(x->b ? 1.0 : 0.0); break;
      case Json::Null: values.push_back(nan()); break;
      case Json::String: {
        double d;
        if (!py_float(x->text, d)) {
          err = "could not convert string to float: " + repr_str(x->text);
          if (type_error) *type_error = false;
          return false;
        }
        values.push_back(d);
        break;
      }
      default:
        err = "float() argument must be a string or a real number, not 'dict'";
        if (type_error) *type_error = true;
        return false;
    }
  }
  return true;
}

inline bool all_finite(const std::vector<double>& v) {
  for (double x : v)
    if (!std::isfinite(x)) return false;
  return true;
}

// ================================================================ small linear algebra
// singular values of a 3 x 3 matrix (one-sided Jacobi: high relative accuracy), largest first
inline std::array<double, 3> singular_values3(const double H[3][3]) {
  double scale = 0.0;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) scale = std::max(scale, std::fabs(H[i][j]));
  if (scale == 0.0) return {0.0, 0.0, 0.0};
  double a[3][3];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) a[i][j] = H[i][j] / scale;
  for (int sweep = 0; sweep < 60; ++sweep) {
    bool rotated = false;
    for (int p = 0; p < 2; ++p)
      for (int q = p + 1; q < 3; ++q) {
        double alpha = 0, beta = 0, gamma = 0;
        for (int i = 0; i < 3; ++i) {
          alpha += a[i][p] * a[i][p];
          beta += a[i][q] * a[i][q];
          gamma += a[i][p] * a[i][q];
        }
        if (gamma == 0.0 || std::fabs(gamma) <= 1e-17 * std::sqrt(alpha * beta)) continue;
        rotated = true;
        double zeta = (beta - alpha) / (2.0 * gamma);
        double t = (zeta >= 0 ? 1.0 : -1.0) / (std::fabs(zeta) + std::sqrt(1.0 + zeta * zeta));
        double c = 1.0 / std::sqrt(1.0 + t * t), s = c * t;
        for (int i = 0; i < 3; ++i) {
          double x = a[i][p], y = a[i][q];
          a[i][p] = c * x - s * y;
          a[i][q] = s * x + c * y;
        }
      }
    if (!rotated) break;
  }
  std::array<double, 3> sv;
  for (int j = 0; j < 3; ++j) sv[j] = scale * std::sqrt(a[0][j] * a[0][j] + a[1][j] * a[1][j] + a[2][j] * a[2][j]);
  std::sort(sv.begin(), sv.end(), [](double x, double y) { return x > y; });
  return sv;
}

}  // namespace detail

// ================================================================ lens models
// A lens's parameters as its model reads them: the distortion coefficients (OpenCV's order,
// zero-padded to 14) and what the model derives from them once, at load (the tilted sensor's
// projective tilt T and its inverse; the identity for the other models).
struct LensParams {
  std::array<double, 14> D{};
  double T[3][3] = {{1, 0, 0}, {0, 1, 0}, {0, 0, 1}};
  double T_inv[3][3] = {{1, 0, 0}, {0, 1, 0}, {0, 0, 1}};
};

// A lens model is one function pair on normalised coordinates: `project` takes a camera-frame
// direction (X, Y, Z) to distorted normalised coordinates (NaN where the lens sees no such
// direction), `unproject` takes distorted normalised coordinates back to the undistorted ones on
// the plane z = 1 (NaN where the ray has none); `derive` (or nullptr) fills what the pair reads
// beyond D. Adding a model is one such pair and a row of lens_models().
struct LensModel {
  const char* name;
  int n_coeffs;
  void (*project)(const LensParams& L, double X, double Y, double Z, double& xd, double& yd);
  void (*unproject)(const LensParams& L, double xd, double yd, double& x, double& y);
  void (*derive)(LensParams& L);
};

namespace detail {

// camera.py's Newton: a full step, halved until the residual's norm decreases; a point stops when
// its residual is below tol or no step decreases it [as CameraModel._newton, point by point]
inline constexpr int kNewtonMaxIter = 60;
inline constexpr double kNewtonTol = 1e-13;

// the perspective models' radial factor g(r^2) = (1 + k1 r^2 + k2 r^4 + k3 r^6) /
// (1 + k4 r^2 + k5 r^4 + k6 r^6) and dg/d(r^2) [CameraModel._radial]
inline void radial(const double* D, double r2, double& g, double& dg) {
  double k1 = D[0], k2 = D[1], k3 = D[4], k4 = D[5], k5 = D[6], k6 = D[7];
  double num = 1 + r2 * (k1 + r2 * (k2 + r2 * k3));
  double den = 1 + r2 * (k4 + r2 * (k5 + r2 * k6));
  double dnum = k1 + r2 * (2 * k2 + 3 * k3 * r2);
  double dden = k4 + r2 * (2 * k5 + 3 * k6 * r2);
  g = num / den;
  dg = (dnum * den - num * dden) / (den * den);
}

// Brown's tangential terms p1, p2 and the thin-prism terms s1..s4 of a model
struct BrownTerms {
  double p1, p2, s1, s2, s3, s4;
};

// (x', y') of normalised (x, y) and radial factor g [CameraModel._brown]:
// x' = x g + 2 p1 x y + p2 (r^2 + 2 x^2) [+ r^2 (s1 + s2 r^2)],
// y' = y g + p1 (r^2 + 2 y^2) + 2 p2 x y [+ r^2 (s3 + s4 r^2)], the prism terms with Prism
template <bool Prism>
inline void brown(const BrownTerms& c, double x, double y, double g, double& xd, double& yd) {
  double r2 = x * x + y * y;
  xd = x * g + 2 * c.p1 * x * y + c.p2 * (r2 + 2 * x * x);
  yd = y * g + c.p1 * (r2 + 2 * y * y) + 2 * c.p2 * x * y;
  if (Prism) {
    xd = xd + r2 * (c.s1 + c.s2 * r2);
    yd = yd + r2 * (c.s3 + c.s4 * r2);
  }
}

// d(x', y')/d(x, y) of brown() (dg = dg/d(r^2)) [CameraModel._brown with jac]
template <bool Prism>
inline void brown_jacobian(const BrownTerms& c, double x, double y, double g, double dg, double& j11, double& j12,
                           double& j21, double& j22) {
  j11 = g + 2 * x * x * dg + 2 * c.p1 * y + 6 * c.p2 * x;
  j12 = 2 * x * y * dg + 2 * c.p1 * x + 2 * c.p2 * y;
  j22 = g + 2 * y * y * dg + 6 * c.p1 * y + 2 * c.p2 * x;
  j21 = j12;
  if (Prism) {
    double r2 = x * x + y * y;
    double cx = 2 * (c.s1 + 2 * c.s2 * r2), cy = 2 * (c.s3 + 2 * c.s4 * r2);  // d(prism)/d(r^2) times 2
    j11 = j11 + cx * x;
    j12 = j12 + cx * y;
    j21 = j21 + cy * x;
    j22 = j22 + cy * y;
  }
}

// Solve F(x, y) = (tx, ty) from (x, y) = (tx, ty) [CameraModel._newton with _solve2 and _sqnorm].
// `forward(x, y, fx, fy, s)` evaluates F and the state s its Jacobian needs there;
// `jacobian(x, y, s, j11, j12, j21, j22)`; a singular Jacobian's step is 0.
template <class State, class Forward, class Jacobian>
inline void newton2(double tx, double ty, double& xo, double& yo, const Forward& forward, const Jacobian& jacobian) {
  double x = tx, y = ty, rx, ry;
  State s;
  forward(x, y, rx, ry, s);
  rx -= tx;
  ry -= ty;
  double err = rx * rx + ry * ry;
  const double tol = kNewtonTol * kNewtonTol;
  if (std::isfinite(err) && err > tol) {
    for (int it = 0; it < kNewtonMaxIter; ++it) {
      double j11, j12, j21, j22;
      jacobian(x, y, s, j11, j12, j21, j22);
      double det = j11 * j22 - j12 * j21;
      double sx = (j22 * rx - j12 * ry) / det, sy = (j11 * ry - j21 * rx) / det;
      if (!std::isfinite(sx)) sx = 0.0;
      if (!std::isfinite(sy)) sy = 0.0;
      double lam = 1.0;
      bool moved = false;
      for (int k = 0; k < 20; ++k) {
        double cx = x - lam * sx, cy = y - lam * sy;
        double cfx, cfy;
        State cs;
        forward(cx, cy, cfx, cfy, cs);
        cfx -= tx;
        cfy -= ty;
        double cerr = cfx * cfx + cfy * cfy;
        if (cerr < err) {
          x = cx; y = cy; rx = cfx; ry = cfy; err = cerr; s = cs;
          moved = true;
          break;
        }
        lam *= 0.5;
      }
      if (!moved || !(err > tol)) break;
    }
  }
  xo = x;
  yo = y;
}

// ---------------------------------------------------------------- perspective models
// radtan (k1 k2 p1 p2 k3), rational (+ k4 k5 k6), thin prism (+ s1..s4), tilted (+ tauX tauY)
// [cv::projectPoints]: the lens terms, then the sensor tilt T on (x', y', 1), dehomogenised
inline BrownTerms perspective_terms(const double* D) { return {D[2], D[3], D[8], D[9], D[10], D[11]}; }

struct RadialState {
  double g, dg;
};

// (x', y') of undistorted normalised (x, y), before the tilt [CameraModel._lens_normalized]
template <bool Prism>
inline void lens_perspective(const double* D, const BrownTerms& c, double x, double y, double& xd, double& yd,
                             RadialState& s) {
  radial(D, x * x + y * y, s.g, s.dg);
  brown<Prism>(c, x, y, s.g, xd, yd);
}

// the homography T on a normalised point, as OpenCV applies it: 1 / w, w = 0 left unscaled
// [camera._apply_tilt]
inline void apply_tilt(const double T[3][3], double x, double y, double& xo, double& yo) {
  double u = T[0][0] * x + T[0][1] * y + T[0][2];
  double v = T[1][0] * x + T[1][1] * y + T[1][2];
  double w = T[2][0] * x + T[2][1] * y + T[2][2];
  double inv = w != 0 ? 1.0 / w : 1.0;
  xo = u * inv;
  yo = v * inv;
}

template <bool Prism, bool Tilt>
inline void project_perspective(const LensParams& L, double X, double Y, double Z, double& xd, double& yd) {
  if (!(Z > 0)) {  // behind the camera (NaN too)
    xd = yd = nan();
    return;
  }
  RadialState s;
  lens_perspective<Prism>(L.D.data(), perspective_terms(L.D.data()), X / Z, Y / Z, xd, yd, s);
  if (Tilt) apply_tilt(L.T, xd, yd, xd, yd);
}

// the tilt undone in closed form (T^-1), then the lens terms by 2-D Newton
// [CameraModel._undistort_normalized_radtan]
template <bool Prism, bool Tilt>
inline void unproject_perspective(const LensParams& L, double xd, double yd, double& x, double& y) {
  if (Tilt) apply_tilt(L.T_inv, xd, yd, xd, yd);
  const double* D = L.D.data();
  const BrownTerms c = perspective_terms(D);
  newton2<RadialState>(
      xd, yd, x, y,
      [D, &c](double px, double py, double& fx, double& fy, RadialState& s) { lens_perspective<Prism>(D, c, px, py, fx, fy, s); },
      [&c](double px, double py, const RadialState& s, double& j11, double& j12, double& j21, double& j22) {
        brown_jacobian<Prism>(c, px, py, s.g, s.dg, j11, j12, j21, j22);
      });
}

inline void matmul3(const double A[3][3], const double B[3][3], double C[3][3]) {
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) C[i][j] = A[i][0] * B[0][j] + A[i][1] * B[1][j] + A[i][2] * B[2][j];
}

// OpenCV's tilted-sensor projection T = [[R22, 0, -R02], [0, R22, -R12], [0, 0, 1]] R,
// R = R_y(tauY) R_x(tauX) (computeTiltProjectionMatrix; camera.tilt_matrices), and T^-1
// (the adjugate over det T = R22^2, which is never 0: cos of a double is never 0)
inline void derive_tilt(LensParams& L) {
  double cx = std::cos(L.D[12]), sx = std::sin(L.D[12]), cy = std::cos(L.D[13]), sy = std::sin(L.D[13]);
  const double rx[3][3] = {{1, 0, 0}, {0, cx, sx}, {0, -sx, cx}};
  const double ry[3][3] = {{cy, 0, -sy}, {0, 1, 0}, {sy, 0, cy}};
  double R[3][3];
  matmul3(ry, rx, R);
  const double P[3][3] = {{R[2][2], 0, -R[0][2]}, {0, R[2][2], -R[1][2]}, {0, 0, 1}};
  matmul3(P, R, L.T);
  const auto& a = L.T;
  double adj[3][3] = {{a[1][1] * a[2][2] - a[1][2] * a[2][1], a[0][2] * a[2][1] - a[0][1] * a[2][2],
                       a[0][1] * a[1][2] - a[0][2] * a[1][1]},
                      {a[1][2] * a[2][0] - a[1][0] * a[2][2], a[0][0] * a[2][2] - a[0][2] * a[2][0],
                       a[0][2] * a[1][0] - a[0][0] * a[1][2]},
                      {a[1][0] * a[2][1] - a[1][1] * a[2][0], a[0][1] * a[2][0] - a[0][0] * a[2][1],
                       a[0][0] * a[1][1] - a[0][1] * a[1][0]}};
  double det = a[0][0] * adj[0][0] + a[0][1] * adj[1][0] + a[0][2] * adj[2][0];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) L.T_inv[i][j] = adj[i][j] / det;
}

// ---------------------------------------------------------------- fisheye models
// Kannala-Brandt: theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)
// [Kannala & Brandt, PAMI 2006, eq. 6]; (x', y') = theta_d (X, Y) / r, theta = atan2(r, Z)
inline void kb_project(const double* D, double X, double Y, double Z, double& xd, double& yd) {
  double r = std::hypot(X, Y);
  // on the plane z = 1 (a distorted ideal pixel) as CameraModel.distort_points computes it,
  // else as CameraModel.project does: the same angle
  const bool plane = Z == 1.0;
  double theta = plane ? std::atan(r) : std::atan2(r, Z);
  double t2 = theta * theta;
  double theta_d = theta * (1 + t2 * (D[0] + t2 * (D[1] + t2 * (D[2] + t2 * D[3]))));
  double scale = plane ? (r > 1e-12 ? theta_d / r : 1.0) : (r > 0 ? theta_d / r : 0.0);
  xd = X * scale;
  yd = Y * scale;
  if (r == 0 && Z <= 0) xd = yd = nan();  // the backward axis
}

// the Kannala-Brandt polynomial inverted by 1-D Newton on theta, kept in [0, pi]; NaN at and
// beyond 90 deg [CameraModel._theta_from_theta_d, _normalized_from_pixels]
inline void kb_unproject(const double* D, double xd, double yd, double& x, double& y) {
  const double pi = 3.141592653589793;
  double k1 = D[0], k2 = D[1], k3 = D[2], k4 = D[3];
  double theta_d = std::hypot(xd, yd);
  auto forward = [&](double t) {
    t = std::min(std::max(t, 0.0), pi);
    double t2 = t * t;
    return t * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))));
  };
  double th = std::min(std::max(theta_d, 0.0), pi);
  if (std::isnan(theta_d)) th = theta_d;
  double res = forward(th) - theta_d;
  double err = std::fabs(res);
  if (std::isfinite(err) && err > kNewtonTol) {
    for (int it = 0; it < kNewtonMaxIter; ++it) {
      double t2 = th * th;
      double df = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)));
      double step = res / df;
      if (!std::isfinite(step)) step = 0.0;
      double lam = 1.0;
      bool moved = false;
      for (int k = 0; k < 20; ++k) {
        double cand = th - lam * step;
        double cres = forward(cand) - theta_d;
        double cerr = std::fabs(cres);
        if (cerr < err) {
          th = cand; res = cres; err = cerr;
          moved = true;
          break;
        }
        lam *= 0.5;
      }
      if (!moved || !(err > kNewtonTol)) break;
    }
  }
  double theta = std::min(std::max(th, 0.0), pi);
  if (std::isnan(th)) theta = th;
  double scale = theta_d > 1e-12 ? std::tan(theta) / theta_d : 1.0;
  if (!(theta < pi / 2)) scale = nan();  // at or beyond 90 deg: no point on the plane z = 1
  x = xd * scale;
  y = yd * scale;
}

inline void project_fisheye(const LensParams& L, double X, double Y, double Z, double& xd, double& yd) {
  kb_project(L.D.data(), X, Y, Z, xd, yd);
}

inline void unproject_fisheye(const LensParams& L, double xd, double yd, double& x, double& y) {
  kb_unproject(L.D.data(), xd, yd, x, y);
}

// fisheye-radtan-thinprism (k1..k4 p1 p2 s1..s4): Kannala-Brandt, then the tangential and prism
// terms on the Kannala-Brandt point with g = 1 [CameraModel._decentre]
inline BrownTerms decentre_terms(const double* D) { return {D[4], D[5], D[6], D[7], D[8], D[9]}; }

struct NoState {};

inline void project_fisheye_decentred(const LensParams& L, double X, double Y, double Z, double& xd, double& yd) {
  double qx, qy;
  kb_project(L.D.data(), X, Y, Z, qx, qy);
  brown<true>(decentre_terms(L.D.data()), qx, qy, 1.0, xd, yd);
}

// the decentring undone by 2-D Newton [CameraModel._undecentre], then Kannala-Brandt's inverse
inline void unproject_fisheye_decentred(const LensParams& L, double xd, double yd, double& x, double& y) {
  const BrownTerms c = decentre_terms(L.D.data());
  double qx, qy;
  newton2<NoState>(
      xd, yd, qx, qy, [&c](double px, double py, double& fx, double& fy, NoState&) { brown<true>(c, px, py, 1.0, fx, fy); },
      [&c](double px, double py, const NoState&, double& j11, double& j12, double& j21, double& j22) {
        brown_jacobian<true>(c, px, py, 1.0, 0.0, j11, j12, j21, j22);
      });
  kb_unproject(L.D.data(), qx, qy, x, y);
}

}  // namespace detail

// The lens models calib.yaml names, in camera.MODELS' order (camera.MODEL_N_COEFFS).
inline const std::vector<LensModel>& lens_models() {
  using namespace detail;
  static const std::vector<LensModel> models = {
      {"opencv-radtan", 5, project_perspective<false, false>, unproject_perspective<false, false>, nullptr},
      {"opencv-rational", 8, project_perspective<false, false>, unproject_perspective<false, false>, nullptr},
      {"opencv-fisheye", 4, project_fisheye, unproject_fisheye, nullptr},
      {"opencv-thinprism", 12, project_perspective<true, false>, unproject_perspective<true, false>, nullptr},
      {"opencv-tilted", 14, project_perspective<true, true>, unproject_perspective<true, true>, derive_tilt},
      {"fisheye-radtan-thinprism", 10, project_fisheye_decentred, unproject_fisheye_decentred, nullptr},
  };
  return models;
}

// A calibrated camera (camera.CameraModel): lens model, image size, K and distortion.
struct Camera {
  const LensModel* lens = nullptr;
  int width = 0, height = 0;
  double K[3][3] = {{0, 0, 0}, {0, 0, 0}, {0, 0, 1}};  // [[fx, s, cx], [0, fy, cy], [0, 0, 1]]
  LensParams params;                                  // the distortion, OpenCV order, and what the model derives

  double fx() const { return K[0][0]; }
  double fy() const { return K[1][1]; }
  // the lens model and its n distortion coefficients (OpenCV's order)
  void set_lens(const LensModel* model, const double* coefficients, std::size_t n) {
    lens = model;
    params = LensParams();
    std::copy(coefficients, coefficients + std::min(n, params.D.size()), params.D.begin());
    if (lens->derive) lens->derive(params);
  }
  // ideal pixels <-> normalised coordinates (the full upper-triangular K, skew included)
  void normalized_from_ideal(double px, double py, double& x, double& y) const {
    y = (py - K[1][2]) / K[1][1];
    x = (px - K[0][2] - K[0][1] * y) / K[0][0];
  }
  Point ideal_from_normalized(double x, double y) const {
    return {K[0][0] * x + K[0][1] * y + K[0][2], K[1][1] * y + K[1][2]};
  }
  // distorted pixel -> undistorted normalised coordinates (NaN where the ray has none)
  void normalized_from_pixel(Point p, double& x, double& y) const {
    double xd, yd;
    normalized_from_ideal(p.x, p.y, xd, yd);
    lens->unproject(params, xd, yd, x, y);
  }
  // distorted pixel -> ideal pixel
  Point undistort(Point p) const {
    double x, y;
    normalized_from_pixel(p, x, y);
    return ideal_from_normalized(x, y);
  }
  // ideal pixel -> distorted pixel
  Point distort(Point ideal) const {
    double x, y, xd, yd;
    normalized_from_ideal(ideal.x, ideal.y, x, y);
    lens->project(params, x, y, 1.0, xd, yd);
    return ideal_from_normalized(xd, yd);
  }
  // camera-frame point -> distorted pixel
  Point project(double X, double Y, double Z) const {
    double xd, yd;
    lens->project(params, X, Y, Z, xd, yd);
    return ideal_from_normalized(xd, yd);
  }
};

// ================================================================ exact predicates
namespace detail {

// a signed integer of any size (base 2^32), for the few orientation signs the float filter
// cannot decide
struct BigInt {
  int sign = 0;  // -1, 0, 1
  std::vector<std::uint32_t> mag;

  static int cmp_mag(const std::vector<std::uint32_t>& a, const std::vector<std::uint32_t>& b) {
    if (a.size() != b.size()) return a.size() < b.size() ? -1 : 1;
    for (std::size_t i = a.size(); i-- > 0;)
      if (a[i] != b[i]) return a[i] < b[i] ? -1 : 1;
    return 0;
  }
  static void trim(std::vector<std::uint32_t>& a) {
    while (!a.empty() && a.back() == 0) a.pop_back();
  }
  static std::vector<std::uint32_t> add_mag(const std::vector<std::uint32_t>& a, const std::vector<std::uint32_t>& b) {
    std::vector<std::uint32_t> r(std::max(a.size(), b.size()) + 1, 0);
    std::uint64_t carry = 0;
    for (std::size_t i = 0; i < r.size(); ++i) {
      std::uint64_t s = carry + (i < a.size() ? a[i] : 0) + (i < b.size() ? b[i] : 0);
      r[i] = static_cast<std::uint32_t>(s);
      carry = s >> 32;
    }
    trim(r);
    return r;
  }
  static std::vector<std::uint32_t> sub_mag(const std::vector<std::uint32_t>& a, const std::vector<std::uint32_t>& b) {
    std::vector<std::uint32_t> r(a.size(), 0);  // |a| >= |b|
    std::int64_t borrow = 0;
    for (std::size_t i = 0; i < a.size(); ++i) {
      std::int64_t s = static_cast<std::int64_t>(a[i]) - borrow - (i < b.size() ? b[i] : 0);
      borrow = s < 0;
      r[i] = static_cast<std::uint32_t>(s + (borrow << 32));
    }
    trim(r);
    return r;
  }
  friend BigInt operator-(const BigInt& a, const BigInt& b) {
    BigInt nb = b;
    nb.sign = -nb.sign;
    return a + nb;
  }
  friend BigInt operator+(const BigInt& a, const BigInt& b) {
    if (a.sign == 0) return b;
    if (b.sign == 0) return a;
    BigInt r;
    if (a.sign == b.sign) {
      r.mag = add_mag(a.mag, b.mag);
      r.sign = a.sign;
    } else {
      int c = cmp_mag(a.mag, b.mag);
      if (c == 0) return r;
      r.mag = c > 0 ? sub_mag(a.mag, b.mag) : sub_mag(b.mag, a.mag);
      r.sign = c > 0 ? a.sign : b.sign;
    }
    return r;
  }
  friend BigInt operator*(const BigInt& a, const BigInt& b) {
    BigInt r;
    if (a.sign == 0 || b.sign == 0) return r;
    r.mag.assign(a.mag.size() + b.mag.size(), 0);
    for (std::size_t i = 0; i < a.mag.size(); ++i) {
      std::uint64_t carry = 0;
      for (std::size_t j = 0; j < b.mag.size(); ++j) {
        std::uint64_t t = static_cast<std::uint64_t>(a.mag[i]) * b.mag[j] + r.mag[i + j] + carry;
        r.mag[i + j] = static_cast<std::uint32_t>(t);
        carry = t >> 32;
      }
      std::size_t k = i + b.mag.size();
      while (carry) {
        std::uint64_t t = static_cast<std::uint64_t>(r.mag[k]) + carry;
        r.mag[k++] = static_cast<std::uint32_t>(t);
        carry = t >> 32;
      }
    }
    trim(r.mag);
    r.sign = a.sign * b.sign;
    return r;
  }
  // m * 2^shift for an integer |m| < 2^64
  static BigInt of(std::int64_t m, int shift) {
    BigInt r;
    if (m == 0) return r;
    r.sign = m < 0 ? -1 : 1;
    std::uint64_t u = m < 0 ? static_cast<std::uint64_t>(-(m + 1)) + 1 : static_cast<std::uint64_t>(m);
    std::size_t words = static_cast<std::size_t>(shift / 32), bits = static_cast<std::size_t>(shift % 32);
    r.mag.assign(words + 3, 0);
    std::uint64_t t0 = (u & 0xFFFFFFFFu) << bits;  // |m| <= 2^53: no bit is lost
    std::uint64_t t1 = ((u >> 32) << bits) + (t0 >> 32);
    r.mag[words] = static_cast<std::uint32_t>(t0);
    r.mag[words + 1] = static_cast<std::uint32_t>(t1);
    r.mag[words + 2] = static_cast<std::uint32_t>(t1 >> 32);
    trim(r.mag);
    return r;
  }
};

// the exact sign of cross(b - a, c - a) (finite inputs): every float is an integer times a power
// of two, so all six are integers on the grid of the smallest power present
inline int orient_exact(double ax, double ay, double bx, double by, double cx, double cy) {
  const double v[6] = {ax, ay, bx, by, cx, cy};
  std::int64_t m[6];
  int e[6], emin = std::numeric_limits<int>::max();
  for (int k = 0; k < 6; ++k) {
    int ex = 0;
    double f = std::frexp(v[k], &ex);
    m[k] = static_cast<std::int64_t>(std::ldexp(f, 53));
    e[k] = ex - 53;
    if (m[k] != 0) emin = std::min(emin, e[k]);
  }
  if (emin == std::numeric_limits<int>::max()) return 0;
  BigInt b[6];
  for (int k = 0; k < 6; ++k) b[k] = BigInt::of(m[k], m[k] ? e[k] - emin : 0);
  BigInt det = (b[0] - b[4]) * (b[3] - b[5]) - (b[1] - b[5]) * (b[2] - b[4]);
  return det.sign;
}

// Shewchuk's ccwerrboundA for orient2d ["Adaptive precision floating-point arithmetic", DCG 18(3), 1997]
inline constexpr double kCcwErrBound = (3.0 + 16.0 * 0x1p-53) * 0x1p-53;

}  // namespace detail

// Exact sign of orient2d(a, b, c) = cross(b - a, c - a) (predicates.orient): the float value where
// Shewchuk's bound proves its sign, exact integers for the rest.
inline int orient(double ax, double ay, double bx, double by, double cx, double cy) {
  double detleft = (ax - cx) * (by - cy);
  double detright = (ay - cy) * (bx - cx);
  double det = detleft - detright;
  int sign = det > 0 ? 1 : (det < 0 ? -1 : 0);  // NaN (overflow) counts 0, as numpy's int8 cast
  if (std::fabs(det) <= detail::kCcwErrBound * (std::fabs(detleft) + std::fabs(detright)) && detleft != 0)
    sign = detail::orient_exact(ax, ay, bx, by, cx, cy);
  return sign;
}

// ================================================================ the region R0
// A polygonal region of the wide image (polygon.Region) with its edges prepared for the exact
// tests (predicates.PreparedPolygon). The polygon runs with positive shoelace area.
class Region {
 public:
  // Validate and build as Region(polygon_px, bbox_px) does; `err` names the problem.
  static Region make(const std::vector<Point>& polygon, const Box& bbox, Error& err) {
    Region r;
    err = Error();
    auto fail = [&](const std::string& why) {
      err.key = "R0";
      err.reason = why;
      return Region();
    };
    std::size_t k = polygon.size();
    if (k < 3) return fail("region polygon_px needs at least 3 vertices, got " + std::to_string(k));
    for (const Point& p : polygon)
      if (!std::isfinite(p.x) || !std::isfinite(p.y)) return fail("region polygon_px has non-finite (NaN/inf) coordinates");
    if (polygon.front().x == polygon.back().x && polygon.front().y == polygon.back().y)
      return fail("region polygon_px must not be closed (last vertex repeats the first)");
    const double bb[4] = {bbox.x0, bbox.y0, bbox.x1, bbox.y1};
    for (double v : bb)
      if (!std::isfinite(v)) return fail("region bbox_px has non-finite (NaN/inf) values");
    if (!(bbox.x0 <= bbox.x1 && bbox.y0 <= bbox.y1))
      return fail("region bbox_px must have x0 <= x1 and y0 <= y1, got " +
                  detail::repr_list({bbox.x0, bbox.y0, bbox.x1, bbox.y1}));
    double area = signed_area(polygon);
    if (area == 0.0) return fail("region polygon_px has zero area");
    double big = 1.0;
    for (double v : bb) big = std::max(big, std::fabs(v));
    double slack = 1e-6 * big;
    for (const Point& p : polygon)
      if (p.x < bbox.x0 - slack || p.y < bbox.y0 - slack || p.x > bbox.x1 + slack || p.y > bbox.y1 + slack)
        return fail("region bbox_px " + detail::repr_list({bbox.x0, bbox.y0, bbox.x1, bbox.y1}) +
                    " does not enclose polygon_px");
    r.polygon_ = polygon;
    if (area < 0) std::reverse(r.polygon_.begin(), r.polygon_.end());
    r.bbox_ = bbox;
    r.prepare();
    return r;
  }

  const std::vector<Point>& polygon() const { return polygon_; }
  const Box& bbox() const { return bbox_; }
  bool empty() const { return polygon_.empty(); }

  // polygon.signed_area: the shoelace sum about the vertices' mean
  static double signed_area(const std::vector<Point>& p) {
    std::size_t n = p.size();
    if (n < 3) return 0.0;
    double mx = 0.0, my = 0.0;
    for (const Point& q : p) {
      mx += q.x;
      my += q.y;
    }
    mx /= static_cast<double>(n);
    my /= static_cast<double>(n);
    std::vector<double> c(n);
    for (std::size_t i = 0; i < n; ++i) {
      const Point& a = p[i];
      const Point& b = p[(i + 1) % n];
      double qax = a.x - mx, qay = a.y - my, qbx = b.x - mx, qby = b.y - my;
      c[i] = qax * qby - qay * qbx;
    }
    return 0.5 * pairwise_sum(c.data(), n);
  }

  // Point in the polygon, even-odd with exact signs (exact off the boundary).
  bool point_inside(double x, double y) const {
    int count = 0;
    for (std::size_t k = 0; k < ax_.size(); ++k) {
      if ((ay_[k] > y) == (by_[k] > y)) continue;
      int s = orient(ax_[k], ay_[k], bx_[k], by_[k], x, y);
      if (up_[k] ? s > 0 : s < 0) ++count;
    }
    return count % 2 == 1;
  }
  // Exactly on the boundary.
  bool point_on_boundary(double x, double y) const {
    for (std::size_t k = 0; k < ax_.size(); ++k)
      if (x >= xmin_[k] && x <= xmax_[k] && y >= ymin_[k] && y <= ymax_[k] &&
          orient(ax_[k], ay_[k], bx_[k], by_[k], x, y) == 0)
        return true;
    return false;
  }
  bool point_in_closed(double x, double y) const { return point_on_boundary(x, y) || point_inside(x, y); }

  // Is the box (positive area or not) a subset of the closed polygon? (fusion.boxes_inside_region)
  bool contains_box(const Box& b) const;
  // The same for a box of positive area within the bbox, given area(box & polygon) and the
  // float filter's touch (rect_area) [fusion._inside]: no edge meets the open box, and it is
  // inside rather than outside.
  bool box_inside(const Box& b, double area_inside, double touch) const;

  // area(rect & polygon) by Green's theorem (predicates.rect_areas_t), and with tol > 0 the float
  // filter of "a non-vertical edge meets the open rect" (>= 1 surely, 0 surely not, else unsure)
  double rect_area(const Box& r, double tol, double* touch) const {
    double s = 0.0, t = 0.0;
    // the candidate edges from the x-bins the rect covers, in edge order (the sum's order)
    std::size_t b0 = bin(r.x0), b1 = bin(r.x1);
    for (std::size_t w = 0; w < words_; ++w) {
      std::uint64_t mask = 0;
      for (std::size_t bb = b0; bb <= b1; ++bb) mask |= masks_[bb * words_ + w];
      while (mask) {
        std::size_t k = w * 64 + static_cast<std::size_t>(ctz64(mask));
        mask &= mask - 1;
        area_term(k, r, tol, s, t);
      }
    }
    if (touch) *touch = t;
    return std::fabs(s);
  }

  // one edge's term of rect_area
  void area_term(std::size_t k, const Box& r, double tol, double& s, double& t) const {
    {
      if (!(xl_[k] < r.x1 && xr_[k] > r.x0)) return;
      double u0 = std::max(xl_[k], r.x0);
      double length = std::min(xr_[k], r.x1) - u0;
      double p = (u0 - xl_[k]) * slope_[k] + (yl_[k] - r.y0);
      double q = p + length * slope_[k];
      // the mean over the piece of clamp(y, 0, span), y linear from p to q (see predicates.py)
      double a = std::min(p, q), b = std::max(p, q);
      double span = r.y1 - r.y0;
      double lo = std::min(std::max(a, 0.0), span);
      double hi = std::min(std::max(b, 0.0), span);
      double num = (hi - lo) * (hi + lo) * 0.5 + span * (std::max(b, span) - std::max(a, span));
      double width = b - a;
      double mean = width > 0.0 ? num / width : lo;
      s += mean * length * sgn_[k];
      if (tol > 0.0) {
        double am = a - span;
        bool meet = (am < -tol) && (b > tol);
        bool miss = (am >= tol) || (b <= -tol);
        t += meet ? 1.0 : (miss ? 0.0 : 1e-300);
      }
    }
  }

  // No polygon edge meets the open box (positive area; predicates.misses_boundary).
  bool misses_boundary(const Box& f) const {
    for (std::size_t k = 0; k < ax_.size(); ++k) {
      if (!(xmax_[k] > f.x0 && xmin_[k] < f.x1 && ymax_[k] > f.y0 && ymin_[k] < f.y1)) continue;
      int s0 = orient(ax_[k], ay_[k], bx_[k], by_[k], f.x0, f.y0);
      int s1 = orient(ax_[k], ay_[k], bx_[k], by_[k], f.x1, f.y0);
      int s2 = orient(ax_[k], ay_[k], bx_[k], by_[k], f.x1, f.y1);
      int s3 = orient(ax_[k], ay_[k], bx_[k], by_[k], f.x0, f.y1);
      int mx = std::max(std::max(s0, s1), std::max(s2, s3)), mn = std::min(std::min(s0, s1), std::min(s2, s3));
      if (mx > 0 && mn < 0) return false;
    }
    return true;
  }

  // An axis-aligned segment (or a point) inside the closed polygon (predicates.segment_in_polygon).
  bool segment_inside(double x0, double y0, double x1, double y1) const {
    if (!point_in_closed(x0, y0) || !point_in_closed(x1, y1)) return false;
    if (x0 == x1 && y0 == y1) return true;
    bool horizontal = y0 == y1;
    double lo = horizontal ? x0 : y0, hi = horizontal ? x1 : y1, c = horizontal ? y0 : x0;
    std::vector<double> cuts{lo, hi};
    for (std::size_t k = 0; k < ax_.size(); ++k) {
      double va = horizontal ? ax_[k] : ay_[k], vb = horizontal ? bx_[k] : by_[k];
      double wa = horizontal ? ay_[k] : ax_[k], wb = horizontal ? by_[k] : bx_[k];
      if (wa == c && va > lo && va < hi) cuts.push_back(va);
      bool proper = (wa < c && wb > c) || (wa > c && wb < c);
      if (proper) {
        double t = va + (c - wa) * (vb - va) / (wb - wa);
        if (t > lo && t < hi) cuts.push_back(t);
      }
    }
    std::sort(cuts.begin(), cuts.end());
    cuts.erase(std::unique(cuts.begin(), cuts.end()), cuts.end());
    for (std::size_t k = 0; k + 1 < cuts.size(); ++k) {
      double m = 0.5 * (cuts[k] + cuts[k + 1]);
      if (!(horizontal ? point_in_closed(m, c) : point_in_closed(c, m))) return false;
    }
    return true;
  }

  // the float filter's tolerance for this region (polygon.Region.bbox_limits); 0: no filter
  double area_tol() const { return tol_; }
  // a vertical edge meets the open box
  bool vertical_edge_meets(const Box& f) const {
    for (std::size_t k = 0; k < vx_.size(); ++k)
      if (vx_[k] > f.x0 && vx_[k] < f.x1 && vy0_[k] < f.y1 && vy1_[k] > f.y0) return true;
    return false;
  }
  bool has_vertical_edges() const { return !vx_.empty(); }

 private:
  std::vector<Point> polygon_;
  Box bbox_{0, 0, 0, 0};
  std::vector<double> ax_, ay_, bx_, by_, xmin_, xmax_, ymin_, ymax_;
  std::vector<char> up_;
  std::vector<double> xl_, xr_, yl_, slope_, sgn_;  // non-vertical edges, left to right
  std::vector<double> vx_, vy0_, vy1_;              // vertical edges
  double tol_ = 0.0;
  // x-bins of the non-vertical edges: masks_[bin * words_ + w] has bit k % 64 of word k / 64 set
  // when edge k's x-range meets the bin
  std::size_t nbins_ = 0, words_ = 0;
  double bin_x0_ = 0.0, bin_scale_ = 0.0;
  std::vector<std::uint64_t> masks_;

  static int ctz64(std::uint64_t m) {
#if defined(__GNUC__) || defined(__clang__)
    return __builtin_ctzll(m);
#else
    int n = 0;
    while (!(m & 1u)) { m >>= 1; ++n; }
    return n;
#endif
  }
  std::size_t bin(double x) const {  // monotonic in x, so the bins of overlapping ranges overlap
    double f = (x - bin_x0_) * bin_scale_;
    if (!(f > 0.0)) return 0;
    if (f >= static_cast<double>(nbins_ - 1)) return nbins_ - 1;
    return static_cast<std::size_t>(f);
  }

  // numpy's pairwise summation of a contiguous float64 array (np.sum)
  static double pairwise_sum(const double* a, std::size_t n) {
    if (n < 8) {
      double res = 0.0;
      for (std::size_t i = 0; i < n; ++i) res += a[i];
      return res;
    }
    if (n <= 128) {
      double r[8];
      for (int j = 0; j < 8; ++j) r[j] = a[j];
      std::size_t i = 8;
      for (; i < n - (n % 8); i += 8)
        for (int j = 0; j < 8; ++j) r[j] += a[i + static_cast<std::size_t>(j)];
      double res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
      for (; i < n; ++i) res += a[i];
      return res;
    }
    std::size_t n2 = n / 2;
    n2 -= n2 % 8;
    return pairwise_sum(a, n2) + pairwise_sum(a + n2, n - n2);
  }

  void prepare() {
    std::size_t n = polygon_.size();
    double smax = 0.0, cmax = 0.0;
    for (std::size_t i = 0; i < n; ++i) {
      const Point& a = polygon_[i];
      const Point& b = polygon_[(i + 1) % n];
      ax_.push_back(a.x); ay_.push_back(a.y); bx_.push_back(b.x); by_.push_back(b.y);
      xmin_.push_back(std::min(a.x, b.x)); xmax_.push_back(std::max(a.x, b.x));
      ymin_.push_back(std::min(a.y, b.y)); ymax_.push_back(std::max(a.y, b.y));
      up_.push_back(b.y > a.y);
      cmax = std::max(cmax, std::max(std::fabs(a.x), std::fabs(a.y)));
      if (a.x != b.x) {
        bool fwd = b.x > a.x;
        double xl = fwd ? a.x : b.x, xr = fwd ? b.x : a.x, yl = fwd ? a.y : b.y, yr = fwd ? b.y : a.y;
        double slope = (yr - yl) / (xr - xl);
        xl_.push_back(xl); xr_.push_back(xr); yl_.push_back(yl); slope_.push_back(slope);
        sgn_.push_back(fwd ? 1.0 : -1.0);
        if (!(std::fabs(slope) <= smax)) smax = std::fabs(slope);  // NaN/inf propagate to the check below
      } else {
        vx_.push_back(a.x); vy0_.push_back(std::min(a.y, b.y)); vy1_.push_back(std::max(a.y, b.y));
      }
    }
    nbins_ = 64;
    words_ = (xl_.size() + 63) / 64;
    masks_.assign(nbins_ * words_, 0);
    if (!xl_.empty()) {
      double lo = *std::min_element(xl_.begin(), xl_.end()), hi = *std::max_element(xr_.begin(), xr_.end());
      bin_x0_ = lo;
      bin_scale_ = hi > lo ? static_cast<double>(nbins_) / (hi - lo) : 0.0;
      if (!std::isfinite(bin_scale_)) bin_scale_ = 0.0;
      for (std::size_t k = 0; k < xl_.size(); ++k)
        for (std::size_t bb = bin(xl_[k]); bb <= bin(xr_[k]); ++bb) masks_[bb * words_ + k / 64] |= std::uint64_t(1) << (k % 64);
    }
    double tol_scale = (std::isfinite(smax) && smax < 1e12) ? 1e-12 * (1.0 + smax) : 0.0;
    double m = cmax;
    for (double v : {bbox_.x0, bbox_.y0, bbox_.x1, bbox_.y1}) m = std::max(m, std::fabs(v));
    tol_ = tol_scale * (1.0 + m);
  }
};

inline bool Region::contains_box(const Box& b) const {
  if (!(b.x0 >= bbox_.x0 && b.y0 >= bbox_.y0 && b.x1 <= bbox_.x1 && b.y1 <= bbox_.y1)) return false;
  if (b.x1 == b.x0 || b.y1 == b.y0) return segment_inside(b.x0, b.y0, b.x1, b.y1);
  double t = 0.0;
  double g = rect_area(b, tol_, &t);  // within the bbox: the box is its own clipped rect
  return box_inside(b, g, t);
}

inline bool Region::box_inside(const Box& b, double g, double touch) const {
  double a = (b.x1 - b.x0) * (b.y1 - b.y0);
  double ratio = g / (a > 0 ? a : 1.0);
  bool tiny = a < 1e-250;
  bool clear;
  if (tol_ > 0.0) {
    clear = touch < 1.0;
    if (clear && has_vertical_edges() && vertical_edge_meets(b)) clear = false;
    if (clear && touch > 0.0) clear = misses_boundary(b);
  } else {
    if (!(tiny || ratio > 0.25)) return false;  // outside whether or not it meets the boundary
    clear = misses_boundary(b);
  }
  // the open box misses the boundary: wholly inside or wholly outside, and its area inside
  // (area(B) or 0, to ~1e-15 relative) tells which; for sub-ulp boxes the centre's exact test
  bool verdict = ratio > 0.5;
  if (clear && (tiny || (ratio > 0.25 && ratio < 0.75)))
    verdict = point_inside(0.5 * (b.x0 + b.x1), 0.5 * (b.y0 + b.y1));
  return clear && verdict;
}

// ================================================================ fusion (Algorithm 1)
enum Source : std::int8_t { kNarrow = 0, kWide = 1 };

// The fused boxes (fusion.FusionResult): the kept narrow boxes (mapped) first, then the kept
// wide boxes, each group in input order.
struct FusionResult {
  std::vector<Box> boxes;
  std::vector<std::int8_t> source;      // kNarrow or kWide
  std::vector<std::size_t> index;       // the row in its input
  std::vector<double> scores;           // empty when no scores were given
  std::vector<std::int64_t> classes;    // empty when no classes were given
  std::vector<std::size_t> dropped_unmappable;  // narrow boxes that could not be mapped (NaN rows)
  void clear() {
    boxes.clear(); source.clear(); index.clear(); scores.clear(); classes.clear(); dropped_unmappable.clear();
  }
};

// One camera's detections of a frame: boxes, and optionally one score and one class per box.
struct Detections {
  Span<Box> boxes;
  Span<double> scores;
  Span<std::int64_t> classes;
};

namespace detail {

inline std::string repr_box(const Box& b) { return repr_list({b.x0, b.y0, b.x1, b.y1}); }

// boxes.validate_boxes: finite (or, with allow_nan_rows, wholly NaN), x1 >= x0, y1 >= y0
inline Error check_boxes(Span<Box> b, const char* name, bool allow_nan_rows) {
  Error e;
  auto finite = [](const Box& x) {
    return std::isfinite(x.x0) && std::isfinite(x.y0) && std::isfinite(x.x1) && std::isfinite(x.y1);
  };
  auto all_nan = [](const Box& x) { return std::isnan(x.x0) && std::isnan(x.y0) && std::isnan(x.x1) && std::isnan(x.y1); };
  for (std::size_t i = 0; i < b.size; ++i)
    if (!finite(b[i]) && !(allow_nan_rows && all_nan(b[i]))) {
      e.key = std::string(name) + "[" + std::to_string(i) + "]";
      e.reason = e.key + " is not finite" + (allow_nan_rows ? " (a mapped box is all finite or all NaN)" : "") + ": " +
                 repr_box(b[i]);
      return e;
    }
  for (std::size_t i = 0; i < b.size; ++i) {
    bool bad_x = b[i].x1 < b[i].x0, bad_y = b[i].y1 < b[i].y0;
    if (bad_x || bad_y) {
      e.key = std::string(name) + "[" + std::to_string(i) + "]";
      std::string what = bad_x ? "x1 < x0 (" + repr_float(b[i].x1) + " < " + repr_float(b[i].x0) + ")"
                               : "y1 < y0 (" + repr_float(b[i].y1) + " < " + repr_float(b[i].y0) + ")";
      e.reason = e.key + " has " + what + "; boxes are x0, y0, x1, y1";
      return e;
    }
  }
  return e;
}

// the per-call work arrays of fuse_mapped, kept per thread (no allocation per frame)
struct FuseScratch {
  std::vector<char> inside, keep;
  std::vector<std::size_t> wj;
  std::vector<Box> rects;
  std::vector<double> g, touch, live_g;
  std::vector<Box> live;
  std::vector<Box> mapped;  // Rig::fuse
};
inline FuseScratch& fuse_scratch() {
  static thread_local FuseScratch s;
  return s;
}

inline std::string zeta_problem(double zeta) {
  if (!(zeta > 0.0 && zeta <= 1.0)) return "must be a number in (0, 1], got " + repr_float(zeta);
  return "";
}

// fusion.check_box_count
inline Error check_box_count(std::size_t n, const char* name) {
  if (n <= kMaxBoxes) return Error();
  return Error{"", name, std::string(name) + " has " + std::to_string(n) + " boxes; one frame holds at most " +
                             std::to_string(kMaxBoxes)};
}

// fusion._carried's rule for scores: confidences in 0..1 (NaN is none)
inline Error check_scores(Span<double> s, const std::string& name) {
  for (std::size_t i = 0; i < s.size; ++i)
    if (!(s[i] >= 0.0 && s[i] <= 1.0)) {
      std::string key = name + "[" + std::to_string(i) + "]";
      return Error{"", key, key + " is " + repr_float(s[i]) + ": scores are confidences in 0..1"};
    }
  return Error();
}
// int64 classes are whole numbers already (class_ids makes them from numbers)
inline Error check_class_ids(Span<std::int64_t>, const std::string&) { return Error(); }

// fusion._carried: one per box on each side, narrow then wide, each checked by `check`
template <class T, class Check>
Error check_carried(Span<T> narrow, Span<T> wide, std::size_t n, std::size_t m, const char* what, const Check& check) {
  if (narrow.empty() && wide.empty()) return Error();
  for (int side = 0; side < 2; ++side) {
    Span<T> v = side ? wide : narrow;
    std::size_t want = side ? m : n;
    std::string name = std::string(side ? "wide_" : "narrow_") + what;
    if (v.size != want)
      return Error{"", name, name + " must have shape (" + std::to_string(want) + ",), one per box, got (" +
                                 std::to_string(v.size) + ",)"};
    if (Error e = check(v, name)) return e;
  }
  return Error();
}

// pairs (mapped narrow box, wide box meeting R0's bbox) up to which Python's fuse takes every
// area of step 2 from the polygon (boxes._DENSE_PAIRS); beyond, in blocks, a narrow box inside
// R0 meets G = B & R0 in the rectangle b & B (fusion._geometry)
inline constexpr std::size_t kDensePairs = 65536;

}  // namespace detail

// Class ids given as numbers (e.g. a detector's float output) as the ids Detections carries:
// whole numbers only, as the Python runtime's fusion.check_classes has them (3.0 is class 3; 0.5
// or NaN is no class), within 64 bits; `name` names them in the error.
inline Error class_ids(Span<double> labels, std::vector<std::int64_t>& out, const std::string& name = "classes") {
  out.clear();
  out.reserve(labels.size);
  for (std::size_t i = 0; i < labels.size; ++i) {
    double v = labels[i];
    std::string key = name + "[" + std::to_string(i) + "]";
    if (!std::isfinite(v) || std::floor(v) != v)
      return Error{"", key, key + " is " + detail::repr_float(v) + ": class ids are whole numbers"};
    if (!(v >= -0x1p63 && v < 0x1p63))
      return Error{"", key, key + " is " + detail::repr_float(v) + ": beyond the 64-bit class ids of this runtime"};
    out.push_back(static_cast<std::int64_t>(v));
  }
  return Error();
}

// Algorithm 1 on narrow boxes already mapped into the wide frame (fusion.fuse), exactly as the
// Python runtime decides it:
//   1. drop every wide box B that is a subset of the closed polygon R0;
//   2. for each remaining wide box B, G = B & R0: drop every narrow box b with
//      area(b & G) / area(b | G) >= zeta (ties drop; an IoU within zeta * kTieRtol below zeta is a tie);
//   3. return the kept narrow boxes, then the kept wide boxes.
// A narrow row of NaN (unmappable) is listed in dropped_unmappable, never output.
inline Error fuse_mapped(const Detections& narrow_mapped, const Detections& wide, const Region& region, double zeta,
                         FusionResult& out) {
  out.clear();
  Span<Box> nb = narrow_mapped.boxes, wb = wide.boxes;
  if (Error e = detail::check_boxes(nb, "narrow_boxes_mapped", true)) return e;
  if (Error e = detail::check_boxes(wb, "wide_boxes", false)) return e;
  std::string zp = detail::zeta_problem(zeta);
  if (!zp.empty()) return Error{"", "zeta", "zeta " + zp};
  std::size_t n = nb.size, m = wb.size;
  if (Error e = detail::check_box_count(n, "narrow_boxes_mapped")) return e;
  if (Error e = detail::check_box_count(m, "wide_boxes")) return e;
  if (Error e = detail::check_carried(narrow_mapped.scores, wide.scores, n, m, "scores", detail::check_scores)) return e;
  if (Error e = detail::check_carried(narrow_mapped.classes, wide.classes, n, m, "classes", detail::check_class_ids))
    return e;

  const Box& bb = region.bbox();
  double tol = region.area_tol();
  // wide boxes meeting R0's bbox with positive area (G is empty for the others), clipped to it
  detail::FuseScratch& S = detail::fuse_scratch();
  std::vector<char>& inside = S.inside;
  std::vector<std::size_t>& wj = S.wj;
  std::vector<Box>& rects = S.rects;
  std::vector<double>&g = S.g, &touch = S.touch;
  inside.assign(m, 0);
  wj.clear();
  rects.clear();
  g.clear();
  touch.clear();
  for (std::size_t j = 0; j < m; ++j) {
    const Box& w = wb[j];
    if (w.x0 < bb.x1 && w.y0 < bb.y1 && w.x1 > bb.x0 && w.y1 > bb.y0) {
      wj.push_back(j);
      rects.push_back({std::max(w.x0, bb.x0), std::max(w.y0, bb.y0), std::min(w.x1, bb.x1), std::min(w.y1, bb.y1)});
      double t = 0.0;
      g.push_back(region.rect_area(rects.back(), tol, tol > 0.0 ? &t : nullptr));
      touch.push_back(t);
    }
  }
  // step 1, per wide box within R0's bbox [fusion._inside]
  for (std::size_t k = 0, at = 0; k < m; ++k) {
    const Box& b = wb[k];
    bool within = b.x0 >= bb.x0 && b.y0 >= bb.y0 && b.x1 <= bb.x1 && b.y1 <= bb.y1;
    while (at < wj.size() && wj[at] < k) ++at;
    if (!within) continue;
    inside[k] = (b.x1 == b.x0 || b.y1 == b.y0) ? region.segment_inside(b.x0, b.y0, b.x1, b.y1)
                                                : region.box_inside(b, g[at], touch[at]);
  }
  // step 2: the pairs (narrow box, live wide box) overlapping with positive area
  std::vector<Box>& live = S.live;
  std::vector<double>& live_g = S.live_g;
  live.clear();
  live_g.clear();
  for (std::size_t k = 0; k < wj.size(); ++k)
    if (!inside[wj[k]]) {
      live.push_back(rects[k]);
      live_g.push_back(g[k]);
    }
  std::vector<char>& keep = S.keep;
  keep.assign(n, 1);
  // the same areas as Python's, bit for bit: in a frame beyond kDensePairs pairs, b & G of a
  // narrow box inside R0 is the rectangle b & B, else the polygon's integral
  std::size_t mappable = 0;
  for (std::size_t i = 0; i < n; ++i) mappable += !std::isnan(nb[i].x0);
  const bool blocks = mappable * wj.size() > detail::kDensePairs;
  const double threshold = zeta * (1.0 - kTieRtol);
  for (std::size_t i = 0; i < n; ++i) {
    const Box& b = nb[i];
    if (std::isnan(b.x0)) {
      keep[i] = 0;
      out.dropped_unmappable.push_back(i);
      continue;
    }
    const bool rect = blocks && !live.empty() && region.contains_box(b);
    double a = (b.x1 - b.x0) * (b.y1 - b.y0);
    for (std::size_t k = 0; k < live.size() && keep[i]; ++k) {
      const Box& r = live[k];
      Box pr{std::max(b.x0, r.x0), std::max(b.y0, r.y0), std::min(b.x1, r.x1), std::min(b.y1, r.y1)};
      if (!(pr.x1 > pr.x0 && pr.y1 > pr.y0)) continue;
      double inter = rect ? (pr.x1 - pr.x0) * (pr.y1 - pr.y0) : region.rect_area(pr, 0.0, nullptr);
      double gp = live_g[k];
      inter = std::min(inter, std::min(a, gp));  // rounding must not push the IoU past 1
      double uni = a + gp - inter;
      double iou = uni > 0 ? inter / uni : 0.0;
      if (iou >= threshold) keep[i] = 0;
    }
  }
  // step 3
  bool scores = !(narrow_mapped.scores.empty() && wide.scores.empty());
  bool classes = !(narrow_mapped.classes.empty() && wide.classes.empty());
  for (std::size_t i = 0; i < n; ++i)
    if (keep[i]) {
      out.boxes.push_back(nb[i]);
      out.source.push_back(kNarrow);
      out.index.push_back(i);
      if (scores) out.scores.push_back(narrow_mapped.scores[i]);
      if (classes) out.classes.push_back(narrow_mapped.classes[i]);
    }
  for (std::size_t j = 0; j < m; ++j)
    if (!inside[j]) {
      out.boxes.push_back(wb[j]);
      out.source.push_back(kWide);
      out.index.push_back(j);
      if (scores) out.scores.push_back(wide.scores[j]);
      if (classes) out.classes.push_back(wide.classes[j]);
    }
  return Error();
}

// The weights of a box's outline samples, s per edge (boxes._outline_matrices): t = k / s,
// 1 - t and 1 - (1 - t), as the Python runtime computes them.
struct OutlineWeights {
  int s = 0;
  std::vector<double> t, one_minus_t, one_minus_one_minus_t;
  explicit OutlineWeights(int samples) : s(samples) {
    for (int k = 0; k < s; ++k) {
      t.push_back(static_cast<double>(k) / s);
      one_minus_t.push_back(1.0 - t.back());
      one_minus_one_minus_t.push_back(1.0 - one_minus_t.back());
    }
  }
};

// ================================================================ the lookup table
// The narrow-to-wide mapping tabulated on a regular grid of narrow pixels, interpolated
// bicubically (mapping.MappingLUT): per cell the tensor product of Lagrange's cubics through
// its 4 x 4 surrounding nodes, error O(h^4); one ring of nodes beyond the interpolated grid
// completes the stencils. `max_error_px` is measured against the exact chain at every
// mid-point of the interpolated grid.
class MappingTable {
 public:
  double step_px = 0.0;
  double origin_x = 0.0, origin_y = 0.0;  // narrow pixel of node (0, 0)
  int nx = 0, ny = 0;                     // nodes
  double max_error_px = std::numeric_limits<double>::infinity();

  bool empty() const { return nx == 0; }

  // Build from `exact(px, py, x, y)` over the narrow image (width x height) grown by margin_px.
  template <class Exact>
  static MappingTable build(const Exact& exact, int width, int height, double step, double margin) {
    MappingTable t;
    t.step_px = step;
    t.inv_step_ = 1.0 / step;
    t.origin_x = t.origin_y = -0.5 - margin - step;
    t.nx = static_cast<int>(std::ceil((width + 2 * margin) / step)) + 3;
    t.ny = static_cast<int>(std::ceil((height + 2 * margin) / step)) + 3;
    std::vector<double> nodes(static_cast<std::size_t>(t.nx) * static_cast<std::size_t>(t.ny) * 2);
    for (int i = 0; i < t.ny; ++i)
      for (int j = 0; j < t.nx; ++j) {
        double x, y;
        exact(t.origin_x + step * j, t.origin_y + step * i, x, y);
        std::size_t k = (static_cast<std::size_t>(i) * static_cast<std::size_t>(t.nx) + static_cast<std::size_t>(j)) * 2;
        nodes[k] = x;
        nodes[k + 1] = y;
      }
    t.coefficients(nodes);
    // the measured error: every mid-point of the interpolated grid (nodes 1 .. n - 2)
    double worst = 0.0;
    for (int ky = 0; ky <= 2 * (t.ny - 3); ++ky)
      for (int kx = 0; kx <= 2 * (t.nx - 3); ++kx) {
        if (ky % 2 == 0 && kx % 2 == 0) continue;
        double px = t.origin_x + step * (1 + 0.5 * kx), py = t.origin_y + step * (1 + 0.5 * ky);
        double x, y, ex, ey;
        exact(px, py, ex, ey);
        if (!t.interpolate(px, py, x, y)) continue;  // a cell with a NaN node: the exact chain there
        double e = std::hypot(x - ex, y - ey);
        if (e > worst) worst = e;
      }
    t.max_error_px = worst;
    return t;
  }

  // The coarsest table whose measured error is at most max_error_px (MappingLUT.build_within):
  // the h^4 law predicts the step from one table; no table of more than about max_nodes nodes
  // (mapping.MAX_LUT_NODES) is built, so a huge image or a lens folding inside it costs
  // milliseconds: empty (the exact chain) when no table within that meets the bound.
  template <class Exact>
  static MappingTable build_within(const Exact& exact, int width, int height, double max_error_px,
                                   double coarse_step_px = 64.0, std::size_t max_nodes = std::size_t(1) << 15) {
    double finest = std::max(0.5, std::sqrt(static_cast<double>(width) * height / static_cast<double>(max_nodes)));
    double step = std::max(coarse_step_px, finest);
    MappingTable t = build(exact, width, height, step, step);
    if (t.max_error_px > 0.0 && t.max_error_px < max_error_px) {
      double grow = std::min(0.9 * std::pow(max_error_px / t.max_error_px, 0.25), 2.0);
      if (grow > 1.0) {
        MappingTable c = build(exact, width, height, step * grow, step * grow);
        if (c.max_error_px <= max_error_px) {
          t = std::move(c);
          step *= grow;
        }
      }
    }
    while (t.max_error_px > max_error_px) {
      double ratio = std::isfinite(t.max_error_px) ? std::pow(max_error_px / t.max_error_px, 0.25) : 0.5;
      step *= std::min(0.9 * ratio, 0.5);
      if (step < finest) break;
      t = build(exact, width, height, step, step);
    }
    if (!(t.max_error_px <= max_error_px)) return MappingTable();
    return t;
  }

  // The interpolated value at a narrow pixel; false outside the interpolated grid or in a cell
  // with a NaN node (then the caller takes the exact chain).
  bool interpolate(double px, double py, double& x, double& y) const {
    double u = (px - origin_x) * inv_step_, v = (py - origin_y) * inv_step_;
    if (!(u >= 1.0 && u <= nx - 2 && v >= 1.0 && v <= ny - 2)) return false;
    int j = std::min(static_cast<int>(u), nx - 3), i = std::min(static_cast<int>(v), ny - 3);
    double fu = u - j, fv = v - i;
    const double* c = &coef_[(static_cast<std::size_t>(i - 1) * static_cast<std::size_t>(nx - 3) +
                              static_cast<std::size_t>(j - 1)) * 32];
    // c[(a * 4 + b) * 2 + component]: power a of u, power b of v; Horner in u, then in v
    double r[8];
    for (int k = 0; k < 8; ++k) r[k] = c[24 + k] * fu;
    for (int k = 0; k < 8; ++k) r[k] = (r[k] + c[16 + k]) * fu;
    for (int k = 0; k < 8; ++k) r[k] = (r[k] + c[8 + k]) * fu;
    for (int k = 0; k < 8; ++k) r[k] = r[k] + c[k];
    x = ((r[6] * fv + r[4]) * fv + r[2]) * fv + r[0];
    y = ((r[7] * fv + r[5]) * fv + r[3]) * fv + r[1];
    return !(std::isnan(x) || std::isnan(y));
  }

  // The bounding box of a box's mapped outline (the samples of `w`, as Rig::map_boxes_exact
  // takes them), interpolated; `exact(Point)` maps the points off the grid or in a NaN cell, and
  // a NaN point makes the box a NaN row. Along an edge one coordinate is fixed, so each cell's
  // bicubic is first reduced to a cubic in the other, once per cell the edge crosses.
  template <class Exact>
  Box map_outline(const Box& b, const OutlineWeights& w, const Exact& exact) const {
    if (w.s == 8) return outline<8>(b, w, exact);  // the default: loops of fixed length, vectorised
    return outline<0>(b, w, exact);
  }

 private:
  template <int S, class Exact>
  Box outline(const Box& b, const OutlineWeights& ow, const Exact& exact) const {
    const int s = S ? S : ow.s;
    const double inf = std::numeric_limits<double>::infinity();
    double x0 = inf, y0 = inf, x1 = -inf, y1 = -inf;
    std::vector<double> buf;  // only for more than kStack samples per edge
    constexpr int kStack = S ? S : 64;
    double st[kStack];
    double* wm = s <= kStack ? st : (buf.resize(static_cast<std::size_t>(s)), buf.data());
    for (int edge = 0; edge < 4; ++edge) {
      const bool horizontal = edge % 2 == 0;  // top, right, bottom, left: clockwise from (x0, y0)
      const double fixed = edge == 0 ? b.y0 : (edge == 1 ? b.x1 : (edge == 2 ? b.y1 : b.x0));
      const double lo = horizontal ? b.x0 : b.y0, hi = horizontal ? b.x1 : b.y1;
      // the moving coordinate lo (1 - w) + hi w, w = t on the top and right edges, 1 - t on the
      // bottom and left ones (boxes._outline_matrices)
      const double* a = edge < 2 ? ow.one_minus_t.data() : ow.one_minus_one_minus_t.data();
      const double* c = edge < 2 ? ow.t.data() : ow.one_minus_t.data();
      const int nfix = horizontal ? ny : nx, nmov = horizontal ? nx : ny;
      const double omov = horizontal ? origin_x : origin_y;
      for (int k = 0; k < s; ++k) wm[k] = (lo * a[k] + hi * c[k] - omov) * inv_step_;
      const double wf = (fixed - (horizontal ? origin_y : origin_x)) * inv_step_;
      const bool fixed_in = wf >= 1.0 && wf <= nfix - 2;
      const int cf = fixed_in ? std::min(static_cast<int>(wf), nfix - 3) : 0;
      const double ff = wf - cf;
      // the cell index min(floor(w), n - 3) follows the samples' order along the edge (to within
      // an ulp): one cell at both ends means one cell for the whole edge, the common case
      const double wa = wm[0], wb = wm[s - 1];
      const bool in = fixed_in && std::min(wa, wb) >= 1.0 && std::max(wa, wb) <= nmov - 2;
      const int ca = in ? std::min(static_cast<int>(wa), nmov - 3) : 0;
      const int cb = in ? std::min(static_cast<int>(wb), nmov - 3) : 0;
      double d[8];
      if (in && ca == cb) {
        if (horizontal) reduce_v(cf, ca, ff, d);
        else reduce_u(ca, cf, ff, d);
        const double base = ca;
        double ex0 = inf, ey0 = inf, ex1 = -inf, ey1 = -inf;
        bool bad = false;
        for (int k = 0; k < s; ++k) {
          const double fm = wm[k] - base;
          const double qx = ((d[6] * fm + d[4]) * fm + d[2]) * fm + d[0];
          const double qy = ((d[7] * fm + d[5]) * fm + d[3]) * fm + d[1];
          bad |= (qx != qx) | (qy != qy);
          ex0 = std::min(ex0, qx); ey0 = std::min(ey0, qy); ex1 = std::max(ex1, qx); ey1 = std::max(ey1, qy);
        }
        if (!bad) {
          x0 = std::min(x0, ex0); y0 = std::min(y0, ey0); x1 = std::max(x1, ex1); y1 = std::max(y1, ey1);
          continue;
        }
      }
      // several cells, the grid's border or a NaN cell: sample by sample
      int cached = -1;
      for (int k = 0; k < s; ++k) {
        double qx = detail_nan(), qy = detail_nan();
        if (fixed_in && wm[k] >= 1.0 && wm[k] <= nmov - 2) {
          int cm = std::min(static_cast<int>(wm[k]), nmov - 3);
          if (cm != cached) {
            cached = cm;
            if (horizontal) reduce_v(cf, cm, ff, d);
            else reduce_u(cm, cf, ff, d);
          }
          double fm = wm[k] - cm;
          qx = ((d[6] * fm + d[4]) * fm + d[2]) * fm + d[0];
          qy = ((d[7] * fm + d[5]) * fm + d[3]) * fm + d[1];
        }
        if (std::isnan(qx) || std::isnan(qy)) {
          double m = lo * a[k] + hi * c[k];
          Point r = exact(horizontal ? Point{m, fixed} : Point{fixed, m});
          if (std::isnan(r.x) || std::isnan(r.y)) return {detail_nan(), detail_nan(), detail_nan(), detail_nan()};
          qx = r.x;
          qy = r.y;
        }
        x0 = std::min(x0, qx); y0 = std::min(y0, qy); x1 = std::max(x1, qx); y1 = std::max(y1, qy);
      }
    }
    return {x0, y0, x1, y1};
  }

 private:
  std::vector<double> coef_;  // per cell (1 .. n - 3 along each axis) 32 power-basis coefficients
  double inv_step_ = 0.0;

  static double detail_nan() { return std::numeric_limits<double>::quiet_NaN(); }

  const double* cell(int i, int j) const {
    return &coef_[(static_cast<std::size_t>(i - 1) * static_cast<std::size_t>(nx - 3) + static_cast<std::size_t>(j - 1)) * 32];
  }
  // cell (i, j)'s bicubic with v fixed at f: a cubic in u, d[a * 2 + component]
  void reduce_v(int i, int j, double f, double d[8]) const {
    const double* c = cell(i, j);  // c[a * 8 + b * 2 + component]
    for (int a = 0; a < 4; ++a) {
      const double* ca = c + a * 8;
      for (int comp = 0; comp < 2; ++comp) d[a * 2 + comp] = ((ca[6 + comp] * f + ca[4 + comp]) * f + ca[2 + comp]) * f + ca[comp];
    }
  }
  // cell (i, j)'s bicubic with u fixed at f: a cubic in v, d[b * 2 + component]
  void reduce_u(int i, int j, double f, double d[8]) const {
    const double* c = cell(i, j);
    for (int k = 0; k < 8; ++k) d[k] = ((c[24 + k] * f + c[16 + k]) * f + c[8 + k]) * f + c[k];
  }

  void coefficients(const std::vector<double>& nodes) {
    // Lagrange's cubic through the nodes -1, 0, 1, 2: row k = coefficients of t^0 .. t^3 of
    // node (k - 1)'s weight (mapping._CUBIC)
    static const double M[4][4] = {{0.0, -1.0 / 3.0, 0.5, -1.0 / 6.0},
                                   {1.0, -0.5, -1.0, 0.5},
                                   {0.0, 1.0, 0.5, -0.5},
                                   {0.0, -1.0 / 6.0, 0.0, 1.0 / 6.0}};
    std::size_t cx = static_cast<std::size_t>(nx - 3), cy = static_cast<std::size_t>(ny - 3);
    coef_.assign(cx * cy * 32, 0.0);
    for (std::size_t i = 0; i < cy; ++i)
      for (std::size_t j = 0; j < cx; ++j)
        for (int comp = 0; comp < 2; ++comp) {
          double F[4][4], T[4][4];  // F[l][k]: node (i + l, j + k); T = F M (along u)
          for (int l = 0; l < 4; ++l)
            for (int k = 0; k < 4; ++k)
              F[l][k] = nodes[((i + static_cast<std::size_t>(l)) * static_cast<std::size_t>(nx) + j +
                               static_cast<std::size_t>(k)) * 2 + static_cast<std::size_t>(comp)];
          for (int l = 0; l < 4; ++l)
            for (int a = 0; a < 4; ++a) {
              double s = 0.0;
              for (int k = 0; k < 4; ++k) s += F[l][k] * M[k][a];
              T[l][a] = s;
            }
          double* c = &coef_[(i * cx + j) * 32];
          for (int a = 0; a < 4; ++a)
            for (int b = 0; b < 4; ++b) {
              double s = 0.0;
              for (int l = 0; l < 4; ++l) s += M[l][b] * T[l][a];
              c[(a * 4 + b) * 2 + comp] = s;
            }
        }
  }
};

// The height of one class's objects, in metres (the size prior of a depth).
struct ClassHeight {
  std::int64_t class_id;
  double height_m;
};

// How Rig::fuse maps the narrow boxes and which threshold it applies.
struct FuseOptions {
  double zeta = std::numeric_limits<double>::quiet_NaN();  // NaN: the file's fusion.zeta
  // at most one of these (metres, positive and finite): each narrow box at its depth (one, or one
  // per box), or at the depth its object's height gives (one, or one per box), or by its class's
  // height (the narrow classes; a class without one maps with the homography)
  Span<double> depth_m;
  Span<double> object_height_m;
  Span<ClassHeight> class_height_m;
  int samples_per_edge = 8;
};

// ================================================================ the calibration
struct LoadOptions {
  bool lookup_table = true;           // tabulate the box mapping (map_boxes); map_points is exact
  double lut_max_error_px = 0.0005;   // the table's bound, measured at its mid-points
};

// A loaded calibration, ready to map and fuse (rig.RigCalibration). Every method is const and may
// be called from several threads at once; the fields are the file's, to read (the lookup table
// was built for them: changing them would not rebuild it).
class Rig {
 public:
  std::string rig_name, created_utc, generator;
  Camera narrow, wide;
  double H_wide_from_narrow[3][3] = {{1, 0, 0}, {0, 1, 0}, {0, 0, 1}};
  Region region;  // R0, in distorted wide pixels
  double zeta = 0.5;
  bool has_extrinsics = false;
  double R_wide_from_narrow[3][3] = {{1, 0, 0}, {0, 1, 0}, {0, 0, 1}};
  double t_wide_from_narrow_m[3] = {0, 0, 0};
  bool file_has_depth_range = false;
  double depth_range_m[2] = {kDefaultDepthRangeM[0], kDefaultDepthRangeM[1]};  // the file's, else 20-200 m
  std::string verdict;                     // quality.verdict: pass, warn or fail ("": a file from before it)
  std::vector<std::string> failed_checks;  // quality.failed_checks (empty when none or not given)

  // Read and validate calib.yaml (as calibfile.read_calibration without PyYAML); `err` names the
  // file, the key and the reason when it fails (then the Rig is empty).
  static Rig load(const std::string& path, Error& err, const LoadOptions& options = LoadOptions());
#if defined(__cpp_exceptions)
  // load(), throwing a Failure (a std::runtime_error, what(): err.message()) on failure.
  static Rig load_or_throw(const std::string& path, const LoadOptions& options = LoadOptions()) {
    Error err;
    Rig rig = load(path, err, options);
    throw_if_error(err);
    return rig;
  }
#endif

  bool empty() const { return narrow.lens == nullptr; }
  const MappingTable& lut() const { return lut_; }

  // ---------------------------------------------------------------- points
  // Distorted narrow pixel -> distorted wide pixel: through the lookup table where the rig has
  // one (within lut().max_error_px), else the exact chain; NaN where the chain has no answer.
  Point map_point(Point p) const {
    Point q;
    if (!lut_.empty() && lut_.interpolate(p.x, p.y, q.x, q.y)) return q;
    return map_point_exact(p);
  }
  // The exact chain: undistort (narrow model), H_wide_from_narrow, distort (wide model).
  Point map_point_exact(Point p) const {
    if (!std::isfinite(p.x) || !std::isfinite(p.y)) return {detail::nan(), detail::nan()};
    Point ideal = narrow.undistort(p);
    const auto& H = H_wide_from_narrow;
    double hx = p_dot(H[0], ideal) + H[0][2], hy = p_dot(H[1], ideal) + H[1][2], hw = p_dot(H[2], ideal) + H[2][2];
    if (!(std::fabs(hw) > 1e-12)) return {detail::nan(), detail::nan()};
    return wide.distort({hx / hw, hy / hw});
  }
  void map_points(Span<Point> in, std::vector<Point>& out) const {
    out.resize(in.size);
    for (std::size_t i = 0; i < in.size; ++i) out[i] = map_point(in[i]);
  }
  // At depth_m metres along the narrow optical axis (one number, or one per point; positive and
  // finite): the point Z (x, y, 1) on the pixel's ray projected by the wide camera through
  // wide_from_narrow (mapping.map_at_depth); a non-finite point is a NaN row.
  Error map_points_at_depth(Span<Point> in, Span<double> depth_m, std::vector<Point>& out) const {
    out.clear();
    if (Error e = check_extrinsics()) return e;
    if (Error e = check_depths(depth_m, in.size, "depth_m")) return e;
    out.resize(in.size);
    for (std::size_t i = 0; i < in.size; ++i) out[i] = map_at_depth(in[i], depth_m.size == 1 ? depth_m[0] : depth_m[i]);
    return Error();
  }

  // ---------------------------------------------------------------- boxes
  // Narrow boxes -> the bounding boxes of their mapped outlines (4 samples_per_edge points, corners
  // exact): the lookup table where the rig has one, the exact chain elsewhere; a box any of whose
  // outline points has no wide pixel is a NaN row (mapping.map_boxes).
  Error map_boxes(Span<Box> boxes, std::vector<Box>& out, int samples_per_edge = 8) const {
    return map_each(boxes, out, samples_per_edge, [this](const Box& b, const OutlineWeights& w) { return map_box(b, w); });
  }
  // The same through the exact chain for every point (the reference).
  Error map_boxes_exact(Span<Box> boxes, std::vector<Box>& out, int samples_per_edge = 8) const {
    return map_each(boxes, out, samples_per_edge, [this](const Box& b, const OutlineWeights& w) {
      return map_outline(b, w, [this](Point p) { return map_point_exact(p); });
    });
  }
  // Each box at its depth (one number or one per box; positive and finite), by the exact chain.
  Error map_boxes_at_depth(Span<Box> boxes, Span<double> depth_m, std::vector<Box>& out, int samples_per_edge = 8) const {
    out.clear();
    if (Error e = detail::check_boxes(boxes, "boxes", false)) return e;
    if (Error e = check_depths(depth_m, boxes.size, "depth_m")) return e;
    return map_at_depths(boxes, depth_m, out, samples_per_edge);
  }
  // Each box's depth from its object's height (metres; one number or one per box, positive and
  // finite): Z = f_y * height / h, h the box's height in ideal pixels along its centre column,
  // clamped to depth_range_m; NaN (no depth) for a box within a pixel of the image's top or
  // bottom edge (rig.box_depths).
  Error box_depths(Span<Box> boxes, Span<double> object_height_m, std::vector<double>& out) const {
    out.clear();
    if (Error e = detail::check_boxes(boxes, "boxes", false)) return e;
    if (Error e = check_depths(object_height_m, boxes.size, "object_height_m")) return e;
    depths_from_heights(boxes, out,
                        [&](std::size_t i) { return object_height_m[object_height_m.size == 1 ? 0 : i]; });
    return Error();
  }
  // The same with one height per class (each positive and finite, each class once) and the boxes'
  // classes: a box whose class has no height gets NaN, no depth (rig.box_depths with a mapping).
  Error box_depths(Span<Box> boxes, Span<ClassHeight> object_height_m, Span<std::int64_t> classes,
                   std::vector<double>& out) const {
    out.clear();
    if (Error e = detail::check_boxes(boxes, "boxes", false)) return e;
    if (classes.size != boxes.size) {
      if (classes.empty()) return Error{"", "classes", "object_height_m per class needs the boxes' classes"};
      return Error{"", "classes", "classes must have shape (" + std::to_string(boxes.size) + ",), one per box, got (" +
                                      std::to_string(classes.size) + ",)"};
    }
    std::unordered_map<std::int64_t, double> height;
    for (std::size_t k = 0; k < object_height_m.size; ++k) {
      const ClassHeight& c = object_height_m[k];
      const std::string name = "object_height_m[" + std::to_string(c.class_id) + "]";
      if (height.count(c.class_id))
        return Error{"", name, "object_height_m gives class " + std::to_string(c.class_id) + " twice"};
      if (Error e = check_depths(Span<double>(&c.height_m, 1), 1, name.c_str())) return e;
      height[c.class_id] = c.height_m;
    }
    depths_from_heights(boxes, out, [&](std::size_t i) {
      auto it = height.find(classes[i]);
      return it == height.end() ? detail::nan() : it->second;
    });
    return Error();
  }
  // Boxes at the depths their objects' heights give (box_depths); boxes without one map with the
  // homography (rig.map_boxes with object_height_m).
  Error map_boxes_from_height(Span<Box> boxes, Span<double> object_height_m, std::vector<Box>& out,
                              int samples_per_edge = 8) const {
    out.clear();
    std::vector<double> d;
    if (Error e = box_depths(boxes, object_height_m, d)) return e;
    return map_at_depths(boxes, d, out, samples_per_edge);
  }
  Error map_boxes_from_height(Span<Box> boxes, Span<ClassHeight> object_height_m, Span<std::int64_t> classes,
                              std::vector<Box>& out, int samples_per_edge = 8) const {
    out.clear();
    std::vector<double> d;
    if (Error e = box_depths(boxes, object_height_m, classes, d)) return e;
    return map_at_depths(boxes, d, out, samples_per_edge);
  }

  // ---------------------------------------------------------------- fusion
  // Map the narrow boxes (map_boxes, or at their depths) and fuse them with the wide ones
  // (fuse_mapped; rig.RigCalibration.fuse). Scores and classes are carried, not used; a frame of
  // more than kMaxBoxes boxes a side is refused before any work.
  Error fuse(const Detections& narrow_det, const Detections& wide_det, FusionResult& out,
             const FuseOptions& options = FuseOptions()) const {
    out.clear();
    if (Error e = detail::check_box_count(narrow_det.boxes.size, "narrow_boxes")) return e;
    if (Error e = detail::check_box_count(wide_det.boxes.size, "wide_boxes")) return e;
    std::vector<Box>& mapped = detail::fuse_scratch().mapped;
    Error e;
    int given = !options.depth_m.empty() + !options.object_height_m.empty() + !options.class_height_m.empty();
    if (given > 1) return Error{"", "depth_m", "give depth_m or object_height_m, not both"};
    if (!options.depth_m.empty()) e = map_boxes_at_depth(narrow_det.boxes, options.depth_m, mapped, options.samples_per_edge);
    else if (!options.object_height_m.empty())
      e = map_boxes_from_height(narrow_det.boxes, options.object_height_m, mapped, options.samples_per_edge);
    else if (!options.class_height_m.empty())
      e = map_boxes_from_height(narrow_det.boxes, options.class_height_m, narrow_det.classes, mapped,
                                options.samples_per_edge);
    else e = map_boxes(narrow_det.boxes, mapped, options.samples_per_edge);
    if (e) return e;
    Detections m{mapped, narrow_det.scores, narrow_det.classes};
    return fuse_mapped(m, wide_det, region, std::isnan(options.zeta) ? zeta : options.zeta, out);
  }

 private:
  MappingTable lut_;

  static double p_dot(const double* row, Point p) { return p.x * row[0] + p.y * row[1]; }

  // validated boxes, each mapped by map(box, weights)
  template <class Map>
  Error map_each(Span<Box> boxes, std::vector<Box>& out, int samples_per_edge, const Map& map) const {
    out.clear();
    if (Error e = detail::check_boxes(boxes, "boxes", false)) return e;
    if (Error e = check_samples(samples_per_edge)) return e;
    out.resize(boxes.size);
    const OutlineWeights& w = weights(samples_per_edge);
    for (std::size_t i = 0; i < boxes.size; ++i) out[i] = map(boxes[i], w);
    return Error();
  }
  // the outline weights of s samples per edge, kept per thread for the last s asked for
  static const OutlineWeights& weights(int s) {
    static thread_local OutlineWeights w(8);
    if (w.s != s) w = OutlineWeights(s);
    return w;
  }
  // a box through the homography: the table where there is one, else the exact chain
  Box map_box(const Box& b, const OutlineWeights& w) const {
    auto exact = [this](Point p) { return map_point_exact(p); };
    return lut_.empty() ? map_outline(b, w, exact) : lut_.map_outline(b, w, exact);
  }

  // boxes at depths already checked, a NaN depth mapping with the homography (rig.map_boxes)
  Error map_at_depths(Span<Box> boxes, Span<double> depth_m, std::vector<Box>& out, int samples_per_edge) const {
    if (Error e = check_extrinsics()) return e;
    if (Error e = check_samples(samples_per_edge)) return e;
    out.resize(boxes.size);
    const OutlineWeights& w = weights(samples_per_edge);
    for (std::size_t i = 0; i < boxes.size; ++i) {
      double d = depth_m.size == 1 ? depth_m[0] : depth_m[i];
      if (std::isnan(d)) out[i] = map_box(boxes[i], w);
      else out[i] = map_outline(boxes[i], w, [this, d](Point p) { return map_at_depth(p, d); });
    }
    return Error();
  }
  // rig.box_depths for boxes already checked, height(i) the height of box i's object (NaN: none)
  template <class Height>
  void depths_from_heights(Span<Box> boxes, std::vector<double>& out, const Height& height) const {
    out.resize(boxes.size);
    for (std::size_t i = 0; i < boxes.size; ++i) {
      const Box& b = boxes[i];
      double h = height(i);
      double xc = 0.5 * (b.x0 + b.x1);
      Point top = narrow.undistort({xc, b.y0}), bottom = narrow.undistort({xc, b.y1});
      double span = bottom.y - top.y;
      double z = narrow.fy() * h / span;
      if (!(span > 0) || !std::isfinite(z)) z = detail::nan();
      if (b.y0 <= 0.5 || b.y1 >= narrow.height - 1.5) z = detail::nan();  // cut by the frame
      if (!std::isnan(z)) z = std::min(std::max(z, depth_range_m[0]), depth_range_m[1]);
      out[i] = z;
    }
  }

  Point map_at_depth(Point p, double depth) const {
    if (!std::isfinite(p.x) || !std::isfinite(p.y) || !std::isfinite(depth)) return {detail::nan(), detail::nan()};
    double x, y;
    narrow.normalized_from_pixel(p, x, y);
    const auto& R = R_wide_from_narrow;
    const auto& t = t_wide_from_narrow_m;
    // R X + t over Z: the same direction, and no overflow for far points
    double X = x * R[0][0] + y * R[0][1] + R[0][2] + t[0] / depth;
    double Y = x * R[1][0] + y * R[1][1] + R[1][2] + t[1] / depth;
    double Z = x * R[2][0] + y * R[2][1] + R[2][2] + t[2] / depth;
    return wide.project(X, Y, Z);
  }

  template <class Map>
  static Box map_outline(const Box& b, const OutlineWeights& w, const Map& map) {
    double x0 = std::numeric_limits<double>::infinity(), y0 = x0, x1 = -x0, y1 = -x0;
    for (int edge = 0; edge < 4; ++edge)
      for (int k = 0; k < w.s; ++k) {
        // boxes.box_outline: top, right, bottom, left, clockwise from (x0, y0); corners exact
        std::size_t i = static_cast<std::size_t>(k);
        Point p;
        switch (edge) {
          case 0: p = {b.x0 * w.one_minus_t[i] + b.x1 * w.t[i], b.y0}; break;
          case 1: p = {b.x1, b.y0 * w.one_minus_t[i] + b.y1 * w.t[i]}; break;
          case 2: p = {b.x0 * w.one_minus_one_minus_t[i] + b.x1 * w.one_minus_t[i], b.y1}; break;
          default: p = {b.x0, b.y0 * w.one_minus_one_minus_t[i] + b.y1 * w.one_minus_t[i]}; break;
        }
        Point q = map(p);
        if (std::isnan(q.x) || std::isnan(q.y)) return {detail::nan(), detail::nan(), detail::nan(), detail::nan()};
        x0 = std::min(x0, q.x); y0 = std::min(y0, q.y); x1 = std::max(x1, q.x); y1 = std::max(y1, q.y);
      }
    return {x0, y0, x1, y1};
  }

  static Error check_samples(int s) {
    if (s < 1)
      return Error{"", "samples_per_edge", "samples_per_edge must be a positive integer, got " + std::to_string(s)};
    return Error();
  }
  static Error check_depths(Span<double> d, std::size_t n, const char* name) {
    Error e;
    if (!(d.size == 1 || d.size == n)) {
      e.key = name;
      e.reason = std::string(name) + " must be a number or have shape (" + std::to_string(n) + ",), got (" +
                 std::to_string(d.size) + ",)";
      return e;
    }
    // one number stands for n of them, as np.full(n, d) (none when n is 0)
    auto at = [&](std::size_t i) { return d.size == 1 ? d[0] : d[i]; };
    std::vector<double> bad;
    for (std::size_t i = 0; i < n && bad.size() < 3; ++i)
      if (at(i) <= 0 || std::isinf(at(i))) bad.push_back(at(i));
    if (!bad.empty()) {
      e.key = name;
      e.reason = std::string(name) + " must be positive and finite (metres), got " + detail::repr_list(bad);
      return e;
    }
    // rig._given: no NaN either (a box without a depth is a class without a height, never a NaN)
    for (std::size_t i = 0; i < n; ++i)
      if (std::isnan(at(i))) {
        e.key = name;
        e.reason = std::string(name) + " must be positive and finite (metres), got NaN at [" + std::to_string(i) + "]";
        return e;
      }
    return e;
  }
  Error check_extrinsics() const {
    if (has_extrinsics) return Error();
    return Error{"", "wide_from_narrow",
                 "this calibration has no wide_from_narrow extrinsics (no board view both cameras saw): mapping "
                 "at a depth needs them"};
  }

};

// ================================================================ reading calib.yaml
namespace detail {

struct Loader {
  std::string file;
  Error err;

  bool fail(const std::string& key, const std::string& reason) {
    err.file = file;
    err.key = key;
    err.reason = reason;
    return false;
  }

  // calibfile._check_plain: finite floats, integers within 2**63, mappings and lists nested at
  // most kMaxNesting deep; walked in the file's order with a stack of at most kMaxNesting open
  // containers (no recursion), the first offender reported under its key
  bool check_plain(const Json& root) {
    struct Open {
      const Json* v;
      std::size_t next;
      std::string key;
    };
    std::vector<Open> stack;
    auto bad_leaf = [](const Json& v) {
      return (v.type == Json::Float && !std::isfinite(v.num)) || (v.type == Json::Int && v.int_huge);
    };
    auto visit = [&](const Json& v, std::string key, std::size_t depth) {
      bool container = v.type == Json::Dict || v.type == Json::List;
      if (container && depth >= static_cast<std::size_t>(kMaxNesting))
        return fail(key, (key.empty() ? std::string("the file") : key) + " is nested deeper than " +
                             std::to_string(kMaxNesting) + " levels");
      if (container) stack.push_back({&v, 0, std::move(key)});
      else if (v.type == Json::Float) return fail(key, key + " contains NaN or infinity");
      else return fail(key, key + " is out of range");
      return true;
    };
    if (!visit(root, "", 0)) return false;
    while (!stack.empty()) {
      Open& top = stack.back();
      const Json& v = *top.v;
      std::size_t n = v.type == Json::Dict ? v.fields.size() : v.items.size();
      if (top.next == n) {
        stack.pop_back();
        continue;
      }
      std::size_t i = top.next++;
      const Json& child = v.type == Json::Dict ? v.fields[i].second : v.items[i];
      bool container = child.type == Json::Dict || child.type == Json::List;
      if (!container && !bad_leaf(child)) continue;  // the common case: no key built
      std::string key = v.type == Json::Dict ? (top.key.empty() ? v.fields[i].first : top.key + "." + v.fields[i].first)
                                             : top.key + "[" + std::to_string(i) + "]";
      if (!visit(child, std::move(key), stack.size())) return false;
    }
    return true;
  }

  // calibfile._matrix: numbers of the given shape, finite
  bool matrix(const Json& v, const std::vector<std::size_t>& shape, const std::string& key, std::vector<double>& out) {
    std::vector<std::size_t> got;
    std::string why;
    if (!detail::numpy_array(v, got, out, why)) return fail(key, key + " must be numbers of shape " + detail::repr_shape(shape));
    if (got != shape)
      return fail(key, key + " must have shape " + detail::repr_shape(shape) + ", got " + detail::repr_shape(got));
    if (!detail::all_finite(out)) return fail(key, key + " contains NaN or infinity");
    return true;
  }

  static bool positive_int(const Json* v) { return v && v->type == Json::Int && !v->int_huge && v->num > 0; }

  // calibfile._camera and CameraModel.from_dict / __post_init__
  // calibfile.image_size_problem: an image size beyond the reader's limits, or "" (the types
  // are the camera's check); Python's isinstance(v, int) holds for booleans too
  static std::string image_size_problem(const Json* width, const Json* height) {
    auto as_int = [](const Json* v, double& x, std::string& text) {
      if (!v || !(v->type == Json::Int || v->type == Json::Bool)) return false;
      x = v->type == Json::Bool ? (v->b ? 1.0 : 0.0) : v->num;
      text = v->type == Json::Bool ? (v->b ? "True" : "False") : v->text;
      return true;
    };
    double w = 0, h = 0;
    std::string tw, th;
    if (!as_int(width, w, tw) || !as_int(height, h, th) || !(w > 0 && h > 0)) return "";
    // exact: an integer beyond 2**53 still compares right with 65536 as a float64, and within
    // 65536 a side the product is exact
    if (std::max(w, h) > static_cast<double>(kMaxImageSidePx))
      return "image_size " + tw + "x" + th + " is larger than " + std::to_string(kMaxImageSidePx) + " px a side";
    if (w * h > static_cast<double>(kMaxImagePixels))
      return "image_size " + tw + "x" + th + " has more than " + std::to_string(kMaxImagePixels) + " pixels";
    return "";
  }

  bool camera(const Json* data, const std::string& name, Camera& cam) {
    const std::string where = "cameras." + name;
    if (!data || data->type != Json::Dict) return fail(where, where + " must be a mapping");
    static const char* const keys[] = {"model", "image_size", "camera_matrix", "distortion", "rms_px"};
    // calibfile.CAMERA_EXTRA_KEYS: the headline numbers calibrate writes there (values unchecked)
    static const char* const extra[] = {"heldout_rms_px", "projection_uncertainty_rms_px", "views_used",
                                        "outlier_share"};
    std::vector<std::string> missing, unknown;
    for (const char* k : keys)
      if (!data->get(k)) missing.push_back(k);
    if (!missing.empty()) return fail(where, where + " is missing " + list_repr(missing));
    for (const auto& f : data->fields) {
      bool known = false;
      for (const char* k : keys) known = known || f.first == k;
      for (const char* k : extra) known = known || f.first == k;
      if (!known) unknown.push_back(f.first);
    }
    std::sort(unknown.begin(), unknown.end());  // UTF-8 bytes sort as Python's code points
    if (!unknown.empty()) return fail(where, where + " has unknown key(s) " + list_repr(unknown));
    auto bad = [&](const std::string& key, const std::string& why) { return fail(where + "." + key, where + ": " + why); };
    const Json* size = data->get("image_size");
    if (size->type == Json::Dict) {
      std::string problem = image_size_problem(size->get("width"), size->get("height"));
      if (!problem.empty()) return fail(where + ".image_size", where + "." + problem);
    }
    if (size->type != Json::Dict || size->fields.size() != 2 || !size->get("width") || !size->get("height"))
      return bad("image_size", "image_size must be {width: W, height: H}");
    std::vector<std::size_t> kshape, dshape;
    std::vector<double> K, D;
    std::string why;
    if (!detail::numpy_array(*data->get("camera_matrix"), kshape, K, why) ||
        !detail::numpy_array(*data->get("distortion"), dshape, D, why))
      return bad("camera_matrix", "camera_matrix/distortion are not numeric: " + why);
    const Json* model = data->get("model");
    const LensModel* lens = nullptr;
    for (const LensModel& m : lens_models())
      if (model->type == Json::String && model->text == m.name) lens = &m;
    if (!lens) {
      std::string names = "(";
      for (std::size_t i = 0; i < lens_models().size(); ++i)
        names += (i ? ", " : "") + detail::repr_str(lens_models()[i].name);
      return bad("model", "unknown lens model " + detail::repr(*model) + " (expected one of " + names +
                              (lens_models().size() == 1 ? ",)" : ")") + ")");
    }
    for (const char* k : {"width", "height"}) {
      const Json* v = size->get(k);
      if (!positive_int(v)) return bad("image_size", std::string(k) + " must be a positive integer, got " + detail::repr(*v));
    }
    if (kshape != std::vector<std::size_t>{3, 3} || !detail::all_finite(K))
      return bad("camera_matrix", "camera_matrix must be a finite 3x3 matrix, got " + tolist(K, kshape));
    if (K[3] != 0 || K[6] != 0 || K[7] != 0 || K[8] != 1)
      return bad("camera_matrix", "camera_matrix must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]]");
    if (!(K[0] > 0 && K[4] > 0))
      return bad("camera_matrix", "focal lengths must be positive, got " + detail::repr_float(K[0]) + ", " +
                                      detail::repr_float(K[4]));
    if (D.size() != static_cast<std::size_t>(lens->n_coeffs))
      return bad("distortion", std::string(lens->name) + " needs " + std::to_string(lens->n_coeffs) +
                                   " distortion coefficients, got " + std::to_string(D.size()));
    if (!detail::all_finite(D)) return bad("distortion", "distortion coefficients must be finite, got " + detail::repr_list(D));
    const Json* rms = data->get("rms_px");
    if (rms->type != Json::Null && (!rms->is_number() || !std::isfinite(rms->num) || rms->num < 0))
      return fail(where + ".rms_px", where + ".rms_px must be a non-negative number");
    cam.width = static_cast<int>(size->get("width")->num);
    cam.height = static_cast<int>(size->get("height")->num);
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) cam.K[i][j] = K[static_cast<std::size_t>(i * 3 + j)];
    cam.set_lens(lens, D.data(), D.size());
    return true;
  }

  static std::string tolist(const std::vector<double>& v, const std::vector<std::size_t>& shape) {
    // ndarray.tolist() of a float64 array, as Python prints it
    if (shape.empty()) return v.empty() ? "nan" : detail::repr_float(v[0]);
    std::size_t pos = 0;
    return tolist_rec(v, shape, 0, pos);
  }
  static std::string tolist_rec(const std::vector<double>& v, const std::vector<std::size_t>& shape, std::size_t d,
                                std::size_t& pos) {
    std::string s = "[";
    for (std::size_t i = 0; i < shape[d]; ++i) {
      if (i) s += ", ";
      if (d + 1 == shape.size()) s += detail::repr_float(v[pos++]);
      else s += tolist_rec(v, shape, d + 1, pos);
    }
    return s + "]";
  }

  bool from_data(const Json& data, Rig& rig) {
    if (!check_plain(data)) return false;
    static const char* required[] = {"schema", "rig", "created_utc", "generator", "cameras", "H_wide_from_narrow", "R0", "fusion"};
    static const char* optional[] = {"wide_from_narrow", "depth_range_m", "quality"};
    const Json* schema = data.get("schema");
    if (!schema || schema->type != Json::String || schema->text != kSchema)
      return fail("schema", "unsupported schema " + (schema ? detail::repr(*schema) : std::string("None")) +
                                " (this version reads " + detail::repr_str(kSchema) + ")");
    std::vector<std::string> missing, unknown;
    for (const char* k : required)
      if (!data.get(k)) missing.push_back(k);
    if (!missing.empty()) return fail(missing[0], "missing key(s) " + list_repr(missing));
    for (const auto& f : data.fields) {
      bool known = false;
      for (const char* k : required) known = known || f.first == k;
      for (const char* k : optional) known = known || f.first == k;
      if (!known) unknown.push_back(f.first);
    }
    std::sort(unknown.begin(), unknown.end());
    if (!unknown.empty()) return fail(unknown[0], "unknown key(s) " + list_repr(unknown));
    for (const char* k : {"rig", "created_utc", "generator"}) {
      const Json* v = data.get(k);
      if (v->type != Json::String || v->text.empty()) return fail(k, std::string(k) + " must be a non-empty string");
    }
    rig.rig_name = data.get("rig")->text;
    rig.created_utc = data.get("created_utc")->text;
    rig.generator = data.get("generator")->text;
    const Json* cams = data.get("cameras");
    if (cams->type != Json::Dict || cams->fields.size() != 2 || !cams->get("narrow") || !cams->get("wide"))
      return fail("cameras", "cameras must have exactly the keys narrow and wide");
    if (!camera(cams->get("narrow"), "narrow", rig.narrow)) return false;
    if (!camera(cams->get("wide"), "wide", rig.wide)) return false;
    std::vector<double> H;
    if (!matrix(*data.get("H_wide_from_narrow"), {3, 3}, "H_wide_from_narrow", H)) return false;
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) rig.H_wide_from_narrow[i][j] = H[static_cast<std::size_t>(i * 3 + j)];
    auto sv = detail::singular_values3(rig.H_wide_from_narrow);
    if (!(sv[0] > 0) || sv[2] <= 1e-12 * sv[0]) return fail("H_wide_from_narrow", "H_wide_from_narrow is singular");
    if (!region(data.get("R0"), rig)) return false;
    const Json* fusion = data.get("fusion");
    if (fusion->type != Json::Dict || fusion->fields.size() != 1 || !fusion->get("zeta"))
      return fail("fusion", "fusion must be {zeta: value}");
    const Json* z = fusion->get("zeta");
    if (!z->is_number() || !(z->num > 0.0 && z->num <= 1.0))
      return fail("fusion.zeta", "fusion.zeta must be a number in (0, 1], got " + detail::repr(*z));
    rig.zeta = z->num;
    if (const Json* ext = data.get("wide_from_narrow")) {
      if (ext->type != Json::Dict || !ext->get("R") || !ext->get("t_m"))
        return fail("wide_from_narrow", "wide_from_narrow must have R and t_m");
      std::vector<double> R, t;
      if (!matrix(*ext->get("R"), {3, 3}, "wide_from_narrow.R", R)) return false;
      if (!matrix(*ext->get("t_m"), {3}, "wide_from_narrow.t_m", t)) return false;
      double worst = 0.0;
      for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) {
          double s = 0.0;
          for (int k = 0; k < 3; ++k) s += R[static_cast<std::size_t>(i * 3 + k)] * R[static_cast<std::size_t>(j * 3 + k)];
          worst = std::max(worst, std::fabs(s - (i == j ? 1.0 : 0.0)));
        }
      double det = R[0] * (R[4] * R[8] - R[5] * R[7]) - R[1] * (R[3] * R[8] - R[5] * R[6]) + R[2] * (R[3] * R[7] - R[4] * R[6]);
      if (worst > 1e-6 || det < 0) return fail("wide_from_narrow.R", "wide_from_narrow.R is not a rotation");
      rig.has_extrinsics = true;
      for (int i = 0; i < 3; ++i) {
        for (int j = 0; j < 3; ++j) rig.R_wide_from_narrow[i][j] = R[static_cast<std::size_t>(i * 3 + j)];
        rig.t_wide_from_narrow_m[i] = t[static_cast<std::size_t>(i)];
      }
    }
    if (const Json* dr = data.get("depth_range_m")) {
      bool ok = dr->type == Json::List && dr->items.size() == 2 && dr->items[0].is_number() && dr->items[1].is_number() &&
                std::isfinite(dr->items[0].num) && std::isfinite(dr->items[1].num) && 0 < dr->items[0].num &&
                dr->items[0].num < dr->items[1].num;
      if (!ok)
        return fail("depth_range_m", "depth_range_m must be [min, max] metres with 0 < min < max, got " + detail::repr(*dr));
      rig.file_has_depth_range = true;
      rig.depth_range_m[0] = dr->items[0].num;
      rig.depth_range_m[1] = dr->items[1].num;
    }
    if (const Json* q = data.get("quality")) {
      if (q->type != Json::Dict) return fail("quality", "quality must be a mapping");
      // the calibration's own verdict (files before it have none) and the checks it failed
      if (const Json* v = q->get("verdict")) {
        static const char* const verdicts[] = {"pass", "warn", "fail"};
        bool known = false;
        for (const char* k : verdicts) known = known || (v->type == Json::String && v->text == k);
        if (!known)
          return fail("quality.verdict", "quality.verdict must be one of ['pass', 'warn', 'fail'], got " + detail::repr(*v));
        rig.verdict = v->text;
      }
      if (const Json* f = q->get("failed_checks")) {
        bool ok = f->type == Json::List;
        for (std::size_t i = 0; ok && i < f->items.size(); ++i) ok = f->items[i].type == Json::String;
        if (!ok) return fail("quality.failed_checks", "quality.failed_checks must be a list of check names");
        for (const Json& c : f->items) rig.failed_checks.push_back(c.text);
      }
    }
    return true;
  }

  bool region(const Json* r0, Rig& rig) {
    if (r0->type != Json::Dict || !r0->get("polygon_px") || !r0->get("bbox_px"))
      return fail("R0", "R0: region must be a mapping with keys 'polygon_px' and 'bbox_px'");
    std::vector<std::size_t> ps, bs;
    std::vector<double> poly, bbox;
    std::string why;
    if (!detail::numpy_array(*r0->get("polygon_px"), ps, poly, why) || !detail::numpy_array(*r0->get("bbox_px"), bs, bbox, why))
      return fail("R0", "R0: region polygon_px/bbox_px are not numeric arrays: " + why);
    if (ps.size() != 2 || ps[1] != 2)
      return fail("R0.polygon_px", "R0: region polygon_px must have shape (K, 2), got " + detail::repr_shape(ps));
    std::vector<Point> pts(ps[0]);
    for (std::size_t i = 0; i < ps[0]; ++i) pts[i] = {poly[2 * i], poly[2 * i + 1]};
    if (ps[0] < 3) return fail("R0.polygon_px", "R0: region polygon_px needs at least 3 vertices, got " + std::to_string(ps[0]));
    if (!detail::all_finite(poly)) return fail("R0.polygon_px", "R0: region polygon_px has non-finite (NaN/inf) coordinates");
    if (pts.front().x == pts.back().x && pts.front().y == pts.back().y)
      return fail("R0.polygon_px", "R0: region polygon_px must not be closed (last vertex repeats the first)");
    if (bs != std::vector<std::size_t>{4})
      return fail("R0.bbox_px", "R0: region bbox_px must have shape (4,) as x0, y0, x1, y1, got " + detail::repr_shape(bs));
    Error e;
    rig.region = Region::make(pts, {bbox[0], bbox[1], bbox[2], bbox[3]}, e);
    if (e) return fail(e.key, "R0: " + e.reason);
    return true;
  }

  static std::string list_repr(const std::vector<std::string>& v) {
    std::string s = "[";
    for (std::size_t i = 0; i < v.size(); ++i) s += (i ? ", " : "") + detail::repr_str(v[i]);
    return s + "]";
  }
};

// calibfile.read_text: a regular file only, checked before it is opened (a FIFO would block the
// open, /dev/zero never end), of at most max_bytes, in the Python reader's words. The standard
// library cannot open without blocking nor check the file it opened, as Python's reader does
// (O_NONBLOCK, fstat): a file replaced by a FIFO between the check and the open is the one case
// left to the operating system.
inline Error read_text_file(const std::string& path, std::size_t max_bytes, std::string& text) {
  namespace fs = std::filesystem;
  Error e;
  e.file = path;
  auto os_error = [&](int code) {
    if (code == ENOENT) e.reason = "file not found";
    else if (code == ENOTDIR) e.reason = "cannot read file (NotADirectoryError: Not a directory)";
    else if (code == EACCES || code == EPERM) e.reason = "cannot read file (PermissionError: Permission denied)";
    else e.reason = "cannot read file (OSError: " + std::string(std::strerror(code)) + ")";
    return e;
  };
  std::error_code ec;
  fs::file_status st = fs::status(path, ec);
  if (ec || !fs::exists(st)) return os_error(ec ? ec.value() : ENOENT);
  if (fs::is_directory(st)) {  // the words reading a folder always gave
    e.reason = "cannot read file (IsADirectoryError: Is a directory)";
    return e;
  }
  if (!fs::is_regular_file(st)) {
    const char* kind = fs::is_fifo(st)              ? "a FIFO"
                       : fs::is_character_file(st) ? "a character device"
                       : fs::is_block_file(st)     ? "a block device"
                       : fs::is_socket(st)         ? "a socket"
                                                   : "not a file";
    e.reason = std::string("cannot read file (not a regular file: ") + kind + ")";
    return e;
  }
  std::uintmax_t size = fs::file_size(path, ec);
  if (ec) return os_error(ec.value());
  if (size > max_bytes) {
    e.reason = "is " + std::to_string(size) + " bytes, larger than this file can be (" + std::to_string(max_bytes) +
               " bytes at most)";
    return e;
  }
  errno = 0;
  std::FILE* f = std::fopen(path.c_str(), "rb");
  if (!f) return os_error(errno ? errno : EIO);
  text.clear();
  char buf[65536];
  std::size_t got;
  while ((got = std::fread(buf, 1, sizeof buf, f)) > 0) {
    text.append(buf, got);
    if (text.size() > max_bytes) {  // grown since it was checked
      std::fclose(f);
      e.reason = "is larger than " + std::to_string(max_bytes) + " bytes";
      return e;
    }
  }
  bool failed = std::ferror(f) != 0;
  std::fclose(f);
  if (failed) e.reason = "cannot read file (OSError: read error)";
  return e;
}

}  // namespace detail

inline Rig Rig::load(const std::string& path, Error& err, const LoadOptions& options) {
  err = Error();
  std::string bytes;
  if (Error e = detail::read_text_file(path, kMaxFileBytes, bytes)) {
    err = e;
    return Rig();
  }
  std::vector<char32_t> text;
  if (!detail::decode_utf8(bytes, text)) {
    err = Error{path, "", "cannot read file (UnicodeDecodeError)"};
    return Rig();
  }
  detail::Json data;
  std::string reason, key;
  if (!detail::parse_regular(text, data, reason, key)) {
    err = Error{path, key, reason};
    return Rig();
  }
  detail::Loader loader;
  loader.file = path;
  Rig rig;
  if (!loader.from_data(data, rig)) {
    err = loader.err;
    return Rig();
  }
  if (options.lookup_table) {
    const Rig* r = &rig;
    auto exact = [r](double px, double py, double& x, double& y) {
      Point q = r->map_point_exact({px, py});
      x = q.x;
      y = q.y;
    };
    rig.lut_ = MappingTable::build_within(exact, rig.narrow.width, rig.narrow.height, options.lut_max_error_px);
  }
  return rig;
}

}  // namespace dualcam

#endif  // DUALCAM_RUNTIME_HPP
