"""Every cross-reference in the package's docstrings and comments names something that exists.

A reference is a Sphinx role, ``:mod:`x```, ``:func:`x```, ``:class:`x```, ``:meth:`x```,
``:attr:`x```, ``:data:`x``` or ``:exc:`x```, written the way this package writes them:

* ``dualcam_calib.a.b`` (or ``numpy.x``, any importable name): absolute;
* ``.b`` / ``..a.b``: relative, as in an import from the module where the text is (``.b`` also
  finds a name defined or imported in that module, e.g. ``:class:`.Region```);
* ``b``: a name of that module, or of the class the text is in (``:meth:`load```).

A leading ``~`` (show the last part only) and trailing ``()`` are ignored. A ``:mod:`` must be a
module. Run as a script to list what does not resolve: ``python tests/test_docrefs.py``.
"""

from __future__ import annotations

import ast
import importlib
import re
import sys
import textwrap
from pathlib import Path
from types import ModuleType
from typing import Any

PACKAGE = Path(__file__).resolve().parents[1] / "dualcam_calib"
ROLE = re.compile(r":(mod|func|class|meth|attr|data|exc):`(~?)([A-Za-z0-9_.]+)(?:\(\))?`")
_MISSING = object()


def _import(name: str) -> ModuleType | None:
    try:
        return importlib.import_module(name)
    except ImportError:
        return None


def _lookup(dotted: str) -> Any:
    """The object named ``dotted`` (a module, then attributes), or ``_MISSING``."""
    parts = dotted.split(".")
    for cut in range(len(parts), 0, -1):
        mod = _import(".".join(parts[:cut]))
        if mod is None:
            continue
        obj: Any = mod
        for attr in parts[cut:]:
            obj = _attribute(obj, attr)
            if obj is _MISSING:
                return _MISSING
        return obj
    return _MISSING


def _attribute(obj: Any, name: str) -> Any:
    """``obj.name``, counting a dataclass field without a default (no class attribute) too."""
    got = getattr(obj, name, _MISSING)
    if got is _MISSING and name in getattr(obj, "__dataclass_fields__", {}):
        return obj.__dataclass_fields__[name]
    return got


def _candidates(target: str, module: str, is_package: bool, classes: list[str]) -> list[str]:
    """The absolute names ``target``, written in ``module`` inside ``classes``, may mean."""
    package = module if is_package else module.rpartition(".")[0]
    dots = len(target) - len(target.lstrip("."))
    rest = target[dots:]
    if dots:
        base = package.split(".")
        base = base[: len(base) - dots + 1]
        found = [".".join([*base, rest])] if base else []
        return [*found, f"{module}.{rest}"] if dots == 1 else found
    scopes = [".".join([module, *classes[:k]]) for k in range(len(classes), -1, -1)]
    return [target, *(f"{s}.{target}" for s in scopes)]


def _enclosing_classes(tree: ast.Module) -> list[tuple[int, int, str]]:
    return [(n.lineno, n.end_lineno or n.lineno, n.name) for n in ast.walk(tree)
            if isinstance(n, ast.ClassDef)]


def unresolved(root: Path = PACKAGE, package: str = "dualcam_calib") -> list[str]:
    """``path:line: :role:`target``` for each reference under ``root`` that names nothing."""
    problems = []
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root).with_suffix("")
        is_package = rel.name == "__init__"
        module = ".".join((package, *(rel.parts[:-1] if is_package else rel.parts)))
        text = path.read_text()
        spans = _enclosing_classes(ast.parse(text, str(path)))
        for lineno, line in enumerate(text.splitlines(), 1):
            for role, _tilde, target in ROLE.findall(line):
                classes = [name for first, last, name in sorted(spans) if first <= lineno <= last]
                objs = [_lookup(c) for c in _candidates(target, module, is_package, classes)]
                objs = [o for o in objs if o is not _MISSING]
                if role == "mod":
                    objs = [o for o in objs if isinstance(o, ModuleType)]
                if not objs:
                    problems.append(f"{path.relative_to(root.parent)}:{lineno}: :{role}:`{target}`")
    return problems


def test_every_reference_in_the_package_resolves() -> None:
    assert unresolved() == []


def test_the_checker_sees_what_does_not_resolve(tmp_path: Path, monkeypatch: Any) -> None:
    root = tmp_path / "fakepkg"
    files = {
        "__init__.py": '"""See :mod:`.geo` and :func:`.geo.shape.area`."""\n',
        "geo/__init__.py": "",
        "geo/shape.py": textwrap.dedent('''
            """Areas; :func:`area`, :func:`~fakepkg.geo.shape.area()`, :class:`.Box`,
            :mod:`..geo`, :mod:`.region` (gone), :func:`.shape.perimeter` (gone),
            :func:`fakepkg.geo.polygon.region_r0` (gone), :mod:`.area` (not a module)."""
            from dataclasses import dataclass

            def area(): ...

            @dataclass
            class Box:
                """:meth:`grow`, :attr:`w`, :meth:`shrink` (gone)."""
                w: float
                def grow(self): ...
            '''),
    }
    for rel, body in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(body)
    monkeypatch.syspath_prepend(str(tmp_path))
    found = [p.split(": ", 1)[1] for p in unresolved(root, "fakepkg")]
    assert found == [":mod:`.region`", ":func:`.shape.perimeter`",
                     ":func:`fakepkg.geo.polygon.region_r0`", ":mod:`.area`", ":meth:`shrink`"]


if __name__ == "__main__":
    sys.path.insert(0, str(PACKAGE.parent))
    print("\n".join(unresolved()) or "every reference resolves")
