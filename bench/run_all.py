"""`make bench`: run every benchmark script in turn (each writes bench/results/NAME.json)."""

from __future__ import annotations

import importlib
import pkgutil
import sys
import time
from pathlib import Path


def main() -> int:
    names = sorted(m.name for m in pkgutil.iter_modules([str(Path(__file__).parent)]) if m.name.startswith("bench_"))
    names.append("fault_campaign")  # the whole-loop fault table (the soak has its own target)
    failures = []
    for name in names:
        print(f"=== {name} ===", flush=True)
        start = time.monotonic()
        module = importlib.import_module(f"bench.{name}")
        saved = sys.argv
        sys.argv = [name]
        try:
            rc = module.main()
        except Exception as exc:  # one failing bench must not hide the others' results
            print(f"{name} failed: {exc!r}")
            rc = 1
        finally:
            sys.argv = saved
        if rc:
            failures.append(name)
        print(f"=== {name}: {'ok' if not rc else 'FAILED'} in {time.monotonic() - start:.1f} s ===\n", flush=True)
    if failures:
        print("failed:", ", ".join(failures))
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
