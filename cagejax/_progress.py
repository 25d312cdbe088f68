"""Progress bars for long host-side loops and long jitted solver loops (tqdm)."""

from __future__ import annotations

import sys


def progress_bar(total: int, enabled: bool | None, desc: str, unit: str = "it"):
    """A tqdm bar, or `None` when disabled (`enabled=None`: only on a terminal, for
    `total >= 4`)."""
    if enabled is None:
        enabled = total >= 4 and sys.stderr.isatty()
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit=unit, unit_scale=unit == "pt")


# the bars of running jitted solvers, updated from `jax.debug.callback` (one compiled callback
# serves every call; the innermost solve owns the last bar)
_ACTIVE: list = []


class solver_progress:
    """Context manager that shows the progress of a jitted solver loop reporting through
    `report_progress` (iterations done, and a short status string)."""

    def __init__(self, total: int, enabled: bool | None, desc: str):
        self.bar = progress_bar(total, enabled, desc)

    def __enter__(self):
        _ACTIVE.append(self.bar)
        return self

    def __exit__(self, *exc):
        _ACTIVE.pop()
        if self.bar is not None:
            self.bar.total = self.bar.n  # converged before the budget: show it as done
            self.bar.refresh()
            self.bar.close()
        return False


def report_progress(iterations, gap, box) -> None:
    """Host callback of the LBC ADMM: move the active bar to `iterations`."""
    if not _ACTIVE or _ACTIVE[-1] is None:
        return
    bar = _ACTIVE[-1]
    bar.update(int(iterations) - bar.n)
    bar.set_postfix_str(f"gap {float(gap):.2e}, box {float(box):.1e}", refresh=False)
