"""The one language of the benchmarks.

``bapcast bench NAME --json PATH`` writes::

    {"bench": NAME, "machine": {...}, "args": {...}, "seconds": ...,
     "targets": [{"name", "value", "unit", "target", "holds"}, ...],
     "measures": [{"name", "value", "unit"}, ...], "notes": [...], ...bench-specific keys}

``target`` reads like ``"<= 0.03"`` or ``">= 5"``; ``holds`` is computed from value and target
here, never by a bench. ``measures`` are numbers reported without a target.
"""

from __future__ import annotations

import json
import math
import operator
import os
import platform
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

_OPS = {"<=": operator.le, ">=": operator.ge, "<": operator.lt, ">": operator.gt}
_TARGET = re.compile(r"^\s*(<=|>=|<|>)\s*([-+0-9.eE]+)\s*$")


def holds(value: float | None, target: str) -> bool:
    """Whether ``value`` meets ``target`` (``"<= 0.5"``); a missing or NaN value never holds."""
    m = _TARGET.match(target)
    if not m:
        raise ValueError(f"target must read like '<= 0.03' or '>= 5', got {target!r}")
    if value is None or not math.isfinite(value):
        return False
    return bool(_OPS[m.group(1)](value, float(m.group(2))))


@dataclass
class BenchReport:
    bench: str
    targets: list[dict] = field(default_factory=list)
    measures: list[dict] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    extra: dict = field(default_factory=dict)

    def target(self, name: str, value: float | None, unit: str, target: str) -> bool:
        ok = holds(value, target)
        self.targets.append({"name": name, "value": None if value is None else float(value),
                             "unit": unit, "target": target, "holds": ok})
        return ok

    def measure(self, name: str, value: float | None, unit: str) -> None:
        self.measures.append({"name": name, "value": None if value is None else float(value),
                              "unit": unit})

    def to_dict(self, args: dict, seconds: float) -> dict:
        return {"bench": self.bench, "machine": machine(), "args": args,
                "seconds": round(seconds, 2), "targets": self.targets,
                "measures": self.measures, "notes": self.notes, **self.extra}

    def table(self) -> str:
        rows = [(t["name"], _fmt(t["value"]), t["unit"], t["target"],
                 "yes" if t["holds"] else "NO") for t in self.targets]
        rows += [(m["name"], _fmt(m["value"]), m["unit"], "", "") for m in self.measures]
        head = ("measure", "value", "unit", "target", "holds")
        widths = [max(len(str(r[i])) for r in rows + [head]) for i in range(5)]
        line = "  ".join(f"{{:<{w}}}" for w in widths)
        out = [f"bench {self.bench}", line.format(*head), line.format(*("-" * w for w in widths))]
        out += [line.format(*r) for r in rows]
        n_ok = sum(t["holds"] for t in self.targets)
        out.append(f"{n_ok}/{len(self.targets)} targets hold")
        out += [f"note: {n}" for n in self.notes]
        return "\n".join(out)


def _fmt(v) -> str:
    if v is None:
        return "n/a"
    if v == 0 or 1e-3 <= abs(v) < 1e6:
        return f"{v:.4g}"
    return f"{v:.3e}"


def machine() -> dict:
    import cv2
    import numpy as np
    import scipy

    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"host": platform.node(), "system": platform.platform(), "cpu": cpu,
            "cores": os.cpu_count(), "python": sys.version.split()[0],
            "numpy": np.__version__, "scipy": scipy.__version__, "opencv": cv2.__version__}


def write_json(doc: dict, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1), encoding="utf-8")
    tmp.replace(path)
    return path


def data_dir() -> Path | None:
    """``../shared/data`` beside the checkout (the team's real data), if present."""
    env = os.environ.get("BAPCAST_DATA")
    cands = [Path(env)] if env else []
    cands.append(Path(__file__).resolve().parents[2] / "shared" / "data")
    for c in cands:
        if c.is_dir():
            return c
    return None
