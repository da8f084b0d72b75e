"""The driving exam with variants (issue 26, item 2) of the committed rest checkpoints.

    python benchmarks/exam_variants.py [--drivers rest rest_seed1 rest_seed2 earlier-rest]
        [--out results/paper/exam_variants.csv]
        [--situations results/paper/exam_variants_situations.csv]

Runs :func:`inttrajsim.exam.run_exam` for each driver of :data:`DRIVERS` as its checkpoint
records it, with the ``keep_clear`` rule, and with ``give_way`` and ``keep_clear``
(:mod:`inttrajsim.safety`), in one process, one driver after another. Writes to ``--out`` one
row per driver, rule and kind of situation (:func:`inttrajsim.exam.exam_summary`: ``variants,
passed, pass_rate, contacts``, the kind ``all`` for the whole exam) with the seconds the
driver's whole exam took (``exam_s``), and to ``--situations`` every situation's row of every
driver. Prints the table of passes per kind (:func:`inttrajsim.exam.exam_table`). No SUMO; about
20 s of one core per driver.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import pandas as pd

from inttrajsim.drivers import make_driver
from inttrajsim.exam import exam_summary, exam_table, run_exam
from inttrajsim.fileio import atomic_write_text
from inttrajsim.intersection_map import IntersectionMap

#: label -> (driver, checkpoint): the three rest training runs and the earlier model's.
DRIVERS = {
    "rest": ("inttrajsim", "results/paper/checkpoints/rest/inttrajsim/best.pt"),
    "rest_seed1": ("inttrajsim", "results/paper/checkpoints/rest_seed1/inttrajsim/best.pt"),
    "rest_seed2": ("inttrajsim", "results/paper/checkpoints/rest_seed2/inttrajsim/best.pt"),
    "earlier-rest": ("earlier", "results/paper/checkpoints/rest/earlier/best.pt"),
}
#: Each driver without a rule (as its checkpoint records it), with keep_clear, with both layers.
RULES = ((), ("keep_clear",), ("give_way", "keep_clear"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--drivers", nargs="+", choices=list(DRIVERS), default=list(DRIVERS))
    parser.add_argument("--out", type=Path, default=Path("results/paper/exam_variants.csv"))
    parser.add_argument("--situations", type=Path,
                        default=Path("results/paper/exam_variants_situations.csv"))
    args = parser.parse_args()
    imap = IntersectionMap()
    summaries, situations, exams = [], [], {}
    for label in args.drivers:
        driver, checkpoint = DRIVERS[label]
        for rules in RULES:
            name = "+".join((label, *rules))
            made = make_driver(driver, checkpoint, imap=imap, rules=rules or None)
            start = time.perf_counter()
            exams[name] = run_exam(made, imap)
            seconds = time.perf_counter() - start
            print(f"{name}: {int(exams[name]['passed'].sum())}/{len(exams[name])} passed "
                  f"in {seconds:.1f} s", flush=True)
            keys = {"driver": label, "rules": "+".join(rules)}
            summaries.append(exam_summary(exams[name]).assign(**keys, exam_s=round(seconds, 1)))
            situations.append(exams[name].assign(**keys))
    table = pd.concat(summaries, ignore_index=True)
    table = table[["driver", "rules", "kind", "variants", "passed", "pass_rate", "contacts",
                   "exam_s"]].round({"pass_rate": 3})
    for path, frame in ((args.out, table), (args.situations, pd.concat(situations))):
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, frame.to_csv(index=False))
    with pd.option_context("display.width", 250, "display.max_columns", 40):
        print(exam_table(exams).to_string(index=False))


if __name__ == "__main__":
    main()
