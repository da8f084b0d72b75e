"""Support for the papermill notebooks: parameter checks and the `reproduce` runner.

The notebooks in ``notebooks/`` are thin: they call the package and show its tables and
figures. ``reproduce`` executes them in order with papermill and keeps the executed copies in
``results/<scale>/notebooks/``.
"""

from __future__ import annotations

import time
from pathlib import Path

from .errors import InputError
from .recipe import AS_SPECIFIED, RECOMMENDED, checkpoint_dir
from .registry import DRIVERS as ALL_DRIVERS, LEARNED_DRIVERS
from .scales import Scale, get_scale

REPO_ROOT = Path(__file__).resolve().parents[2]
NOTEBOOKS = ("01_data", "02_train", "03_closed_loop", "04_paper", "05_sweep", "06_what_if")
MODELS = LEARNED_DRIVERS
DRIVERS = tuple(ALL_DRIVERS)
#: The sweeps of notebooks 05_sweep (``paper``: Tables I-III over seeds, the paper's recipe as
#: specified and the recommended pair; ``replicates``, where a scale has it: the recommended
#: recipe's other training runs) and 06_what_if (``what_if``: the signal plans with the
#: recommended driver), per scale; at paper scale each learned IntTrajSim also with the
#: safety layers ``give_way`` and ``keep_clear`` (issue 26), always beside the same model
#: without them:
#: `inttrajsim sweep` driver specs (checkpoints relative to the repository), plans and seeds. All sweep into results/SCALE/sweep and share its finished
#: rollouts. The evaluation seeds are not the validation seeds (7, 8) that chose the recipe.
_SEEDS = [42, 43, 44, 45, 46]
_AS_SPECIFIED = ["inttrajsim:results/paper/checkpoints/as_specified/inttrajsim/best.pt",
                 "earlier:results/paper/checkpoints/as_specified/earlier/best.pt"]
# The recommended recipe's pair (each checkpoint records its 0.5 s plans: no @N needed).
_REST = ["inttrajsim-rest=inttrajsim:results/paper/checkpoints/rest/inttrajsim/best.pt",
         "earlier-rest=earlier:results/paper/checkpoints/rest/earlier/best.pt"]
_SAFETY = "-safety"
# The recommended IntTrajSim sampling (a label of its own: its rollouts are not the most likely
# mode's, which share the rollout folders).
_SAMPLED = _REST[0].replace("inttrajsim-rest=", "inttrajsim-rest-sampled=")
# The recommended recipe's two other training runs (seeds 1, 2 of its last stage).
_REPLICATES = [f"inttrajsim-rest-seed{k}=inttrajsim:results/paper/checkpoints/rest_seed{k}/"
               f"inttrajsim/best.pt" for k in (1, 2)]
# The approach recipe's three training runs (issue 26: rest, then the approaching stream).
_APPROACH = [f"inttrajsim-approach{f'-seed{k}' if k else ''}=inttrajsim:results/paper/"
             f"checkpoints/approach{f'_seed{k}' if k else ''}/inttrajsim/best.pt"
             for k in (0, 1, 2)]


def _with_safety(spec: str) -> list[str]:
    """A driver spec and the same driver with the safety layers (label ``LABEL-safety``)."""
    label, _, rest = spec.partition("=")
    return [spec, f"{label}{_SAFETY}={rest}+give_way+keep_clear"]

SWEEPS: dict[str, dict[str, dict]] = {
    "paper": {
        # Tables I-III over seeds: the paper's recipe as specified and the recommended pair.
        "paper": {"drivers": ["sumo", *_AS_SPECIFIED, *_with_safety(_REST[0]), _REST[1]],
                  "plans": ["paper"], "seeds": _SEEDS},
        # The signal plans, the recommended driver (trained on the paper plan only).
        "what_if": {"drivers": ["sumo", *_with_safety(_REST[0])],
                    "plans": ["paper", "long_cycle", "permissive_lefts", "actuated"],
                    "seeds": _SEEDS},
        # The recommended recipe's other training runs, on the same demands.
        "replicates": {"drivers": ["sumo", *(s for r in _REPLICATES for s in _with_safety(r))],
                       "plans": ["paper"], "seeds": _SEEDS},
        # Sampled rollouts (issue 27): the recommended driver drawing its modes, 8 repetitions
        # per demand (SUMO's own seed and the draws' differ), against SUMO's 8 seeds.
        "sampled": {"drivers": ["sumo", _SAMPLED],
                    "plans": ["paper", "long_cycle", "permissive_lefts", "actuated"],
                    "seeds": _SEEDS, "repetitions": 8, "sample": True},
        # The most likely mode under SUMO's 8 seeds (issue 27): the sampled rollouts' goals
        # against the mode's at the same count of rollouts (its repetition 0 is what_if's).
        "repeated": {"drivers": ["sumo", _REST[0]],
                     "plans": ["paper", "long_cycle", "permissive_lefts", "actuated"],
                     "seeds": _SEEDS, "repetitions": 8},
        # The approach recipe's three runs on the four plans (issue 26), beside rest's (the
        # same demands; rest's rollouts are what_if's).
        "approach": {"drivers": ["sumo", _REST[0], *_APPROACH],
                     "plans": ["paper", "long_cycle", "permissive_lefts", "actuated"],
                     "seeds": _SEEDS},
    },
    "ci": {
        "paper": {"drivers": ["sumo", *(d.replace("/paper/", "/ci/") for d in _AS_SPECIFIED),
                              *(d.replace("/paper/", "/ci/") for d in _REST)],
                  "plans": ["paper"], "seeds": [42, 43]},
        "what_if": {"drivers": ["sumo", _REST[0].replace("/paper/", "/ci/")],
                    "plans": ["paper", "long_cycle"], "seeds": [42, 43]},
    },
}
#: The recordings notebook 01_data can make.
RECORDING_PARTS = ("train", "eval")


def study(scale: str, name: str, results_dir: str | Path = "results", run: bool = False,
          workers: int | None = None, progress: bool = True):
    """The tidy table and the rollout lines of sweep ``name`` of :data:`SWEEPS` at ``scale``:
    run (resuming what is there) with ``run``, else read from ``results_dir/SCALE/sweep``."""
    import pandas as pd

    from .sweep import plan_sweep, run_sweep

    if scale not in SWEEPS or name not in SWEEPS[scale]:
        raise InputError(f"no sweep {name!r} at scale {scale!r}: the sweeps are "
                         f"{', '.join(f'{s}/{n}' for s in SWEEPS for n in SWEEPS[s])}")
    out = Path(results_dir) / scale / "sweep"
    config = SWEEPS[scale][name]
    if run:
        specs = plan_sweep(config["drivers"], config["plans"], config["seeds"],
                           config.get("repetitions", 1), config.get("sample", False))
        return run_sweep(specs, out, scale=scale, workers=workers, progress=progress, name=name)
    table = out / f"{name}.parquet"
    if not table.is_file():
        raise InputError(f"no sweep table {table}: run the sweep (`make reproduce SWEEP=1`, or "
                         f"notebook {name} with run_sweep=True)")
    return pd.read_parquet(table), pd.read_csv(out / f"{name}_rollouts.csv")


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


def checkpoint_path(root: Path, scale: str, model: str, recipe: str = RECOMMENDED) -> Path:
    """Where the best checkpoint of ``model`` trained with ``recipe`` at ``scale`` lives."""
    return checkpoint_dir(recipe, scale, root=root) / model / "best.pt"


def reproduce(scale: str = "paper", seed: int = 42, from_scratch: bool = False,
              root: str | Path = REPO_ROOT, sweep: bool = False) -> None:
    """Run the notebooks in order: data, (training,) one closed loop per driver, the paper.

    At paper scale the default evaluates the committed checkpoints; ``from_scratch`` also
    generates the training recordings and trains both models with the paper's recipe as
    specified and with the recommended one, every stage. The ``ci`` scale always runs from
    scratch. The closed loops (notebook 03) and the paper's tables (04) drive the recommended
    recipe's checkpoints as they record (its plan steps). Notebooks 05_sweep and 06_what_if
    read the committed sweep tables at paper scale; ``sweep`` (and the ci scale) runs the
    sweeps first (:data:`SWEEPS`). Figures go to ``figures/`` at paper scale, else to
    ``results/<scale>/figures/``.
    """
    check_parameters(scale, seed)
    root = Path(root)
    scratch = from_scratch or scale != "paper"
    figures_dir = "figures" if scale == "paper" else f"results/{scale}/figures"
    common = {"scale": scale, "seed": seed, "data_dir": "data", "results_dir": "results",
              "figures_dir": figures_dir}
    recipes = (AS_SPECIFIED, RECOMMENDED)
    if not scratch:
        missing = [str(checkpoint_path(root, scale, m, r)) for m in MODELS for r in recipes
                   if not checkpoint_path(root, scale, m, r).is_file()]
        if missing:
            raise InputError(f"no committed checkpoint {', '.join(missing)}: run `make reproduce "
                             f"FROM_SCRATCH=1` to train the models")
    run_notebook("01_data", {**common, "parts": ["train", "eval"] if scratch else ["eval"]},
                 root, scale)
    for recipe in recipes if scratch else ():
        for model in MODELS:
            folder = checkpoint_path(root, scale, model, recipe).parent.parent
            run_notebook("02_train", {**common, "model": model, "recipe": recipe,
                                      "checkpoint_dir": str(folder.relative_to(root))},
                         root, scale, label=f"02_train_{recipe}_{model}")
    for driver in ("constant-velocity", *MODELS):
        checkpoint = (str(checkpoint_path(root, scale, driver).relative_to(root))
                      if driver in MODELS else "")
        run_notebook("03_closed_loop", {**common, "driver": driver, "checkpoint": checkpoint},
                     root, scale, label=f"03_closed_loop_{driver}")
    shown = {k: common[k] for k in ("scale", "results_dir", "figures_dir")}
    run_notebook("04_paper", shown, root, scale)
    run_notebook("05_sweep", {**shown, "run_sweep": sweep or scratch}, root, scale)
    run_notebook("06_what_if", {**shown, "run_sweep": sweep or scratch, "sweep": "what_if"},
                 root, scale)
    # The sampled rollouts and the most likely mode's under SUMO's seeds (issue 27), the
    # approach recipe's runs on the four plans (issue 26): paper scale only.
    for name in ("sampled", "repeated", "approach"):
        if name in SWEEPS[scale]:
            run_notebook("06_what_if", {**shown, "run_sweep": sweep, "sweep": name}, root,
                         scale, label=f"06_what_if_{name}")
