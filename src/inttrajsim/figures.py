"""Figures of the paper and beyond, drawn from the project's own network, data and tables.

Every function draws on a matplotlib Axes (or makes its own figure) and returns the figure;
:func:`save` writes it atomically as PNG.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # figures are files; no display on these machines

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch, Polygon  # noqa: E402

from .constants import STEP_LENGTH  # noqa: E402
from .fileio import atomic_write  # noqa: E402
from .footprints import corners, footprint_headings, step_contacts  # noqa: E402
from .intersection_map import STUDY_HALF_WIDTH, IntersectionMap  # noqa: E402
from .metrics import METRIC_COLUMNS, rows_of  # noqa: E402
from .recording import Recording, states_at  # noqa: E402
from .registry import DRIVERS  # noqa: E402

SIGNAL_COLOURS = {"G": "#2ca02c", "g": "#98df8a", "y": "#ffbf00", "r": "#d62728"}
#: The drivers' colours (:mod:`.registry`) and the paper's bars.
DRIVER_COLOURS = {**{name: info.colour for name, info in DRIVERS.items()}, "paper": "#bbbbbb"}


def save(fig: plt.Figure, path: str | Path, dpi: int = 150) -> Path:
    """Write ``fig`` as PNG to ``path`` (atomically) and close it."""
    out = atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=dpi,
                                                     bbox_inches="tight"))
    plt.close(fig)
    return out


def _lane_polygon(points: np.ndarray, width: float) -> np.ndarray:
    d = np.gradient(points, axis=0)
    n = np.column_stack([-d[:, 1], d[:, 0]]) / np.linalg.norm(d, axis=1, keepdims=True)
    return np.vstack([points + n * width / 2, (points - n * width / 2)[::-1]])


def plot_map(imap: IntersectionMap, extent: float = 75.0, ax: plt.Axes | None = None,
             labels: bool = True) -> plt.Figure:
    """Fig. 3: the digital map, drawn from the compiled network: lanes, junction, stop lines,
    approach-lane labels, the study area and its exit boundaries."""
    fig, ax = (ax.figure, ax) if ax is not None else plt.subplots(figsize=(7, 7))
    for lane in imap.lanes.values():
        if lane.kind == "internal":
            continue
        ax.add_patch(Polygon(_lane_polygon(lane.centre_line.points, lane.width),
                             facecolor="#d9d9d9", edgecolor="white", lw=0.8))
    ax.add_patch(Polygon(imap.junction_polygon, facecolor="#bdbdbd", edgecolor="none"))
    for link in imap.links:
        for lane_id in link.via:
            pts = imap.lanes[lane_id].centre_line.points
            ax.plot(pts[:, 0], pts[:, 1], color="white", lw=0.8, alpha=0.9)
    for lane_id, ends in imap.stop_lines.items():
        ax.plot(ends[:, 0], ends[:, 1], color="#d62728", lw=2.5)
        lane = imap.lanes[lane_id]
        pts = lane.centre_line.points
        at = pts[-1] - 18.0 * (pts[-1] - pts[-2]) / np.linalg.norm(pts[-1] - pts[-2])
        if labels:
            ax.text(*at, lane.label, ha="center", va="center", fontsize=7, rotation=(
                90 if lane.label.startswith("NB") else 0), color="#08306b")
    for seg in imap.exit_boundaries.values():
        ax.plot(seg[:, 0], seg[:, 1], color="#1f77b4", lw=2.5)
    h = STUDY_HALF_WIDTH
    ax.plot([-h, h, h, -h, -h], [-h, -h, h, h, -h], ls="--", color="#1f77b4", lw=0.8)
    if labels:
        ax.text(-h + 1, h - 4, "study area (60 m)", color="#1f77b4", fontsize=8)
        for text, xy in (("W University Ave", (-extent + 2, 12)),
                         ("NW 17th St", (8, extent - 8))):
            ax.text(*xy, text, fontsize=9, style="italic")
    ax.set_xlim(-extent, extent)
    ax.set_ylim(-extent, extent)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, east)")
    ax.set_ylabel("y (m, north)")
    ax.set_title("W University Ave @ NW 17th St: the SUMO network (stop lines red, exits blue)")
    return fig


def _box(ax, xy, text, width=2.6, height=0.9, colour="#deebf7"):
    ax.add_patch(FancyBboxPatch((xy[0] - width / 2, xy[1] - height / 2), width, height,
                                boxstyle="round,pad=0.05", facecolor=colour, edgecolor="#3d3d3d"))
    ax.text(*xy, text, ha="center", va="center", fontsize=8, wrap=True)


def _arrow(ax, a, b, text=""):
    ax.add_patch(FancyArrowPatch(a, b, arrowstyle="-|>", mutation_scale=12, color="#3d3d3d"))
    if text:
        ax.text((a[0] + b[0]) / 2, (a[1] + b[1]) / 2 + 0.15, text, fontsize=7, ha="center")


def plot_data_flow() -> plt.Figure:
    """Fig. 1: the data flow of the project, simulation-in-the-loop in the lower row."""
    fig, ax = plt.subplots(figsize=(11, 4.2))
    top = [((1.5, 3), "scenario\nnetwork, signal plan,\ndemand (randomTrips)"),
           ((4.7, 3), "SUMO\nevery vehicle\ndriven by Krauss"),
           ((7.9, 3), "Recording\n(ground truth)"),
           ((11.1, 3), "features\n(one builder)"),
           ((14.3, 3), "train\nCVAE")]
    bottom = [((14.3, 0.8), "checkpoint"),
              ((11.1, 0.8), "driver: next position\nof all driven vehicles\n(one batch per step)"),
              ((7.9, 0.8), "SUMO inserts demand,\nruns the signal;\nmoveToXY(keepRoute=2)"),
              ((4.7, 0.8), "Recording\n(rollout)"),
              ((1.5, 0.8), "metrics per cluster\n-> Tables I-III")]
    for xy, text in top:
        _box(ax, xy, text)
    for xy, text in bottom:
        _box(ax, xy, text, colour="#fee6ce")
    for (a, _), (b, _) in zip(top, top[1:]):
        _arrow(ax, (a[0] + 1.35, a[1]), (b[0] - 1.35, b[1]))
    _arrow(ax, (14.3, 2.5), (14.3, 1.3))
    for k, ((a, _), (b, _)) in enumerate(zip(bottom, bottom[1:])):
        if k != 1:  # driver <-> SUMO is the loop itself, drawn below
            _arrow(ax, (a[0] - 1.35, a[1]), (b[0] + 1.35, b[1]))
    _arrow(ax, (9.25, 1.05), (9.75, 1.05))
    _arrow(ax, (9.75, 0.55), (9.25, 0.55))
    ax.text(9.5, 1.55, "scene", ha="center", fontsize=7)
    ax.text(9.5, -0.05, "next positions", ha="center", fontsize=7)
    _arrow(ax, (7.9, 2.5), (1.9, 1.3), "")
    ax.text(8.0, -0.45, "simulation-in-the-loop: SUMO drives each vehicle for its first 20 steps "
            "in the study area, then the driver", ha="center", fontsize=8, style="italic")
    ax.set_xlim(0, 15.8)
    ax.set_ylim(-0.7, 3.7)
    ax.axis("off")
    return fig


def plot_architecture() -> plt.Figure:
    """Fig. 2: the IntTrajSim CVAE (docs/DESIGN.md section 6)."""
    fig, ax = plt.subplots(figsize=(11, 4.8))
    inputs = [((1.4, 4.0), "actor history\n20 x (x,y,vx,vy,ax,ay)", "LSTM 128"),
              ((1.4, 2.9), "2 neighbours ahead\nhistories", "LSTM 128 (shared)"),
              ((1.4, 1.8), "2 route polylines\n3 vectors of 4 m", "LSTM 128"),
              ((1.4, 0.7), "stop line ends +\none-hot r/y/g/G", "MLP 128")]
    for xy, text, enc in inputs:
        _box(ax, xy, text, width=2.4, height=0.8)
        _box(ax, (4.3, xy[1]), enc, width=2.0, height=0.6, colour="#e5f5e0")
        _arrow(ax, (xy[0] + 1.25, xy[1]), (3.25, xy[1]))
    _box(ax, (7.1, 2.35), "multi-head attention\n4 heads, d = 128\nQ = history,\n"
         "K, V = neighbours,\npolylines, signal\n(masked)", width=2.3, height=2.3,
         colour="#efedf5")
    for _, (xy, _, _) in enumerate(inputs):
        _arrow(ax, (5.35, xy[1]), (5.9, 2.35 + (xy[1] - 2.35) * 0.4))
    _box(ax, (9.6, 2.35), "h_enc =\nh_hist + MHA", width=1.7, height=0.9)
    _arrow(ax, (8.3, 2.35), (8.7, 2.35))
    _box(ax, (9.6, 4.1), "future (training):\nBi-LSTM", width=1.9, height=0.8, colour="#fee6ce")
    _box(ax, (11.9, 3.3), "posterior q(z|x,y)\nprior p(z|x)\n|Z| = 25", width=2.0, height=1.0)
    _arrow(ax, (10.45, 2.6), (10.9, 3.1))
    _arrow(ax, (10.55, 4.1), (10.9, 3.5))
    _box(ax, (11.9, 1.3), "GRU decoder 128\n[y_t-1, z, h_enc]\n20 steps", width=2.0, height=1.0)
    _arrow(ax, (11.9, 2.8), (11.9, 1.8), "z")
    _arrow(ax, (10.45, 2.1), (10.9, 1.5))
    _box(ax, (14.3, 1.3), "bivariate Gaussian\nper step and mode:\n25-component GMM",
         width=2.2, height=1.0, colour="#e5f5e0")
    _arrow(ax, (12.9, 1.3), (13.2, 1.3))
    ax.text(7.7, -0.1, "loss: E_q[log p(y|x,z)] - beta KL(q || p), beta annealed; the earlier "
            "model replaces attention by summed neighbour LSTMs, a position/heading MLP and the "
            "one-hot signal, without polylines", ha="center", fontsize=7.5, style="italic")
    ax.set_xlim(0, 15.6)
    ax.set_ylim(-0.4, 4.7)
    ax.axis("off")
    return fig


def plot_time_space(recording: Recording, imap: IntersectionMap, approach: str,
                    window_s: tuple[float, float] = (600.0, 900.0), ax: plt.Axes | None = None
                    ) -> plt.Figure:
    """Distance to the stop line against time for one approach's vehicles, over the signal
    state of its through movement (bands along the stop line)."""
    fig, ax = (ax.figure, ax) if ax is not None else plt.subplots(figsize=(10, 4))
    rows = rows_of(recording, imap)
    along = np.full(len(rows.frame), np.nan)  # arc length along the route past the stop line
    xy = rows.frame[["x", "y"]].to_numpy()
    for k, link in enumerate(imap.links):
        sel_rows = rows.link == k
        stop = imap.lanes[link.from_lane].centre_line.length
        along[sel_rows] = link.centre_line.project(xy[sel_rows]).s - stop
    f = rows.frame.assign(along=along)
    sel = f[(f["approach"] == approach) & f["time"].between(*window_s)]
    for (_, maneuver), g in sel.groupby(["vehicle_id", "maneuver"]):
        ax.plot(g["time"], g["along"], lw=0.7,
                color={"L": "#1f77b4", "T": "#444444", "R": "#ff7f0e"}[maneuver])
    link = imap.movements[(approach, "T")][0]
    steps = np.arange(int(window_s[0] * 10), int(window_s[1] * 10))
    states = states_at(recording.timeline, steps)[:, link]
    change = np.r_[0, np.flatnonzero(states[1:] != states[:-1]) + 1, len(steps)]
    for a, b in zip(change[:-1], change[1:]):
        ax.axhspan(-1.0, 1.0, xmin=(steps[a] / 10 - window_s[0]) / (window_s[1] - window_s[0]),
                   xmax=(steps[b - 1] / 10 - window_s[0]) / (window_s[1] - window_s[0]),
                   color=SIGNAL_COLOURS.get(states[a], "#999999"))
    ax.set_xlim(*window_s)
    ax.set_ylim(-55, 50)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("distance along the route past the stop line (m)")
    ax.set_title(f"{approach} approach, {recording.meta.get('driver', '')}: L blue, T grey, R orange; "
                 f"band = signal of the {approach} through movement")
    return fig


def plot_distributions(dists: dict[str, pd.DataFrame], quantity: str, group: str = "all",
                       ax: plt.Axes | None = None) -> plt.Figure:
    """Normalised fixed-bin histograms of one quantity, one step line per driver."""
    fig, ax = (ax.figure, ax) if ax is not None else plt.subplots(figsize=(6, 3.5))
    for name, d in dists.items():
        h = d[(d["quantity"] == quantity) & (d["group"] == group)]
        p = h["count"].to_numpy() / max(h["count"].sum(), 1)
        ax.step(h["bin_lo"], p, where="post", label=name, color=DRIVER_COLOURS.get(name))
    ax.set_xlabel(quantity)
    ax.set_ylabel("share")
    ax.set_yscale("log")
    ax.legend(fontsize=8)
    ax.set_title(f"{quantity} ({group})")
    return fig


def plot_metric_comparison(totals: dict[str, pd.Series]) -> plt.Figure:
    """Grouped bars: the Total row's share (%) of each metric, one bar per table."""
    fig, ax = plt.subplots(figsize=(10, 3.8))
    names = list(totals)
    width = 0.8 / max(len(names), 1)
    x = np.arange(len(METRIC_COLUMNS))
    for k, name in enumerate(names):
        total = totals[name]
        share = [100.0 * total[c] / total["Total Count"] for c in METRIC_COLUMNS]
        paper = name.startswith("paper ")  # the paper's numbers: the driver's colour, hatched
        ax.bar(x + (k - (len(names) - 1) / 2) * width, share, width, label=name,
               color=DRIVER_COLOURS.get(name.removeprefix("paper ")), alpha=0.45 if paper else 1.0,
               hatch="//" if paper else None, edgecolor="white" if paper else None)
    ax.set_xticks(x, [c.replace(" ", "\n", 1) for c in METRIC_COLUMNS], fontsize=8)
    ax.set_ylabel("vehicles (%)")
    ax.legend(fontsize=8)
    ax.set_title("Metrics of the three tables (Total row)")
    return fig


def plot_sample_rollouts(imap: IntersectionMap, frames: dict[str, pd.DataFrame],
                         clusters: list[str], vehicles: dict[str, pd.DataFrame],
                         per_cluster: int = 3, seed: int = 0) -> plt.Figure:
    """Trajectories of a few vehicles per cluster, each driver beside the ground truth."""
    fig, axes = plt.subplots(1, len(clusters), figsize=(4 * len(clusters), 4), squeeze=False)
    rng = np.random.default_rng(seed)
    for ax, cluster in zip(axes[0], clusters):
        plot_map(imap, extent=62.0, ax=ax, labels=False)
        ax.set_title(cluster, fontsize=9)
        for name, frame in frames.items():
            v = vehicles[name]
            ids = v.loc[v["cluster"] == cluster, "vehicle_id"].to_numpy()
            for vid in rng.choice(ids, size=min(per_cluster, len(ids)), replace=False):
                g = frame[frame["vehicle_id"] == vid]
                ax.plot(g["x"], g["y"], lw=1.0, color=DRIVER_COLOURS.get(name), label=name)
        handles, labels = ax.get_legend_handles_labels()
        unique = dict(zip(labels, handles))
        ax.legend(unique.values(), unique.keys(), fontsize=7, loc="lower left")
        ax.set_xlabel("")
        ax.set_ylabel("")
    return fig


#: Colours of the ways a vehicle can leave (outcomes.EXIT_KINDS) in the failure figure.
EXIT_COLOURS = {"back_across_entry": "#d62728", "other_boundary": "#9467bd",
                "off_map": "#8c564b", "lifetime_cap": "#e377c2", "invalid_prediction": "#7f7f7f"}


def plot_failures(imap: IntersectionMap, frames: dict[str, pd.DataFrame],
                  vehicles: dict[str, pd.DataFrame], per_kind: int = 6, seed: int = 0
                  ) -> plt.Figure:
    """Per driver, the tracks of a few vehicles of every failed way of leaving (back across
    their entry, across another boundary, off the map, lifetime cap), and how many there were."""
    fig, axes = plt.subplots(1, len(frames), figsize=(4.2 * len(frames), 4.4), squeeze=False)
    rng = np.random.default_rng(seed)
    for ax, (name, frame) in zip(axes[0], frames.items()):
        plot_map(imap, extent=62.0, ax=ax, labels=False)
        v = vehicles[name]
        counts = []
        for kind, colour in reversed(EXIT_COLOURS.items()):  # backward exits drawn on top
            ids = v.loc[v["exit"] == kind, "vehicle_id"].to_numpy()
            if len(ids):
                counts.append(f"{kind.replace('_', ' ')}: {len(ids)}")
            for k, vid in enumerate(rng.choice(ids, size=min(per_kind, len(ids)), replace=False)):
                g = frame[frame["vehicle_id"] == vid]
                ax.plot(g["x"], g["y"], lw=1.0, color=colour, label=kind if k == 0 else None)
                ax.plot(g["x"].iloc[-1], g["y"].iloc[-1], "x", ms=4, color=colour)
        ax.set_title(f"{name} ({len(v)} vehicles)", fontsize=9)
        ax.text(0.02, 0.98, "\n".join(reversed(counts)) or "no failure", transform=ax.transAxes,
                va="top", fontsize=7, bbox={"facecolor": "white", "alpha": 0.8, "lw": 0})
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="lower left")
        ax.set_xlabel("")
        ax.set_ylabel("")
    return fig


def _colour(label: str) -> str:
    """A driver label's colour: its model's, darker for another recipe of it."""
    base = label.split("-")[0] if label not in DRIVER_COLOURS else label
    colour = DRIVER_COLOURS.get(base, "#17becf")
    if label != base:
        rgb = np.array(matplotlib.colors.to_rgb(colour)) * 0.55
        return matplotlib.colors.to_hex(rgb)
    return colour


def plot_interval_comparison(cells: pd.DataFrame, metrics: list[str], title: str = ""
                             ) -> plt.Figure:
    """Bars of the mean over seeds with 95 % interval whiskers, one group per metric, one bar
    per driver label: ``cells`` from :func:`.intervals.seed_intervals` (label, metric, mean,
    low, high, seeds)."""
    labels = list(dict.fromkeys(cells["label"]))
    fig, axes = plt.subplots(1, len(metrics), figsize=(2.3 * len(metrics) + 1, 3.6))
    axes = np.atleast_1d(axes)
    for ax, metric in zip(axes, metrics):
        part = cells[cells["metric"] == metric].set_index("label")
        for i, label in enumerate(labels):
            if label not in part.index:
                continue
            row = part.loc[label]
            err = [[row["mean"] - row["low"]], [row["high"] - row["mean"]]]
            ax.bar(i, row["mean"], color=_colour(label),
                   yerr=err if np.isfinite(row["low"]) else None, capsize=3, label=label)
        ax.set_title(metric, fontsize=8)
        ax.set_xticks([])
    seeds = int(cells["seeds"].max()) if len(cells) else 0
    axes[0].legend(fontsize=7, loc="upper left")
    fig.suptitle(title or f"Mean over {seeds} evaluation seeds, 95 % t intervals", fontsize=9)
    fig.tight_layout()
    return fig


def plot_plan_measures(cells: pd.DataFrame, measures: list[str]) -> plt.Figure:
    """Per measure, per plan: each driver's mean over seeds with its 95 % interval, SUMO's
    beside the learned ones (``cells`` from :func:`.what_if.measure_intervals`)."""
    labels = list(dict.fromkeys(cells["label"]))
    plans = list(dict.fromkeys(cells["plan"]))
    fig, axes = plt.subplots(1, len(measures), figsize=(3.2 * len(measures), 3.4))
    axes = np.atleast_1d(axes)
    width = 0.8 / max(len(labels), 1)
    for ax, measure in zip(axes, measures):
        part = cells[cells["measure"] == measure].set_index(["label", "plan"])
        for j, label in enumerate(labels):
            for i, plan in enumerate(plans):
                if (label, plan) not in part.index:
                    continue
                row = part.loc[(label, plan)]
                err = ([[row["mean"] - row["low"]], [row["high"] - row["mean"]]]
                       if np.isfinite(row["low"]) else None)
                ax.bar(i + (j - (len(labels) - 1) / 2) * width, row["mean"], width,
                       color=_colour(label), yerr=err, capsize=2,
                       label=label if i == 0 else None)
        ax.set_xticks(range(len(plans)), plans, fontsize=7)
        ax.set_title(measure, fontsize=8)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    return fig


#: Replay: the outline of a vehicle whose footprint overlaps another's at that step.
CONTACT_COLOUR = "#ff0000"
#: Replay: vehicles driven by SUMO at that step (``controller`` "sumo"); the others take the
#: learned driver's colour.
SUMO_VEHICLE_COLOUR = "#636363"


def _replay_boxes(frame: pd.DataFrame, imap: IntersectionMap, steps: np.ndarray
                  ) -> tuple[dict[int, np.ndarray], np.ndarray, np.ndarray, np.ndarray]:
    """The replay's vehicles at ``steps``: row indices per step, each row's footprint corners
    (n, 4, 2; :mod:`.footprints`, standing cars aligned with their lane), whether it overlaps
    another vehicle at that step, and whether SUMO drives it."""
    sub = frame[frame["step"].isin(steps)].reset_index(drop=True)
    heading = footprint_headings(sub, imap)
    boxes = corners(sub["x"].to_numpy(), sub["y"].to_numpy(), heading)
    contacts = step_contacts(sub, imap)
    hit = np.zeros(len(sub), dtype=bool)
    hit[contacts["row_a"].to_numpy()] = True
    hit[contacts["row_b"].to_numpy()] = True
    by_step = {int(k): np.asarray(v) for k, v in sub.groupby("step").indices.items()}
    return by_step, boxes, hit, sub["controller"].to_numpy() == "sumo"


def _write_mp4(frames, size: tuple[int, int], fps: int, tmp: Path) -> None:
    """Encode RGB frames (bytes of ``size``, both even) as H.264 MP4 with the ffmpeg binary
    of the ``imageio-ffmpeg`` wheel."""
    import imageio_ffmpeg

    writer = imageio_ffmpeg.write_frames(
        str(tmp), size, fps=fps, codec="libx264", pix_fmt_out="yuv420p", macro_block_size=1,
        quality=8, output_params=["-f", "mp4", "-movflags", "+faststart"])
    writer.send(None)
    for frame in frames:
        writer.send(frame)
    writer.close()


def animate_replay(imap: IntersectionMap, recordings: dict[str, Recording],
                   path: str | Path, start_s: float, duration_s: float = 60.0,
                   fps: int = 10, mp4_path: str | Path | None = None) -> Path:
    """An animated GIF, and the same frames as an MP4, of rollouts of one demand side by side
    (e.g. SUMO's ground truth and a learned driver): ``recordings`` maps a panel title to a
    Recording. Each vehicle is its footprint, a 5 m x 1.8 m rectangle behind its front bumper
    along its heading (aligned with its lane while it stands outside the junction:
    :mod:`.footprints`), filled by who drives it at that step (SUMO grey, the driver blue) and
    outlined red while it overlaps another vehicle's; each signal link's head is a square at
    its stop line in its state's colour. One frame per 1/fps s of simulated time (every 10
    steps at fps 10: real time). The MP4 goes to ``mp4_path``, by default beside the GIF with
    the suffix ``.mp4``; both are written atomically. Returns the GIF's path."""
    from matplotlib.collections import PolyCollection
    from PIL import Image

    path = Path(path)
    mp4 = Path(mp4_path) if mp4_path is not None else path.with_suffix(".mp4")
    first = int(round(start_s / STEP_LENGTH))
    stride = max(1, int(round(1.0 / (fps * STEP_LENGTH))))
    steps = np.arange(first, first + int(round(duration_s / STEP_LENGTH)), stride)
    fig, axes = plt.subplots(1, len(recordings), figsize=(4.6 * len(recordings), 4.8),
                             squeeze=False)
    # Each link's head on its approach lane's stop line, the lane's links side by side.
    heads = []
    for link in imap.links:
        ends = imap.stop_lines[link.from_lane]
        siblings = [k.index for k in imap.links if k.from_lane == link.from_lane]
        share = (siblings.index(link.index) + 1) / (len(siblings) + 1)
        heads.append(ends[0] + share * (ends[1] - ends[0]))
    heads = np.array(heads)
    driver_colour = DRIVER_COLOURS["inttrajsim"]
    panels = []
    for ax, (title, recording) in zip(axes[0], recordings.items()):
        plot_map(imap, extent=62.0, ax=ax, labels=False)
        ax.set_xlabel("")
        ax.set_ylabel("")
        states = states_at(recording.timeline, steps)
        vehicles = PolyCollection([], zorder=5)
        ax.add_collection(vehicles)
        lights = ax.scatter(heads[:, 0], heads[:, 1], s=30, marker="s", zorder=6,
                            edgecolors="black", linewidths=0.4)
        label = ax.set_title(title, fontsize=9)
        panels.append((_replay_boxes(recording.frame, imap, steps), states, vehicles, lights,
                       label, title))

    def draw(k: int) -> Image.Image:
        for (by_step, boxes, hit, sumo), states, vehicles, lights, label, title in panels:
            rows = by_step.get(int(steps[k]), np.zeros(0, dtype=np.int64))
            vehicles.set_verts(list(boxes[rows]))
            vehicles.set_facecolor(np.where(sumo[rows], SUMO_VEHICLE_COLOUR, driver_colour))
            vehicles.set_edgecolor(np.where(hit[rows], CONTACT_COLOUR, "black"))
            vehicles.set_linewidth(np.where(hit[rows], 1.6, 0.3))
            lights.set_color([SIGNAL_COLOURS.get(c, "#000000") for c in states[k]])
            label.set_text(f"{title}  t = {steps[k] * STEP_LENGTH:.1f} s")
        fig.canvas.draw()
        return Image.frombuffer("RGBA", fig.canvas.get_width_height(),
                                fig.canvas.buffer_rgba()).convert("RGB")

    fig.subplots_adjust(bottom=0.16)
    fig.text(0.5, 0.01, "boxes: vehicles, 5 m x 1.8 m (lane-aligned when standing),\n"
             "driven by SUMO (grey) or by the driver (blue);\n"
             "red outline: footprints overlap; squares: signal heads", ha="center", fontsize=7)
    width, height = fig.canvas.get_width_height()
    size = (width + width % 2, height + height % 2)  # H.264's 4:2:0 needs even sides
    images: list[Image.Image] = []

    def frames():
        for k in range(len(steps)):
            rgb = draw(k)
            images.append(rgb.quantize(64))
            padded = Image.new("RGB", size, "white")
            padded.paste(rgb)
            yield padded.tobytes()

    try:
        # The MP4 streams the frames as they are drawn; the GIF gets the same frames after.
        atomic_write(mp4, lambda tmp: _write_mp4(frames(), size, fps, tmp))
    finally:
        plt.close(fig)
    # Pillow writes the GIF (matplotlib's PillowWriter picks the format from the file name,
    # which the atomic writer's temporary name does not have).
    return atomic_write(path, lambda tmp: images[0].save(
        tmp, format="GIF", save_all=True, append_images=images[1:], duration=1000 // fps,
        loop=0))
