"""The time base every layer shares (docs/DESIGN.md section 4): kept at the bottom so that the
features, metrics and drivers need not import the SUMO scenario for one number."""

#: SUMO simulation step (s); the Recording holds one row per vehicle per step.
STEP_LENGTH = 0.1
