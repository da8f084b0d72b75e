"""The time base every layer shares (docs/DESIGN.md section 4): kept at the bottom so that the
features, metrics and drivers need not import the SUMO scenario for one number."""

#: SUMO simulation step (s); the Recording holds one row per vehicle per step.
STEP_LENGTH = 0.1
#: ``decel`` (m/s^2) of SUMO's default passenger car, the vehicle type of every trip of the
#: scenario (randomTrips.py sets none): the hardest its Krauss drivers brake in the ground truth.
SUMO_DECEL = 4.5
#: ``minGap`` (m) of that car: the gap its drivers keep to a standing leader.
SUMO_MIN_GAP = 2.5
#: Its box (m), for TTC and gaps: SUMO's default passenger car is 5 m long and 1.8 m wide.
VEHICLE_LENGTH = 5.0
VEHICLE_WIDTH = 1.8
