"""Every benchmark in turn (`make benchmarks`), each in its own process; their tables go to stdout.

The tables of docs/benchmarks.md come from these scripts; the whole set takes about an hour on 2 cores.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
SCRIPTS = ["bench_simulate.py", "bench_match.py", "bench_real_pairs.py", "bench_calibrate.py", "bench_fuse.py",
           "bench_vacancy.py", "bench_run.py", "bench_ici.py", "bench_ici_sweep.py", "bench_inline.py"]


def main() -> int:
    failed = []
    for script in SCRIPTS:
        print(f"\n## {script}\n", flush=True)
        if subprocess.run([sys.executable, str(HERE / script), *sys.argv[1:]]).returncode != 0:
            failed.append(script)
    if failed:
        print(f"\nfailed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
