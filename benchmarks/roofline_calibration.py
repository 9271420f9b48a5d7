"""The measured times of the GPU suite's programs beside the planner's roofline estimate of each (the rows of
results/*.json that carry both, written by `benchmarks/common.cost_and_memory` on a device targets.json lists):
how far above its lower bound each program runs on this device. The first run on a device calibrates the planner.

    python benchmarks/roofline_calibration.py       # after bash benchmarks/gpu_suite.sh
"""

from __future__ import annotations

import json
import sys

from common import RESULTS, report

TIMES = ("latency_ms", "step_ms")  # a forward pass's, a train step's


def calibration_rows() -> list[dict]:
    rows = []
    for path in sorted(RESULTS.glob("*.json")):
        if path.stem == "roofline_calibration":
            continue
        record = json.loads(path.read_text())
        for row in record.get("results", []) if isinstance(record, dict) else []:
            measured = next((row[key] for key in TIMES if row.get(key) is not None), None)
            if measured is not None and row.get("roofline_ms"):
                rows.append({"benchmark": path.stem, "device": record.get("machine", {}).get("device"),
                             "dtype": row.get("dtype"), "measured_ms": measured, "roofline_ms": row["roofline_ms"],
                             "measured_over_roofline": measured / row["roofline_ms"]})
    return rows


def main() -> int:
    rows = calibration_rows()
    if not rows:
        print(f"no result in {RESULTS} has both a measured time and a roofline estimate (run the GPU suite on a "
              "device targets.json lists)")
        return 0
    report("roofline_calibration", rows, list(rows[0]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
