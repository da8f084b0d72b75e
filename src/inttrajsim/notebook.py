"""Support for the papermill notebooks: parameter checks and the `reproduce` runner.

The notebooks in ``notebooks/`` are thin: they call the package and show its tables and
figures. ``reproduce`` executes them in order with papermill and keeps the executed copies in
``results/<scale>/notebooks/``.
"""

from __future__ import annotations

import time
from pathlib import Path

from .errors import InputError
from .scales import Scale, get_scale

REPO_ROOT = Path(__file__).resolve().parents[2]
NOTEBOOKS = ("01_data", "02_train", "03_closed_loop", "04_paper")
MODELS = ("inttrajsim", "earlier")
DRIVERS = ("sumo", "constant-velocity", *MODELS)
#: The recordings notebook 01_data can make.
RECORDING_PARTS = ("train", "eval")


def check_parameters(scale: str, seed: int = 0, model: str | None = None,
                     driver: str | None = None, checkpoint: str | None = None,
                     parts: list[str] | tuple[str, ...] | None = None) -> Scale:
    """Validate a notebook's parameters in its first cell, with the fix in the message."""
    from .pipeline import check_seed

    sizes = get_scale(scale)
    check_seed(seed, "parameter seed")
    if parts is not None and (isinstance(parts, str) or not parts
                              or not set(parts) <= set(RECORDING_PARTS)):
        raise InputError(f"parameter parts={parts!r} must be a non-empty list of "
                         f"{' and '.join(RECORDING_PARTS)}, e.g. [\"eval\"]")
    if model is not None and model not in MODELS:
        raise InputError(f"parameter model={model!r} is unknown: use one of {', '.join(MODELS)}")
    if driver is not None and driver not in DRIVERS:
        raise InputError(f"parameter driver={driver!r} is unknown: use one of "
                         f"{', '.join(DRIVERS)}")
    if driver in MODELS:
        if not checkpoint:
            raise InputError(f"driver {driver} needs parameter checkpoint: the path of a "
                             f"checkpoint written by `inttrajsim train --model {driver}`")
        if not Path(checkpoint).is_file():
            raise InputError(f"checkpoint {checkpoint} does not exist: train one with "
                             f"`inttrajsim train --model {driver}` or fix the path")
    return sizes


def _notebook_dir() -> Path:
    folder = REPO_ROOT / "notebooks"
    if not (folder / "01_data.ipynb").exists():
        raise InputError(f"notebooks not found in {folder}: run `inttrajsim reproduce` from a "
                         f"checkout of the repository (pip install -e .)")
    return folder


def check_notebook_parameters(name: str, parameters: dict) -> None:
    """Refuse a parameter the notebook does not declare (papermill itself only warns and runs
    the notebook on its default, e.g. ``scale="paper"``)."""
    import papermill

    declared = papermill.inspect_notebook(str(_notebook_dir() / f"{name}.ipynb"))
    unknown = sorted(set(parameters) - set(declared))
    if unknown:
        raise InputError(f"notebook {name} has no parameter {', '.join(unknown)}: use "
                         f"{', '.join(declared)}")


def run_notebook(name: str, parameters: dict, root: Path, scale: str,
                 label: str | None = None) -> Path:
    """Execute ``notebooks/<name>.ipynb`` with papermill in ``root``; the executed copy goes to
    ``root/results/<scale>/notebooks/``."""
    import papermill

    out_dir = root / "results" / scale / "notebooks"
    out_dir.mkdir(parents=True, exist_ok=True)
    output = out_dir / f"{label or name}.ipynb"
    check_notebook_parameters(name, parameters)
    start = time.perf_counter()
    print(f"[reproduce] {label or name} ...", flush=True)
    papermill.execute_notebook(str(_notebook_dir() / f"{name}.ipynb"), str(output),
                               parameters=parameters, cwd=str(root), progress_bar=False,
                               kernel_name="python3")
    print(f"[reproduce] {label or name} done in {time.perf_counter() - start:.0f} s -> {output}",
          flush=True)
    return output


def checkpoint_path(root: Path, scale: str, model: str) -> Path:
    """Where the best checkpoint of ``model`` at ``scale`` lives."""
    return root / "results" / scale / "checkpoints" / model / "best.pt"


def reproduce(scale: str = "paper", seed: int = 42, from_scratch: bool = False,
              root: str | Path = REPO_ROOT) -> None:
    """Run the notebooks in order: data, (training,) one closed loop per driver, the paper.

    At paper scale the default evaluates the committed checkpoints; ``from_scratch`` also
    generates the training recording and trains both models. The ``ci`` scale always runs from
    scratch. Figures go to ``figures/`` at paper scale, else to ``results/<scale>/figures/``.
    """
    check_parameters(scale, seed)
    root = Path(root)
    scratch = from_scratch or scale != "paper"
    figures_dir = "figures" if scale == "paper" else f"results/{scale}/figures"
    common = {"scale": scale, "seed": seed, "data_dir": "data", "results_dir": "results",
              "figures_dir": figures_dir}
    if not scratch:
        missing = [str(checkpoint_path(root, scale, m)) for m in MODELS
                   if not checkpoint_path(root, scale, m).is_file()]
        if missing:
            raise InputError(f"no committed checkpoint {', '.join(missing)}: run `make reproduce "
                             f"FROM_SCRATCH=1` to train the models")
    run_notebook("01_data", {**common, "parts": ["train", "eval"] if scratch else ["eval"]},
                 root, scale)
    for model in MODELS if scratch else ():
        run_notebook("02_train", {**common, "model": model, "checkpoint_dir": str(
            checkpoint_path(root, scale, model).parent.relative_to(root))}, root, scale,
            label=f"02_train_{model}")
    for driver in ("constant-velocity", *MODELS):
        checkpoint = (str(checkpoint_path(root, scale, driver).relative_to(root))
                      if driver in MODELS else "")
        run_notebook("03_closed_loop", {**common, "driver": driver, "checkpoint": checkpoint},
                     root, scale, label=f"03_closed_loop_{driver}")
    run_notebook("04_paper", {k: common[k] for k in ("scale", "results_dir", "figures_dir")},
                 root, scale)
