"""The Python API: a rollout and its table in two calls (the README shows them).

```python
import inttrajsim
rollout = inttrajsim.simulate(driver="inttrajsim", plan="permissive_lefts", routes="my.rou.xml")
table = inttrajsim.evaluate(rollout)
```

Both are thin: :func:`.pipeline.run_rollout` (checks, the watched child process, the sidecar)
and :func:`.evaluation.evaluate` (the metrics module's per-cluster table).
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import pandas as pd

from .recording import Recording


def simulate(driver: str = "inttrajsim", plan: str = "paper", routes: str | Path | None = None,
             checkpoint: str | Path | None = None, scale: str = "paper", seed: int = 42,
             duration: float | None = None, out: str | Path | None = None,
             sample: bool = False, replan_steps: int | None = None,
             rules: tuple[str, ...] | None = None, force: bool = False,
             progress: bool = True) -> Recording:
    """One simulation-in-the-loop rollout, as `inttrajsim simulate` runs it: a learned
    ``driver`` without ``checkpoint`` is the recommended one, driven as its checkpoint records;
    ``routes``: your own SUMO route file instead of the scale's demand; ``out``: the folder
    it is written to (default: a new temporary folder). Returns the rollout's Recording."""
    from .pipeline import run_rollout
    from .recording import read_recording

    if routes is not None and not isinstance(routes, (str, Path)):
        raise TypeError(f"routes is a {type(routes).__name__}: pass the path of a SUMO route "
                        f"file (str or Path)")
    folder = Path(out) if out is not None else Path(tempfile.mkdtemp(prefix="inttrajsim-"))
    try:
        run_rollout(folder, driver, None if checkpoint is None else str(checkpoint), scale,
                    seed, duration, plan, sample, force, progress=progress, rules=rules,
                    replan_steps=replan_steps, routes=routes)
        return read_recording(folder)
    except BaseException:
        if out is None:  # the temporary folder was ours: leave nothing behind
            shutil.rmtree(folder, ignore_errors=True)
        raise


def evaluate(rollout: Recording | str | Path) -> pd.DataFrame:
    """The traffic-engineering table of a Recording (or of the recording folder at a path),
    one row per trajectory cluster (the paper's columns; :mod:`.metrics`)."""
    from .evaluation import evaluate as evaluate_recording
    from .intersection_map import IntersectionMap
    from .recording import read_recording

    imap = IntersectionMap()
    if isinstance(rollout, (str, Path)):
        rollout = read_recording(rollout, imap=imap)
    if not isinstance(rollout, Recording):
        raise TypeError(f"evaluate takes a Recording (what inttrajsim.simulate returns) or "
                        f"the path of a recording folder, not {type(rollout).__name__}")
    return evaluate_recording(rollout, imap).table
