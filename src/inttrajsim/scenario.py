"""The scenario: network (compiled by netconvert), signal plan and demand (randomTrips.py).

Every artefact is built by the real SUMO tools of the ``eclipse-sumo`` package and cached in
a folder keyed by a hash of everything that goes into it, so a rerun costs nothing and a
change of any source, option or SUMO version rebuilds. Cache writes go to a temporary folder
that is renamed into place, so an interrupted build never leaves a half-written artefact.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import math
import os
import signal
import subprocess
import sys
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import sumo

from .constants import MAX_DURATION_S, MAX_PHASE_DURATION_S, STEP_LENGTH
from .errors import InputError
from .fileio import build_cached, digest
from .routes import RouteFile

#: Traffic-light id of the junction in the network sources.
TLS_ID = "C"
#: Options of netconvert (docs/DESIGN.md section 3): no U-turns, keep our coordinates (centre at 0, 0).
NETCONVERT_OPTIONS = ("--no-turnarounds", "--offset.disable-normalization")
#: randomTrips.py options of the paper (section V): strong preference for trips that start and
#: end on the map's fringe, binomially distributed departures.
RANDOM_TRIPS_OPTIONS = ("--fringe-factor", "10", "--binomial", "2", "--validate")
#: Mean seconds between departures, calibrated on our network: 4000 s bring about 1026 valid
#: vehicles (the paper's evaluation count), evenly over the nine movements. The paper's own
#: period of 0.5 s was for its network, whose randomTrips output differs.
DEMAND_PERIOD = 3.9
#: SUMO options of every run (docs/DESIGN.md sections 3 and 7). Continuous lane changes over 2 s
#: instead of a 3.2 m jump in one step; collisions and jams are reported, never teleported.
SUMO_OPTIONS = (
    "--step-length", str(STEP_LENGTH),
    "--lanechange.duration", "2",
    "--collision.action", "warn",
    "--time-to-teleport", "-1",
    "--no-step-log", "true",
    "--no-warnings", "true",
)
#: Signal-state characters SUMO accepts in a ``<phase state="...">``.
SIGNAL_CHARS = frozenset("rRyYgGsuoO")

#: The ``type`` values of a ``<tlLogic>`` that SUMO's simulation accepts.
TLS_TYPES = ("static", "actuated", "delay_based", "NEMA")

#: prctl option of Linux: a signal sent to this process when its parent dies.
_PR_SET_PDEATHSIG = 1

_NETWORK_SOURCES = ("intersection.nod.xml", "intersection.edg.xml", "intersection.con.xml")


def sumo_version() -> str:
    """Version of the installed eclipse-sumo package."""
    from importlib.metadata import version

    return version("eclipse-sumo")


def sumo_tool(name: str) -> Path:
    """Path of a SUMO binary (``netconvert``, ``sumo``) shipped by eclipse-sumo."""
    path = Path(sumo.SUMO_HOME) / "bin" / name
    if not path.exists():
        raise InputError(f"SUMO binary {name} not found at {path}: reinstall eclipse-sumo==1.28.0")
    return path


def _network_source_dir() -> Path:
    return Path(str(resources.files("inttrajsim") / "network"))


def network_hash() -> str:
    """Hash of the network sources, netconvert options and SUMO version."""
    src = _network_source_dir()
    return digest(*(src.joinpath(n).read_bytes() for n in _NETWORK_SOURCES),
                   *NETCONVERT_OPTIONS, sumo_version())


def compile_network() -> Path:
    """The compiled ``intersection.net.xml``, built by netconvert on first use."""
    src = _network_source_dir()

    def build(tmp: Path) -> None:
        cmd = [str(sumo_tool("netconvert")),
               "--node-files", str(src / _NETWORK_SOURCES[0]),
               "--edge-files", str(src / _NETWORK_SOURCES[1]),
               "--connection-files", str(src / _NETWORK_SOURCES[2]),
               *NETCONVERT_OPTIONS, "--output-file", str(tmp / "intersection.net.xml")]
        _run_tool(cmd, "netconvert")

    return build_cached(f"net-{network_hash()}", build) / "intersection.net.xml"


def die_with_parent() -> None:
    """In the child, before exec: the kernel kills it when its parent dies (even by SIGKILL),
    so a killed command never leaves randomTrips.py or netconvert running."""
    ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)


def _run_tool(cmd: list[str], name: str, cwd: Path | None = None) -> None:
    env = dict(os.environ, SUMO_HOME=sumo.SUMO_HOME)
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True,
                          preexec_fn=die_with_parent)
    if proc.returncode != 0:
        raise RuntimeError(f"{name} failed (exit {proc.returncode}):\n{proc.stderr[-2000:]}")


# --------------------------------------------------------------------------- signal plans


@dataclass(frozen=True)
class Phase:
    duration: float
    state: str
    name: str = ""


@dataclass(frozen=True)
class SignalPlan:
    """A SUMO ``<tlLogic>`` for junction ``C``, loaded from an additional file.

    ``state`` strings have one character per link index of the compiled network
    (see :attr:`inttrajsim.intersection_map.IntersectionMap.links` for what each index is).
    """

    name: str
    path: Path
    program_id: str
    type: str
    offset: float
    phases: tuple[Phase, ...]

    @property
    def cycle(self) -> float:
        return sum(p.duration for p in self.phases)

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.path.read_bytes()).hexdigest()

    def to_json(self) -> dict:
        shipped = self.path.parent == plans_dir()
        return {"name": self.name, "file": self.path.name if shipped else str(self.path),
                "sha256": self.sha256,
                "program_id": self.program_id, "type": self.type, "offset": self.offset,
                "cycle_s": self.cycle,
                "phases": [[p.duration, p.state, p.name] for p in self.phases]}


def plans_dir() -> Path:
    """Folder of the named plans shipped with the package (one additional file each)."""
    return _network_source_dir() / "plans"


def plan_names() -> list[str]:
    return sorted(p.name.removesuffix(".add.xml") for p in plans_dir().glob("*.add.xml"))


def load_plan(name_or_path: str | os.PathLike = "paper", n_links: int | None = None) -> SignalPlan:
    """Load and validate a signal plan: a shipped name (``paper``) or a path to an additional file.

    ``n_links`` is the number of signal links of the network; each phase state must have that
    many characters. Any defect raises :class:`InputError` naming it and the fix.
    """
    text = str(name_or_path)
    named = plans_dir() / f"{text}.add.xml"
    if named.exists():
        path, name = named, text
    elif Path(text).is_file():
        path, name = Path(text).resolve(), Path(text).name.removesuffix(".xml").removesuffix(".add")
    else:
        raise InputError(
            f"unknown signal plan {text!r}: use one of {', '.join(plan_names())} "
            f"or the path of a SUMO additional file with a <tlLogic id=\"{TLS_ID}\">")
    fix = f"fix {path} (a SUMO additional file with <tlLogic id=\"{TLS_ID}\"> and <phase> elements)"
    if "," in str(path):
        raise InputError(f"signal plan path {str(path)!r} has a comma, and SUMO splits its file "
                         f"lists on commas: copy or rename the file to a path without one")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise InputError(f"signal plan {path} is not well-formed XML ({exc}): {fix}") from None
    logics = list(root.iter("tlLogic"))
    others = sorted({str(e.get("id")) for e in logics} - {TLS_ID})
    if others:
        raise InputError(f"signal plan {path} has a <tlLogic> for {', '.join(others)}, but the "
                         f"network's only traffic light is {TLS_ID!r}: {fix}")
    if len(logics) != 1:
        raise InputError(f"signal plan {path} has {len(logics)} <tlLogic id=\"{TLS_ID}\"> "
                         f"elements, expected exactly one: {fix}")
    logic = logics[0]
    if logic not in list(root):
        raise InputError(f"signal plan {path}: its <tlLogic> is nested in another element; "
                         f"SUMO reads it only directly under <{root.tag}>: {fix}")
    kind = logic.get("type", "static")
    if kind not in TLS_TYPES:
        raise InputError(f"signal plan {path}: <tlLogic type={kind!r}> is not one of SUMO's "
                         f"types {', '.join(TLS_TYPES)}: {fix}")
    direct = logic.findall("phase")
    if len(list(root.iter("phase"))) != len(direct):
        raise InputError(f"signal plan {path} has a <phase> nested in another element; SUMO "
                         f"reads phases only directly under <tlLogic>: {fix}")
    phases = []
    for i, el in enumerate(direct):
        state = el.get("state", "")
        for attr in ("duration", "minDur", "maxDur"):
            if attr != "duration" and el.get(attr) is None:
                continue
            try:
                value = float(el.get(attr, ""))
            except ValueError:
                value = float("nan")
            if not (math.isfinite(value) and value > 0):
                raise InputError(f"signal plan {path}: phase {i} has {attr} {el.get(attr)!r}, "
                                 f"it must be a positive, finite number of seconds: {fix}")
            if not STEP_LENGTH <= value <= MAX_PHASE_DURATION_S:
                raise InputError(f"signal plan {path}: phase {i} has {attr} {el.get(attr)!r} "
                                 f"s, outside {STEP_LENGTH:g} s (one simulation step) to "
                                 f"{MAX_PHASE_DURATION_S:g} s: {fix}")
            if attr == "duration":
                duration = value
        bad = sorted(set(state) - SIGNAL_CHARS)
        if not state or bad:
            raise InputError(f"signal plan {path}: phase {i} state {state!r} has invalid "
                             f"characters {bad}; use SUMO's r y g G s u o O: {fix}")
        if n_links is not None and len(state) != n_links:
            raise InputError(f"signal plan {path}: phase {i} state {state!r} has {len(state)} "
                             f"characters but the network has {n_links} signal links: {fix}")
        phases.append(Phase(duration, state, el.get("name", "")))
    if not phases:
        raise InputError(f"signal plan {path} has no <phase> elements: {fix}")
    never = [i for i in range(len(phases[0].state))
             if all(p.state[i] not in "Gg" for p in phases)]
    if never:
        _warn_once(f"signal plan {path}: link {', '.join(map(str, never))} never gets a green "
                   f"(G or g) in any phase, so its vehicles wait for ever; give each movement "
                   f"a green unless that is the what-if")
    try:
        offset = float(logic.get("offset", "0"))
        if not math.isfinite(offset):
            raise ValueError
    except ValueError:
        raise InputError(f"signal plan {path}: offset {logic.get('offset')!r} is not a number: "
                         f"{fix}") from None
    return SignalPlan(name=name, path=path, program_id=logic.get("programID", ""),
                      type=kind, offset=offset, phases=tuple(phases))


_warned: set[str] = set()


def _warn_once(message: str) -> None:
    """One line on stderr, once per process and message: what SUMO runs but is likely wrong."""
    if message not in _warned:
        _warned.add(message)
        print(f"inttrajsim: warning: {message}", file=sys.stderr)


# --------------------------------------------------------------------------- demand


def demand_options(seed: int, duration: float) -> list[str]:
    """randomTrips.py arguments (besides files) of the demand for ``seed`` and ``duration``."""
    return [*RANDOM_TRIPS_OPTIONS, "--period", str(DEMAND_PERIOD), "--seed", str(seed),
            "--begin", "0", "--end", repr(float(duration)), "--prefix", "veh"]


def generate_demand(seed: int, duration: float) -> Path:
    """Route file of the demand departing in ``[0, duration)``, made by SUMO's randomTrips.py."""
    if not duration > 0:
        raise InputError(f"duration {duration!r} s is not positive: pass --duration > 0")
    net = compile_network()
    options = demand_options(seed, duration)
    script = Path(sumo.SUMO_HOME) / "tools" / "randomTrips.py"

    def build(tmp: Path) -> None:
        cmd = [sys.executable, str(script), "--net-file", str(net),
               "--output-trip-file", str(tmp / "trips.xml"),
               "--route-file", str(tmp / "routes.rou.xml"), *options]
        _run_tool(cmd, "randomTrips.py", cwd=tmp)
        (tmp / "demand.json").write_text(json.dumps({"options": options}, indent=1))

    key = f"demand-{digest(network_hash(), *options)}"
    return build_cached(key, build) / "routes.rou.xml"


@dataclass(frozen=True)
class Scenario:
    """What one SUMO run simulates: the signal plan, the demand seed and its horizon (s);
    ``routes``: a user's route file instead of the randomTrips.py demand (:mod:`.routes`);
    ``sumo_seed``: SUMO's own ``--seed`` (its drivers' speed factors, dawdling and other draws)
    where it is not the demand's seed: a repetition of one demand (:func:`repetition_seed`)."""

    plan: SignalPlan
    seed: int
    duration: float
    routes: RouteFile | None = None
    sumo_seed: int | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.duration) and 0 < self.duration <= MAX_DURATION_S):
            raise InputError(f"duration {self.duration!r} s is not a positive, finite number "
                             f"up to {MAX_DURATION_S:g} s: pass --duration > 0, at most "
                             f"{MAX_DURATION_S:g}")

    def sumo_command(self) -> list[str]:
        """The full command line of the SUMO run (binary first), building artefacts as needed."""
        return [str(sumo_tool("sumo")), "--net-file", str(compile_network()),
                "--route-files", (self.routes.path if self.routes else
                                  str(generate_demand(self.seed, self.duration))),
                "--additional-files", str(self.plan.path),
                "--seed", str(self.seed if self.sumo_seed is None else self.sumo_seed),
                *SUMO_OPTIONS]

    def to_json(self) -> dict:
        return {"network": "W University Ave @ NW 17th St (inttrajsim/network)",
                "network_hash": network_hash(), "sumo_version": sumo_version(),
                "plan": self.plan.to_json(), "seed": self.seed, "duration_s": self.duration,
                "demand": (self.routes.to_json() if self.routes else
                           {"tool": "randomTrips.py",
                            "options": demand_options(self.seed, self.duration)}),
                "sumo_options": list(SUMO_OPTIONS),
                **({"sumo_seed": self.sumo_seed} if self.sumo_seed is not None else {})}


def scenario_from_metadata(meta: dict) -> Scenario:
    """The Scenario a recording's sidecar describes, to rerun it (e.g. with SUMO's SSM device).

    The plan is found by name among the shipped plans or at its recorded path, and must have
    the recorded checksum.
    """
    info = meta["scenario"]["plan"]
    candidate = info["name"] if info["name"] in plan_names() else info["file"]
    plan = load_plan(candidate)
    if plan.sha256 != info["sha256"]:
        raise InputError(f"signal plan {candidate!r} has changed since the recording was made "
                         f"(checksum differs): regenerate the recording")
    return Scenario(plan, int(meta["scenario"]["seed"]), float(meta["scenario"]["duration_s"]),
                    sumo_seed=meta["scenario"].get("sumo_seed"))


def repetition_seed(seed: int, repetition: int) -> int | None:
    """SUMO's ``--seed`` for repetition ``repetition`` of the demand of ``seed``: None (the
    demand's own seed) for repetition 0, else a 31-bit number from the sha256 of both, so that
    no repetition shares SUMO's draws with another demand's run."""
    if repetition == 0:
        return None
    digest = hashlib.sha256(f"inttrajsim sumo seed {seed} repetition {repetition}".encode())
    return int.from_bytes(digest.digest()[:4], "big") & 0x7FFFFFFF
