"""The loop survives every driver: adversarial drivers (tests/adversarial.py) over several
demand seeds and two shipped plans, real SUMO, 100 s or 200 s of demand. A crash of SUMO
would kill the test process; every inserted vehicle must be accounted for exactly once.

Running time on the 2-core development machine: about a minute (50 SUMO runs).
"""

from __future__ import annotations

import pytest
from adversarial import ADVERSARIES, Mixture

from inttrajsim.closed_loop import simulate
from inttrajsim.scenario import Scenario, load_plan

DURATION = 100.0
PLANS = ("paper", "long_cycle")


def outcomes(meta) -> list[str]:
    v = meta["vehicles"]
    return (v["completed"] + v["completed_by_sumo"] + v["never_in_study_area"]
            + v["still_in_network_at_end"] + [i for ids in v["removed"].values() for i in ids])


def check_accounted(recording, driver_name):
    ids = outcomes(recording.meta)
    assert len(ids) == len(set(ids)) == recording.vehicles["inserted"]
    assert recording.vehicles["driven_by_driver"] > 0
    assert set(recording.frame["controller"]) <= {"sumo", driver_name}


@pytest.mark.parametrize("plan", PLANS)
@pytest.mark.parametrize("adversary", ADVERSARIES, ids=lambda kind: kind.name)
def test_each_adversary_cannot_crash_the_loop(adversary, plan, imap):
    for seed in (21, 22, 23):
        driver = adversary(seed=seed)
        recording = simulate(Scenario(load_plan(plan, n_links=imap.n_links), seed, DURATION),
                             driver, imap, progress=False)
        check_accounted(recording, driver.name)


@pytest.mark.parametrize("plan", PLANS)
@pytest.mark.parametrize("seed", [31, 32, 33, 34])
def test_a_mixture_of_adversaries_over_demand_seeds(seed, plan, imap):
    driver = Mixture(seed=seed)
    recording = simulate(Scenario(load_plan(plan, n_links=imap.n_links), seed, 2 * DURATION),
                         driver, imap, progress=False)
    check_accounted(recording, driver.name)
    removed = recording.vehicles["removed"]
    assert removed.get("invalid_prediction") and removed.get("off_map")
