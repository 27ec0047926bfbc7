"""The package's architecture, read from its imports.

Layers, lowest first: ``geometry`` -> ``runtime`` -> ``io`` -> ``calib`` -> ``report`` | ``export``
| ``sim`` (one layer) -> ``pipeline`` -> ``cli``. A module may import its own layer and those
below it, never one above, and the imports between modules form no cycle. ``errors``,
``verdict`` (the checks the pipeline judges and the report draws), ``workers`` (the thread map
of calib, the second interpreter of the pipeline and the report) and the package root sit
below everything. The runtime a detector loads needs numpy alone.
"""

from __future__ import annotations

import ast
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "dualcam_calib"
LAYERS = {"errors": -1, "verdict": -1, "workers": -1, "__init__": -1, "__main__": 7, "geometry": 0,
          "runtime": 1, "io": 2, "calib": 3, "report": 4, "export": 4, "sim": 4, "pipeline": 5, "cli": 6}


def module_name(path: Path, root: Path = PACKAGE) -> str:
    rel = path.relative_to(root).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(("dualcam_calib", *parts))


def imports_of(path: Path, root: Path = PACKAGE) -> set[str]:
    """Package modules ``path`` imports (absolute names), at any depth of the file."""
    me = module_name(path, root)
    package = me if path.name == "__init__.py" else me.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                target = ".".join([*base, node.module] if node.module else base)
            else:
                target = node.module or ""
            if target.startswith("dualcam_calib"):
                found.add(target)
                for alias in node.names:  # "from . import x" imports the module x
                    found.add(f"{target}.{alias.name}")
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("dualcam_calib")}
    return found


def layer_of(module: str) -> int | None:
    parts = module.split(".")
    return LAYERS.get(parts[1] if len(parts) > 1 else "__init__")


def violations(root: Path = PACKAGE) -> list[str]:
    """Every upward import and every cycle in the package at ``root``."""
    modules = {module_name(p, root): p for p in root.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    problems = []
    for name, path in sorted(modules.items()):
        deps = {d for d in imports_of(path, root) if d in modules and d != name}
        graph[name] = deps
        here = layer_of(name)
        if here is None:
            problems.append(f"{name}: not in any layer")
            continue
        for dep in sorted(deps):
            there = layer_of(dep)
            if there is not None and there > here:
                problems.append(f"{name} imports {dep} (a later layer)")
    # cycles: depth-first search with colours
    colour: dict[str, int] = {}

    def visit(node: str, stack: list[str]) -> None:
        colour[node] = 1
        for dep in sorted(graph.get(node, ())):
            if colour.get(dep) == 1:
                problems.append("cycle: " + " -> ".join([*stack[stack.index(dep):], dep]))
            elif dep not in colour:
                visit(dep, [*stack, dep])
        colour[node] = 2

    for node in sorted(graph):
        if node not in colour:
            visit(node, [node])
    return problems


def test_no_upward_import_and_no_cycle() -> None:
    assert violations() == []


def test_the_verdict_model_imports_nothing_of_the_package() -> None:
    """Both the pipeline (which judges) and the report (which draws) build on it."""
    assert imports_of(PACKAGE / "verdict.py") == set()
    assert layer_of("dualcam_calib.verdict") < min(LAYERS["pipeline"], LAYERS["report"])


def test_the_worker_pool_imports_nothing_of_the_package() -> None:
    """calib (its threads), the pipeline and the report (the second interpreter) build on it."""
    assert imports_of(PACKAGE / "workers.py") == set()
    assert layer_of("dualcam_calib.workers") < LAYERS["calib"]


def _fake_package(tmp_path: Path, files: dict[str, str]) -> Path:
    root = tmp_path / "dualcam_calib"
    for rel, text in {"__init__.py": "", "errors.py": "", **files}.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(textwrap.dedent(text))
    return root


def test_the_checker_sees_an_upward_import_and_a_cycle(tmp_path: Path) -> None:
    root = _fake_package(tmp_path, {
        "geometry/__init__.py": "", "geometry/camera.py": "from ..report import page\n",
        "report/__init__.py": "", "report/page.py": "from ..geometry import camera\n",
        "calib/__init__.py": "", "calib/a.py": "from . import b\n", "calib/b.py": "from .a import x\n",
        "runtime/__init__.py": "", "runtime/rig.py": "def f():\n    from dualcam_calib.cli import app\n",
        "cli/__init__.py": "app = None\n",
    })
    found = violations(root)
    assert "dualcam_calib.geometry.camera imports dualcam_calib.report (a later layer)" in found
    assert "dualcam_calib.runtime.rig imports dualcam_calib.cli (a later layer)" in found
    assert any(f.startswith("cycle: ") and "dualcam_calib.calib.a" in f and "dualcam_calib.calib.b" in f
               for f in found), found
    assert not any("report.page imports" in f for f in found)  # downward is fine


# ------------------------------------------------------------------ the detector's runtime
RUNTIME_MODULES = {
    "dualcam_calib", "dualcam_calib.errors",
    "dualcam_calib.geometry", "dualcam_calib.geometry.camera", "dualcam_calib.geometry.homography",
    "dualcam_calib.geometry.polygon", "dualcam_calib.geometry.boxes", "dualcam_calib.geometry.poses",
    "dualcam_calib.geometry.predicates", "dualcam_calib.geometry.distortion_terms",
    "dualcam_calib.runtime", "dualcam_calib.runtime.calibfile", "dualcam_calib.runtime.mapping",
    "dualcam_calib.runtime.fusion", "dualcam_calib.runtime.rig",
}
BLOCKED = ("cv2", "scipy", "matplotlib", "yaml", "PIL", "typer", "rich", "pycolmap")

_PROBE = """
import importlib.abc, json, sys
BLOCKED = {blocked!r}
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"blocked: {{name}}")
        return None
sys.meta_path.insert(0, Block())
{body}
print(json.dumps(sorted(m for m in sys.modules if m.startswith("dualcam_calib"))))
"""


def _probe(body: str, blocked: tuple[str, ...] = BLOCKED) -> subprocess.CompletedProcess[str]:
    code = _PROBE.format(blocked=blocked, body=textwrap.dedent(body))
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=PACKAGE.parent, timeout=120)


def test_runtime_needs_numpy_alone(tmp_path: Path) -> None:
    import json

    from test_calibfile import _calibration

    calib = tmp_path / "calib.yaml"
    calib.write_text(_calibration().dumps())
    proc = _probe(f"""
        import numpy as np
        from dualcam_calib.runtime import NARROW, WIDE, FusionResult, InputError, RigCalibration
        rig = RigCalibration.load({str(calib)!r})
        boxes = np.array([[900.0, 500.0, 960.0, 560.0]])
        mapped = rig.map_boxes(narrow_boxes=boxes)
        fused = rig.fuse(boxes, mapped)
        assert mapped.shape == (1, 4) and fused.boxes.shape[1] == 4
        assert isinstance(fused, FusionResult) and set(fused.source.tolist()) <= {{NARROW, WIDE}}
        try:
            rig.map_boxes([[0.0, 0.0, 1.0]])
        except InputError:
            pass
        else:
            raise AssertionError("no InputError")
    """)
    assert proc.returncode == 0, proc.stderr
    loaded = set(json.loads(proc.stdout))
    assert loaded <= RUNTIME_MODULES, sorted(loaded - RUNTIME_MODULES)


def test_the_runtime_probe_would_see_a_blocked_import() -> None:
    proc = _probe("import dualcam_calib.calib.detect\n")
    assert proc.returncode != 0 and "blocked: cv2" in proc.stderr


@pytest.mark.parametrize("module", ["dualcam_calib.geometry.camera", "dualcam_calib.geometry.polygon",
                                    "dualcam_calib.geometry.predicates",
                                    "dualcam_calib.geometry.homography", "dualcam_calib.geometry.boxes",
                                    "dualcam_calib.geometry.poses"])
def test_geometry_needs_numpy_alone(module: str) -> None:
    proc = _probe(f"import {module}\n")
    assert proc.returncode == 0, proc.stderr
