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


def check_routes(path: str | Path, map_edges: set[str]) -> RouteFile:
    """The route file at ``path``, checked against the map's edges ``map_edges``."""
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
    departs = []
    for element in root.iter():
        if element.tag in ("route", *_TRAFFIC):
            unknown = [e for e in _edges(element) if e not in map_edges]
            if unknown:
                raise InputError(f"route file {path}: <{element.tag} id={element.get('id')!r}> "
                                 f"names edge {unknown[0]!r}, not on the map (its edges: "
                                 f"{', '.join(sorted(map_edges))})")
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
    if all(next(root.iter(tag), None) is None for tag in _TRAFFIC):
        raise InputError(f"route file {path} has no <vehicle>, <trip> or <flow>: nothing to "
                         f"simulate")
    return RouteFile(str(path.resolve()), hashlib.sha256(data).hexdigest(),
                     max(departs, default=0.0))


def network_edges(net_file: str | Path) -> set[str]:
    """The ids of the compiled network's edges (internal junction edges left out)."""
    import sumolib

    return {edge.getID() for edge in sumolib.net.readNet(str(net_file)).getEdges()}
