"""The papermill notebooks: stored clean, parameters checked in their first cell, and the whole
ci-scale pipeline run through them; every figure the README links exists."""

from __future__ import annotations

import json
import re

import pandas as pd
import papermill
import pytest

from inttrajsim.checkpoint import read_checkpoint
from inttrajsim.notebook import NOTEBOOKS, REPO_ROOT, reproduce

NOTEBOOK_DIR = REPO_ROOT / "notebooks"


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_is_stored_without_outputs_with_one_parameters_cell(name):
    nb = json.loads((NOTEBOOK_DIR / f"{name}.ipynb").read_text())
    code = [c for c in nb["cells"] if c["cell_type"] == "code"]
    assert all(not c.get("outputs") and c.get("execution_count") is None for c in code)
    tagged = [c for c in code if "parameters" in c.get("metadata", {}).get("tags", [])]
    assert len(tagged) == 1 and code[0] is tagged[0]
    assert "check_parameters(" in "".join(code[1]["source"])  # validated in the first cell


@pytest.mark.parametrize("name, parameters, message", [
    ("01_data", {"scale": "huge"}, "unknown scale 'huge'"),
    ("03_closed_loop", {"scale": "ci", "driver": "inttrajsim", "checkpoint": "missing.pt"},
     "checkpoint missing.pt does not exist"),
    ("03_closed_loop", {"scale": "ci", "driver": "teleport"}, "driver='teleport' is unknown"),
])
def test_invalid_parameter_fails_in_the_first_cell(tmp_path, name, parameters, message):
    with pytest.raises(papermill.PapermillExecutionError) as info:
        papermill.execute_notebook(str(NOTEBOOK_DIR / f"{name}.ipynb"), str(tmp_path / "out.ipynb"),
                                   parameters=parameters, cwd=str(tmp_path), progress_bar=False,
                                   kernel_name="python3")
    assert info.value.ename == "InputError" and message in info.value.evalue
    assert "check_parameters(" in info.value.source


def test_every_figure_the_readme_links_exists():
    readme = (REPO_ROOT / "README.md").read_text()
    links = re.findall(r"\]\(((?:figures|results)/[^)]+\.png)\)", readme)
    assert links, "the README shows no figure"
    for link in links:
        assert (REPO_ROOT / link).is_file(), link


@pytest.mark.longest
def test_ci_scale_pipeline_through_all_notebooks(tmp_path):
    """`inttrajsim reproduce --scale ci`: data, both models trained with the paper's recipe and
    every stage of the recommended one, three closed loops with the recommended pair, the
    paper's tables and figures, every notebook executed by papermill."""
    reproduce("ci", root=tmp_path)
    results = tmp_path / "results" / "ci"
    executed = {p.stem for p in (results / "notebooks").glob("*.ipynb")}
    assert executed == {"01_data", *(f"02_train_{r}_{m}" for r in ("as_specified", "rest")
                                     for m in ("inttrajsim", "earlier")),
                        "03_closed_loop_constant-velocity", "03_closed_loop_inttrajsim",
                        "03_closed_loop_earlier", "04_paper", "05_sweep", "06_what_if"}
    for name in ("table1", "table2", "table3"):
        for ext in ("csv", "md", "tex"):
            assert (results / "tables" / f"{name}.{ext}").is_file()
    sweep = results / "sweep"
    rollouts = pd.read_csv(sweep / "paper_rollouts.csv")
    assert (rollouts["status"] == "finished").all() and len(rollouts) == 10
    for name in ("table1_intervals.md", "claims_intervals.csv", "what_if_plans.csv",
                 "what_if_ranks.csv"):
        assert (sweep / "tables" / name).is_file(), name
    assert (sweep / "paper_realism.csv").is_file()
    claims = (results / "tables" / "claims.md").read_text()
    assert claims.count("\n") == 8 and "for us" in claims
    for recipe in ("as_specified", "rest"):
        for model in ("inttrajsim", "earlier"):
            assert (results / "checkpoints" / recipe / model / "best.pt").is_file()
            assert (results / "checkpoints" / recipe / model / "open_loop.csv").is_file()
    stages = read_checkpoint(results / "checkpoints" / "rest" / "inttrajsim" / "best.pt")
    assert stages["recipe"]["stage"] == "rest" and stages["recipe"]["parent_sha256"]
    # The closed loop drove the recommended checkpoint as it records: 0.5 s plans.
    sidecar = json.loads((tmp_path / "data" / "ci" / "rollouts" / "inttrajsim" / "recording.json")
                         .read_text())
    assert sidecar["driver_settings"]["replan_steps"] == 5
    assert sidecar["checkpoint"].endswith("results/ci/checkpoints/rest/inttrajsim/best.pt")
    figures = {p.name for p in (results / "figures").glob("*.png")}
    assert {"fig1_data_flow.png", "fig2_architecture.png", "fig3_map.png",
            "metrics_comparison.png", "sample_rollouts.png",
            "distribution_speed_mps.png", "metrics_intervals.png", "what_if_plans.png"} <= figures


def test_the_readme_is_read_in_five_minutes():
    """At most 12,000 characters: the project in short, the two commands, the recommended
    driver, one headline and one what-if table, links; each experiment's story is in docs/."""
    readme = (REPO_ROOT / "README.md").read_text()
    assert len(readme) <= 12_000, len(readme)
    assert "make reproduce" in readme and "make test" in readme
    assert "--driver inttrajsim" in readme and "inttrajsim.simulate(" in readme
