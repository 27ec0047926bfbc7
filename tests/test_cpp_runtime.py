"""The C++ runtime (dualcam_calib/runtime/cpp/dualcam_runtime.hpp) against the Python runtime.

A driver (tests/cpp/runtime_driver.cpp) is compiled once per session with the system C++
compiler, ``-std=c++17 -Wall -Wextra -Werror``, and once more under
``-fsanitize=address,undefined``; each test hands it raw float64 files (numpy's ``tofile``) and
compares what it writes with the Python runtime's numbers on calib.yaml files of every lens
pairing (tests/pairings.py: the sample's calibration and both renderers' rigs). The docs/cpp
examples are built and run the same way.

Tolerances: the exact chain within 1e-6 px (relative 1e-12 for off-image points that land a
million pixels away, where float64 rounding alone is larger); fusion and every reader verdict
identical.
"""

from __future__ import annotations

import copy
import functools
import os
import re
import resource
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import test_corpus
import yaml
from pairings import RANGE, SAMPLE, calibration, rigs, write_calibrations
from test_calibfile import _alias_bomb, _calibration, _leaves

from dualcam_calib.errors import DualcamError, InputError
from dualcam_calib.geometry.camera import MODEL_N_COEFFS, MODELS
from dualcam_calib.geometry.polygon import Region
from dualcam_calib.runtime import RigCalibration, cpp_include_dir
from dualcam_calib.runtime.calibfile import dump_text, parse_text, read_calibration
from dualcam_calib.runtime.fusion import boxes_inside_region, fuse
from dualcam_calib.runtime.mapping import map_narrow_to_wide

ROOT = Path(__file__).resolve().parents[1]
CORPUS = ROOT / "tests" / "corpus"
HEADER = Path(cpp_include_dir()) / "dualcam_runtime.hpp"
STRICT = ["-std=c++17", "-Wall", "-Wextra", "-Werror"]
SANITIZE = ["-O1", "-g", "-fsanitize=address,undefined", "-fno-sanitize-recover=all",
            "-fno-omit-frame-pointer"]
TOL_PX = 1e-6


def _compiler() -> str:
    for name in (os.environ.get("CXX", ""), "g++", "c++"):
        if name and shutil.which(name):
            return name
    pytest.fail("no C++ compiler (g++ or c++; .ci/run installs Debian's g++ package)")


def _compile(source: Path, out: Path, flags: list[str]) -> Path:
    cmd = [_compiler(), *STRICT, *flags, f"-I{cpp_include_dir()}", str(source), "-o", str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=1200)
    assert res.returncode == 0 and not res.stderr, f"{' '.join(cmd)}\n{res.stderr}"
    return out


#: this module's fixtures too slow for the fast tier (marked slow by conftest.py): the driver
#: built with -fsanitize=address,undefined, which then runs every operation again
SLOW_FIXTURES = frozenset({"driver_asan"})


@pytest.fixture(scope="session")
def build(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("cpp")


@pytest.fixture(scope="session")
def driver(build: Path) -> Path:
    return _compile(ROOT / "tests" / "cpp" / "runtime_driver.cpp", build / "driver", ["-O2"])


@pytest.fixture(scope="session")
def driver_asan(build: Path) -> Path:
    return _compile(ROOT / "tests" / "cpp" / "runtime_driver.cpp", build / "driver_asan", SANITIZE)


@pytest.fixture(scope="session")
def calibs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return write_calibrations(tmp_path_factory.mktemp("pairings"))


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("io")


class Driver:
    """One driver binary and its scratch folder: ``run`` returns (error or None, output array)."""

    def __init__(self, exe: Path, folder: Path) -> None:
        self.exe, self.folder = exe, folder

    def run(self, cmd: str, target: Path, data: np.ndarray | None = None, *args: Any, limits: bool = False
            ) -> tuple[tuple[str, str] | None, np.ndarray]:
        src, dst = self.folder / "in.f64", self.folder / "out.f64"
        dst.unlink(missing_ok=True)
        extra: list[str] = []
        if data is not None:
            np.ascontiguousarray(data, dtype=np.float64).tofile(src)
            extra = [str(src), str(dst)]
        res = subprocess.run([str(self.exe), cmd, str(target), *extra, *map(str, args)], capture_output=True,
                             text=True, timeout=600, preexec_fn=_bounded if limits else None)
        assert res.returncode == 0 and not res.stderr, (cmd, res.returncode, res.stderr)
        status = res.stdout.splitlines()[0]
        err = None if status == "ok" else tuple(status.split("\t")[1:3])
        return err, (np.fromfile(dst) if dst.exists() else np.empty(0))

    def load(self, target: Path, limits: bool = False) -> tuple[tuple[str, str] | None, dict[str, list[str]]]:
        """The driver's ``load``; ``limits``: in a child of at most 256 MB of address space
        and 10 s of CPU (a reader that grows with its input dies of it)."""
        res = subprocess.run([str(self.exe), "load", str(target)], capture_output=True, text=True,
                             timeout=600, preexec_fn=_bounded if limits else None)
        assert res.returncode == 0 and not res.stderr, (res.returncode, res.stderr)
        lines = res.stdout.splitlines()
        if lines[0] != "ok":
            return tuple(lines[0].split("\t")[1:3]), {}  # type: ignore[return-value]
        info = {ln.split()[0]: ln.split()[1:] for ln in lines[1:] if not ln.startswith("failed_checks")}
        info["failed_checks"] = next(ln for ln in lines if ln.startswith("failed_checks")).split("\t")[1:]
        return None, info


def _bounded() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (256 << 20, 256 << 20))
    resource.setrlimit(resource.RLIMIT_CPU, (10, 10))


@pytest.fixture(scope="module")
def cpp(driver: Path, work: Path) -> Driver:
    return Driver(driver, work)


def _exact(path: Path) -> RigCalibration:
    return RigCalibration.load(path, lookup_table=False)


def _python_error(path: Path, monkeypatch: pytest.MonkeyPatch) -> str | None:
    """The Python reader's verdict in the runtime's environment (no PyYAML: the strict reader)."""
    monkeypatch.setitem(sys.modules, "yaml", None)
    try:
        read_calibration(path)
    except DualcamError as exc:
        return str(exc)
    finally:
        monkeypatch.delitem(sys.modules, "yaml")
    return None


def _close(got: np.ndarray, want: np.ndarray) -> None:
    """Same NaN and infinities, finite values within TOL_PX (1e-12 relative beyond a million px)."""
    assert got.shape == want.shape, (got.shape, want.shape)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    ok = np.isfinite(want)
    np.testing.assert_array_equal(got[~ok], want[~ok])
    err = np.abs(got[ok] - want[ok])
    tol = np.maximum(TOL_PX, 1e-12 * np.abs(want[ok]))
    assert np.all(err <= tol), (err.max(), want[ok][np.argmax(err - tol)])


# ------------------------------------------------------------------ the header and its build
def test_header_is_package_data_beside_the_runtime() -> None:
    assert HEADER.is_file() and HEADER.parent == ROOT / "dualcam_calib" / "runtime" / "cpp"
    text = (ROOT / "pyproject.toml").read_text()
    assert re.search(r'dualcam_calib = \[[^\]]*"runtime/cpp/\*\.hpp"', text)
    includes = set(re.findall(r"#include <([^>]+)>", HEADER.read_text()))
    assert includes <= {"algorithm", "array", "cctype", "cerrno", "charconv", "cmath", "cstdint",
                        "cstdio", "cstring", "filesystem", "limits", "string", "system_error",
                        "unordered_map", "utility", "vector", "stdexcept"}, includes  # the standard library


def test_header_compiles_without_exceptions_and_refuses_fast_math(build: Path) -> None:
    src = build / "tu.cpp"
    src.write_text('#include "dualcam_runtime.hpp"\nint main() { dualcam::Error e; '
                   'dualcam::Rig r = dualcam::Rig::load("none.yaml", e); return e ? 0 : 1; }\n')
    exe = _compile(src, build / "tu", ["-O2", "-fno-exceptions", "-Wpedantic", "-Wshadow", "-Wconversion"])
    assert subprocess.run([str(exe)], timeout=60).returncode == 0
    res = subprocess.run([_compiler(), *STRICT, "-ffast-math", f"-I{cpp_include_dir()}", "-c", str(src), "-o",
                          str(build / "fast.o")], capture_output=True, text=True, timeout=600)
    assert res.returncode != 0 and "-ffast-math" in res.stderr


# ------------------------------------------------------------------ the reader
def test_every_pairing_loads_as_in_python(cpp: Driver, calibs: dict[str, Path]) -> None:
    for name, path in calibs.items():
        err, info = cpp.load(path)
        assert err is None, (name, err)
        py = RigCalibration.load(path)
        c = py.calibration
        assert float(info["zeta"][0]) == c.zeta
        assert [float(v) for v in info["depth_range"][:2]] == list(py.depth_range_m)
        assert info["depth_range"][2] == ("0" if c.depth_range_m is None else "1")
        assert info["extrinsics"] == ["1"]
        assert info["models"] == [c.narrow.model, c.wide.model]
        assert int(info["region"][0]) == c.region.polygon_px.shape[0]
        _, _, step, max_err = info["lut"]
        assert 0 < float(max_err) <= 0.0005 and float(step) > 0
        assert info["verdict"] == [c.quality.get("verdict", "-")]
        assert info["failed_checks"] == c.quality.get("failed_checks", [])
    assert {cpp.load(p)[1]["verdict"][0] for p in calibs.values()} == {"-", "warn", "fail"}
    models = {tuple(cpp.load(p)[1]["models"]) for p in calibs.values()}
    assert models >= {(n, w) for n in ("opencv-radtan", "opencv-rational")
                      for w in ("opencv-fisheye", "opencv-rational")}
    # every lens model of the Python side, each new one narrow and wide (its unprojection and
    # its projection)
    assert {n for n, _ in models} | {"opencv-fisheye", "fisheye-radtan-thinprism"} == set(MODELS)
    assert {w for _, w in models} | {"opencv-radtan", "opencv-thinprism"} == set(MODELS)


def _with_lens(text: str, camera: str, model: Any, distortion: Any) -> str:
    data = parse_text(text)
    data["cameras"][camera]["model"] = model
    data["cameras"][camera]["distortion"] = distortion
    return dump_text(data)


def test_lens_model_verdicts_as_in_python(cpp: Driver, calibs: dict[str, Path], work: Path,
                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """Every model on either camera with its own number of coefficients loads, with any other
    number it is refused, and a name Python does not know is refused listing MODELS in order."""
    text = calibs["sample"].read_text(encoding="utf-8")
    path = work / "lens.yaml"
    coeffs = {"narrow": [-0.1, 0.05, 3e-4, -2e-4, 0.0, 0.01, -0.005, 0.001, 2e-3, -1e-3, -1.5e-3, 5e-4,
                         0.004, -0.003],
              "wide": [0.02, -0.013, 0.004, -0.0011, 1e-4, -1e-4, 1e-4, -5e-5, -1e-4, 4e-5, 0.0, 0.0,
                       0.0, 0.0]}
    loaded = refused = 0
    for camera in ("narrow", "wide"):
        for model in [*MODELS, "opencv-Tilted", "fisheye-radtan", "opencv-thinprism ", 12]:
            for n in sorted({*MODEL_N_COEFFS.values(), 3, 13}):
                path.write_text(_with_lens(text, camera, model, coeffs[camera][:n]), encoding="utf-8")
                err, _ = cpp.load(path)
                want = _python_error(path, monkeypatch)
                good = MODEL_N_COEFFS.get(str(model)) == n
                assert (err is None) == (want is None) == good, (model, n, err, want)
                if want is not None:
                    refused += 1
                    assert err[1] == want and err[0] == f"cameras.{camera}." + (
                        "distortion" if model in MODELS else "model"), (model, n, err, want)
                else:
                    loaded += 1
        # null reads as NaN: not finite
        path.write_text(_with_lens(text, camera, "opencv-tilted", [*coeffs[camera][:13], None]),
                        encoding="utf-8")
        assert cpp.load(path)[0][1] == _python_error(path, monkeypatch)
    assert loaded == 2 * len(MODELS) and refused > 100
    assert "(expected one of ('opencv-radtan', 'opencv-rational', 'opencv-fisheye', 'opencv-thinprism', " \
           "'opencv-tilted', 'fisheye-radtan-thinprism'))" in want


@pytest.mark.parametrize(("key", "value"), [
    *[("verdict", v) for v in ("pass", "warn", "fail", "FAILED", "Pass", "", None, 1, True, ["fail"],
                               {"v": 1})],
    *[("failed_checks", v) for v in ([], ["extrinsics: baseline", "wide: outlier corners"], "baseline", [1],
                                     ["a", None], None, {}, [["a"]])],
])
def test_quality_verdict_as_in_python(cpp: Driver, calibs: dict[str, Path], work: Path, key: str, value: Any,
                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """calib.yaml's own verdict (quality.verdict, quality.failed_checks): read as Python reads
    it, refused where Python refuses it, in its words."""
    data = parse_text(calibs["sample"].read_text(encoding="utf-8"))
    data["quality"][key] = value
    path = work / "verdict.yaml"
    path.write_text(dump_text(data), encoding="utf-8")
    err, info = cpp.load(path)
    want = _python_error(path, monkeypatch)
    assert (err is None) == (want is None), (err, want)
    if want is not None:
        assert err == (f"quality.{key}", want)
    else:
        quality = read_calibration(path).quality
        assert info["verdict"] == [quality.get("verdict", "-")]
        assert info["failed_checks"] == quality.get("failed_checks", [])


@pytest.mark.parametrize("path", sorted(CORPUS.glob("calib_*.yaml")), ids=lambda p: p.stem)
def test_corpus_verdicts_as_in_python(cpp: Driver, path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    err, _ = cpp.load(path)
    want = _python_error(path, monkeypatch)
    assert (err is None) == (want is None), (err, want)
    if want is not None:
        assert err[1] == want, (err, want)
        assert err[0] and err[0] in want


_ADVERSARIAL: list[Any] = [
    None, True, False, 0, -1, 3, 1920, 10**20, 2**63, 2**63 + 1, 10**400, 0.0, -0.0, 1e-320, 1e308, 0.5, 1.0,
    1.0000001, 36.5, "abc", "1.5", " 2 ", "1_0", "nan", "inf", "", "opencv-fisheye", "opencv-rational",
    "dualcam-calib/1", "opencv-thinprism", "opencv-tilted", "fisheye-radtan-thinprism", [], [[]], [0.0] * 3,
    [1.0, 2.0], [0.0] * 4, [0.0] * 5, [1e-3] * 10, [1e-3] * 12, [1e-3] * 14,
    [0.0] * 13 + [1.5707963267948966], [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 0]],
    [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]], [[0.0, 0.0]] * 3, [[0.0, 0.0], [1.0, 1.0]], [[1, 2], [3]],
    [1, [2]],
    {}, {"width": 0, "height": 1080}, {"width": 1920.0, "height": 1080}, {"width": 70000, "height": 1080},
    {"zeta": 0.5, "x": 1}, [200.0, 20.0], [20, 200], [[1e9, 0, 960], [0, 1e9, 540], [0, 0, 1]],
    # the reader's limits and the calibration's own verdict (issue 27)
    {"width": 65536, "height": 65536}, {"width": 16384, "height": 16384}, {"width": True, "height": 70000},
    "pass", "fail", "FAILED", ["extrinsics: baseline"], [1, "x"], 10**30, -(10**19),
    functools.reduce(lambda v, _: [v], range(17), 0), functools.reduce(lambda v, _: [v], range(14), 0.5),
    functools.reduce(lambda v, _: {"k": v}, range(13), None),
]
_TEXTS = ["abc", "NaN", "nan", "inf", "-Infinity", "null", "true", "'x'", '"x"', "[", "]", "{", "}", ":",
          "- 1", "#", "", " ", "x: 1", "\t", "0x1F", "1_000", "\u00e9", "\\", "'", '"', "1e400", "-0", "01",
          "1.", ".5", "[1,]", '{"a" 1}', '"\\u00e9"', '"\\q"', '"a\tb"', "\ufeff1", "9" * 30]
_NUMBER = re.compile(r"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")


def _variants(text: str, seed: int, n: int) -> list[str]:
    """Seeded edits of a good file: values anywhere replaced or removed (written in the regular
    form), and text edits (lines deleted, duplicated, numbers replaced by odd words, cuts)."""
    rng = np.random.default_rng(seed)
    data = parse_text(text)
    out = []
    for k in range(n):
        if k % 2 == 0:
            d = copy.deepcopy(data)
            for _ in range(int(rng.integers(1, 3))):
                paths = [p for p in _leaves(d) if p]
                path = paths[int(rng.integers(len(paths)))]
                parent = d
                for key in path[:-1]:
                    parent = parent[key]
                if rng.random() < 0.25:
                    del parent[path[-1]]
                else:
                    parent[path[-1]] = copy.deepcopy(_ADVERSARIAL[int(rng.integers(len(_ADVERSARIAL)))])
            out.append(dump_text(d))
        else:
            t = text
            for _ in range(int(rng.integers(1, 3))):
                kind = rng.choice(["delete", "duplicate", "replace", "replace", "truncate", "indent"])
                lines = t.splitlines(keepends=True)
                i = int(rng.integers(len(lines))) if lines else 0
                if kind in ("delete", "duplicate") and lines:
                    lines[i:i + 1] = [] if kind == "delete" else [lines[i], lines[i]]
                    t = "".join(lines)
                elif kind == "indent" and lines:
                    lines[i] = "  " + lines[i]
                    t = "".join(lines)
                elif kind == "replace":
                    numbers = list(_NUMBER.finditer(t))
                    if numbers:
                        m = numbers[int(rng.integers(len(numbers)))]
                        t = t[:m.start()] + _TEXTS[int(rng.integers(len(_TEXTS)))] + t[m.end():]
                else:
                    t = t[:int(rng.integers(len(t) + 1))]
            out.append(t)
    return out


@pytest.mark.parametrize("source", ["sample", "project-radtan-rational",
                                    "project-tilted-fisheye-radtan-thinprism"])
def test_edited_files_get_the_python_verdict(cpp: Driver, calibs: dict[str, Path], work: Path, source: str,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """Hundreds of seeded edits of a good file: the C++ reader accepts exactly what the Python
    one accepts, and refuses the rest naming the same key with the same words."""
    text = calibs[source].read_text(encoding="utf-8")
    path = work / "edited.yaml"
    refused = 0
    for k, variant in enumerate(_variants(text, seed=29 + len(source), n=300)):
        path.write_text(variant, encoding="utf-8")
        err, _ = cpp.load(path)
        want = _python_error(path, monkeypatch)
        assert (err is None) == (want is None), (k, err, want)
        if want is not None:
            refused += 1
            assert err[1] == want, (k, err[1], want)
    assert 100 < refused < 300, refused


_ODD = {
    "empty": b"", "comment": b"\n# a comment\n", "binary": b"\xff\xfe not UTF-8",
    "bom": b"\xef\xbb\xbfschema: 1\n",
    "crlf": b"schema: \"dualcam-calib/1\"\r\nrig: \"x\"\r\n", "unicode-key": "\u00e9t\u00e9: 1\n".encode(),
    "deep": b"a:\n  b:\n    c: " + b"[" * 70 + b"]" * 70 + b"\n",
    # the nesting scan's strings (calibfile.nesting_problem): brackets inside a string do not
    # count, after a quote that closes no string they do, escaped quotes close none
    "deep-17": b"a: " + b"[" * 17 + b"]" * 17 + b"\n", "deep-16": b"a: " + b"[" * 16 + b"]" * 16 + b"\n",
    "deep-mixed": b"a: " + b"[{\"k\": " * 9 + b"1" + b"}]" * 9 + b"\n",
    "brackets-in-string": b"a: \"" + b"[" * 40 + b"\"\n",
    "escaped-quotes": b"a: \"" + b"\\\"" * 5 + b"[" * 40 + b"\"\n",
    "unterminated": b"a: \"" + b"[" * 40 + b"\n",
    "escaped-end": b"a: \"\\\"" + b"[" * 40 + b"\n",
    "after-string": b"a: \"x\\\\\"" + b"[" * 20 + b"\n",
    "quote-after-failure": b"a: \"x\\\" [[\"" + b"[" * 16 + b"\n",
    "deep-indent": b"".join(b" " * k + b"a%d:\n" % k for k in range(40)) + b" " * 40 + b"z: 1\n",
    "alias": b"a: &x [1, 2]\nb: *x\n",
    "long-integer": b"schema: \"dualcam-calib/1\"\nrig: " + b"9" * 5000 + b"\n",
    "many-keys": b"".join(b"k%d: 1\n" % k for k in range(100_000)) + b"k7: 2\n",
    "many-json-keys": b"a: {" + b", ".join(b'"k%d": 1' % k for k in range(100_000)) + b"}\n",
}


@pytest.mark.parametrize("name", sorted(_ODD))
def test_odd_files_get_the_python_verdict(cpp: Driver, work: Path, name: str,
                                          monkeypatch: pytest.MonkeyPatch) -> None:
    path = work / "odd.yaml"
    path.write_bytes(_ODD[name])
    err, _ = cpp.load(path, limits=True)
    want = _python_error(path, monkeypatch)
    assert err is not None and want is not None
    assert err[1] == want, (err, want)


def test_missing_and_unreadable_files(cpp: Driver, work: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    for path in (work / "nope" / "calib.yaml", work):
        err, _ = cpp.load(path)
        assert err is not None and err[1] == _python_error(path, monkeypatch)


def _hostile_files(folder: Path) -> dict[str, Path]:
    """The files that used to exhaust the Python reader (tests/test_calibfile.py's hostile files,
    issue 27) and the calib.yaml cases of the bad-input corpus (tests/test_corpus.py), by name."""
    text = _calibration().dumps()
    data = parse_text(text)
    deep = 100_000
    size = '{"width": 1920, "height": 1080}'
    big = copy.deepcopy(data)
    cam = big["cameras"]["narrow"]
    cam["image_size"] = {"width": 16384, "height": 16384}
    cam["camera_matrix"] = (np.array(cam["camera_matrix"]) * [[8.0], [8.0], [1.0]]).tolist()
    folding = copy.deepcopy(data)
    folding["cameras"]["narrow"]["distortion"] = [-5.0, 0.0, 0.0, 0.0, 0.0]
    texts = {
        "huge_width": text.replace(size, '{"width": 100000000, "height": 1080}', 1),
        "too_many_pixels": text.replace(size, '{"width": 65536, "height": 65536}', 1),
        "largest_image": text.replace(size, '{"width": 16384, "height": 16384}', 1),
        "alias_bomb": _alias_bomb(9),
        "long_integer": text.replace("H_wide_from_narrow: [[", f"H_wide_from_narrow: [[{'7' * 5000}, ", 1),
        "deep_list": text.replace("quality:\n", "quality:\n  deep: " + "[" * deep + "]" * deep + "\n", 1),
        "deep_indent": text + "".join(f"{' ' * k}a{k}:\n" for k in range(1, 1500)) + " " * 1500 + "z: 1\n",
        "deep_yaml": yaml.safe_dump(data, sort_keys=False) + "deep: " + "[" * deep + "]" * deep + "\n",
        "big_file": text + "#" * (3 * 2**20) + "\n",
        "at_the_size_limit": text + "#" * (2**21 - len(text.encode()) - 1) + "\n",
        "over_the_size_limit": text + "#" * (2**21 - len(text.encode())) + "\n",
        "huge_image": dump_text(big), "folding_lens": dump_text(folding),
    }
    folder.mkdir()
    out = {}
    for name, t in texts.items():
        out[name] = folder / f"{name}.yaml"
        out[name].write_text(t, encoding="utf-8")
    out["dev_zero"], out["folder"], out["fifo"] = Path("/dev/zero"), folder, folder / "fifo.yaml"
    os.mkfifo(out["fifo"])
    for case in ("calib_missing_key", "calib_wrong_schema", "calib_nan", "calib_singular_h",
                 "calib_rig_escapes", "model_named_as_markup", "camera_block_extra_key", "calib_huge_image",
                 "calib_alias_bomb", "calib_long_integer", "calib_deep_list", "calib_is_a_fifo",
                 "calib_is_dev_zero"):
        root = folder / case
        root.mkdir()
        out[f"corpus:{case}"] = getattr(test_corpus, case)(root).names
    return out


def test_hostile_files_get_the_python_verdict(cpp: Driver, work: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """Each hostile file is refused with the Python reader's words, or loaded as Python loads it,
    by a driver limited to 256 MB and 10 s of CPU, in under 1 s of CPU each (a FIFO is refused,
    never opened, so nothing blocks)."""
    files = _hostile_files(work / "hostile")
    loaded = set()
    for name, path in files.items():
        before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_utime
        err, info = cpp.load(path, limits=True)
        cpu_s = resource.getrusage(resource.RUSAGE_CHILDREN).ru_utime - before
        want = _python_error(path, monkeypatch)
        print(f"{name}: {cpu_s * 1000:.1f} ms CPU: {(want or 'loaded')[:120]}")
        assert (err is None) == (want is None), (name, err, want)
        if want is not None:
            assert err[1] == want, (name, err[1], want)
        else:  # the table as Python's, or the exact chain where Python keeps it (a folding lens)
            loaded.add(name)
            lut = RigCalibration.load(path).lut
            assert (float(info["lut"][3]) <= 0.0005) == (lut is not None), (name, info["lut"])
            if lut is not None:  # the same step, but for the measured errors' last digits
                assert float(info["lut"][2]) == pytest.approx(lut.step_px, rel=1e-6), name
        assert cpu_s < 1.0, (name, cpu_s)
    # within the limits (the rig name is validate's to refuse, not the reader's)
    assert loaded == {"largest_image", "at_the_size_limit", "huge_image", "folding_lens",
                      "corpus:calib_rig_escapes"}, loaded


# ------------------------------------------------------------------ mapping
def _points(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.concatenate([
        rng.uniform([-0.5, -0.5], [1919.5, 1079.5], (20000, 2)),  # in the image
        rng.uniform([-400, -400], [2320, 1480], (5000, 2)),  # around it
        rng.uniform(-1e5, 1e5, (500, 2)),  # far off it
        [[-0.5, -0.5], [1919.5, -0.5], [1919.5, 1079.5], [-0.5, 1079.5]],
        [[np.nan, 3.0], [3.0, np.nan], [np.inf, 0.0], [0.0, -np.inf], [1e300, 1e300], [-1e308, 5e-324]],
    ])


def test_map_points_match_the_exact_chain(cpp: Driver, calibs: dict[str, Path]) -> None:
    for k, (name, path) in enumerate(calibs.items()):
        pts = _points(k)
        c = read_calibration(path)
        want = map_narrow_to_wide(c.narrow, c.wide, c.H_wide_from_narrow, pts)
        err, got = cpp.run("map_points", path, pts, "exact")
        assert err is None
        _close(got.reshape(-1, 2), want)
        # through the table (every point of the image, corners included), within its bound
        err, lut = cpp.run("map_points", path, pts[:20004], "lut")
        bound = float(cpp.load(path)[1]["lut"][3])
        e = np.hypot(*(lut.reshape(-1, 2) - want[:20004]).T)
        # the bound is the peak measured at the cells' mid-points; the error's variation over a
        # cell moves the true peak by a few parts in 1e5
        assert e.max() <= 1.001 * bound <= 0.0005, (name, e.max(), bound)


def _directions(seed: int) -> np.ndarray:
    """Camera-frame points (N, 3): directions all round (behind the camera and at 90 deg too),
    the axis both ways, the centre, far and non-finite ones."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(8000, 3))
    d[:500, 2] = 0.0  # at 90 deg
    d[500:1000] *= rng.uniform(1e-6, 1e6, (500, 1))
    return np.concatenate([d, [[0, 0, 1.0], [0, 0, -1.0], [0, 0, 0], [0, 0, 2.0], [1e-300, 0, -1.0],
                               [np.nan, 0, 1.0], [0, np.inf, 1.0], [1.0, 2.0, np.inf]]])


@pytest.mark.parametrize("op", ["undistort", "distort", "project"])
def test_every_lens_model_matches_camera_py(cpp: Driver, calibs: dict[str, Path], op: str) -> None:
    """Each camera of every pairing alone (every lens model, on either side): pixels undistorted
    (in, around and far off the image, non-finite), ideal pixels distorted, and directions all
    round projected, within 1e-6 px of CameraModel's, with its NaN rows (a fisheye's rays at and
    beyond 90 deg, a perspective camera's points behind it).

    Off the image, beyond the fold of a perspective lens's polynomial, a pixel has no undistorted
    point: both Newtons stop where no step decreases the residual, at points that distort
    kilometres of pixels away from the input. Where the input differs by an ulp (a tilted
    sensor's T^-1 against LAPACK's inverse) they stop at different such points, so there only
    the NaN pattern is compared; in the image every pixel has its solution."""
    seen: set[str] = set()
    for k, path in enumerate(calibs.values()):
        c = read_calibration(path)
        for which in ("narrow", "wide"):
            cam = getattr(c, which)
            data = _directions(k) if op == "project" else _points(k)
            with np.errstate(all="ignore"):
                want = {"undistort": cam.undistort_points, "distort": cam.distort_points,
                        "project": cam.project}[op](data)
            err, got = cpp.run("camera", path, data, which, op)
            assert err is None
            got = got.reshape(-1, 2)
            if op == "undistort":
                with np.errstate(all="ignore"):
                    solved = ~(np.abs(cam.distort_points(want) - data).max(axis=1) > 1e-6)
                assert solved[:20004].all()  # the image, its corners included
                np.testing.assert_array_equal(np.isnan(got[~solved]), np.isnan(want[~solved]))
                got, want = got[solved], want[solved]
            _close(got, want)
            assert np.isfinite(want).all(axis=1).mean() > 0.4, (path.stem, which)
            if op == "undistort" and cam.is_fisheye:
                assert np.isnan(want[:-6, 0]).any()  # beyond 90 deg
            if op == "project":
                behind = data[:, 2] <= 0
                assert np.isfinite(want[behind]).all(axis=1).any() == cam.is_fisheye
            seen.add(cam.model)
    assert seen == set(MODELS)


def _boxes(seed: int, n: int = 3000) -> np.ndarray:
    rng = np.random.default_rng(seed)
    p0 = rng.uniform([-300, -300], [2200, 1350], (n, 2))
    size = rng.exponential(60.0, (n, 2)) * (rng.random((n, 2)) > 0.05)  # some of zero width or height
    boxes = np.concatenate([p0, p0 + size], axis=1)
    boxes[:4] = [[-0.5, -0.5, 1919.5, 1079.5], [3.0, 3.0, 3.0, 3.0], [-5e4, -5e4, 5e4, 5e4],
                 [100, -0.5, 1800, 30]]
    return boxes


@pytest.mark.parametrize("samples", [8, 3])
def test_map_boxes_match_the_exact_chain(cpp: Driver, calibs: dict[str, Path], samples: int) -> None:
    for k, (name, path) in enumerate(calibs.items()):
        boxes = _boxes(k)
        want = _exact(path).map_boxes(boxes, samples)
        err, got = cpp.run("map_boxes", path, boxes, samples, "exact")
        assert err is None
        _close(got.reshape(-1, 4), want)
        err, lut = cpp.run("map_boxes", path, boxes, samples, "lut")
        lut = lut.reshape(-1, 4)
        np.testing.assert_array_equal(np.isnan(lut), np.isnan(want))
        bound = float(cpp.load(path)[1]["lut"][3])
        ok = ~np.isnan(want[:, 0])
        assert np.abs(lut[ok] - want[ok]).max() <= 1.001 * bound, name


@pytest.mark.parametrize(("boxes", "samples"), [
    ([[0, 0, 1, 1], [0, np.nan, 1, 1]], 8),
    ([[0, 0, 1, 1], [0, 0, np.inf, 1]], 8),
    ([[5, 0, 4, 1]], 8),
    ([[0, 3, 1, 2]], 8),
    ([[0, 0, 1, 1]], 0),
])
def test_bad_boxes_are_refused_in_python_words(cpp: Driver, boxes: list[list[float]], samples: int) -> None:
    with pytest.raises(InputError) as info:
        _exact(SAMPLE).map_boxes(np.array(boxes, dtype=np.float64), samples)
    for mode in ("exact", "lut"):
        err, _ = cpp.run("map_boxes", SAMPLE, np.array(boxes), samples, mode)
        assert err is not None and err[1] == str(info.value)


def _class_heights(classes: Any, heights: Any, boxes: np.ndarray, box_classes: Any) -> np.ndarray:
    """The driver's input of ``map_boxes_class_height``: each class's height, then the boxes
    with their classes."""
    table = np.column_stack([classes, heights]).ravel()
    return np.concatenate([[len(classes)], table, np.column_stack([boxes, box_classes]).ravel()])


def test_depth_and_object_height_match(cpp: Driver, calibs: dict[str, Path]) -> None:
    """Points and boxes at depths (inside the depth range and beyond it), boxes at the depths
    their objects' heights give (one per box, or per class with classes that have none), within
    1e-6 px of Python; a NaN depth or height refused in Python's words (issue 27)."""
    for k, path in enumerate(calibs.values()):
        cal = _exact(path)
        rng = np.random.default_rng(100 + k)
        pts = _points(k)[::5]
        d = 1.0 / rng.uniform(1 / 900.0, 1 / 2.0, pts.shape[0])  # inside the depth range and beyond it
        err, got = cpp.run("map_points_depth", path, np.concatenate([pts, d[:, None]], axis=1))
        assert err is None
        _close(got.reshape(-1, 2), cal.map_points(pts, depth_m=d))
        d[7::17] = np.nan
        with pytest.raises(InputError, match=r"got NaN at \[7\]") as info:
            cal.map_points(pts, depth_m=d)
        err, _ = cpp.run("map_points_depth", path, np.concatenate([pts, d[:, None]], axis=1))
        assert err == ("depth_m", str(info.value))

        boxes = _boxes(k, 2000)
        boxes = boxes[(boxes[:, 2] < 1e4) & (boxes[:, 0] > -1e4)]
        bd = 1.0 / rng.uniform(1 / 900.0, 1 / 2.0, boxes.shape[0])
        err, got = cpp.run("map_boxes_depth", path, np.concatenate([boxes, bd[:, None]], axis=1), 8)
        assert err is None
        _close(got.reshape(-1, 4), cal.map_boxes(boxes, depth_m=bd))
        bd[::7] = np.nan
        with pytest.raises(InputError, match=r"got NaN at \[0\]") as info:
            cal.map_boxes(boxes, depth_m=bd)
        err, _ = cpp.run("map_boxes_depth", path, np.concatenate([boxes, bd[:, None]], axis=1), 8)
        assert err == ("depth_m", str(info.value))

        h = rng.uniform(0.2, 1.5, boxes.shape[0])
        err, got = cpp.run("map_boxes_height", path, np.concatenate([boxes, h[:, None]], axis=1), 8)
        assert err is None
        got = got.reshape(-1, 5)
        z = cal.box_depths(boxes, h)
        assert np.isnan(z).sum() > 10  # cut by the frame, no span
        np.testing.assert_array_equal(np.isnan(got[:, 4]), np.isnan(z))
        np.testing.assert_allclose(got[~np.isnan(z), 4], z[~np.isnan(z)], rtol=1e-9, atol=0)
        assert (z[~np.isnan(z)] == RANGE[0]).any() and (z[~np.isnan(z)] == RANGE[1]).any()  # clamped
        _close(got[:, :4], cal.map_boxes(boxes, object_height_m=h))

        # per class, each box its own class, every 11th without a height: the homography
        classes = np.arange(boxes.shape[0])
        has = classes % 11 != 0
        per_class = dict(zip(classes[has].tolist(), h[has].tolist(), strict=True))
        table = _class_heights(classes[has], h[has], boxes, classes)
        err, got = cpp.run("map_boxes_class_height", path, table, 8)
        assert err is None
        got = got.reshape(-1, 5)
        z = cal.box_depths(boxes, per_class, classes)
        assert np.isnan(z[~has]).all() and np.isnan(z).sum() > boxes.shape[0] // 11
        np.testing.assert_array_equal(np.isnan(got[:, 4]), np.isnan(z))
        np.testing.assert_allclose(got[~np.isnan(z), 4], z[~np.isnan(z)], rtol=1e-9, atol=0)
        _close(got[:, :4], cal.map_boxes(boxes, object_height_m=per_class, classes=classes))

        h[::11] = np.nan  # one per box: a NaN is refused, never "no height"
        with pytest.raises(InputError, match=r"got NaN at \[0\]") as info:
            cal.map_boxes(boxes, object_height_m=h)
        err, _ = cpp.run("map_boxes_height", path, np.concatenate([boxes, h[:, None]], axis=1), 8)
        assert err == ("object_height_m", str(info.value))


def test_depth_errors_in_python_words(cpp: Driver, calibs: dict[str, Path], work: Path) -> None:
    cal = _exact(calibs["sample"])
    pts = np.array([[10.0, 20.0], [30.0, 40.0]])
    for depth in (-3.0, 0.0, np.inf, np.nan):
        with pytest.raises(InputError) as info:
            cal.map_points(pts, depth_m=[depth, 5.0])
        err, _ = cpp.run("map_points_depth", calibs["sample"],
                         np.array([[10.0, 20.0, depth], [30.0, 40.0, 5.0]]))
        assert err is not None and err[1] == str(info.value)
    boxes = np.array([[100.0, 100.0, 120.0, 160.0]] * 4)
    for heights in ([-1.0, 0.0, -2.0, -3.0], [0.3, np.nan, 0.4, np.nan], [0.3, np.inf, 0.4, 0.5]):
        with pytest.raises(InputError) as info:
            cal.map_boxes(boxes, object_height_m=np.array(heights))
        err, _ = cpp.run("map_boxes_height", calibs["sample"], np.column_stack([boxes, heights]), 8)
        assert err is not None and err[1] == str(info.value)
    # per class: each height checked under its class's name, each class once
    for per_class in ({0: 0.3, 1: -1.0}, {0: 0.3, 1: np.nan}, {0: 0.3, 1: np.inf}, {3: 1.0, "3": 2.0}):
        with pytest.raises(InputError) as info:
            cal.map_boxes(boxes, object_height_m=per_class, classes=[0, 1, 3, 3])
        data = _class_heights([int(c) for c in per_class], list(per_class.values()), boxes, [0, 1, 3, 3])
        err, _ = cpp.run("map_boxes_class_height", calibs["sample"], data, 8)
        assert err is not None and err[1] == str(info.value), (err, str(info.value))
    flat = work / "no_extrinsics.yaml"
    flat.write_text(calibration(rigs()["project-radtan-fisheye"], extrinsics=False).dumps(), encoding="utf-8")
    with pytest.raises(InputError) as info:
        _exact(flat).map_boxes(np.array([[10.0, 10.0, 20.0, 40.0]]), object_height_m=1.0)
    err, _ = cpp.run("map_boxes_height", flat, np.array([[10.0, 10.0, 20.0, 40.0, 1.0]]), 8)
    assert err is not None and err[1] == str(info.value)
    # no extrinsics is said before a bad depth, as in Python
    with pytest.raises(InputError) as info:
        _exact(flat).map_points(pts, depth_m=[-1.0, 5.0])
    err, _ = cpp.run("map_points_depth", flat, np.array([[10.0, 20.0, -1.0], [30.0, 40.0, 5.0]]))
    assert err is not None and err[1] == str(info.value)


# ------------------------------------------------------------------ fusion
NOTCH = Region.from_polygon([(0, 0), (100, 0), (100, 100), (60, 100), (50, 40), (40, 100), (0, 100)])
SQUARE = Region.from_polygon([(0, 0), (100, 0), (100, 100), (0, 100)])
#: an edge too steep for the areas' float filter (its tolerance is 0: the exact tests alone)
STEEP = Region.from_polygon([(0, 0), (100, 0), (100 + 1e-13, 100), (0, 100)])


def _region_file(region: Region, path: Path) -> Path:
    p = region.polygon_px
    np.concatenate([[p.shape[0]], p.ravel(), region.bbox_px]).tofile(path)
    return path


def _region_boxes(rng: np.random.Generator, region: Region, n: int) -> np.ndarray:
    """Boxes made to meet R0's boundary: corners on its vertices and on edge points, edges along
    its edges, zero-area boxes, coordinates from a pool of the polygon's own, and free ones."""
    p = region.polygon_px
    k = p.shape[0]
    x0, y0, x1, y1 = region.bbox_px
    mx, my = 0.15 * (x1 - x0), 0.15 * (y1 - y0)
    xs = np.unique(np.concatenate([p[:, 0], [x0, x1, 0.5 * (x0 + x1), -0.5, 1919.5]]))
    ys = np.unique(np.concatenate([p[:, 1], [y0, y1, 0.5 * (y0 + y1), -0.5, 1079.5]]))

    def coord(pool: np.ndarray, lo: float, hi: float) -> float:
        return float(rng.choice(pool)) if rng.random() < 0.5 else float(rng.uniform(lo, hi))

    out = []
    for _ in range(n):
        kind = rng.choice(["free", "free", "vertices", "at_vertex", "on_edge", "flat", "far"])
        if kind == "vertices":  # corners at two polygon vertices
            a, d = int(rng.integers(k)), int(rng.integers(1, 4))
            q = p[[a, (a + d) % k]]
        elif kind in ("at_vertex", "on_edge"):  # one corner on a vertex or an edge's point, any quadrant
            a = int(rng.integers(k))
            v = p[a] if kind == "at_vertex" else p[a] + rng.choice([0.5, 0.25, 0.125]) * (p[(a + 1) % k]
                                                                                          - p[a])
            size = rng.choice([0.0, 1e-9, 0.5, 3.0, 40.0], 2) * rng.choice([-1.0, 1.0], 2)
            q = np.array([v, v + size])
        else:
            lo_x, hi_x, lo_y, hi_y = ((-300, 2200, -300, 1400) if kind == "far"
                                      else (x0 - mx, x1 + mx, y0 - my, y1 + my))
            a, b = coord(xs, lo_x, hi_x), coord(xs, lo_x, hi_x)
            c, d = coord(ys, lo_y, hi_y), coord(ys, lo_y, hi_y)
            if kind == "flat":
                b = a if rng.random() < 0.5 else b
                d = c if b != a or rng.random() < 0.5 else d
            q = np.array([[a, c], [b, d]])
        out.append([*q.min(axis=0), *q.max(axis=0)])
    return np.array(out, dtype=np.float64).reshape(-1, 4)


def _frame(rng: np.random.Generator, region: Region, sizes: tuple[int, int] = (0, 12)
           ) -> tuple[np.ndarray, np.ndarray, float]:
    wb = _region_boxes(rng, region, int(rng.integers(*sizes)))
    nb = []
    for _ in range(int(rng.integers(*sizes))):
        how = rng.choice(["free", "from_wide", "from_wide", "half", "nan"])
        if how == "nan":  # unmappable
            nb.append([np.nan] * 4)
        elif how != "free" and wb.shape[0]:
            b = wb[int(rng.integers(wb.shape[0]))].copy()  # a narrow view of a wide box, clipped to the bbox
            b[:2] = np.maximum(b[:2], region.bbox_px[:2])
            b[2:] = np.minimum(b[2:], region.bbox_px[2:])
            if how == "half":  # half of it: IoU exactly 0.5 where the box lies in R0
                b[2] = 0.5 * (b[0] + b[2])
            else:
                b = b + rng.choice([0.0, 0.0, 0.3, -2.0, 5.0], 4)
            nb.append([min(b[0], b[2]), min(b[1], b[3]), max(b[0], b[2]), max(b[1], b[3])])
        else:
            nb.append(_region_boxes(rng, region, 1)[0])
    zeta = float(rng.choice([0.25, 0.5, 0.75, 1.0])) if rng.random() < 0.6 else float(rng.uniform(0.01, 1.0))
    return np.array(nb, dtype=np.float64).reshape(-1, 4), wb, zeta


@pytest.mark.parametrize("which", ["sample", "project-rational-rational",
                                   "project-tilted-fisheye-radtan-thinprism", "NOTCH", "SQUARE", "STEEP"])
def test_fusion_keeps_exactly_the_python_boxes(cpp: Driver, calibs: dict[str, Path], work: Path,
                                               which: str) -> None:
    """Thousands of seeded frame pairs of boxes on and about R0's boundary: the same boxes
    kept, in the same order, the same unmappable ones."""
    if which in calibs:
        target = calibs[which]
        region = read_calibration(target).region
    else:
        region = {"NOTCH": NOTCH, "SQUARE": SQUARE, "STEEP": STEEP}[which]
        target = _region_file(region, work / f"{which}.region")
    rng = np.random.default_rng(2900 + len(which))
    frames = [_frame(rng, region) for _ in range(2500)]
    buf = np.concatenate([np.concatenate([[nb.shape[0], wb.shape[0], z], nb.ravel(), wb.ravel()])
                          for nb, wb, z in frames])
    err, out = cpp.run("fuse_mapped", target, buf)
    assert err is None
    pos = kept = ties = 0
    for nb, wb, zeta in frames:
        k = int(out[pos])
        pairs = out[pos + 1:pos + 1 + 2 * k].reshape(-1, 2).astype(int)
        pos += 1 + 2 * k
        u = int(out[pos])
        unmappable = out[pos + 1:pos + 1 + u].astype(int)
        pos += 1 + u
        res = fuse(nb, wb, region, zeta)
        assert pairs[:, 0].tolist() == res.source.tolist() and pairs[:, 1].tolist() == res.index.tolist(), \
            (nb.tolist(), wb.tolist(), zeta)
        assert unmappable.tolist() == res.dropped_unmappable.tolist()
        kept += k
        ties += zeta == 0.5 and nb.shape[0] > res.index[res.source == 0].size
    assert pos == out.size and kept > 10000 and ties > 100
    boxes = np.concatenate([wb for _, wb, _ in frames])
    err, inside = cpp.run("inside", target, boxes)
    np.testing.assert_array_equal(inside.astype(bool), boxes_inside_region(boxes, region))
    assert 0.1 < inside.mean() < 0.6


def _fused_frames(cpp: Driver, target: Path, frames: list[tuple[np.ndarray, np.ndarray, float]],
                  limits: bool = False) -> list[tuple[list[int], list[int], list[int]]]:
    """The driver's fuse_mapped of each frame: (sources, indices, unmappable)."""
    buf = np.concatenate([np.concatenate([[nb.shape[0], wb.shape[0], z], nb.ravel(), wb.ravel()])
                          for nb, wb, z in frames])
    err, out = cpp.run("fuse_mapped", target, buf, limits=limits)
    assert err is None
    got, pos = [], 0
    for _ in frames:
        k = int(out[pos])
        pairs = out[pos + 1:pos + 1 + 2 * k].reshape(-1, 2).astype(int)
        pos += 1 + 2 * k
        u = int(out[pos])
        unmappable = out[pos + 1:pos + 1 + u].astype(int).tolist()
        got.append((pairs[:, 0].tolist(), pairs[:, 1].tolist(), unmappable))
        pos += 1 + u
    assert pos == out.size
    return got


def _region_target(which: str, calibs: dict[str, Path], work: Path) -> tuple[Path, Region]:
    if which in calibs:
        return calibs[which], read_calibration(calibs[which]).region
    region = {"NOTCH": NOTCH, "SQUARE": SQUARE, "STEEP": STEEP}[which]
    return _region_file(region, work / f"{which}.region"), region


@pytest.mark.parametrize("which", ["sample", "project-tilted-fisheye-radtan-thinprism", "NOTCH", "STEEP"])
def test_fusion_in_blocks_keeps_exactly_the_python_boxes(cpp: Driver, calibs: dict[str, Path], work: Path,
                                                         which: str) -> None:
    """Frames of hundreds of boxes a side, beyond the 65,536 pairs Python tests at once: Python
    fuses them in blocks (boxes.pair_rect_blocks), a narrow box inside R0 meeting G in the
    rectangle b & B; the C++ runtime keeps exactly the same boxes."""
    target, region = _region_target(which, calibs, work)
    rng = np.random.default_rng(2700 + len(which))
    frames = [_frame(rng, region, (250, 600)) for _ in range(30)]
    x0, y0, x1, y1 = region.bbox_px
    blocks = kept = dropped = 0
    for (nb, wb, zeta), (source, index, unmappable) in zip(frames, _fused_frames(cpp, target, frames),
                                                           strict=True):
        meets = (wb[:, 0] < x1) & (wb[:, 1] < y1) & (wb[:, 2] > x0) & (wb[:, 3] > y0)
        blocks += (~np.isnan(nb[:, 0])).sum() * meets.sum() > 65536
        res = fuse(nb, wb, region, zeta)
        assert source == res.source.tolist() and index == res.index.tolist(), zeta
        assert unmappable == res.dropped_unmappable.tolist()
        kept += len(index)
        dropped += nb.shape[0] - len(unmappable) - (res.source == 0).sum()
    assert blocks >= 15 and kept > 3000 and dropped > 1000, (blocks, kept, dropped)


def test_fusion_of_the_largest_frames_in_linear_memory(cpp: Driver, calibs: dict[str, Path]) -> None:
    """10,000 boxes a side (fusion.MAX_BOXES), all near R0: fused in a driver limited to 256 MB,
    as Python fuses them; one more box is refused in Python's words."""
    region = read_calibration(calibs["sample"]).region
    rng = np.random.default_rng(27)
    x0, y0, x1, y1 = region.bbox_px

    def boxes(n: int) -> np.ndarray:
        p0 = rng.uniform([x0 - 50, y0 - 50], [x1 + 50, y1 + 50], (n, 2))
        return np.concatenate([p0, p0 + rng.uniform(2.0, 80.0, (n, 2))], axis=1)

    nb, wb = boxes(10_000), boxes(10_000)
    ((source, index, _),) = _fused_frames(cpp, calibs["sample"], [(nb, wb, 0.5)], limits=True)
    res = fuse(nb, wb, region, 0.5)
    assert source == res.source.tolist() and index == res.index.tolist()
    assert 0 < (res.source == 0).sum() < 10_000 and 0 < (res.source == 1).sum() < 10_000
    for over in ((nb[:1].repeat(10_001, 0), wb[:1]), (nb[:1], wb[:1].repeat(10_001, 0))):
        with pytest.raises(InputError) as info:
            fuse(*over, region, 0.5)
        buf = np.concatenate([[over[0].shape[0], over[1].shape[0], 0.5], over[0].ravel(), over[1].ravel()])
        err, _ = cpp.run("fuse_mapped", calibs["sample"], buf)
        assert err is not None and err[1] == str(info.value)


def _detections(rng: np.random.Generator, cal: RigCalibration, n: int) -> tuple[np.ndarray, np.ndarray]:
    """A frame pair: narrow boxes anywhere (some cut by the frame), the wide detections of some
    (their mapped boxes jittered) and others elsewhere."""
    p0 = rng.uniform([-100, -100], [1900, 1060], (n, 2))
    narrow = np.concatenate([p0, p0 + rng.uniform(3, 150, (n, 2))], axis=1)
    narrow = np.clip(narrow, -0.5, [1919.5, 1079.5, 1919.5, 1079.5])  # some cut by the frame
    mapped = cal.map_boxes(narrow)
    mapped = mapped[~np.isnan(mapped[:, 0])][: max(n // 2, 1)]
    mapped = mapped + rng.normal(0, 1.5, mapped.shape)
    other = rng.uniform([0, 0], [1800, 1000], (n // 2, 2))
    wide = np.concatenate([mapped, np.concatenate([other, other + rng.uniform(5, 90, (n // 2, 2))], axis=1)])
    lo, hi = np.minimum(wide[:, :2], wide[:, 2:]), np.maximum(wide[:, :2], wide[:, 2:])
    return narrow, np.concatenate([lo, hi], axis=1)


def _detection_frames(rng: np.random.Generator, cal: RigCalibration, count: int
                      ) -> list[tuple[np.ndarray, ...]]:
    """``count`` frame pairs of 1 to 30 detections (_detections) with scores and classes 0..4:
    (narrow boxes, scores, classes, wide boxes, scores, classes)."""
    frames = []
    for _ in range(count):
        nb, wb = _detections(rng, cal, int(rng.integers(1, 31)))
        frames.append((nb, rng.random(nb.shape[0]), rng.integers(0, 5, nb.shape[0]),
                       wb, rng.random(wb.shape[0]), rng.integers(0, 5, wb.shape[0])))
    return frames


@pytest.mark.parametrize("mode", ["exact", "lut"])
def test_map_and_fuse_as_the_python_runtime(cpp: Driver, calibs: dict[str, Path], mode: str) -> None:
    """``Rig::fuse`` (map the narrow boxes, then Algorithm 1) with scores and classes carried."""
    for k, (name, path) in enumerate(calibs.items()):
        cal = RigCalibration.load(path, lookup_table=mode == "lut")
        rng = np.random.default_rng(700 + k)
        frames = _detection_frames(rng, cal, 60)
        err, out = cpp.run("fuse", path, _fuse_input(frames), mode)
        assert err is None
        pos = 0
        for nb, ns, nc, wb, ws, wc in frames:
            res = cal.fuse(nb, wb, narrow_scores=ns, wide_scores=ws, narrow_classes=nc, wide_classes=wc)
            kept = int(out[pos])
            rows = out[pos + 1:pos + 1 + 8 * kept].reshape(-1, 8)
            pos += 1 + 8 * kept
            u = int(out[pos])
            pos += 1 + u
            assert rows[:, 0].tolist() == res.source.tolist(), name
            assert rows[:, 1].tolist() == res.index.tolist(), name
            np.testing.assert_array_equal(rows[:, 2], res.scores)
            np.testing.assert_array_equal(rows[:, 3], res.classes)
            wide = res.source == 1
            np.testing.assert_array_equal(rows[wide, 4:], res.boxes[wide])
            tol = TOL_PX if mode == "exact" else 2 * 0.0005  # two tables, each within its bound
            assert np.all(np.abs(rows[~wide, 4:] - res.boxes[~wide]) <= tol), name
        assert pos == out.size


def _fuse_input(frames: list[tuple[np.ndarray, ...]]) -> np.ndarray:
    """The driver's ``fuse`` input: per frame n, m, then (box, score, class) rows of each side."""
    return np.concatenate([np.concatenate([[nb.shape[0], wb.shape[0]], np.column_stack([nb, ns, nc]).ravel(),
                                           np.column_stack([wb, ws, wc]).ravel()])
                           for nb, ns, nc, wb, ws, wc in frames])


def test_fuse_with_class_heights_as_the_python_runtime(cpp: Driver, calibs: dict[str, Path],
                                                       work: Path) -> None:
    """``FuseOptions::class_height_m``: each narrow box at the depth its class's height gives,
    the classes without one through the homography, as ``RigCalibration.fuse`` with a mapping."""
    heights = {0: 0.3, 1: 1.0, 2: 1.7}  # classes 3 and 4 have none
    table = work / "heights.f64"
    np.array([[c, h] for c, h in heights.items()], dtype=np.float64).tofile(table)
    names = ("sample", "project-rational-fisheye", "rigsim-tilted-fisheye-radtan-thinprism")
    for k, name in enumerate(names):
        cal = _exact(calibs[name])
        rng = np.random.default_rng(40 + k)
        frames = _detection_frames(rng, cal, 20)
        err, out = cpp.run("fuse", calibs[name], _fuse_input(frames), "exact", table)
        assert err is None
        pos = 0
        for nb, ns, nc, wb, ws, wc in frames:
            res = cal.fuse(nb, wb, narrow_scores=ns, wide_scores=ws, narrow_classes=nc, wide_classes=wc,
                           object_height_m=heights)
            kept = int(out[pos])
            rows = out[pos + 1:pos + 1 + 8 * kept].reshape(-1, 8)
            pos += 2 + 8 * kept + int(out[pos + 1 + 8 * kept])
            assert rows[:, 0].tolist() == res.source.tolist() and rows[:, 1].tolist() == res.index.tolist()
            np.testing.assert_array_equal(rows[:, 3], res.classes)
            _close(rows[:, 4:], res.boxes)
        assert pos == out.size


def test_fuse_errors_in_python_words(cpp: Driver, calibs: dict[str, Path]) -> None:
    """Scores outside 0..1, class ids that are no whole numbers (dualcam::class_ids) and more than
    10,000 boxes a side are refused in Python's words, returned as an Error and thrown by
    throw_if_error (the driver catches the Failure)."""
    cal = RigCalibration.load(calibs["sample"])
    rng = np.random.default_rng(9)
    nb, wb = _detections(rng, cal, 12)
    good = (nb, rng.random(nb.shape[0]), rng.integers(0, 5, nb.shape[0]).astype(np.float64),
            wb, rng.random(wb.shape[0]), rng.integers(0, 5, wb.shape[0]).astype(np.float64))
    cases = [(1, 2, 1.5), (1, 1, np.nan), (4, 0, -0.25), (4, 3, 1.0 + 2**-52), (2, 3, 2.5),
             (2, 0, np.nan), (5, 1, np.inf), (5, 2, -1e-300)]
    checked = 0
    for column, row, value in [*cases, (0, None, 10_001), (3, None, 10_001)]:
        frame = [a.copy() for a in good]
        if row is None:  # too many boxes on one side
            for c in range(column, column + 3):
                frame[c] = np.repeat(frame[c][:1], value, axis=0)
        else:
            frame[column][row] = value
        nb_, ns, nc, wb_, ws, wc = frame
        with pytest.raises(InputError) as info:
            cal.fuse(nb_, wb_, narrow_scores=ns, wide_scores=ws, narrow_classes=nc, wide_classes=wc)
        err, _ = cpp.run("fuse", calibs["sample"], _fuse_input([frame]), "lut")
        assert err is not None and err[1] == str(info.value), (err, str(info.value))
        checked += 1
    assert checked == 10
    err, _ = cpp.run("fuse", calibs["sample"], _fuse_input([good]), "lut")
    assert err is None


# ------------------------------------------------------------------ sanitizers
def test_sanitizers_find_nothing(driver_asan: Path, cpp: Driver, calibs: dict[str, Path],
                                 tmp_path: Path) -> None:
    """Every operation under -fsanitize=address,undefined: no report, the same numbers."""
    asan = Driver(driver_asan, tmp_path)
    odd = []
    for name, content in _ODD.items():
        odd.append(tmp_path / f"odd-{name}.yaml")
        odd[-1].write_bytes(content)
    hostile = _hostile_files(tmp_path / "hostile").values()
    for path in [*calibs.values(), *sorted(CORPUS.glob("calib_*.yaml")), *odd, *hostile]:
        assert asan.load(path) == cpp.load(path), path
    pts = _points(3)[::20]
    boxes = _boxes(4, 200)
    d = np.concatenate([boxes, np.linspace(2.0, 900.0, boxes.shape[0])[:, None]], axis=1)
    cases: list[tuple[Any, ...]] = []
    # every lens model, narrow (unprojection) and wide (projection)
    for name in ("project-rational-fisheye", "project-tilted-fisheye-radtan-thinprism",
                 "project-thinprism-tilted"):
        path = calibs[name]
        cases += [("map_points", path, pts, "exact"), ("map_points", path, pts, "lut"),
                  ("map_boxes", path, boxes, 8, "exact"), ("map_boxes", path, boxes, 5, "lut"),
                  ("map_points_depth", path, np.concatenate([pts, np.full((pts.shape[0], 1), 30.0)], 1)),
                  ("map_boxes_depth", path, d, 8), ("map_boxes_height", path, d, 8), ("inside", path, boxes)]
    path = calibs["project-rational-fisheye"]
    rng = np.random.default_rng(5)
    region = read_calibration(path).region
    frames = [_frame(rng, region) for _ in range(150)]
    fused = np.concatenate([np.concatenate([[nb.shape[0], wb.shape[0], z], nb.ravel(), wb.ravel()])
                            for nb, wb, z in frames])
    big = [_frame(rng, region, (250, 400)) for _ in range(3)]
    big_fused = np.concatenate([np.concatenate([[nb.shape[0], wb.shape[0], z], nb.ravel(), wb.ravel()])
                                for nb, wb, z in big])
    cal = _exact(path)
    dets = _detection_frames(rng, cal, 10)
    bad = [a.copy() for a in dets[0]]
    bad[2] = bad[2] + 0.5  # no whole class ids: a thrown Failure, caught
    heights = tmp_path / "heights.f64"
    np.array([[0, 0.3], [2, 1.0]], dtype=np.float64).tofile(heights)
    classes = np.arange(boxes.shape[0]) % 7
    cases += [("map_boxes", path, np.array([[5.0, 0, 4, 1]]), 8, "lut"), ("fuse_mapped", path, fused),
              ("fuse_mapped", _region_file(NOTCH, tmp_path / "notch.region"), fused),
              ("fuse_mapped", path, big_fused), ("fuse", path, _fuse_input(dets), "lut", heights),
              ("fuse", path, _fuse_input(dets), "exact"), ("fuse", path, _fuse_input([bad]), "lut"),
              ("map_boxes_class_height", path, _class_heights([0, 2, 5], [0.3, 1.0, 2.0], boxes, classes), 8),
              ("map_boxes_height", path, np.column_stack([boxes, np.full(boxes.shape[0], np.nan)]), 8)]
    for cmd, target, data, *args in cases:
        err, got = asan.run(cmd, target, data, *args)
        err_o2, want = cpp.run(cmd, target, data, *args)
        assert err == err_o2
        np.testing.assert_array_equal(got, want)


# ------------------------------------------------------------------ the examples
@pytest.mark.slow  # the fast tier's budget: seconds of CPU each
def test_example_map_points_prints_what_python_maps(build: Path, calibs: dict[str, Path]) -> None:
    exe = _compile(ROOT / "docs" / "cpp" / "map_points.cpp", build / "map_points", ["-O2"])
    for k, path in enumerate(calibs.values()):
        pts = _points(k)[::10]
        text = "\n".join(f"{x!r} {y!r}" for x, y in pts.tolist()) + "\n"
        res = subprocess.run([str(exe), str(path)], input=text, capture_output=True, text=True, timeout=300)
        assert res.returncode == 0 and not res.stderr, res.stderr
        lines = res.stdout.splitlines()
        want = _exact(path).map_points(pts)
        assert len(lines) == want.shape[0]
        for line, (u, v) in zip(lines, want.tolist(), strict=True):
            if np.isnan(u):
                assert line == "nan nan"
            else:
                assert re.fullmatch(r"-?\d+\.\d{9} -?\d+\.\d{9}", line), line
                got = np.array([float(s) for s in line.split()])
                tol = np.maximum(TOL_PX, 1e-12 * np.abs([u, v]))
                assert np.all(np.abs(got - [u, v]) <= tol), (line, u, v)
    res = subprocess.run([str(exe), str(SAMPLE)], input="1 2\nthree 4\n", capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 2 and "line 2" in res.stderr


@pytest.mark.slow  # the fast tier's budget: seconds of CPU each
def test_example_fuse_prints_the_python_fusion(build: Path, calibs: dict[str, Path], tmp_path: Path) -> None:
    exe = _compile(ROOT / "docs" / "cpp" / "fuse_example.cpp", build / "fuse_example", ["-O2"])
    path = calibs["sample"]
    cal = RigCalibration.load(path)
    rng = np.random.default_rng(11)
    for _ in range(5):
        nb, wb = _detections(rng, cal, 30)
        nc, wc = rng.integers(0, 3, nb.shape[0]), rng.integers(0, 3, wb.shape[0])
        ns, ws = rng.random(nb.shape[0]).round(6), rng.random(wb.shape[0]).round(6)
        for name, b, s, c in (("narrow", nb, ns, nc), ("wide", wb, ws, wc)):
            rows = zip(b.tolist(), s.tolist(), c.tolist(), strict=True)
            (tmp_path / f"{name}.txt").write_text("".join(f"{ci} {si!r} {' '.join(map(repr, bi))}\n"
                                                          for bi, si, ci in rows))
        res = subprocess.run([str(exe), str(path), str(tmp_path / "narrow.txt"), str(tmp_path / "wide.txt")],
                             capture_output=True, text=True, timeout=120)
        assert res.returncode == 0 and not res.stderr, res.stderr
        want = cal.fuse(nb, wb, narrow_scores=ns, wide_scores=ws, narrow_classes=nc, wide_classes=wc)
        lines = res.stdout.splitlines()
        assert lines[-1].split() == ["unmappable", *map(str, want.dropped_unmappable.tolist())]
        rows = [ln.split() for ln in lines[:-1]]
        assert [r[0] for r in rows] == ["narrow" if s == 0 else "wide" for s in want.source.tolist()]
        assert [int(r[1]) for r in rows] == want.index.tolist()
        assert [int(r[2]) for r in rows] == want.classes.tolist()
        np.testing.assert_allclose([float(r[3]) for r in rows], want.scores, atol=1e-6)
        np.testing.assert_allclose(np.array([[float(v) for v in r[4:]] for r in rows]), want.boxes, atol=1e-3)


def test_readme_shows_the_cpp_use_with_its_compile_line() -> None:
    readme = (ROOT / "README.md").read_text()
    assert "#include \"dualcam_runtime.hpp\"" in readme and "cpp_include_dir()" in readme
    assert re.search(r"g\+\+ -std=c\+\+17 .*-I", readme)

