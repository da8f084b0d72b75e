"""The time base every layer shares (docs/DESIGN.md section 4): kept at the bottom so that the
features, metrics and drivers need not import the SUMO scenario for one number."""

#: SUMO simulation step (s); the Recording holds one row per vehicle per step.
STEP_LENGTH = 0.1
#: ``decel`` (m/s^2) of SUMO's default passenger car, the vehicle type of every trip of the
#: scenario (randomTrips.py sets none): the hardest its Krauss drivers brake in the ground truth.
SUMO_DECEL = 4.5
#: ``accel`` (m/s^2) of that car: the hardest it speeds up.
SUMO_ACCEL = 2.6
#: ``minGap`` (m) of that car: the gap its drivers keep to a standing leader.
SUMO_MIN_GAP = 2.5
#: Its box (m), for TTC and gaps: SUMO's default passenger car is 5 m long and 1.8 m wide.
VEHICLE_LENGTH = 5.0
VEHICLE_WIDTH = 1.8
#: Longest signal phase (s) a plan may have (``scenario.load_plan``): an hour. A phase beyond it
#: is a typo (``1e300``), and SUMO fails on such durations with a bare "Process Error".
MAX_PHASE_DURATION_S = 3600.0
#: Longest demand (s) one run may simulate (``generate`` / ``simulate`` / ``sweep --duration``):
#: a day. The paper's longest recording is 6 h (21 600 s); a run of a day takes about a day
#: of one core.
MAX_DURATION_S = 86400.0
