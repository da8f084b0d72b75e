"""IntTrajSim companion: SUMO ground truth, learned drivers and traffic-engineering metrics
for one signalized intersection (W University Ave @ NW 17th St, Gainesville FL).

Data flow (docs/DESIGN.md section 2): scenario -> SUMO run -> Recording -> features -> models ->
simulation-in-the-loop -> Recording -> metrics -> tables and figures.
"""

__version__ = "0.1.0"

#: The Python API (:mod:`.api`), imported on first use: ``inttrajsim.simulate`` and
#: ``inttrajsim.evaluate``. Lazy, so that importing a low layer imports no pipeline.
_API = ("simulate", "evaluate")


def __getattr__(name: str):
    if name in _API:
        import importlib

        return getattr(importlib.import_module("inttrajsim.api"), name)
    raise AttributeError(f"module 'inttrajsim' has no attribute {name!r}")
