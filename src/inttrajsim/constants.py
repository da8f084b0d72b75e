"""The time base every layer shares (docs/DESIGN.md section 4): kept at the bottom so that the
features, metrics and drivers need not import the SUMO scenario for one number."""

#: SUMO simulation step (s); the Recording holds one row per vehicle per step.
STEP_LENGTH = 0.1
#: ``decel`` (m/s^2) of SUMO's default passenger car, the vehicle type of every trip of the
#: scenario (randomTrips.py sets none): the hardest its Krauss drivers brake in the ground truth.
SUMO_DECEL = 4.5
