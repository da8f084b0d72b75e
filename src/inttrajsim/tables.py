"""Writers of the cluster table (CSV, Markdown, LaTeX in the paper's booktabs style) and the
side-by-side comparison with the paper's published tables."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import pandas as pd

from .errors import InputError
from .metrics import EVENT_COLUMNS, FLAGS, METRIC_COLUMNS, TABLE_COLUMNS
from .registry import DRIVERS

#: The paper's tables (copied from the paper into the package) and the driver each reports.
PAPER_TABLES = {name: info.paper_table for name, info in DRIVERS.items() if info.paper_table}
#: The paper CSVs' column names (the per-vehicle columns' names) -> our tables' headings.
_PAPER_CSV_COLUMNS = {"cluster": "Trajectory Cluster", "total": "Total Count",
                      **{column: flag.title for column, flag in FLAGS.items()},
                      "ttc_events": "TTC Events"}


def _cells(table: pd.DataFrame) -> list[list[str]]:
    """Rows of display cells: metric columns as ``count (share%)``, events as counts."""
    out = []
    for _, row in table.iterrows():
        cells = [str(row["Trajectory Cluster"]), str(int(row["Total Count"]))]
        cells += [f"{int(row[c])} ({row[f'{c} %']:.1f}%)" for c in METRIC_COLUMNS]
        cells += [str(int(row[c])) for c in EVENT_COLUMNS]
        out.append(cells)
    return out


def to_markdown(table: pd.DataFrame, caption: str = "") -> str:
    """GitHub Markdown table with the paper's columns (and the rear-end TTC column)."""
    lines = [f"{caption}\n"] if caption else []
    lines += ["| " + " | ".join(TABLE_COLUMNS) + " |",
             "|" + "|".join(["---"] + ["---:"] * (len(TABLE_COLUMNS) - 1)) + "|"]
    for cells in _cells(table):
        if cells[0] == "Total":
            cells = [f"**{c}**" for c in cells]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def to_latex(table: pd.DataFrame, caption: str, label: str) -> str:
    """A ``table*`` in the paper's style (booktabs, tabularx, Total row after a midrule)."""
    n = len(TABLE_COLUMNS) - 1
    lines = [r"\begin{table*}[ht]", r"\centering", r"\small", rf"\caption{{{caption}}}",
             rf"\begin{{tabularx}}{{\textwidth}}{{l *{{{n}}}{{>{{\centering\arraybackslash}}X}}}}",
             r"\toprule", " & ".join(TABLE_COLUMNS) + r" \\", r"\midrule"]
    for cells in _cells(table):
        if cells[0] == "Total":
            lines.append(r"\midrule")
        lines.append(" & ".join(c.replace("%", r"\%") for c in cells) + r" \\")
    lines += [r"\bottomrule", r"\end{tabularx}", rf"\label{{{label}}}", r"\end{table*}"]
    return "\n".join(lines) + "\n"


def paper_table(driver: str) -> pd.DataFrame:
    """The paper's published table for ``driver`` (sumo, inttrajsim or earlier)."""
    if driver not in PAPER_TABLES:
        raise InputError(f"the paper has no table for driver {driver!r}: use one of "
                         f"{', '.join(PAPER_TABLES)}")
    path = resources.files("inttrajsim") / "paper_tables" / f"{PAPER_TABLES[driver]}.csv"
    with path.open() as f:
        return pd.read_csv(f).rename(columns=_PAPER_CSV_COLUMNS)


def side_by_side(ours: pd.DataFrame, paper: pd.DataFrame) -> pd.DataFrame:
    """Our counts and the paper's, column by column, on the union of clusters (ours first)."""
    columns = [c for c in TABLE_COLUMNS[1:] if c in paper.columns]
    a = ours.set_index("Trajectory Cluster")[columns]
    b = paper.set_index("Trajectory Cluster")[columns]
    order = list(a.index) + [c for c in b.index if c not in a.index]
    joined = pd.concat({"ours": a, "paper": b}, axis=1).reindex(order)
    joined = joined.swaplevel(axis=1)[columns]
    joined.columns = [f"{metric} ({who})" for metric, who in joined.columns]
    return joined.reset_index().rename(columns={"index": "Trajectory Cluster"})


def side_by_side_markdown(ours: pd.DataFrame, paper: pd.DataFrame, caption: str = "") -> str:
    """Markdown of :func:`side_by_side`: each cell ``ours / paper`` (``-`` where absent)."""
    columns = [c for c in TABLE_COLUMNS[1:] if c in paper.columns]
    joined = side_by_side(ours, paper)
    lines = [f"{caption}\n"] if caption else []
    lines += ["| Trajectory Cluster | " + " | ".join(columns) + " |",
             "|---|" + "---:|" * len(columns)]
    for _, row in joined.iterrows():
        cells = []
        for c in columns:
            pair = [row[f"{c} (ours)"], row[f"{c} (paper)"]]
            cells.append(" / ".join("-" if pd.isna(v) else str(int(v)) for v in pair))
        lines.append(f"| {row['Trajectory Cluster']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


#: The paper's claims (section VI.C): the new model has fewer of these than the earlier model ...
CLAIMED_IMPROVEMENTS = ("Mid-Intersection Stoppage", "Unsafe Deceleration", "Reversing",
                        "TTC Events")
#: ... and is comparable to the ground truth on these.
CLAIMED_COMPARABLE = ("Mid-Intersection Stoppage", "Pre-Stopbar Stoppage", "Unsafe Deceleration",
                      "Reversing")
#: "Comparable": the Total-row shares differ by at most this many percentage points.
COMPARABLE_POINTS = 2.0


def _total(table: pd.DataFrame) -> pd.Series:
    return table.set_index("Trajectory Cluster").loc["Total"]


def _share(total: pd.Series, column: str) -> float:
    return 100.0 * float(total[column]) / float(total["Total Count"])


def paper_claims(new: pd.DataFrame, earlier: pd.DataFrame, truth: pd.DataFrame) -> pd.DataFrame:
    """Each of the paper's claims, checked on the paper's tables and on ours.

    Improvements compare Total-row shares (TTC: event counts); "comparable" means within
    :data:`COMPARABLE_POINTS` percentage points of the ground truth.
    """
    ours = {"new": _total(new), "earlier": _total(earlier), "truth": _total(truth)}
    paper = {k: _total(paper_table(d)) for k, d in
             (("new", "inttrajsim"), ("earlier", "earlier"), ("truth", "sumo"))}

    def value(totals, who, column):
        return float(totals[who][column]) if column == "TTC Events" else _share(totals[who], column)

    records = []
    for column in CLAIMED_IMPROVEMENTS:
        row = {"claim": f"IntTrajSim has fewer {column} than the earlier model", "metric": column}
        for side, totals in (("paper", paper), ("ours", ours)):
            a, b = value(totals, "new", column), value(totals, "earlier", column)
            row.update({f"{side}_inttrajsim": a, f"{side}_earlier": b, f"holds_{side}": a < b})
        records.append(row)
    for column in CLAIMED_COMPARABLE:
        row = {"claim": f"IntTrajSim is comparable to SUMO on {column}", "metric": column}
        for side, totals in (("paper", paper), ("ours", ours)):
            a, b = value(totals, "new", column), value(totals, "truth", column)
            row.update({f"{side}_inttrajsim": a, f"{side}_sumo": b,
                        f"holds_{side}": abs(a - b) <= COMPARABLE_POINTS})
        records.append(row)
    return pd.DataFrame.from_records(records)


def claims_in_words(claims: pd.DataFrame) -> str:
    """The claims table as sentences, numbers included (shares in %, TTC as event counts)."""
    lines = []
    for row in claims.itertuples():
        unit = "" if row.metric == "TTC Events" else "%"
        other = "earlier" if "earlier" in row.claim else "sumo"
        ours = f"{getattr(row, 'ours_inttrajsim'):.1f}{unit} vs {getattr(row, f'ours_{other}'):.1f}{unit}"
        paper = (f"{getattr(row, 'paper_inttrajsim'):.1f}{unit} vs "
                 f"{getattr(row, f'paper_{other}'):.1f}{unit}")
        verdict = "holds" if row.holds_ours else "does not hold"
        lines.append(f"- {row.claim}: {verdict} for us ({ours}); the paper: {paper}"
                     f" ({'holds' if row.holds_paper else 'does not hold'}).")
    return "\n".join(lines) + "\n"


def per_driver(folders: dict[str, Path], name: str) -> pd.DataFrame:
    """The one-row (or per-approach) table ``name`` (outcomes.csv, startup.csv) of each
    driver's evaluation folder, with a ``driver`` column first."""
    parts = [pd.read_csv(folder / name).assign(driver=driver)
             for driver, folder in folders.items() if (folder / name).exists()]
    table = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame({"driver": []})
    return table[["driver", *[c for c in table.columns if c != "driver"]]]


def startup_side_by_side(startup: pd.DataFrame) -> pd.DataFrame:
    """Median start-up time of the queue's first vehicle per approach (s), one column per
    driver, with the count that never started in brackets."""
    cell = startup.apply(lambda r: f"{r['median start-up (s)']:g} ({int(r['never started'])} "
                         f"of {int(r['green onsets with a queue'])} never)", axis=1)
    return (startup.assign(cell=cell).pivot(index="approach", columns="driver", values="cell")
            .reset_index())



def plain_markdown(table: pd.DataFrame) -> str:
    """Any table as a GitHub Markdown table, cells as they print."""
    lines = ["| " + " | ".join(map(str, table.columns)) + " |",
             "|" + "|".join("---" for _ in table.columns) + "|"]
    lines += ["| " + " | ".join(f"{v:g}" if isinstance(v, float) else str(v) for v in row)
              + " |" for row in table.itertuples(index=False)]
    return "\n".join(lines) + "\n"
