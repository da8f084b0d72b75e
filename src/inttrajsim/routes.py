"""A user's own traffic: a SUMO route file on the map's edges, checked before SUMO starts.

`inttrajsim simulate --routes FILE.rou.xml` runs the file's vehicles, trips and flows instead
of the scale's randomTrips.py demand. Every edge it names must be one of the map's (read with
sumolib from the compiled network), every vehicle's route one the file defines (or an inline
``<route>``), every vehicle type one it defines or one of SUMO's default types; anything else
is one :class:`.errors.InputError` naming the element and the fix.
"""

from __future__ import annotations

import hashlib
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

#: SUMO's built-in vehicle types, usable without a ``<vType>``.
DEFAULT_TYPES = frozenset({"DEFAULT_VEHTYPE", "DEFAULT_PEDTYPE", "DEFAULT_BIKETYPE",
                           "DEFAULT_CONTAINERTYPE", "DEFAULT_TAXITYPE", "DEFAULT_RAILTYPE"})
#: Elements that put traffic on the map (persons and containers are not simulated here).
_TRAFFIC = ("vehicle", "trip", "flow")


@dataclass(frozen=True)
class RouteFile:
    """A checked route file: its path, checksum and last departure (s)."""

    path: str
    sha256: str
    last_depart: float

    def to_json(self) -> dict:
        return {"tool": "route file", "file": self.path, "sha256": self.sha256}


def _edges(element: ET.Element) -> list[str]:
    names = (element.get("edges") or "").split()
    names += [element.get(k) for k in ("from", "to") if element.get(k)]
    return names + (element.get("via") or "").split()


def _reachable(start: str, links: dict[str, set[str]]) -> set[str]:
    seen, todo = {start}, [start]
    while todo:
        for nxt in links.get(todo.pop(), ()):
            if nxt not in seen:
                seen.add(nxt)
                todo.append(nxt)
    return seen


def check_routes(path: str | Path, map_edges: dict[str, set[str]]) -> RouteFile:
    """The route file at ``path``, checked against the map: ``map_edges`` maps each edge to
    the edges a vehicle may drive onto from it (:func:`network_edges`)."""
    from .errors import InputError

    path = Path(path)
    if not path.is_file():
        raise InputError(f"no route file at {path}: pass the path of a SUMO .rou.xml")
    if "," in str(path):
        raise InputError(f"route file path {path} has a comma, which SUMO reads as a list of "
                         f"files: rename or move it")
    data = path.read_bytes()
    if b"<!ENTITY" in data or b"<!DOCTYPE" in data:
        raise InputError(f"route file {path} declares a DOCTYPE or entities: remove them")
    try:
        root = ET.fromstring(data)
    except ET.ParseError as exc:
        raise InputError(f"route file {path} is not well-formed XML ({exc}): fix it") from None
    if root.tag != "routes":
        raise InputError(f"route file {path} has root <{root.tag}>, not <routes>: pass a SUMO "
                         f"route file")
    types = {t.get("id") for t in root.iter("vType")} | DEFAULT_TYPES
    routes = {r.get("id") for r in root.findall("route")}
    departs, ids, previous, top = [], set(), None, {id(e) for e in root}
    for element in root.iter():
        if element.tag in ("route", *_TRAFFIC):
            name = f"<{element.tag} id={element.get('id')!r}>"
            unknown = [e for e in _edges(element) if e not in map_edges]
            if unknown:
                raise InputError(f"route file {path}: {name} names edge {unknown[0]!r}, not on "
                                 f"the map (its edges: {', '.join(sorted(map_edges))})")
            edges = (element.get("edges") or "").split()
            for a, b in zip(edges, edges[1:]):
                if b not in map_edges[a]:
                    raise InputError(f"route file {path}: {name} drives from {a} onto {b}, "
                                     f"which the map does not connect: from {a} a vehicle may "
                                     f"take {', '.join(sorted(map_edges[a])) or 'no edge'}")
            ends = [element.get("from"), *(element.get("via") or "").split(), element.get("to")]
            ends = [e for e in ends if e]
            for a, b in zip(ends, ends[1:]):
                if b not in _reachable(a, map_edges):
                    raise InputError(f"route file {path}: {name} goes from {a} to {b}, which "
                                     f"no route on the map connects")
        if element.tag not in _TRAFFIC:
            continue
        name = f"<{element.tag} id={element.get('id')!r}>"
        if element.get("type", "DEFAULT_VEHTYPE") not in types:
            raise InputError(f"route file {path}: {name} has vehicle type "
                             f"{element.get('type')!r}, which the file does not define: add a "
                             f"<vType> or use DEFAULT_VEHTYPE")
        route = element.get("route")
        if route is not None and route not in routes:
            raise InputError(f"route file {path}: {name} uses route {route!r}, which the file "
                             f"does not define: add a <route id={route!r} edges=...>")
        if route is None and element.find("route") is None and not element.get("from"):
            raise InputError(f"route file {path}: {name} has no route, inline route or from/to "
                             f"edges: give it one")
        for key in ("depart", "begin", "end"):
            value = element.get(key)
            if value is None:
                continue
            try:
                seconds = float(value)
            except ValueError:
                raise InputError(f"route file {path}: {name} has {key}={value!r}, not a time in "
                                 f"seconds: use a number") from None
            if not math.isfinite(seconds) or seconds < 0:
                raise InputError(f"route file {path}: {name} has {key}={value!r}: use a "
                                 f"non-negative number of seconds")
            departs.append(seconds)
        _check_flow(element, name, path)
        if element.get("id") in ids:
            raise InputError(f"route file {path}: id {element.get('id')!r} twice: give each "
                             f"<vehicle>, <trip> and <flow> its own id")
        ids.add(element.get("id"))
        if id(element) in top:  # SUMO reads the file in order and drops an earlier departure
            first = float(element.get("begin" if element.tag == "flow" else "depart") or 0)
            if previous is not None and first < previous[1]:
                raise InputError(f"route file {path}: {name} departs at {first:g} s, before "
                                 f"{previous[0]} at {previous[1]:g} s above it (SUMO would "
                                 f"drop it): sort the file by departure time")
            previous = (name, first)
    if all(next(root.iter(tag), None) is None for tag in _TRAFFIC):
        raise InputError(f"route file {path} has no <vehicle>, <trip> or <flow>: nothing to "
                         f"simulate")
    return RouteFile(str(path.resolve()), hashlib.sha256(data).hexdigest(),
                     max(departs, default=0.0))


#: A flow's rates: one is needed; SUMO refuses a non-positive one (and probability above 1).
_FLOW_RATES = ("vehsPerHour", "period", "probability", "number")


def _check_flow(element: ET.Element, name: str, path: Path) -> None:
    """:class:`InputError` unless the ``<flow>`` ``element`` has a rate SUMO accepts."""
    from .errors import InputError

    if element.tag != "flow":
        return
    given = [k for k in _FLOW_RATES if element.get(k) is not None]
    if not given:
        raise InputError(f"route file {path}: {name} has no {', '.join(_FLOW_RATES[:-1])} or "
                         f"number: give it one")
    for key in given:
        value = element.get(key)
        if key == "period" and value.startswith("exp("):
            continue  # SUMO's Poisson arrivals
        try:
            number = float(value)
        except ValueError:
            number = math.nan
        good = (math.isfinite(number) and number > 0 and
                (key != "probability" or number <= 1) and
                (key != "number" or number == int(number)))
        if not good:
            allowed = {"probability": "a share above 0, at most 1",
                       "number": "a whole number above 0"}.get(key, "a positive number")
            raise InputError(f"route file {path}: {name} has {key}={value!r}: use {allowed}")
    begin, end = element.get("begin"), element.get("end")
    if begin is not None and end is not None and float(end) < float(begin):
        raise InputError(f"route file {path}: {name} ends before it begins (begin={begin}, "
                         f"end={end}): swap them")


def network_edges(net_file: str | Path) -> dict[str, set[str]]:
    """Each edge of the compiled network (internal junction edges left out) and the edges its
    connections lead onto (sumolib)."""
    import sumolib

    net = sumolib.net.readNet(str(net_file))
    return {edge.getID(): {out.getID() for out in edge.getOutgoing()} for edge in net.getEdges()}
