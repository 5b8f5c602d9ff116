"""Cold start of the device's compiled kernels (numba): the first block after a process starts.

    .venv/bin/python bench/cold_start.py

Each case runs in a fresh interpreter and times import + the first voxel grid and the first
sensor-filter block (50x180x240, about 1.5e5 events), then a second block: "no cache" points
NUMBA_CACHE_DIR at an empty directory (what every start would cost without ``cache=True``),
"cached" reuses the directory the first case filled (every later start of a device).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, time
t0 = time.perf_counter()
from runtime.device.warmup import warm_up
t_import = time.perf_counter() - t0
first = warm_up()
print(json.dumps({"import_s": t_import, "first_s": first, "second_s": warm_up()}))
"""

def run(cache_dir: str) -> dict[str, float]:
    env = {**os.environ, "NUMBA_CACHE_DIR": cache_dir, "NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", CHILD], cwd=REPO, env=env, capture_output=True, text=True,
                         check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    with tempfile.TemporaryDirectory() as d:
        cold = run(d)
        warm = run(d)
    print("first voxel grid + sensor-filter block after a process start (fresh interpreter each):")
    for name, r in (("no cache", cold), ("cached", warm)):
        print(f"  {name:9s} import {r['import_s']:.2f} s, first block {r['first_s']:.3f} s, "
              f"second block {r['second_s']:.3f} s")
    print(f"cache saves {cold['first_s'] - warm['first_s']:.2f} s on the first block "
          f"({cold['first_s'] / warm['first_s']:.0f}x)")


if __name__ == "__main__":
    main()
