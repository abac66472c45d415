"""Run every benchmark script in this folder and print one JSON object keyed by benchmark name."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path


def main() -> int:
    """Run benchmarks/bench_*.py with --json and merge their outputs (written to benchmarks/results.json)."""
    here = Path(__file__).resolve().parent
    results: dict = {}
    failed = []
    for script in sorted(here.glob("bench_*.py")):
        out = here / f".{script.stem}.json"
        proc = subprocess.run([sys.executable, str(script), "--json", str(out)], capture_output=True, text=True)
        if proc.returncode != 0 or not out.is_file():
            failed.append(script.name)
            results[script.stem] = {"error": (proc.stderr or proc.stdout).strip().splitlines()[-1:]}
            continue
        results[script.stem] = json.loads(out.read_text())
        out.unlink()
    print(json.dumps(results, indent=2))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
