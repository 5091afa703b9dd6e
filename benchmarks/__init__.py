"""``bapcast bench NAME``: benchmarks that print a table and write one JSON schema.

Every bench module has ``DESCRIPTION`` and ``run(args) -> BenchReport`` (see
:mod:`benchmarks.common`); the registry below names them.
"""

from __future__ import annotations

BENCHES = {
    "calibration": "benchmarks.calibration",
    "tracking": "benchmarks.tracking",
    "fitting": "benchmarks.fitting",
    "sequences": "benchmarks.sequences",
    "loss": "benchmarks.soak",
    "rd": "benchmarks.rd",
    "fuzz": "benchmarks.fuzz",
    "decoder": "benchmarks.decoder",
    "load": "benchmarks.load",
}
