"""The one exception type for bad user input."""


class InputError(Exception):
    """Bad input from the user: the message names the problem and the fix.

    The CLI prints it as a single line and exits with code 2; library callers can catch it.
    """


class SimulationCrashed(Exception):
    """SUMO died inside a run (a signal such as a segmentation fault, not a Python error).

    The message names the step, the simulated time, the vehicles placed in that step and the
    file that keeps the run's last placements; the CLI prints it as one line, exit code 3.
    """
