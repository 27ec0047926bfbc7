"""The verdict model: a check (a measured number against its threshold), its grade, the verdict.

Plain data below the pipeline (which judges: :mod:`.pipeline.checks`, :mod:`.pipeline.validate`)
and the report (which draws the tables: :mod:`.report.html`); it imports nothing of the package.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

STATUSES = ("pass", "warn", "fail", "info")
_RANK = {"info": 0, "pass": 1, "warn": 2, "fail": 3}


@dataclass(frozen=True)
class Check:
    """One line of a verdict table: a measured number against its threshold.

    ``status`` is ``pass``, ``warn``, ``fail`` or ``info`` (reported, not judged). ``threshold``
    is the rule as a person reads it (``"<= 0.5 px (warn <= 1.0)"``).
    """

    name: str
    value: float | int | bool | str | None
    unit: str
    threshold: str
    status: str
    note: str = ""

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, not {self.status!r}")

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "value": self.value, "unit": self.unit,
                "threshold": self.threshold, "status": self.status, "note": self.note}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Check:
        return cls(str(data["name"]), data["value"], str(data["unit"]), str(data["threshold"]),
                   str(data["status"]), str(data.get("note", "")))


def grade(value: float | None, pass_max: float, warn_max: float | None = None) -> str:
    """``pass`` at or below ``pass_max``, ``warn`` at or below ``warn_max``, else ``fail``."""
    if value is None or value != value:  # missing or NaN: nothing to pass
        return "fail"
    if value <= pass_max:
        return "pass"
    if warn_max is not None and value <= warn_max:
        return "warn"
    return "fail"


def worst(statuses: Iterable[str]) -> str:
    """The overall status: the worst of the judged ones (``info`` never decides)."""
    ranked = [s for s in statuses if s != "info"]
    return max(ranked, key=_RANK.__getitem__) if ranked else "info"
