"""Training exemplars of a Recording: every (vehicle, t) with 20 past and 20 future steps.

The Recording's steps are its scenes: :func:`recording_exemplars` stacks all of them and runs
the one feature builder (:func:`.features.build_features`) on chunks of whole steps, so a
training sample is exactly what the closed loop will compute from live state. A vehicle's
positions come only from its own rows (the Recording's view), its signal link is tracked along
its track with :func:`.links.observed_links` and the carry rule of
:func:`.links.carry_links`, and the state strings come from the sidecar's signal timeline.

:func:`load_exemplars` builds this once per recording and caches it under
``$INTTRAJSIM_CACHE/features-<key>/`` (one ``.npy`` per array, plus ``meta.json``), keyed by the
parquet's sha256 (from the sidecar), the network hash and :data:`.features.FEATURE_VERSION`;
it is written into a temporary folder renamed into place, so a cache folder is always whole.
:func:`time_split` holds out the last part of the recording's time for validation.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np
import pandas as pd
from tqdm import tqdm

from .errors import InputError
from .fileio import build_cached, cache_dir, digest
from .features import (EXTRA_PAST, FEATURE_VERSION, FUTURE_STEPS, HEADING_MIN_STEP, N_FOES,
                       N_NEIGHBOURS, WINDOW, Approaching, FeatureMap, Features, Scene,
                       build_features, feature_shapes, future_targets)
from .intersection_map import IntersectionMap
from .links import LinkRule, observed_links
from .recording import Recording, check_data, read_metadata, read_recording, states_at
from .scenario import network_hash

#: Recording rows per builder call: whole steps, bounding the builder's temporaries (~0.5 GB).
CHUNK_ROWS = 100_000
#: Share of the recording's time (its end) held out for validation.
VAL_FRACTION = 0.1
_META = "meta.json"
#: Arrays stored beside the features: targets and where each exemplar comes from.
_EXTRA = {"future": ((FUTURE_STEPS, 2), np.float32), "step": ((), np.int64),
          "vehicle": ((), np.int32), "movement": ((), np.int64)}


@dataclass(frozen=True)
class ExemplarSet:
    """Feature arrays of E exemplars in time order, their targets and where they come from.

    ``arrays`` holds every :class:`.features.Features` array plus ``future`` (E, 20, 2),
    ``step`` (E,), ``vehicle`` (E,) (index into ``meta["vehicle_ids"]``) and ``movement``
    (E,) (movement code). ``meta``: feature version, parquet sha256, network hash, counts.
    """

    arrays: dict[str, np.ndarray]
    meta: dict

    def __len__(self) -> int:
        return len(self.arrays["step"])


def _track_offsets(vehicle: np.ndarray, step: np.ndarray, lags: np.ndarray) -> np.ndarray:
    """(n, len(lags)) bool: row r - lag is the same vehicle exactly lag steps earlier.

    Rows are sorted by vehicle then step; a negative lag looks ahead.
    """
    n = len(vehicle)
    out = np.zeros((n, len(lags)), dtype=bool)
    for k, lag in enumerate(lags):  # a loop over the window's lags, not over rows
        src = np.arange(n) - lag
        inside = (src >= 0) & (src < n)
        src = np.clip(src, 0, n - 1)
        out[:, k] = inside & (vehicle[src] == vehicle) & (step[src] == step - lag)
    return out


def _carry_forward(observed: np.ndarray, first_row: np.ndarray) -> np.ndarray:
    """Index of the last row at or before each row, within its vehicle, where ``observed``; -1."""
    idx = np.maximum.accumulate(np.where(observed, np.arange(len(observed)), -1))
    return np.where(idx >= first_row, idx, -1)


def recording_exemplars(recording: Recording, imap: IntersectionMap,
                        fmap: FeatureMap | None = None, progress: bool = False,
                        out: dict[str, np.ndarray] | None = None) -> ExemplarSet:
    """Every (vehicle, t) of a Recording table with a full history and a full future.

    ``out`` may hold preallocated arrays (e.g. memory-mapped files) of the right shapes;
    :func:`count_exemplars` tells how many rows they need.
    """
    frame = recording.frame
    fmap = fmap or FeatureMap.from_map(imap)
    vehicle, step, order, vehicle_ids = _tracks(frame)
    xy = frame[["x", "y"]].to_numpy(np.float64)[order]
    starts = np.flatnonzero(np.r_[True, vehicle[1:] != vehicle[:-1]])
    first_row = np.repeat(starts, np.diff(np.r_[starts, len(vehicle)]))

    # Movement per vehicle (constant along a track), then link tracking along each track.
    movement = imap.movement_code(frame["approach"].to_numpy()[order][starts],
                                  frame["maneuver"].to_numpy()[order][starts])[vehicle]
    lane_index = np.asarray(pd.Categorical(frame["lane_id"].to_numpy()[order],
                                           categories=imap.lane_ids).codes, dtype=np.int64)
    obs_link, on_exit = observed_links(LinkRule.from_map(imap), lane_index,
                                       frame["in_junction"].to_numpy(bool)[order], movement)
    last = _carry_forward(obs_link >= 0, first_row)
    link = np.where(last >= 0, obs_link[np.clip(last, 0, None)], -1)
    reached_exit = _carry_forward(on_exit, first_row) >= 0

    past_ok = _track_offsets(vehicle, step, np.arange(WINDOW - 1, -1, -1))  # lags 21..0
    is_exemplar = _is_exemplar(vehicle, step, past_ok)

    by_time = np.lexsort((vehicle, step))  # scenes in time order, exemplars numbered so
    n_ex = int(is_exemplar.sum())
    shapes = {**feature_shapes(), **_EXTRA}
    if out is None:
        out = {k: np.empty((n_ex, *shape), dtype=dt) for k, (shape, dt) in shapes.items()}
    timeline = recording.timeline
    far = _approaching_arrays(recording, imap)
    cuts = _step_chunks(step[by_time], CHUNK_ROWS)
    written = 0
    for lo, hi in tqdm(list(zip(cuts[:-1], cuts[1:])), desc="features", unit="chunk",
                       disable=not progress):
        rows = by_time[lo:hi]
        src = np.clip(rows[:, None] - np.arange(WINDOW - 1, -1, -1), 0, None)
        approaching = None
        if far is not None:  # the chunk's steps are one run of whole steps
            far_step, far_xy, far_speed, far_movement = far
            a = np.searchsorted(far_step, step[rows[0]], side="left")
            b = np.searchsorted(far_step, step[rows[-1]], side="right")
            approaching = Approaching(far_xy[a:b], far_speed[a:b], far_movement[a:b],
                                      states_at(timeline, far_step[a:b]), far_step[a:b])
        scene = Scene(positions=xy[src], valid=past_ok[rows], movement=movement[rows],
                      link=link[rows], reached_exit=reached_exit[rows],
                      signal=states_at(timeline, step[rows]), scene=step[rows],
                      approaching=approaching)
        actors = np.flatnonzero(is_exemplar[rows])
        feats = build_features(fmap, scene, actors)
        sl = slice(written, written + len(actors))
        for name in Features.names():
            out[name][sl] = getattr(feats, name)
        ex_rows = rows[actors]
        out["future"][sl] = future_targets(xy[ex_rows],
                                           xy[ex_rows[:, None] + np.arange(1, FUTURE_STEPS + 1)])
        out["step"][sl] = step[ex_rows]
        out["vehicle"][sl] = vehicle[ex_rows]
        out["movement"][sl] = movement[ex_rows]
        written += len(actors)
    meta_out = {"feature_version": FEATURE_VERSION,
                "parquet_sha256": recording.meta.get("parquet_sha256"),
                "approaching": far is not None,
                "network_hash": network_hash(), "rows": len(frame), "exemplars": n_ex,
                "vehicle_ids": [str(v) for v in vehicle_ids]}
    return ExemplarSet(out, meta_out)


def _approaching_arrays(recording: Recording, imap: IntersectionMap
                        ) -> tuple[np.ndarray, ...] | None:
    """The Recording's approaching vehicles in step order: step, position, speed, movement
    code; None where the Recording did not keep them."""
    table = recording.approaching
    if table is None:
        return None
    table = table.sort_values(["step", "vehicle_id"], kind="stable")
    return (table["step"].to_numpy(np.int64), table[["x", "y"]].to_numpy(np.float64),
            table["speed"].to_numpy(np.float64),
            imap.movement_code(table["approach"].to_numpy(), table["maneuver"].to_numpy()))


#: The vehicles whose logged futures an exemplar's contact is measured against
#: (:func:`.open_loop.logged_contact`): its neighbours, then its foes.
PARTNER_SLOTS = N_NEIGHBOURS + N_FOES
#: A partner is the exemplar of the same step within this distance (m, each axis) of where the
#: slot shows it: the features store both positions in float32, about 1e-5 m apart.
PARTNER_MATCH_M = 0.05


def partners_shown(arrays: dict[str, np.ndarray]) -> np.ndarray:
    """(E, 4) bool: which partner slots (neighbours, then foes) of each exemplar show a
    vehicle present now."""
    return np.concatenate([arrays["neighbour_mask"] & arrays["neighbour_step_mask"][:, :, -1],
                           arrays["foe_mask"] & arrays["foe_step_mask"][:, :, -1]], axis=1)


def partner_futures(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The logged futures of every exemplar's neighbours and foes, for
    :func:`.open_loop.logged_contact`: ``partner_future`` (E, 4, 20, 2) float32, each
    partner's next positions relative to the actor's current one (world axes);
    ``partner_heading`` (E, 4, 20, 2) float32, its unit heading at each (its step's direction
    where longer than :data:`.features.HEADING_MIN_STEP`, else the last one, starting from its
    own heading feature); ``partner_known`` (E, 4) bool. A partner is known where it is itself
    an exemplar of the same step (a vehicle that leaves within 2 s has no logged future here)."""
    relative = np.concatenate([arrays["neighbours"][:, :, -1, :2], arrays["foes"][:, :, -1, :2]],
                              axis=1).astype(np.float64)
    shown = partners_shown(arrays)
    step = np.asarray(arrays["step"])
    order = np.argsort(step, kind="stable")
    bounds = np.flatnonzero(np.r_[True, step[order][1:] != step[order][:-1], True])
    n = len(step)
    out = {"partner_future": np.zeros((n, PARTNER_SLOTS, FUTURE_STEPS, 2), np.float32),
           "partner_heading": np.zeros((n, PARTNER_SLOTS, FUTURE_STEPS, 2), np.float32),
           "partner_known": np.zeros((n, PARTNER_SLOTS), bool)}
    _match_partners(order, bounds, np.asarray(arrays["position"], np.float64), relative, shown,
                    np.asarray(arrays["future"], np.float64), out["partner_future"],
                    out["partner_heading"], out["partner_known"])
    return out


@numba.njit(cache=True)
def _match_partners(order, bounds, position, relative, shown, future, out_future, out_heading,
                    out_known) -> None:
    """:func:`partner_futures` for the exemplars of each step, ``order[bounds[g]:bounds[g +
    1]]``."""
    for g in range(len(bounds) - 1):
        group = order[bounds[g]:bounds[g + 1]]
        for a in group:
            for k in range(relative.shape[1]):
                if not shown[a, k]:
                    continue
                tx, ty = position[a, 0] + relative[a, k, 0], position[a, 1] + relative[a, k, 1]
                best, nearest = -1, PARTNER_MATCH_M
                for c in group:
                    gap = max(abs(position[c, 0] - tx), abs(position[c, 1] - ty))
                    if c != a and gap < nearest:
                        best, nearest = c, gap
                if best < 0:
                    continue
                out_known[a, k] = True
                hx, hy = position[best, 2], position[best, 3]
                px, py = 0.0, 0.0
                for t in range(future.shape[1]):
                    fx, fy = future[best, t, 0], future[best, t, 1]
                    length = np.hypot(fx - px, fy - py)
                    if length > HEADING_MIN_STEP:
                        hx, hy = (fx - px) / length, (fy - py) / length
                    out_future[a, k, t, 0] = relative[a, k, 0] + fx
                    out_future[a, k, t, 1] = relative[a, k, 1] + fy
                    out_heading[a, k, t, 0], out_heading[a, k, t, 1] = hx, hy
                    px, py = fx, fy


def _tracks(frame: pd.DataFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray, pd.Index]:
    """Vehicle codes and steps of ``frame``'s rows sorted by vehicle then step, the order, ids."""
    vcodes, vehicle_ids = pd.factorize(frame["vehicle_id"], sort=True)
    step = frame["step"].to_numpy(np.int64)
    order = np.lexsort((step, vcodes))
    return vcodes[order], step[order], order, vehicle_ids


def _is_exemplar(vehicle: np.ndarray, step: np.ndarray, past_ok: np.ndarray) -> np.ndarray:
    """Rows with a full history (20 positions, t included) and a full future (20 steps)."""
    future_ok = _track_offsets(vehicle, step, -np.arange(1, FUTURE_STEPS + 1))
    return past_ok[:, EXTRA_PAST:].all(axis=1) & future_ok.all(axis=1)


def count_exemplars(frame: pd.DataFrame) -> int:
    """How many exemplars :func:`recording_exemplars` makes of ``frame``."""
    vehicle, step, _, _ = _tracks(frame)
    past_ok = _track_offsets(vehicle, step, np.arange(WINDOW - 1, -1, -1))
    return int(_is_exemplar(vehicle, step, past_ok).sum())


def _step_chunks(sorted_steps: np.ndarray, rows: int) -> np.ndarray:
    """Cut points of ``sorted_steps`` into runs of whole steps of about ``rows`` rows each."""
    bounds = np.flatnonzero(np.r_[True, sorted_steps[1:] != sorted_steps[:-1], True])
    cuts = [0]
    for b in bounds[1:]:  # a loop over chunk boundaries (a few dozen), via the step starts
        if b - cuts[-1] >= rows or b == len(sorted_steps):
            cuts.append(int(b))
    return np.asarray(cuts if cuts[-1] == len(sorted_steps) else cuts + [len(sorted_steps)])


def _cache_key(parquet_sha256: str, approaching_sha256: str | None) -> str:
    key = digest(parquet_sha256, approaching_sha256 or "no approaching table", network_hash(),
                 str(FEATURE_VERSION))
    return f"features-v{FEATURE_VERSION}-{key}"


def _load_cached(folder: Path) -> ExemplarSet:
    meta = json.loads((folder / _META).read_text())
    shapes = {**feature_shapes(), **_EXTRA}
    arrays = {}
    for name, (shape, dtype) in shapes.items():
        arr = np.load(folder / f"{name}.npy")
        if arr.shape != (meta["exemplars"], *shape) or arr.dtype != dtype:
            raise ValueError(f"{name}.npy has shape {arr.shape} {arr.dtype}")
        arrays[name] = arr
    return ExemplarSet(arrays, meta)


def load_exemplars(rec_dir: str | Path, imap: IntersectionMap | None = None,
                   progress: bool = True) -> ExemplarSet:
    """The exemplars of the Recording in ``rec_dir``, from the cache or built (and cached) now."""
    meta = read_metadata(rec_dir)
    check_data(rec_dir, meta)  # cached features must never stand in for a damaged recording
    key = _cache_key(meta["parquet_sha256"], meta.get("approaching_sha256"))
    folder = cache_dir() / key
    if folder.exists():
        try:
            return _load_cached(folder)
        except (OSError, ValueError, KeyError, json.JSONDecodeError) as exc:
            print(f"feature cache {folder} is unreadable ({exc}): rebuilding it")
            shutil.rmtree(folder, ignore_errors=True)
    recording = read_recording(rec_dir, verify=False)  # checked above
    imap = imap or IntersectionMap()

    def build(tmp: Path) -> None:
        n_ex = count_exemplars(recording.frame)
        out = {k: np.lib.format.open_memmap(tmp / f"{k}.npy", mode="w+", dtype=dt,
                                            shape=(n_ex, *shape))
               for k, (shape, dt) in {**feature_shapes(), **_EXTRA}.items()}
        ex = recording_exemplars(recording, imap, progress=progress, out=out)
        for arr in out.values():
            arr.flush()
        (tmp / _META).write_text(json.dumps({**ex.meta, "recording": str(rec_dir)}))

    if len(recording.frame) == 0:
        raise InputError(f"recording {rec_dir} has no rows: regenerate it")
    return _load_cached(build_cached(key, build))


#: A stop-and-go recording's forced stop covers the exemplars from this many steps before
#: SUMO reports the vehicle standing at its stop (its braking towards the stop enters the 2 s
#: future) to this many steps before it moves off (the future is then the start from rest).
FORCED_LEAD_STEPS = 60
FORCED_KEEP_STEPS = 5


def forced_stop_exemplars(ex: ExemplarSet, meta: dict, rec_dir: str | Path) -> np.ndarray:
    """Mask (len(ex),) of the exemplars whose future is a forced stop (``vehicle.setStop`` of
    :class:`.groundtruth.RandomStops`), from the recording's sidecar ``meta``: nothing in a
    recording without random stops. Such a future (braking for no reason, then standing on a
    free road for 2-20 s) is no driving to learn; the start from rest after it is.
    """
    if not meta.get("random_stops"):
        return np.zeros(len(ex), dtype=bool)
    stops = meta.get("forced_stops")
    if stops is None:
        raise InputError(f"recording {rec_dir} has random stops but no record of when each "
                         f"vehicle stood (made before it was recorded): regenerate it with "
                         f"`inttrajsim generate --random-stops SHARE --force`, or train "
                         f"without --drop-forced-stops")
    index = {v: i for i, v in enumerate(ex.meta["vehicle_ids"])}
    never = 2**40  # a step no recording reaches
    first, last = np.full(len(index), never), np.full(len(index), -never)
    for vid, (a, b) in stops.items():
        if vid in index:
            first[index[vid]], last[index[vid]] = a, b
    vehicle, step = ex.arrays["vehicle"], ex.arrays["step"]
    return ((step >= first[vehicle] - FORCED_LEAD_STEPS)
            & (step < last[vehicle] - FORCED_KEEP_STEPS))


def time_split(steps: np.ndarray, val_fraction: float = VAL_FRACTION
               ) -> tuple[np.ndarray, np.ndarray]:
    """Indices of training and validation exemplars, split by time, not by random rows.

    Validation is every exemplar whose t lies in the last ``val_fraction`` of the recording's
    steps; training keeps only exemplars whose whole future ends before that, so no target of
    the training set is a position of the validation period.
    """
    lo, hi = int(steps.min()), int(steps.max())
    split = hi - val_fraction * (hi - lo)
    val = np.flatnonzero(steps >= split)
    train = np.flatnonzero(steps + FUTURE_STEPS < split)
    return train, val
