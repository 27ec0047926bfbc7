"""The benches' records: each bench writes ``bench/results/NAME.json``; this renders them into
``bench/RESULTS.md``.

    python bench/results.py [--check]

A record holds what the bench measured as tables of numbers (``tables``: columns with their
format, rows of numbers, strings or null), the lines it printed below them (``notes``), any raw
data the tables came from (``data``), the command that measured it and where it ran
(``environment``: date, commit, versions, load average). In RESULTS.md each record is one
section between ``<!-- bench:NAME begin -->`` and ``<!-- bench:NAME end -->``, replaced in place
(a new one is appended); everything outside those markers is written by hand and kept as it is.
``--check`` changes nothing and exits 1 when RESULTS.md differs from what the records give.

numpy-free and package-free (the robustness sweep writes its record without the package).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import os
import platform
import re
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RESULTS_DIR = HERE / "results"
RESULTS_MD = HERE / "RESULTS.md"
#: the keys of :func:`environment` (and the load before); any other key names a tool the bench ran
_ENVIRONMENT = {"date", "commit", "package_modified", "python", "numpy", "cv2", "cores", "load_average",
                "load_average_before"}
_BLOCK = re.compile(r"<!-- bench:(?P<name>[\w-]+) begin -->\n.*?<!-- bench:(?P=name) end -->\n", re.S)


# ------------------------------------------------------------------ writing (the benches)
def table(title: str, columns: Sequence[tuple[str, str]], rows: Sequence[Sequence[Any]]) -> dict[str, Any]:
    """A table of a record: ``columns`` (name, format of its numbers, e.g. ``.4f``; ``""``: as is),
    ``rows`` of cells (numbers, strings, or None for "-")."""
    return {"title": title, "columns": [list(c) for c in columns], "rows": [list(r) for r in rows]}


def cell(value: Any, fmt: str) -> str:
    """One cell as text: None and non-finite numbers as "-", numbers in ``fmt``."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not fmt:
        return str(value)
    return format(value, fmt)


def markdown_table(t: dict[str, Any]) -> str:
    names = [c[0] for c in t["columns"]]
    lines = ["| " + " | ".join(names) + " |", "|" + "---|" * len(names)]
    for row in t["rows"]:
        lines.append("| " + " | ".join(cell(v, c[1]) for v, c in zip(row, t["columns"], strict=True)) + " |")
    return "\n".join(lines)


def environment() -> dict[str, Any]:
    """Where and when a bench ran: date, commit (and whether the package differs from it),
    Python, numpy and OpenCV versions, cores, load average."""
    def git(*args: str) -> str:
        try:
            out = subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True,
                                 timeout=30, check=False)
        except (OSError, subprocess.TimeoutExpired):
            return ""
        return out.stdout.strip()

    versions = {}
    for mod in ("numpy", "cv2"):
        m = sys.modules.get(mod)
        versions[mod] = getattr(m, "__version__", None)
    return {"date": dt.date.today().isoformat(), "commit": git("rev-parse", "--short", "HEAD") or None,
            "package_modified": bool(git("status", "--porcelain", "dualcam_calib")),
            "python": platform.python_version(), **versions, "cores": os.cpu_count(),
            "load_average": round(os.getloadavg()[0], 2)}


def write(name: str, title: str, about: str, tables: Sequence[dict[str, Any]], notes: Sequence[str] = (),
          data: Any = None, load_before: float | None = None, argv: Sequence[str] | None = None,
          path: Path | None = None, tools: dict[str, str] | None = None) -> Path:
    """Write ``bench/results/NAME.json`` (or ``path``) atomically and return its path.

    ``about``: what the section measures and how (markdown, from the bench's docstring);
    ``load_before``: the load average when the bench started; ``tools``: other programs the
    bench ran, by what they are (e.g. ``{"compiler": "g++ 12.2.0"}``), named in the section.
    """
    env = environment()
    if load_before is not None:
        env["load_average_before"] = round(load_before, 2)
    env.update(tools or {})
    args = list(sys.argv[1:] if argv is None else argv)
    record = {"bench": name, "title": title, "command": " ".join(["python", f"bench/{name}.py", *args]),
              "about": about.strip(), "environment": env, "tables": list(tables), "notes": list(notes)}
    if data is not None:
        record["data"] = data
    path = path or RESULTS_DIR / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(record, indent=1, default=_plain) + "\n")
    tmp.replace(path)
    print(f"wrote {relative(path)}" + ("; python bench/results.py renders it into RESULTS.md"
                                       if path.parent == RESULTS_DIR else ""), file=sys.stderr)
    return path


def about(doc: str | None) -> str:
    """A bench's docstring as its section's text (markdown): without the indented usage lines
    (the command is in the section's heading)."""
    paras = [p for p in (doc or "").strip().split("\n\n")
             if not all(ln.startswith("    ") for ln in p.splitlines())]
    return _markdown("\n\n".join(paras))


def _markdown(text: str) -> str:
    """reST roles and literals of a docstring as markdown code spans."""
    return re.sub(r":\w+:`([^`]+)`", r"`\1`", text).replace("``", "`")


def relative(path: str | Path) -> str:
    """``path`` relative to the repository when inside it (records do not name the machine's
    folders), else as given."""
    p = Path(path).resolve()
    return str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else str(path)


def _plain(value: Any) -> Any:
    for attr in ("tolist", "item"):  # numpy arrays and scalars, without importing numpy here
        if hasattr(value, attr):
            return getattr(value, attr)()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON: {type(value).__name__}")


def show(tables: Sequence[dict[str, Any]], notes: Sequence[str] = ()) -> None:
    """Print the tables and notes as the section will show them."""
    for t in tables:
        print((f"{t['title']}\n\n" if t["title"] else "") + markdown_table(t) + "\n")
    for n in notes:
        print(n)


# ------------------------------------------------------------------ rendering (RESULTS.md)
def section(record: dict[str, Any]) -> str:
    """A record's section of RESULTS.md, markers included."""
    env = record["environment"]
    modified = " (package modified)" if env.get("package_modified") else ""
    load = f"load average {env.get('load_average_before', '?')} before, {env.get('load_average', '?')} after"
    parts = [f"<!-- bench:{record['bench']} begin -->",
             f"## {record['title']} (`{record['command']}`)", "", _markdown(record["about"]), "",
             f"*Generated from `bench/results/{record['bench']}.json` by `python bench/results.py`;* "
             f"measured {env['date']} at commit {env.get('commit')}{modified}, Python {env.get('python')}, "
             f"numpy {env.get('numpy')}, OpenCV {env.get('cv2')}, "
             + "".join(f"{v}, " for k, v in env.items() if k not in _ENVIRONMENT)
             + f"{env.get('cores')} cores, {load}.", ""]
    for t in record["tables"]:
        if t["title"]:
            parts += [t["title"], ""]
        parts += [markdown_table(t), ""]
    if record["notes"]:
        parts += ["```", *record["notes"], "```", ""]
    parts.append(f"<!-- bench:{record['bench']} end -->")
    return "\n".join(parts) + "\n"


def render(text: str, records: dict[str, dict[str, Any]]) -> tuple[str, list[str]]:
    """``text`` with every bench block replaced by its record's section (new records appended);
    (new text, warnings about blocks without a record)."""
    warnings, seen = [], set()

    def replace(m: re.Match[str]) -> str:
        name = m.group("name")
        seen.add(name)
        if name not in records:
            warnings.append(f"RESULTS.md: block {name!r} has no bench/results/{name}.json; kept as it is")
            return m.group(0)
        return section(records[name])

    out = _BLOCK.sub(replace, text)
    for name in sorted(set(records) - seen):
        out = out.rstrip("\n") + "\n\n" + section(records[name])
    return out, warnings


def load_records() -> dict[str, dict[str, Any]]:
    return {p.stem: json.loads(p.read_text()) for p in sorted(RESULTS_DIR.glob("*.json"))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="exit 1 when RESULTS.md is not up to date")
    a = ap.parse_args()
    text = RESULTS_MD.read_text(encoding="utf-8")
    new, warnings = render(text, load_records())
    for w in warnings:
        print(w, file=sys.stderr)
    if a.check:
        if new != text:
            sys.exit("bench/RESULTS.md is not what bench/results/*.json give: run python bench/results.py")
        return
    if new != text:
        tmp = RESULTS_MD.with_name(RESULTS_MD.name + ".tmp")
        tmp.write_text(new, encoding="utf-8")
        tmp.replace(RESULTS_MD)
        print(f"rewrote {RESULTS_MD.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
