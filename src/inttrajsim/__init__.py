"""IntTrajSim companion: SUMO ground truth, learned drivers and traffic-engineering metrics
for one signalized intersection (W University Ave @ NW 17th St, Gainesville FL).

Data flow (docs/DESIGN.md section 2): scenario -> SUMO run -> Recording -> features -> models ->
simulation-in-the-loop -> Recording -> metrics -> tables and figures.
"""

__version__ = "0.1.0"
