"""Small timing helpers shared by the benchmark scripts (not part of the library)."""

from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path


# time this checkout's cagejax, not whichever is installed (the script's folder comes first)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax


def best_time(fn, *args, repeat: int = 3, warmup: int = 1) -> float:
    """Best wall time in seconds of `fn(*args)` over `repeat` runs, after `warmup` runs
    (the first compiles). JAX outputs are waited for with `block_until_ready`."""
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - start)
    return best


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far, in MB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def print_table(rows: list[dict], columns: list[str] | None = None) -> None:
    """Print `rows` (dicts) as an aligned text table."""
    if not rows:
        return
    columns = columns or list(rows[0])
    cells = [[_fmt(r.get(c, "")) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
    print("  ".join(c.ljust(w) for c, w in zip(columns, widths, strict=True)))
    print("  ".join("-" * w for w in widths))
    for row in cells:
        print("  ".join(v.ljust(w) for v, w in zip(row, widths, strict=True)))


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def parser(description: str) -> argparse.ArgumentParser:
    """Argument parser with the common `--smoke` flag (tiny sizes, seconds, for CI)."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--smoke", action="store_true", help="tiny sizes: check the benchmark runs")
    p.add_argument("--float32", action="store_true", help="benchmark in float32 instead of float64")
    return p


def setup(args) -> None:
    """Apply the common flags (float64 unless --float32)."""
    jax.config.update("jax_enable_x64", not args.float32)
