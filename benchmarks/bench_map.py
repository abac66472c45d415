"""Time per-scan end-to-end mapping (torch, onnxruntime) on the real and simulated scans; JSON out (`gsat.bench`).

    python benchmarks/bench_map.py [--checkpoint CKPT] [--repeats 30] [--threads 1] [--memory] [--json out.json]
"""

from __future__ import annotations

from gsat.bench import main

if __name__ == "__main__":
    main()
